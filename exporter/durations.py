"""Duration-predictor calibration, the last stage of training.

During co-training the TTS runs on teacher durations (6 frames a token, the
PS chip), so the duration predictor only ever gets a 0.1-weighted regression
loss, and its BatchNorm statistics are taken over padded batches. On the
device it runs on one unpadded message, where a prediction of 5.4 frames
rounds to 5 and shifts every later token. This stage freezes the rest of the
TTS and fits the predictor alone on unpadded, equal-length batches until its
rounded prediction is the chip length.

    python -m exporter.durations --checkpoint runs/main/best.pt --out models/artoo.pt
"""
from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

import numpy as np
import torch

from edge_runtime.config import AUDIO

from .corpus import build_corpus
from .data import framed  # the same framing the networks were trained on
from .models import TTS, TTSConfig

log = logging.getLogger("artoo.durations")


def _batches(msgs: list[list[int]], batch: int, rng: np.random.Generator, framed) -> torch.Tensor:
    seqs = [framed(m, rng) for m in msgs]
    by_len: dict[int, list[list[int]]] = {}
    for s in seqs:
        by_len.setdefault(len(s), []).append(s)
    lens = [n for n, v in by_len.items() if len(v) >= 2]
    while True:
        n = lens[int(rng.integers(len(lens)))]
        group = by_len[n]
        pick = rng.integers(len(group), size=min(batch, len(group)))
        yield torch.tensor([group[i] for i in pick])


def calibrate(tts: TTS, msgs: list[list[int]], steps: int = 2000, batch: int = 32, seed: int = 0) -> dict:
    """Fit tts.duration in place; returns the rounded-duration histogram after."""
    rng = np.random.default_rng(seed)
    target = float(np.log1p(AUDIO.frames_per_token))
    tts.eval()
    tts.duration.train()
    tts.duration.drop.eval()  # BatchNorm re-estimates its statistics; no dropout noise
    opt = torch.optim.Adam(tts.duration.parameters(), lr=1e-3)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)
    it = _batches(msgs, batch, rng, framed)
    for step in range(steps):
        if step == steps // 2:
            # Second half in eval mode: BatchNorm frozen at its running
            # statistics, so what is fitted is exactly what the device computes.
            tts.duration.eval()
        tok = next(it)
        with torch.no_grad():
            h, _ = tts.encode(tok)
        loss = ((tts.duration(h) - target) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        if step % 100 == 0:
            log.info("durations step %d loss %.5f", step, float(loss.detach()))
    tts.eval()
    hist: dict[int, int] = {}
    with torch.no_grad():
        for m in msgs[:200]:
            tok = torch.tensor([framed(m, rng)])
            h, pad = tts.encode(tok)
            for d in tts.predict_durations(tts.duration(h), pad)[0].tolist():
                hist[d] = hist.get(d, 0) + 1
    return hist


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m exporter.durations", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", type=Path, required=True)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--steps", type=int, default=2000)
    a = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    st = torch.load(a.checkpoint, map_location="cpu", weights_only=False)
    tts = TTS(TTSConfig(**st["tts_cfg"]))
    tts.load_state_dict(st["tts"])
    corpus = build_corpus()
    hist = calibrate(tts, corpus["train"], steps=a.steps)
    log.info("rounded durations on 200 val-style messages: %s", dict(sorted(hist.items())))
    keep = {k: v for k, v in st.items() if k not in ("opt_tts", "opt_asr", "sch_tts", "sch_asr", "torch_rng")}
    keep["tts"] = tts.state_dict()
    keep["duration_calibration"] = {"steps": a.steps, "histogram": hist}
    a.out.parent.mkdir(parents=True, exist_ok=True)
    torch.save(keep, a.out)
    print(f"durations calibrated: {dict(sorted(hist.items()))} -> {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
