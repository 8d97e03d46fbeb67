"""artoo-finetune-asr: adapt the receiver (ASR) to harsher rooms and noise,
with the transmitter (TTS) frozen, so nothing already on the air changes.

    python -m exporter.finetune_asr --checkpoint models/artoo.pt --steps 3000 --out runs/ft

Why: the co-trained ASR saw reverb in 40% of its items (exp_rir, RT60 <= 0.9 s)
and stationary noise only; the measured rooms of realdata/ (evaluation only)
ring longer and less regularly, and real noise comes in bursts. This stage
trains on the deployment path's own audio: the frozen TTS's mel -> numpy
Griffin-Lim (AUDIO.gl_iters, as the transmitter plays it), cached once for
``--cache`` training messages, then every step a fresh channel draw, half from
the co-training channel (channel.sample_channel) and half from
channel.sample_harsh_channel (room_rir up to RT60 2.5 s, synthetic noise
textures), and with ``--p-room`` from channel.sample_room_channel
(image-source shoeboxes 0.5-5 m, a small speaker, noise down to -10 dB),
``--p-busy``/``--p-loud`` from the busy-place channels (sample_busy_channel),
``--p-low`` from noise louder than the message (sample_low_channel),
``--p-far`` from far, reverberant rooms (sample_far_channel),
``--p-voiced`` from voiced talkers and shouters (sample_voiced_channel),
and with ``--p-mic`` any item also through a microphone (channel.random_mic),
cut and normalised as the receiver does (data.receive_window). ``--fpt``
speaks the cache at several chip lengths; with ``--read-stretch 2`` the fast
chips are read as a bundle exported with ``--asr-stretch 2`` reads them, every
log-mel frame twice (read_as_receiver).

Writes OUT/last.pt every --ckpt-every steps (resumable with --resume) and
OUT/best.pt (the lowest mean validation CER, checked every --val-every steps on
fixed channel draws), both complete checkpoints for artoo-export;
OUT/metrics.jsonl holds the losses and validation CERs.
"""
from __future__ import annotations

import argparse
import copy
from dataclasses import asdict, dataclass
import json
import logging
import math
import sys
import time
from pathlib import Path
from typing import Iterator, Sequence, TextIO

import numpy as np
import torch

from edge_runtime import framing, vocab
from edge_runtime.config import AUDIO, FRAME
from edge_runtime.griffinlim import vocode
from edge_runtime.mel import stretch_frames

from . import channel as ch
from .corpus import build_corpus, random_payload
from .metrics import corpus_cer
from .models import ASR, TTS, ASRConfig, TTSConfig, upsample_head
from .data import framed, pad_stack, receive_window
from .losses import ctc, ctc_of_logits, frame_kl

log = logging.getLogger("artoo.finetune")

VAL_CHANNELS = ("train", "harsh", "rt60_1.2s", "random_ids", "doubled")
# Validation sets spoken at another rate than the shipped chip (--fpt): name ->
# (frames per token, channel kind). A run validates the rates within its
# --fpt range only, and the room-kind ones with --p-room.
RATE_CHANNELS = {"fast": (3, "train"), "slow": (9, "harsh"), "fast_room": (3, "room"),
                 "fastest": (2, "train")}
# Every validation set's name, in a fixed order: its index seeds the set's
# channel draws, so no two sets share a random stream (new names go last).
VAL_SET_NAMES = VAL_CHANNELS + ("room", "busy", "loud", "fast", "slow", "mic", "fast_room", "low", "far",
                                 "voiced", "fastest")


def validation_rng(seed: int, name: str) -> np.random.Generator:
    """The channel-draw stream of validation set ``name``. (Until stage 7 the
    stream was seeded by len(name), so "train"/"harsh" and
    "room"/"busy"/"loud" drew the same SNRs, rooms and gains.)"""
    return np.random.default_rng([seed, 100 + VAL_SET_NAMES.index(name)])


def fitting_fpt(n_tokens: int, fpt: int) -> int:
    """The largest frames-per-token <= fpt at which n_tokens fit the model window."""
    return max(1, min(int(fpt), FRAME.max_tts_frames // max(1, n_tokens)))


def token_audio_cache(tts: TTS, payloads: list[list[int]], seed: int, progress: bool = True,
                      fpts: Sequence[int] = (AUDIO.frames_per_token,)) -> list[tuple[list[int], np.ndarray, int]]:
    """(framed tokens, transmitter audio, frames per token) for each payload,
    deployment path. Each item is spoken at one of ``fpts`` frames per token
    (drawn uniformly; the speaking-rate profiles' range), lowered where it
    would overflow the window."""
    rng = np.random.default_rng([seed, 77])
    out = []
    t0 = time.time()
    with torch.no_grad():
        for i, p in enumerate(payloads):
            seq = framed(p, rng)
            fpt = fitting_fpt(len(seq), int(fpts[int(rng.integers(len(fpts)))]))
            # the deployment path: the predictor's durations times the
            # profile's length_scale (TTS.predict_durations), not teacher ones
            scale = fpt / AUDIO.frames_per_token
            mel = tts(torch.tensor([seq], dtype=torch.long), length_scale=scale)[0][0].numpy()
            out.append((seq, ch.peak_normalize(vocode(mel)), fpt))
            if progress and (i + 1) % 200 == 0:
                print(f"\r[cache] {i + 1}/{len(payloads)} ({time.time() - t0:.0f}s)", end="", file=sys.stderr, flush=True)
    if progress:
        print(file=sys.stderr)
    return out


def random_payloads(n: int, seed: int) -> list[list[int]]:
    """n corpus.random_payload draws, so the adaptation cannot forget a rarely
    used command."""
    rng = np.random.default_rng([seed, 99])
    return [random_payload(rng) for _ in range(n)]


def doubled_payloads(n: int, seed: int) -> list[list[int]]:
    """n payloads of 3-12 symbols with every symbol repeated 2-3 times in a
    row. A 20 ms CTC frame gives a 60 ms chip three frames, and a receiver
    that never sees repeats labels every frame and merges "66" into "6"."""
    rng = np.random.default_rng([seed, 66])
    ids = sorted(framing.PAYLOAD_IDS)
    out = []
    for _ in range(n):
        syms = rng.choice(ids, size=int(rng.integers(3, 13)))
        out.append([int(t) for t in syms for _ in range(int(rng.choice([2, 2, 3])))][:40])
    return out


def read_as_receiver(mel: np.ndarray, fpt: int, stretch: int) -> np.ndarray:
    """The log-mel the receiver's ASR reads for an item spoken at ``fpt``:
    with ``stretch`` k > 1 (artoo.json ``asr_stretch``), a chip of at most
    1/k of the shipped one is read with every frame repeated k times, as
    Receiver._asr does once its stretched reading wins; other items as heard."""
    if fpt * stretch <= AUDIO.frames_per_token:
        return stretch_frames(mel, stretch)
    return mel


def draw_channel(rng: np.random.Generator, kind: str, rooms: list[np.ndarray] | None = None) -> ch.ChannelParams:
    if kind in ("train", "random_ids", "doubled"):
        return ch.sample_channel(rng)
    if kind == "harsh":
        return ch.sample_harsh_channel(rng)
    if kind == "room":
        return ch.sample_room_channel(rng, rooms or [])
    if kind == "busy":
        return ch.sample_busy_channel(rng)
    if kind == "loud":
        return ch.sample_busy_channel(rng, ch.LOUD_NOISE)
    if kind == "low":
        return ch.sample_low_channel(rng)
    if kind == "far":
        return ch.sample_far_channel(rng)
    if kind == "voiced":
        return ch.sample_voiced_channel(rng)
    if kind == "mic":       # validation: the room channel, every item through a microphone
        return ch.random_mic(rng, ch.sample_room_channel(rng, rooms or []))
    if kind.startswith("rt60_"):
        return ch.ChannelParams(rt60=float(kind[5:-1]), drr_db=0.0, room=True, snr_db=15.0, noise_kind="mixed")
    raise ValueError(kind)


class Batches(torch.utils.data.IterableDataset):
    """Endless batches of (channel(cached audio) -> receiver mel, tokens)."""

    def __init__(self, cache: list, batch: int, seed: int, p_harsh: float,
                 p_room: float = 0.0, rooms: list[np.ndarray] | None = None, p_busy: float = 0.0,
                 p_loud: float = 0.0, p_mic: float = 0.0, p_low: float = 0.0, p_far: float = 0.0,
                 p_voiced: float = 0.0, stretch: int = 1):
        self.cache, self.batch, self.seed, self.p_harsh = cache, batch, seed, p_harsh
        self.stretch = stretch
        self.p_room, self.rooms, self.p_busy, self.p_loud = p_room, rooms or [], p_busy, p_loud
        self.p_mic, self.p_low, self.p_far, self.p_voiced = p_mic, p_low, p_far, p_voiced

    def channel_kind(self, u: float) -> str:
        """The channel of an item drawn with u ~ U[0, 1): room, harsh, busy,
        loud, low, far and voiced in turn take their fractions, the co-training
        channel the rest (new kinds last, so that runs without them draw as before)."""
        edges = np.cumsum([self.p_room, self.p_harsh, self.p_busy, self.p_loud, self.p_low, self.p_far,
                           self.p_voiced])
        kinds = ("room", "harsh", "busy", "loud", "low", "far", "voiced", "train")
        return kinds[int(np.searchsorted(edges, u, side="right"))]

    def __iter__(self):
        torch.set_num_threads(1)
        info = torch.utils.data.get_worker_info()
        rng = np.random.default_rng([self.seed, info.id if info else 0])   # seed + step: a resumed run draws fresh batches, a rerun the same ones
        while True:
            pick = rng.integers(0, len(self.cache), size=self.batch)
            mels, toks = [], []
            for i in pick:
                seq, wav, fpt = self.cache[int(i)]
                u = rng.random()
                kind = self.channel_kind(u)
                params = draw_channel(rng, kind, self.rooms)
                # no extra draw without --p-mic: the old runs' draws are unchanged
                if self.p_mic and rng.random() < self.p_mic:
                    ch.random_mic(rng, params)
                mels.append(read_as_receiver(receive_window(wav, params, rng), fpt, self.stretch))
                toks.append(np.array(seq, np.int64))
            mel, mel_len = pad_stack(mels)
            tok, tok_len = pad_stack(toks, vocab.PAD)
            yield mel, mel_len, tok, tok_len


# The validation sets a run adds with a channel fraction > 0, in their order in
# the metrics: set name -> the run argument (also the channel kind drawn).
OPTIONAL_VAL_SETS = {"busy": "p_busy", "loud": "p_loud", "mic": "p_mic", "low": "p_low", "far": "p_far",
                     "voiced": "p_voiced"}


def validation_set(cache: list, random_cache: list, doubled_cache: list, seed: int = 11,
                   rate_caches: dict | None = None,
                   rooms: list[np.ndarray] | None = None,
                   extra: Sequence[str] = (), stretch: int = 1) -> dict[str, list[tuple[list[int], np.ndarray]]]:
    """Fixed channel draws: the same mels every validation. "random_ids" is the
    co-training channel on uniformly random payloads, "doubled" on
    doubled_payloads; ``rate_caches`` adds the
    RATE_CHANNELS sets (name -> cache spoken at that rate), ``rooms`` a
    "room" set (sample_room_channel over these responses, none of them
    the training bank's), ``extra`` the OPTIONAL_VAL_SETS it names (draw_channel's
    kinds: "busy" sample_busy_channel, "loud" the same with channel.LOUD_NOISE,
    "mic" the room channel through channel.random_mic, "low"
    sample_low_channel, "far" sample_far_channel, "voiced"
    sample_voiced_channel), in OPTIONAL_VAL_SETS' order; ``stretch`` reads
    short chips as the receiver does (read_as_receiver)."""
    unknown = set(extra) - set(OPTIONAL_VAL_SETS)
    if unknown:
        raise ValueError(f"unknown validation sets: {sorted(unknown)}")
    def heard(items: list, kind: str, rng: np.random.Generator) -> list[tuple[list[int], np.ndarray]]:
        return [(seq, read_as_receiver(receive_window(wav, draw_channel(rng, kind, rooms), rng), fpt, stretch))
                for seq, wav, fpt in items]

    out = {}
    for kind in (VAL_CHANNELS + (("room",) if rooms else ())
                 + tuple(k for k in OPTIONAL_VAL_SETS if k in extra)):
        items = {"random_ids": random_cache, "doubled": doubled_cache}.get(kind, cache)
        out[kind] = heard(items, kind, validation_rng(seed, kind))
    for name, items in (rate_caches or {}).items():
        out[name] = heard(items, RATE_CHANNELS[name][1], validation_rng(seed, name))
    return out


def validate(asr: ASR, vset: dict) -> dict[str, float]:
    asr.eval()
    res = {}
    with torch.no_grad():
        for kind, items in vset.items():
            hyps = []
            for seq, mel in items:
                lp = asr(torch.from_numpy(mel)[None])[0]
                hyps.append(vocab.ctc_greedy(lp.argmax(-1).tolist()))
            res[kind] = round(100 * corpus_cer([s for s, _ in items], hyps), 3)
    asr.train()
    res["mean"] = round(float(np.mean([res[k] for k in vset])), 3)
    return res


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="artoo-finetune-asr", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__.split("\n\n", 2)[2])
    p.add_argument("--checkpoint", type=Path, default=Path("models/artoo.pt"), help="co-trained checkpoint (TTS frozen, ASR adapted)")
    p.add_argument("--out", type=Path, default=Path("runs/finetune"), help="run directory")
    p.add_argument("--steps", type=int, default=3000)
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--lr", type=float, default=3e-4, help="AdamW peak lr (cosine to 0, 100 warm-up steps)")
    p.add_argument("--p-harsh", type=float, default=0.5, help="fraction of items from the harsh channel")
    p.add_argument("--p-room", type=float, default=0.0,
                   help="fraction of items from the room channel (channel.sample_room_channel: "
                        "image-source shoeboxes, small speaker, -10..15 dB); adds a 'room' validation set")
    p.add_argument("--p-busy", type=float, default=0.0,
                   help="fraction of items from the busy-place channel (channel.sample_busy_channel: "
                        "crowds, talkers, bursts at -8..6 dB, mild rooms); adds a 'busy' validation set")
    p.add_argument("--p-loud", type=float, default=0.0,
                   help="fraction of items from the loud channel (the busy-place channel with most noise "
                        "in one or two octaves of the token band, channel.LOUD_NOISE); adds a 'loud' "
                        "validation set")
    p.add_argument("--p-low", type=float, default=0.0,
                   help="fraction of items from the low-SNR channel (channel.sample_low_channel: "
                        "mixtures, talkers and coloured noise at -13..-4 dB); adds a 'low' validation set")
    p.add_argument("--p-far", type=float, default=0.0,
                   help="fraction of items from the far-room channel (channel.sample_far_channel: "
                        "RT60 0.5-3 s with the tail above the direct path, a head-like path tilt, "
                        "noise at 0..20 dB); adds a 'far' validation set")
    p.add_argument("--p-voiced", type=float, default=0.0,
                   help="fraction of items from the voiced-crowd channel (channel.sample_voiced_channel: "
                        "talkers and shouters with pitch and formants, some over a roar, at -10..6 dB); "
                        "adds a 'voiced' validation set")
    p.add_argument("--p-mic", type=float, default=0.0,
                   help="fraction of items, whatever their channel, that also pass through a "
                        "microphone (channel.random_mic: a tilt within the receiver equaliser's "
                        "deadband and 1-3 resonances); adds a 'mic' validation set")
    p.add_argument("--rooms", type=int, default=300, help="image-source responses drawn once for --p-room")
    p.add_argument("--cache", type=int, default=2000, help="training messages whose audio is cached")
    p.add_argument("--random-frac", type=float, default=0.4,
                   help="fraction of the cached messages that are uniformly random payloads (random_payloads)")
    p.add_argument("--time-stride", type=int, choices=(1, 2, 4), default=None,
                   help="mel frames per CTC frame of the adapted ASR (default: the checkpoint's); "
                        "the weights fit any stride, so 2 or 1 warm-starts from a stride-4 or 2 checkpoint")
    p.add_argument("--ctc-upsample", type=int, choices=(1, 2), default=None,
                   help="CTC frames per encoder frame of the adapted ASR (default: the checkpoint's): "
                        "2 with --time-stride 4 gives 20 ms CTC frames for about a stride-4 "
                        "receiver's cost; a one-frame head is tiled to start (models.upsample_head)")
    p.add_argument("--fpt", default=str(AUDIO.frames_per_token),
                   help="comma-separated frames per token the training audio is spoken at "
                        "(speaking-rate profiles), e.g. 3,4,5,6,7,8,9; with more than one, the "
                        "fast/slow validation sets are added")
    p.add_argument("--read-stretch", type=int, choices=(1, 2, 3, 4), default=1, metavar="K",
                   help="train and validate items spoken at 1/K of the shipped chip or shorter "
                        "(--fpt 3 with K 2) on their log-mel with every frame repeated K times, the "
                        "way a bundle exported with --asr-stretch K reads them; 1 (default) = as heard")
    p.add_argument("--doubled-frac", type=float, default=0.0,
                   help="fraction of the cached messages whose every symbol is repeated 2-3 "
                        "times (doubled_payloads); needed once CTC frames are shorter than a chip")
    p.add_argument("--ema", type=float, default=0.0, metavar="DECAY",
                   help="also keep an exponential moving average of the ASR weights (e.g. 0.999, "
                        "about the last 1000 steps) and validate and ship that average instead of the "
                        "last step's weights; 0 (default) = off")
    p.add_argument("--teacher", type=Path, default=None, metavar="CKPT",
                   help="distil from this checkpoint's receiver (frozen), which must have the same "
                        "CTC frame rate as the adapted one (e.g. a stride-2 teacher for --time-stride 4 "
                        "--ctc-upsample 2): the loss adds --distill x the per-frame KL to its posteriors")
    p.add_argument("--distill", type=float, default=1.0, help="weight of the teacher's KL term (with --teacher)")
    p.add_argument("--val-size", type=int, default=64)
    p.add_argument("--val-every", type=int, default=250)
    p.add_argument("--ckpt-every", type=int, default=100)
    p.add_argument("--threads", type=int, default=1, help="torch threads for the model maths")
    p.add_argument("--workers", type=int, default=1, help="data worker processes (0 = inline)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--val-seed", type=int, default=None,
                   help="seed of the validation audio and rooms (default: --seed); give runs the same "
                        "one to compare their validation CER")
    p.add_argument("--resume", action="store_true", help="continue from OUT/last.pt")
    p.add_argument("--reset-best", action="store_true",
                   help="with --resume: forget the best validation so far (the validation sets changed)")
    p.add_argument("--quiet", action="store_true")
    return p


# ----------------------------------------------------------------------------- setup
@dataclass
class FineTune:
    """What a fine-tune run carries from step to step: the base checkpoint (the
    frozen TTS and what every checkpoint copies), the adapted ASR with its
    optimiser and schedule, and where the run stands (step, best mean CER)."""

    base: dict
    tts: TTS
    asr: ASR
    opt: torch.optim.Optimizer
    sched: torch.optim.lr_scheduler.LambdaLR
    step: int = 0
    best: float = float("inf")
    ema: ASR | None = None     # with --ema: the averaged weights that are validated and shipped
    ema_decay: float = 0.0
    teacher: ASR | None = None  # with --teacher: the frozen receiver distilled from
    distill: float = 0.0

    @property
    def shipped(self) -> ASR:
        """The receiver that validation scores and checkpoints carry as ``asr``."""
        return self.asr if self.ema is None else self.ema


def update_ema(ema: ASR, asr: ASR, decay: float) -> None:
    """ema <- decay * ema + (1 - decay) * asr for the weights; buffers (the
    BatchNorm running statistics, already averages) are copied."""
    with torch.no_grad():
        for e, w in zip(ema.parameters(), asr.parameters()):
            e.lerp_(w, 1.0 - decay)
        for e, b in zip(ema.buffers(), asr.buffers()):
            e.copy_(b)


def check_args(a: argparse.Namespace) -> int | None:
    """Exit status 2 (with the reason on stderr) when the base checkpoint is
    missing or the channel fractions do not fit in 1; None if fine."""
    if not a.checkpoint.is_file():
        print(f"artoo-finetune-asr: checkpoint not found: {a.checkpoint}", file=sys.stderr)
        return 2
    fracs = (a.p_harsh, a.p_room, a.p_busy, a.p_loud, a.p_low, a.p_far, a.p_voiced)
    if min(fracs) < 0 or sum(fracs) > 1 + 1e-9:
        print(f"artoo-finetune-asr: --p-harsh + --p-room + --p-busy + --p-loud + --p-low + --p-far + --p-voiced "
              f"must lie in [0, 1], "
              f"got {sum(fracs):g}",
              file=sys.stderr)
        return 2
    if not 0 <= a.p_mic <= 1:
        print(f"artoo-finetune-asr: --p-mic must lie in [0, 1], got {a.p_mic:g}", file=sys.stderr)
        return 2
    if not 0 <= a.ema < 1:
        print(f"artoo-finetune-asr: --ema must lie in [0, 1), got {a.ema:g}", file=sys.stderr)
        return 2
    return None


def parse_fpts(a: argparse.Namespace) -> list[int] | None:
    """--fpt as a list of positive frames-per-token; None (the reason on stderr) if it is not one."""
    try:
        fpts = [int(v) for v in a.fpt.split(",") if v.strip()]
    except ValueError:
        print(f"artoo-finetune-asr: --fpt: expected integers such as 3,6,9, got {a.fpt!r}", file=sys.stderr)
        return None
    if not fpts or min(fpts) < 1:
        print(f"artoo-finetune-asr: --fpt: expected positive integers, got {a.fpt!r}", file=sys.stderr)
        return None
    return fpts


def load_models(a: argparse.Namespace) -> tuple[dict, TTS, ASR, dict | None]:
    """(base checkpoint, its frozen TTS, the ASR to adapt, OUT/last.pt when resuming).
    The ASR starts from the base weights in the run's own shape: a resumed
    run's stored asr_cfg wins over --time-stride / --ctc-upsample, which win
    over the base's."""
    base = torch.load(a.checkpoint, map_location="cpu", weights_only=False)
    tts = TTS(TTSConfig(**base["tts_cfg"]))
    tts.load_state_dict(base["tts"])
    tts.eval()
    asr_cfg = dict(base["asr_cfg"])
    if a.time_stride is not None:
        asr_cfg["time_stride"] = a.time_stride
    if a.ctc_upsample is not None:
        asr_cfg["ctc_upsample"] = a.ctc_upsample
    resume_st = None
    if a.resume and (a.out / "last.pt").is_file():   # the run's own receiver shape wins
        resume_st = torch.load(a.out / "last.pt", map_location="cpu", weights_only=False)
        asr_cfg = dict(resume_st.get("asr_cfg", asr_cfg))
    asr = ASR(ASRConfig(**asr_cfg))
    # the stride changes no weight shape; the upsampling widens only the head
    asr.load_state_dict(upsample_head(base["asr"], asr.cfg.ctc_upsample, asr.cfg.vocab))
    return base, tts, asr, resume_st


def load_teacher(path: Path, student: ASR) -> ASR:
    """The frozen receiver of checkpoint ``path``. A teacher whose CTC frames
    are not the student's is refused with a ValueError."""
    st = torch.load(path, map_location="cpu", weights_only=False)
    teacher = ASR(ASRConfig(**st["asr_cfg"]))
    teacher.load_state_dict(st["asr"])
    rate = lambda c: c.time_stride / c.ctc_upsample   # mel frames per CTC frame
    if rate(teacher.cfg) != rate(student.cfg):
        raise ValueError(f"--teacher reads {rate(teacher.cfg):g} mel frames per CTC frame, "
                         f"the adapted receiver {rate(student.cfg):g}")
    teacher.eval()
    for w in teacher.parameters():
        w.requires_grad_(False)
    return teacher


def build_optimiser(a: argparse.Namespace, asr: ASR) -> tuple[torch.optim.Optimizer, torch.optim.lr_scheduler.LambdaLR]:
    """AdamW at --lr with 100 warm-up steps, then a cosine to 0 at --steps."""
    opt = torch.optim.AdamW(asr.parameters(), lr=a.lr, weight_decay=1e-2)
    warm = 100
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: min(1.0, (s + 1) / warm) * 0.5 * (1 + math.cos(math.pi * min(1.0, s / max(1, a.steps)))))
    return opt, sched


def resume(a: argparse.Namespace, run: FineTune, st: dict) -> None:
    """Restore the ASR (and its average), optimiser, schedule, step and best
    score from last.pt (best forgotten with --reset-best, when the validation
    sets changed). With --ema, last.pt's ``asr`` is the average and the
    training weights are ``finetune.raw_asr``."""
    raw = st["finetune"].get("raw_asr")
    run.asr.load_state_dict(st["asr"] if raw is None else raw)
    if run.ema is not None:
        run.ema.load_state_dict(st["asr"])   # a run resumed with --ema starts its average here
    run.opt.load_state_dict(st["finetune"]["opt"])
    run.sched.load_state_dict(st["finetune"]["sched"])
    run.step, run.best = st["finetune"]["step"], (float("inf") if a.reset_best else st["finetune"]["best"])
    log.info("resumed at step %d (best %.3f)", run.step, run.best)


# ----------------------------------------------------------------------------- data
def training_cache(a: argparse.Namespace, tts: TTS, corpus: dict,
                   fpts: list[int]) -> list[tuple[list[int], np.ndarray, int]]:
    """The --cache training messages (corpus, then --random-frac random and
    --doubled-frac doubled payloads) spoken once through the deployment path."""
    n_random = int(round(a.cache * a.random_frac))
    n_doubled = int(round(a.cache * a.doubled_frac))
    payloads = (corpus["train"][: a.cache - n_random - n_doubled] + random_payloads(n_random, a.seed)
                + doubled_payloads(n_doubled, a.seed))
    return token_audio_cache(tts, payloads, a.seed, not a.quiet, fpts)


def room_banks(a: argparse.Namespace) -> tuple[list[np.ndarray] | None, list[np.ndarray] | None]:
    """(training, validation) image-source responses with --p-room
    (channel.room_banks); (None, None) without."""
    if a.p_room <= 0:
        return None, None
    banks = ch.room_banks(a.rooms, a.seed, progress=not a.quiet, val_seed=val_seed(a))
    return banks.train, banks.val


def val_seed(a: argparse.Namespace) -> int:
    """The validation sets' seed: --val-seed, else --seed (the behaviour of
    every run before the option)."""
    return a.seed if a.val_seed is None else a.val_seed


def build_validation(a: argparse.Namespace, tts: TTS, corpus: dict, fpts: list[int],
                     val_rooms: list[np.ndarray] | None) -> dict[str, list[tuple[list[int], np.ndarray]]]:
    """The fixed validation sets (validation_set): --val-size corpus, random and
    doubled messages, the RATE_CHANNELS sets within the --fpt range when it
    names several rates (fast_room also needs --p-room), the room set with
    --p-room, the busy set with --p-busy, the loud set with --p-loud, the mic
    set with --p-mic, the low set with --p-low, the far set with --p-far, the voiced set with
    --p-voiced."""
    seed = val_seed(a)
    rates = {}
    if len(fpts) > 1:
        rates = {name: token_audio_cache(tts, corpus["val"][: a.val_size], seed + 3 + k, False, (f,))
                 for k, (name, (f, kind)) in enumerate(RATE_CHANNELS.items())
                 if min(fpts) <= f <= max(fpts) and (kind != "room" or val_rooms)}
    return validation_set(token_audio_cache(tts, corpus["val"][: a.val_size], seed + 1, False),
                          token_audio_cache(tts, random_payloads(a.val_size, seed + 1000), seed + 2, False),
                          token_audio_cache(tts, doubled_payloads(a.val_size, seed + 1000), seed + 5, False),
                          rate_caches=rates, rooms=val_rooms,
                          extra=[k for k, arg in OPTIONAL_VAL_SETS.items() if getattr(a, arg) > 0],
                          stretch=a.read_stretch)


def batch_stream(a: argparse.Namespace, cache: list, rooms: list[np.ndarray] | None, step: int) -> Iterator:
    """Endless training batches, inline (--workers 0) or from worker processes;
    seeded from seed + step, so a resumed run draws fresh ones."""
    data = Batches(cache, a.batch_size, a.seed + step, a.p_harsh, a.p_room, rooms, a.p_busy, a.p_loud,
                   a.p_mic, a.p_low, a.p_far, a.p_voiced, a.read_stretch)
    return iter(torch.utils.data.DataLoader(data, batch_size=None, num_workers=a.workers,
                                            persistent_workers=a.workers > 0) if a.workers else data)


# ----------------------------------------------------------------------------- checkpoints and metrics
# What only a resumable last.pt carries (optimiser, schedule, --ema's trained
# weights): never copied into the chain of a later run, where it would only
# grow the file (raw_asr alone is a whole receiver).
RUN_STATE = ("opt", "sched", "raw_asr")

def write_checkpoint(a: argparse.Namespace, run: FineTune, path: Path, val: dict | None, resumable: bool) -> None:
    """A complete checkpoint for artoo-export: the base with the adapted ASR and
    the run's record (the chain of earlier fine-tunes kept); with ``resumable``
    also the optimiser and schedule. Written to a temporary file, then renamed."""
    base = run.base
    st = copy.copy(base)
    st["asr"] = run.shipped.state_dict()
    st["asr_cfg"] = asdict(run.asr.cfg)
    st["finetune"] = dict(step=run.step, best=run.best, of=str(a.checkpoint), base_step=base.get("step"),
                          args={k: str(v) for k, v in vars(a).items()}, val=val)
    if isinstance(base.get("finetune"), dict):   # a fine-tune of a fine-tune: keep the chain
        st["finetune"]["previous"] = {k: v for k, v in base["finetune"].items() if k not in RUN_STATE}
    if a.ema:
        st["finetune"]["ema"] = a.ema
    if resumable:   # best.pt is what ships: no optimiser state (it doubles the file)
        st["finetune"].update(opt=run.opt.state_dict(), sched=run.sched.state_dict())
        if run.ema is not None:
            st["finetune"]["raw_asr"] = run.asr.state_dict()
    tmp = path.with_suffix(".tmp")
    torch.save(st, tmp)
    tmp.replace(path)


def print_progress(a: argparse.Namespace, step: int, losses: list[float], t0: float) -> None:
    """The stderr progress line (every 20 steps unless --quiet): recent loss, pace, time left."""
    rate = (time.time() - t0) / max(1, len(losses))
    print(f"\r[finetune] step {step}/{a.steps} loss {np.mean(losses[-20:]):.3f} "
          f"{rate:.2f} s/step, ~{(a.steps - step) * rate / 60:.0f} min left", end="", file=sys.stderr, flush=True)


def record_step(a: argparse.Namespace, run: FineTune, vset: dict, metrics: TextIO, losses: list[float]) -> None:
    """After a step: validate when due (best.pt if the mean CER improved),
    append the metrics line every 20 steps and at validations, write last.pt when due."""
    step = run.step
    val = None
    if step % a.val_every == 0 or step == a.steps:
        val = validate(run.shipped, vset)
        if val["mean"] < run.best:
            run.best = val["mean"]
            write_checkpoint(a, run, a.out / "best.pt", val, resumable=False)
        log.info("step %d val %s (best %.3f)", step, val, run.best)
    if step % 20 == 0 or val is not None:
        metrics.write(json.dumps({"step": step, "loss": round(float(np.mean(losses[-20:])), 4),
                                  "lr": run.sched.get_last_lr()[0], **({"val": val} if val else {})}) + "\n")
        metrics.flush()
    if step % a.ckpt_every == 0 or step == a.steps:
        write_checkpoint(a, run, a.out / "last.pt", val, resumable=True)


# ----------------------------------------------------------------------------- main loop
def train_step(run: FineTune, batch: tuple) -> float:
    """One AdamW step of CTC (plus the teacher's KL with --teacher) on a batch
    (gradient norm clipped to 1); the loss."""
    mel, mel_len, tok, tok_len = batch
    if run.teacher is None:
        loss = ctc(run.asr, mel, mel_len, tok, tok_len)
    else:
        with torch.no_grad():
            t_logits = run.teacher(mel, mel_len)
        logits = run.asr(mel, mel_len)
        out_len = run.asr.out_lengths(mel_len)
        loss = (ctc_of_logits(logits, out_len, tok, tok_len)
                + run.distill * frame_kl(t_logits, logits, torch.minimum(out_len, run.teacher.out_lengths(mel_len))))
    run.opt.zero_grad(set_to_none=True)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(run.asr.parameters(), 1.0)
    run.opt.step()
    run.sched.step()
    run.step += 1
    if run.ema is not None:
        update_ema(run.ema, run.asr, run.ema_decay)
    return loss.item()


def train_loop(a: argparse.Namespace, run: FineTune, it: Iterator, vset: dict, metrics: TextIO) -> None:
    """From run.step to --steps; a fresh run first records the base's validation as step 0."""
    if run.step == 0:
        v = validate(run.shipped, vset)
        metrics.write(json.dumps({"step": 0, "val": v}) + "\n")
        metrics.flush()
        log.info("step 0 val %s", v)
    t0, losses = time.time(), []
    run.asr.train()
    while run.step < a.steps:
        losses.append(train_step(run, next(it)))
        if run.step % 20 == 0 and not a.quiet:
            print_progress(a, run.step, losses, t0)
        record_step(a, run, vset, metrics, losses)


def main(argv: list[str] | None = None) -> int:
    a = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    torch.set_num_threads(max(1, a.threads))
    torch.manual_seed(a.seed)
    bad = check_args(a)
    if bad is not None:
        return bad
    a.out.mkdir(parents=True, exist_ok=True)
    base, tts, asr, resume_st = load_models(a)
    fpts = parse_fpts(a)
    if fpts is None:
        return 2
    run = FineTune(base, tts, asr, *build_optimiser(a, asr))
    if a.ema:
        run.ema, run.ema_decay = copy.deepcopy(asr), a.ema
        run.ema.eval()
    if a.teacher is not None:
        try:
            run.teacher, run.distill = load_teacher(a.teacher, asr), a.distill
        except (OSError, ValueError, KeyError) as e:
            print(f"artoo-finetune-asr: --teacher {a.teacher}: {e}", file=sys.stderr)
            return 2
    if resume_st is not None:
        resume(a, run, resume_st)

    corpus = build_corpus()
    cache = training_cache(a, tts, corpus, fpts)
    rooms, val_rooms = room_banks(a)
    vset = build_validation(a, tts, corpus, fpts, val_rooms)
    it = batch_stream(a, cache, rooms, run.step)
    metrics = (a.out / "metrics.jsonl").open("a")
    train_loop(a, run, it, vset, metrics)
    metrics.close()
    log.info("done: best mean validation CER %.3f -> %s", run.best, a.out / "best.pt")
    return 0


if __name__ == "__main__":
    sys.exit(main())
