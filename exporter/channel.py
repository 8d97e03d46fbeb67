"""Simulated acoustic channel.

Waveform domain (numpy/scipy, used for training, evaluation and the recorded
test streams): gain, white/pink/brown noise at an SNR, parametric EQ,
exponential-decay reverb, image-source shoebox rooms (pyroomacoustics), a
small speaker's band, hard/soft clipping and sample-rate drift.

SNR everywhere is *active-signal power over noise power* in the 16 kHz
stream: signal power is measured over the frames where the clean signal is
within 30 dB of its loudest frame, so leading/trailing silence does not
flatter any system.

Mel domain (torch, differentiable): noise with an SNR curriculum, SpecAugment
masks, temporal blur and a small circular shift.
"""
from __future__ import annotations

from dataclasses import dataclass
import sys

import numpy as np
from scipy import signal

from edge_runtime.config import AUDIO

SR = AUDIO.sample_rate
NOISE_KINDS = ("white", "pink", "brown")
# Synthetic non-stationary textures (the receiver fine-tune's harsher channel):
# stand-ins for the crowds, keyboards, engines and machinery a robot hears.
TEXTURE_KINDS = ("babble", "clicks", "hum", "bursts", "whine")
# Textures of sample_busy_channel only (kept out of TEXTURE_KINDS so that the
# other channels draw exactly as before): "crowd" is many talkers, applause
# and shouting swells together, the loudest sound in a cafe or a hall; "band"
# is loud noise that puts its power in one or two octaves of the token band
# (a cheering crowd's shouting, a fan, a grinder), so that the band the
# message is read in must shift to the octaves the noise leaves alone.
BUSY_KINDS = ("crowd", "band")
# Voiced talkers (sample_voiced_channel only): the other textures are shaped
# noise, but a crowd that talks, shouts or cheers is mostly *voiced* sound,
# harmonics of a gliding pitch under vowel formants, in the band the tokens
# use and with the tonal structure a token has.
VOICED_KINDS = ("voices",)


def _bandpass(x: np.ndarray, lo: float, hi: float) -> np.ndarray:
    spec = np.fft.rfft(x)
    f = np.fft.rfftfreq(len(x), 1.0 / SR)
    spec[(f < lo) | (f > hi)] = 0.0
    return np.fft.irfft(spec, len(x))


def _envelope(n: int, rate_hz: float, rng: np.random.Generator, depth: float = 1.0) -> np.ndarray:
    """Smooth random gain in [1 - depth, 1] varying at about rate_hz."""
    k = max(2, int(n / SR * rate_hz) + 2)
    pts = rng.random(k)
    env = np.interp(np.arange(n), np.linspace(0, n - 1, k), pts)
    return 1.0 - depth + depth * env


def _formants(n: int, rng: np.random.Generator) -> np.ndarray:
    """|H(f)| on rfft bins of a random vowel: three resonances (F1 300-900,
    F2 900-2500, F3 2300-3400 Hz, bandwidths 60-200 Hz) over a floor."""
    f = np.fft.rfftfreq(n, 1.0 / SR)
    h = np.full_like(f, 0.05)
    for lo, hi, gain in ((300, 900, 1.0), (900, 2500, 0.7), (2300, 3400, 0.4)):
        fc, bw = rng.uniform(lo, hi), rng.uniform(60, 200)
        h += gain / (1.0 + ((f - fc) / (bw / 2)) ** 2)
    return h


def voiced_talker(n: int, rng: np.random.Generator, f0_hz: tuple[float, float] = (110.0, 600.0)) -> np.ndarray:
    """One talker or shouter: a glottal-like pulse train (a sawtooth, -6 dB per
    octave, rounded off by the formants) whose pitch glides over up to an
    octave with up to 3 % of 4-7 Hz vibrato, through one vowel's formants,
    gated into syllables (3-7 Hz) and phrases. Unit power."""
    t = np.arange(n) / SR
    base = float(np.exp(rng.uniform(np.log(f0_hz[0]), np.log(f0_hz[1]))))
    glide = (_envelope(n, rng.uniform(0.5, 3.0), rng) - 0.5) * rng.uniform(0.2, 1.0)
    vib = rng.uniform(0.0, 0.03) * np.sin(2 * np.pi * rng.uniform(4, 7) * t + rng.uniform(0, 2 * np.pi))
    f0 = base * 2.0 ** (glide + vib)
    phase = np.cumsum(f0) / SR + rng.random()
    src = 2.0 * (phase % 1.0) - 1.0
    x = np.fft.irfft(np.fft.rfft(src) * _formants(n, rng), n)
    gate = _envelope(n, rng.uniform(3, 7), rng) ** 2 * _envelope(n, rng.uniform(0.3, 1.0), rng, depth=0.8)
    x = x * gate
    return x / np.sqrt(np.mean(x**2) + 1e-12)


def texture_noise(n: int, kind: str, rng: np.random.Generator) -> np.ndarray:
    """Unit-power non-stationary noise of one TEXTURE_KINDS, BUSY_KINDS or
    VOICED_KINDS kind (see there)."""
    t = np.arange(n) / SR
    if kind == "voices":      # 2-16 voiced talkers or shouters, some over a crowd's roar
        x = sum(rng.uniform(0.3, 1.0) * voiced_talker(n, rng) for _ in range(int(rng.integers(2, 17))))
        x = x / np.sqrt(np.mean(x**2) + 1e-12)
        if rng.random() < 0.5:
            roar = _bandpass(rng.standard_normal(n), 150, 5000) * _envelope(n, rng.uniform(0.2, 1.5), rng, depth=0.6)
            x = x + rng.uniform(0.2, 0.7) * roar / np.sqrt(np.mean(roar**2) + 1e-12)
    elif kind == "babble":      # several talkers: speech-band noise, syllabic AM
        x = sum(_bandpass(rng.standard_normal(n), 200, 3800) * _envelope(n, rng.uniform(3, 8), rng) ** 2
                for _ in range(int(rng.integers(3, 9))))
    elif kind == "clicks":    # keyboard / dishes: decaying noise bursts at random times
        x = 0.05 * colored_noise(n, "pink", rng)
        for at in rng.integers(0, max(1, n), size=int(rng.poisson(max(1.0, rng.uniform(2, 15) * n / SR)))):
            m = int(rng.uniform(0.002, 0.03) * SR)
            seg = rng.standard_normal(m) * np.exp(-np.arange(m) / (m / 4)) * rng.uniform(0.3, 1.0)
            e = min(n, at + m)
            x[at:e] += seg[: e - at]
    elif kind == "hum":       # engine / fan: harmonics of a wobbling f0 plus rumble
        f0 = rng.uniform(25, 160) * (1 + 0.02 * np.sin(2 * np.pi * rng.uniform(0.1, 1.0) * t))
        ph = 2 * np.pi * np.cumsum(f0) / SR
        x = sum(rng.uniform(0.2, 1.0) / k * np.sin(k * ph + rng.uniform(0, 2 * np.pi))
                for k in range(1, int(rng.integers(8, 40))) if k * f0.mean() < SR / 2)
        x = x / np.sqrt(np.mean(x**2) + 1e-12) + 0.5 * colored_noise(n, "brown", rng)
    elif kind == "bursts":    # traffic, rain gusts, cheering: gated coloured noise
        x = colored_noise(n, str(rng.choice(NOISE_KINDS)), rng)
        seg = int(rng.uniform(0.1, 0.8) * SR)
        gates = rng.uniform(0.05, 1.0, size=n // max(seg, 1) + 1)
        x = x * np.repeat(gates, seg)[:n]
    elif kind == "crowd":     # many talkers + applause + swells (cheering, a busy hall)
        talkers = sum(_bandpass(rng.standard_normal(n), 150, 5000) * _envelope(n, rng.uniform(2, 10), rng) ** 2
                      for _ in range(int(rng.integers(8, 25))))
        talkers = talkers / np.sqrt(np.mean(talkers**2) + 1e-12)
        claps = texture_noise(n, "clicks", rng)
        swell = _envelope(n, rng.uniform(0.2, 1.5), rng, depth=rng.uniform(0.3, 0.9))
        mix = rng.dirichlet([2.0, 1.0, 1.0])
        x = swell * (mix[0] * talkers + mix[1] * claps + mix[2] * colored_noise(n, "pink", rng))
    elif kind == "band":      # loud noise in 0.7-2 octaves of the token band, under a swell
        fc = float(np.exp(rng.uniform(np.log(400.0), np.log(2500.0))))
        half = 2.0 ** (rng.uniform(0.7, 2.0) / 2)
        voices = sum(_envelope(n, rng.uniform(1, 6), rng, depth=rng.uniform(0.3, 1.0)) * rng.standard_normal(n)
                     for _ in range(int(rng.integers(2, 8))))
        swell = _envelope(n, rng.uniform(0.2, 1.5), rng, depth=rng.uniform(0.3, 0.9))
        x = swell * _bandpass(voices, fc / half, fc * half) + 0.1 * colored_noise(n, "pink", rng)
    elif kind == "whine":     # motors, alarms: a few drifting tones over hiss
        x = 0.3 * colored_noise(n, "white", rng)
        for _ in range(int(rng.integers(1, 4))):
            f = rng.uniform(300, 6000) * (1 + rng.uniform(-0.05, 0.05) * np.sin(2 * np.pi * rng.uniform(0.05, 2) * t))
            x = x + rng.uniform(0.3, 1.0) * np.sin(2 * np.pi * np.cumsum(f) / SR)
    else:
        raise ValueError(f"unknown noise texture {kind!r}")
    x = np.asarray(x, np.float64)
    return (x / np.sqrt(np.mean(x**2) + 1e-12)).astype(np.float32)


def colored_noise(n: int, kind: str, rng: np.random.Generator) -> np.ndarray:
    """Unit-power noise; pink is 1/f and brown 1/f^2 in power, shaped by FFT.
    ``kind`` may also be one of TEXTURE_KINDS, BUSY_KINDS or VOICED_KINDS
    (texture_noise)."""
    if kind in TEXTURE_KINDS or kind in BUSY_KINDS or kind in VOICED_KINDS:
        return texture_noise(n, kind, rng)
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


def room_rir(rt60: float, drr_db: float = 0.0, rng: np.random.Generator | None = None) -> np.ndarray:
    """A less idealised room than exp_rir: a few discrete early reflections
    (1-40 ms) and a late tail whose decay is frequency dependent (lows ring
    1.3x longer than rt60, highs above 3 kHz 0.6x), onset after 5-25 ms."""
    rng = rng or np.random.default_rng(0)
    onset = rng.uniform(0.005, 0.025)
    n = int((onset + 1.3 * rt60) * SR) + 1
    t = np.arange(n) / SR
    tail = np.zeros(n)
    for lo, hi, k in ((0, 500, 1.3), (500, 3000, 1.0), (3000, SR / 2, 0.6)):
        tail += _bandpass(rng.standard_normal(n), lo, hi) * np.exp(-6.91 * t / max(k * rt60, 1e-3))
    tail[: int(onset * SR)] = 0.0
    for _ in range(int(rng.integers(2, 9))):
        at = int(rng.uniform(0.001, 0.04) * SR)
        if at < n:
            tail[at] += rng.choice([-1, 1]) * rng.uniform(0.2, 0.7)
    tail[0] = 0.0
    tail *= np.sqrt(10 ** (-drr_db / 10) / (np.sum(tail**2) + 1e-12))
    tail[0] = 1.0
    return tail.astype(np.float32)


def shoebox_rir(rt60: float, distance_m: float, rng: np.random.Generator | None = None,
                max_order: int = 60) -> np.ndarray:
    """Image-source room impulse response (pyroomacoustics): a random shoebox
    (3-8 x 3-6 x 2.4-3.2 m), walls absorbing for ``rt60`` by Sabine, speaker
    and microphone ``distance_m`` apart at robot heights (0.3-1.2 m), at
    least 0.5 m from every wall. Normalised to a unit direct path. The image
    order is Sabine's for ``rt60`` (capped at ``max_order``), so the tail
    decays at rt60 (0.5 s per response at RT60 0.8 s)."""
    import pyroomacoustics as pra   # exporter-only dependency

    rng = rng or np.random.default_rng(0)
    need = distance_m + 1.2
    dim = np.array([rng.uniform(max(3.0, need), max(8.0, need + 1)), rng.uniform(3.0, 6.0), rng.uniform(2.4, 3.2)])
    e_abs, order = pra.inverse_sabine(rt60, dim)
    room = pra.ShoeBox(dim, fs=SR, materials=pra.Material(e_abs), max_order=min(order, max_order))
    for _ in range(100):
        src = np.array([rng.uniform(0.5, dim[0] - 0.5), rng.uniform(0.5, dim[1] - 0.5), rng.uniform(0.3, 1.2)])
        # mostly along the room's long axis, so that long distances fit
        ang = rng.uniform(-0.5, 0.5) + (np.pi if rng.random() < 0.5 else 0.0)
        mic = src + np.array([distance_m * np.cos(ang), distance_m * np.sin(ang), rng.uniform(-0.2, 0.2)])
        if np.all(mic[:2] > 0.5) and np.all(mic[:2] < dim[:2] - 0.5) and 0.2 < mic[2] < dim[2] - 0.2:
            break
    else:
        raise ValueError(f"no placement {distance_m} m apart in a room of {dim.round(1)} m")
    room.add_source(src)
    room.add_microphone(mic)
    room.compute_rir()
    h = np.asarray(room.rir[0][0], np.float64)
    # start at the direct path (the first arrival within 10 dB of the
    # strongest; a floor bounce can be stronger), not at the propagation delay
    first = int(np.flatnonzero(np.abs(h) >= 0.3 * np.max(np.abs(h)))[0])
    h = h[max(0, first - 16):]
    return (h / (np.max(np.abs(h)) + 1e-12)).astype(np.float32)


def small_speaker(x: np.ndarray, lo: float = 250.0, hi: float = 6000.0) -> np.ndarray:
    """A robot's small loudspeaker: no bass below ``lo``, rolled off above ``hi``."""
    return _bandpass(x, lo, hi).astype(np.float32)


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
    room: bool = False          # room_rir instead of exp_rir
    drift: float = 0.0
    snr_db: float | None = None
    noise_kind: str = "white"
    rir: np.ndarray | None = None  # a precomputed response (shoebox_bank) instead of rt60's
    speaker: bool = False          # small_speaker band first
    # The microphone and its mount, after the room and the ambient noise
    # (both reach the capsule): a spectral tilt and resonances (random_mic).
    mic_tilt_db_per_oct: float = 0.0
    mic_eq: list[tuple[float, float, float]] | None = None
    # The path's colour, after the room and before the noise: a head or a
    # body beside the microphone, or air over distance, tilts the message
    # and not the ambient noise (sample_far_channel).
    path_tilt_db_per_oct: float = 0.0


def random_eq(rng: np.random.Generator, gain_db: tuple[float, float] = (-8.0, 8.0),
              max_bands: int = 2) -> list[tuple[float, float, float]]:
    """1..max_bands peaking bands (f0 log-uniform 150-5000 Hz, gain in gain_db,
    Q 0.5-2.5) for ChannelParams.eq: a loudspeaker's or microphone's colour."""
    return [(float(np.exp(rng.uniform(np.log(150), np.log(5000)))), float(rng.uniform(*gain_db)),
             float(rng.uniform(0.5, 2.5))) for _ in range(int(rng.integers(1, max_bands + 1)))]


# The receiver's equaliser (edge_runtime.equalize) straightens a window tilted
# by more than its deadband (2.5 dB/oct), so the ASR must read what is left:
# tilts up to about the deadband, which the co-training channel never drew.
MIC_TILT_DB_PER_OCT = 3.0


def tilt(x: np.ndarray, db_per_oct: float, pivot_hz: float = 1000.0, max_db: float = 12.0) -> np.ndarray:
    """A straight spectral slope through pivot_hz (0 dB there), at most
    +-max_db, applied in the frequency domain."""
    if not db_per_oct:
        return np.asarray(x, np.float32)
    f = np.fft.rfftfreq(len(x), 1.0 / SR)
    g_db = np.clip(db_per_oct * np.log2(np.maximum(f, 20.0) / pivot_hz), -max_db, max_db)
    return np.fft.irfft(np.fft.rfft(x) * 10 ** (g_db / 20), n=len(x)).astype(np.float32)


def random_mic(rng: np.random.Generator, p: ChannelParams) -> ChannelParams:
    """Give p a microphone: a tilt uniform in +-MIC_TILT_DB_PER_OCT and 1-3
    resonances or notches of a capsule, a mount or an ear-like housing
    (random_eq, +-10 dB). Parameters chosen from the equaliser's design, not
    from measured responses."""
    p.mic_tilt_db_per_oct = float(rng.uniform(-MIC_TILT_DB_PER_OCT, MIC_TILT_DB_PER_OCT))
    p.mic_eq = random_eq(rng, gain_db=(-10.0, 10.0), max_bands=3)
    return p


COLOURED_KINDS = ("white", "pink", "brown", "mixed")


def texture_or_coloured(rng: np.random.Generator, p_texture: float) -> str:
    """A noise kind: one of TEXTURE_KINDS with p_texture, else a coloured one
    (the harsh, room and far channels; one draw for the choice, one for the kind)."""
    return str(rng.choice(TEXTURE_KINDS)) if rng.random() < p_texture else str(rng.choice(list(COLOURED_KINDS)))


def sample_channel(rng: np.random.Generator, snr_range: tuple[float, float] = (-5.0, 30.0), p_clean: float = 0.05) -> ChannelParams:
    """The training distribution of the waveform channel."""
    if rng.random() < p_clean:
        return ChannelParams()
    p = ChannelParams(gain_db=float(rng.uniform(-12, 6)))
    if rng.random() < 0.5:
        p.eq = random_eq(rng)
    if rng.random() < 0.3:
        p.clip = ("hard", float(rng.uniform(0.2, 0.8))) if rng.random() < 0.6 else ("soft", float(rng.uniform(1.5, 6.0)))
    if rng.random() < 0.4:
        p.rt60, p.drr_db = float(rng.uniform(0.1, 0.9)), float(rng.uniform(-3, 10))
    if rng.random() < 0.5:
        p.drift = float(rng.uniform(-0.02, 0.02))
    if rng.random() < 0.85:
        p.snr_db = float(rng.uniform(*snr_range))
        p.noise_kind = str(rng.choice(list(COLOURED_KINDS)))
    return p


def sample_harsh_channel(rng: np.random.Generator) -> ChannelParams:
    """The receiver fine-tune's channel (exporter/finetune_asr.py): longer and
    less regular rooms (RT60 0.2-2.5 s log-uniform, room_rir), non-stationary
    noise textures, small-speaker EQ. No measured data is used here."""
    p = ChannelParams(gain_db=float(rng.uniform(-12, 6)))
    if rng.random() < 0.6:
        p.eq = random_eq(rng, gain_db=(-10.0, 8.0), max_bands=3)
    if rng.random() < 0.25:
        p.clip = ("hard", float(rng.uniform(0.2, 0.8))) if rng.random() < 0.6 else ("soft", float(rng.uniform(1.5, 6.0)))
    if rng.random() < 0.8:
        p.rt60 = float(np.exp(rng.uniform(np.log(0.2), np.log(2.5))))
        p.drr_db, p.room = float(rng.uniform(-6, 8)), True
    if rng.random() < 0.4:
        p.drift = float(rng.uniform(-0.02, 0.02))
    if rng.random() < 0.9:
        p.snr_db = float(rng.uniform(-3, 20))
        p.noise_kind = texture_or_coloured(rng, 0.6)
    return p


# sample_busy_channel's noise: kind -> probability.
BUSY_NOISE = {"crowd": 0.35, "babble": 0.25, "bursts": 0.15, "clicks": 0.1, "whine": 0.05, "mixed": 0.1}
# The loud channel (finetune_asr --p-loud): the busy channel with most of
# its noise in one band of the tokens' octaves.
LOUD_NOISE = {"band": 0.45, "crowd": 0.25, "babble": 0.1, "bursts": 0.1, "mixed": 0.1}


def _mild_channel(rng: np.random.Generator, p_room: float, p_drift: float,
                  p_speaker: float | None = None) -> ChannelParams:
    """The shared start of the busy and low channels, in their draw order:
    gain, a small speaker (with ``p_speaker``; no draw if None), speaker EQ
    (50 %), a mild room (``p_room``), drift (``p_drift``)."""
    p = ChannelParams(gain_db=float(rng.uniform(-12, 6)))
    if p_speaker is not None:
        p.speaker = bool(rng.random() < p_speaker)
    if rng.random() < 0.5:
        p.eq = random_eq(rng)
    if rng.random() < p_room:
        p.rt60, p.drr_db, p.room = float(rng.uniform(0.2, 0.8)), float(rng.uniform(0, 10)), True
    if rng.random() < p_drift:
        p.drift = float(rng.uniform(-0.02, 0.02))
    return p


def sample_busy_channel(rng: np.random.Generator, mix: dict[str, float] | None = None) -> ChannelParams:
    """Busy places (cafes, halls, kitchens): loud non-stationary noise,
    mostly crowds and talkers, at -8..6 dB, with a mild room (30 %), a small
    speaker (50 %) and microphone EQ. The harsh channel's textures sit at
    -3..20 dB and come with long rooms; a crowd at 0 dB is louder than the
    message in its peaks. ``mix``: the noise kinds' shares (BUSY_NOISE;
    LOUD_NOISE for the loud channel). No measured data is used here."""
    p = _mild_channel(rng, p_room=0.3, p_drift=0.3, p_speaker=0.5)
    mix = BUSY_NOISE if mix is None else mix
    p.noise_kind = str(rng.choice(list(mix), p=list(mix.values())))
    p.snr_db = float(rng.uniform(-12, -3)) if p.noise_kind == "mixed" else float(rng.uniform(-8, 6))
    return p


# sample_low_channel's noise: kind -> probability (the rows where the link
# fails first: broadband mixtures and talkers far above the message).
LOW_NOISE = {"mixed": 0.5, "babble": 0.25, "pink": 0.15, "white": 0.1}


def sample_low_channel(rng: np.random.Generator) -> ChannelParams:
    """Noise louder than the message: -13..-4 dB of LOW_NOISE, a mild room
    (20 %), drift (40 %), speaker EQ (50 %). The other channels put under 5 %
    of their items below -5 dB, where the default profile loses half its
    messages. No measured data is used here."""
    p = _mild_channel(rng, p_room=0.2, p_drift=0.4)
    p.noise_kind = str(rng.choice(list(LOW_NOISE), p=list(LOW_NOISE.values())))
    p.snr_db = float(rng.uniform(-13, -4))
    return p


def sample_voiced_channel(rng: np.random.Generator) -> ChannelParams:
    """A crowd that talks, shouts or cheers: voiced talkers (texture "voices",
    some over a roar) at -10..6 dB, with the busy channel's mild room (30 %),
    small speaker (50 %), speaker EQ and drift (30 %). The other channels'
    talkers are shaped noise, with no pitch. No measured data is used here."""
    p = _mild_channel(rng, p_room=0.3, p_drift=0.3, p_speaker=0.5)
    p.noise_kind = "voices"
    p.snr_db = float(rng.uniform(-10, 6))
    return p


# sample_far_channel's path tilt: +-this dB/octave. A head beside the
# microphone lifts 2-5 kHz and shadows the lows by about 6-8 dB/octave over the
# token band; the co-training and mic channels stay within +-3.
FAR_TILT_DB_PER_OCT = 8.0


def sample_far_channel(rng: np.random.Generator) -> ChannelParams:
    """Beyond the critical distance: a long, frequency-dependent room
    (room_rir, RT60 0.5-3 s log-uniform) whose tail is louder than the direct
    path (DRR -10..0 dB), a path tilt (60 %, +-FAR_TILT_DB_PER_OCT, on the
    message only), a small speaker (50 %), speaker EQ (50 %), drift (30 %),
    and textures or coloured noise at 0..20 dB (85 %). The harsh channel puts
    few items below -3 dB DRR with RT60 above 1 s. No measured data is used
    here."""
    p = ChannelParams(gain_db=float(rng.uniform(-12, 6)), speaker=bool(rng.random() < 0.5))
    if rng.random() < 0.5:
        p.eq = random_eq(rng)
    p.rt60 = float(np.exp(rng.uniform(np.log(0.5), np.log(3.0))))
    p.drr_db, p.room = float(rng.uniform(-10, 0)), True
    if rng.random() < 0.6:
        p.path_tilt_db_per_oct = float(rng.uniform(-FAR_TILT_DB_PER_OCT, FAR_TILT_DB_PER_OCT))
    if rng.random() < 0.3:
        p.drift = float(rng.uniform(-0.02, 0.02))
    if rng.random() < 0.85:
        p.snr_db = float(rng.uniform(0, 20))
        p.noise_kind = texture_or_coloured(rng, 0.5)
    return p


def shoebox_bank(n: int, seed: int, rt60: tuple[float, float] = (0.2, 1.5),
                 distance_m: tuple[float, float] = (0.5, 5.0), progress: bool = False) -> list[np.ndarray]:
    """n shoebox_rir responses, RT60 log-uniform and distance uniform in the
    ranges, drawn once: the image-source method takes ~0.3 s a response, too
    slow for every training item."""
    rng = np.random.default_rng([seed, 31])
    out = []
    for i in range(n):
        rt = float(np.exp(rng.uniform(np.log(rt60[0]), np.log(rt60[1]))))
        out.append(shoebox_rir(rt, float(rng.uniform(*distance_m)), rng))
        if progress and (i + 1) % 50 == 0:
            print(f"\r[rooms] {i + 1}/{n}", end="", file=sys.stderr, flush=True)
    if progress:
        print(file=sys.stderr)
    return out


@dataclass(frozen=True)
class RoomBanks:
    """Image-source responses for training and, drawn from another seed, for
    validation: validation hears rooms that training never did."""

    train: list[np.ndarray]
    val: list[np.ndarray]


def room_banks(n_train: int, seed: int, n_val: int = 16, progress: bool = False,
               val_seed: int | None = None) -> RoomBanks:
    """The banks of ``--p-room`` (artoo-train and artoo-finetune-asr alike).
    The validation bank is drawn from ``val_seed`` (default ``seed``) + 500."""
    vs = seed if val_seed is None else val_seed
    return RoomBanks(shoebox_bank(n_train, seed, progress=progress), shoebox_bank(n_val, vs + 500))


def sample_room_channel(rng: np.random.Generator, bank: list[np.ndarray]) -> ChannelParams:
    """Where robots live: a robot's small speaker (70%), an image-source room
    from ``bank`` (90%), a microphone's EQ, drift, and textures or coloured
    noise at -10..15 dB (a quarter of the items below -3 dB, for the robust
    rows). No measured data is used here."""
    p = ChannelParams(gain_db=float(rng.uniform(-12, 6)), speaker=bool(rng.random() < 0.7))
    if rng.random() < 0.5:
        p.eq = random_eq(rng)
    if bank and rng.random() < 0.9:
        p.rir = bank[int(rng.integers(len(bank)))]
    if rng.random() < 0.4:
        p.drift = float(rng.uniform(-0.02, 0.02))
    p.snr_db = float(rng.uniform(-10, -3)) if rng.random() < 0.25 else float(rng.uniform(-3, 15))
    p.noise_kind = texture_or_coloured(rng, 0.5)
    return p


def apply_channel(x: np.ndarray, p: ChannelParams, rng: np.random.Generator) -> np.ndarray:
    """Speaker (EQ, clipping) -> room (reverb) -> clock (drift) -> path tilt
    -> ambient noise -> microphone (tilt, resonances) -> mic gain.
    The input is assumed peak-normalised (the transmitter plays at 0.9 peak)."""
    clean_ref = active_power(x)
    y = np.asarray(x, np.float32)
    if p.speaker:
        y = small_speaker(y)
    for f0, g, q in p.eq or []:
        y = peaking_eq(y, f0, g, q)
    if p.clip:
        kind, v = p.clip
        y = hard_clip(y, v) if kind == "hard" else soft_clip(y, v)
    if p.rir is not None:
        y = convolve(y, p.rir)
    elif p.rt60:
        rir = room_rir(p.rt60, p.drr_db, rng) if p.room else exp_rir(p.rt60, drr_db=p.drr_db, rng=rng)
        y = convolve(y, rir)
    y = drift(y, p.drift)
    y = tilt(y, p.path_tilt_db_per_oct)
    if p.snr_db is not None:
        y = add_noise(y, p.snr_db, p.noise_kind, rng, ref_power=active_power(y) if clean_ref > 0 else None)
    y = tilt(y, p.mic_tilt_db_per_oct)
    for f0, g, q in p.mic_eq or []:
        y = peaking_eq(y, f0, g, q)
    return (y * 10 ** (p.gain_db / 20)).astype(np.float32)


def peak_normalize(x: np.ndarray, peak: float = 0.9) -> np.ndarray:
    m = float(np.max(np.abs(x))) if len(x) else 0.0
    return (x * (peak / m)).astype(np.float32) if m > 0 else np.asarray(x, np.float32)
