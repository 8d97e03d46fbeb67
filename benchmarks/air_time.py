"""Air time per message, everything counted (lead, chirp, guard, header,
payload, parity, EOS, tail), per FEC level, through the real Transmitter.

    python benchmarks/air_time.py [--models DIR]

Messages: the issue's 10-symbol message (a command counts as one symbol),
and 10 / 40 / 140-character plain-text messages. Rates are characters (or
symbols) per second of air time.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if not __package__ and str(REPO) not in sys.path:  # run as a script (python benchmarks/x.py)
    sys.path.insert(0, str(REPO))

from benchmarks import streams as S  # noqa: E402
from edge_runtime import framing, vocab  # noqa: E402
from edge_runtime.config import AUDIO  # noqa: E402
from edge_runtime.seqstate import SeqStore  # noqa: E402

TEXT = ("robot two, please move 3.5 m forward, then stop and report: battery ok? "
        "the quick brown fox jumps over the lazy dog and back again to the dock")
MESSAGES = {"10 symbols (<GOTO> bay 3 go)": "<GOTO> bay 3 go!",
            "10 characters": TEXT[:10], "40 characters": TEXT[:40], "140 characters": TEXT[:140]}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="air_time", description=__doc__.split("\n\n")[0])
    ap.add_argument("--models", default=None)
    a = ap.parse_args(argv)
    from edge_runtime import Transmitter

    bundle = S.load_bundle(a.models)
    print(f"{'message':<30} {'level':>5} {'segments':>8} {'tokens':>7} {'air s':>7} {'chars/s':>8}")
    for name, text in MESSAGES.items():
        ids = vocab.encode(text)
        for lv in framing.LEVELS:
            tx = Transmitter(bundle=bundle, fec=lv, seq_store=SeqStore(persist=False, start=0))
            segs = tx.segments(ids)
            wav = tx.segments_audio(segs)
            secs = len(wav) / AUDIO.sample_rate
            n = len(ids) if "symbols" in name else len(text)
            print(f"{name:<30} {lv:>5} {len(segs):>8} {sum(map(len, segs)):>7} {secs:>7.2f} "
                  f"{n / secs:>8.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
