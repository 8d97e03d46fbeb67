"""Simulated acoustic channel.

Waveform domain (numpy/scipy, used for training, evaluation and the recorded
test streams): gain, white/pink/brown noise at an SNR, parametric EQ,
exponential-decay reverb, hard/soft clipping and sample-rate drift.

SNR everywhere is *active-signal power over noise power* in the 16 kHz
stream: signal power is measured over the frames where the clean signal is
within 30 dB of its loudest frame, so leading/trailing silence does not
flatter any system.

Mel domain (torch, differentiable): noise with an SNR curriculum, SpecAugment
masks, temporal blur and a small circular shift.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import signal

from edge_runtime.config import AUDIO

SR = AUDIO.sample_rate
NOISE_KINDS = ("white", "pink", "brown")


def colored_noise(n: int, kind: str, rng: np.random.Generator) -> np.ndarray:
    """Unit-power noise; pink is 1/f and brown 1/f^2 in power, shaped by FFT."""
    if kind == "mixed":
        x = sum(colored_noise(n, k, rng) for k in NOISE_KINDS)
        return (x / np.sqrt(np.mean(x**2) + 1e-12)).astype(np.float32)
    w = rng.standard_normal(n)
    if kind != "white":
        spec = np.fft.rfft(w)
        f = np.fft.rfftfreq(n, 1.0 / SR)
        f[0] = f[1] if n > 1 else 1.0
        f = np.maximum(f, 20.0)  # no DC/sub-audio explosion
        spec *= f ** (-0.5 if kind == "pink" else -1.0)
        w = np.fft.irfft(spec, n)
    return (w / np.sqrt(np.mean(w**2) + 1e-12)).astype(np.float32)


def active_power(x: np.ndarray, frame: int = 320, floor_db: float = 30.0) -> float:
    """Mean power over frames within floor_db of the loudest frame."""
    x = np.asarray(x, np.float64)
    nf = max(1, len(x) // frame)
    p = np.mean(x[: nf * frame].reshape(nf, -1) ** 2, axis=1) if len(x) >= frame else np.array([np.mean(x**2)])
    if p.max() <= 0:
        return 0.0
    return float(np.mean(p[p >= p.max() * 10 ** (-floor_db / 10)]))


def add_noise(x: np.ndarray, snr_db: float, kind: str, rng: np.random.Generator, noise: np.ndarray | None = None, ref_power: float | None = None) -> np.ndarray:
    """Add noise (generated of `kind`, or the given recording) at snr_db."""
    if noise is None:
        noise = colored_noise(len(x), kind, rng)
    else:
        if len(noise) < len(x):
            noise = np.tile(noise, int(np.ceil(len(x) / len(noise))))
        start = int(rng.integers(0, len(noise) - len(x) + 1))
        noise = noise[start : start + len(x)]
        noise = noise / np.sqrt(np.mean(noise.astype(np.float64) ** 2) + 1e-12)
    ps = active_power(x) if ref_power is None else ref_power
    return (x + noise * np.sqrt(ps / 10 ** (snr_db / 10))).astype(np.float32)


def peaking_eq(x: np.ndarray, f0: float, gain_db: float, q: float) -> np.ndarray:
    """RBJ peaking biquad."""
    a = 10 ** (gain_db / 40)
    w0 = 2 * np.pi * f0 / SR
    alpha = np.sin(w0) / (2 * q)
    b = [1 + alpha * a, -2 * np.cos(w0), 1 - alpha * a]
    den = [1 + alpha / a, -2 * np.cos(w0), 1 - alpha / a]
    return signal.lfilter(b, den, x).astype(np.float32)


def exp_rir(rt60: float, delay_s: float = 0.02, drr_db: float = 0.0, rng: np.random.Generator | None = None) -> np.ndarray:
    """Direct path + exponentially decaying noise tail starting after delay_s.
    rt60 is the -60 dB decay time (the paper's tau=0.4 is read as RT60=0.4 s)."""
    rng = rng or np.random.default_rng(0)
    n = int((delay_s + rt60) * SR)
    t = np.arange(n) / SR
    tail = rng.standard_normal(n) * np.exp(-6.91 * t / max(rt60, 1e-3))
    tail[: int(delay_s * SR)] = 0.0
    tail *= np.sqrt(10 ** (-drr_db / 10) / (np.sum(tail**2) + 1e-12))
    tail[0] = 1.0
    return tail.astype(np.float32)


def echo_rir(decay: float = 0.4, delay_s: float = 0.02, n_echoes: int = 12) -> np.ndarray:
    """Echo-train reading of the paper's 'exponential decay (tau=0.4, 20 ms
    delay)': reflections every delay_s, each decay times the previous one
    (-8 dB per 20 ms, an RT60 of about 0.15 s)."""
    step = int(round(delay_s * SR))
    h = np.zeros(step * n_echoes + 1, np.float32)
    h[:: step] = decay ** np.arange(n_echoes + 1)
    return h


def convolve(x: np.ndarray, h: np.ndarray) -> np.ndarray:
    """Convolve and keep the input length (the tail past the end is dropped)."""
    return signal.fftconvolve(x, h)[: len(x)].astype(np.float32)


def hard_clip(x: np.ndarray, level: float) -> np.ndarray:
    return np.clip(x, -level, level).astype(np.float32)


def soft_clip(x: np.ndarray, drive: float) -> np.ndarray:
    return (np.tanh(drive * x) / np.tanh(drive)).astype(np.float32)


def drift(x: np.ndarray, ratio: float) -> np.ndarray:
    """Resample as if the receiver's clock ran at (1 + ratio) x the sender's:
    the signal gets (1 + ratio) times longer, frequencies scale by 1/(1+ratio)."""
    if ratio == 0.0:
        return np.asarray(x, np.float32)
    n_out = int(round(len(x) * (1.0 + ratio)))
    pos = np.arange(n_out) / (1.0 + ratio)
    return np.interp(pos, np.arange(len(x)), x).astype(np.float32)


@dataclass
class ChannelParams:
    """One realisation of the training channel (None = effect off)."""

    gain_db: float = 0.0
    eq: list[tuple[float, float, float]] | None = None
    clip: tuple[str, float] | None = None
    rt60: float | None = None
    drr_db: float = 0.0
    drift: float = 0.0
    snr_db: float | None = None
    noise_kind: str = "white"


def sample_channel(rng: np.random.Generator, snr_range: tuple[float, float] = (-5.0, 30.0), p_clean: float = 0.05) -> ChannelParams:
    """The training distribution of the waveform channel."""
    if rng.random() < p_clean:
        return ChannelParams()
    p = ChannelParams(gain_db=float(rng.uniform(-12, 6)))
    if rng.random() < 0.5:
        p.eq = [(float(np.exp(rng.uniform(np.log(150), np.log(5000)))), float(rng.uniform(-8, 8)), float(rng.uniform(0.5, 2.5))) for _ in range(int(rng.integers(1, 3)))]
    if rng.random() < 0.3:
        p.clip = ("hard", float(rng.uniform(0.2, 0.8))) if rng.random() < 0.6 else ("soft", float(rng.uniform(1.5, 6.0)))
    if rng.random() < 0.4:
        p.rt60, p.drr_db = float(rng.uniform(0.1, 0.9)), float(rng.uniform(-3, 10))
    if rng.random() < 0.5:
        p.drift = float(rng.uniform(-0.02, 0.02))
    if rng.random() < 0.85:
        p.snr_db = float(rng.uniform(*snr_range))
        p.noise_kind = str(rng.choice(["white", "pink", "brown", "mixed"]))
    return p


def apply_channel(x: np.ndarray, p: ChannelParams, rng: np.random.Generator) -> np.ndarray:
    """Speaker (EQ, clipping) -> room (reverb) -> clock (drift) -> ambient noise -> mic gain.
    The input is assumed peak-normalised (the transmitter plays at 0.9 peak)."""
    clean_ref = active_power(x)
    y = np.asarray(x, np.float32)
    for f0, g, q in p.eq or []:
        y = peaking_eq(y, f0, g, q)
    if p.clip:
        kind, v = p.clip
        y = hard_clip(y, v) if kind == "hard" else soft_clip(y, v)
    if p.rt60:
        y = convolve(y, exp_rir(p.rt60, drr_db=p.drr_db, rng=rng))
    y = drift(y, p.drift)
    if p.snr_db is not None:
        y = add_noise(y, p.snr_db, p.noise_kind, rng, ref_power=active_power(y) if clean_ref > 0 else None)
    return (y * 10 ** (p.gain_db / 20)).astype(np.float32)


def peak_normalize(x: np.ndarray, peak: float = 0.9) -> np.ndarray:
    m = float(np.max(np.abs(x))) if len(x) else 0.0
    return (x * (peak / m)).astype(np.float32) if m > 0 else np.asarray(x, np.float32)
