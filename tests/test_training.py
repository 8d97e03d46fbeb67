"""Torch side: twins of the numpy core, the length regulator, a training smoke run."""
import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from edge_runtime import griffinlim, mel, synth, vocab  # noqa: E402
from exporter.features import TorchFrontEnd  # noqa: E402
from exporter.models import ASR, TTS, count_params, length_regulate  # noqa: E402


def test_mel_parity_numpy_torch():
    fe = TorchFrontEnd()
    rng = np.random.default_rng(0)
    for n in (800, 16000, 47999):
        wav = (0.3 * rng.standard_normal(n)).astype(np.float32)
        a = mel.logmel(wav)
        b = fe.logmel(torch.from_numpy(wav)[None])[0].numpy()
        assert a.shape == b.shape
        assert np.max(np.abs(a - b)) <= 1e-4


def test_griffin_lim_twin_agrees():
    m = mel.logmel(synth.synthesize(vocab.encode("<ACK> 7")))
    a = griffinlim.vocode(m)
    b = TorchFrontEnd().griffin_lim(torch.from_numpy(m)[None])[0].numpy()
    assert a.shape == b.shape
    # Same algorithm, float32 rounding compounds over 32 iterations: compare mels.
    assert np.max(np.abs(mel.logmel(a) - mel.logmel(b))) < 0.05


def test_length_regulator_output_length_is_sum_of_durations():
    h = torch.randn(3, 5, 8)
    d = torch.tensor([[1, 2, 3, 0, 0], [6, 6, 6, 6, 6], [2, 0, 0, 0, 0]])
    frames, pad = length_regulate(h, d)
    assert frames.shape[1] == int(d.sum(1).max())
    assert ((~pad).sum(1) == d.sum(1)).all()
    # Frame 1 and 2 of item 0 are token 1's state.
    assert torch.allclose(frames[0, 1], h[0, 1]) and torch.allclose(frames[0, 2], h[0, 1])
    assert torch.allclose(frames[2, 1], h[2, 0])


def test_model_sizes_match_paper():
    assert abs(count_params(TTS()) - 1.18e6) < 0.03e6
    assert abs(count_params(ASR()) - 0.94e6) < 0.03e6


def test_tts_predicted_durations_drive_length():
    tts = TTS().eval()
    tok = torch.tensor([vocab.encode("<STOP> go")])
    mel_out, pad, log_dur = tts(tok)
    d = tts.predict_durations(log_dur, tok == vocab.PAD)
    assert mel_out.shape[1] == int(d.sum())


def test_training_smoke(tmp_path):
    from exporter.train import main

    rc = main(["--steps", "3", "--batch-size", "4", "--out", str(tmp_path), "--val-every", "3", "--val-size", "2",
               "--quiet", "--workers", "0", "--phase0", "0.34", "--phase1", "0.67", "--warmup", "2", "--calibrate-steps", "2"])
    assert rc == 0
    rows = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [1, 2, 3]
    assert [r["phase"] for r in rows] == [0, 1, 2]  # all three phases ran
    assert "ctc_tts_wav" in rows[-1] and "rt" in rows[-1] and "val" in rows[-1]
    assert all(np.isfinite(v) for r in rows for k, v in r.items() if isinstance(v, float))
    st = torch.load(tmp_path / "last.pt", weights_only=False)
    assert st["step"] == 3 and (tmp_path / "best.pt").exists()
    # Resume continues from the checkpoint.
    assert main(["--steps", "4", "--batch-size", "4", "--out", str(tmp_path), "--resume", "--val-every", "100",
                 "--quiet", "--workers", "0", "--warmup", "2", "--calibrate-steps", "0"]) == 0
    assert torch.load(tmp_path / "last.pt", weights_only=False)["step"] == 4
