"""Clean-channel decode of uniformly random payloads: does the receiver know
every token, not just what the corpus favours?

    python benchmarks/random_payloads.py [--n 300] [--seed 5] [--models DIR [DIR ...]]

Each segment is a uniformly random payload (exporter.corpus.random_payload),
framed, spoken by the first models directory's TTS through Griffin-Lim
(exporter.measure.token_audio) and decoded from the oracle window
(exporter.measure.decode_window) by each directory's ASR, no channel. Prints the segments that fail (CRC or payload) per ASR and the tokens
most often missing from the failed ones. Several directories compare receivers
on identical audio (their TTS must be the same).
"""
from __future__ import annotations

import argparse
import collections
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from edge_runtime import framing, vocab  # noqa: E402
from edge_runtime.inference import ModelBundle  # noqa: E402
from edge_runtime.preamble import assemble  # noqa: E402
from exporter.corpus import random_payload  # noqa: E402
from exporter.measure import decode_window, token_audio  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="random_payloads", description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=300)
    ap.add_argument("--seed", type=int, default=5)
    ap.add_argument("--models", nargs="+", default=[None], help="models directories (default: the shipped one)")
    a = ap.parse_args(argv)
    bundles = [ModelBundle.load(m) for m in a.models]
    rng = np.random.default_rng(a.seed)
    fails = [0] * len(bundles)
    missing = [collections.Counter() for _ in bundles]
    for i in range(a.n):
        payload = random_payload(rng)
        seg = framing.encode_message(payload, i % 64)[0]
        wav = assemble(token_audio(bundles[0], seg, "tts_wav"))
        for k, b in enumerate(bundles):
            toks, _ = decode_window(b, wav, 0.0, len(seg))
            got = framing.parse_segment(toks)
            if got is None or list(got.payload) != payload:
                fails[k] += 1
                c = collections.Counter(seg)
                c.subtract(collections.Counter(toks))
                missing[k].update({vocab.TOKENS[t]: n for t, n in c.items() if n > 0})
    print(f"random payloads: {a.n} clean segments, seed {a.seed}")
    for b, f, miss in zip(bundles, fails, missing):
        print(f"  {b.models_dir} ({b.provenance}): {f}/{a.n} segments failed ({100 * f / a.n:.1f}%); "
              f"most missed: {', '.join(f'{t} {n}' for t, n in miss.most_common(6)) or '-'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
