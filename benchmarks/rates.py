"""Rates of every Artoo profile and every audible GGWave protocol on the same
messages, all air time counted (Artoo: lead, chirp, guard, header, payload,
parity, EOS, tail and the gaps between segments; GGWave: its whole waveform).

    python benchmarks/rates.py [--n 60] [--seed 0] [--models DIR] [--json FILE]

* short: ``--n`` messages of 8-16 symbols (a command counts as one symbol),
  half held-out corpus messages and half uniformly random payloads; the
  figure is symbols / second over the total air time;
* long: one 140-character plain-text message, characters / second.

Every profile is measured as it is and with ``--pack`` (long prose sent as
an arithmetic code of its text, edge_runtime.packing; off by default).

GGWave gets the same symbols, one byte each (a command as one byte).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if not __package__ and str(REPO) not in sys.path:  # run as a script (python benchmarks/x.py)
    sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402

from benchmarks import streams as S  # noqa: E402
from edge_runtime import profiles, vocab  # noqa: E402
from edge_runtime.config import AUDIO  # noqa: E402
from edge_runtime.seqstate import SeqStore  # noqa: E402

LONG_TEXT = ("robot two, please move 3.5 m forward, then stop and report: battery ok? "
             "the quick brown fox jumps over the lazy dog and back again to the dock")[:140]
SHORT = (8, 16)
MULTIRATE = REPO / "models" / "multirate"


def short_messages(n: int, seed: int) -> list[list[int]]:
    """n payloads of 8..16 symbols, half random, from streams.test_payloads."""
    out: list[list[int]] = []
    k = 0
    while len(out) < n:
        for p in S.test_payloads(4 * n, seed + k):
            if SHORT[0] <= len(p) <= SHORT[1] and len(out) < n:
                out.append(p)
        k += 1
    return out


def ggwave_text(ids: list[int]) -> str:
    """One byte per symbol: a command becomes a single placeholder byte."""
    return "".join("#" if len(vocab.TOKENS[i]) > 1 else vocab.TOKENS[i] for i in ids)


def artoo_seconds(tx, ids: list[int]) -> float:
    return len(tx.segments_audio(tx.segments(ids))) / AUDIO.sample_rate


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="rates", description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=60, help="short messages (default 60)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--models", default=str(MULTIRATE),
                    help="models directory (default models/multirate: the bundle that decodes every "
                         "profile; a profile the models do not decode is skipped)")
    ap.add_argument("--json", metavar="FILE")
    a = ap.parse_args(argv)
    from edge_runtime import Transmitter
    from exporter.baselines.ggwave_link import PROTOCOLS, GGWaveLink, ggwave_available

    msgs = short_messages(a.n, a.seed)
    n_sym = sum(len(m) for m in msgs)
    long_ids = vocab.encode(LONG_TEXT)
    bundle = S.load_bundle(a.models)
    rows = []
    for name, pack in [(n, False) for n in profiles.PROFILES] + [(n, True) for n in profiles.PROFILES]:
        try:
            tx = Transmitter(bundle=bundle, profile=name, pack=pack, seq_store=SeqStore(persist=False, start=0))
        except profiles.ProfileError as e:
            if not pack:
                print(f"rates: skipped: {e}", file=sys.stderr)
            continue
        secs = sum(artoo_seconds(tx, m) for m in msgs)
        long_s = artoo_seconds(tx, long_ids)
        rows.append(dict(link=f"artoo-{name}{' --pack' if pack else ''}", short_s=secs,
                         symbols_per_s=n_sym / secs, long_s=long_s, chars_per_s=len(LONG_TEXT) / long_s,
                         segments_long=len(tx.segments(long_ids))))
    if ggwave_available():
        for proto in PROTOCOLS:
            gg = GGWaveLink(proto)
            secs = sum(len(gg.transmit(ggwave_text(m))) / AUDIO.sample_rate for m in msgs)
            long_s = len(gg.transmit(LONG_TEXT)) / AUDIO.sample_rate
            rows.append(dict(link=f"ggwave-{proto}", short_s=secs, symbols_per_s=n_sym / secs,
                             long_s=long_s, chars_per_s=len(LONG_TEXT) / long_s, segments_long=1))
    else:
        print("rates: ggwave is not installed (pip install ggwave); Artoo rows only", file=sys.stderr)
    fastest = next((r for r in rows if r["link"] == "ggwave-fastest"), None)
    print(f"{len(msgs)} messages of {SHORT[0]}-{SHORT[1]} symbols ({n_sym} symbols, half random "
          f"payloads, seed {a.seed}); long: {len(LONG_TEXT)} characters")
    hdr = f"{'link':<20} {'short: air s':>12} {'symbols/s':>10} {'x ggwave-fastest':>17} {'long: air s':>12} {'chars/s':>8}"
    print(hdr)
    print("-" * len(hdr))
    for r in rows:
        ratio = f"{r['symbols_per_s'] / fastest['symbols_per_s']:.2f}" if fastest else "-"
        print(f"{r['link']:<20} {r['short_s']:>12.2f} {r['symbols_per_s']:>10.2f} {ratio:>17} "
              f"{r['long_s']:>12.2f} {r['chars_per_s']:>8.1f}")
    if a.json:
        Path(a.json).write_text(json.dumps(dict(n=len(msgs), symbols=n_sym, seed=a.seed, rows=rows), indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
