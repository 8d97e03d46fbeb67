"""Speaking-rate profiles: the table, the framing cap, the TTS's length_scale
and a receiver that decodes every profile without being told."""
from __future__ import annotations

import random
from pathlib import Path

import numpy as np
import pytest

from edge_runtime import framing, profiles, vocab
from edge_runtime.config import AUDIO, FRAME
from edge_runtime.seqstate import SeqStore

from helpers import feed_all, models_copy, silence

REPO = Path(__file__).resolve().parents[1]
MULTIRATE = REPO / "models" / "multirate"       # the receiver trained across the profiles
HAVE_MODELS = (REPO / "models" / "artoo.json").exists() and (MULTIRATE / "artoo.json").exists()
needs_models = pytest.mark.skipif(not HAVE_MODELS, reason="models/ not exported")
PAYLOAD = sorted(framing.PAYLOAD_IDS)


def test_table():
    fast, normal, robust = (profiles.get(n) for n in ("fast", "normal", "robust"))
    assert profiles.get() is normal and profiles.get(None) is normal
    assert [p.frames_per_token for p in (fast, normal, robust)] == [3, 6, 6]
    assert [p.copies for p in (fast, normal, robust)] == [1, 1, 3]
    assert normal.frames_per_token == AUDIO.frames_per_token     # normal is the shipped chip
    assert normal.frame == FRAME and normal.max_segment_tokens == FRAME.max_segment_tokens
    for p in (fast, normal, robust):
        # the longest segment fits the model window at this chip
        assert p.max_segment_tokens * p.frames_per_token <= FRAME.max_tts_frames
    assert robust.max_segment_tokens == FRAME.max_segment_tokens
    assert fast.frame.lead_s < FRAME.lead_s and fast.frame.tail_s < FRAME.tail_s


def test_unknown_profile_names_the_nearest():
    with pytest.raises(profiles.ProfileError, match="did you mean fast"):
        profiles.get("fats")
    with pytest.raises(profiles.ProfileError, match="profiles are: fast, normal, robust"):
        profiles.get("ludicrous")


def test_chip_frames_counts_each_chip_length_once():
    # normal and robust speak the same chip: one slot grid, not two
    assert profiles.chip_frames(["normal", "robust"]) == (6,)
    assert profiles.chip_frames(["robust", "fast", "normal"]) == (3, 6)
    assert profiles.chip_frames(["normal", "not-a-profile"]) == (6,)
    # a bundle that lists no profiles reads the default one's chip
    assert profiles.chip_frames([]) == profiles.chip_frames(None) == (profiles.PROFILES[profiles.DEFAULT_PROFILE].frames_per_token,)


@pytest.mark.parametrize("level", framing.LEVELS)
def test_segments_respect_the_profile_cap(level):
    rnd = random.Random(level)
    cap = 31      # a receiver window shorter than the frame's 48 tokens (a longer chip's)
    for n in (1, 5, 14, 40, 120):
        ids = [rnd.choice(PAYLOAD) for _ in range(n)]
        try:
            segs = framing.encode_message(ids, 0, level=level, max_tokens=cap)
        except framing.FrameError as e:     # the strong level leaves no room in a short segment
            assert level == 3 and "leaves no payload" in str(e)
            continue
        assert all(len(s) <= cap for s in segs)
        asm = framing.Reassembler()
        got = [asm.add(framing.parse_segment(s), 0.0) for s in segs]
        assert got[-1] is not None and list(got[-1].ids) == ids


def test_a_cap_below_the_shortest_codeword_is_refused():
    with pytest.raises(framing.FrameError, match="max_tokens"):
        framing.encode_message([10, 11], 0, max_tokens=3)


def test_asr_stride_sets_the_frame_time():
    torch = pytest.importorskip("torch")
    from exporter.models import ASR, ASRConfig

    a4, a2, a1 = (ASR(ASRConfig(time_stride=s)).eval() for s in (4, 2, 1))
    a2.load_state_dict(a4.state_dict())          # same weights: a stride-4 checkpoint warm-starts it
    a1.load_state_dict(a2.state_dict())
    with torch.no_grad():
        for t in (1, 2, 7, 100, 301):
            x = torch.rand(1, t, AUDIO.n_mels)
            lens = torch.tensor([t])
            assert a1(x).shape[1] == int(a1.out_lengths(lens)[0]) == t
            assert a2(x).shape[1] == int(a2.out_lengths(lens)[0]) == (t - 1) // 2 + 1
            assert a4(x).shape[1] == int(a4.out_lengths(lens)[0]) == (t - 1) // 4 + 1
    with pytest.raises(ValueError, match="time_stride"):
        ASR(ASRConfig(time_stride=3))


def test_length_scale_scales_every_duration_in_torch():
    torch = pytest.importorskip("torch")
    from exporter.models import TTS

    tts = TTS().eval()
    log_dur = torch.log1p(torch.tensor([[5.6, 6.0, 6.4, 7.0, 1.0]]))
    pad = torch.tensor([[False, False, False, False, True]])
    base = tts.predict_durations(log_dur, pad)
    assert base.tolist() == [[6, 6, 6, 7, 0]]
    assert tts.predict_durations(log_dur, pad, 0.5).tolist() == [[3, 3, 3, 4, 0]]
    assert tts.predict_durations(log_dur, pad, 1.5).tolist() == [[9, 9, 9, 10, 0]]


@pytest.fixture(scope="module")
def bundle():
    from edge_runtime.inference import ModelBundle

    return ModelBundle.load(str(MULTIRATE))


@needs_models
def test_models_declare_the_profiles_they_decode(bundle, tmp_path):
    from edge_runtime import Transmitter
    from edge_runtime.inference import ModelBundle

    default = ModelBundle.load(str(REPO / "models"), roles=("tts",))
    # the default's receiver was trained on normal chips (robust speaks them,
    # three copies) and reads fast ones stretched (artoo.json asr_stretch 2)
    assert default.profiles == bundle.profiles == ("fast", "normal", "robust")
    assert default.manifest["profiles"] == ["normal", "robust"] and default.asr_stretch == 2
    assert default.manifest["models"]["asr"]["time_stride"] == 4
    assert bundle.manifest["models"]["asr"]["time_stride"] == 2 and bundle.asr_stretch == 1
    for name in profiles.PROFILES:
        Transmitter(bundle=default, profile=name)
    plain = ModelBundle.load(str(models_copy(tmp_path, asr_stretch=1)), roles=("tts",))
    assert plain.profiles == ("normal", "robust")
    Transmitter(bundle=plain, profile="robust")
    with pytest.raises(profiles.ProfileError, match="decode normal, robust only"):
        Transmitter(bundle=plain, profile="fast")


@needs_models
def test_shipped_tts_speaks_each_profile(bundle):
    ids = vocab.encode("<STOP> go 42")
    d1 = bundle.tts(ids)[1]
    for name in profiles.PROFILES:
        p = profiles.get(name)
        mel, d = bundle.tts(ids, p.length_scale)
        assert d.tolist() == np.maximum(1, np.round(d1 * p.length_scale)).astype(int).tolist()
        assert mel.shape == (int(d.sum()), AUDIO.n_mels)
    with pytest.raises(ValueError, match="length_scale"):
        bundle.tts(ids, 0.0)


@needs_models
def test_one_receiver_decodes_every_profile(bundle):
    """Messages in all three profiles, one stream, a receiver told nothing."""
    from edge_runtime import Receiver, Transmitter

    texts = {"fast": "<GO> 66yx88b7", "normal": "<STOP> go left", "robust": "<GOTO> bay 3"}
    parts, sent = [silence(0.5)], []
    for k, (name, text) in enumerate(texts.items()):
        tx = Transmitter(bundle=bundle, profile=name, sender=k + 1,
                         seq_store=SeqStore(persist=False, start=0))
        wav = tx.synthesize(text)
        n_tok = sum(len(s) for s in tx.segments(tx.encode(text), seq=0))
        # the token audio is the profile's chip long
        assert len(wav) >= n_tok * tx.profile.frames_per_token * AUDIO.hop
        parts += [wav, silence(1.0)]
        sent.append((k + 1, text))
    rx = Receiver(bundle=bundle)
    got = [(m.sender, m.text) for m in feed_all(rx, np.concatenate(parts)) if m.valid]
    assert got == sent


@needs_models
def test_artoo_tx_profile_flag(tmp_path, monkeypatch):
    from edge_runtime import cli_tx
    from edge_runtime.audio_io import load_wav

    monkeypatch.setenv("ARTOO_STATE_DIR", str(tmp_path))
    secs = {}
    for name in profiles.PROFILES:
        out = tmp_path / f"{name}.wav"
        assert cli_tx.main(["--models", str(MULTIRATE), "--profile", name, "--out", str(out),
                            "<GOTO> bay 3 go"]) == 0
        secs[name] = len(load_wav(str(out))) / AUDIO.sample_rate
    assert secs["fast"] < 0.7 * secs["normal"] < 0.7 * secs["robust"]


@needs_models
def test_artoo_tx_refuses_a_profile_its_models_cannot_decode(tmp_path):
    import subprocess
    import sys

    plain = models_copy(tmp_path, asr_stretch=1)      # a receiver without stretched reads
    r = subprocess.run([sys.executable, "-m", "edge_runtime.cli_tx", "--profile", "fast", "--models", str(plain),
                        "--out", str(tmp_path / "x.wav"), "go"], capture_output=True, text=True,
                       cwd=str(REPO), env={"PATH": "/usr/bin:/bin", "ARTOO_STATE_DIR": str(tmp_path)})
    assert r.returncode == 2 and r.stderr.count("\n") == 1, r.stderr
    assert "profile fast" in r.stderr and "decode normal, robust only" in r.stderr
    assert not (tmp_path / "x.wav").exists()


def test_coherent_mean_aligns_copies_to_the_sample():
    """Copies that disagree by a few samples are shifted onto the current one
    before averaging: three copies in independent noise gain ~4.8 dB."""
    from edge_runtime.receiver import _coherent_mean

    rng = np.random.default_rng(0)
    sig = rng.standard_normal(24_000).astype(np.float32)
    n = 20_000

    def copy(shift: int) -> np.ndarray:            # the signal, starting ``shift`` samples late
        x = np.roll(sig, shift)[:n]
        return (x + 2.0 * rng.standard_normal(n)).astype(np.float32)   # SNR -6 dB

    def snr_db(x: np.ndarray) -> float:
        ref = sig[:n]
        g = float(np.dot(x, ref) / np.dot(ref, ref))
        return 10 * np.log10(np.sum((g * ref) ** 2) / np.sum((x - g * ref) ** 2))

    cur = copy(0)
    mean = _coherent_mean([copy(7), copy(-12)], cur)
    assert mean.shape == cur.shape
    assert snr_db(mean) - snr_db(cur) == pytest.approx(10 * np.log10(3), abs=0.5)
    # without the alignment the copies would not add up
    naive = (cur + copy(7) + copy(-12)) / 3
    assert snr_db(naive) < snr_db(cur) + 1.0


@needs_models
@pytest.mark.parametrize("seed", [0, 1])
def test_robust_is_delivered_once_from_its_copies_at_minus_12_db(seed):
    """At -12 dB (mixed noise) no single copy decodes; the receiver averages
    the failed copies and delivers the message once. (At -11 dB, the stage-8
    receiver reads one copy of seed 1 alone.)"""
    from edge_runtime import Receiver, Transmitter
    from edge_runtime.inference import ModelBundle
    from exporter import channel as ch

    bundle = ModelBundle.load(str(REPO / "models"))
    got = {}
    for name in ("normal", "robust"):
        tx = Transmitter(bundle=bundle, profile=name, sender=5, seq_store=SeqStore(persist=False, start=0))
        wav = np.concatenate([silence(0.5), tx.synthesize("<GOTO> bay 3"), silence(1.5)])
        noise = ch.colored_noise(len(wav), "mixed", np.random.default_rng(seed))
        x = (wav + noise * np.float32(np.sqrt(ch.active_power(wav) / 10 ** (-12 / 10)))).astype(np.float32)
        rx = Receiver(bundle=bundle)
        got[name] = ([m.text for m in feed_all(rx, x) if m.valid], rx.stats["combined"])
    assert got["normal"] == ([], 0)
    assert got["robust"] == (["<GOTO> bay 3"], 1)
