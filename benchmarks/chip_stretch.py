"""Fast (30 ms) chips read by a stride-4 receiver after its log-mel is stretched in time.

    python benchmarks/chip_stretch.py [--rx models] [--compare models/multirate] [--tts models] [--n 40]

A stride-4 receiver (40 ms CTC frames) was trained on 60 ms chips and cannot
read 30 ms ones: a token needs a CTC frame, a doubled token two and a blank.
Repeating every mel frame twice (or interpolating between neighbours) makes
a 30 ms chip look like a 60 ms one at the receiver's input, and the ASR runs
on twice the frames: the stride-2 receiver's cost, but only for a window
that needs it. This is the oracle window (each segment's tokens alone, no
preamble, no streaming Receiver), a diagnostic: greedy-CTC token error rate
and exact segments of the same ``--n`` random framed segments, spoken by
``--tts`` at the fast and the normal chip through each channel, read

* by ``--rx`` plainly;
* by ``--rx`` on the stretched log-mel (``repeat``: every frame twice; ``interp``: linear);
* by ``--compare`` (a receiver with 20 ms CTC frames) plainly;

and, per chip and channel, how often the Receiver's choice between the
plain and the repeated reading (the one whose frames the ASR is surer of:
``Receiver._choose_reading``) picks the chip's own.

Channels: none, pink noise at 5 and 0 dB, an exponential reverb tail
(RT60 0.6 s, direct-to-reverberant 0 dB), and a small speaker 1 m away in an
image-source shoebox (RT60 0.3-0.8 s, as bench_streams' simulated 1 m room)
with pink noise at 10 dB; seeded per segment.
"""
from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Callable  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
if not __package__ and str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402

CHANNELS = ("clean", "pink_5dB", "pink_0dB", "reverb_0.6s", "room_1m_pink_10dB")


def stretch(mel: np.ndarray, how: str) -> np.ndarray:
    """The log-mel (T, n_mels) at twice the frames: each frame twice, or
    linear interpolation between neighbours (the last frame held)."""
    if how == "repeat":
        return np.repeat(mel, 2, axis=0)
    if how != "interp":
        raise ValueError(f"stretch: 'repeat' or 'interp', not {how!r}")
    t = np.arange(2 * mel.shape[0]) / 2.0
    i0 = np.floor(t).astype(int)
    i1 = np.minimum(i0 + 1, mel.shape[0] - 1)
    w = (t - i0)[:, None]
    return ((1.0 - w) * mel[i0] + w * mel[i1]).astype(np.float32)


def channel(wav: np.ndarray, name: str, rng: np.random.Generator) -> np.ndarray:
    from exporter import channel as ch

    if name == "clean":
        return wav
    if name.startswith("pink_"):
        return ch.add_noise(wav, float(name[5:-2]), "pink", rng).astype(np.float32)
    if name == "room_1m_pink_10dB":
        h = ch.shoebox_rir(float(rng.uniform(0.3, 0.8)), 1.0, rng)
        dry = ch.active_power(wav)
        wet = ch.convolve(ch.small_speaker(wav), h)
        wet = wet * np.float32(np.sqrt(dry / max(ch.active_power(wet), 1e-20)))
        return ch.add_noise(wet, 10.0, "pink", rng).astype(np.float32)
    if name.startswith("reverb_"):
        return ch.convolve(wav, ch.exp_rir(float(name[7:-1]), drr_db=0.0, rng=rng)).astype(np.float32)
    raise ValueError(name)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="chip_stretch", description=__doc__.split("\n\n")[0],
                                 epilog="Oracle window: a diagnostic, not delivery through the Receiver.")
    ap.add_argument("--rx", default="models", help="the stride-4 receiver (default models)")
    ap.add_argument("--compare", default="models/multirate",
                    help="a receiver with 20 ms CTC frames read plainly beside it ('' to skip)")
    ap.add_argument("--tts", default="models", help="the transmitter (default models)")
    ap.add_argument("--n", type=int, default=40, help="random framed segments (4-15 payload symbols)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", metavar="FILE")
    a = ap.parse_args(argv)
    if a.n < 1:
        ap.error("--n must be at least 1")

    from edge_runtime import Transmitter, framing, vocab
    from edge_runtime.griffinlim import vocode
    from edge_runtime.inference import ModelBundle
    from edge_runtime.mel import logmel, normalize_rms
    from edge_runtime.profiles import PROFILES
    from edge_runtime.receiver import _reading_confidence
    from edge_runtime.seqstate import SeqStore
    from exporter.metrics import edit_distance

    t0 = time.time()
    tts = ModelBundle.load(a.tts, roles=("tts",))
    rx = ModelBundle.load(a.rx, roles=("asr",))
    cmp_rx = ModelBundle.load(a.compare, roles=("asr",)) if a.compare else None
    tx = Transmitter(bundle=tts, seq_store=SeqStore(persist=False, start=0))
    rng = np.random.default_rng([a.seed, 30])
    ids = sorted(framing.PAYLOAD_IDS)
    segs = [tx.segments([int(t) for t in rng.choice(ids, size=int(rng.integers(4, 16)))])[0] for _ in range(a.n)]

    readers: dict[str, tuple[ModelBundle, Callable[[np.ndarray], np.ndarray]]] = {
        "plain": (rx, lambda m: m), "repeat": (rx, lambda m: stretch(m, "repeat")),
        "interp": (rx, lambda m: stretch(m, "interp"))}
    if cmp_rx is not None:
        readers["compare"] = (cmp_rx, lambda m: m)
    res: dict = {"rx": a.rx, "compare": a.compare, "tts": a.tts, "n": a.n, "seed": a.seed, "cells": {},
                 "choice": {}}
    for prof in ("fast", "normal"):
        scale = PROFILES[prof].length_scale
        clean = []
        for s in segs:
            wav = vocode(np.asarray(tts.tts_mel(s, length_scale=scale), np.float32))
            clean.append(np.concatenate([wav, np.zeros(800, np.float32)]))
        for ci, cname in enumerate(CHANNELS):
            mels = [logmel(normalize_rms(channel(w, cname, np.random.default_rng([a.seed, ci, k]))))
                    for k, w in enumerate(clean)]
            conf: dict[str, list[float]] = {}
            for rname, (b, f) in readers.items():
                edits = total = exact = 0
                for s, m in zip(segs, mels):
                    lp = b.asr_logits(f(m))
                    conf.setdefault(rname, []).append(_reading_confidence(lp))
                    hyp = vocab.ctc_greedy(lp.argmax(axis=1).tolist())
                    e = edit_distance(list(s), hyp)
                    edits, total, exact = edits + e, total + len(s), exact + (e == 0)
                res["cells"][f"{prof}/{cname}/{rname}"] = {"ter": edits / total, "exact": exact}
            # the Receiver's choice between the plain and the repeated reading
            # (Receiver._choose_reading): right when it picks the chip's own
            surer = np.array(conf["repeat"]) > np.array(conf["plain"])
            res["choice"][f"{prof}/{cname}"] = int((surer if prof == "fast" else ~surer).sum())
    res["wall_s"] = time.time() - t0

    cols = list(readers)
    print(f"chip_stretch: {a.n} random segments spoken by {a.tts}, greedy CTC in the oracle window; "
          f"token error rate %, exact segments in brackets")
    print(f"  plain / repeat / interp = {a.rx} on the log-mel as heard / each frame twice / interpolated"
          + (f"; compare = {a.compare} as heard" if cmp_rx is not None else ""))
    print(f"  choice = segments whose reading the Receiver would pick right (plain for normal chips, "
          f"repeat for fast; Receiver._choose_reading), of {a.n}")
    print(f"{'chip':<7}{'channel':<19}" + "".join(f"{c:>16}" for c in cols) + f"{'choice':>9}")
    for prof in ("fast", "normal"):
        for cname in CHANNELS:
            cells = [res["cells"][f"{prof}/{cname}/{c}"] for c in cols]
            print(f"{prof:<7}{cname:<19}" + "".join(f"{100 * x['ter']:>9.2f} ({x['exact']:>3})" for x in cells)
                  + f"{res['choice'][f'{prof}/{cname}']:>9}")
    print(f"({res['wall_s']:.0f} s)")
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
