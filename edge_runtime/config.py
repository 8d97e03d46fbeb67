"""The one source of truth for every audio and framing constant.

Training (exporter/) and the device (edge_runtime/) both read these values; the
exporter copies them into models/artoo.json so a shipped model carries the
settings it was trained with.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass


@dataclass(frozen=True)
class AudioConfig:
    sample_rate: int = 16_000
    n_fft: int = 512
    hop: int = 160
    n_mels: int = 40
    f_min: float = 0.0
    f_max: float = 8_000.0
    # Griffin-Lim: 8 fast-GL (momentum) iterations, not the paper's 32. On 400
    # validation messages through the shipped ASR, 8 iterations scored the same
    # CER as 32 under RT60 reverb, the combined channel and 0 dB noise
    # (docs/results.md); a quarter of the iterations is what brings the
    # transmit path under 25 ms on one core.
    gl_iters: int = 8
    gl_momentum: float = 0.99
    # Procedural synthesizer chip: 60 ms = 960 samples = 6 hops.
    chip_samples: int = 960
    fade_samples: int = 80  # 5 ms
    # Receiver level normalisation (RMS of the analysis window), shared by
    # training so the ASR sees the same scale on the bench and on the robot.
    target_rms: float = 0.1

    @property
    def frames_per_token(self) -> int:
        return self.chip_samples // self.hop

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class FrameConfig:
    """Over-the-air frame layout (see edge_runtime/framing.py)."""

    preamble_s: float = 0.1          # linear chirp length
    preamble_f0: float = 600.0       # chirp start (Hz)
    preamble_f1: float = 3600.0      # chirp end (Hz)
    guard_s: float = 0.02            # silence between chirp and tokens
    lead_s: float = 0.1              # silence before the chirp (playback start-up)
    tail_s: float = 0.15             # silence after the tokens (PortAudio drops ~30 ms)
    max_tts_frames: int = 300        # TTS/ASR model window
    # SOS..EOS of one segment, inclusive (edge_runtime/framing.py): the 50-chip
    # model window less two chips of margin; the longest segment trained on.
    max_segment_tokens: int = 48
    # How far (±) the detector searches in clock drift.
    max_drift: float = 0.02

    def to_dict(self) -> dict:
        return asdict(self)


AUDIO = AudioConfig()
FRAME = FrameConfig()
