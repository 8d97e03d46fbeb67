"""exporter.graft: one checkpoint's TTS with another's receiver, loadable by
the evaluation and the fine-tune like any checkpoint."""
from __future__ import annotations

import pytest

torch = pytest.importorskip("torch")

from exporter import graft as graft_mod  # noqa: E402
from exporter.bundles import TorchBundle  # noqa: E402
from exporter.models import ASR, TTS, ASRConfig  # noqa: E402


def _ckpt(seed: int, stride: int) -> dict:
    torch.manual_seed(seed)
    cfg = ASRConfig(time_stride=stride)
    return {"tts": TTS().state_dict(), "asr": ASR(cfg).state_dict(), "asr_cfg": cfg.__dict__.copy(),
            "step": seed, "duration_calibration": {"seed": seed},
            "finetune": {"step": 7 + seed, "args": {"fpt": f"{seed},6"}, "opt": {"state": "x"},
                         "raw_asr": {"w": 0}}, "opt_tts": {"state": "y"}, "best": 0.5}


def test_graft_takes_each_half_from_its_own_checkpoint(tmp_path):
    a, b = _ckpt(1, 4), _ckpt(2, 2)
    tts_path, asr_path, out = tmp_path / "a.pt", tmp_path / "b.pt", tmp_path / "out" / "g.pt"
    torch.save(a, tts_path)
    torch.save(b, asr_path)
    assert graft_mod.main(["--tts", str(tts_path), "--asr", str(asr_path), "--out", str(out)]) == 0
    g = torch.load(out, weights_only=False)
    assert all(torch.equal(g["tts"][k], a["tts"][k]) for k in a["tts"])
    assert all(torch.equal(g["asr"][k], b["asr"][k]) for k in b["asr"])
    assert g["asr_cfg"]["time_stride"] == 2 and g["step"] == 1 and g["duration_calibration"] == {"seed": 1}
    assert not {"opt_tts", "best"} & set(g)                         # the TTS run's own state is not the graft's
    # the fine-tune record is the receiver's, without its run state
    assert g["finetune"] == {"step": 9, "args": {"fpt": "2,6"}}
    assert str(tts_path) in g["graft"]
    TorchBundle.from_checkpoint(out)                                # loads: the receiver's config matches its weights


def test_graft_refuses_a_checkpoint_without_the_half_it_needs(tmp_path, capsys):
    with pytest.raises(ValueError, match="--asr checkpoint holds no asr"):
        graft_mod.graft(_ckpt(1, 4), {"tts": {}})
    assert graft_mod.main(["--tts", str(tmp_path / "none.pt"), "--asr", str(tmp_path / "none.pt"),
                           "--out", str(tmp_path / "g.pt")]) == 2
    assert capsys.readouterr().err.startswith("graft: no such checkpoint")


def test_graft_declares_the_profiles_its_receiver_was_fine_tuned_for():
    from exporter.export import decodable_profiles

    fast_rx = _ckpt(3, 2)
    fast_rx["finetune"]["args"]["fpt"] = "3,6"
    assert decodable_profiles(graft_mod.graft(_ckpt(1, 4), fast_rx)) == ["fast", "normal", "robust"]
    # a receiver never fine-tuned at another chip: the normal chip's profiles
    assert decodable_profiles(graft_mod.graft(fast_rx, _ckpt(1, 4) | {"finetune": {"step": 1}})) == ["normal", "robust"]


def test_export_strips_a_resumable_fine_tune_to_its_record():
    # exporting an --ema run's last.pt ships neither its optimiser nor its training weights
    from exporter.export import strip_checkpoint

    st = strip_checkpoint(_ckpt(1, 4))
    assert st["finetune"] == {"step": 8, "args": {"fpt": "1,6"}}
    assert not {"opt_tts", "best"} & set(st)
