"""artoo-export: turn a training checkpoint into the ONNX graphs the robot runs.

    artoo-export [--checkpoint models/artoo.pt] [--quantize int8|none] [--out models/]

Writes into --out:

* ``tts.onnx`` / ``asr.onnx`` (``--quantize none``) or ``tts.int8.onnx`` /
  ``asr.int8.onnx`` (``--quantize int8``, the default);
* ``artoo.json``, the manifest: vocabulary, audio / frame / Griffin-Lim
  settings, model configs, every graph's file name + sha256 + size +
  quantisation, the checkpoint's name + sha256 + step + val metrics;
* ``tokens.txt`` (sherpa-onnx style vocabulary);
* ``artoo.pt``, the checkpoint without optimiser state (unless --checkpoint
  already is that file).

Graphs (torch.onnx dynamo exporter, opset 18, batch fixed to 1):

* TTS: ``tokens`` int64 (1, L) -> ``mel`` float32 (1, T, 40), ``durations``
  int64 (1, L); T = sum(durations) comes from the model's own duration
  predictor, so it is data dependent.
* ASR: ``mel`` float32 (1, T, 40) -> ``logits`` float32 (1, T_out, 128),
  T_out = (T - 1) // 4 + 1, raw (pre-softmax) CTC logits.

int8 (``dyn-matmul-u8-wconv``; benchmarks/bench_quant.py holds the comparison):

* MatMul weights: onnxruntime dynamic quantisation, uint8 weights, per tensor,
  only MatMuls with a constant B (attention's activation x activation
  MatMuls stay float). uint8 rather than int8 weights: onnxruntime's u8 x s8
  kernel saturates on x86 AVX2 without VNNI (max mel error 0.65 vs 0.05 here).
* Conv kernels and the embedding table: *stored* int8, symmetric per output
  channel / row, behind a DequantizeLinear; the Conv / Gather run in float.
  This keeps both graphs under 2.5 MB without ConvInteger, the trap of
  quantize_dynamic's defaults: older onnxruntime implements ConvInteger only
  for uint8 weights (1.16.3, which pyproject still allows, refuses the int8
  graph with NOT_IMPLEMENTED; 1.32 runs it).

Every graph carries the manifest's top-level keys as ONNX metadata_props
(JSON-encoded values; its ``graphs`` entry lists the files without hashes,
since a file cannot contain its own hash). Metadata is written before the
files are hashed; the manifest hashes are of the final files.
"""
from __future__ import annotations

import argparse
import contextlib
import datetime as _dt
import hashlib
import io
import json
import logging
import os
import sys
import tempfile
import time
import warnings
from dataclasses import asdict, fields
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np  # noqa: E402
import onnx  # noqa: E402
import onnxruntime as ort  # noqa: E402
import torch  # noqa: E402
from onnxruntime.quantization import CalibrationDataReader  # noqa: E402
from torch import nn  # noqa: E402

from edge_runtime import vocab  # noqa: E402
from edge_runtime import manifest as manifest_format  # noqa: E402
from edge_runtime.config import AUDIO, FRAME  # noqa: E402
from edge_runtime.mel import logmel, normalize_rms  # noqa: E402
from edge_runtime.synth import synthesize  # noqa: E402

from edge_runtime.profiles import PROFILES  # noqa: E402

from .models import ASR, TTS, ASRConfig, TTSConfig  # noqa: E402

log = logging.getLogger("artoo.export")

# The format and the graphs' I/O contract are the runtime's (edge_runtime/manifest.py).
FORMAT, FORMAT_VERSION, MANIFEST = manifest_format.FORMAT, manifest_format.SUPPORTED_FORMAT_VERSION, manifest_format.MANIFEST
TTS_IO, ASR_IO = manifest_format.GRAPH_IO["tts"], manifest_format.GRAPH_IO["asr"]
OPSET = 18
# onnxruntime 1.16, the oldest the runtime's pyproject allows, reads ONNX IR <= 9
# (the dynamo exporter writes 10 but uses nothing IR 10 added).
IR_VERSION = 9
EXPORTER = "torch.onnx.export(dynamo=True)"
TOLERANCE = 1e-4  # fp32 ONNX vs torch, max abs
TOKENS_FILE = "tokens.txt"
CHECKPOINT_FILE = "artoo.pt"
CHECKPOINT_KEEP = ("tts", "asr", "tts_cfg", "asr_cfg", "audio_cfg", "frame_cfg", "args", "step", "val",
                   "duration_calibration", "finetune")

# --quantize value -> manifest variant -> graph files
VARIANTS = {"none": "fp32", "int8": "int8"}
GRAPH_FILES = {
    "fp32": {"tts": "tts.onnx", "asr": "asr.onnx"},
    "int8": {"tts": "tts.int8.onnx", "asr": "asr.int8.onnx"},
}
# Quantisation methods compared by benchmarks/bench_quant.py.
QUANT_METHODS = {
    "fp32": "no quantisation",
    "dyn-matmul": "(a) dynamic, MatMul/Gemm weights only, int8 per tensor (quantize_dynamic's default weight type)",
    "dyn-matmul-pc": "(a') as (a), per channel",
    "dyn-matmul-u8": "(a'') as (a), uint8 weights (u8u8 kernel: no u8s8 saturation on AVX2 without VNNI)",
    "dyn-matmul-u8-wconv": "(a+) as (a''), plus Conv kernels + embedding stored int8 per channel (DequantizeLinear -> float op)",
    "dyn-all-s8": "(b0) quantize_dynamic defaults: int8 weights, all ops incl. Conv -> ConvInteger(u8, s8)",
    "dyn-all-u8": "(b) dynamic, uint8 weights, all ops incl. Conv -> ConvInteger(u8, u8)",
    "static-qdq": "(c) static QDQ, int8 per-channel weights, uint8 activations, MinMax calibration on synthesizer data",
}
DEFAULT_INT8 = "dyn-matmul-u8-wconv"



class ExportError(Exception):
    """A failed export step; the message is one line."""


# ----------------------------------------------------------------------------- checkpoint
def sha256_file(path: str | os.PathLike) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def load_checkpoint(path: str | os.PathLike) -> dict:
    path = Path(path)
    if not path.is_file():
        raise ExportError(f"checkpoint not found: {path}")
    try:
        ck = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - any unpickling failure
        raise ExportError(f"cannot read checkpoint {path}: {str(e).splitlines()[0] if str(e) else type(e).__name__}") from e
    if not isinstance(ck, dict) or "tts" not in ck or "asr" not in ck:
        raise ExportError(f"{path} is not an artoo checkpoint (needs 'tts' and 'asr' state dicts)")
    return ck


def _config(cls, d: dict | None):
    names = {f.name for f in fields(cls)}
    return cls(**{k: v for k, v in (d or {}).items() if k in names})


def build_models(ck: dict) -> tuple[TTS, ASR]:
    """TTS and ASR in eval mode with the checkpoint's configs and weights."""
    tts = TTS(_config(TTSConfig, ck.get("tts_cfg")))
    asr = ASR(_config(ASRConfig, ck.get("asr_cfg")))
    try:
        tts.load_state_dict(ck["tts"])
        asr.load_state_dict(ck["asr"])
    except RuntimeError as e:
        raise ExportError(f"checkpoint weights do not fit the models: {str(e).splitlines()[0]}") from e
    return tts.eval(), asr.eval()


# What a fine-tune's resumable last.pt adds to its record (finetune_asr.RUN_STATE):
# optimiser, schedule and --ema's training weights (a whole second receiver).
FINETUNE_RUN_STATE = ("opt", "sched", "raw_asr")


def strip_checkpoint(ck: dict) -> dict:
    """Only what inference and provenance need (no optimiser / scheduler / RNG)."""
    out = {k: ck[k] for k in CHECKPOINT_KEEP if k in ck}
    if isinstance(out.get("finetune"), dict):
        out["finetune"] = {k: v for k, v in out["finetune"].items() if k not in FINETUNE_RUN_STATE}
    return out


def _atomic_write_bytes(path: Path, data: bytes) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def _same_content(a: Any, b: Any) -> bool:
    if isinstance(a, torch.Tensor) or isinstance(b, torch.Tensor):
        return isinstance(a, torch.Tensor) and isinstance(b, torch.Tensor) and a.dtype == b.dtype and a.shape == b.shape and torch.equal(a, b)
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_same_content(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(_same_content(x, y) for x, y in zip(a, b))
    return type(a) is type(b) and a == b


def place_checkpoint(src: Path, ck: dict, out: Path) -> Path:
    """out/artoo.pt: left alone if it is the source itself or already holds the
    same (stripped) content, else written as a stripped copy. (torch.save is
    not byte-reproducible, so rewriting would change the hash for nothing.)"""
    dst = out / CHECKPOINT_FILE
    stripped = strip_checkpoint(ck)
    if dst.exists():
        if os.path.samefile(src, dst):
            return dst
        try:
            if _same_content(torch.load(dst, map_location="cpu", weights_only=True), stripped):
                return dst
        except Exception:  # noqa: BLE001 - unreadable: overwrite it
            pass
    buf = io.BytesIO()
    torch.save(stripped, buf)
    _atomic_write_bytes(dst, buf.getvalue())
    return dst


# ----------------------------------------------------------------------------- ONNX export
class TTSGraph(nn.Module):
    """tokens (1, L), length_scale (1,) -> mel (1, T, n_mels), durations (1, L):
    TTS.forward with the model's own durations times the speaking-rate
    profile's length_scale (edge_runtime.profiles), which the graph also returns."""

    def __init__(self, tts: TTS):
        super().__init__()
        self.tts = tts

    def forward(self, tokens: torch.Tensor, length_scale: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        h, pad = self.tts.encode(tokens)
        durations = self.tts.predict_durations(self.tts.duration(h), pad, length_scale)
        return self.tts.decode(h, durations)[0], durations


@contextlib.contextmanager
def _quiet():
    """The dynamo exporter prints progress and warns about torchvision ops."""
    lg = logging.getLogger("torch.onnx")
    level = lg.level
    lg.setLevel(logging.ERROR)
    sink = io.StringIO()
    try:
        with warnings.catch_warnings(), contextlib.redirect_stdout(sink):
            warnings.simplefilter("ignore")
            yield
    finally:
        lg.setLevel(level)
        if sink.getvalue():
            log.debug("%s", sink.getvalue())


def _tidy(model: onnx.ModelProto, output_dims: dict[str, dict[int, str]]) -> onnx.ModelProto:
    """Drop the exporter's per-node stack traces (hundreds of kB) and give the
    data-dependent output axes readable names."""
    for node in model.graph.node:
        del node.metadata_props[:]
        node.doc_string = ""
    del model.metadata_props[:]
    model.doc_string = ""
    for out in model.graph.output:
        for axis, name in output_dims.get(out.name, {}).items():
            dim = out.type.tensor_type.shape.dim[axis]
            dim.Clear()
            dim.dim_param = name
    model.producer_name = "artoo-export"
    model.ir_version = min(model.ir_version, IR_VERSION)
    return model


def fuse_erf_gelu(model: onnx.ModelProto) -> tuple[onnx.ModelProto, int]:
    """Replace the exact-GELU subgraph the exporter writes at opset 18,
    ``x * (0.5 * (1 + erf(x / sqrt 2)))``, by onnxruntime's fused
    com.microsoft Gelu. onnxruntime's own GeluFusion does not match this
    operand order, so the ASR's subsampling ran five elementwise passes over
    its largest activations. Returns the model and the number fused."""
    from onnx import helper, numpy_helper

    g = model.graph
    nodes = list(g.node)
    consts = {i.name: numpy_helper.to_array(i) for i in g.initializer}
    consts.update({n.output[0]: numpy_helper.to_array(n.attribute[0].t) for n in nodes
                   if n.op_type == "Constant" and n.attribute and n.attribute[0].type == onnx.AttributeProto.TENSOR})
    producer = {o: n for n in nodes for o in n.output}
    users: dict[str, list[onnx.NodeProto]] = {}
    for n in nodes:
        for i in n.input:
            users.setdefault(i, []).append(n)

    def is_scalar(name: str, value: float) -> bool:
        v = consts.get(name)
        return v is not None and v.size == 1 and abs(float(v.reshape(-1)[0]) - value) < 1e-4

    def only_user(name: str, op: str) -> onnx.NodeProto | None:
        u = users.get(name, [])
        return u[0] if len(u) == 1 and u[0].op_type == op else None

    def other_input(node: onnx.NodeProto, name: str) -> str | None:
        rest = [i for i in node.input if i != name]
        return rest[0] if len(rest) == 1 else None

    drop: set[int] = set()
    fused: dict[int, onnx.NodeProto] = {}
    for erf in nodes:
        if erf.op_type != "Erf":
            continue
        scale = producer.get(erf.input[0])
        if scale is None or not ((scale.op_type == "Div" and is_scalar(scale.input[1], 2 ** 0.5))
                                 or (scale.op_type == "Mul" and is_scalar(scale.input[1], 2 ** -0.5))):
            continue
        x = scale.input[0]
        add = only_user(erf.output[0], "Add")
        if add is None or not is_scalar(other_input(add, erf.output[0]) or "", 1.0):
            continue
        m1 = only_user(add.output[0], "Mul")
        m2 = only_user(m1.output[0], "Mul") if m1 is not None else None
        if m2 is None:
            continue
        o1, o2 = other_input(m1, add.output[0]), other_input(m2, m1.output[0])
        if not ((is_scalar(o1 or "", 0.5) and o2 == x) or (o1 == x and is_scalar(o2 or "", 0.5))):
            continue
        if len(users.get(scale.output[0], [])) != 1:
            continue
        drop.update(id(n) for n in (scale, erf, add, m1))
        fused[id(m2)] = helper.make_node("Gelu", [x], [m2.output[0]], name=m2.name + "_gelu", domain="com.microsoft")
    if fused:
        kept = [fused.get(id(n), n) for n in nodes if id(n) not in drop]
        del g.node[:]
        g.node.extend(kept)
        if not any(o.domain == "com.microsoft" for o in model.opset_import):
            model.opset_import.append(helper.make_opsetid("com.microsoft", 1))
    return model, len(fused)


def _export(module: nn.Module, example: tuple, path: Path, input_names: list[str], output_names: list[str],
            dynamic_shapes: dict, output_dims: dict[str, dict[int, str]]) -> Path:
    with _quiet(), torch.no_grad():
        prog = torch.onnx.export(
            module, example, dynamo=True, opset_version=OPSET, input_names=input_names,
            output_names=output_names, dynamic_shapes=dynamic_shapes, external_data=False,
            optimize=True, verbose=False,
        )
    model = _tidy(prog.model_proto, output_dims)
    onnx.checker.check_model(model, full_check=True)
    model, _ = fuse_erf_gelu(model)
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    return path


def export_tts(tts: TTS, path: Path) -> Path:
    ex = (torch.tensor([random_tokens(12, np.random.default_rng(0))]), torch.tensor([1.0]))
    L = torch.export.Dim("L", min=1, max=4096)
    ins, outs = manifest_format.io_names("tts")
    return _export(TTSGraph(tts.eval()), ex, path, ins, outs, {"tokens": {1: L}, "length_scale": None},
                   {"mel": {1: "T"}})


def export_asr(asr: ASR, path: Path) -> Path:
    ex = (torch.rand(1, 100, asr.cfg.n_mels) * 4.0,)
    T = torch.export.Dim("T", min=1, max=100_000)
    return _export(asr.eval(), ex, path, ["mel"], ["logits"], {"mel": {1: T}}, {"logits": {1: "T_out"}})


# ----------------------------------------------------------------------------- inputs
def random_tokens(n: int, rng: np.random.Generator) -> list[int]:
    """n ids the device may feed (no blank / pad)."""
    return [int(x) for x in rng.integers(vocab.SOS, vocab.VOCAB_SIZE, size=n)]


def random_message(rng: np.random.Generator, max_payload: int = 40) -> list[int]:
    """A framed segment like the ones on air (Frame v2, random identity,
    sequence number and FEC level)."""
    from edge_runtime import framing

    n = int(rng.integers(1, max_payload + 1))
    payload = rng.choice(sorted(framing.PAYLOAD_IDS), size=n).tolist()
    segs = framing.encode_message(payload, int(rng.integers(0, 1 << 16)), sender=int(rng.integers(0, 64)),
                                  level=int(rng.choice(framing.LEVELS)))
    return segs[int(rng.integers(0, len(segs)))]


def random_messages(n: int, seed: int) -> list[list[int]]:
    rng = np.random.default_rng(seed)
    return [random_message(rng) for _ in range(n)]


def ps_mel(ids: Sequence[int]) -> np.ndarray:
    """What the receiver sees for a clean PS transmission: (T, n_mels) float32."""
    return logmel(normalize_rms(synthesize(list(ids))))


# ----------------------------------------------------------------------------- onnxruntime
def session(path: str | os.PathLike, threads: int = 1) -> ort.InferenceSession:
    from edge_runtime.inference import session_options

    return ort.InferenceSession(str(path), session_options(threads), providers=["CPUExecutionProvider"])


def tts_feed(ids: Sequence[int], length_scale: float = 1.0) -> dict[str, np.ndarray]:
    return {"tokens": np.asarray([ids], dtype=np.int64),
            "length_scale": np.asarray([length_scale], dtype=np.float32)}


def run_tts(sess: ort.InferenceSession, ids: Sequence[int], length_scale: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    mel, dur = sess.run(None, tts_feed(ids, length_scale))
    return mel[0], dur[0]


def run_asr(sess: ort.InferenceSession, mel: np.ndarray) -> np.ndarray:
    return sess.run(None, {"mel": np.ascontiguousarray(mel[None], dtype=np.float32)})[0][0]


def greedy(logits: np.ndarray) -> list[int]:
    return vocab.ctc_greedy(np.argmax(logits, axis=-1).tolist())


# ----------------------------------------------------------------------------- verification
# every profile's length_scale is checked (edge_runtime.profiles)
VERIFY_SCALES = tuple(sorted({p.length_scale for p in PROFILES.values()}))


def verify_fp32(tts: TTS, asr: ASR, tts_path: Path, asr_path: Path, n: int = 6, seed: int = 1234,
                tol: float = TOLERANCE) -> dict[str, Any]:
    """fp32 ONNX vs torch on n random inputs per graph (token lengths 3..48
    incl. both ends, frame counts 20..300 incl. both ends). Raises ExportError
    past `tol`. A duration that rounds differently (a value within float
    noise of .5) is reported and the mel is then compared with torch run on
    the graph's durations."""
    rng = np.random.default_rng(seed)
    lens = [3, 48, *rng.integers(3, 49, size=max(0, n - 2)).tolist()][:n]
    frames = [20, 300, *rng.integers(20, 301, size=max(0, n - 2)).tolist()][:n]
    s_tts, s_asr = session(tts_path), session(asr_path)
    tts_err, asr_err, ties = 0.0, 0.0, 0
    with torch.no_grad():
        for k, L in enumerate(lens):
            ids = random_tokens(L, rng)
            scale = VERIFY_SCALES[k % len(VERIFY_SCALES)]
            mel, dur = run_tts(s_tts, ids, scale)
            t = torch.tensor([ids])
            ref_mel, _, log_dur = tts(t, length_scale=scale)
            ref_dur = tts.predict_durations(log_dur, t == vocab.PAD, scale)[0].numpy()
            if not np.array_equal(dur, ref_dur):
                exact = torch.expm1(log_dur[0]).numpy()
                bad = dur != ref_dur
                if scale != 1.0 or np.any(np.abs(dur[bad] - ref_dur[bad]) > 1) or np.any(np.abs(np.abs(exact[bad] - np.floor(exact[bad])) - 0.5) > 1e-3):
                    raise ExportError(f"{tts_path.name}: durations differ from torch for L={L}: {dur.tolist()} vs {ref_dur.tolist()}")
                ties += 1
                ref_mel, _, _ = tts(t, durations=torch.from_numpy(dur)[None])
            ref = ref_mel[0].numpy()
            if mel.shape != ref.shape:
                raise ExportError(f"{tts_path.name}: mel shape {mel.shape} != torch {ref.shape} for L={L}")
            tts_err = max(tts_err, float(np.max(np.abs(mel - ref))))
        for T in frames:
            x = (rng.random((T, asr.cfg.n_mels)) * 6.0).astype(np.float32)
            out = run_asr(s_asr, x)
            ref = asr(torch.from_numpy(x)[None])[0].numpy()
            if out.shape != ref.shape:
                raise ExportError(f"{asr_path.name}: logits shape {out.shape} != torch {ref.shape} for T={T}")
            asr_err = max(asr_err, float(np.max(np.abs(out - ref))))
    res = {"tts_max_abs": tts_err, "asr_max_abs": asr_err, "token_lengths": lens, "frame_counts": frames, "duration_ties": ties}
    if tts_err > tol or asr_err > tol:
        raise ExportError(f"fp32 ONNX differs from torch: TTS max |d| {tts_err:.2e}, ASR {asr_err:.2e} (limit {tol:g})")
    return res


# ----------------------------------------------------------------------------- quantisation
class FeedReader(CalibrationDataReader):
    """onnxruntime CalibrationDataReader over a list of feeds."""

    def __init__(self, feeds: Iterable[dict[str, np.ndarray]]):
        self._feeds = list(feeds)
        self._it = iter(self._feeds)

    def get_next(self) -> dict[str, np.ndarray] | None:
        return next(self._it, None)

    def rewind(self) -> None:
        self._it = iter(self._feeds)


def calibration_feeds(n: int = 48, seed: int = 4242, tts_path: Path | None = None) -> dict[str, list[dict[str, np.ndarray]]]:
    """Calibration data from the synthesizer: framed random messages for the
    TTS; their PS mels (plus, with tts_path, the fp32 TTS's own mels, which is
    what the receiver hears after training) for the ASR."""
    msgs = random_messages(n, seed)
    tts_feeds = [tts_feed(m) for m in msgs]
    asr_feeds = [{"mel": ps_mel(m)[None]} for m in msgs]
    if tts_path is not None:
        s = session(tts_path)
        asr_feeds += [{"mel": run_tts(s, m)[0][None]} for m in msgs[: n // 2]]
    return {"tts": tts_feeds, "asr": asr_feeds}


@contextlib.contextmanager
def _quiet_root():
    """onnxruntime.quantization logs advice and per-tensor notes on the root logger."""
    root = logging.getLogger()
    level = root.level
    root.setLevel(logging.ERROR)
    try:
        yield
    finally:
        root.setLevel(level)


def quantize(method: str, src: Path, dst: Path, feeds: list[dict[str, np.ndarray]] | None = None) -> Path:
    """Write a quantised copy of src; `feeds` (calibration inputs) for static-qdq."""
    from onnxruntime.quantization import CalibrationMethod, QuantFormat, QuantType, quant_pre_process, quantize_dynamic, quantize_static

    src, dst = Path(src), Path(dst)
    with _quiet_root():
        if method == "fp32":
            dst.write_bytes(src.read_bytes())
        elif method.startswith("dyn-matmul"):
            wt = QuantType.QUInt8 if "-u8" in method else QuantType.QInt8
            quantize_dynamic(str(src), str(dst), op_types_to_quantize=["MatMul", "Gemm"], weight_type=wt,
                             per_channel=method.endswith("-pc"), extra_options={"MatMulConstBOnly": True})
            if method.endswith("-wconv"):
                onnx.save(weight_only_int8(onnx.load(str(dst))), str(dst))
        elif method in ("dyn-all-s8", "dyn-all-u8"):
            wt = QuantType.QInt8 if method == "dyn-all-s8" else QuantType.QUInt8
            quantize_dynamic(str(src), str(dst), weight_type=wt, extra_options={"MatMulConstBOnly": True})
        elif method == "static-qdq":
            if not feeds:
                raise ExportError("static-qdq needs calibration feeds")
            with tempfile.TemporaryDirectory(prefix="artoo-qdq-") as td:
                # Symbolic shape inference cannot follow the data-dependent T; ONNX's can.
                pre = Path(td) / "pre.onnx"
                quant_pre_process(str(src), str(pre), skip_symbolic_shape=True)
                quantize_static(str(pre), str(dst), FeedReader(feeds), quant_format=QuantFormat.QDQ,
                                op_types_to_quantize=["MatMul", "Gemm", "Conv"], per_channel=True,
                                activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8,
                                calibrate_method=CalibrationMethod.MinMax, extra_options={"MatMulConstBOnly": True})
        else:
            raise ExportError(f"unknown quantisation method {method!r}")
    model = onnx.load(str(dst))
    _tidy(model, {})
    onnx.checker.check_model(model)
    onnx.save(model, str(dst))
    return dst


def weight_only_int8(model: onnx.ModelProto, min_elements: int = 1024) -> onnx.ModelProto:
    """Store the float weights quantize_dynamic leaves alone (Conv kernels, the
    embedding table) as int8 with one symmetric scale per output channel / row,
    behind a DequantizeLinear. The ops themselves stay float (no ConvInteger):
    this only shrinks the file; onnxruntime dequantises the constant."""
    from onnx import helper, numpy_helper

    targets = {"Conv": 1, "Gather": 0}
    inits = {i.name: i for i in model.graph.initializer}
    consumers: dict[str, list[onnx.NodeProto]] = {}
    for node in model.graph.node:
        for name in node.input:
            consumers.setdefault(name, []).append(node)
    new_nodes = []
    for name, init in list(inits.items()):
        users = consumers.get(name, [])
        if not users or not all(n.op_type in targets and list(n.input).index(name) == targets[n.op_type] and list(n.input).count(name) == 1 for n in users):
            continue
        w = numpy_helper.to_array(init)
        if w.dtype != np.float32 or w.size < min_elements or w.ndim < 2:
            continue
        amax = np.max(np.abs(w.reshape(w.shape[0], -1)), axis=1)
        scale = np.where(amax > 0, amax / 127.0, 1.0).astype(np.float32)
        q = np.clip(np.round(w / scale.reshape((-1,) + (1,) * (w.ndim - 1))), -127, 127).astype(np.int8)
        model.graph.initializer.remove(init)
        model.graph.initializer.extend([
            numpy_helper.from_array(q, name + "_wq"),
            numpy_helper.from_array(scale, name + "_wscale"),
            numpy_helper.from_array(np.zeros_like(scale, dtype=np.int8), name + "_wzero"),
        ])
        new_nodes.append(helper.make_node("DequantizeLinear", [name + "_wq", name + "_wscale", name + "_wzero"], [name],
                                          name=name + "_DequantizeLinear", axis=0))
    # Constants first keeps the node list topologically sorted.
    nodes = new_nodes + list(model.graph.node)
    del model.graph.node[:]
    model.graph.node.extend(nodes)
    return model


# ----------------------------------------------------------------------------- manifest
def griffin_lim_settings() -> dict[str, Any]:
    return {"n_iter": AUDIO.gl_iters, "momentum": AUDIO.gl_momentum, "n_fft": AUDIO.n_fft, "hop": AUDIO.hop,
            "window": "hann (periodic)", "init_phase": "numpy default_rng(0) uniform", "algorithm": "fast Griffin-Lim (Perraudin 2013)"}


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, torch.Tensor):
        return _jsonable(x.tolist())
    if isinstance(x, (np.generic,)):
        return x.item()
    if isinstance(x, float) and not np.isfinite(x):
        return None
    if x is None or isinstance(x, (str, int, float, bool)):
        return x
    return str(x)


def graph_entry(variant: str, role: str, method: str) -> dict[str, Any]:
    io_ = TTS_IO if role == "tts" else ASR_IO
    return {"file": GRAPH_FILES[variant][role], "quantization": method, "quantization_desc": QUANT_METHODS[method], "opset": OPSET, **io_}


def set_metadata(path: Path, meta: dict[str, Any], role: str | None = None) -> None:
    """Replace the graph's metadata_props with `meta` (values JSON-encoded)."""
    model = onnx.load(str(path))
    if role:
        model.graph.name = f"artoo_{role}"
        model.doc_string = f"Artoo {role.upper()} ({GRAPH_FILES['fp32'][role]} family); see metadata_props / artoo.json"
    del model.metadata_props[:]
    for k, v in meta.items():
        p = model.metadata_props.add()
        p.key, p.value = k, json.dumps(v, sort_keys=True)
    onnx.save(model, str(path))


def _previous_variants(out: Path, ckpt_sha: str, keep_out: str) -> dict[str, dict]:
    """Graph variants of an earlier export into `out` that still belong to this
    checkpoint and whose files are intact; they stay in the new manifest."""
    try:
        old = json.loads((out / MANIFEST).read_text())
    except (OSError, ValueError):
        return {}
    if not isinstance(old, dict) or old.get("format_version") != FORMAT_VERSION or old.get("checkpoint", {}).get("sha256") != ckpt_sha:
        return {}
    kept = {}
    for variant, graphs in (old.get("graphs") or {}).items():
        if variant == keep_out or not isinstance(graphs, dict):
            continue
        try:
            if all(sha256_file(out / g["file"]) == g["sha256"] for g in graphs.values()):
                kept[variant] = graphs
        except (OSError, KeyError, TypeError):
            continue
    return kept


def build_manifest_base(ck: dict, ckpt_path: Path, ckpt_sha: str, source: Path, created: str,
                        asr_stretch: int = 1) -> dict[str, Any]:
    tts_cfg = asdict(_config(TTSConfig, ck.get("tts_cfg")))
    asr_cfg = asdict(_config(ASRConfig, ck.get("asr_cfg")))
    return {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "created": created,
        "vocabulary": list(vocab.TOKENS),
        "audio": AUDIO.to_dict(),
        "frame": FRAME.to_dict(),
        "griffin_lim": griffin_lim_settings(),
        "models": {"tts": tts_cfg, "asr": asr_cfg},
        "profiles": decodable_profiles(ck),
        # the receiver's stretched reads (edge_runtime.manifest.asr_stretch):
        # the export's choice, since the graph is the same either way
        "asr_stretch": int(asr_stretch),
        "graphs": {},
        "checkpoint": {
            "file": ckpt_path.name,
            "sha256": ckpt_sha,
            "step": _jsonable(ck.get("step")),
            "val": _jsonable(ck.get("val") or {}),
            "source": source.name,
            "trained_audio": _jsonable(ck.get("audio_cfg")),
            "trained_frame": _jsonable(ck.get("frame_cfg")),
            # receiver fine-tune (exporter/finetune_asr.py): its step, validation and base step
            "finetune": _jsonable({k: v for k, v in (ck.get("finetune") or {}).items()
                                   if k in ("step", "val", "base_step", "best", "previous")}) or None,
        },
        "exporter": {"exporter": EXPORTER, "opset": OPSET, "ir_version": IR_VERSION, "torch": torch.__version__, "onnx": onnx.__version__,
                     "onnxruntime": ort.__version__},
    }


def decodable_profiles(ck: dict) -> list[str]:
    """The speaking-rate profiles this receiver was trained to read plainly:
    those whose chip is among the frames per token of its fine-tune
    (``--fpt``; a receiver fine-tuned without it knows the shipped chip
    only). Chips the fine-tune read stretched (``--read-stretch`` k:
    exporter.finetune_asr.read_as_receiver) reached the ASR k times longer,
    so they count as that chip; the manifest's ``asr_stretch`` says that the
    receiver may read them so."""
    args = (ck.get("finetune") or {}).get("args") or {}
    try:
        fpts = {int(v) for v in str(args.get("fpt", AUDIO.frames_per_token)).split(",") if v.strip()}
        k = int(args.get("read_stretch") or 1)
    except ValueError:
        fpts, k = {AUDIO.frames_per_token}, 1
    read = {f * k if f * k <= AUDIO.frames_per_token else f for f in fpts}
    return [name for name, p in PROFILES.items() if p.frames_per_token in read]


# ----------------------------------------------------------------------------- main
def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="artoo-export", description="Export the Artoo TTS and ASR to ONNX (+ int8) with a manifest.")
    p.add_argument("--checkpoint", type=Path, default=Path("models/artoo.pt"), help="training checkpoint (default models/artoo.pt)")
    p.add_argument("--quantize", choices=sorted(VARIANTS), default="int8",
                   help=f"int8 (default): tts.int8.onnx + asr.int8.onnx ({DEFAULT_INT8}); none: fp32 tts.onnx + asr.onnx")
    p.add_argument("--out", type=Path, default=Path("models"), help="output directory (default models/)")
    p.add_argument("--asr-stretch", type=int, choices=(1, 2), default=1, metavar="K",
                   help="let the receiver also read a window from its log-mel with every frame repeated K "
                        "times, so that it decodes chips K times shorter than it was trained on (2: the "
                        "fast profile on a receiver trained on normal chips; docs/profiles.md). Default 1")
    return p


def export(checkpoint: Path, out: Path, quantize_mode: str = "int8", method: str | None = None,
           say: Callable[[str], None] = print, asr_stretch: int = 1) -> dict[str, Any]:
    """The whole export; returns the manifest. Raises ExportError.
    ``asr_stretch``: the manifest's ``asr_stretch`` (1: plain reads only)."""
    try:   # the runtime's own check of the value it will read
        manifest_format.asr_stretch({"asr_stretch": asr_stretch}, "artoo-export")
    except manifest_format.ModelError as e:
        raise ExportError(str(e)) from None
    variant = VARIANTS[quantize_mode]
    method = method or (DEFAULT_INT8 if variant == "int8" else "fp32")
    ck = load_checkpoint(checkpoint)
    tts, asr = build_models(ck)
    out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="artoo-export-") as td:
        tmp = Path(td)
        t0 = time.time()
        fp32 = {"tts": export_tts(tts, tmp / "tts.fp32.onnx"), "asr": export_asr(asr, tmp / "asr.fp32.onnx")}
        say(f"exported fp32 graphs ({time.time() - t0:.1f} s, {EXPORTER}, opset {OPSET})")
        ver = verify_fp32(tts, asr, fp32["tts"], fp32["asr"])
        say(f"fp32 ONNX vs torch: TTS max |d| {ver['tts_max_abs']:.2e}, ASR max |d| {ver['asr_max_abs']:.2e} "
            f"(L {ver['token_lengths']}, T {ver['frame_counts']})")
        staged: dict[str, Path] = {}
        calib = calibration_feeds(tts_path=fp32["tts"]) if method == "static-qdq" else {}
        for role, src in fp32.items():
            dst = tmp / GRAPH_FILES[variant][role]
            if method == "fp32":
                staged[role] = src
                continue
            staged[role] = quantize(method, src, dst, calib.get(role))
        if variant != "fp32":
            _smoke(staged["tts"], staged["asr"])

        ckpt_dst = place_checkpoint(checkpoint, ck, out)
        ckpt_sha = sha256_file(ckpt_dst)
        created = _dt.datetime.now(_dt.timezone.utc).replace(microsecond=0).isoformat()
        manifest = build_manifest_base(ck, ckpt_dst, ckpt_sha, checkpoint, created, asr_stretch)
        (out / TOKENS_FILE).write_text(vocab.tokens_txt())
        manifest["tokens"] = {"file": TOKENS_FILE, "sha256": sha256_file(out / TOKENS_FILE)}
        manifest["verification"] = {"fp32_vs_torch": ver, "tolerance": TOLERANCE}
        entries = {role: graph_entry(variant, role, method) for role in ("tts", "asr")}
        asr_model = manifest["models"]["asr"]
        entries["asr"]["out_frames"] = manifest_format.asr_out_frames(asr_model["time_stride"],
                                                                      asr_model.get("ctc_upsample", 1))
        meta = {**manifest, "graphs": {variant: entries}}
        graphs: dict[str, dict[str, dict]] = _previous_variants(out, ckpt_sha, variant)
        graphs[variant] = {}
        for role in ("tts", "asr"):
            set_metadata(staged[role], meta, role)
            final = out / entries[role]["file"]
            _atomic_write_bytes(final, staged[role].read_bytes())
            graphs[variant][role] = {**entries[role], "sha256": sha256_file(final), "size_bytes": final.stat().st_size}
    manifest["graphs"] = dict(sorted(graphs.items()))
    _atomic_write_bytes(out / MANIFEST, (json.dumps(manifest, indent=2) + "\n").encode())
    for role, g in graphs[variant].items():
        say(f"wrote {out / g['file']} ({g['size_bytes'] / 1e6:.2f} MB, {g['quantization']}, sha256 {g['sha256'][:12]})")
    say(f"wrote {out / MANIFEST}, {out / TOKENS_FILE}, checkpoint {ckpt_dst} (step {manifest['checkpoint']['step']})")
    return manifest


def _smoke(tts_path: Path, asr_path: Path) -> None:
    """The quantised graphs load and produce the right shapes at two lengths."""
    s_tts, s_asr = session(tts_path), session(asr_path)
    rng = np.random.default_rng(5)
    for L in (5, 40):
        ids = random_tokens(L, rng)
        mel, dur = run_tts(s_tts, ids)
        if dur.shape != (L,) or mel.shape != (int(dur.sum()), AUDIO.n_mels) or not np.all(np.isfinite(mel)):
            raise ExportError(f"{tts_path.name}: bad output shapes {mel.shape} / {dur.shape} for L={L}")
        logits = run_asr(s_asr, ps_mel(ids))
        if logits.shape[1] != vocab.VOCAB_SIZE or not np.all(np.isfinite(logits)):
            raise ExportError(f"{asr_path.name}: bad logits {logits.shape}")


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(name)s %(levelname)s %(message)s")
    try:
        export(args.checkpoint, args.out, args.quantize, say=lambda s: print(f"artoo-export: {s}"),
               asr_stretch=args.asr_stretch)
    except ExportError as e:
        print(f"artoo-export: {e}", file=sys.stderr)
        return 1
    except OSError as e:
        print(f"artoo-export: {e.filename or ''}: {e.strerror or e}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
