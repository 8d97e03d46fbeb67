"""Training data for the co-trained networks: the over-the-air framing of a
payload, the receive window the ASR sees (channel, preamble cut, log-mel),
padding, the endless PS batches built in a worker process, and the
differentiable mel-domain augmentation applied to them.

Shared by artoo-train (exporter/train.py), the ASR fine-tuning
(exporter/finetune_asr.py) and the duration calibration (exporter/durations.py).
"""
from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from edge_runtime import framing, vocab
from edge_runtime.config import AUDIO, FRAME
from edge_runtime.mel import logmel, normalize_rms
from edge_runtime.preamble import assemble, message_offset
from edge_runtime.synth import synthesize

from . import channel as ch

FPT = AUDIO.frames_per_token


def framed(payload: list[int], rng: np.random.Generator) -> list[int]:
    """One over-the-air segment of a payload (edge_runtime.framing, Frame v2):
    random sender, destination, sequence number and FEC level; for a payload
    longer than one segment, a random one of its segments. The networks learn
    to carry whatever the frame puts there (header digits, speakable parity)."""
    level = int(rng.choice(framing.LEVELS))
    segs = framing.encode_message(payload, int(rng.integers(0, 1 << 16)),
                                  sender=int(rng.integers(0, 64)), dest=int(rng.integers(0, 64)),
                                  level=level)
    return segs[int(rng.integers(0, len(segs)))]


def receive_window(token_audio: np.ndarray, p: ch.ChannelParams, rng: np.random.Generator) -> np.ndarray:
    """What the receiver's ASR sees: the full transmission through the channel,
    cut where the preamble detector would put the first token (+-10 ms), RMS
    normalised, as a log-mel."""
    tx = assemble(token_audio)
    rx = ch.apply_channel(tx, p, rng)
    r = 1.0 + p.drift
    start = int(round(message_offset() * r)) + int(rng.integers(-160, 161))
    length = int(len(token_audio) * r) + int(rng.integers(0, int(FRAME.tail_s * AUDIO.sample_rate)))
    win = rx[max(0, start) : max(0, start) + length]
    return logmel(normalize_rms(win))


class PSBatches(torch.utils.data.IterableDataset):
    """Endless PS batches, built in a worker process (the numpy channel runs
    while the main process does the model maths)."""

    def __init__(self, msgs: list[list[int]], batch: int, seed: int, snr=(-8.0, 30.0)):
        self.msgs, self.batch, self.seed, self.snr = msgs, batch, seed, snr

    def __iter__(self):
        torch.set_num_threads(1)
        rng = np.random.default_rng(self.seed)
        # Length buckets: a batch holds messages of similar length, so padding
        # (and the TTS decoder's quadratic attention over it) stays small.
        order = np.argsort([len(m) for m in self.msgs], kind="stable")
        span = max(self.batch * 4, 1)
        while True:
            lo = int(rng.integers(0, max(1, len(order) - span)))
            pick = order[lo + rng.integers(0, min(span, len(order)), size=self.batch)]
            yield make_ps_batch([self.msgs[i] for i in pick], rng, self.snr)


def pad_stack(arrs: list[np.ndarray], value: float = 0.0) -> tuple[torch.Tensor, torch.Tensor]:
    n = max(len(a) for a in arrs)
    out = np.full((len(arrs), n) + arrs[0].shape[1:], value, dtype=np.float32 if arrs[0].dtype != np.int64 else np.int64)
    for i, a in enumerate(arrs):
        out[i, : len(a)] = a
    return torch.from_numpy(out), torch.tensor([len(a) for a in arrs])


def make_ps_batch(payloads: list[list[int]], rng: np.random.Generator, snr) -> dict:
    seqs = [framed(p, rng) for p in payloads]
    tokens, tok_len = pad_stack([np.array(s, np.int64) for s in seqs], vocab.PAD)
    targets, rx = [], []
    for s in seqs:
        wav = synthesize(s)
        targets.append(logmel(normalize_rms(wav))[: len(s) * FPT])
        rx.append(receive_window(wav, ch.sample_channel(rng, snr), rng))
    target, _ = pad_stack(targets)
    ps_rx, ps_len = pad_stack(rx)
    return {"tokens": tokens, "tok_len": tok_len, "ps_target": target, "ps_rx": ps_rx, "ps_len": ps_len}


# ----------------------------------------------------------------------------- augment
def mel_augment(m: torch.Tensor, lengths: torch.Tensor, snr_db: float | None, gen: torch.Generator, strong: bool) -> torch.Tensor:
    """Differentiable mel-domain channel: noise at snr_db, SpecAugment, blur, shift."""
    b, t, f = m.shape
    if snr_db is not None:
        p = torch.expm1(torch.clamp(m, min=0.0))
        valid = (torch.arange(t)[None] < lengths[:, None]).float().unsqueeze(-1)
        sig = (p * valid).sum((1, 2)) / (valid.sum((1, 2)) * f).clamp(min=1)
        snr = torch.full((b,), float(snr_db)) + torch.rand(b, generator=gen) * 10.0
        lvl = (sig / 10 ** (snr / 10)).view(b, 1, 1)
        noise = lvl * torch.distributions.Exponential(1.0).sample((b, t, f))  # |gaussian|^2 per bin
        m = torch.log1p(p + noise)
    if strong:
        k = torch.rand(b, 1, 1, generator=gen) * 0.25
        blurred = F.pad(m.transpose(1, 2), (1, 1), mode="replicate")
        blurred = (k * blurred[..., :-2].transpose(1, 2) + (1 - 2 * k) * m + k * blurred[..., 2:].transpose(1, 2))
        m = blurred
        shift = int(torch.randint(-2, 3, (1,), generator=gen))
        m = torch.roll(m, shift, dims=1)
    mask = torch.ones_like(m)
    for i in range(b):
        for _ in range(2 if strong else 1):
            w = int(torch.randint(0, 5, (1,), generator=gen))
            f0 = int(torch.randint(0, f - w + 1, (1,), generator=gen))
            mask[i, :, f0 : f0 + w] = 0
        w = int(torch.randint(0, 6, (1,), generator=gen))
        t0 = int(torch.randint(0, max(1, int(lengths[i]) - w), (1,), generator=gen))
        mask[i, t0 : t0 + w] = 0
    return m * mask
