"""Export-friendly building blocks: attention written as plain MatMuls (so ONNX
export is clean and dynamic int8 quantisation reaches it), sinusoidal PE."""
from __future__ import annotations

import math

import torch
from torch import nn


def sinusoidal_pe(length: torch.Tensor | int, d: int, device=None) -> torch.Tensor:
    """(length, d) sinusoidal positional encoding; `length` may be a traced tensor."""
    pos = torch.arange(length, device=device, dtype=torch.float32).unsqueeze(1)
    div = torch.exp(torch.arange(0, d, 2, device=device, dtype=torch.float32) * (-math.log(10000.0) / d))
    ang = pos * div
    return torch.stack([torch.sin(ang), torch.cos(ang)], dim=-1).flatten(1)


class MultiHeadAttention(nn.Module):
    def __init__(self, d: int, heads: int, dropout: float = 0.0):
        super().__init__()
        assert d % heads == 0
        self.h, self.dk = heads, d // heads
        self.qkv = nn.Linear(d, 3 * d)
        self.out = nn.Linear(d, d)
        self.drop = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor, key_pad: torch.Tensor | None = None) -> torch.Tensor:
        b, t, d = x.shape
        q, k, v = self.qkv(x).reshape(b, t, 3, self.h, self.dk).permute(2, 0, 3, 1, 4)
        att = torch.matmul(q, k.transpose(-1, -2)) * (1.0 / math.sqrt(self.dk))
        if key_pad is not None:  # (b, t) True where padded
            att = att.masked_fill(key_pad[:, None, None, :], -1e4)
        att = self.drop(torch.softmax(att, dim=-1))
        y = torch.matmul(att, v).transpose(1, 2).reshape(b, t, d)
        return self.out(y)


class TransformerLayer(nn.Module):
    """Pre-norm Transformer encoder layer with GELU."""

    def __init__(self, d: int, ff: int, heads: int, dropout: float = 0.1):
        super().__init__()
        self.n1, self.n2 = nn.LayerNorm(d), nn.LayerNorm(d)
        self.att = MultiHeadAttention(d, heads, dropout)
        self.ff = nn.Sequential(nn.Linear(d, ff), nn.GELU(), nn.Dropout(dropout), nn.Linear(ff, d))
        self.drop = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor, key_pad: torch.Tensor | None = None) -> torch.Tensor:
        x = x + self.drop(self.att(self.n1(x), key_pad))
        return x + self.drop(self.ff(self.n2(x)))
