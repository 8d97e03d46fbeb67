"""A stride-4 encoder with a two-frame CTC head (20 ms CTC frames), its warm
start from a one-frame head, and distillation from a stride-2 teacher."""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from edge_runtime import manifest as manifest_format  # noqa: E402
from edge_runtime.config import AUDIO  # noqa: E402
from edge_runtime.vocab import VOCAB_SIZE, ctc_greedy  # noqa: E402
from exporter.losses import ctc, ctc_of_logits, frame_kl  # noqa: E402
from exporter.models import ASR, ASRConfig, upsample_head  # noqa: E402


def test_two_frame_head_doubles_the_ctc_frames():
    asr = ASR(ASRConfig(time_stride=4, ctc_upsample=2)).eval()
    with torch.no_grad():
        for t in (1, 2, 5, 8, 9, 100, 301):
            out = asr(torch.rand(1, t, AUDIO.n_mels))
            assert out.shape == (1, int(asr.out_lengths(torch.tensor([t]))[0]), VOCAB_SIZE)
            assert out.shape[1] == 2 * ((t - 1) // 4 + 1)
            # the formula the manifest records for the runtime
            assert out.shape[1] == eval(manifest_format.asr_out_frames(4, 2), {"T": t})
    assert manifest_format.asr_out_frames(4) == "(T - 1) // 4 + 1"
    with pytest.raises(ValueError, match="ctc_upsample"):
        ASR(ASRConfig(ctc_upsample=3))


def _tiled_pair(seed: int) -> tuple[ASR, ASR]:
    """A one-frame receiver and the two-frame receiver tiled from it."""
    torch.manual_seed(seed)
    base = ASR(ASRConfig()).eval()
    up = ASR(ASRConfig(ctc_upsample=2)).eval()
    up.load_state_dict(upsample_head(base.state_dict(), 2))
    return base, up


def test_padding_masks_encoder_frames_not_ctc_frames():
    # with the head tiled, a padded batch reads as the one-frame receiver reads
    # it: the attention mask counts conformer frames (37 mel frames: 10), not
    # CTC frames (20, which would unmask the padding)
    base, up = _tiled_pair(4)
    batch = torch.rand(2, 61, AUDIO.n_mels)
    batch[0, 37:] = 0.0
    lens = torch.tensor([37, 61])
    with torch.no_grad():
        a, b = base(batch, lens), up(batch, lens)
    assert int(up.out_lengths(lens)[0]) == 2 * int(base.out_lengths(lens)[0]) == 20
    assert torch.allclose(b[:, 0::2], a, atol=1e-6) and torch.allclose(b[:, 1::2], a, atol=1e-6)
    with torch.no_grad():   # the mask does matter here: unmasked, item 0 reads otherwise
        unmasked = base(batch, torch.tensor([61, 61]))
    assert not torch.allclose(unmasked[0, :10], a[0, :10], atol=1e-3)


def test_tiled_head_reads_what_its_base_read():
    base, up = _tiled_pair(0)
    x = torch.rand(1, 143, AUDIO.n_mels)
    with torch.no_grad():
        a, b = base(x)[0], up(x)[0]
    assert torch.equal(b[0::2], a) and torch.equal(b[1::2], a)
    # greedy CTC collapses each repeated frame, unless the base's frames were blank-separated repeats
    assert ctc_greedy(b.argmax(-1).tolist()) == ctc_greedy(a.argmax(-1).tolist())
    # already wide: unchanged; any other width: refused
    st = up.state_dict()
    assert upsample_head(st, 2) is st
    with pytest.raises(ValueError, match="neither"):
        upsample_head({"head.weight": torch.zeros(5, 4), "head.bias": torch.zeros(5)}, 2)


def test_frame_kl_is_zero_only_for_the_same_posteriors_and_ignores_padding():
    torch.manual_seed(1)
    t = torch.randn(2, 10, VOCAB_SIZE)
    assert float(frame_kl(t, t.clone(), torch.tensor([10, 10]))) == pytest.approx(0.0, abs=1e-6)
    s = t.clone()
    s[1, 6:] = torch.randn(4, VOCAB_SIZE) * 5          # differs only past item 1's length
    assert float(frame_kl(t, s, torch.tensor([10, 6]))) == pytest.approx(0.0, abs=1e-6)
    assert float(frame_kl(t, s, torch.tensor([10, 10]))) > 0.1
    # one output a frame longer than the other: cut to the shorter
    assert float(frame_kl(t, torch.cat([t, t[:, :1]], 1), torch.tensor([11, 11]))) == pytest.approx(0.0, abs=1e-6)


def test_ctc_of_logits_is_the_models_ctc():
    torch.manual_seed(2)
    asr = ASR(ASRConfig(ctc_upsample=2)).eval()
    mel = torch.rand(2, 80, AUDIO.n_mels)
    lens = torch.tensor([80, 64])
    tok = torch.tensor([[10, 11, 12], [13, 13, 0]])
    tl = torch.tensor([3, 2])
    with torch.no_grad():
        a = ctc(asr, mel, lens, tok, tl)
        b = ctc_of_logits(asr(mel, lens), asr.out_lengths(lens), tok, tl)
    assert torch.equal(a, b)


def test_teacher_must_share_the_ctc_frame_rate(tmp_path: Path):
    from exporter.finetune_asr import load_teacher

    def save(cfg: ASRConfig) -> Path:
        p = tmp_path / f"s{cfg.time_stride}u{cfg.ctc_upsample}.pt"
        from dataclasses import asdict

        torch.save({"asr": ASR(cfg).state_dict(), "asr_cfg": asdict(cfg)}, p)
        return p

    student = ASR(ASRConfig(time_stride=4, ctc_upsample=2))
    teacher = load_teacher(save(ASRConfig(time_stride=2)), student)   # 20 ms both
    assert not teacher.training and not any(w.requires_grad for w in teacher.parameters())
    with pytest.raises(ValueError, match="mel frames per CTC frame"):
        load_teacher(save(ASRConfig(time_stride=4)), student)        # 40 ms against 20


def test_distilled_steps_bring_the_student_closer_to_the_teacher():
    # the same steps with and without the teacher's term (weighted up: on random
    # audio the CTC term alone is large), from the same start
    from exporter.finetune_asr import FineTune, train_step

    torch.manual_seed(3)
    teacher = ASR(ASRConfig(time_stride=2)).eval()
    start = ASR(ASRConfig(time_stride=4, ctc_upsample=2)).state_dict()
    mel = torch.rand(4, 64, AUDIO.n_mels)
    lens = torch.full((4,), 64)
    batch = (mel, lens, torch.tensor([[10, 11, 12]] * 4), torch.full((4,), 3))

    def after(distil: bool) -> float:
        torch.manual_seed(5)   # the same dropout draws
        student = ASR(ASRConfig(time_stride=4, ctc_upsample=2))
        student.load_state_dict(start)
        opt = torch.optim.AdamW(student.parameters(), lr=1e-3)
        sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 1.0)
        run = FineTune({}, None, student, opt, sched, teacher=teacher if distil else None, distill=20.0)
        for _ in range(10):
            train_step(run, batch)
        assert run.step == 10
        student.eval()
        with torch.no_grad():
            return float(frame_kl(teacher(mel, lens), student(mel, lens), student.out_lengths(lens)))

    assert after(True) < 0.7 * after(False)


def test_finetune_cli_refuses_a_teacher_at_another_frame_rate(tmp_path: Path, capsys):
    from dataclasses import asdict

    from exporter import finetune_asr
    from exporter.models import TTS, TTSConfig

    ck = tmp_path / "base.pt"
    torch.save({"tts": TTS().state_dict(), "tts_cfg": asdict(TTSConfig()), "asr": ASR().state_dict(),
                "asr_cfg": asdict(ASRConfig())}, ck)
    rc = finetune_asr.main(["--checkpoint", str(ck), "--ctc-upsample", "2", "--teacher", str(ck),
                            "--steps", "1", "--out", str(tmp_path / "run"), "--quiet"])
    assert rc == 2
    assert "mel frames per CTC frame" in capsys.readouterr().err


def test_onnx_graph_of_a_two_frame_head(tmp_path: Path):
    # the exported graph emits the frames the manifest's formula promises, as torch does
    import onnxruntime as ort

    from exporter.export import export_asr

    torch.manual_seed(6)
    asr = ASR(ASRConfig(ctc_upsample=2)).eval()
    path = export_asr(asr, tmp_path / "asr.onnx")
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    for t in (9, 150, 243):
        x = (np.random.default_rng(t).random((1, t, AUDIO.n_mels)) * 4).astype(np.float32)
        got = sess.run(None, {"mel": x})[0]
        with torch.no_grad():
            ref = asr(torch.from_numpy(x)).numpy()
        assert got.shape == ref.shape == (1, eval(manifest_format.asr_out_frames(4, 2), {"T": t}), VOCAB_SIZE)
        assert np.max(np.abs(got - ref)) < 1e-3
