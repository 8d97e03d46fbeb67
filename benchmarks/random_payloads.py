"""Clean-channel delivery of uniformly random one-segment payloads through
the real Receiver: does the link carry every token, not just what the corpus
favours?

    python benchmarks/random_payloads.py [--n 1000] [--seed 5] [--fec 2] [--models DIR]

Each message is a uniformly random payload (exporter.corpus.random_payload,
cut to one segment at --fec), framed (Frame v2) and spoken by the
Transmitter (TTS + Griffin-Lim), laid out in streams of 50 with 0.3-1.0 s
gaps, no channel, and fed to the streaming Receiver in 0.1 s chunks. Prints
the exact-match rate, wrong-valid count, how many segments needed the FEC
(and how many symbols it corrected), and the tokens most often involved in
the failures.
"""
from __future__ import annotations

import argparse
import collections
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if not __package__ and str(REPO) not in sys.path:  # run as a script (python benchmarks/x.py)
    sys.path.insert(0, str(REPO))

from benchmarks import streams as S  # noqa: E402
from edge_runtime import framing, vocab  # noqa: E402
from edge_runtime.config import AUDIO  # noqa: E402
from exporter.corpus import random_payload  # noqa: E402

SR = AUDIO.sample_rate


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="random_payloads", description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=5)
    ap.add_argument("--fec", type=int, default=framing.DEFAULT_LEVEL, choices=framing.LEVELS)
    ap.add_argument("--models", default=None)
    a = ap.parse_args(argv)
    from edge_runtime import Receiver, Transmitter

    bundle = S.load_bundle(a.models)
    synth = S.Synth(Transmitter(bundle=bundle, fec=a.fec))
    rng = np.random.default_rng([a.seed, 31])
    cap = framing.max_payload(a.fec)
    payloads = [random_payload(rng)[:cap] for _ in range(a.n)]
    em = wrong = fec_used = corrected = 0
    missed: collections.Counter = collections.Counter()
    for lo in range(0, a.n, 50):
        batch = payloads[lo : lo + 50]
        parts, sent = [np.zeros(SR // 2, np.float32)], []
        pos = SR // 2
        for p in batch:
            wav, _ = synth(p)
            sent.append(S.Sent(vocab.decode(p), (pos + int(0.1 * SR)) / SR, (pos + len(wav)) / SR))
            gap = np.zeros(int(rng.uniform(0.3, 1.0) * SR), np.float32)
            parts += [wav, gap]
            pos += len(wav) + len(gap)
        rx = Receiver(bundle=bundle)
        msgs = []
        step = int(0.1 * SR)
        x = np.concatenate(parts)
        for i in range(0, len(x), step):
            msgs += rx.feed(x[i : i + step])
        msgs += rx.flush()
        got = [S.Received.of(m, 0.0) for m in msgs]
        sc = S.score(sent, got)
        em += sc.em
        wrong += sc.wrong_valid
        fec_used += sum(1 for m in msgs if m.valid and m.corrected)
        corrected += sum(m.corrected for m in msgs if m.valid)
        for t in sc.missed:
            missed.update(vocab.encode(t, strict=False))
        print(f"\r[random_payloads] {lo + len(batch)}/{a.n}: EM {em}", end="", file=sys.stderr, flush=True)
    print(file=sys.stderr)
    print(f"random payloads: {a.n} one-segment messages (<= {cap} tokens), --fec {a.fec}, seed {a.seed}, "
          f"models {bundle.models_dir} ({bundle.provenance})")
    print(f"  exact match {em}/{a.n} ({100 * em / a.n:.2f}%), wrong valid {wrong}; "
          f"the FEC corrected {corrected} symbols in {fec_used} messages")
    if missed:
        print("  tokens of the missed messages: " +
              ", ".join(f"{vocab.TOKENS[t]!r} {n}" for t, n in missed.most_common(8)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
