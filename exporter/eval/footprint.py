"""Experiment 7: parameters, sizes on disk and E2E latency (from experiment 3)
per system."""
from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from .conditions import E3_COND
from .loading import copy_load
from .registry import GROUPS


def _params(module) -> int:
    return int(sum(p.numel() for p in module.parameters())) if module is not None else 0


def _architecture(a: argparse.Namespace, info: dict) -> Any:
    """A bundle with torch modules to count parameters on: the co-trained one
    when it is torch, else models/artoo.pt, else an untrained one."""
    b = info.get("bundle")
    if b is not None and hasattr(b, "tts") and hasattr(b, "asr"):
        return b
    try:
        from ..bundles import TorchBundle

        pt = Path(a.models) / "artoo.pt"
        return copy_load(pt, "arch")[0] if pt.is_file() else TorchBundle.untrained(0)
    except Exception:
        return None


def _ggwave_bytes() -> int | None:
    try:
        import ggwave

        return Path(ggwave.__file__).stat().st_size
    except Exception:
        return None


def _whisper_bytes() -> int | None:
    try:
        from ..baselines.whisper_link import whisper_model_path

        p = whisper_model_path()
        if p:
            return sum(f.stat().st_size for f in Path(p).iterdir() if f.is_file())
    except Exception:
        pass
    return None


def footprint(a: argparse.Namespace, info: dict, results: dict, systems: dict) -> dict:
    """{system: params, fp32 / int8 bytes (None: no file), latency_ms, ...}."""
    out: dict = {}
    arch = _architecture(a, info)
    tts_p = _params(arch.tts) if arch is not None else None
    asr_p = _params(arch.asr) if arch is not None else None
    mdir = Path(a.models)

    def size(*names):
        fs = [mdir / n for n in names]
        return sum(f.stat().st_size for f in fs) if all(f.is_file() for f in fs) else None

    fp32 = size("tts.onnx", "asr.onnx")
    int8 = size("tts.int8.onnx", "asr.int8.onnx")
    e3 = results.get("e3", {})

    def lat(key):
        c = e3.get(key, {}).get(E3_COND.name, {})
        return c.get("latency_ms") if c.get("n") else None

    total = (tts_p + asr_p) if tts_p is not None else None
    out["artoo_tts_wav"] = {"params": total, "fp32_bytes": fp32, "fp32_est_bytes": 4 * total if total else None,
                            "int8_bytes": int8, "latency_ms": lat("artoo_tts_wav"), "latency_rx_ms": lat("artoo_tts_wav_rx"),
                            "tts_params": tts_p, "asr_params": asr_p}
    out["artoo_untrained"] = {"params": total, "fp32_bytes": None, "fp32_est_bytes": 4 * total if total else None,
                              "int8_bytes": None, "latency_ms": lat("artoo_untrained")}
    out["ps_detached"] = {"params": asr_p, "fp32_bytes": None, "fp32_est_bytes": 4 * asr_p if asr_p else None,
                          "int8_bytes": None, "latency_ms": lat("ps_detached")}
    gsize = _ggwave_bytes()
    for key in GROUPS["ggwave"]:
        out[key] = {"params": 0, "fp32_bytes": gsize, "int8_bytes": None, "latency_ms": lat(key)}
    out["whisper_tiny"] = {"params": 39_000_000, "params_note": "published (tiny.en)", "fp32_bytes": None,
                           "int8_bytes": None, "model_bytes": _whisper_bytes(), "latency_ms": lat("whisper_tiny")}
    return out
