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
    """Sum of frames placed every hop: a few shifted block adds (one per
    hop-sized slice of a frame), no Python loop over frames and no padded copy."""
    nf, n = frames.shape
    hop = cfg.hop
    k = -(-n // hop)  # hop-sized slices per frame (the last may be partial)
    out = np.zeros((nf + k - 1, hop), dtype=np.float32)
    for j in range(k):
        w = min(hop, n - j * hop)
        out[j : j + nf, :w] += frames[:, j * hop : j * hop + w]
    return out.reshape(-1)


def istft(spec: np.ndarray, cfg: AudioConfig = AUDIO) -> np.ndarray:
    """Inverse of mel.stft (least-squares overlap-add), length (frames-1)*hop."""
    nf = spec.shape[0]
    frames = np.fft.irfft(spec, n=cfg.n_fft, axis=-1).astype(np.float32, copy=False)
    frames *= hann(cfg.n_fft)
    y = _overlap_add(frames, cfg)
    pad = cfg.n_fft // 2
    y = y[pad : pad + (nf - 1) * cfg.hop]
    y *= _ola_norm(nf, cfg)
    return y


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
    spec = mag * angles
    beta = np.float32(momentum / (1.0 + momentum))
    prev: np.ndarray | None = None
    for _ in range(n_iter):
        rebuilt = stft(istft(spec, cfg), cfg)[:nf]
        a = rebuilt if prev is None else rebuilt - beta * prev
        # mag * a / |a|, with |a|^2 from real and imaginary parts: np.abs on
        # complex64 (hypot) costs twice as much.
        p2 = a.real * a.real
        p2 += a.imag * a.imag
        np.maximum(p2, np.float32(1e-16), out=p2)
        spec = a * (mag / np.sqrt(p2))
        prev = rebuilt
    return istft(spec, cfg)


def vocode(logmel: np.ndarray, n_iter: int | None = None, cfg: AudioConfig = AUDIO) -> np.ndarray:
    """TTS mel (frames, n_mels) -> waveform, the transmitter's vocoder:
    ``cfg``'s iteration count (unless ``n_iter``) and momentum."""
    n = cfg.gl_iters if n_iter is None else int(n_iter)
    return griffin_lim(mel_to_magnitude(logmel, cfg), n_iter=n, momentum=cfg.gl_momentum, cfg=cfg)
