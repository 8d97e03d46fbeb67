"""Procedural synthesizer (PS): a deterministic 60 ms, 3-tone chip per token.

Frequency plan (the paper fixes only the commands' first tone):

* Robot commands (ids 84-127, i = id - 84): f1 = 300 + (i * phi * 83) mod 3500 Hz,
  the paper's golden-ratio spacing.
* Every tone that is not such an f1 sits on the centre of a mel bin of the
  receiver's 40-bin front end, on a grid of every other bin between 300 Hz and
  3.6 kHz. 128 tokens spread over 3.5 kHz are ~27 Hz apart, far finer than a
  mel bin (50-400 Hz), so tokens are told apart by *which bins* light up, not
  by fine frequency. Each token gets a distinct triple of bins; triples are
  assigned greedily so that the nearest other token differs in as many bins as
  possible, and tones of one token are at least 4 bins apart (2% clock drift
  moves a tone by < 0.3 bin, so it stays in its bin).
* blank and pad are silence.

Amplitudes 0.40/0.30/0.20 (peak <= 0.9), phases fixed per token, 5 ms
raised-cosine fades.
"""
from __future__ import annotations

import itertools
from functools import lru_cache

import numpy as np

from .config import AUDIO, AudioConfig
from .mel import hz_to_mel, mel_centers_hz
from .vocab import BLANK, FIRST_COMMAND, PAD, VOCAB_SIZE

PHI = (1 + 5**0.5) / 2
AMPLITUDES = (0.40, 0.30, 0.20)
GRID_LO_HZ, GRID_HI_HZ = 300.0, 3600.0
MIN_TONE_GAP_BINS = 4


def command_f1(token_id: int) -> float:
    i = token_id - FIRST_COMMAND
    return 300.0 + (i * PHI * 83.0) % 3500.0


def _nearest_bin(f: float, cfg: AudioConfig) -> int:
    centers = mel_centers_hz(cfg)
    return int(np.argmin(np.abs(hz_to_mel(centers) - hz_to_mel(f))))


@lru_cache(maxsize=2)
def frequency_plan(cfg: AudioConfig = AUDIO) -> np.ndarray:
    """(VOCAB_SIZE, 3) tone frequencies in Hz; zeros for silent tokens."""
    centers = mel_centers_hz(cfg)
    in_band = [b for b, f in enumerate(centers) if GRID_LO_HZ <= f <= GRID_HI_HZ]
    grid = in_band[::2]
    plan = np.zeros((VOCAB_SIZE, 3), dtype=np.float64)
    used: list[frozenset[int]] = []

    def ok(bins: tuple[int, ...]) -> bool:
        s = sorted(bins)
        return all(b - a >= MIN_TONE_GAP_BINS for a, b in zip(s, s[1:]))

    def pick(cands: list[tuple[int, ...]]) -> tuple[int, ...]:
        best, best_key = None, None
        for c in cands:
            fc = frozenset(c)
            if fc in used:
                continue
            dists = [3 - len(fc & u) for u in used] or [3]
            dmin = min(dists)
            key = (dmin, -dists.count(dmin))
            if best_key is None or key > best_key:
                best, best_key = c, key
        assert best is not None, "frequency plan ran out of distinct triples"
        return best

    # Commands first, because their first tone is fixed by the paper.
    for tid in range(FIRST_COMMAND, VOCAB_SIZE):
        f1 = command_f1(tid)
        b1 = _nearest_bin(f1, cfg)
        cands = [(b1, a, b) for a, b in itertools.combinations(grid, 2) if ok((b1, a, b))]
        _, a, b = pick(cands)
        used.append(frozenset((b1, a, b)))
        plan[tid] = (f1, centers[a], centers[b])
    triples = [c for c in itertools.combinations(grid, 3) if ok(c)]
    for tid in range(FIRST_COMMAND):
        if tid in (BLANK, PAD):
            continue
        c = pick(triples)
        used.append(frozenset(c))
        # Rotate which bin gets the loudest tone so amplitude patterns differ too.
        r = tid % 3
        c = c[r:] + c[:r]
        plan[tid] = [centers[b] for b in c]
    plan.setflags(write=False)
    return plan


@lru_cache(maxsize=2)
def _chip_table(cfg: AudioConfig = AUDIO) -> np.ndarray:
    """(VOCAB_SIZE, chip_samples) float32: every token's chip, precomputed."""
    n, fade = cfg.chip_samples, cfg.fade_samples
    t = np.arange(n) / cfg.sample_rate
    w = np.ones(n)
    ramp = 0.5 - 0.5 * np.cos(np.pi * np.arange(fade) / fade)
    w[:fade], w[-fade:] = ramp, ramp[::-1]
    plan = frequency_plan(cfg)
    table = np.zeros((VOCAB_SIZE, n), dtype=np.float32)
    for tid in range(VOCAB_SIZE):
        if not plan[tid].any():
            continue
        s = np.zeros(n)
        for k, (f, a) in enumerate(zip(plan[tid], AMPLITUDES)):
            phase = (tid * (k + 1) * PHI) % 1.0 * 2 * np.pi
            s += a * np.sin(2 * np.pi * f * t + phase)
        table[tid] = s * w
    table.setflags(write=False)
    return table


def synthesize(ids: list[int] | np.ndarray, cfg: AudioConfig = AUDIO) -> np.ndarray:
    """Token ids -> PS waveform (len(ids) * 960 samples, float32)."""
    ids = np.asarray(ids, dtype=np.int64)
    if ids.size == 0:
        return np.zeros(0, dtype=np.float32)
    if ids.min() < 0 or ids.max() >= VOCAB_SIZE:
        raise ValueError("token id out of range")
    return _chip_table(cfg)[ids].reshape(-1).copy()
