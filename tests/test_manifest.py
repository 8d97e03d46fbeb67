"""models/artoo.json as the runtime reads it (edge_runtime/manifest.py): the
settings the graphs depend on must match the runtime's, the config travels
with the bundle, and a receiver loads only the ASR graph."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from edge_runtime import manifest
from edge_runtime.config import AUDIO, FRAME
from edge_runtime.inference import ModelBundle, ModelError, resolve_models_dir

MODELS = resolve_models_dir()
pytestmark = pytest.mark.skipif(not (MODELS / "artoo.json").is_file(), reason="no shipped models")


@pytest.fixture
def models_copy(tmp_path) -> Path:
    dst = tmp_path / "models"
    dst.mkdir()
    m = json.loads((MODELS / "artoo.json").read_text())
    (dst / "artoo.json").write_text(json.dumps(m))
    for v in m["graphs"].values():
        for g in v.values():
            shutil.copy(MODELS / g["file"], dst / g["file"])
    return dst


def _edit(models: Path, section: str, key: str, value) -> None:
    m = json.loads((models / "artoo.json").read_text())
    m[section][key] = value
    (models / "artoo.json").write_text(json.dumps(m))


@pytest.mark.parametrize("section, key, value", [
    ("audio", "n_mels", 80), ("audio", "target_rms", 0.05), ("audio", "hop", 256),
    ("frame", "max_segment_tokens", 64), ("frame", "preamble_f1", 4000.0),
    ("frame", "guard_s", 0.05), ("frame", "max_tts_frames", 400), ("audio", "chip_samples", 480),
])
def test_a_graph_bound_setting_that_differs_is_refused(models_copy, section, key, value):
    _edit(models_copy, section, key, value)
    with pytest.raises(ModelError) as e:
        ModelBundle.load(models_copy)
    msg = str(e.value)
    assert f"{section}.{key} {value!r} !=" in msg and "\n" not in msg


@pytest.mark.parametrize("section, key, value", [
    ("audio", "gl_iters", 32), ("frame", "lead_s", 0.3), ("frame", "max_drift", 0.03),
])
def test_runtime_choices_may_differ(models_copy, section, key, value):
    _edit(models_copy, section, key, value)
    b = ModelBundle.load(models_copy, roles=("asr",))
    assert getattr(b.audio if section == "audio" else b.frame, key) == value


def test_the_transmitter_runs_on_the_manifest(models_copy):
    """Lead and tail silence, Griffin-Lim iterations and momentum come from
    artoo.json, not from edge_runtime.config."""
    from edge_runtime.griffinlim import vocode
    from edge_runtime.transmitter import Transmitter

    base = Transmitter(models_dir=str(models_copy))
    seg = base.segments([20, 21, 22], seq=3)[0]
    _edit(models_copy, "frame", "lead_s", FRAME.lead_s + 0.25)
    _edit(models_copy, "frame", "tail_s", FRAME.tail_s + 0.5)
    _edit(models_copy, "audio", "gl_iters", 3)
    _edit(models_copy, "audio", "gl_momentum", 0.5)
    tx = Transmitter(models_dir=str(models_copy))
    assert (tx.gl_iters, tx.frame.lead_s) == (3, FRAME.lead_s + 0.25)
    a, b = base.segment_audio(seg), tx.segment_audio(seg)
    assert len(b) - len(a) == round(0.75 * AUDIO.sample_rate)
    lead = int(round((FRAME.lead_s + 0.25) * AUDIO.sample_rate))
    assert not np.any(b[:lead]) and np.any(b[lead:lead + 160])
    mel = tx.bundle.tts_mel(seg)
    want = vocode(mel, n_iter=3, cfg=tx.audio)
    assert np.allclose(tx.token_audio(seg), want / np.abs(want).max() * 0.9, atol=1e-6)
    assert not np.allclose(want, vocode(mel, n_iter=3), atol=1e-4)   # the momentum is read
    assert Transmitter(models_dir=str(models_copy), gl_iters=5).gl_iters == 5   # an explicit choice wins


def test_the_receiver_runs_on_the_manifest(models_copy):
    from edge_runtime.receiver import Receiver, max_window_samples

    _edit(models_copy, "frame", "max_drift", 0.04)
    _edit(models_copy, "frame", "tail_s", 0.3)
    rx = Receiver(models_dir=str(models_copy))
    assert rx.frame.max_drift == 0.04 and rx._scanner.frame.max_drift == 0.04
    assert rx.window == max_window_samples(rx.frame) > max_window_samples()
    assert rx.segment_gap_s == pytest.approx(0.3 + 0.5 + FRAME.lead_s + FRAME.preamble_s)


def test_the_config_travels_with_the_bundle():
    b = ModelBundle.load()
    assert b.roles == ("tts", "asr")
    for k in manifest.GRAPH_KEYS["audio"]:
        assert getattr(b.audio, k) == getattr(AUDIO, k)
    for k in manifest.GRAPH_KEYS["frame"]:
        assert getattr(b.frame, k) == getattr(FRAME, k)


def test_a_receiver_loads_only_the_asr():
    from edge_runtime.receiver import Receiver
    from edge_runtime.transmitter import Transmitter

    assert Receiver().bundle.roles == ("asr",)
    assert Transmitter().bundle.roles == ("tts",)
    asr_only = ModelBundle.load(roles=("asr",))
    with pytest.raises(ModelError, match="without the TTS graph"):
        asr_only.tts([2, 3])
    with pytest.raises(ValueError):
        ModelBundle.load(roles=("vocoder",))


def test_io_contract_is_one_definition():
    from exporter import export   # the exporter writes with the runtime's contract

    assert export.TTS_IO is manifest.GRAPH_IO["tts"] and export.ASR_IO is manifest.GRAPH_IO["asr"]
    assert export.FORMAT == manifest.FORMAT and export.MANIFEST == manifest.MANIFEST
    m = json.loads((MODELS / "artoo.json").read_text())
    for variant in m["graphs"].values():
        for role, g in variant.items():
            assert g["inputs"] == manifest.GRAPH_IO[role]["inputs"]
            assert g["outputs"] == manifest.GRAPH_IO[role]["outputs"]
