"""What the receiver's finer time resolution costs and gains: two model
directories (e.g. a stride-4 and a stride-2 ASR) side by side, in one run.

    python benchmarks/bench_time_stride.py --a DIR_A --b DIR_B [--runs 40] [--n 60]

* cost, one core: the decode of one 20-character message window (log-mel +
  ASR + greedy CTC + frame parse) and the whole Receiver on that one
  transmission, timed interleaved (A, B, A, B, ...) so that machine load hits
  both alike; medians and the B / A ratio;
* gain: exact-match delivery through the real Receiver on a stream of ``--n``
  normal-profile messages whose every token is doubled (``66yx88b7``-like:
  the case a 40 ms CTC frame struggles with), clean and in mixed noise at
  0 dB, with the same audio for A and B.
"""
from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ[_v] = "1"

import argparse  # noqa: E402
import json  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
if not __package__ and str(REPO) not in sys.path:  # run as a script (python benchmarks/x.py)
    sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402

from benchmarks import streams as S  # noqa: E402
from edge_runtime import framing, vocab  # noqa: E402
from edge_runtime.mel import logmel, normalize_rms  # noqa: E402
from edge_runtime.preamble import message_offset  # noqa: E402
from edge_runtime.seqstate import SeqStore  # noqa: E402

TEXT20 = "battery low, go home"
SR = 16_000


def doubled_payloads(n: int, seed: int) -> list[list[int]]:
    """Payloads of 3-10 distinct symbols, each sent twice in a row."""
    rng = np.random.default_rng([seed, 66])
    ids = sorted(framing.PAYLOAD_IDS)
    out = []
    for _ in range(n):
        k = int(rng.integers(3, 11))
        out.append([int(t) for t in rng.choice(ids, size=k) for _ in (0, 1)])
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="bench_time_stride", description=__doc__.split("\n\n")[0])
    ap.add_argument("--a", required=True, help="models directory A (the baseline)")
    ap.add_argument("--b", required=True, help="models directory B")
    ap.add_argument("--runs", type=int, default=40)
    ap.add_argument("--n", type=int, default=60, help="doubled-token messages per condition")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", metavar="FILE")
    a = ap.parse_args(argv)
    from edge_runtime import Receiver, Transmitter
    from edge_runtime.inference import ModelBundle

    bundles = {"A": ModelBundle.load(a.a, threads=1), "B": ModelBundle.load(a.b, threads=1)}
    strides = {k: b.manifest["models"]["asr"].get("time_stride", 4) for k, b in bundles.items()}
    # One transmitter (A's TTS) for both: the same audio reaches both receivers.
    tx = Transmitter(bundle=bundles["A"], seq_store=SeqStore(persist=False, start=0))
    wav = tx.synthesize(TEXT20)
    window = wav[message_offset(tx.air_frame):]

    def decode(b):
        lp = b.asr_logits(logmel(normalize_rms(window)))
        return framing.parse_segment(vocab.ctc_greedy(lp.argmax(axis=1)))

    def receiver(b):
        rx = Receiver(bundle=b)
        out = []
        for i in range(0, len(wav), 1600):
            out += rx.feed(wav[i: i + 1600])
        return out + rx.flush()

    res: dict = dict(a=a.a, b=a.b, strides=strides, cost={}, gain={})
    for name, fn, runs in (("decode", decode, a.runs), ("receiver_one_message", receiver, max(6, a.runs // 4))):
        times: dict[str, list[float]] = {"A": [], "B": []}
        for k in bundles:
            fn(bundles[k])                              # warm-up
        for _ in range(runs):
            for k, b in bundles.items():
                t0 = time.perf_counter()
                fn(b)
                times[k].append((time.perf_counter() - t0) * 1e3)
        med = {k: statistics.median(v) for k, v in times.items()}
        res["cost"][name] = dict(median_ms=med, ratio_b_over_a=med["B"] / med["A"], runs=runs)

    payloads = doubled_payloads(a.n, a.seed)
    synth = S.Synth(tx)
    for cond in ("clean", "mixed_0dB"):
        st = S.build_stream(synth, payloads, S.CONDITIONS[cond], a.seed)
        for k, b in bundles.items():
            got = S.receive(Receiver(bundle=b), st.wav)
            sc = S.score(st.sent, got)
            res["gain"].setdefault(cond, {})[k] = dict(em=sc.em, n=len(st.sent), wrong_valid=sc.wrong_valid)

    print(f"A = {a.a} (ASR time stride {strides['A']}), B = {a.b} (stride {strides['B']}); one core, "
          f"load avg {os.getloadavg()[0]:.2f}")
    for name, c in res["cost"].items():
        m = c["median_ms"]
        print(f"  {name:<22} A {m['A']:7.2f} ms   B {m['B']:7.2f} ms   B/A {c['ratio_b_over_a']:.2f}  "
              f"(median of {c['runs']}, interleaved)")
    print(f"  doubled-token messages ({a.n}, every symbol twice, normal profile):")
    for cond, g in res["gain"].items():
        print(f"    {cond:<10} A {g['A']['em']}/{g['A']['n']} (wrong valid {g['A']['wrong_valid']})   "
              f"B {g['B']['em']}/{g['B']['n']} (wrong valid {g['B']['wrong_valid']})")
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
