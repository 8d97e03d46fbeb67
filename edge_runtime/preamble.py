"""Sync preamble: a linear chirp in front of every segment's tokens.

A transmission is  [lead silence][chirp][guard][token audio][tail silence].
The receiver finds the chirp and starts its ASR window right after the guard.
"""
from __future__ import annotations

from functools import lru_cache

import numpy as np

from .config import AUDIO, FRAME, AudioConfig, FrameConfig

CHIRP_AMPLITUDE = 0.8


@lru_cache(maxsize=4)
def chirp(frame: FrameConfig = FRAME, cfg: AudioConfig = AUDIO, drift: float = 0.0) -> np.ndarray:
    """The preamble waveform; `drift` returns the chirp as a receiver whose clock
    runs (1 + drift) times the transmitter's would see it."""
    sr = cfg.sample_rate
    dur = frame.preamble_s * (1.0 + drift)
    n = int(round(dur * sr))
    t = np.arange(n) / sr
    f0, f1 = frame.preamble_f0 / (1 + drift), frame.preamble_f1 / (1 + drift)
    phase = 2 * np.pi * (f0 * t + 0.5 * (f1 - f0) / dur * t**2)
    fade = int(0.005 * sr)
    w = np.ones(n)
    ramp = 0.5 - 0.5 * np.cos(np.pi * np.arange(fade) / fade)
    w[:fade], w[-fade:] = ramp, ramp[::-1]
    out = (CHIRP_AMPLITUDE * np.sin(phase) * w).astype(np.float32)
    out.setflags(write=False)
    return out


def message_offset(frame: FrameConfig = FRAME, cfg: AudioConfig = AUDIO) -> int:
    """Samples from the start of a transmission to its first token."""
    sr = cfg.sample_rate
    return int(round(frame.lead_s * sr)) + len(chirp(frame, cfg)) + int(round(frame.guard_s * sr))


def assemble(token_audio: np.ndarray, frame: FrameConfig = FRAME, cfg: AudioConfig = AUDIO) -> np.ndarray:
    """Wrap one segment's token audio with lead, chirp, guard and tail."""
    sr = cfg.sample_rate
    lead = np.zeros(int(round(frame.lead_s * sr)), np.float32)
    guard = np.zeros(int(round(frame.guard_s * sr)), np.float32)
    tail = np.zeros(int(round(frame.tail_s * sr)), np.float32)
    return np.concatenate([lead, chirp(frame, cfg), guard, np.asarray(token_audio, np.float32), tail])
