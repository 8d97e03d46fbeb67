"""Soak: an hour of real noise at 10 dB with 300 messages spread through it, fed
to the streaming Receiver (0.1 s chunks, as ``artoo-rx`` does) faster than real
time.

    python benchmarks/soak.py [--minutes 60] [--messages 300] [--snr 10] [--seed 0] [--models DIR]
    python -m benchmarks.soak --minutes 5 --messages 25      (the CI size)

The audio is generated on the fly in 2 s blocks and never held whole: real
noise (``realdata/noise``, the 12 recordings looped in shuffled order at unit
power, see ``benchmarks.streams.NoiseLoop``) at a level 10 dB below the mean
active power of the transmissions, plus the transmissions. The texts are a pool
of up to 50 from the held-out corpus split, cycled in a seeded order; one
sender speaks them all, and message k goes out with sequence number k (the
real Transmitter, as consecutive ``artoo-tx`` calls would), so the same text
twice in a row, where two cycles meet, is two messages that the receiver must
both deliver. A (text, seq mod 16) pair is synthesised once and reused.
Message k sits at a random place in its own slot of (duration / messages)
seconds, so the stream is mostly noise alone.

Figures (the issue's acceptance criteria):

* wrong valid: valid messages whose text is not the one sent there (target 0);
* received: sent messages received valid with identical text (target >= 99 %);
* RSS growth: resident memory (/proc/self/statm) at the end minus after the
  first minute of stream time (target <= 10 MB); sampled every minute;
* valid from noise alone: valid messages that start nowhere near a
  transmission (target 0).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if not __package__ and str(REPO) not in sys.path:  # run as a script (python benchmarks/x.py)
    sys.path.insert(0, str(REPO))

from benchmarks import streams as S  # noqa: E402
from edge_runtime import framing  # noqa: E402

SR = S.SR
BLOCK_S = 2.0
POOL = 50
TARGETS = dict(wrong_valid=0, received=0.99, rss_growth_mb=10.0, noise_valid=0)
_PAGE = os.sysconf("SC_PAGE_SIZE") if hasattr(os, "sysconf") else 4096


def rss_mb() -> float:
    """Resident set size of this process (MB, /proc/self/statm)."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * _PAGE / 1e6
    except OSError:   # not Linux: peak RSS instead
        import resource

        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e3


@dataclass
class Placed:
    start: int          # absolute sample of the transmission's first sample
    wav: np.ndarray
    text: str


def text_order(n_msgs: int, pool_size: int, rng: np.random.Generator) -> list[int]:
    """Pool indices of the n messages: the pool cycled, each cycle shuffled."""
    order: list[int] = []
    while len(order) < n_msgs:
        order += [int(i) for i in rng.permutation(pool_size)]
    return order[:n_msgs]


def schedule(n_msgs: int, seconds: float, msgs: list[tuple[str, np.ndarray, int]],
             rng: np.random.Generator, lead_s: float = S.FRAME.lead_s) -> tuple[list[Placed], list[S.Sent]]:
    """Message k (text, audio, samples to its tokens' end) at a random place
    inside slot k; ``lead_s``: the transmitter's lead silence (Transmitter.air_frame)."""
    slot = seconds / n_msgs
    placed, sent = [], []
    off = int(round(lead_s * SR))             # transmission start -> chirp start
    for k, (text, wav, end) in enumerate(msgs[:n_msgs]):
        dur = len(wav) / SR
        lo, hi = k * slot + 0.3, (k + 1) * slot - dur - 0.3
        t = lo if hi <= lo else float(rng.uniform(lo, hi))
        start = int(round(t * SR))
        placed.append(Placed(start, wav, text))
        sent.append(S.Sent(text, (start + off) / SR, (start + end) / SR))
    return placed, sent


def sequenced(tx: Any, texts: list[str], order: list[int]) -> list[tuple[str, np.ndarray, int]]:
    """One sender's messages in order, message k with sequence number k (or
    the next one its parity salting takes, as the Transmitter does); the audio
    of a (text, seq mod 16) pair is synthesised once."""
    cache: dict[tuple[int, int], tuple[np.ndarray, int, int]] = {}
    tail = int(round(tx.air_frame.tail_s * SR))
    out, seq = [], 0
    for i in order:
        key = (i, seq % framing.SEQ_MOD)
        if key not in cache:
            wav = tx.synthesize_ids(tx.encode(texts[i]), seq=seq)
            cache[key] = (wav, len(wav) - tail, tx.last_seq - seq)
        wav, end, salt = cache[key]
        out.append((texts[i], wav, end))
        seq += salt + 1
    return out


def run_soak(bundle: Any, minutes: float = 60.0, n_messages: int = 300, snr_db: float = 10.0,
             seed: int = 0, pool_size: int = POOL, chunk_s: float = S.CHUNK_S,
             log: Callable[[str], None] | None = None) -> dict:
    from exporter.channel import active_power

    from edge_runtime import Receiver, Transmitter

    seconds = float(minutes) * 60.0
    rng = np.random.default_rng([seed, 5_0_0_0])
    tx = Transmitter(bundle=bundle)
    texts = S.test_messages(min(pool_size, n_messages), seed)
    t0 = time.perf_counter()
    # Sequence numbers fixed by the message order, not the state file: the
    # audio does not depend on what else the machine sent before.
    msgs = sequenced(tx, texts, text_order(n_messages, len(texts), rng))
    synth_s = time.perf_counter() - t0
    p_sig = float(np.mean([active_power(w) for _, w, _ in msgs]))
    noise_gain = np.float32(np.sqrt(p_sig / 10 ** (snr_db / 10)))
    placed, sent = schedule(n_messages, seconds, msgs, rng, lead_s=tx.air_frame.lead_s)
    loop = S.NoiseLoop(rng)
    for rel in loop.files:   # load (and cache) every recording now, so the harness's
        S.load_noise(rel)    # own memory does not grow during the measurement

    rx = Receiver(bundle=bundle)
    got: list[S.Received] = []
    total = int(round(seconds * SR))
    block = int(BLOCK_S * SR)
    step = max(1, int(round(chunk_s * SR)))
    rss: list[tuple[float, float]] = [(0.0, rss_mb())]
    next_mark = 60 * SR
    nxt = 0                       # first placed message not yet wholly behind us
    t1 = time.perf_counter()
    for b0 in range(0, total, block):
        b1 = min(total, b0 + block)
        x = loop.read(b1 - b0) * noise_gain
        while nxt < len(placed) and placed[nxt].start + len(placed[nxt].wav) <= b0:
            nxt += 1
        j = nxt
        while j < len(placed) and placed[j].start < b1:
            p = placed[j]
            a, e = max(b0, p.start), min(b1, p.start + len(p.wav))
            if e > a:
                x[a - b0: e - b0] += p.wav[a - p.start: e - p.start]
            j += 1
        for i in range(0, len(x), step):
            msgs = rx.feed(x[i: i + step])
            if msgs:
                got += [S.Received.of(m, rx.time_s) for m in msgs]
            if rx._end >= next_mark:
                rss.append((rx.time_s, rss_mb()))
                next_mark += 60 * SR
        if log and (b1 // block) % int(round(360 / BLOCK_S)) == 0:
            log(f"  {b1 / SR / 60:5.1f} min: {sum(r.valid for r in got)} valid, "
                f"RSS {rss_mb():.1f} MB, {time.perf_counter() - t1:.0f} s")
    got += [S.Received.of(m, rx.time_s) for m in rx.flush()]
    rx_wall = time.perf_counter() - t1
    rss.append((rx.time_s, rss_mb()))

    sc = S.score(sent, got)
    near = [(s.chirp_s - S.MATCH_TOL_S, s.end_s + S.MATCH_TOL_S) for s in sent]
    noise_valid = [r for r in got if r.valid
                   and not any(a <= r.start_s <= b for a, b in near)]
    wrong_here = sc.wrong_valid + sc.misplaced
    rss_1 = next((v for t, v in rss if t >= 60.0), rss[-1][1])
    res = dict(
        minutes=minutes, messages=n_messages, snr_db=snr_db, seed=seed, pool=len(texts),
        stream_s=seconds, synth_s=synth_s, rx_wall_s=rx_wall, rtf=rx_wall / seconds,
        received=sc.em, received_rate=sc.em_rate, wrong_valid=wrong_here,
        duplicates=sc.duplicates, invalid=sc.invalid, noise_valid=len(noise_valid),
        noise_valid_texts=[r.text for r in noise_valid], wrong_texts=sc.wrong,
        missed=sc.missed, rss_start_mb=rss[0][1], rss_1min_mb=rss_1, rss_end_mb=rss[-1][1],
        rss_growth_mb=rss[-1][1] - rss_1, rss_max_mb=max(v for _, v in rss),
        rss_trace=[(round(t, 1), round(v, 2)) for t, v in rss], stats=dict(rx.stats),
        noise_files=sorted(loop.used),
        latency_p50_s=sc.latency(50), latency_p95_s=sc.latency(95))
    res["passed"] = passed(res)
    return res


def passed(res: dict) -> dict[str, bool]:
    return dict(wrong_valid=res["wrong_valid"] <= TARGETS["wrong_valid"],
                received=res["received_rate"] >= TARGETS["received"],
                rss_growth=res["rss_growth_mb"] <= TARGETS["rss_growth_mb"],
                noise_valid=res["noise_valid"] <= TARGETS["noise_valid"])


def format_report(res: dict) -> str:
    ok = res["passed"]
    pf = lambda b: "PASS" if b else "MISS"  # noqa: E731
    recv = f"{res['received']}/{res['messages']} {100 * res['received_rate']:.1f}%"
    growth = f"{res['rss_growth_mb']:+.2f} MB"
    lines = [
        f"Artoo soak: {res['minutes']:g} min of real noise at {res['snr_db']:g} dB, "
        f"{res['messages']} messages ({res['pool']} distinct), seed {res['seed']}",
        f"  decoded in {res['rx_wall_s']:.0f} s (RTF {res['rtf']:.4f}); synthesis {res['synth_s']:.1f} s; "
        f"latency p50 {res['latency_p50_s'] or 0:.2f} s, p95 {res['latency_p95_s'] or 0:.2f} s",
        f"  {'figure':<34} {'target':>10} {'measured':>14}",
        f"  {'wrong messages reported valid':<34} {'0':>10} {res['wrong_valid']:>14}  {pf(ok['wrong_valid'])}",
        f"  {'messages received (valid, exact)':<34} {'>= 99%':>10} {recv:>14}  {pf(ok['received'])}",
        f"  {'RSS growth, minute 1 -> end':<34} {'<= 10 MB':>10} {growth:>14}  {pf(ok['rss_growth'])}"
        f"   ({res['rss_1min_mb']:.1f} -> {res['rss_end_mb']:.1f} MB, max {res['rss_max_mb']:.1f})",
        f"  {'valid messages from noise alone':<34} {'0':>10} {res['noise_valid']:>14}  {pf(ok['noise_valid'])}",
        f"  duplicates {res['duplicates']}, invalid detections {res['invalid']}, "
        f"receiver stats {json.dumps(res['stats'])}",
    ]
    if res["missed"]:
        lines.append(f"  missed: {res['missed'][:10]}")
    if res["wrong_texts"] or res["noise_valid_texts"]:
        lines.append(f"  wrong: {res['wrong_texts'][:10]} noise: {res['noise_valid_texts'][:10]}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="soak", description=__doc__.split("\n\n")[0])
    ap.add_argument("--minutes", type=float, default=60.0)
    ap.add_argument("--messages", type=int, default=300)
    ap.add_argument("--snr", type=float, default=10.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--models", default=None)
    ap.add_argument("--json", metavar="FILE")
    ap.add_argument("-q", "--quiet", action="store_true")
    a = ap.parse_args(argv)
    bundle = S.load_bundle(a.models)
    log = None if a.quiet else (lambda s: print(s, file=sys.stderr, flush=True))
    res = run_soak(bundle, a.minutes, a.messages, a.snr, a.seed, log=log)
    print(format_report(res))
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=1))
    return 0 if all(res["passed"].values()) else 1


if __name__ == "__main__":
    sys.exit(main())
