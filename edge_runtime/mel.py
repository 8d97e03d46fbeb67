"""Numpy mel front end: 16 kHz, 512-point FFT, hop 160, 40 HTK mel bins over
0-8 kHz, log(1 + power). torch.stft(center=True, pad_mode="reflect") framing,
so exporter/features.py can mirror it exactly.
"""
from __future__ import annotations

from functools import lru_cache

import numpy as np

from .config import AUDIO, AudioConfig


def hz_to_mel(f: np.ndarray | float) -> np.ndarray:
    return 2595.0 * np.log10(1.0 + np.asarray(f, dtype=np.float64) / 700.0)


def mel_to_hz(m: np.ndarray | float) -> np.ndarray:
    return 700.0 * (10.0 ** (np.asarray(m, dtype=np.float64) / 2595.0) - 1.0)


@lru_cache(maxsize=4)
def mel_filterbank(cfg: AudioConfig = AUDIO) -> np.ndarray:
    """(n_mels, n_fft//2+1) triangular HTK filterbank with unit peaks, float32."""
    n_bins = cfg.n_fft // 2 + 1
    freqs = np.linspace(0.0, cfg.sample_rate / 2, n_bins)
    edges = mel_to_hz(np.linspace(hz_to_mel(cfg.f_min), hz_to_mel(cfg.f_max), cfg.n_mels + 2))
    lo, mid, hi = edges[:-2, None], edges[1:-1, None], edges[2:, None]
    up = (freqs[None] - lo) / (mid - lo)
    down = (hi - freqs[None]) / (hi - mid)
    fb = np.maximum(0.0, np.minimum(up, down))
    fb.setflags(write=False)
    return fb.astype(np.float32)


@lru_cache(maxsize=4)
def mel_centers_hz(cfg: AudioConfig = AUDIO) -> np.ndarray:
    """Centre frequency of each mel bin (Hz)."""
    return mel_to_hz(np.linspace(hz_to_mel(cfg.f_min), hz_to_mel(cfg.f_max), cfg.n_mels + 2))[1:-1]


@lru_cache(maxsize=4)
def mel_pinv(cfg: AudioConfig = AUDIO) -> np.ndarray:
    """Pseudo-inverse of the filterbank, (n_fft//2+1, n_mels), float32 (paper eq. 1)."""
    return np.linalg.pinv(mel_filterbank(cfg).astype(np.float64)).astype(np.float32)


@lru_cache(maxsize=4)
def hann(n: int) -> np.ndarray:
    """Periodic Hann window (what torch.hann_window returns)."""
    return (0.5 - 0.5 * np.cos(2 * np.pi * np.arange(n) / n)).astype(np.float32)


def n_frames(n_samples: int, cfg: AudioConfig = AUDIO) -> int:
    return 1 + n_samples // cfg.hop


def stft(wav: np.ndarray, cfg: AudioConfig = AUDIO) -> np.ndarray:
    """Complex STFT (frames, n_fft//2+1), centred with reflect padding."""
    wav = np.asarray(wav, dtype=np.float32)
    pad = cfg.n_fft // 2
    if len(wav) <= pad:  # reflect needs len > pad; zero-extend tiny inputs
        wav = np.pad(wav, (0, pad + 1 - len(wav)))
    x = np.pad(wav, (pad, pad), mode="reflect")
    nf = 1 + (len(x) - cfg.n_fft) // cfg.hop
    frames = np.lib.stride_tricks.as_strided(
        x, shape=(nf, cfg.n_fft), strides=(x.strides[0] * cfg.hop, x.strides[0]), writeable=False
    )
    return np.fft.rfft(frames * hann(cfg.n_fft), axis=-1)


def power_to_logmel(power: np.ndarray, cfg: AudioConfig = AUDIO) -> np.ndarray:
    # log(1 + x) rather than log1p: numpy's float32 log is vectorised, log1p is
    # not (0.03 vs 0.18 ms on a 1.8 s window); they differ by < 5e-7 here,
    # because the mel powers that matter are far above float32 epsilon.
    m = np.asarray(power @ mel_filterbank(cfg).T, dtype=np.float32)
    m += np.float32(1.0)
    return np.log(m, out=m)


def logmel(wav: np.ndarray, cfg: AudioConfig = AUDIO) -> np.ndarray:
    """Log-mel spectrogram, (frames, n_mels) float32."""
    spec = stft(wav, cfg)
    power = (spec.real**2 + spec.imag**2).astype(np.float32)
    return power_to_logmel(power, cfg)


def stretch_frames(feats: np.ndarray, k: int) -> np.ndarray:
    """Every log-mel frame ``k`` times: the reading that lets a receiver
    trained on one chip read a chip 1/k as long (artoo.json ``asr_stretch``).
    Training (exporter.finetune_asr --read-stretch) uses this same reading."""
    return np.repeat(feats, k, axis=0) if k > 1 else feats


def normalize_rms(wav: np.ndarray, target: float = AUDIO.target_rms, floor: float = 1e-5) -> np.ndarray:
    """Scale a window to a fixed RMS, so the ASR is independent of mic gain."""
    wav = np.asarray(wav, dtype=np.float32)
    rms = float(np.sqrt(np.mean(wav.astype(np.float64) ** 2))) if wav.size else 0.0
    return wav * np.float32(target / max(rms, floor))
