"""What a run does: messages per cell (full or --quick, or --n for all) and
the jobs, one per (experiment, system, condition) with its messages."""
from __future__ import annotations

import argparse
from dataclasses import dataclass

from edge_runtime import vocab

from . import realdata
from .conditions import E1_CONDS, E2_CONDS, E3_COND, E6_BASE, Cond, room_conds, snr_cond
from .messages import length_message, message_set
from .registry import ALL_SYSTEMS, GGWAVE_MAX_CHARS, MAIN_ROWS, REAL_LINK_ROWS

EXPERIMENTS = (1, 2, 3, 4, 5, 6, 7, 8)

# Messages per cell: {mode: {count group: {experiment: n}}}. e4 is per length.
COUNTS: dict[str, dict[str, dict[str, int]]] = {
    "full": {
        "artoo": {"e1": 100, "e2": 100, "e3": 200, "e4": 5, "e5": 100, "e6": 100},
        "untrained": {"e1": 50, "e2": 50, "e3": 200, "e4": 2, "e5": 50, "e6": 50},
        "ggwave": {"e1": 100, "e2": 100, "e3": 200, "e4": 5},
        "whisper": {"e1": 30, "e2": 30, "e3": 50, "e4": 2},
    },
    "quick": {
        "artoo": {"e1": 8, "e2": 8, "e3": 16, "e4": 1, "e5": 8, "e6": 8},
        "untrained": {"e1": 4, "e2": 4, "e3": 16, "e4": 1, "e5": 4, "e6": 4},
        "ggwave": {"e1": 8, "e2": 8, "e3": 16, "e4": 1},
        "whisper": {"e1": 2, "e2": 2, "e3": 4, "e4": 1},
    },
}
# Whisper in --quick runs these cells only (the rest show "n/r").
QUICK_WHISPER = {"e1": {"mixed_0", "mixed_5", "clean"}, "e2": {"white_5", "real_5"}, "e4": {5, 40, 200}}
# Untrained TTS_WAV has ~100% CER everywhere; its long messages are costly (Griffin-Lim).
UNTRAINED_MAX_LEN = {"quick": 100, "full": 1000}
ABLATION_ROWS = ("artoo_ps_wav", "ps_detached", "artoo_tts_mel", "artoo_tts_wav", "detached_tts_mel", "detached_tts_wav")


@dataclass
class Job:
    exp: str
    system: str
    cond: Cond
    msgs: list[tuple[str, list[int]]]   # (message key, ids)
    cell: str = ""                      # column key in the results (default: cond.name)


def counts_for(mode: str, n_override: int | None) -> dict[str, dict[str, int]]:
    """Messages per cell, {count group: {experiment: n}}; --n replaces every n."""
    c = {g: dict(v) for g, v in COUNTS[mode].items()}
    if n_override is not None:
        for g in c:
            for e in c[g]:
                c[g][e] = int(n_override)
    return c


def plan(a: argparse.Namespace, systems: dict, counts: dict, exps: set[int], lengths: list[int]) -> tuple[list[Job], dict]:
    """The jobs of a run, and the messages as text for results.json. Message
    keys: "A:i" (experiments 1-3, 5, 6) and "L<length>:j" (experiment 4)."""
    mode = "quick" if a.quick else "full"
    n_a = max(counts[g][e] for g in counts for e in counts[g] if e != "e4")
    msgs = message_set(n_a, a.seed)
    A = [(f"A:{i}", m) for i, m in enumerate(msgs)]
    pool = message_set(10**6, a.seed)
    n4 = max(counts[g]["e4"] for g in counts)
    L = {length: [(f"L{length}:{j}", length_message(pool, length, j, a.seed)) for j in range(n4)] for length in lengths}
    real = realdata.current()
    jobs: list[Job] = []

    def n_of(key, e):
        return counts[ALL_SYSTEMS[key][2]].get(e, 0)

    def whisper_skip(key, e, cell) -> bool:
        return key == "whisper_tiny" and a.quick and a.n is None and e in QUICK_WHISPER and cell not in QUICK_WHISPER[e]

    main = [k for k in MAIN_ROWS if k in systems]
    links = [k for k in REAL_LINK_ROWS if k in systems]
    if 1 in exps or 8 in exps:
        for key in main + links:
            for c in E1_CONDS:
                if not whisper_skip(key, "e1", c.name):
                    jobs.append(Job("e1", key, c, A[: n_of(key, "e1")]))
    if 2 in exps:
        for key in main:
            for c in E2_CONDS:
                if c.noise == "real" and not real.noise:
                    continue
                if not whisper_skip(key, "e2", c.name):
                    jobs.append(Job("e2", key, c, A[: n_of(key, "e2")]))
    if 3 in exps or 7 in exps:
        for key in main + links:
            jobs.append(Job("e3", key, E3_COND, A[: n_of(key, "e3")]))
    if 4 in exps:
        for key in main:
            for length in lengths:
                if key.startswith("ggwave") and length > GGWAVE_MAX_CHARS:
                    continue
                if key == "artoo_untrained" and length > UNTRAINED_MAX_LEN[mode] and a.n is None:
                    continue
                if whisper_skip(key, "e4", length):
                    continue
                jobs.append(Job("e4", key, E3_COND, L[length][: n_of(key, "e4")], str(length)))
    if 5 in exps:
        for key in ABLATION_ROWS:
            if key in systems:
                jobs.append(Job("e5", key, snr_cond(None), A[: n_of(key, "e5")]))
    if 6 in exps:
        e6_conds = E6_BASE + room_conds(real.rir)
        for key in ("artoo_tts_wav", "artoo_ps_wav"):
            if key in systems:
                for c in e6_conds:
                    jobs.append(Job("e6", key, c, A[: n_of(key, "e6")]))
    messages = {"A": [vocab.decode(m) for _, m in A], "lengths": {str(k): [vocab.decode(m) for _, m in v] for k, v in L.items()}}
    return jobs, messages
