"""Models for a run: the co-trained bundle (ONNX through the edge runtime, or a
torch checkpoint), the untrained and detached baselines, and the peers; each
becomes an adapter, or a reason it is not available."""
from __future__ import annotations

import argparse
import shutil
import tempfile
from pathlib import Path
from typing import Any

from .adapters import ArtooSystem, GGWaveSystem, ProfileReceiverSystem, ReceiverSystem, WhisperSystem
from .paths import REPO, shown_path
from .registry import GROUPS, REAL_LINK_ROWS

COTRAINED_PATHS = (("artoo_tts_mel", "tts_mel"), ("artoo_tts_wav", "tts_wav"), ("artoo_ps_wav", "ps_wav"))
DETACHED_KEYS = ("ps_detached", "detached_tts_mel", "detached_tts_wav")


def copy_load(path: Path, name: str) -> tuple[Any, dict]:
    """Load a checkpoint from a private copy (training may rewrite it)."""
    from ..bundles import TorchBundle

    with tempfile.TemporaryDirectory(prefix="artoo-eval-") as td:
        tmp = Path(td) / Path(path).name
        shutil.copyfile(path, tmp)
        import torch

        st = torch.load(tmp, map_location="cpu", weights_only=False)
        b = TorchBundle.from_checkpoint(tmp, name=name)
    return b, {"path": shown_path(path), "step": st.get("step")}


def load_cotrained(a: argparse.Namespace) -> tuple[Any, dict]:
    """--checkpoint if given, else the ONNX models, else models/artoo.pt."""
    if a.checkpoint:
        b, info = copy_load(a.checkpoint, "cotrained")
        return b, {"kind": "torch checkpoint", **info}
    try:
        from edge_runtime.inference import ModelBundle

        try:
            b = ModelBundle.load(str(a.models), threads=a.threads)
        except TypeError:
            b = ModelBundle.load(str(a.models))
        desc = {k: shown_path(getattr(b, k)) for k in ("variant", "quantization", "quantize", "tts_path", "asr_path") if hasattr(b, k)}
        return b, {"kind": "ONNX (edge_runtime.inference.ModelBundle)", "path": shown_path(a.models), **desc}
    except Exception as e:
        pt = Path(a.models) / "artoo.pt"
        if pt.is_file():
            b, info = copy_load(pt, "cotrained")
            return b, {"kind": f"torch checkpoint (ONNX unavailable: {type(e).__name__}: {e})", **info}
        raise RuntimeError(f"no co-trained models: ONNX in {a.models} failed ({type(e).__name__}: {e}) and no --checkpoint") from e


def _add_cotrained(a, wanted, systems, missing, info) -> None:
    try:
        b, info["cotrained"] = load_cotrained(a)
        info["bundle"] = b
        for key, path in COTRAINED_PATHS:
            if key in wanted:
                systems[key] = ArtooSystem(key, b, path)
        if "artoo_tts_wav" in wanted:
            _add_real_links(b, systems, missing)
    except Exception as e:
        for key in ("artoo_tts_mel", "artoo_tts_wav", "artoo_ps_wav", *REAL_LINK_ROWS):
            missing[key] = str(e)


def _add_real_links(b: Any, systems: dict, missing: dict) -> None:
    """The real-link rows: normal always, the other profiles where the bundle
    decodes them (artoo.json "profiles" and "asr_stretch")."""
    decodes = tuple(getattr(b, "profiles", None) or ("normal", "robust"))
    for key, profile in REAL_LINK_ROWS.items():
        if profile not in decodes:
            missing[key] = f"the models do not decode the {profile} profile (artoo.json profiles: {', '.join(decodes)})"
            continue
        try:
            systems[key] = (ReceiverSystem(key, b) if profile == "normal"
                            else ProfileReceiverSystem(key, b, profile))
        except Exception as e:
            missing[key] = f"edge_runtime receiver unavailable ({type(e).__name__}: {e})"


def _add_untrained(a, systems, missing) -> None:
    try:
        from ..bundles import TorchBundle

        systems["artoo_untrained"] = ArtooSystem("artoo_untrained", TorchBundle.untrained(a.seed), "tts_wav")
    except Exception as e:
        missing["artoo_untrained"] = f"{type(e).__name__}: {e}"


def _add_detached(a, systems, missing, info) -> None:
    det = a.detached
    if det is None:
        det = next((p for p in (REPO / "runs" / "detached_step600.pt", REPO / "models" / "detached.pt") if p.is_file()), None)
    if det is None or not Path(det).is_file():
        for key in DETACHED_KEYS:
            missing[key] = "no detached checkpoint (runs/detached_step600.pt, models/detached.pt or --detached)"
        return
    try:
        b, info["detached"] = copy_load(Path(det), "detached")
        systems["ps_detached"] = ArtooSystem("ps_detached", b, "ps_wav")
        if getattr(b, "tts", True) is not None:
            systems["detached_tts_mel"] = ArtooSystem("detached_tts_mel", b, "tts_mel")
            systems["detached_tts_wav"] = ArtooSystem("detached_tts_wav", b, "tts_wav")
    except Exception as e:
        for key in DETACHED_KEYS:
            missing[key] = f"{type(e).__name__}: {e}"


def _add_peers(a, wanted, systems, missing) -> None:
    for key in GROUPS["ggwave"]:
        if key in wanted:
            try:
                systems[key] = GGWaveSystem(key, key.split("_", 1)[1])
            except Exception as e:
                missing[key] = f"ggwave unavailable ({type(e).__name__}: {e}); run exporter/baselines/setup.sh"
    if "whisper_tiny" in wanted:
        try:
            systems["whisper_tiny"] = WhisperSystem("whisper_tiny", a.threads)
        except Exception as e:
            missing["whisper_tiny"] = f"{type(e).__name__}: {e}"


def build_systems(a: argparse.Namespace, wanted: list[str]) -> tuple[dict[str, Any], dict[str, str], dict]:
    """(key -> adapter, key -> why not available, model info for the report;
    info["bundle"] is the co-trained bundle, which the footprint reads)."""
    systems: dict[str, Any] = {}
    missing: dict[str, str] = {}
    info: dict = {}
    if any(key in wanted for key, _ in COTRAINED_PATHS):
        _add_cotrained(a, wanted, systems, missing, info)
    if "artoo_untrained" in wanted:
        _add_untrained(a, systems, missing)
    if "ps_detached" in wanted:
        _add_detached(a, systems, missing, info)
    _add_peers(a, wanted, systems, missing)
    return systems, missing, info
