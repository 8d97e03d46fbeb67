"""The two networks: a FastSpeech-style TTS transmitter and a Conformer-CTC
ASR receiver, sized as in the paper (about 1.18M and 0.94M parameters).

Pointwise projections are nn.Linear (ONNX MatMul) rather than 1x1 Conv, so
MatMul-only dynamic int8 quantisation covers almost every weight and the
ConvInteger/u8 trap of onnxruntime never arises.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torch import nn

from edge_runtime.config import AUDIO, FRAME
from edge_runtime.vocab import BLANK, PAD, VOCAB_SIZE

from .layers import MultiHeadAttention, TransformerLayer, sinusoidal_pe


@dataclass(frozen=True)
class TTSConfig:
    vocab: int = VOCAB_SIZE
    d: int = 128
    ff: int = 256
    heads: int = 4
    enc_layers: int = 4
    dec_layers: int = 4
    n_mels: int = AUDIO.n_mels
    max_frames: int = FRAME.max_tts_frames
    dur_hidden: int = 128
    dropout: float = 0.1


@dataclass(frozen=True)
class ASRConfig:
    vocab: int = VOCAB_SIZE
    n_mels: int = AUDIO.n_mels
    sub_channels: int = 32
    d: int = 128
    ff: int = 192
    heads: int = 4
    blocks: int = 4
    kernel: int = 15
    dropout: float = 0.1
    # Mel frames per CTC frame: 4 (40 ms, the paper's), 2 (20 ms) or 1 (10 ms). A token
    # needs at least one CTC frame, a doubled token two plus a blank, so the
    # shortest chip a receiver can read is set here (edge_runtime.profiles).
    time_stride: int = 4
    # CTC frames per encoder frame: the head emits this many frames per
    # conformer frame, so a stride-4 encoder (40 ms) gives 20 ms CTC frames
    # at 2 for the cost of a wider head, where a stride-2 encoder would pay
    # for twice the conformer frames. 1: the head of every receiver before it.
    ctc_upsample: int = 1


def length_regulate(h: torch.Tensor, durations: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Expand token states by integer durations with an alignment matrix.

    h: (B, L, d); durations: (B, L) int64, 0 for padding. Returns (B, T, d) and
    the frame padding mask (B, T). No loops, no .item(), no repeat_interleave:
    exports to ONNX with a dynamic T = max_b sum(durations[b]).
    """
    end = torch.cumsum(durations, dim=1)  # (B, L)
    start = end - durations
    total = end[:, -1]  # (B,)
    t_max = torch.max(total)
    t = torch.arange(t_max, device=h.device).view(1, -1, 1)  # (1, T, 1)
    align = ((t >= start.unsqueeze(1)) & (t < end.unsqueeze(1))).to(h.dtype)  # (B, T, L)
    frames = torch.matmul(align, h)
    pad = t.squeeze(-1) >= total.unsqueeze(1)
    return frames, pad


class DurationPredictor(nn.Module):
    """Two Conv1d layers with BatchNorm, predicting log(1 + duration)."""

    def __init__(self, d: int, hidden: int, dropout: float):
        super().__init__()
        self.c1 = nn.Conv1d(d, hidden, 3, padding=1)
        self.b1 = nn.BatchNorm1d(hidden)
        self.c2 = nn.Conv1d(hidden, hidden, 3, padding=1)
        self.b2 = nn.BatchNorm1d(hidden)
        self.drop = nn.Dropout(dropout)
        self.proj = nn.Linear(hidden, 1)

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        x = h.transpose(1, 2)
        x = self.drop(torch.relu(self.b1(self.c1(x))))
        x = self.drop(torch.relu(self.b2(self.c2(x))))
        return self.proj(x.transpose(1, 2)).squeeze(-1)


class TTS(nn.Module):
    def __init__(self, cfg: TTSConfig = TTSConfig()):
        super().__init__()
        self.cfg = cfg
        self.embed = nn.Embedding(cfg.vocab, cfg.d, padding_idx=PAD)
        self.encoder = nn.ModuleList(TransformerLayer(cfg.d, cfg.ff, cfg.heads, cfg.dropout) for _ in range(cfg.enc_layers))
        self.duration = DurationPredictor(cfg.d, cfg.dur_hidden, cfg.dropout)
        self.decoder = nn.ModuleList(TransformerLayer(cfg.d, cfg.ff, cfg.heads, cfg.dropout) for _ in range(cfg.dec_layers))
        self.norm = nn.LayerNorm(cfg.d)
        self.proj = nn.Linear(cfg.d, cfg.n_mels)

    def encode(self, tokens: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        pad = tokens == PAD
        x = self.embed(tokens) * (self.cfg.d**0.5) + sinusoidal_pe(tokens.shape[1], self.cfg.d, tokens.device)
        for layer in self.encoder:
            x = layer(x, pad)
        return x, pad

    def predict_durations(self, log_dur: torch.Tensor, pad: torch.Tensor,
                          length_scale: torch.Tensor | float | None = None) -> torch.Tensor:
        """Frames per token. ``length_scale`` (piper's convention: > 1 slower)
        scales the *rounded* prediction, so a calibrated 6-frame chip becomes
        exactly round(6 * scale) frames, the same for every token."""
        d = torch.clamp(torch.round(torch.exp(log_dur) - 1.0), min=1.0)
        if length_scale is not None:
            d = torch.clamp(torch.round(d * length_scale), min=1.0)
        return d.to(torch.int64).masked_fill(pad, 0)

    def forward(
        self, tokens: torch.Tensor, durations: torch.Tensor | None = None,
        length_scale: torch.Tensor | float | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """tokens (B, L) padded with PAD. Returns mel (B, T, n_mels), frame pad
        mask (B, T) and predicted log(1+duration) (B, L). `durations` (teacher)
        overrides the predictor, as in FastSpeech training; otherwise
        `length_scale` scales the predicted durations (predict_durations)."""
        h, pad = self.encode(tokens)
        log_dur = self.duration(h)
        if durations is None:
            durations = self.predict_durations(log_dur, pad, length_scale)
        mel, fpad = self.decode(h, durations)
        return mel, fpad, log_dur

    def decode(self, h: torch.Tensor, durations: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Encoder states (B, L, d) and frames per token -> mel (B, T, n_mels), frame pad mask."""
        frames, fpad = length_regulate(h, durations)
        x = frames + sinusoidal_pe(frames.shape[1], self.cfg.d, frames.device)
        for layer in self.decoder:
            x = layer(x, fpad)
        mel = self.proj(self.norm(x)).masked_fill(fpad.unsqueeze(-1), 0.0)
        return mel, fpad


class FeedForward(nn.Module):
    def __init__(self, d: int, ff: int, dropout: float):
        super().__init__()
        self.net = nn.Sequential(nn.LayerNorm(d), nn.Linear(d, ff), nn.SiLU(), nn.Dropout(dropout), nn.Linear(ff, d), nn.Dropout(dropout))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


class ConvModule(nn.Module):
    def __init__(self, d: int, kernel: int, dropout: float):
        super().__init__()
        self.norm = nn.LayerNorm(d)
        self.pw1 = nn.Linear(d, 2 * d)
        self.dw = nn.Conv1d(d, d, kernel, padding=kernel // 2, groups=d)
        self.bn = nn.BatchNorm1d(d)
        self.pw2 = nn.Linear(d, d)
        self.drop = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor, pad: torch.Tensor | None) -> torch.Tensor:
        y = nn.functional.glu(self.pw1(self.norm(x)), dim=-1)
        if pad is not None:
            y = y.masked_fill(pad.unsqueeze(-1), 0.0)
        y = nn.functional.silu(self.bn(self.dw(y.transpose(1, 2)))).transpose(1, 2)
        return self.drop(self.pw2(y))


class ConformerBlock(nn.Module):
    def __init__(self, cfg: ASRConfig):
        super().__init__()
        self.ff1 = FeedForward(cfg.d, cfg.ff, cfg.dropout)
        self.att_norm = nn.LayerNorm(cfg.d)
        self.att = MultiHeadAttention(cfg.d, cfg.heads, cfg.dropout)
        self.conv = ConvModule(cfg.d, cfg.kernel, cfg.dropout)
        self.ff2 = FeedForward(cfg.d, cfg.ff, cfg.dropout)
        self.norm = nn.LayerNorm(cfg.d)
        self.drop = nn.Dropout(cfg.dropout)

    def forward(self, x: torch.Tensor, pad: torch.Tensor | None = None) -> torch.Tensor:
        x = x + 0.5 * self.ff1(x)
        x = x + self.drop(self.att(self.att_norm(x), pad))
        x = x + self.conv(x, pad)
        x = x + 0.5 * self.ff2(x)
        return self.norm(x)


class ASR(nn.Module):
    def __init__(self, cfg: ASRConfig = ASRConfig()):
        super().__init__()
        self.cfg = cfg
        c = cfg.sub_channels
        if cfg.time_stride not in (1, 2, 4):
            raise ValueError(f"time_stride must be 1, 2 or 4, got {cfg.time_stride}")
        if cfg.ctc_upsample not in (1, 2):
            raise ValueError(f"ctc_upsample must be 1 or 2, got {cfg.ctc_upsample}")
        # The convs keep their kernels whatever the stride, so a receiver of
        # one stride warm-starts another weight for weight.
        t1 = 1 if cfg.time_stride == 1 else 2
        t2 = 2 if cfg.time_stride == 4 else 1
        self._time_halvings = (t1, t2).count(2)
        self.sub = nn.Sequential(nn.Conv2d(1, c, 3, stride=(t1, 2), padding=1), nn.GELU(),
                                 nn.Conv2d(c, c, 3, stride=(t2, 2), padding=1), nn.GELU())
        f = ((cfg.n_mels + 1) // 2 + 1) // 2
        self.sub_proj = nn.Linear(c * f, cfg.d)
        self.blocks = nn.ModuleList(ConformerBlock(cfg) for _ in range(cfg.blocks))
        self.head = nn.Linear(cfg.d, cfg.vocab * cfg.ctc_upsample)

    def encoder_lengths(self, lengths: torch.Tensor) -> torch.Tensor:
        """Conformer frames of inputs of ``lengths`` mel frames."""
        for _ in range(self._time_halvings):
            lengths = torch.div(lengths - 1, 2, rounding_mode="floor") + 1
        return lengths

    def out_lengths(self, lengths: torch.Tensor) -> torch.Tensor:
        """CTC frames of inputs of ``lengths`` mel frames."""
        return self.encoder_lengths(lengths) * self.cfg.ctc_upsample

    def forward(self, mel: torch.Tensor, lengths: torch.Tensor | None = None) -> torch.Tensor:
        """mel (B, T, n_mels) -> CTC logits (B, T', vocab)."""
        x = self.sub(mel.unsqueeze(1))  # (B, C, T', F')
        b, c, t, f = x.shape
        x = self.sub_proj(x.permute(0, 2, 1, 3).reshape(b, t, c * f))
        x = x + sinusoidal_pe(t, self.cfg.d, x.device)
        pad = None
        if lengths is not None:
            pad = torch.arange(t, device=x.device)[None] >= self.encoder_lengths(lengths)[:, None]
        for blk in self.blocks:
            x = blk(x, pad)
        y = self.head(x)   # (B, T', up * vocab): frame t's sub-frames side by side
        if self.cfg.ctc_upsample == 1:   # no reshape: a one-frame receiver's graph stays as it was
            return y
        return y.reshape(b, t * self.cfg.ctc_upsample, self.cfg.vocab)


def upsample_head(state: dict[str, torch.Tensor], up: int, vocab: int = VOCAB_SIZE) -> dict[str, torch.Tensor]:
    """An ASR state dict with its one-frame head tiled ``up`` times: every
    sub-frame starts as the frame it came from, so a receiver warm-started
    this way at first reads exactly what its base read (greedy CTC collapses
    the repeats). A head that is already ``up`` frames wide is returned as is."""
    w, b = state["head.weight"], state["head.bias"]
    if w.shape[0] == up * vocab:
        return state
    if w.shape[0] != vocab:
        raise ValueError(f"head of {w.shape[0]} outputs is neither {vocab} nor {up} x {vocab}")
    return {**state, "head.weight": w.repeat(up, 1), "head.bias": b.repeat(up)}


def count_params(m: nn.Module) -> int:
    return sum(p.numel() for p in m.parameters())


def config_dict(cfg) -> dict:
    return asdict(cfg)


__all__ = ["TTS", "ASR", "TTSConfig", "ASRConfig", "length_regulate", "upsample_head", "count_params", "BLANK"]
