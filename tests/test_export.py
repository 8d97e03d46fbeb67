"""artoo-export + edge_runtime.inference: ONNX graphs, int8, manifest, loader.

Exports a randomly initialised full-size TTS/ASR (seeded) with both
--quantize modes into one temporary models directory (about a minute of CPU),
then checks the graphs against torch and the loader against the manifest.
Skipped when torch / onnx are not installed (the device runtime needs neither).
"""
from __future__ import annotations

import hashlib
import json
import shutil
import subprocess
import sys
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
onnx = pytest.importorskip("onnx")
pytest.importorskip("onnxscript")
pytest.importorskip("onnxruntime.quantization")

from edge_runtime import vocab  # noqa: E402
from edge_runtime.config import AUDIO, FRAME  # noqa: E402
from edge_runtime.inference import ModelBundle, ModelError, resolve_models_dir  # noqa: E402
from exporter import export as ex  # noqa: E402
from exporter.models import ASR, TTS  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
INT8_BUDGET = 2_500_000  # bytes, both int8 graphs together
TOP_KEYS = {"format", "format_version", "created", "vocabulary", "audio", "frame", "griffin_lim", "models",
            "profiles", "asr_stretch", "graphs", "checkpoint", "exporter", "tokens", "verification"}


def sha(p: Path) -> str:
    return hashlib.sha256(p.read_bytes()).hexdigest()


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> Path:
    torch.manual_seed(0)
    tts, asr = TTS(), ASR()
    path = tmp_path_factory.mktemp("ckpt") / "random.pt"
    torch.save({"step": 7, "val": {"tts_wav_clean": 0.5}, "tts": tts.state_dict(), "asr": asr.state_dict(),
                "tts_cfg": asdict(tts.cfg), "asr_cfg": asdict(asr.cfg), "audio_cfg": AUDIO.to_dict(),
                "frame_cfg": FRAME.to_dict(), "args": {"steps": "7"}, "best": 1.0,
                "opt_tts": {"state": {0: torch.zeros(1000)}}, "torch_rng": torch.get_rng_state()}, path)
    return path


@pytest.fixture(scope="module")
def models(checkpoint):
    tts, asr = ex.build_models(ex.load_checkpoint(checkpoint))
    return tts, asr


@pytest.fixture(scope="module")
def out(checkpoint, tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("export") / "models"
    assert ex.main(["--checkpoint", str(checkpoint), "--quantize", "none", "--out", str(d)]) == 0
    assert ex.main(["--checkpoint", str(checkpoint), "--quantize", "int8", "--out", str(d)]) == 0
    return d


@pytest.fixture()
def manifest(out) -> dict:
    return json.loads((out / "artoo.json").read_text())


def ids_of(n: int, seed: int) -> list[int]:
    return ex.random_tokens(n, np.random.default_rng(seed))


# ----------------------------------------------------------------------------- graphs
def test_files_and_onnx_checker(out):
    for name in ("tts.onnx", "asr.onnx", "tts.int8.onnx", "asr.int8.onnx"):
        onnx.checker.check_model(str(out / name), full_check=True)
        assert onnx.load(str(out / name)).ir_version <= 9  # readable by onnxruntime 1.16
    assert (out / "tokens.txt").read_text() == vocab.tokens_txt()


def test_graph_signatures(out):
    def sig(values):
        return {v.name: (v.type.tensor_type.elem_type, [d.dim_param or d.dim_value for d in v.type.tensor_type.shape.dim]) for v in values}

    for suffix in ("", ".int8"):
        tts = onnx.load(str(out / f"tts{suffix}.onnx")).graph
        asr = onnx.load(str(out / f"asr{suffix}.onnx")).graph
        i64, f32 = onnx.TensorProto.INT64, onnx.TensorProto.FLOAT
        assert sig(tts.input) == {"tokens": (i64, [1, "L"]), "length_scale": (f32, [1])}
        assert sig(tts.output) == {"mel": (f32, [1, "T", 40]), "durations": (i64, [1, "L"])}
        assert sig(asr.input) == {"mel": (f32, [1, "T", 40])}
        assert sig(asr.output) == {"logits": (f32, [1, "T_out", 128])}


def test_fp32_matches_torch_at_two_lengths(out, models):
    tts, asr = models
    s_tts, s_asr = ex.session(out / "tts.onnx"), ex.session(out / "asr.onnx")
    with torch.no_grad():
        for L, seed in ((4, 1), (41, 2)):
            ids = ids_of(L, seed)
            mel, dur = ex.run_tts(s_tts, ids)
            ref, _, log_dur = tts(torch.tensor([ids]))
            assert dur.shape == (L,) and mel.shape == (int(dur.sum()), 40)
            np.testing.assert_array_equal(dur, tts.predict_durations(log_dur, torch.zeros(1, L, dtype=torch.bool))[0].numpy())
            assert np.max(np.abs(mel - ref[0].numpy())) <= 1e-4
        rng = np.random.default_rng(3)
        for T in (23, 277):
            x = (rng.random((T, 40)) * 6).astype(np.float32)
            logits = ex.run_asr(s_asr, x)
            ref = asr(torch.from_numpy(x)[None])[0].numpy()
            assert logits.shape == ((T - 1) // 4 + 1, 128)
            assert np.max(np.abs(logits - ref)) <= 1e-4


def test_bundle_fp32_matches_torch(out, models):
    tts, asr = models
    b = ModelBundle.load(out, quantized=False)
    assert b.variant == "fp32" and not b.quantized
    ids = ids_of(17, 4)
    with torch.no_grad():
        ref_mel = tts(torch.tensor([ids]))[0][0].numpy()
        mel = b.tts_mel(ids)
        assert mel.dtype == np.float32 and mel.shape == ref_mel.shape
        assert np.max(np.abs(mel - ref_mel)) <= 1e-4
        ref_lp = torch.log_softmax(asr(torch.from_numpy(mel)[None]), -1)[0].numpy()
    lp = b.asr_logits(mel)
    assert lp.dtype == np.float32 and lp.shape == ref_lp.shape
    assert np.max(np.abs(lp - ref_lp)) <= 1e-4


def test_int8_bundle_two_lengths(out):
    b = ModelBundle.load(out)  # quantized=True by default
    assert b.variant == "int8" and b.quantized
    for L, seed in ((3, 5), (48, 6)):
        ids = ids_of(L, seed)
        mel, dur = b.tts(ids)
        assert dur.shape == (L,) and mel.shape == (int(dur.sum()), 40) and mel.dtype == np.float32
        assert np.all(np.isfinite(mel))
    for T in (20, 300):
        lp = b.asr_logits(ex.ps_mel(ids_of(1 + T // 6, T))[:T])
        assert lp.shape == ((T - 1) // 4 + 1, 128) and lp.dtype == np.float32
        np.testing.assert_allclose(np.exp(lp).sum(-1), 1.0, atol=1e-4)
    assert isinstance(b.asr_greedy(ex.ps_mel(ids_of(10, 9))), list)


def test_int8_size_budget(manifest, out):
    g = manifest["graphs"]["int8"]
    total = sum((out / e["file"]).stat().st_size for e in g.values())
    assert total <= INT8_BUDGET, f"int8 graphs are {total} bytes"
    assert all(e["quantization"] == ex.DEFAULT_INT8 for e in g.values())
    ops = {n.op_type for n in onnx.load(str(out / "asr.int8.onnx")).graph.node}
    assert "MatMulInteger" in ops and "ConvInteger" not in ops


# ----------------------------------------------------------------------------- manifest
def test_manifest(manifest, out, checkpoint):
    assert set(manifest) == TOP_KEYS
    assert manifest["format"] == "artoo-models" and manifest["format_version"] == 2
    assert manifest["vocabulary"] == vocab.TOKENS and len(manifest["vocabulary"]) == 128
    assert manifest["audio"] == AUDIO.to_dict() and manifest["frame"] == FRAME.to_dict()
    assert manifest["griffin_lim"]["n_iter"] == AUDIO.gl_iters
    assert manifest["models"]["tts"]["d"] == 128 and manifest["models"]["asr"]["blocks"] == 4
    assert set(manifest["graphs"]) == {"fp32", "int8"}  # the second export kept the first one's graphs
    for variant, graphs in manifest["graphs"].items():
        for role, e in graphs.items():
            f = out / e["file"]
            assert e["file"] == ex.GRAPH_FILES[variant][role]
            assert e["sha256"] == sha(f) and e["size_bytes"] == f.stat().st_size
            assert e["quantization"] == ("fp32" if variant == "fp32" else ex.DEFAULT_INT8)
    ck = manifest["checkpoint"]
    assert ck["file"] == "artoo.pt" and ck["sha256"] == sha(out / "artoo.pt")
    assert ck["step"] == 7 and ck["val"] == {"tts_wav_clean": 0.5} and ck["source"] == checkpoint.name
    assert manifest["tokens"] == {"file": "tokens.txt", "sha256": sha(out / "tokens.txt")}
    assert manifest["verification"]["fp32_vs_torch"]["tts_max_abs"] <= 1e-4


def test_graph_metadata(manifest, out):
    for variant, graphs in manifest["graphs"].items():
        for e in graphs.values():
            meta = {p.key: json.loads(p.value) for p in onnx.load(str(out / e["file"])).metadata_props}
            assert set(meta) == TOP_KEYS
            assert meta["vocabulary"] == manifest["vocabulary"]
            assert meta["checkpoint"]["sha256"] == manifest["checkpoint"]["sha256"]
            assert meta["audio"] == manifest["audio"]
            entry = meta["graphs"][variant]
            assert {r: g["file"] for r, g in entry.items()} == {r: g["file"] for r, g in graphs.items()}


def test_checkpoint_copy_is_stripped(out):
    ck = torch.load(out / "artoo.pt", weights_only=True)
    assert set(ck) <= set(ex.CHECKPOINT_KEEP) and {"tts", "asr", "step", "val"} <= set(ck)
    assert "opt_tts" not in ck and "torch_rng" not in ck


# ----------------------------------------------------------------------------- loader
@pytest.fixture()
def copy_dir(out, tmp_path) -> Path:
    d = tmp_path / "models"
    shutil.copytree(out, d)
    return d


def test_tampered_graph_is_refused(copy_dir, manifest):
    f = copy_dir / "tts.int8.onnx"
    data = bytearray(f.read_bytes())
    data[len(data) // 2] ^= 0x01
    f.write_bytes(bytes(data))
    with pytest.raises(ModelError) as e:
        ModelBundle.load(copy_dir)
    msg = str(e.value)
    assert "\n" not in msg and "tts.int8.onnx" in msg
    assert manifest["graphs"]["int8"]["tts"]["sha256"] in msg and hashlib.sha256(bytes(data)).hexdigest() in msg
    ModelBundle.load(copy_dir, quantized=False)  # the fp32 graphs are intact


def test_missing_things(copy_dir, tmp_path):
    with pytest.raises(ModelError, match="not found"):
        ModelBundle.load(tmp_path / "nowhere")
    (copy_dir / "asr.int8.onnx").unlink()
    with pytest.raises(ModelError, match=r"graph not found: .*asr\.int8\.onnx"):
        ModelBundle.load(copy_dir)
    (copy_dir / "artoo.json").unlink()
    with pytest.raises(ModelError, match=r"manifest not found: .*artoo\.json"):
        ModelBundle.load(copy_dir)


def test_fp32_only_export_is_loaded_for_quantized(copy_dir):
    m = json.loads((copy_dir / "artoo.json").read_text())
    del m["graphs"]["int8"]
    (copy_dir / "artoo.json").write_text(json.dumps(m))
    assert ModelBundle.load(copy_dir).variant == "fp32"
    del m["graphs"]["fp32"]
    m["graphs"]["int8"] = {}
    (copy_dir / "artoo.json").write_text(json.dumps(m))
    with pytest.raises(ModelError, match="--quantize none"):
        ModelBundle.load(copy_dir, quantized=False)


def test_bad_inputs(out):
    b = ModelBundle.load(out)
    with pytest.raises(ValueError):
        b.tts_mel([])
    with pytest.raises(ValueError):
        b.tts_mel([3, 128])
    with pytest.raises(ValueError):
        b.asr_logits(np.zeros((10, 39), np.float32))


def test_resolve_models_dir(monkeypatch, tmp_path):
    monkeypatch.setenv("ARTOO_MODELS", str(tmp_path / "env"))
    assert resolve_models_dir(tmp_path / "x") == tmp_path / "x"
    assert resolve_models_dir() == tmp_path / "env"
    monkeypatch.delenv("ARTOO_MODELS")
    shared = Path(sys.prefix) / "share" / "artoo" / "models"
    assert resolve_models_dir() == (shared if shared.is_dir() else REPO / "models")


def test_runtime_imports_no_torch():
    code = ("import sys, edge_runtime.inference; "
            "bad = sorted(m for m in ('torch', 'onnx', 'scipy', 'exporter') if m in sys.modules); "
            "assert not bad, bad")
    subprocess.run([sys.executable, "-c", code], check=True, cwd=REPO)


def test_cli_bad_checkpoint(tmp_path, capsys):
    assert ex.main(["--checkpoint", str(tmp_path / "missing.pt"), "--out", str(tmp_path / "o")]) == 1
    err = capsys.readouterr().err
    assert "checkpoint not found" in err and err.count("\n") == 1


def test_bundle_properties(out):
    b = ModelBundle.load(out, threads=2)
    assert b.threads == 2 and b.models_dir == out
    assert b.tts_path == out / "tts.int8.onnx" and b.asr_path == out / "asr.int8.onnx"
    assert b.quantization == ex.DEFAULT_INT8
    m = b.manifest
    m["graphs"].clear()  # a copy: the bundle's own manifest is untouched
    assert b.manifest["graphs"]
    with pytest.raises(ValueError):
        ModelBundle.load(out, threads=0)
