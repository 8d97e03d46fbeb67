"""A differentiable room in the mel domain, so the TTS's gradient sees what a
room does to its chips.

The waveform path of artoo-train (Griffin-Lim, the numpy room channel) is not
differentiable, and its straight-through gradient treats the room as the
identity: it tells the TTS nothing about echo. Here a room is the textbook
diffuse tail in the power domain, per mel band: the direct frame plus an
exponentially decaying sum of the frames before it,

    P_rx[t] = (P[t] + A * sum_{j>=1} g^j P[t - j]) / (1 + E),   g = 10^(-6 hop / RT60),

with A set so that the tail carries E = 10^(-DRR / 10) of the direct energy,
and high bands decaying faster (air and wall absorption). Dividing by
1 + E keeps the level, as the receiver's gain would. Phase, early
reflections and comb filtering are not modelled: the waveform path still
trains the receiver on those, this only gives the transmitter a gradient.
"""
from __future__ import annotations

import torch

from edge_runtime.config import AUDIO

HOP_S = AUDIO.hop / AUDIO.sample_rate


def tail_kernels(rt60_s: torch.Tensor, drr_db: torch.Tensor, n_mels: int, length: int,
                 hf_ratio: float = 0.6) -> torch.Tensor:
    """(B, n_mels, length) power kernels: 1 at lag 0, the decaying tail after.
    ``hf_ratio``: the top band's RT60 as a fraction of the bottom band's."""
    band = torch.linspace(1.0, hf_ratio, n_mels)                          # RT60 scale per band
    rt = rt60_s.view(-1, 1, 1) * band.view(1, -1, 1)                      # (B, F, 1)
    lag = torch.arange(1, length, dtype=torch.float32).view(1, 1, -1)     # (1, 1, L-1)
    g = torch.pow(10.0, -6.0 * HOP_S / rt)                               # power decay per frame
    tail = torch.pow(g, lag)
    e = torch.pow(10.0, -drr_db / 10.0).view(-1, 1, 1)
    tail = tail * (e / tail.sum(-1, keepdim=True).clamp(min=1e-12))
    return torch.cat([torch.ones_like(tail[..., :1]), tail], dim=-1) / (1.0 + e)


def reverberate(logmel: torch.Tensor, rt60_s: torch.Tensor, drr_db: torch.Tensor,
                max_tail_s: float = 1.5) -> torch.Tensor:
    """(B, T, n_mels) log(1 + power) mels through each item's diffuse tail;
    same shape, differentiable in ``logmel`` (an FFT convolution along time)."""
    b, t, f = logmel.shape
    p = torch.expm1(torch.clamp(logmel, min=0.0)).transpose(1, 2)        # (B, F, T)
    length = max(2, min(t, int(round(max_tail_s / HOP_S))))
    k = tail_kernels(rt60_s, drr_db, f, length).to(p.dtype)
    n = t + length
    y = torch.fft.irfft(torch.fft.rfft(p, n=n) * torch.fft.rfft(k, n=n), n=n)[..., :t]
    return torch.log1p(y.clamp(min=0.0)).transpose(1, 2)


def sample_rooms(b: int, gen: torch.Generator, rt60_s: tuple[float, float] = (0.2, 1.5),
                 drr_db: tuple[float, float] = (-5.0, 10.0)) -> tuple[torch.Tensor, torch.Tensor]:
    """(rt60, drr) for b items, uniform in the given ranges (issue "Codec v2": RT60 up to 2.5 s,
    DRR -5..+10 dB; the cap here is the kernel's 1.5 s)."""
    u = torch.rand(2, b, generator=gen)
    return rt60_s[0] + u[0] * (rt60_s[1] - rt60_s[0]), drr_db[0] + u[1] * (drr_db[1] - drr_db[0])
