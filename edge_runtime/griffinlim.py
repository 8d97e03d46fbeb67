"""Numpy Griffin-Lim vocoder (paper eq. 1), vectorised and float32.

mel -> linear magnitude via the filterbank pseudo-inverse, then fast
Griffin-Lim (Perraudin et al. 2013, the momentum form librosa uses).
Overlap-add works on frames padded to a whole number of hops (512 -> 4x160),
so it is four shifted block sums instead of a Python loop over frames.
"""
from __future__ import annotations

from functools import lru_cache

import numpy as np

from .config import AUDIO, AudioConfig
from .mel import hann, mel_pinv, stft


def mel_to_magnitude(logmel: np.ndarray, cfg: AudioConfig = AUDIO) -> np.ndarray:
    """(frames, n_mels) log(1+power) mel -> (frames, n_fft//2+1) magnitude."""
    power_mel = np.expm1(np.clip(np.asarray(logmel, dtype=np.float32), 0.0, 30.0))
    power = np.maximum(power_mel @ mel_pinv(cfg).T, 0.0)
    return np.sqrt(power, dtype=np.float32)


@lru_cache(maxsize=64)
def _ola_norm(nf: int, cfg: AudioConfig) -> np.ndarray:
    """1 / sum of squared windows over the centred output span (float32)."""
    w2 = hann(cfg.n_fft) ** 2
    env = _overlap_add(np.broadcast_to(w2, (nf, cfg.n_fft)), cfg)
    pad = cfg.n_fft // 2
    env = env[pad : pad + (nf - 1) * cfg.hop]
    out = np.where(env > 1e-8, 1.0 / np.maximum(env, 1e-8), 0.0).astype(np.float32)
    out.setflags(write=False)
    return out


def _overlap_add(frames: np.ndarray, cfg: AudioConfig) -> np.ndarray:
    nf, n = frames.shape
    k = -(-n // cfg.hop)  # hops per (padded) frame
    padded = np.zeros((nf, k * cfg.hop), dtype=np.float32)
    padded[:, :n] = frames
    blocks = padded.reshape(nf, k, cfg.hop)
    out = np.zeros((nf + k - 1, cfg.hop), dtype=np.float32)
    for j in range(k):
        out[j : j + nf] += blocks[:, j]
    return out.reshape(-1)


def istft(spec: np.ndarray, cfg: AudioConfig = AUDIO) -> np.ndarray:
    """Inverse of mel.stft (least-squares overlap-add), length (frames-1)*hop."""
    nf = spec.shape[0]
    frames = np.fft.irfft(spec, n=cfg.n_fft, axis=-1).astype(np.float32) * hann(cfg.n_fft)
    y = _overlap_add(frames, cfg)
    pad = cfg.n_fft // 2
    return y[pad : pad + (nf - 1) * cfg.hop] * _ola_norm(nf, cfg)


@lru_cache(maxsize=4)
def _init_phase(nb: int, nf: int = 1024) -> np.ndarray:
    # Deterministic pseudo-random start: the transmitter's output is reproducible.
    rng = np.random.default_rng(0)
    ph = np.exp(2j * np.pi * rng.random((nf, nb))).astype(np.complex64)
    ph.setflags(write=False)
    return ph


def griffin_lim(
    magnitude: np.ndarray,
    n_iter: int = AUDIO.gl_iters,
    momentum: float = AUDIO.gl_momentum,
    cfg: AudioConfig = AUDIO,
) -> np.ndarray:
    """Fast Griffin-Lim: magnitude (frames, bins) -> waveform float32."""
    mag = np.asarray(magnitude, dtype=np.float32)
    nf, nb = mag.shape
    if nf < 2:
        return np.zeros(0, dtype=np.float32)
    base = _init_phase(nb)
    angles = np.resize(base, (nf, nb)) if nf > len(base) else base[:nf]
    prev = np.zeros_like(angles)
    beta = momentum / (1.0 + momentum)
    for _ in range(n_iter):
        wav = istft(mag * angles, cfg)
        rebuilt = stft(wav, cfg)[:nf].astype(np.complex64)
        a = rebuilt - beta * prev
        angles = a / np.maximum(np.abs(a), 1e-8)
        prev = rebuilt
    return istft(mag * angles, cfg)


def vocode(logmel: np.ndarray, n_iter: int = AUDIO.gl_iters, cfg: AudioConfig = AUDIO) -> np.ndarray:
    """TTS mel (frames, n_mels) -> waveform, the transmitter's vocoder."""
    return griffin_lim(mel_to_magnitude(logmel, cfg), n_iter=n_iter, cfg=cfg)
