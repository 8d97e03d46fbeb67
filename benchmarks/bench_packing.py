"""Packed against unpacked prose: delivery and air time through the real
Receiver on streams (edge_runtime.packing).

    python benchmarks/bench_packing.py [--n 60] [--seed 16] [--models DIR]
        [--profile normal] [--conditions clean,mixed_-5dB,...] [--json FILE]

The messages are prose (no robot commands or reserved tokens, 15 tokens or
more) that a packing transmitter would pack: the held-out corpus split's,
then fresh ones from the corpus's English generator, in a seeded order; both
streams of a row carry the same messages at the same places in the same
noise, once packed (``Transmitter(pack=True)``, ``--pack``) and once spoken
token by token (the default). Air time counts everything (lead, chirp,
header, parity, tail, the gaps between segments).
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
from edge_runtime import framing, profiles, vocab  # noqa: E402
from edge_runtime.config import AUDIO  # noqa: E402
from edge_runtime.seqstate import SeqStore  # noqa: E402

DEFAULT_CONDITIONS = "clean,mixed_-5dB,mixed_-10dB,simroom_3m_real_5dB,room_real_10dB,reverb_rt60_2.5s"


def _candidates(seed: int):
    """The held-out split's messages, then fresh prose from the corpus's
    English generator (its split holds only a few dozen distinct sentences)."""
    from exporter.corpus import _english

    yield from (list(m) for m in S._test_split())
    rng = np.random.default_rng([seed, 7])
    for _ in range(5000):
        yield vocab.encode(_english(rng))


def prose(n: int, seed: int, profile: profiles.Profile) -> list[list[int]]:
    """``n`` distinct prose messages (fewer if there are not so many) that go
    out packed: the held-out split's first, in a seeded order."""
    fec, top = profile.fec, profile.max_segment_tokens
    out, seen = [], set()
    for ids in _candidates(seed):
        if len(out) >= n:
            break
        text = vocab.decode(ids)
        if text in seen or len(ids) < 15 or any(vocab.TOKENS[i].startswith("<") for i in ids):
            continue
        seen.add(text)
        a = framing.frame_message(ids, 0, level=fec, max_tokens=top, pack=False)
        b = framing.frame_message(ids, 0, level=fec, max_tokens=top, pack=True)
        if sum(map(len, b.segments)) < sum(map(len, a.segments)):
            out.append(ids)
    rng = np.random.default_rng(seed)
    return [out[int(i)] for i in rng.permutation(len(out))]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="bench_packing", description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=60, help="messages per stream (default 60)")
    ap.add_argument("--seed", type=int, default=16)
    ap.add_argument("--models", default=None, help="models directory (default: $ARTOO_MODELS or models/)")
    ap.add_argument("--profile", choices=list(profiles.PROFILES), default=profiles.DEFAULT_PROFILE)
    ap.add_argument("--conditions", default=DEFAULT_CONDITIONS,
                    help=f"comma-separated bench_streams conditions (default {DEFAULT_CONDITIONS})")
    ap.add_argument("--json", metavar="FILE")
    a = ap.parse_args(argv)
    from edge_runtime import Transmitter

    prof = profiles.get(a.profile)
    try:
        conds = S.resolve_conditions(a.conditions.split(","))
    except (KeyError, ValueError) as e:
        ap.error(str(e))
    bundle = S.load_bundle(a.models)
    msgs = prose(a.n, a.seed, prof)
    texts = [vocab.decode(m) for m in msgs]
    synths = {}
    for pack in (True, False):
        tx = Transmitter(bundle=bundle, profile=prof, pack=pack, seq_store=SeqStore(persist=False, start=0))
        synths[pack] = S.Synth(tx)
    air = {pack: [len(synths[pack](m)[0]) / AUDIO.sample_rate for m in msgs] for pack in synths}
    segs = {pack: [len(synths[pack].tx.segments(m, seq=0)) for m in msgs] for pack in synths}
    chars = sum(len(t) for t in texts)
    print(f"{len(msgs)} prose messages, {chars} characters, profile {prof.name}, seed {a.seed}")
    for pack in (False, True):
        print(f"  {'packed  ' if pack else 'unpacked'}: {sum(segs[pack])} segments, "
              f"{sum(air[pack]):.1f} s on the air, {chars / sum(air[pack]):.1f} characters/s")
    rows = []
    print(f"\n{'condition':34s} {'unpacked':>9s} {'packed':>9s}   wrong valid")
    for cond in conds:
        got = {pack: S.run_condition(bundle, synths[pack], texts, cond, a.seed) for pack in (False, True)}
        rows.append(dict(condition=cond.name, **{("packed" if p else "unpacked"): {
            k: got[p][k] for k in ("em", "n", "wrong_valid", "misplaced", "missed", "stream_s")} for p in got}))
        print(f"{cond.describe():34s} {got[False]['em']:4d}/{got[False]['n']:<4d} {got[True]['em']:4d}/{got[True]['n']:<4d}"
              f"   {got[False]['wrong_valid'] + got[False]['misplaced']} / {got[True]['wrong_valid'] + got[True]['misplaced']}")
    if a.json:
        Path(a.json).write_text(json.dumps(dict(
            n=len(msgs), seed=a.seed, profile=prof.name, characters=chars,
            air_s={"packed": sum(air[True]), "unpacked": sum(air[False])},
            segments={"packed": sum(segs[True]), "unpacked": sum(segs[False])},
            rows=rows), indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
