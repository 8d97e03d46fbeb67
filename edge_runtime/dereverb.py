"""Late-reverberation suppression of a received window before the ASR.

In a long reverberant tail (a hall, a stairwell) every chip rings on into the
next few tokens, and the ASR, trained on moderate rooms, misreads them. The
receiver measures how much of a window is tail: per mel band, over the frames
with signal, how high the quiet ones stand over the noise floor (heard before
the chirp) against the loud ones. In a dry or moderately reverberant room the
quiet frames are the noise floor; under a long tail they are the tail. Past LATE_RATIO_GATE the
window's mel power has the late part of an exponential tail subtracted
(Lebart's spectral subtraction: the tail predicted from the window's own
past frames, with a floor). Below the gate nothing changes.
"""
from __future__ import annotations

import numpy as np

from .config import AUDIO, AudioConfig
from .mel import mel_centers_hz

BAND_HZ = (300.0, 4000.0)
QUIET_PCT, LOUD_PCT = 30, 90
# Set on synthetic streams (design seed 7, the receiver's own windows): the
# ratio is 0.12-0.15 (10th-90th percentile) under a diffuse RT60 2.5 s tail at
# 0 dB direct-to-reverberant ratio, and at most 0.09 (90th percentile; 0.10 and
# 0.14 the highest) in simulated shoebox rooms at 1 m and 3 m (RT60
# 0.3-0.8 s); clean audio ~0.01, mixed noise 0. On those streams (60 messages
# each) RT60 2.5 s goes from 46 to 60 delivered, the rooms stay at 58 and 51.
LATE_RATIO_GATE = 0.11
RT60_S = 1.5          # the tail subtracted (a long one: shorter tails do not pass the gate)
LATE_AFTER_S = 0.05   # reflections earlier than this are left to the ASR
FLOOR = 0.1           # never below this share of the frame's power


def late_ratio(mel_power: np.ndarray, noise: np.ndarray | None = None, cfg: AudioConfig = AUDIO) -> float:
    """Median over the bands in BAND_HZ of (quiet - noise) / (loud - noise),
    quiet and loud the QUIET_PCT and LOUD_PCT percentiles of a band's frames."""
    m = np.asarray(mel_power, np.float64)
    if m.shape[0] < 10:
        return 0.0
    fc = mel_centers_hz(cfg)
    sel = (fc >= BAND_HZ[0]) & (fc <= BAND_HZ[1])
    e = m.sum(axis=1)
    m = m[e >= 0.1 * np.percentile(e, 90)][:, sel]     # frames with signal: not the silence after it
    if m.shape[0] < 10:
        return 0.0
    nm = np.zeros(m.shape[1]) if noise is None else np.asarray(noise, np.float64)[sel]
    quiet, loud = np.percentile(m, [QUIET_PCT, LOUD_PCT], axis=0)
    return float(np.median(np.clip(quiet - nm, 0.0, None) / np.maximum(loud - nm, 1e-20)))


def _tail_weights(n: int, cfg: AudioConfig) -> np.ndarray:
    hop_s = cfg.hop / cfg.sample_rate
    d = 6.91 * 2.0 * hop_s / RT60_S          # power decays 60 dB in RT60_S
    k = np.arange(n)
    w = (1.0 - np.exp(-d)) * np.exp(-d * k)   # tail power per frame, total = the direct power
    w[: int(round(LATE_AFTER_S / hop_s))] = 0.0
    return w


def suppress(mel_power: np.ndarray, cfg: AudioConfig = AUDIO) -> np.ndarray:
    """``mel_power`` (frames, n_mels) less its predicted late tail, floored."""
    m = np.asarray(mel_power, np.float32)
    t = m.shape[0]
    nfft = 1 << int(np.ceil(np.log2(max(2 * t, 2))))
    w = _tail_weights(t, cfg)
    late = np.fft.irfft(np.fft.rfft(m, nfft, axis=0) * np.fft.rfft(w, nfft)[:, None], nfft, axis=0)[:t]
    return np.maximum(m - late.astype(np.float32), FLOOR * m).astype(np.float32)
