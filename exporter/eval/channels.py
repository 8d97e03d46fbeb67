"""A condition applied to one transmission: to a 16 kHz waveform, or (TTS_MEL
has no waveform) to a TTS mel. Every system gets its noise here, after its own
audio generation and before its own decoding; SNR = active-signal power over
noise power in the 16 kHz stream (:func:`exporter.channel.add_noise`)."""
from __future__ import annotations

import numpy as np

from edge_runtime.config import AUDIO
from edge_runtime.mel import logmel

from .. import channel as ch
from .. import measure
from . import realdata
from .conditions import Cond

SR = AUDIO.sample_rate
HOP = AUDIO.hop


def wave_channel(cond: Cond, x: np.ndarray, rng: np.random.Generator, i: int) -> tuple[np.ndarray, float]:
    """Apply a condition to one 16 kHz transmission; returns (audio, clock drift)."""
    real = realdata.current()
    if cond.effect is not None:
        if cond.effect.startswith("rir:"):
            return ch.convolve(x, real.rir[cond.effect[4:]]), 0.0
        return measure.ROWS[cond.effect](x, rng, i)
    if cond.snr is None:
        return np.asarray(x, np.float32), 0.0
    if cond.noise == "real":
        name, rec = real.noise[i % len(real.noise)]
        return ch.add_noise(x, cond.snr, "white", rng, noise=rec), 0.0
    return ch.add_noise(x, cond.snr, cond.noise, rng), 0.0


def mel_power_active(p: np.ndarray, floor_db: float = 30.0) -> float:
    """The active-signal power on mel power frames (sum over bins per frame,
    mean over the frames within floor_db of the loudest), as ch.active_power."""
    e = p.sum(axis=1)
    if e.size == 0 or e.max() <= 0:
        return 0.0
    return float(np.mean(e[e >= e.max() * 10 ** (-floor_db / 10)]))


_MEL_GAIN: list[float] = []


def mel_gain() -> float:
    """Mel power per unit of waveform power for in-band (flat-spectrum)
    content: sum over bins of the mel power of unit white noise, per frame."""
    if not _MEL_GAIN:
        n = ch.colored_noise(20 * SR, "white", np.random.default_rng(12345))
        _MEL_GAIN.append(float(np.mean(np.expm1(logmel(n).astype(np.float64)).sum(axis=1))))
    return _MEL_GAIN[0]


def mel_channel(cond: Cond, m: np.ndarray, rng: np.random.Generator, i: int) -> np.ndarray:
    """TTS_MEL under noise: the mel power of a noise waveform (same generator
    and recordings as the waveform channel) added to the TTS mel power,
    log1p(expm1(M) + g * P_noise). The gain g follows the waveform SNR
    definition: the signal's waveform power is its active mel power (mean over
    the frames within 30 dB of the loudest, as channel.active_power) divided by
    the mel gain of in-band content (:func:`mel_gain`); the noise's is its
    waveform power. So sub-band noise energy the mel front end barely sees
    (brown noise below the first mel filters) counts exactly as it does in the
    waveform domain."""
    if cond.effect is not None:
        raise NotImplementedError("TTS_MEL has no waveform: only noise conditions apply")
    if cond.snr is None:
        return m
    t = len(m)
    n = t * HOP
    if cond.noise == "real":
        real = realdata.current()
        name, rec = real.noise[i % len(real.noise)]
        noise = ch.add_noise(np.zeros(n, np.float32), 0.0, "white", rng, noise=rec, ref_power=1.0)
    else:
        noise = ch.colored_noise(n, cond.noise, rng)
    pn = np.expm1(logmel(noise)[:t].astype(np.float64))
    ps = np.expm1(np.clip(m, 0.0, 30.0).astype(np.float64))
    sig_power = mel_power_active(ps) / mel_gain()
    g = sig_power / 10 ** (cond.snr / 10) / (float(np.mean(noise.astype(np.float64) ** 2)) + 1e-12)
    return np.log1p(ps + g * pn).astype(np.float32)
