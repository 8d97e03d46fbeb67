"""Training losses: CTC through the receiver, masked L1 between mels, and the
TTS mel regularisers (energy, smoothness, band limit)."""
from __future__ import annotations

import torch
import torch.nn.functional as F

from edge_runtime import vocab



def ctc(asr: torch.nn.Module, mel: torch.Tensor, mel_len: torch.Tensor, tokens: torch.Tensor, tok_len: torch.Tensor) -> torch.Tensor:
    return ctc_of_logits(asr(mel, mel_len), asr.out_lengths(mel_len), tokens, tok_len)


def ctc_of_logits(logits: torch.Tensor, out_len: torch.Tensor, tokens: torch.Tensor, tok_len: torch.Tensor) -> torch.Tensor:
    """CTC of (B, T', vocab) logits whose valid lengths are ``out_len``."""
    lp = F.log_softmax(logits, dim=-1).transpose(0, 1)
    out_len = out_len.clamp(max=lp.shape[0])
    tgt = torch.cat([tokens[i, : tok_len[i]] for i in range(len(tok_len))])
    return F.ctc_loss(lp, tgt, out_len, tok_len, blank=vocab.BLANK, zero_infinity=True)


def frame_kl(teacher_logits: torch.Tensor, student_logits: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
    """Mean over valid frames of KL(teacher || student) between two receivers'
    CTC posteriors at the same frame rate (frame t of one is frame t of the
    other; the longer output is cut to the shorter, they differ by at most one
    frame at the end). Distillation: every frame says which symbol, or blank,
    the teacher hears there, a far denser signal than CTC's sequence alone."""
    t = min(teacher_logits.shape[1], student_logits.shape[1])
    p = F.log_softmax(teacher_logits[:, :t], dim=-1)
    q = F.log_softmax(student_logits[:, :t], dim=-1)
    kl = (p.exp() * (p - q)).sum(-1)                                  # (B, t)
    valid = (torch.arange(t)[None] < lengths.clamp(max=t)[:, None]).float()
    return (kl * valid).sum() / valid.sum().clamp(min=1)


def masked_l1(a: torch.Tensor, b: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
    t = min(a.shape[1], b.shape[1])
    valid = (torch.arange(t)[None] < lengths[:, None]).float().unsqueeze(-1)
    return ((a[:, :t] - b[:, :t]).abs() * valid).sum() / (valid.sum() * a.shape[-1]).clamp(min=1)


def regularisers(m: torch.Tensor, lengths: torch.Tensor) -> dict[str, torch.Tensor]:
    valid = (torch.arange(m.shape[1])[None] < lengths[:, None]).float()
    e = m.mean(-1)
    n = valid.sum().clamp(min=1)
    energy = ((F.relu(0.3 - e) + F.relu(e - 4.0)) * valid).sum() / n
    smooth = ((m[:, 1:] - m[:, :-1]).abs().mean(-1) * valid[:, 1:]).sum() / n
    band_from = int(0.7 * m.shape[-1])
    band = (m[..., band_from:].clamp(min=0).mean(-1) * valid).sum() / n
    return {"energy": energy, "smooth": smooth, "band": band}
