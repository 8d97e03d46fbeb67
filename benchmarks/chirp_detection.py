"""How often the preamble detector finds each transmission's chirp, with and
without its room rule, in the same run on the same streams.

    python benchmarks/chirp_detection.py [--n 100] [--seed 0] [--conditions ...] [--noise-s 60]

Streams come from benchmarks/streams.py (the bench_streams channels, same
seeds, same messages). A transmission counts as found when a detection lies
within 25 ms of its first chirp (the measured rooms keep a few ms of
propagation delay; a reflection can be the strongest arrival). Detections
outside every transmission's air span are false alarms. The measured rooms are
reported room by room; they are evaluation data, never used to set the rule.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if not __package__ and str(REPO) not in sys.path:  # run as a script (python benchmarks/x.py)
    sys.path.insert(0, str(REPO))

from benchmarks import streams as S  # noqa: E402
from edge_runtime import profiles  # noqa: E402
from edge_runtime.preamble import PreambleScanner  # noqa: E402

TOL_S = 0.025
DEFAULT_CONDITIONS = "room_real_10dB,simroom_1m_real_10dB,simroom_3m_real_5dB,reverb_rt60_2.5s,mixed_-10dB"


def detect(x: np.ndarray, room: bool) -> np.ndarray:
    sc = PreambleScanner(room=room)
    return np.array([d.chirp_start / S.SR for d in sc.push(x) + sc.flush()])


def tally(stream: S.Stream, found_s: np.ndarray) -> tuple[np.ndarray, int]:
    """(found flag per transmission, false alarms outside every air span)."""
    starts = np.array([s.chirp_s for s in stream.sent])
    hit = np.array([bool(np.any(np.abs(found_s - t) <= TOL_S)) for t in starts])
    inside = np.zeros(len(found_s), bool)
    for s in stream.sent:
        inside |= (found_s >= s.chirp_s - TOL_S) & (found_s <= s.end_s + 0.2)
    return hit, int(np.sum(~inside))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="chirp_detection", description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=100, help="transmissions per condition (default 100)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--conditions", default=DEFAULT_CONDITIONS,
                    help=f"comma-separated bench_streams conditions (default {DEFAULT_CONDITIONS})")
    ap.add_argument("--profile", default="normal", choices=list(profiles.PROFILES))
    ap.add_argument("--noise-s", type=float, default=60.0, help="seconds of real noise alone (0: skip)")
    ap.add_argument("--models", default=None)
    a = ap.parse_args(argv)
    from edge_runtime import Transmitter

    bundle = S.load_bundle(a.models)
    synth = S.Synth(Transmitter(bundle=bundle, profile=a.profile))
    texts = S.test_payloads(a.n, seed=a.seed)
    print(f"chirps found, first chirp of each of {a.n} transmissions, ±{1000 * TOL_S:.0f} ms, "
          f"--profile {a.profile}, seed {a.seed}")
    print(f"{'condition':24s} {'room rule':>10s} {'plain':>8s} {'false alarms (room / plain)':>30s}")
    for cond in S.resolve_conditions(a.conditions.split(",")):
        st = S.build_stream(synth, texts, cond, seed=a.seed)
        res = {room: tally(st, detect(st.wav, room)) for room in (True, False)}
        print(f"{cond.name:24s} {100 * res[True][0].mean():9.1f}% {100 * res[False][0].mean():7.1f}% "
              f"{res[True][1]:>18d} / {res[False][1]}")
        if cond.room:
            for rir in sorted({s.rir for s in st.sent if s.rir}):
                k = np.array([s.rir == rir for s in st.sent])
                print(f"  {Path(rir).stem.replace('rir_', ''):40s} {100 * res[True][0][k].mean():5.1f}% "
                      f"{100 * res[False][0][k].mean():7.1f}%  (n={int(k.sum())})")
    if a.noise_s > 0:
        x, used = S.noise_only(a.noise_s, seed=a.seed)
        print(f"real noise alone ({a.noise_s:.0f} s, {len(used)} recordings): detections "
              f"{len(detect(x, True))} with the room rule, {len(detect(x, False))} without")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
