"""Load the exported Artoo graphs and run them (numpy + onnxruntime only).

    bundle = ModelBundle.load()            # int8 graphs from resolve_models_dir()
    mel = bundle.tts_mel(ids)              # (T, 40) float32 log-mel
    logp = bundle.asr_logits(mel)          # (T', 128) float32 log-softmax

The models directory (see :func:`resolve_models_dir`) holds ``artoo.json``
(written by ``artoo-export``) and the graphs it names. Every graph's sha256
is checked against the manifest before onnxruntime sees it; the bytes that
were hashed are the bytes that are loaded.
"""
from __future__ import annotations

import copy
import dataclasses
import hashlib
import json
import os
import sys
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import onnxruntime as ort

from . import manifest as manifest_format
from .align import log_softmax
from .config import AUDIO, AudioConfig, FrameConfig
from .manifest import MANIFEST, ModelError
from .vocab import VOCAB_SIZE, ctc_greedy

ENV_VAR = "ARTOO_MODELS"
ROLES = ("tts", "asr")


def _first_line(e: BaseException) -> str:
    text = str(e).strip()
    return text.splitlines()[0] if text else type(e).__name__


def resolve_models_dir(path: str | os.PathLike | None = None) -> Path:
    """Where the models live: `path` if given, else $ARTOO_MODELS, else the
    checkout's models/ next to the package if it holds a manifest, else
    <sys.prefix>/share/artoo/models (a `pip install .`)."""
    if path is not None and str(path) != "":
        return Path(path).expanduser()
    env = os.environ.get(ENV_VAR)
    if env:
        return Path(env).expanduser()
    # A checkout's own models/ wins over an installed copy, so a re-export in
    # a development tree is never shadowed by what an earlier install copied.
    checkout = Path(__file__).resolve().parent.parent / "models"
    if (checkout / MANIFEST).is_file():
        return checkout
    shared = Path(sys.prefix) / "share" / "artoo" / "models"
    if shared.is_dir():
        return shared
    return checkout


def session_options(threads: int = 1) -> ort.SessionOptions:
    """The one onnxruntime configuration, shared by the device and the exporter's checks."""
    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.log_severity_level = 3
    # Threads sleep instead of spinning between runs: the robot's audio
    # capture shares these cores.
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    # The int8 graphs store Conv kernels and the embedding as int8 behind a
    # DequantizeLinear. With the QDQ transformers off, constant folding turns
    # those into float constants once, at load, instead of dequantising them on
    # every run (ASR 4.57 -> 4.06 ms on a 1.8 s window, interleaved runs,
    # benchmarks/bench_runtime.py). The graphs contain no QDQ pairs to fuse.
    so.add_session_config_entry("session.disable_quant_qdq", "1")
    return so


def _session(data: bytes, threads: int, where: Path) -> ort.InferenceSession:
    so = session_options(threads)
    try:
        return ort.InferenceSession(data, so, providers=["CPUExecutionProvider"])
    except Exception as e:  # noqa: BLE001 - onnxruntime raises several types
        raise ModelError(f"{where}: onnxruntime cannot load the graph: {_first_line(e)}") from e


class ModelBundle:
    """The TTS and ASR onnxruntime sessions of one verified export."""

    def __init__(self, models_dir: Path, manifest: dict[str, Any], variant: str,
                 tts: ort.InferenceSession | None, asr: ort.InferenceSession | None,
                 threads: int):
        self._dir = models_dir
        self._manifest = manifest
        self._variant = variant
        self._tts = tts
        self._asr = asr
        self._threads = threads
        self._graphs = manifest["graphs"][variant]

    # ------------------------------------------------------------------ loading
    @classmethod
    def load(cls, models_dir: str | os.PathLike | None = None, threads: int = 1,
             quantized: bool = True, roles: Sequence[str] = ROLES) -> "ModelBundle":
        """Read artoo.json, verify and load the graphs.

        quantized=True takes the int8 graphs, or the fp32 ones when the export
        has no int8 variant; quantized=False requires the fp32 graphs.
        ``roles``: the graphs to load ("tts", "asr"); a receiver needs only
        the ASR, a transmitter only the TTS.
        Raises ModelError (missing directory, manifest or graph; sha256
        mismatch; a graph onnxruntime rejects; a manifest this runtime cannot use).
        """
        if not isinstance(threads, int) or isinstance(threads, bool) or threads < 1:
            raise ValueError(f"threads must be a positive integer, not {threads!r}")
        roles = tuple(roles)
        if not roles or any(r not in ROLES for r in roles):
            raise ValueError(f"roles must be a non-empty subset of {ROLES}, not {roles!r}")
        root = resolve_models_dir(models_dir)
        if not root.is_dir():
            raise ModelError(f"models directory not found: {root} (run artoo-export, or set ${ENV_VAR})")
        manifest = _read_manifest(root / MANIFEST)
        variant, graphs = _pick_variant(manifest, quantized, root / MANIFEST)
        sessions: dict[str, ort.InferenceSession | None] = {"tts": None, "asr": None}
        for role in roles:
            entry = graphs.get(role)
            if not isinstance(entry, dict) or not isinstance(entry.get("file"), str) or not isinstance(entry.get("sha256"), str):
                raise ModelError(f"{root / MANIFEST}: graphs.{variant}.{role} needs 'file' and 'sha256'")
            if Path(entry["file"]).name != entry["file"] or entry["file"] in ("", ".", ".."):
                raise ModelError(f"{root / MANIFEST}: graph file {entry['file']!r} must be a plain name inside the models directory")
            path = root / entry["file"]
            data = _read_verified(path, entry["sha256"])
            sess = _session(data, threads, path)
            _check_io(sess, role, path)
            sessions[role] = sess
        return cls(root, manifest, variant, sessions["tts"], sessions["asr"], threads)

    # ------------------------------------------------------------------ properties
    @property
    def manifest(self) -> dict[str, Any]:
        """A copy of artoo.json."""
        return copy.deepcopy(self._manifest)

    @property
    def models_dir(self) -> Path:
        return self._dir

    @property
    def profiles(self) -> tuple[str, ...]:
        """The speaking-rate profiles this export's receiver was trained to
        read (artoo.json "profiles"; edge_runtime.profiles)."""
        return manifest_format.decodable_profiles(self._manifest)

    @property
    def asr_stretch(self) -> int:
        """How many times the receiver may repeat each log-mel frame to read
        chips that much shorter than it was trained on (artoo.json
        "asr_stretch"; 1: never)."""
        return manifest_format.asr_stretch(self._manifest)

    @property
    def audio(self) -> AudioConfig:
        """The export's audio settings (artoo.json "audio"); the keys the
        graphs depend on equal the runtime's (checked at load)."""
        return _config(AudioConfig, self._manifest["audio"])

    @property
    def frame(self) -> FrameConfig:
        """The export's frame settings (artoo.json "frame")."""
        return _config(FrameConfig, self._manifest["frame"])

    @property
    def roles(self) -> tuple[str, ...]:
        """The graphs this bundle loaded."""
        return tuple(r for r in ROLES if getattr(self, f"_{r}") is not None)

    @property
    def variant(self) -> str:
        """'int8' or 'fp32': which graphs were loaded."""
        return self._variant

    @property
    def quantized(self) -> bool:
        return self._variant != "fp32"

    @property
    def quantization(self) -> str:
        """The export's quantisation method ('fp32', 'dyn-matmul-u8-wconv', ...)."""
        return str(self._graphs["tts"].get("quantization", self._variant))

    @property
    def tts_path(self) -> Path:
        return self._dir / self._graphs["tts"]["file"]

    @property
    def asr_path(self) -> Path:
        return self._dir / self._graphs["asr"]["file"]

    @property
    def threads(self) -> int:
        return self._threads

    # ------------------------------------------------------------------ inference
    def tts(self, ids: Sequence[int], length_scale: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
        """Token ids -> (mel (T, n_mels) float32, durations (L,) int64 frames per token).
        ``length_scale`` scales the durations (a profile's, edge_runtime.profiles)."""
        tokens = np.asarray(ids, dtype=np.int64)
        if tokens.ndim != 1 or tokens.size == 0:
            raise ValueError(f"ids must be a non-empty 1-D sequence, got shape {tokens.shape}")
        if tokens.min() < 0 or tokens.max() >= VOCAB_SIZE:
            raise ValueError(f"token id out of range 0..{VOCAB_SIZE - 1}")
        scale = float(length_scale)
        if not 0.1 <= scale <= 4.0:
            raise ValueError(f"length_scale must be 0.1..4, got {length_scale}")
        mel, dur = self._need("tts").run(None, {"tokens": tokens[None],
                                                "length_scale": np.asarray([scale], np.float32)})
        return np.ascontiguousarray(mel[0], dtype=np.float32), dur[0]

    def tts_mel(self, ids: Sequence[int], length_scale: float = 1.0) -> np.ndarray:
        """Token ids -> log-mel (T, n_mels) float32, T = sum of the predicted durations."""
        return self.tts(ids, length_scale)[0]

    def asr_logits(self, mel: np.ndarray) -> np.ndarray:
        """Log-mel (T, n_mels) (or (1, T, n_mels)) -> CTC log-probabilities
        (T', vocab) float32, T' = (T - 1) // stride + 1 (the manifest's
        graphs.*.asr.out_frames)."""
        x = np.asarray(mel, dtype=np.float32)
        if x.ndim == 3 and x.shape[0] == 1:
            x = x[0]
        if x.ndim != 2 or x.shape[1] != AUDIO.n_mels or x.shape[0] < 1:
            raise ValueError(f"mel must be (T, {AUDIO.n_mels}) with T >= 1, got shape {np.shape(mel)}")
        logits = self._need("asr").run(None, {"mel": np.ascontiguousarray(x)[None]})[0][0]
        return log_softmax(logits)

    def asr_greedy(self, mel: np.ndarray) -> list[int]:
        """Greedy CTC decode of a log-mel: token ids (blanks and repeats collapsed)."""
        return ctc_greedy(np.argmax(self.asr_logits(mel), axis=-1).tolist())

    def _need(self, role: str) -> ort.InferenceSession:
        sess = getattr(self, f"_{role}")
        if sess is None:
            raise ModelError(f"this ModelBundle was loaded without the {role.upper()} graph "
                             f"(roles={self.roles}); load it with roles including {role!r}")
        return sess

    @property
    def provenance(self) -> str:
        """Which training produced these graphs, for reports: "step 2100" or
        "step 2100, receiver fine-tuned 2500 + 1000 steps" (one per stage)."""
        ck = self._manifest.get("checkpoint") or {}
        out = f"step {ck.get('step', '?')}"
        steps, ft = [], ck.get("finetune") or {}
        while isinstance(ft, dict) and ft.get("step"):
            steps.insert(0, str(ft["step"]))
            ft = ft.get("previous")
        return out + (f", receiver fine-tuned {' + '.join(steps)} steps" if steps else "")

    def __repr__(self) -> str:
        step = (self._manifest.get("checkpoint") or {}).get("step")
        return f"ModelBundle({str(self._dir)!r}, variant={self._variant!r}, step={step}, threads={self._threads})"


# ---------------------------------------------------------------------- helpers
def _config(cls: Any, values: dict[str, Any]) -> Any:
    """A config dataclass from a manifest section: its known keys, the
    runtime's defaults for keys an older export does not have."""
    names = {f.name for f in dataclasses.fields(cls)}
    return cls(**{k: v for k, v in values.items() if k in names})


def _read_manifest(path: Path) -> dict[str, Any]:
    return manifest_format.read(path)


def _pick_variant(manifest: dict[str, Any], quantized: bool, where: Path) -> tuple[str, dict]:
    graphs = manifest.get("graphs")
    if not isinstance(graphs, dict) or not graphs:
        raise ModelError(f"{where}: manifest lists no graphs")
    order = ("int8", "fp32") if quantized else ("fp32",)
    for v in order:
        if isinstance(graphs.get(v), dict):
            return v, graphs[v]
    have = ", ".join(sorted(graphs)) or "none"
    want = "int8 or fp32" if quantized else "fp32 (export with --quantize none)"
    raise ModelError(f"{where}: no {want} graphs in the manifest (has: {have})")


def _read_verified(path: Path, expected: str) -> bytes:
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise ModelError(f"graph not found: {path}") from None
    except OSError as e:
        raise ModelError(f"{path}: cannot read graph: {e.strerror or _first_line(e)}") from e
    actual = hashlib.sha256(data).hexdigest()
    if actual != expected.lower():
        raise ModelError(f"{path}: sha256 mismatch (manifest {expected}, file {actual}); the graph is corrupt or not from this export")
    return data


def _check_io(sess: ort.InferenceSession, role: str, path: Path) -> None:
    ins = [i.name for i in sess.get_inputs()]
    outs = [o.name for o in sess.get_outputs()]
    want_in, want_out = manifest_format.io_names(role)
    if ins != want_in or outs != want_out:
        raise ModelError(f"{path}: {role.upper()} graph has inputs {ins} / outputs {outs}, expected {want_in} / {want_out}")


__all__ = ["ModelBundle", "ModelError", "resolve_models_dir"]
