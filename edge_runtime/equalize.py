"""Spectral-tilt equalisation of a received window before the ASR.

A microphone, an ear-like mount or a room can tilt the spectrum by several dB
per octave; the ASR, trained on mild equalisation, reads a window tilted by
more than ~3 dB/oct with many errors. The tokens spread their energy over the
band evenly on average, so the long-term spectrum of a window of token audio
has a stable slope (REFERENCE_DB_PER_OCT) whatever the message. The receiver
measures the window's slope over its frames with signal, after subtracting
the noise it heard before the chirp, and, if it is more than DEADBAND_DB_PER_OCT away
from the reference, tilts the window's STFT power back before the mel
filterbank. Inside the deadband nothing changes, so ordinary channels are
decoded exactly as before.
"""
from __future__ import annotations

import numpy as np

from .config import AUDIO, AudioConfig
from .mel import mel_centers_hz, mel_filterbank, stft

# Slope of the shipped TTS's token audio over 300-4000 Hz, dB per octave, as
# slope() measures it: -1.22 +- 0.43 (sd) over 30 messages (half uniformly
# random payloads).
# tests/test_equalize.py checks the shipped models against it.
REFERENCE_DB_PER_OCT = -1.2
DEADBAND_DB_PER_OCT = 2.5
BAND_HZ = (300.0, 4000.0)
MAX_CORRECTION_DB = 15.0     # per band, at the band's edges
MIN_BANDS = 8                # bands above the noise needed for a slope


def noise_mel(noise: np.ndarray | None, cfg: AudioConfig = AUDIO) -> np.ndarray | None:
    """Mean mel power of audio without the signal (None if too short)."""
    if noise is None or len(noise) < cfg.n_fft:
        return None
    spec = stft(np.asarray(noise, np.float32), cfg)
    return ((spec.real**2 + spec.imag**2).astype(np.float32) @ mel_filterbank(cfg).T).mean(axis=0)


def slope(mel_power: np.ndarray, noise: np.ndarray | None = None, cfg: AudioConfig = AUDIO) -> float | None:
    """Slope (dB/octave) over BAND_HZ of the long-term spectrum of a window
    of mel power (frames, n_mels): the mean of its louder half of frames,
    less ``noise`` (mean mel power of the noise at the same gain), fitted by
    least squares against log2(frequency). None if fewer than MIN_BANDS
    bands stand clear of the noise, or fewer than 8 frames."""
    m = np.asarray(mel_power)
    if m.shape[0] < 8:
        return None
    e = m.sum(axis=1)
    # every frame with signal, not the loudest: a tilt makes the tokens at one
    # end of the band the loud ones, and selecting them would exaggerate it
    loud = m[e >= 0.1 * np.percentile(e, 90)].mean(axis=0)
    if noise is not None:
        loud = loud - noise
    fc = mel_centers_hz(cfg)
    sel = (fc >= BAND_HZ[0]) & (fc <= BAND_HZ[1]) & (loud > 0)
    if int(sel.sum()) < MIN_BANDS:
        return None
    lx = np.log2(fc[sel])
    ly = 10.0 * np.log10(loud[sel])
    lx = lx - lx.mean()
    return float(np.dot(lx, ly - ly.mean()) / np.dot(lx, lx))


def correction(tilt: float | None) -> float:
    """dB/octave to add to a window of this slope (0.0 inside the deadband)."""
    if tilt is None or abs(tilt - REFERENCE_DB_PER_OCT) <= DEADBAND_DB_PER_OCT:
        return 0.0
    return REFERENCE_DB_PER_OCT - tilt


def bin_gains(db_per_oct: float, cfg: AudioConfig = AUDIO) -> np.ndarray:
    """Power gains per STFT bin for a tilt of ``db_per_oct`` around the band's
    geometric centre, flat beyond BAND_HZ."""
    f = np.fft.rfftfreq(cfg.n_fft, 1.0 / cfg.sample_rate)
    lo, hi = BAND_HZ
    db = db_per_oct * np.log2(np.clip(f, lo, hi) / np.sqrt(lo * hi))
    return (10.0 ** (np.clip(db, -MAX_CORRECTION_DB, MAX_CORRECTION_DB) / 10.0)).astype(np.float32)


def equalized_logmel(x: np.ndarray, noise: np.ndarray | None = None,
                     cfg: AudioConfig = AUDIO, flip_late: bool = False) -> tuple[np.ndarray, float, bool]:
    """(log-mel spectrogram of ``x``, the tilt correction applied in
    dB/octave, whether the late tail was suppressed (:mod:`dereverb`)).
    ``noise``: mean mel power of the noise at x's gain (:func:`noise_mel`).
    With neither, the spectrogram is exactly mel.logmel(x). ``flip_late``:
    take the other side of the late-tail gate (a receiver's second opinion)."""
    from . import dereverb

    spec = stft(x, cfg)
    power = (spec.real**2 + spec.imag**2).astype(np.float32)
    fb = mel_filterbank(cfg)
    m = power @ fb.T
    fix = correction(slope(m, noise, cfg))
    # without the noise heard before the chirp a tail cannot be told from noise
    late = noise is not None and dereverb.late_ratio(m, noise, cfg) >= dereverb.LATE_RATIO_GATE
    late = late != bool(flip_late)
    if fix:
        total = float(power.sum())
        power *= bin_gains(fix, cfg)[None, :]
        power *= np.float32(total / max(float(power.sum()), 1e-30))   # the level the ASR expects
        m = power @ fb.T
    if late:
        m = dereverb.suppress(m, cfg)
    m = np.asarray(m, dtype=np.float32)
    m += np.float32(1.0)
    return np.log(m, out=m), fix, late
