"""artoo-train: co-train the TTS transmitter and the Conformer-CTC receiver.

Three-phase curriculum (paper IV-B), with phase boundaries as fractions of
--steps (defaults 20% / 45%, wider than the paper's 7% / 23% because a CPU
schedule has far fewer steps and the ASR needs ~1k steps to learn the PS):

  phase 0  ASR learns PS audio through the waveform channel; TTS imitates the
           PS mel (L1) and its durations. No CTC gradient reaches the TTS.
  phase 1  alpha ramps 0 -> 1: CTC on TTS output flows back into the TTS with
           weight alpha; the PS mel loss decays to a floor; the mel-domain SNR
           curriculum goes from 30 to -5 dB.
  phase 2  full co-training: CTC on TTS_MEL and TTS_WAV, round-trip loss
           |M - Mel(GL(M))|, energy / smoothness / band-limit regularisers, and
           a small PS reference term so the receiver keeps decoding PS.

Beyond the paper, the TTS output also takes the deployment path during
training: TTS mel -> Griffin-Lim -> waveform channel (clipping, reverb, drift,
noise, ...) -> numpy mel front end -> ASR. Griffin-Lim and the numpy channel
are not differentiable, so a straight-through estimator carries the gradient:
the ASR sees exactly the received mel, and the TTS receives the gradient as if
the channel were the identity in the mel domain. Items with clock drift are
detached (their frames no longer line up with the TTS frames).

The batches, receive windows and augmentation live in exporter/data.py and the
losses in exporter/losses.py (shared with artoo-finetune-asr and the duration
calibration, exporter/durations.py); this module is the training loop and CLI.
"""
from __future__ import annotations

import argparse
import json
import logging
import math
import os
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Sequence

# Passive OpenMP waits: on a shared 2-core machine, spinning threads thrash
# (measured here: 5-10x slower steps under load). Must precede importing torch.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np  # noqa: E402
import torch  # noqa: E402

from edge_runtime import vocab
from edge_runtime.config import AUDIO, FRAME
from edge_runtime.synth import synthesize

from . import channel as ch
from . import mel_room
from .corpus import build_corpus
from .data import PSBatches, framed, make_ps_batch, mel_augment, pad_stack, receive_window  # noqa: F401 (framed, make_ps_batch: re-exported)
from .features import TorchFrontEnd
from .losses import ctc, masked_l1, regularisers
from .metrics import corpus_cer
from .models import ASR, TTS, ASRConfig, TTSConfig, count_params

log = logging.getLogger("artoo.train")
FPT = AUDIO.frames_per_token
NO_ROOMS = ch.RoomBanks([], [])   # without --p-room


# ----------------------------------------------------------------------------- schedule
def lr_lambda(warmup: int, total: int):
    def f(step: int) -> float:
        if step < warmup:
            return (step + 1) / warmup
        prog = min(1.0, (step - warmup) / max(1, total - warmup))
        return 0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * prog))

    return f


def phase_of(step: int, total: int, p0: float, p1: float) -> tuple[int, float]:
    """(phase, alpha) at a step."""
    a, b = int(p0 * total), int(p1 * total)
    if step < a:
        return 0, 0.0
    if step < b:
        return 1, (step - a) / max(1, b - a)
    return 2, 1.0


# ----------------------------------------------------------------------------- validation
@torch.no_grad()
def greedy(asr: torch.nn.Module, mels: list[np.ndarray]) -> list[list[int]]:
    out = []
    for m in mels:
        logits = asr(torch.from_numpy(m)[None])
        out.append(vocab.ctc_greedy(logits[0].argmax(-1).tolist()))
    return out


@torch.no_grad()
def tts_mels(tts: TTS, seqs: list[list[int]], length_scale: float | None = None) -> list[np.ndarray]:
    out = []
    for s in seqs:
        mel, _, _ = tts(torch.tensor([s]), length_scale=length_scale)
        out.append(mel[0].numpy())
    return out


@torch.no_grad()
def validate(tts: TTS | None, asr: ASR, seqs: list[list[int]], fe: TorchFrontEnd, seed: int = 7,
             rooms: list[np.ndarray] | None = None, fpts: Sequence[int] = ()) -> dict[str, float]:
    """Quick CERs on the val split (framed sequences, corpus-level); with
    ``rooms``, also the TTS's audio through sample_room_channel over them,
    and so again at each chip of ``fpts`` other than FPT (``tts_wav_room_fptN``)."""
    asr.eval()
    res: dict[str, float] = {}
    rng = np.random.default_rng(seed)
    ps_wavs = [synthesize(s) for s in seqs]
    conds = {"clean": ch.ChannelParams(), "5dB": ch.ChannelParams(snr_db=5.0, noise_kind="mixed"), "0dB": ch.ChannelParams(snr_db=0.0, noise_kind="mixed")}
    for name, p in conds.items():
        res[f"ps_wav_{name}"] = corpus_cer(seqs, greedy(asr, [receive_window(w, p, rng) for w in ps_wavs]))
    if tts is not None:
        tts.eval()
        mels = tts_mels(tts, seqs)
        res["tts_mel_clean"] = corpus_cer(seqs, greedy(asr, mels))
        wavs = [ch.peak_normalize(fe.griffin_lim(torch.from_numpy(m)[None])[0].numpy()) for m in mels]
        for name, p in conds.items():
            res[f"tts_wav_{name}"] = corpus_cer(seqs, greedy(asr, [receive_window(w, p, rng) for w in wavs]))
        if rooms:
            rrng = np.random.default_rng(seed + 1)
            res["tts_wav_room"] = corpus_cer(seqs, greedy(asr, [receive_window(w, ch.sample_room_channel(rrng, rooms), rrng) for w in wavs]))
            for f in sorted(set(fpts) - {FPT}):
                frng = np.random.default_rng(seed + 1)    # the same rooms as the FPT row
                fwavs = [ch.peak_normalize(fe.griffin_lim(torch.from_numpy(m)[None])[0].numpy())
                         for m in tts_mels(tts, seqs, length_scale=f / FPT)]
                res[f"tts_wav_room_fpt{f}"] = corpus_cer(
                    seqs, greedy(asr, [receive_window(w, ch.sample_room_channel(frng, rooms), frng) for w in fwavs]))
        tts.train()
    asr.train()
    return res


# ----------------------------------------------------------------------------- command line
def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="artoo-train", description="Co-train the Artoo TTS transmitter and Conformer-CTC receiver (three-phase curriculum).")
    p.add_argument("--steps", type=int, default=6000, help="total optimisation steps (default 6000, ~90 min on 2 CPU cores at batch 24)")
    p.add_argument("--batch-size", type=int, default=24, help="messages per step (paper: 128 on a GPU)")
    p.add_argument("--out", type=Path, default=Path("runs/artoo"), help="run directory for checkpoints and metrics.jsonl")
    p.add_argument("--resume", action="store_true", help="continue from OUT/last.pt")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", choices=["cpu", "cuda"], default="cpu")
    p.add_argument("--lr-tts", type=float, default=5e-4, help="TTS AdamW lr (paper 5e-5 at 30k x 128; scaled up for short schedules)")
    p.add_argument("--lr-asr", type=float, default=1e-3, help="ASR AdamW lr (paper 1e-4)")
    p.add_argument("--warmup", type=int, default=500)
    p.add_argument("--phase0", type=float, default=0.20, help="fraction of steps in phase 0")
    p.add_argument("--phase1", type=float, default=0.45, help="fraction of steps at the end of phase 1")
    p.add_argument("--tts-frac", type=float, default=0.5, help="fraction of each batch the TTS synthesises (the ASR sees all of it as PS audio)")
    p.add_argument("--wav-frac", type=float, default=0.34, help="fraction of the TTS items sent through Griffin-Lim + waveform channel")
    p.add_argument("--gl-iters-train", type=int, default=16, help="Griffin-Lim iterations inside training (deployment: AUDIO.gl_iters)")
    p.add_argument("--ps-only", action="store_true", help="train only the ASR on PS audio (the 'PS + detached ASR' baseline)")
    p.add_argument("--val-every", type=int, default=300)
    p.add_argument("--val-size", type=int, default=32)
    p.add_argument("--ckpt-every", type=int, default=100)
    p.add_argument("--threads", type=int, default=0, help="torch threads (0 = torch default)")
    p.add_argument("--workers", type=int, default=1, help="data worker processes (0 = build batches inline)")
    p.add_argument("--calibrate-steps", type=int, default=2000, help="duration-predictor calibration steps after training (0 = skip)")
    p.add_argument("--init", type=Path, default=None,
                   help="warm start: take both networks' weights (and shapes) from this checkpoint, e.g. models/artoo.pt; "
                        "pair with --phase0 0 --phase1 0 to re-co-train in phase 2 from the first step")
    p.add_argument("--p-room", type=float, default=0.0,
                   help="fraction of the waveform-path items sent through channel.sample_room_channel "
                        "(image-source shoeboxes 0.5-5 m, a small speaker, noise down to -10 dB) instead of sample_channel; "
                        "adds a 'tts_wav_room' validation row to the score")
    p.add_argument("--rooms", type=int, default=300, help="image-source responses drawn once for --p-room")
    p.add_argument("--random-frac", type=float, default=0.0,
                   help="uniformly random payloads added to the training messages, as a fraction of them")
    p.add_argument("--fpt", type=_fpt_list, default=(FPT,),
                   help=f"teacher frames per token the TTS speaks, one drawn per step from this comma list "
                        f"(repeat a value to weight it; default {FPT}, the normal chip; 3 is the fast profile's); "
                        "other chips add a 'tts_wav_room_fptN' validation row")
    p.add_argument("--p-mel-room", type=float, default=0.0,
                   help="fraction of the TTS's mel-path items sent through a differentiable diffuse room "
                        "(exporter/mel_room.py: RT60 0.2-1.5 s, DRR -5..+10 dB), so the TTS's gradient sees echo; "
                        "room items of the waveform path are then detached from the TTS")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def _fpt_list(text: str) -> tuple[int, ...]:
    try:
        vals = tuple(int(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"--fpt wants comma-separated integers, not {text!r}")
    if not vals or min(vals) < 1 or max(vals) > FPT:
        raise argparse.ArgumentTypeError(f"--fpt values must be 1..{FPT}")
    return vals


def save(path: Path, state: dict) -> None:
    tmp = path.with_suffix(".tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)


# ----------------------------------------------------------------------------- setup
@dataclass
class Placement:
    """Where this process trains: its DDP rank among world processes, and its device."""

    world: int
    rank: int
    dev: torch.device

    @property
    def main_proc(self) -> bool:
        return self.rank == 0


@dataclass
class Models:
    """The two networks with their optimisers and lr schedules; tts_m / asr_m
    are what the forward passes call (DDP-wrapped in a multi-process run)."""

    tts: TTS
    asr: ASR
    opt_tts: torch.optim.Optimizer
    opt_asr: torch.optim.Optimizer
    sch_tts: torch.optim.lr_scheduler.LambdaLR
    sch_asr: torch.optim.lr_scheduler.LambdaLR
    tts_m: torch.nn.Module
    asr_m: torch.nn.Module


def check_args(args: argparse.Namespace) -> int | None:
    """Exit status 2 (with the reason on stderr) for arguments training cannot run with; None if fine."""
    if args.steps < 1 or args.batch_size < 1:
        print("artoo-train: --steps and --batch-size must be positive", file=sys.stderr)
        return 2
    if args.init is not None and not args.init.is_file():
        print(f"artoo-train: --init {args.init}: no such checkpoint", file=sys.stderr)
        return 2
    if not (0.0 <= args.p_room <= 1.0 and 0.0 <= args.p_mel_room <= 1.0) or args.random_frac < 0:
        print("artoo-train: --p-room and --p-mel-room must be in [0, 1], --random-frac >= 0", file=sys.stderr)
        return 2
    if args.device == "cuda" and not torch.cuda.is_available():
        print("artoo-train: --device cuda but CUDA is not available", file=sys.stderr)
        return 2
    return None


def placement(args: argparse.Namespace) -> Placement:
    """DDP when launched by torchrun (WORLD_SIZE > 1); otherwise a plain process."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    if world > 1:
        torch.distributed.init_process_group("nccl" if args.device == "cuda" else "gloo")
    dev = torch.device(f"cuda:{int(os.environ.get('LOCAL_RANK', 0))}" if args.device == "cuda" else "cpu")
    if dev.type == "cuda":
        torch.cuda.set_device(dev)
    return Placement(world, rank, dev)


def build_models(args: argparse.Namespace, dev: torch.device) -> Models:
    tts_cfg, asr_cfg, init = TTSConfig(), ASRConfig(), None
    if args.init is not None:
        init = torch.load(args.init, map_location="cpu", weights_only=False)
        tts_cfg, asr_cfg = TTSConfig(**init["tts_cfg"]), ASRConfig(**init["asr_cfg"])
    tts = TTS(tts_cfg).to(dev)
    asr = ASR(asr_cfg).to(dev)
    if init is not None:
        tts.load_state_dict(init["tts"]); asr.load_state_dict(init["asr"])
        log.info("warm start from %s (its step %s)", args.init, init.get("step"))
    opt_tts = torch.optim.AdamW(tts.parameters(), lr=args.lr_tts, weight_decay=1e-2)
    opt_asr = torch.optim.AdamW(asr.parameters(), lr=args.lr_asr, weight_decay=1e-2)
    sch_tts = torch.optim.lr_scheduler.LambdaLR(opt_tts, lr_lambda(args.warmup, args.steps))
    sch_asr = torch.optim.lr_scheduler.LambdaLR(opt_asr, lr_lambda(args.warmup, args.steps))
    return Models(tts, asr, opt_tts, opt_asr, sch_tts, sch_asr, tts, asr)


def resume(m: Models, path: Path, dev: torch.device) -> tuple[int, float]:
    """Restore weights, optimisers, schedules and the torch RNG from last.pt; (step, best score)."""
    st = torch.load(path, map_location=dev, weights_only=False)
    m.tts.load_state_dict(st["tts"]); m.asr.load_state_dict(st["asr"])
    m.opt_tts.load_state_dict(st["opt_tts"]); m.opt_asr.load_state_dict(st["opt_asr"])
    m.sch_tts.load_state_dict(st["sch_tts"]); m.sch_asr.load_state_dict(st["sch_asr"])
    step, best = st["step"], st.get("best", float("inf"))
    torch.set_rng_state(st["torch_rng"])
    log.info("resumed from %s at step %d", path, step)
    return step, best


def wrap_ddp(m: Models, world: int) -> None:
    if world > 1:
        m.tts_m = torch.nn.parallel.DistributedDataParallel(m.tts, find_unused_parameters=True)
        m.asr_m = torch.nn.parallel.DistributedDataParallel(m.asr, find_unused_parameters=True)


def checkpoint_meta(args: argparse.Namespace, m: Models) -> dict:
    """What every checkpoint records besides the weights: configs and arguments."""
    return {"tts_cfg": asdict(m.tts.cfg), "asr_cfg": asdict(m.asr.cfg), "audio_cfg": AUDIO.to_dict(), "frame_cfg": FRAME.to_dict(),
            "args": {k: str(v) for k, v in vars(args).items()}}


# ----------------------------------------------------------------------------- one step
def wav_losses(args: argparse.Namespace, m: Models, mel: torch.Tensor, mel_a: torch.Tensor, mel_len: torch.Tensor,
               tokens: torch.Tensor, tok_len: torch.Tensor, phase: int, fe: TorchFrontEnd, rng: np.random.Generator,
               gen: torch.Generator, dev: torch.device, rooms: Sequence[np.ndarray] = ()) -> dict[str, torch.Tensor]:
    """The deployment path: the first --wav-frac TTS mels through Griffin-Lim,
    the numpy waveform channel and front end, into the ASR with a straight-through
    gradient; in phase 2 also the round-trip loss and the regularisers."""
    losses: dict[str, torch.Tensor] = {}
    nw = max(1, int(round(args.wav_frac * len(tok_len))))
    sub = mel_a[:nw]
    with torch.no_grad():
        gl = fe.griffin_lim(sub.detach().float().cpu(), n_iter=args.gl_iters_train)
    rx_mels, ste_ok = [], []
    for i in range(nw):
        n = int(mel_len[i])
        wav = ch.peak_normalize(gl[i, : (n - 1) * AUDIO.hop].numpy())
        p = (ch.sample_room_channel(rng, rooms) if args.p_room > 0 and rng.random() < args.p_room
             else ch.sample_channel(rng, (-8.0, 30.0)))
        rx_mels.append(receive_window(wav, p, rng))
        # Drifted frames no longer line up with the TTS's; with --p-mel-room
        # the room items are detached too (their identity gradient is wrong,
        # and the mel room gives the TTS a right one).
        ste_ok.append(abs(p.drift) < 1e-9 and not (args.p_mel_room > 0 and (p.rir is not None or p.rt60 is not None)))
    rx_t, rx_len = pad_stack(rx_mels)
    rx_t = rx_t.to(dev)
    t_common = min(rx_t.shape[1], sub.shape[1])
    ste_mask = torch.tensor(ste_ok, dtype=torch.float32, device=dev).view(-1, 1, 1)
    frame_ok = (torch.arange(t_common, device=dev)[None] < torch.minimum(rx_len.to(dev), mel_len[:nw])[:, None]).float().unsqueeze(-1)
    g = sub[:, :t_common] * ste_mask * frame_ok
    head = g + (rx_t[:, :t_common] - g).detach()
    wav_in = torch.cat([head, rx_t[:, t_common:]], dim=1)
    wav_in = mel_augment(wav_in.cpu() if dev.type != "cpu" else wav_in, rx_len, None, gen, strong=False).to(dev)
    losses["ctc_tts_wav"] = ctc(m.asr_m, wav_in, rx_len.to(dev), tokens[:nw], tok_len[:nw])
    if phase == 2:
        with torch.no_grad():
            rt_target = fe.logmel(gl).to(dev)
        losses["rt"] = 0.2 * masked_l1(sub, rt_target, mel_len[:nw])
        reg = regularisers(mel, mel_len)
        losses["reg"] = 0.1 * reg["energy"] + 0.01 * reg["smooth"] + 0.1 * reg["band"]
    return losses


def tts_losses(args: argparse.Namespace, m: Models, b: dict, tokens: torch.Tensor, tok_len: torch.Tensor, phase: int,
               alpha: float, fe: TorchFrontEnd, rng: np.random.Generator, gen: torch.Generator,
               dev: torch.device, rooms: Sequence[np.ndarray] = ()) -> dict[str, torch.Tensor]:
    """The TTS half: durations, PS-mel imitation, and from phase 1 CTC on its mel
    (gradient into the TTS scaled by alpha) and on its waveform (:func:`wav_losses`)."""
    losses: dict[str, torch.Tensor] = {}
    # The TTS (the expensive half: its decoder runs at frame rate) sees
    # the first --tts-frac of the batch; the ASR sees all of it.
    nt = max(1, int(round(args.tts_frac * len(tok_len))))
    tokens, tok_len = tokens[:nt], tok_len[:nt]
    ps_target = b["ps_target"][:nt]
    tokens = tokens[:, : int(tok_len.max())]
    # Teacher durations at this step's chip (--fpt); the duration predictor
    # always learns the unscaled FPT, which length_scale then scales.
    fpt = int(args.fpt[int(rng.integers(len(args.fpt)))] if len(args.fpt) > 1 else args.fpt[0])   # one chip: no draw, as before
    tok_mask_l = (tokens != vocab.PAD).long()
    dur = tok_mask_l * fpt
    mel, fpad, log_dur = m.tts_m(tokens, durations=dur)
    mel_len = tok_len * fpt
    tgt_logdur = torch.log1p((tok_mask_l * FPT).float())
    tok_mask = tok_mask_l.float()
    losses["dur"] = 0.1 * (((log_dur - tgt_logdur) ** 2) * tok_mask).sum() / tok_mask.sum()
    w_mel = 1.0 if phase == 0 else max(1.0 - alpha, 0.1) if phase == 1 else 0.0
    if w_mel > 0 and fpt == FPT:    # the PS target is spoken at FPT
        losses["mel"] = w_mel * masked_l1(mel, ps_target.to(dev), mel_len)
    if phase >= 1:
        # Gradient into the TTS scaled by alpha, full gradient into the ASR.
        mel_a = alpha * mel + (1.0 - alpha) * mel.detach()
        snr_lo = 30.0 - 35.0 * (alpha if phase == 1 else 1.0)
        m_in = mel_a.cpu() if dev.type != "cpu" else mel_a
        if args.p_mel_room > 0:
            # The differentiable room: the TTS's gradient passes through the echo.
            echo = (torch.rand(nt, generator=gen) < args.p_mel_room).view(-1, 1, 1)
            rt60, drr = mel_room.sample_rooms(nt, gen)
            m_in = torch.where(echo, mel_room.reverberate(m_in, rt60, drr), m_in)
        m_aug = mel_augment(m_in, mel_len.cpu(), snr_lo if rng.random() < 0.8 else None, gen, strong=True).to(dev)
        losses["ctc_tts_mel"] = ctc(m.asr_m, m_aug, mel_len, tokens, tok_len)
        losses.update(wav_losses(args, m, mel, mel_a, mel_len, tokens, tok_len, phase, fe, rng, gen, dev, rooms))
    return losses


def step_losses(args: argparse.Namespace, m: Models, b: dict, phase: int, alpha: float, fe: TorchFrontEnd,
                rng: np.random.Generator, gen: torch.Generator, dev: torch.device,
                rooms: Sequence[np.ndarray] = ()) -> dict[str, torch.Tensor]:
    """Every loss of one batch, in a fixed order (their sum is the objective);
    ``rooms``: --p-room's training bank."""
    tokens, tok_len = b["tokens"].to(dev), b["tok_len"].to(dev)
    losses: dict[str, torch.Tensor] = {}
    # The receiver always keeps learning PS audio through the waveform channel.
    ps_mel = mel_augment(b["ps_rx"], b["ps_len"], None, gen, strong=False).to(dev)
    losses["ctc_ps"] = (1.0 if phase < 2 else 0.25) * ctc(m.asr_m, ps_mel, b["ps_len"].to(dev), tokens, tok_len)
    if not args.ps_only:
        losses.update(tts_losses(args, m, b, tokens, tok_len, phase, alpha, fe, rng, gen, dev, rooms))
    return losses


def optimise(args: argparse.Namespace, m: Models, losses: dict[str, torch.Tensor]) -> torch.Tensor:
    """One optimiser step on the sum of the losses (the TTS stays put with --ps-only); the total."""
    total = sum(losses.values())
    m.opt_asr.zero_grad(set_to_none=True)
    m.opt_tts.zero_grad(set_to_none=True)
    total.backward()
    torch.nn.utils.clip_grad_norm_(m.asr.parameters(), 1.0)
    m.opt_asr.step(); m.sch_asr.step()
    if not args.ps_only:
        torch.nn.utils.clip_grad_norm_(m.tts.parameters(), 1.0)
        m.opt_tts.step()
    m.sch_tts.step()
    return total


# ----------------------------------------------------------------------------- metrics and checkpoints
def record_step(args: argparse.Namespace, m: Models, out: Path, metrics_f, rec: dict, step: int, phase: int, best: float,
                val_seqs: list[list[int]], fe: TorchFrontEnd, meta: dict,
                val_rooms: Sequence[np.ndarray] = ()) -> float:
    """Main process, after a step: validate when due (best.pt if the score
    improved), append the metrics line, write last.pt when due; the best score."""
    if step % args.val_every == 0 or step == args.steps:
        val = validate(None if args.ps_only else m.tts, m.asr, val_seqs, fe, rooms=list(val_rooms), fpts=args.fpt)
        rec["val"] = {k: round(v, 4) for k, v in val.items()}
        rows = [v for k, v in val.items() if k in ("tts_wav_clean", "tts_wav_5dB", "tts_wav_0dB") or k.startswith("tts_wav_room")]
        score = val["ps_wav_5dB"] if args.ps_only else sum(rows) / len(rows)
        # Only phase-2 checkpoints compete for best (earlier ones lean on the PS anchor).
        if (phase == 2 or args.ps_only) and score < best:
            best = score
            save(out / "best.pt", {"step": step, "tts": m.tts.state_dict(), "asr": m.asr.state_dict(), "val": val, **meta})
        log.info("step %d val %s", step, json.dumps(rec["val"]))
    metrics_f.write(json.dumps(rec) + "\n")
    metrics_f.flush()
    if step % args.ckpt_every == 0 or step == args.steps:
        save(out / "last.pt", {"step": step, "best": best, "tts": m.tts.state_dict(), "asr": m.asr.state_dict(),
                               "opt_tts": m.opt_tts.state_dict(), "opt_asr": m.opt_asr.state_dict(),
                               "sch_tts": m.sch_tts.state_dict(), "sch_asr": m.sch_asr.state_dict(),
                               "torch_rng": torch.get_rng_state(), **meta})
    return best


def finish(args: argparse.Namespace, out: Path, corpus: dict, meta: dict) -> None:
    """Main process, after the loop: a best.pt even if no phase-2 validation
    ran, then the duration calibration into it."""
    if not (out / "best.pt").exists():
        st = torch.load(out / "last.pt", weights_only=False)
        save(out / "best.pt", {"step": st["step"], "tts": st["tts"], "asr": st["asr"], "val": {}, **meta})
    if not args.ps_only and args.calibrate_steps > 0:
        # Last stage: fit the duration predictor on unpadded batches (exporter/durations.py).
        from .durations import calibrate

        st = torch.load(out / "best.pt", weights_only=False)
        tts_cal = TTS(TTSConfig(**st["tts_cfg"]))
        tts_cal.load_state_dict(st["tts"])
        hist = calibrate(tts_cal, corpus["train"], steps=args.calibrate_steps)
        st["tts"], st["duration_calibration"] = tts_cal.state_dict(), {"steps": args.calibrate_steps, "histogram": hist}
        save(out / "best.pt", st)
        log.info("duration calibration: %s", dict(sorted(hist.items())))


# ----------------------------------------------------------------------------- main loop
def train_loop(args: argparse.Namespace, m: Models, place: Placement, corpus: dict, val_seqs: list[list[int]],
               step: int, best: float, meta: dict, rooms: ch.RoomBanks = NO_ROOMS) -> None:
    """From step to --steps. Data, channel RNG and augmentation generator are
    seeded from (seed, step, rank), so a resumed run draws fresh batches."""
    out: Path = args.out
    dev = place.dev
    ds = PSBatches(corpus["train"], args.batch_size, seed=args.seed * 100_003 + step * 7 + place.rank)
    loader = iter(torch.utils.data.DataLoader(ds, batch_size=None, num_workers=args.workers, persistent_workers=args.workers > 0))
    fe = TorchFrontEnd(device="cpu")
    rng = np.random.default_rng(args.seed * 31 + step + place.rank)
    gen = torch.Generator().manual_seed(args.seed * 17 + step + place.rank)
    metrics_f = open(out / "metrics.jsonl", "a") if place.main_proc else None
    bar = None
    if place.main_proc and not args.quiet:
        from tqdm import tqdm

        bar = tqdm(total=args.steps, initial=step, desc="artoo-train", dynamic_ncols=True)
    t_start = time.time()
    while step < args.steps:
        phase, alpha = phase_of(step, args.steps, args.phase0, args.phase1)
        if args.ps_only:
            phase, alpha = 0, 0.0
        losses = step_losses(args, m, next(loader), phase, alpha, fe, rng, gen, dev, rooms.train)
        total = optimise(args, m, losses)
        step += 1
        if bar:
            bar.update(1)
            bar.set_postfix(ph=phase, loss=f"{float(total):.3f}")
        if place.main_proc:
            rec = {"step": step, "phase": phase, "alpha": round(alpha, 4), "t": round(time.time() - t_start, 1), **{k: round(float(v.detach()), 5) for k, v in losses.items()}}
            best = record_step(args, m, out, metrics_f, rec, step, phase, best, val_seqs, fe, meta, rooms.val)
    if bar:
        bar.close()
    if metrics_f is not None:
        metrics_f.close()


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    bad = check_args(args)
    if bad is not None:
        return bad
    if args.threads:
        torch.set_num_threads(args.threads)
    place = placement(args)

    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(args.seed + place.rank)
    corpus = build_corpus()
    if args.random_frac > 0:
        from .finetune_asr import random_payloads

        corpus["train"] = corpus["train"] + random_payloads(int(round(args.random_frac * len(corpus["train"]))), args.seed)
    rooms = ch.room_banks(args.rooms, args.seed, progress=not args.quiet) if args.p_room > 0 else NO_ROOMS
    vrng = np.random.default_rng(99)
    val_seqs = [framed(p, vrng) for p in corpus["val"][: args.val_size]]

    m = build_models(args, place.dev)
    step, best = 0, float("inf")
    if args.resume and (out / "last.pt").exists():
        step, best = resume(m, out / "last.pt", place.dev)
    wrap_ddp(m, place.world)
    if place.main_proc:
        log.info("TTS %d params, ASR %d params", count_params(m.tts), count_params(m.asr))
    meta = checkpoint_meta(args, m)
    train_loop(args, m, place, corpus, val_seqs, step, best, meta, rooms)
    if place.main_proc:
        finish(args, out, corpus, meta)
    if place.world > 1:
        torch.distributed.destroy_process_group()
    return 0


if __name__ == "__main__":
    sys.exit(main())
