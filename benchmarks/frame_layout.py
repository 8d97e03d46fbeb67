"""Why Frame v2 keeps SOS and EOS: the shipped ASR's token errors with and
without the delimiters, in the oracle window.

    python benchmarks/frame_layout.py [--n 80] [--models DIR]

The same bodies (4 random header digits, a payload, 6 random speakable
"parity" tokens; half corpus, half uniformly random payloads of up to 15
tokens) are spoken by the TTS through Griffin-Lim with SOS and EOS, with
neither, with SOS only and with EOS only, decoded from the oracle window, a
leading SOS and a trailing EOS stripped from the decode, and scored against
the body: exact bodies, first / last token wrong, token error rate
(Levenshtein distance over body length). Clean and mixed noise at -5 dB.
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
from edge_runtime import framing, vocab  # noqa: E402
from edge_runtime.griffinlim import vocode  # noqa: E402
from edge_runtime.mel import logmel, normalize_rms  # noqa: E402
from edge_runtime.preamble import assemble, message_offset  # noqa: E402
from exporter import channel as ch  # noqa: E402
from exporter.metrics import edit_distance  # noqa: E402

LAYOUTS = {"SOS..EOS": (True, True), "neither": (False, False), "SOS only": (True, False),
           "EOS only": (False, True)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="frame_layout", description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=80)
    ap.add_argument("--models", default=None)
    a = ap.parse_args(argv)
    bundle = S.load_bundle(a.models)
    rng = np.random.default_rng(5)
    spk = [t for t in framing.SPEAKABLE if t not in (vocab.SOS, vocab.EOS)]
    bodies = [[int(x) for x in rng.integers(6, 70, 4)] + p[:15] + rng.choice(spk, 6).tolist()
              for p in S.test_payloads(a.n, seed=3)]
    print(f"{'channel':<8} {'layout':<10} {'exact':>7} {'first wrong':>12} {'last wrong':>11} {'TER':>7}")
    for cond in ("clean", "-5 dB"):
        for name, (sos, eos) in LAYOUTS.items():
            crng = np.random.default_rng(1)
            exact = first = last = errs = total = 0
            for body in bodies:
                seq = [vocab.SOS] * sos + body + [vocab.EOS] * eos
                x = assemble(ch.peak_normalize(vocode(bundle.tts_mel(seq))))
                if cond != "clean":
                    x = ch.add_noise(x, -5.0, "mixed", crng)
                w = x[message_offset(): message_offset() + len(seq) * 960 + 2400]
                got = vocab.ctc_greedy(bundle.asr_logits(logmel(normalize_rms(w))).argmax(1))
                if got[:1] == [vocab.SOS]:
                    got = got[1:]
                if got[-1:] == [vocab.EOS]:
                    got = got[:-1]
                exact += got == body
                first += got[:1] != body[:1]
                last += got[-1:] != body[-1:]
                errs += edit_distance(body, got)
                total += len(body)
            n = len(bodies)
            print(f"{cond:<8} {name:<10} {exact:>4}/{n} {first:>9}/{n} {last:>8}/{n} {100 * errs / total:>6.1f}%")
    return 0


if __name__ == "__main__":
    sys.exit(main())
