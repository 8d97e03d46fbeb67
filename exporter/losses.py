"""Training losses: CTC through the receiver, masked L1 between mels, and the
TTS mel regularisers (energy, smoothness, band limit)."""
from __future__ import annotations

import torch
import torch.nn.functional as F

from edge_runtime import vocab



def ctc(asr: torch.nn.Module, mel: torch.Tensor, mel_len: torch.Tensor, tokens: torch.Tensor, tok_len: torch.Tensor) -> torch.Tensor:
    logits = asr(mel, mel_len)
    lp = F.log_softmax(logits, dim=-1).transpose(0, 1)
    out_len = asr.out_lengths(mel_len).clamp(max=lp.shape[0])
    tgt = torch.cat([tokens[i, : tok_len[i]] for i in range(len(tok_len))])
    return F.ctc_loss(lp, tgt, out_len, tok_len, blank=vocab.BLANK, zero_infinity=True)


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
