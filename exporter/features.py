"""Torch twins of the numpy core's mel front end and Griffin-Lim.

They take their filterbank, pseudo-inverse and window from edge_runtime, so
there is one definition; tests/test_parity.py holds them to the numpy core.
"""
from __future__ import annotations

import numpy as np
import torch

from edge_runtime.config import AUDIO, AudioConfig
from edge_runtime.mel import hann, mel_filterbank, mel_pinv


class TorchFrontEnd:
    def __init__(self, cfg: AudioConfig = AUDIO, device: str | torch.device = "cpu"):
        self.cfg = cfg
        self.device = torch.device(device)
        self.fb = torch.from_numpy(np.array(mel_filterbank(cfg))).to(self.device)  # (M, F)
        self.pinv = torch.from_numpy(np.array(mel_pinv(cfg))).to(self.device)  # (F, M)
        self.window = torch.from_numpy(np.array(hann(cfg.n_fft))).to(self.device)

    def stft(self, wav: torch.Tensor) -> torch.Tensor:
        """(B, N) -> complex (B, frames, bins)."""
        s = torch.stft(wav, self.cfg.n_fft, self.cfg.hop, window=self.window, center=True, pad_mode="reflect", return_complex=True)
        return s.transpose(1, 2)

    def istft(self, spec: torch.Tensor, length: int) -> torch.Tensor:
        return torch.istft(spec.transpose(1, 2), self.cfg.n_fft, self.cfg.hop, window=self.window, center=True, length=length)

    def logmel(self, wav: torch.Tensor) -> torch.Tensor:
        """(B, N) -> (B, frames, n_mels) log(1 + mel power)."""
        s = self.stft(wav)
        power = s.real**2 + s.imag**2
        return torch.log1p(power @ self.fb.T)

    def mel_to_magnitude(self, logmel: torch.Tensor) -> torch.Tensor:
        power = torch.clamp(torch.expm1(torch.clamp(logmel, 0.0, 30.0)) @ self.pinv.T, min=0.0)
        return torch.sqrt(power)

    @torch.no_grad()
    def griffin_lim(self, logmel: torch.Tensor, n_iter: int = AUDIO.gl_iters, momentum: float = AUDIO.gl_momentum) -> torch.Tensor:
        """Batched fast Griffin-Lim: (B, frames, n_mels) -> (B, (frames-1)*hop)."""
        mag = self.mel_to_magnitude(logmel)
        b, nf, nb = mag.shape
        length = (nf - 1) * self.cfg.hop
        rng = np.random.default_rng(0)
        ph = rng.random((1024, nb))
        ph = np.resize(ph, (nf, nb)) if nf > 1024 else ph[:nf]
        angles = torch.polar(torch.ones(nf, nb), torch.from_numpy(2 * np.pi * ph).float()).to(self.device)
        angles = angles.unsqueeze(0).expand(b, nf, nb)
        prev = torch.zeros_like(angles)
        beta = momentum / (1.0 + momentum)
        for _ in range(n_iter):
            wav = self.istft(mag * angles, length)
            rebuilt = self.stft(wav)[:, :nf]
            a = rebuilt - beta * prev
            angles = a / torch.clamp(a.abs(), min=1e-8)
            prev = rebuilt
        return self.istft(mag * angles, length)
