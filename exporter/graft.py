"""Put one checkpoint's transmitter together with another's receiver.

A joint re-co-training moves the receiver away from the deployment
adaptation its fine-tunes gave it (docs/room_finetune.md), so the shipped
bundle takes the new TTS and a receiver that was fine-tuned for deployment,
then fine-tunes that receiver on the new TTS (docs/profiles.md):

    python -m exporter.graft --tts runs/jr/cal.pt --asr runs/mr32/best.pt --out runs/jr/hyb.pt
    artoo-finetune-asr --checkpoint runs/jr/hyb.pt ...

The result is an ordinary checkpoint: the TTS's entries (weights, config,
calibrated durations, step) with the receiver's ``asr``, ``asr_cfg`` and the
record of the receiver's fine-tunes (``finetune``, whose ``--fpt`` says which
profiles the export declares). Optimiser and run state are dropped, since
they belong to neither half.
"""
from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

import torch

from .export import ExportError, load_checkpoint, strip_checkpoint

log = logging.getLogger("artoo.graft")


def graft(tts_ckpt: dict, asr_ckpt: dict, note: str = "") -> dict:
    """A checkpoint with ``tts_ckpt``'s transmitter and ``asr_ckpt``'s receiver."""
    for name, st, key in (("--tts", tts_ckpt, "tts"), ("--asr", asr_ckpt, "asr")):
        if st.get(key) is None:
            raise ValueError(f"{name} checkpoint holds no {key} weights")
    # What the export keeps (weights, configs, durations, provenance). The
    # fine-tune record is the receiver's: the TTS checkpoint's describes its old one.
    out = strip_checkpoint(tts_ckpt)
    out.pop("finetune", None)
    ft = strip_checkpoint(asr_ckpt).get("finetune")
    if isinstance(ft, dict):
        out["finetune"] = ft
    out["asr"] = asr_ckpt["asr"]
    if "asr_cfg" in asr_ckpt:
        out["asr_cfg"] = asr_ckpt["asr_cfg"]
    else:
        out.pop("asr_cfg", None)       # the receiver's default config, not the TTS run's
    out["graft"] = note
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m exporter.graft", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tts", type=Path, required=True, help="checkpoint whose TTS (and durations) to keep")
    p.add_argument("--asr", type=Path, required=True, help="checkpoint whose receiver to keep")
    p.add_argument("--out", type=Path, required=True, help="where to write the combined checkpoint")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    for path in (args.tts, args.asr):
        if not path.is_file():
            print(f"graft: no such checkpoint: {path}", file=sys.stderr)
            return 2
    try:
        out = graft(load_checkpoint(args.tts), load_checkpoint(args.asr), note=f"TTS: {args.tts}; ASR: {args.asr}")
    except (ExportError, ValueError) as e:
        print(f"graft: {e}", file=sys.stderr)
        return 2
    args.out.parent.mkdir(parents=True, exist_ok=True)
    torch.save(out, args.out)
    log.info("graft: wrote %s (TTS of %s, ASR of %s)", args.out, args.tts, args.asr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
