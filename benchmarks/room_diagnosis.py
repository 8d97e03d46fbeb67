"""Where a measured room fails: one room at a time, on streams and in the
oracle window. Evaluation only (realdata), a diagnostic for choosing what a
receiver stage should train on, never data to train or tune on.

    python benchmarks/room_diagnosis.py [--rooms hall,kemar] [--snr none,20,10] [--n 50] [--seed 1]

1. **Streams**: ``--n`` messages (half uniformly random payloads) through the
   real Receiver, every one through the same room (benchmarks.streams,
   ``Condition(room_file=...)``), with real noise at each ``--snr`` ("none": no
   noise). Rates are exact-match delivery; wrong valid is counted.
2. **Oracle window** (``--oracle`` validation messages, no noise): the greedy
   token error rate of one segment read where the sender put it
   (exporter.measure.decode_window), through the room's whole response and
   through its first ``--early-ms`` only (direct path and early reflections).
   If the early part reads clean and the whole does not, the late tail is
   what the ASR cannot read.
"""
from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

import numpy as np

if not __package__:  # run as a script (python benchmarks/x.py)
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks import streams as S  # noqa: E402

log = logging.getLogger("artoo.room_diagnosis")


def pick_rooms(names: list[str]) -> list[str]:
    """Each name is a substring of one realdata RIR file; "seminar_clap" alone
    means the plain microphone, not the KEMAR ear."""
    out = []
    for name in names:
        hits = [f for f in S.rir_files() if name in Path(f).stem and ("kemar" in name or "kemar" not in f)]
        if len(hits) != 1:
            raise ValueError(f"--rooms {name!r} matches {len(hits)} of {', '.join(Path(f).stem for f in S.rir_files())}")
        out.append(hits[0])
    return out


def stream_rates(bundle, rooms: list[str], snrs: list[float | None], n: int, seed: int) -> list[dict]:
    from edge_runtime import Transmitter

    synth = S.Synth(Transmitter(bundle=bundle))
    texts = S.test_payloads(n, seed)
    rows = []
    for rel in rooms:
        for snr in snrs:
            c = S.Condition(f"room:{Path(rel).stem}:{snr}", snr_db=snr, noise="real", room=True, room_file=rel)
            r = S.run_condition(bundle, synth, texts, c, seed)
            rows.append(dict(room=Path(rel).stem, snr_db=snr, em=r["em_rate"], wrong_valid=r["wrong_valid"],
                             invalid=r["invalid"]))
            log.info("%s %s: EM %.0f %%", Path(rel).stem, snr, 100 * r["em_rate"])
    return rows


def oracle_ter(bundle, rel: str, n: int, early_ms: float) -> tuple[float, float]:
    """Greedy token error rate (%) through the whole response and through its
    first early_ms, n validation messages, no noise."""
    from edge_runtime import framing
    from exporter import measure as M
    from exporter.corpus import build_corpus
    from exporter.metrics import corpus_cer

    h = S.load_rir(rel)
    k = max(0, int(np.argmax(np.abs(h))) - 16)
    whole, early = h[k:], h[k: k + int(early_ms / 1000 * S.SR)]
    segs = [framing.encode_message(p, i)[0] for i, p in enumerate(build_corpus()["val"][:n])]
    hyp_w, hyp_e = [], []
    for s in segs:
        a = M.assemble(M.token_audio(bundle, s, "tts_wav"))
        for resp, hyps in ((whole, hyp_w), (early, hyp_e)):
            y = S.fftconv(a, resp)[: len(a) + S.SR // 2]
            hyps.append(M.decode_window(bundle, y, 0.0, len(s))[0])
    return 100 * corpus_cer(segs, hyp_w), 100 * corpus_cer(segs, hyp_e)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="room_diagnosis", description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog=__doc__.split("\n\n", 1)[1])
    ap.add_argument("--models", default=None, help="models directory (default: $ARTOO_MODELS or models/)")
    ap.add_argument("--rooms", default="hall,kemar", help="comma-separated substrings of realdata/rir file names")
    ap.add_argument("--snr", default="none,20,10", help="real-noise SNRs in dB, 'none' for no noise")
    ap.add_argument("--n", type=int, default=50, help="stream messages per room and SNR")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--oracle", type=int, default=40, help="oracle-window messages per room (0: skip)")
    ap.add_argument("--early-ms", type=float, default=50.0)
    a = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s", stream=sys.stderr)
    try:
        snrs = [None if x.strip() == "none" else float(x) for x in a.snr.split(",")]
    except ValueError:
        ap.error(f"--snr: numbers or 'none', got {a.snr!r}")
    try:
        rooms = pick_rooms([r.strip() for r in a.rooms.split(",") if r.strip()])
    except ValueError as e:
        ap.error(str(e))
    bundle = S.load_bundle(a.models)
    rows = stream_rates(bundle, rooms, snrs, a.n, a.seed)
    print(f"streams: {a.n} messages per cell, seed {a.seed}, real noise (EM %, wrong valid)")
    print(f"  {'room':<44}" + "".join(f"{'none' if s is None else f'{s:g} dB':>12}" for s in snrs))
    for rel in rooms:
        cells = [r for r in rows if r["room"] == Path(rel).stem]
        print(f"  {Path(rel).stem:<44}" + "".join(f"{100 * r['em']:>8.0f} ({r['wrong_valid']})" for r in cells))
    if a.oracle:
        print(f"oracle window, no noise: greedy token error rate, {a.oracle} validation messages")
        for rel in rooms:
            w, e = oracle_ter(bundle, rel, a.oracle, a.early_ms)
            print(f"  {Path(rel).stem:<44} whole response {w:5.1f} %   first {a.early_ms:g} ms {e:5.1f} %")
    return 0


if __name__ == "__main__":
    sys.exit(main())
