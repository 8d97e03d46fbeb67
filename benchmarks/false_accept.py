"""Wrong-valid rate of the real Receiver on garbage: transmissions whose checks
are broken, and noise that sets off the chirp detector.

    python benchmarks/false_accept.py [--n 20000] [--noise-min 10] [--jobs 2] [--json out.json]

Every garbage transmission is a real chirp + TTS + Griffin-Lim segment (the
shipped models, the deployment path) whose token string is not a codeword
within the FEC's reach, in three kinds (a third each):

* ``parity``: a real Frame v2 segment with every parity symbol replaced by a
  random speakable token (a "random segment with broken checks");
* ``beyond``: a real segment with c/2 + 1 .. c/2 + 3 random substitutions
  (just past the errors-only radius: the case where a bounded-distance decoder
  is most tempted to miscorrect; erasures may still bring back the original
  segment, which is counted apart as "decoded back", not as wrong);
* ``random``: SOS, a uniformly random speakable string of a valid codeword
  length, EOS.

They are laid out in streams (0.4-1.0 s gaps), mixed with white+pink+brown
noise at a random 5..30 dB, and fed to the Receiver in 0.1 s chunks, so every
detection runs the receiver's whole candidate schedule (early windows, lengths
m +- 1, erasures). Any valid message is a wrong-valid. Then ``--noise-min``
minutes of real noise alone (the 12 recordings, looped) count noise-triggered
detections and valid messages.

The design bound (edge_runtime.framing.false_accept_bound) is printed beside
the measurement. Audio per garbage kind is synthesised once per distinct
string; ``--n`` counts detections fed to the receiver.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if not __package__ and str(REPO) not in sys.path:  # run as a script (python benchmarks/x.py)
    sys.path.insert(0, str(REPO))

from benchmarks import streams as S  # noqa: E402
from edge_runtime import framing, profiles, vocab  # noqa: E402
from edge_runtime.config import AUDIO  # noqa: E402

SR = AUDIO.sample_rate
KINDS = ("parity", "beyond", "random")


def garbage_tokens(kind: str, rng: np.random.Generator) -> tuple[list[int], list[int] | None]:
    """One garbage segment (SOS..EOS) of the given kind, and the payload of
    the real segment it was made from (None for ``random``)."""
    spk = np.asarray(framing.SPEAKABLE)
    level = int(rng.choice(framing.LEVELS))
    if kind == "random":
        n = int(rng.choice(sorted(framing.DATA_LENGTH[level])))
        return [vocab.SOS, *rng.choice(spk, n).tolist(), vocab.EOS], None
    k = int(rng.integers(1, framing.max_payload(level) + 1))
    payload = rng.choice(sorted(framing.PAYLOAD_IDS), k).tolist()
    seg = framing.encode_message(payload, int(rng.integers(0, 1 << 16)), sender=int(rng.integers(0, 64)),
                                 level=level)[0]
    word = seg[1:-1]
    d = framing.DATA_LENGTH[level][len(word)]
    c = framing.correction_symbols(level, d)
    if kind == "parity":
        word[d:] = rng.choice(spk, len(word) - d).tolist()
    else:
        n_bad = min(len(word), c // 2 + 1 + int(rng.integers(0, 3)))
        for p in rng.choice(len(word), n_bad, replace=False):
            word[p] = int(rng.choice(spk[spk != word[p]]))
    return [vocab.SOS, *word, vocab.EOS], payload


# --expected: every receiver waits for this ACK (edge_runtime.expect), and a
# fourth kind of garbage is the same peer's ACK of another seq to the same
# robot, with 1-3 symbols wrong: the frames closest to the one expected.
EXPECT_ACK = dict(seq=3, sender=5, dest=7)


def rival_ack(rng: np.random.Generator) -> list[int]:
    spk = np.asarray(framing.SPEAKABLE)
    seq = (EXPECT_ACK["seq"] + int(rng.integers(1, framing.SEQ_MOD))) % framing.SEQ_MOD
    seg = list(framing.frame_message(framing.ack_payload(seq), 0, sender=EXPECT_ACK["sender"],
                                     dest=EXPECT_ACK["dest"]).segments[0])
    for p in rng.choice(np.arange(1, len(seg) - 1), int(rng.integers(1, 4)), replace=False):
        seg[p] = int(rng.choice(spk[spk != seg[p]]))
    return seg


def run_garbage(bundle, n: int, seed: int, per_stream: int = 40, log=None,
                expected: bool = False, profile: str | None = None) -> dict:
    from exporter import channel as ch
    from edge_runtime import Receiver, Transmitter, expect

    tx = Transmitter(bundle=bundle, profile=profile)   # the garbage is spoken at this profile's chip
    rng = np.random.default_rng([seed, 404])
    kinds_all = KINDS + (("rival_ack",) if expected else ())
    res = dict(n=0, valid=0, recovered=0, detections=0, invalid=0, decodes=0, matched=0,
               by_kind={k: 0 for k in kinds_all}, wrong=[])
    t0 = time.perf_counter()
    while res["n"] < n:
        m = min(per_stream, n - res["n"])
        parts, kinds, originals = [np.zeros(int(0.5 * SR), np.float32)], [], set()
        for _ in range(m):
            kind = kinds_all[int(rng.integers(0, len(kinds_all)))]
            kinds.append(kind)
            toks, payload = (rival_ack(rng), None) if kind == "rival_ack" else garbage_tokens(kind, rng)
            if payload is not None:
                originals.add(vocab.decode(payload))
            parts.append(tx.segment_audio(toks))
            parts.append(np.zeros(int(rng.uniform(0.4, 1.0) * SR), np.float32))
        x = np.concatenate(parts)
        x = ch.add_noise(x, float(rng.uniform(5, 30)), "mixed", rng)
        rx = Receiver(bundle=bundle)
        if expected:
            rx.expect("ack", expect.expected_ack(**EXPECT_ACK))
        got = S.receive(rx, x)
        res["matched"] += rx.stats["matched"]    # never sent: every match is wrong
        for r in got:
            if r.valid and r.ack is not None and expected and r.sender == EXPECT_ACK["sender"]:
                if r.ack == EXPECT_ACK["seq"]:
                    res["valid"] += 1
                    res["wrong"].append(f"ACK {r.ack}")
                continue                  # a rival decoded back to itself: not wrong
            if r.valid and r.text in originals:
                res["recovered"] += 1     # decoded back to the segment it was made from: not wrong
            elif r.valid:
                res["valid"] += 1
                res["wrong"].append(r.text)
        for k in ("detections", "invalid", "decodes"):
            res[k] += rx.stats[k]
        for k in kinds:
            res["by_kind"][k] += 1
        res["n"] += m
        if log:
            el = time.perf_counter() - t0
            log(f"\r[false_accept] {res['n']}/{n} garbage transmissions, {res['valid']} valid, "
                f"{res['detections']} detections, {el:.0f} s (~{el / res['n'] * (n - res['n']) / 60:.0f} min left)")
    res["wall_s"] = time.perf_counter() - t0
    return res


SHARD = 500   # garbage transmissions per shard (a shard's streams and seed are fixed by its index)


def _shard(args: tuple) -> dict:
    models, n, seed, index, expected, profile = args
    return run_garbage(S.load_bundle(models), n, seed * 1_000 + index, expected=expected, profile=profile)


def merge(parts: list[dict]) -> dict:
    """Sum shard results (counts add; wrong texts concatenate)."""
    out: dict = dict(n=0, valid=0, recovered=0, detections=0, invalid=0, decodes=0, matched=0,
                     by_kind={}, wrong=[], wall_s=0.0, shards=len(parts))
    for r in parts:
        for k in ("n", "valid", "recovered", "detections", "invalid", "decodes", "matched", "wall_s"):
            out[k] += r[k]
        for k, v in r["by_kind"].items():
            out["by_kind"][k] = out["by_kind"].get(k, 0) + v
        out["wrong"] += r["wrong"]
    return out


def run_sharded(models: str | None, n: int, seed: int, jobs: int, expected: bool,
                partial: Path | None = None, log=None, profile: str | None = None) -> dict:
    """``n`` garbage transmissions in shards of SHARD on ``jobs`` processes.
    After every shard the merged result so far is written to ``partial`` (if
    given), so a run cut short still reports what it measured."""
    import multiprocessing as mp

    sizes = [min(SHARD, n - i) for i in range(0, n, SHARD)]
    tasks = [(models, m, seed, i, expected, profile) for i, m in enumerate(sizes)]
    done: list[dict] = []
    t0 = time.perf_counter()
    with mp.get_context("spawn").Pool(jobs) as pool:
        for r in pool.imap_unordered(_shard, tasks):
            done.append(r)
            g = merge(done)
            if partial:
                partial.write_text(json.dumps(dict(garbage=g, complete=len(done) == len(tasks)), indent=1))
            if log:
                el = time.perf_counter() - t0
                log(f"\r[false_accept] {g['n']}/{n} garbage transmissions in {len(done)}/{len(tasks)} shards, "
                    f"{g['valid']} valid, {g['detections']} detections, {el:.0f} s "
                    f"(~{el / g['n'] * (n - g['n']) / 60:.0f} min left)")
    g = merge(done)
    g["wall_s"] = time.perf_counter() - t0
    return g


def run_words(n: int, seed: int) -> dict:
    """Token level, no audio: ``n`` uniformly random speakable words of every
    codeword length, each decoded at every level with the worst erasure count
    (c, where the per-candidate bound is 128^-4); how many pass."""
    rng = np.random.default_rng([seed, 406])
    spk = np.asarray(framing.SPEAKABLE)
    lengths = sorted({n for lv in framing.LEVELS for n in framing.DATA_LENGTH[lv]})
    accepted = tried = 0
    for i in range(n):
        m = lengths[i % len(lengths)]
        w = rng.choice(spk, m).tolist()
        for lv in framing.LEVELS:
            d = framing.DATA_LENGTH[lv].get(m)
            if d is None:
                continue
            c = framing.correction_symbols(lv, d)
            era = sorted(rng.choice(m, c, replace=False).tolist())
            tried += 1
            accepted += framing.decode_word(w, lv, era) is not None
    return dict(words=n, candidates=tried, accepted=accepted,
                bound=tried * framing.worst_candidate_bound())


def run_noise(bundle, minutes: float, seed: int) -> dict:
    from edge_runtime import Receiver

    rng = np.random.default_rng([seed, 405])
    loop = S.NoiseLoop(rng)
    rx = Receiver(bundle=bundle)
    valid = 0
    step = int(0.1 * SR)
    total = int(minutes * 60 * SR)
    for i in range(0, total, step):
        x = loop.read(min(step, total - i)) * np.float32(0.1)
        valid += sum(m.valid for m in rx.feed(x))
    valid += sum(m.valid for m in rx.flush())
    return dict(minutes=minutes, valid=valid, detections=rx.stats["detections"],
                invalid=rx.stats["invalid"])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="false_accept", description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=20_000, help="garbage transmissions (default 20000)")
    ap.add_argument("--noise-min", type=float, default=10.0, help="minutes of real noise alone (0: skip)")
    ap.add_argument("--words", type=int, default=200_000,
                    help="random token words decoded without audio (default 200000; 0: skip)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--models", default=None)
    ap.add_argument("--profile", choices=list(profiles.PROFILES), default=profiles.DEFAULT_PROFILE,
                    help="the speaking-rate profile the garbage is spoken at (its chip; default %(default)s); "
                         "the models must decode it")
    ap.add_argument("--expected", action="store_true",
                    help="every receiver also waits for one ACK (matched detection, edge_runtime.expect), "
                         "and a quarter of the garbage is that peer's ACKs of other seqs, 1-3 symbols wrong")
    ap.add_argument("--jobs", type=int, default=1,
                    help=f"processes for the garbage transmissions (default 1); with more than one, the "
                         f"garbage runs in shards of {SHARD} (other streams than --jobs 1, same statistics)")
    ap.add_argument("--json", metavar="FILE",
                    help="write the results as JSON; with --jobs > 1 it is also rewritten after every shard")
    a = ap.parse_args(argv)
    if a.jobs < 1:
        ap.error("--jobs must be at least 1")
    bundle = S.load_bundle(a.models)
    if a.profile not in bundle.profiles:
        ap.error(f"--profile {a.profile}: the models in {bundle.models_dir} decode {', '.join(bundle.profiles)} only")
    log = lambda s: print(s, end="", file=sys.stderr, flush=True)  # noqa: E731
    words = run_words(a.words, a.seed) if a.words > 0 else None
    if words:
        print(f"random words (no audio): {words['candidates']} candidate decodes at the worst erasure "
              f"count, {words['accepted']} accepted (bound {words['bound']:.1e} expected)", flush=True)
    if a.n <= 0:
        g = None
    elif a.jobs > 1:
        g = run_sharded(a.models, a.n, a.seed, a.jobs, a.expected, Path(a.json) if a.json else None, log=log,
                        profile=a.profile)
    else:
        g = run_garbage(bundle, a.n, a.seed, log=log, expected=a.expected, profile=a.profile)
    print(file=sys.stderr)
    noise = run_noise(bundle, a.noise_min, a.seed) if a.noise_min > 0 else None
    # one slot grid per chip length the bundle's profiles speak (as the Receiver reads them)
    bound = framing.false_accept_bound(slot_chips=len(profiles.chip_frames(bundle.profiles)))
    if g:
        _report(g, bound)
    if noise:
        print(f"real noise alone: {noise['minutes']:g} min, detections {noise['detections']}, "
              f"invalid {noise['invalid']}, valid {noise['valid']}")
    if a.json:
        Path(a.json).write_text(json.dumps(dict(profile=a.profile, words=words, garbage=g, noise=noise, bound=bound), indent=1))
    return 0


def _report(g: dict, bound: float) -> None:
    print(f"garbage transmissions: {g['n']} ({', '.join(f'{k} {v}' for k, v in g['by_kind'].items())}), "
          f"detections {g['detections']}, decodes {g['decodes']}, {g['wall_s']:.0f} s")
    print(f"  decoded back to the real segment they were made from (not wrong): {g['recovered']}")
    print(f"  wrong valid: {g['valid']} of {g['detections']} detections "
          f"(design bound {bound:.1e} per detection -> {bound * g['detections']:.1e} expected)")
    if "rival_ack" in g["by_kind"]:
        from edge_runtime import expect

        print(f"  expected-ACK matches (none was sent): {g['matched']} "
              f"(design bound {expect.false_match_bound(9):.1e} per detection)")
    if g["wrong"]:
        print("wrong valid texts: " + "; ".join(repr(t) for t in g["wrong"][:20]))


if __name__ == "__main__":
    sys.exit(main())
