"""Reliable delivery on a shared air, simulated in-process with the link's own
rules (edge_runtime.link.LinkCore, the real Transmitter and Receiver).

    python benchmarks/bench_link.py                      # every scenario, default noise
    python benchmarks/bench_link.py --snr-db -7 --json out.json
    python benchmarks/bench_link.py --scenario quiet

The air is one 16 kHz timeline: every robot's playback is added into it at
the moment its LinkCore asks to talk, mixed (white + pink + brown) noise is
added at ``--snr-db`` under the transmissions' active power, and every robot
hears all of it, its own voice included, in 20 ms steps. A transmission whose
lead silence overlaps another robot's audible start is aborted by its robot
(yield), as LinkCore allows. Scenarios:

* ``single``: every robot sends its messages once (no ACK, no retry): the
  single-shot delivery rate that sets the noise level (target ~70%);
* ``reliable``: 3 robots, each sends ``--per-pair`` messages to each other
  robot with --reliable (stop and wait, up to 4 tries), listen-before-talk on;
* ``quiet``: one robot sends 10-symbol messages to another on a quiet air,
  3 s apart: time to acknowledgement against one transmission's air time.

Payloads: half uniformly random (exporter.corpus.random_payload), half from
the held-out corpus split, on seeds the fine-tune never drew. Figures: acknowledged
within 4 tries, delivered more than once, out of order per sender,
acknowledged but not delivered, wrong-valid (a delivery that was never sent),
p50/p95 latency, the tries histogram, and collisions (two robots audible at
once), counted over all transmissions (data and ACKs).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if not __package__ and str(REPO) not in sys.path:  # run as a script (python benchmarks/x.py)
    sys.path.insert(0, str(REPO))

from benchmarks.streams import load_bundle, test_payloads  # noqa: E402
from edge_runtime import framing, vocab  # noqa: E402
from edge_runtime.config import AUDIO, FRAME  # noqa: E402
from edge_runtime.link import LinkCore, LinkTiming  # noqa: E402
from edge_runtime.receiver import Receiver  # noqa: E402
from edge_runtime.seqstate import SeqStore  # noqa: E402
from edge_runtime.transmitter import Transmitter  # noqa: E402

SR = AUDIO.sample_rate
STEP = 320                      # 20 ms: the simulated audio callback
LEAD = int(round(FRAME.lead_s * SR))


@dataclass
class OnAir:
    robot: int
    start: int                  # sample where playback starts (lead silence first)
    audio: np.ndarray
    kind: str
    tr: Any
    aborted: bool = False

    @property
    def lead(self) -> int:
        """Samples of lead silence (the profile's: fast speaks 50 ms)."""
        return int(round(self.tr.abortable_s * SR)) if self.tr is not None else LEAD

    @property
    def audible(self) -> tuple[int, int]:
        # the tail silence is the profile's (fast speaks 80 ms): end at the last sound
        nz = np.flatnonzero(self.audio)
        end = int(nz[-1]) + 1 if len(nz) else len(self.audio)
        return self.start + self.lead, self.start + end


class Air:
    """The shared timeline: noise plus every robot's playback."""

    def __init__(self, seconds: float, noise_rms: float, seed: int) -> None:
        from exporter import channel as ch

        rng = np.random.default_rng([seed, 4242])
        n = int(seconds * SR)
        self.noise = (ch.colored_noise(n, "mixed", rng) * np.float32(noise_rms)
                      if noise_rms > 0 else np.zeros(n, np.float32))
        self.on_air: list[OnAir] = []

    def chunk(self, a: int, b: int) -> np.ndarray:
        x = self.noise[a:b].copy()
        for o in self.on_air:
            if o.aborted or o.start >= b or o.start + len(o.audio) <= a:
                continue
            lo, hi = max(a, o.start), min(b, o.start + len(o.audio))
            x[lo - a: hi - a] += o.audio[lo - o.start: hi - o.start]
        return x


@dataclass
class Robot:
    id: int
    core: LinkCore
    plan: list[tuple[int, list[int]]]          # (to, payload ids) still to send
    reliable: bool
    current: Any = None
    gap_s: float = 0.0                          # the application waits this long between messages
    next_at: float = 0.0
    sent: list[Any] = field(default_factory=list)
    got: list[tuple[float, Any]] = field(default_factory=list)
    lead_check: OnAir | None = None


def make_robot(rid: int, bundle: Any, plan: list, reliable: bool, seed: int,
               timing: LinkTiming, ack_fec: int = framing.DEFAULT_LEVEL) -> Robot:
    tx = Transmitter(bundle=bundle, sender=rid, seq_store=SeqStore(persist=False, start=100 * rid))
    rx = Receiver(bundle=bundle, my_id=rid)
    core = LinkCore(tx, rx, ack=reliable, retries=3 if reliable else 0, timing=timing,
                    seed=seed * 1000 + rid, ack_fec=ack_fec)
    return Robot(rid, core, list(plan), reliable)


def noise_rms_for(bundle: Any, snr_db: float | None) -> float:
    """Noise RMS so that ``snr_db`` holds against a typical transmission's active power."""
    if snr_db is None:
        return 0.0
    from exporter import channel as ch

    tx = Transmitter(bundle=bundle, seq_store=SeqStore(persist=False))
    wav = tx.synthesize_ids(vocab.encode("<GOTO> bay 3 ok"), seq=0)
    return float(np.sqrt(ch.active_power(wav) / 10 ** (snr_db / 10)))


def simulate(robots: list[Robot], air: Air, max_s: float, progress: bool = True) -> float:
    n_max = len(air.noise) - STEP
    t = 0
    last_print = 0.0
    wall0 = time.perf_counter()
    while t < n_max:
        chunk = air.chunk(t, t + STEP)
        for r in robots:
            for m in r.core.hear(chunk):
                r.got.append((t / SR, m))
        t += STEP
        for r in robots:
            # yield: our transmission is still in its lead silence and someone began
            lc = r.lead_check
            if lc is not None:
                if r.core.busy():           # the next chunk is still lead silence: stop
                    lc.aborted = True
                    r.core.abort(lc.tr)
                    r.lead_check = None
                elif t + STEP >= lc.start + lc.lead:
                    r.lead_check = None
            if r.current is None or r.current.finished:
                if r.current is not None:
                    r.sent.append(r.current)
                    r.current = None
                    r.next_at = t / SR + r.gap_s
                if r.plan and t / SR >= r.next_at:
                    to, ids = r.plan.pop(0)
                    r.current = r.core.submit(ids, to=to, reliable=r.reliable)
            tr = r.core.next_transmission()
            if tr is not None:
                o = OnAir(r.id, t, tr.audio, tr.kind, tr)
                air.on_air.append(o)
                r.lead_check = o
        done = all(r.current is None and not r.plan and not r.core.pending() for r in robots)
        if done:
            break
        if progress and t / SR - last_print >= 10.0:
            last_print = t / SR
            left = sum(len(r.plan) + (r.current is not None) for r in robots)
            print(f"\r[sim] {t / SR:6.0f} s of air, {left} message(s) left, "
                  f"{time.perf_counter() - wall0:.0f} s wall", end="", file=sys.stderr, flush=True)
        if t / SR > max_s:
            break
    if progress:
        print(file=sys.stderr)
    for r in robots:
        if r.current is not None:
            r.sent.append(r.current)
            r.current = None
    return t / SR


def collisions(air: Air) -> tuple[int, int, dict[str, int]]:
    """(transmissions audible while another robot's was, all transmissions,
    overlapping pairs by kind and by how far apart they started: 'same slot'
    under 0.1 s, a slot length, else 'late': one robot started into a frame
    it had not sensed)."""
    txs = [o for o in air.on_air if not o.aborted]
    hit = 0
    kinds: Counter = Counter()
    for i, o in enumerate(txs):
        a0, a1 = o.audible
        others = [p for p in txs if p is not o and p.robot != o.robot
                  and p.audible[0] < a1 and a0 < p.audible[1]]
        hit += bool(others)
        for p in others:
            if p.start > o.start or (p.start == o.start and id(p) > id(o)):
                gap = (p.start - o.start) / SR
                kinds[f"{o.kind}-{p.kind} {'same slot' if gap < 0.1 else 'late'}"] += 1
    return hit, len(txs), dict(sorted(kinds.items()))


def score(robots: list[Robot], air: Air, sim_s: float) -> dict:
    sent_ids = {}                       # (sender, seq%16, ids) -> Outgoing
    order: dict[tuple[int, int], list[tuple[int, ...]]] = {}
    for r in robots:
        for k, o in enumerate(r.sent):
            sent_ids.setdefault((r.id, o.seq % framing.SEQ_MOD, tuple(o.ids)), []).append(o)
            order.setdefault((r.id, o.to), []).append(tuple(o.ids))
    dup = wrong = ooo = 0
    delivered: set[tuple[int, int, int, tuple]] = set()
    for r in robots:
        seen = Counter()
        last_idx: dict[int, int] = {}
        for _, m in r.got:
            if m.dest != r.id:
                continue                 # broadcasts are not part of these runs
            key = (m.sender, m.seq % framing.SEQ_MOD, tuple(m.tokens))
            if key not in sent_ids:
                wrong += 1
                continue
            seen[key] += 1
            delivered.add((m.sender, r.id, m.seq % framing.SEQ_MOD, tuple(m.tokens)))
            seq_list = order.get((m.sender, r.id), [])
            idx = seq_list.index(tuple(m.tokens)) if tuple(m.tokens) in seq_list else -1
            if idx <= last_idx.get(m.sender, -1):
                ooo += 1 if seen[key] == 1 else 0
            last_idx[m.sender] = max(idx, last_idx.get(m.sender, -1))
        dup += sum(c - 1 for c in seen.values() if c > 1)
    outs = [o for r in robots for o in r.sent]
    acked = [o for o in outs if o.state == "acknowledged"]
    def was_delivered(sender: int, o: Any) -> bool:
        return (sender, o.to, o.seq % framing.SEQ_MOD, tuple(o.ids)) in delivered

    acked_not_delivered = sum(not was_delivered(r.id, o) for r in robots for o in r.sent
                              if o.state == "acknowledged")
    delivered_first = sum(was_delivered(r.id, o) for r in robots for o in r.sent)
    lat = np.array([o.latency_s for o in acked], float)
    coll, ntx, coll_kinds = collisions(air)
    link_stats: Counter = Counter()
    for r in robots:
        link_stats.update(r.core.stats)
    # where the unacknowledged ones went: by segment count, delivered or not
    missed: Counter = Counter()
    for r in robots:
        for o in r.sent:
            if o.reliable and o.state != "acknowledged":
                n_seg = len(framing.frame_message(o.ids, 0).segments)
                missed[f"{n_seg} seg, {'delivered' if was_delivered(r.id, o) else 'lost'}"] += 1
    tries = Counter(o.tries for o in acked)
    return dict(
        messages=len(outs), acknowledged=len(acked), delivered=delivered_first,
        ack_rate=len(acked) / max(1, len(outs)), delivery_rate=delivered_first / max(1, len(outs)),
        delivered_more_than_once=dup, out_of_order=ooo, acked_not_delivered=acked_not_delivered,
        wrong_valid=wrong,
        latency_p50_s=float(np.median(lat)) if lat.size else None,
        latency_p95_s=float(np.percentile(lat, 95)) if lat.size else None,
        tries_histogram={int(k): int(v) for k, v in sorted(tries.items())},
        failed=sum(o.state == "failed" for o in outs),
        # tries the given-up messages made: fewer than 4 means the retry span, not the retry count, ended them
        failed_tries={int(k): int(v) for k, v in sorted(Counter(o.tries for o in outs if o.state == "failed").items())},
        transmissions=ntx, collisions=coll, collision_rate=coll / max(1, ntx),
        collision_pairs=coll_kinds, link_stats=dict(link_stats),
        unacknowledged=dict(sorted(missed.items())),
        aborted=sum(r.core.stats["aborted"] for r in robots),
        data_tx=sum(r.core.stats["data_tx"] for r in robots),
        ack_tx=sum(r.core.stats["ack_tx"] for r in robots),
        sim_air_s=sim_s)


def plans(n_robots: int, per_pair: int, seed: int) -> dict[int, list[tuple[int, list[int]]]]:
    ids = list(range(1, n_robots + 1))
    pay = test_payloads(n_robots * (n_robots - 1) * per_pair, seed=seed + 500, random_frac=0.5)
    out: dict[int, list] = {i: [] for i in ids}
    k = 0
    for rnd in range(per_pair):
        for i in ids:
            for j in ids:
                if j != i:
                    out[i].append((j, pay[k]))
                    k += 1
    return out                # each robot alternates between the others


def run(scenario: str, bundle: Any, snr_db: float | None, per_pair: int, seed: int,
        timing: LinkTiming, progress: bool = True, ack_fec: int = framing.DEFAULT_LEVEL) -> dict:
    rms = noise_rms_for(bundle, snr_db)
    if scenario == "quiet":
        from exporter.corpus import random_payload

        rng = np.random.default_rng([seed, 10])
        msgs = []
        while len(msgs) < 10:
            p = random_payload(rng)
            if len(p) == 10:
                msgs.append((2, p))
        robots = [make_robot(1, bundle, msgs, True, seed, timing, ack_fec),
                  make_robot(2, bundle, [], True, seed, timing, ack_fec)]
        robots[0].gap_s = 3.0     # a command now and then: the air is idle when each is sent
        air = Air(150.0, 0.0, seed)
        sim_s = simulate(robots, air, 140.0, progress)
        res = score(robots, air, sim_s)
        one = [len(o.audio) / SR for o in robots[0].sent]
        res["one_transmission_s"] = float(np.median(one))
        res["latency_over_air"] = (res["latency_p50_s"] or float("nan")) / res["one_transmission_s"]
    else:
        reliable = scenario == "reliable"
        pl = plans(3, per_pair, seed)
        robots = [make_robot(i, bundle, pl[i], reliable, seed, timing, ack_fec) for i in pl]
        n = sum(len(p) for p in pl.values())
        air = Air(60.0 + 20.0 * n, rms, seed)
        sim_s = simulate(robots, air, 60.0 + 20.0 * n - 5, progress)
        res = score(robots, air, sim_s)
    res.update(scenario=scenario, snr_db=snr_db if scenario != "quiet" else None)
    return res


def format_result(r: dict) -> str:
    lines = [f"## {r['scenario']}" + (f" (mixed noise {r['snr_db']:g} dB)" if r.get("snr_db") is not None else " (quiet air)")]
    lines.append(f"messages {r['messages']}, acknowledged {r['acknowledged']} ({r['ack_rate']:.1%}), "
                 f"delivered {r['delivered']} ({r['delivery_rate']:.1%}), failed {r['failed']}")
    lines.append(f"delivered more than once {r['delivered_more_than_once']}, out of order "
                 f"{r['out_of_order']}, acknowledged but not delivered {r['acked_not_delivered']}, "
                 f"wrong-valid {r['wrong_valid']}")
    if r["latency_p50_s"] is not None:
        lines.append(f"time to ACK p50 {r['latency_p50_s']:.2f} s, p95 {r['latency_p95_s']:.2f} s; "
                     f"tries {r['tries_histogram']}")
    if "one_transmission_s" in r:
        lines.append(f"one transmission {r['one_transmission_s']:.2f} s on the air: p50 time to ACK = "
                     f"{r['latency_over_air']:.2f}x (target <= 2x)")
    lines.append(f"transmissions {r['transmissions']} (data {r['data_tx']}, ACK {r['ack_tx']}), "
                 f"collisions {r['collisions']} ({r['collision_rate']:.1%}), yielded {r['aborted']}; "
                 f"{r['sim_air_s']:.0f} s of air")
    if r.get("unacknowledged"):
        lines.append("not acknowledged: " + ", ".join(f"{k} {v}" for k, v in r["unacknowledged"].items()))
    if r.get("collision_pairs"):
        lines.append("overlapping pairs (first-second, start gap): " + ", ".join(
            f"{k} {v}" for k, v in r["collision_pairs"].items()))
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                epilog=__doc__.split("\n", 1)[1],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenario", choices=("single", "reliable", "quiet", "all"), default="all")
    p.add_argument("--snr-db", type=float, default=-7.5,
                   help="mixed noise under the transmissions' active power (default -7.5: single-shot delivery about 70%%)")
    p.add_argument("--per-pair", type=int, default=10, help="messages per ordered robot pair (default 10)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--models", default=None)
    p.add_argument("--ack-fec", type=int, choices=framing.LEVELS, default=framing.DEFAULT_LEVEL,
                   help=f"FEC level of the ACK frames (default {framing.DEFAULT_LEVEL}, LinkCore's)")
    p.add_argument("--json", metavar="FILE")
    a = p.parse_args(argv)
    bundle = load_bundle(a.models)
    timing = LinkTiming()
    scen = ("single", "reliable", "quiet") if a.scenario == "all" else (a.scenario,)
    out = []
    for s in scen:
        t0 = time.perf_counter()
        r = run(s, bundle, a.snr_db, a.per_pair, a.seed, timing, ack_fec=a.ack_fec)
        r["ack_fec"] = a.ack_fec
        r["wall_s"] = time.perf_counter() - t0
        # a few decisions at -7.5 dB flip with the thread count: runs compare only under the same
        r["omp_num_threads"] = os.environ.get("OMP_NUM_THREADS")
        print(format_result(r), flush=True)
        out.append(r)
    if a.json:
        Path(a.json).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
