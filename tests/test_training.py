"""Torch side: twins of the numpy core, the length regulator, a training smoke run."""
import json
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from edge_runtime import griffinlim, mel, synth, vocab  # noqa: E402
from exporter.features import TorchFrontEnd  # noqa: E402
from exporter.models import ASR, TTS, TTSConfig, count_params, length_regulate  # noqa: E402

SHIPPED_CKPT = str(Path(__file__).resolve().parents[1] / "models" / "artoo.pt")


def metrics(run_dir) -> list[dict]:
    """A fine-tune run's metrics.jsonl, one dict per line."""
    return [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]


def one_step_finetune(tmp_path, *extra: str) -> list[str]:
    """artoo-finetune-asr arguments for one step on the shipped checkpoint
    (2 items, a 4-message cache, 2-message validation sets), plus ``extra``."""
    return ["--checkpoint", SHIPPED_CKPT, "--steps", "1", "--batch-size", "2", "--cache", "4", "--val-size", "2",
            "--val-every", "1", "--workers", "0", "--quiet", "--out", str(tmp_path), *extra]


def finetune_adds_val_set(tmp_path, flag: str, name: str, *extra: str, absent: str | None = None,
                          over: tuple[str, ...] = ()) -> None:
    """One fine-tune step with ``flag`` at 0.5 (plus ``extra``) runs and adds
    the validation set ``name`` (and not ``absent``, a set only its own flag
    adds); with ``over`` added the channel fractions pass 1: a usage error."""
    from exporter.finetune_asr import main

    args = one_step_finetune(tmp_path, flag, "0.5", *extra)
    assert main(args) == 0
    val = metrics(tmp_path)[-1]["val"]
    assert name in val and (absent is None or absent not in val)
    if over:
        assert main(args + list(over)) == 2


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
    # Same algorithm, float32 rounding compounds over the iterations: compare mels.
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
    rows = metrics(tmp_path)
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


def test_harsh_channel_pieces_are_sane():
    from exporter import channel as ch

    rng = np.random.default_rng(3)
    for kind in ch.TEXTURE_KINDS:
        x = ch.texture_noise(16_000, kind, rng)
        assert x.dtype == np.float32 and x.shape == (16_000,) and np.all(np.isfinite(x))
        assert np.mean(x.astype(np.float64) ** 2) == pytest.approx(1.0, rel=1e-3)
        # non-stationary: the power of 100 ms blocks varies (white noise: < 1.5x)
        blocks = np.mean(x[:16_000].reshape(10, -1).astype(np.float64) ** 2, axis=1)
        assert kind in ("hum", "whine") or blocks.max() / blocks.min() > 1.5
    h = ch.room_rir(1.0, drr_db=0.0, rng=rng)
    assert h[0] == 1.0 and len(h) == pytest.approx(1.3 * 16_000, rel=0.05)
    assert np.sum(h[1:].astype(np.float64) ** 2) == pytest.approx(1.0, rel=1e-3)   # DRR 0 dB
    late = np.sum(h[8000:].astype(np.float64) ** 2) / np.sum(h[1:8000].astype(np.float64) ** 2)
    assert late < 0.05                                  # decays: RT60 1 s, -30 dB by 0.5 s
    y = ch.apply_channel(np.ones(8000, np.float32) * 0.1, ch.sample_harsh_channel(rng), rng)
    assert y.shape == (8000,) and np.all(np.isfinite(y))


def test_finetune_asr_smoke(tmp_path):
    from exporter.finetune_asr import main

    ckpt = SHIPPED_CKPT
    args = ["--checkpoint", ckpt, "--steps", "3", "--batch-size", "3", "--cache", "6", "--val-size", "3",
            "--val-every", "3", "--ckpt-every", "3", "--workers", "0", "--quiet", "--out", str(tmp_path)]
    assert main(args) == 0
    rows = metrics(tmp_path)
    assert rows[0]["step"] == 0 and rows[-1]["step"] == 3 and "val" in rows[-1]
    st = torch.load(tmp_path / "last.pt", weights_only=False)
    base = torch.load(ckpt, weights_only=False)
    assert st["finetune"]["step"] == 3 and "opt" in st["finetune"]
    assert "opt" not in torch.load(tmp_path / "best.pt", weights_only=False)["finetune"]   # ships lean
    # the TTS is untouched, the ASR moved
    assert all(torch.equal(st["tts"][k], base["tts"][k]) for k in base["tts"])
    assert any(not torch.equal(st["asr"][k], base["asr"][k]) for k in base["asr"] if base["asr"][k].is_floating_point())
    args[args.index("--steps") + 1] = "4"
    assert main(args + ["--resume"]) == 0
    assert torch.load(tmp_path / "last.pt", weights_only=False)["finetune"]["step"] == 4
    assert main(["--checkpoint", str(tmp_path / "missing.pt"), "--out", str(tmp_path)]) == 2


def test_finetune_asr_across_rates_and_strides(tmp_path):
    """--time-stride 2 warm-starts from the stride-4 checkpoint, --fpt speaks
    the cache at several rates (fast/slow validation sets), --doubled-frac adds
    repeated symbols; a resume keeps the run's stride."""
    from exporter.finetune_asr import doubled_payloads, fitting_fpt, main

    ckpt = SHIPPED_CKPT
    args = ["--checkpoint", ckpt, "--steps", "2", "--batch-size", "2", "--cache", "6", "--val-size", "2",
            "--val-every", "2", "--ckpt-every", "2", "--workers", "0", "--quiet", "--out", str(tmp_path),
            "--time-stride", "2", "--fpt", "3,6,9", "--doubled-frac", "0.5"]
    assert main(args) == 0
    st = torch.load(tmp_path / "last.pt", weights_only=False)
    assert st["asr_cfg"]["time_stride"] == 2
    val = metrics(tmp_path)[-1]["val"]
    assert {"fast", "slow", "doubled"} <= set(val) and "fast_room" not in set(val)   # no --p-room
    args[args.index("--steps") + 1] = "3"
    no_stride = [a for i, a in enumerate(args) if a != "--time-stride" and args[i - 1] != "--time-stride"]
    assert main(no_stride + ["--resume"]) == 0
    assert torch.load(tmp_path / "last.pt", weights_only=False)["asr_cfg"]["time_stride"] == 2
    assert main(args[:-4] + ["--fpt", "3,x"]) == 2
    for p in doubled_payloads(20, 0):
        assert 2 <= len(p) <= 40 and any(a == b for a, b in zip(p, p[1:]))
    assert fitting_fpt(48, 9) == 6 and fitting_fpt(20, 9) == 9
    # only the rates a run trains are validated; fast chips also through rooms with --p-room
    rooms = one_step_finetune(tmp_path / "rooms", "--time-stride", "2", "--fpt", "3,6", "--p-room", "0.5",
                              "--rooms", "2")
    assert main(rooms) == 0
    val = metrics(tmp_path / "rooms")[-1]["val"]
    assert {"fast", "fast_room", "room"} <= set(val) and "slow" not in val


def test_read_stretch_reads_fast_chips_as_the_stretching_receiver_does(tmp_path):
    """--read-stretch 2 feeds a fast (--fpt 3) item to the stride-4 ASR with
    every log-mel frame twice, as Receiver._asr does for a bundle exported
    with --asr-stretch 2; normal chips stay as heard. The shipped receiver
    reads its fast validation set far better so than as heard (step 0)."""
    import numpy as np
    from exporter.finetune_asr import Batches, main, read_as_receiver

    mel = np.arange(12, dtype=np.float32).reshape(6, 2)
    assert np.array_equal(read_as_receiver(mel, 3, 2), np.repeat(mel, 2, axis=0))
    for fpt, k in ((6, 2), (4, 2), (3, 1), (2, 4)):
        assert read_as_receiver(mel, fpt, k) is mel
    wav = np.random.default_rng(0).standard_normal(3 * 1600).astype(np.float32) * 0.1
    for fpt, k, even in ((3, 2, True), (6, 2, False)):
        lens = next(iter(Batches([([2, 7, 3], wav, fpt)] * 4, 4, 0, p_harsh=0.0, stretch=k)))[1]
        assert all(int(n) % 2 == 0 for n in lens) or not even
        assert all(int(n) >= (2 if even else 1) * len(wav) // 160 for n in lens)
    fast = {}
    for k in ("1", "2"):
        out = tmp_path / k
        assert main(one_step_finetune(out, "--fpt", "3,6", "--val-size", "6", "--read-stretch", k)) == 0
        fast[k] = metrics(out)[0]["val"]["fast"]
    assert fast["2"] < 10.0 < fast["1"], fast
    with pytest.raises(SystemExit) as bad:
        main(one_step_finetune(tmp_path / "bad", "--read-stretch", "5"))
    assert bad.value.code == 2


def test_room_channel_uses_its_bank(tmp_path):
    """The room channel draws image-source responses from a bank computed
    once (shoebox_bank), passes the small-speaker band, and reaches -10 dB;
    artoo-finetune-asr --p-room adds a 'room' validation set."""
    from exporter import channel as ch

    bank = ch.shoebox_bank(3, seed=5)
    assert len(bank) == 3 and all(h.dtype == np.float32 and abs(h).max() == pytest.approx(1.0) for h in bank)
    rng = np.random.default_rng(1)
    ps = [ch.sample_room_channel(rng, bank) for _ in range(200)]
    assert all(p.rir is None or any(p.rir is h for h in bank) for p in ps)
    assert sum(p.rir is not None for p in ps) > 150 and sum(p.speaker for p in ps) > 100
    assert min(p.snr_db for p in ps) < -8 and max(p.snr_db for p in ps) > 10
    x = np.sin(np.arange(8000) * 2 * np.pi * 100 / 16000).astype(np.float32) * 0.5
    quiet = ch.apply_channel(x, ch.ChannelParams(speaker=True), rng)
    assert np.sqrt(np.mean(quiet**2)) < 0.05 * np.sqrt(np.mean(x**2))   # 100 Hz: below the small speaker
    finetune_adds_val_set(tmp_path, "--p-room", "room", "--rooms", "2")


def test_busy_channel_is_loud_and_crowded(tmp_path):
    """The busy-place channel draws mostly crowds and talkers at -8..6 dB
    (coloured noise lower), its crowd texture is unit-power and bursty, the
    other channels never draw it, and artoo-finetune-asr --p-busy adds a
    'busy' validation set and refuses fractions over 1."""
    from collections import Counter

    from exporter import channel as ch

    rng = np.random.default_rng(2)
    ps = [ch.sample_busy_channel(rng) for _ in range(1000)]
    kinds = Counter(p.noise_kind for p in ps)
    assert set(kinds) == set(ch.BUSY_NOISE) and kinds["crowd"] > kinds["babble"] > kinds["whine"]
    texture = [p.snr_db for p in ps if p.noise_kind != "mixed"]
    assert -8 <= min(texture) < -7 and 5 < max(texture) <= 6
    assert max(p.snr_db for p in ps if p.noise_kind == "mixed") <= -3
    assert sum(p.rt60 is not None for p in ps) == pytest.approx(300, abs=60)
    x = ch.colored_noise(32_000, "crowd", rng)
    assert x.dtype == np.float32 and np.mean(x.astype(np.float64) ** 2) == pytest.approx(1.0, rel=1e-3)
    blocks = np.mean(x.reshape(20, -1).astype(np.float64) ** 2, axis=1)
    assert blocks.max() / blocks.min() > 1.5
    assert "crowd" not in ch.TEXTURE_KINDS
    assert all(ch.sample_harsh_channel(rng).noise_kind != "crowd" for _ in range(300))
    finetune_adds_val_set(tmp_path, "--p-busy", "busy", over=("--p-busy", "0.8"))   # 0.5 harsh + 0.8 busy > 1


def test_loud_channel_puts_its_noise_in_one_band(tmp_path):
    """The loud channel's "band" texture is unit-power and keeps most of its
    power within two octaves inside the token band (a busy-place crowd
    spreads over all of it); the loud mix draws it most, the busy and harsh
    channels never; artoo-finetune-asr --p-loud adds a 'loud' validation
    set, and the four fractions must fit in 1."""
    from collections import Counter

    from exporter import channel as ch
    from exporter.finetune_asr import Batches

    rng = np.random.default_rng(3)
    f = np.fft.rfftfreq(48_000, 1.0 / ch.SR)

    def in_two_octaves(x: np.ndarray) -> float:
        """The largest share of x's power within two octaves, 100 Hz..16 kHz."""
        p = np.abs(np.fft.rfft(x.astype(np.float64))) ** 2
        return max(p[(f >= lo) & (f < 4 * lo)].sum() for lo in np.geomspace(100, 4000, 60)) / p.sum()

    band, crowd = [], []
    for _ in range(8):
        x = ch.colored_noise(48_000, "band", rng)
        assert x.dtype == np.float32 and np.mean(x.astype(np.float64) ** 2) == pytest.approx(1.0, rel=1e-3)
        band.append(in_two_octaves(x))
        crowd.append(in_two_octaves(ch.colored_noise(48_000, "crowd", rng)))
    assert min(band) > 0.7 and np.median(band) > 0.85 > np.median(crowd)
    kinds = Counter(ch.sample_busy_channel(rng, ch.LOUD_NOISE).noise_kind for _ in range(600))
    assert set(kinds) == set(ch.LOUD_NOISE) and kinds["band"] == max(kinds.values())
    assert all(ch.sample_busy_channel(rng).noise_kind != "band" for _ in range(300))
    assert all(ch.sample_harsh_channel(rng).noise_kind != "band" for _ in range(300))
    # the channel kinds in the fractions' order; with no --p-loud, the old draws
    b = Batches([], 1, 0, p_harsh=0.2, p_room=0.3, p_busy=0.1, p_loud=0.25)
    assert [b.channel_kind(u) for u in (0.0, 0.29, 0.3, 0.49, 0.5, 0.6, 0.84, 0.85, 0.99)] == \
        ["room", "room", "harsh", "harsh", "busy", "loud", "loud", "train", "train"]
    old = Batches([], 1, 0, p_harsh=0.2, p_room=0.3, p_busy=0.1)      # no --p-loud: as before
    assert [old.channel_kind(u) for u in (0.59, 0.6, 0.99)] == ["busy", "train", "train"]
    # 0.5 harsh + 0.5 loud + 0.4 busy > 1
    finetune_adds_val_set(tmp_path, "--p-loud", "loud", absent="busy", over=("--p-busy", "0.4"))


def test_low_channel_puts_the_noise_above_the_message(tmp_path):
    """The low-SNR channel always adds LOW_NOISE at -13..-4 dB; with --p-low
    the kinds take their fractions with low last (no --p-low: the old draws),
    artoo-finetune-asr adds a 'low' validation set, and the fractions still
    must fit in 1."""
    from collections import Counter

    from exporter import channel as ch
    from exporter.finetune_asr import Batches

    rng = np.random.default_rng(5)
    draws = [ch.sample_low_channel(rng) for _ in range(400)]
    assert all(-13 <= p.snr_db <= -4 for p in draws)
    kinds = Counter(p.noise_kind for p in draws)
    assert set(kinds) == set(ch.LOW_NOISE) and kinds["mixed"] == max(kinds.values())
    b = Batches([], 1, 0, p_harsh=0.2, p_room=0.3, p_busy=0.1, p_loud=0.2, p_low=0.15)
    assert [b.channel_kind(u) for u in (0.79, 0.8, 0.94, 0.96)] == ["loud", "low", "low", "train"]
    old = Batches([], 1, 0, p_harsh=0.2, p_room=0.3, p_busy=0.1, p_loud=0.2)
    assert [old.channel_kind(u) for u in (0.79, 0.8, 0.94)] == ["loud", "train", "train"]
    finetune_adds_val_set(tmp_path, "--p-low", "low", absent="loud", over=("--p-loud", "0.6"))


def test_far_channel_rings_longer_than_the_direct_path(tmp_path):
    """The far channel always draws a long room with the tail above the direct
    path, tilts the message and not the ambient noise, takes its fraction
    after low (no --p-far: the old draws), and artoo-finetune-asr adds a 'far'
    validation set."""
    from exporter import channel as ch
    from exporter.finetune_asr import Batches

    rng = np.random.default_rng(6)
    draws = [ch.sample_far_channel(rng) for _ in range(400)]
    assert all(p.room and 0.5 <= p.rt60 <= 3.0 and -10 <= p.drr_db <= 0 for p in draws)
    tilts = np.array([p.path_tilt_db_per_oct for p in draws])
    assert 0.5 < np.mean(tilts != 0) < 0.7 and np.max(np.abs(tilts)) <= ch.FAR_TILT_DB_PER_OCT
    assert np.max(np.abs(tilts)) > 0.8 * ch.FAR_TILT_DB_PER_OCT

    # the path tilt acts before the noise: a 500 Hz + 4 kHz message, then silence
    n = 4 * ch.SR
    t = np.arange(n // 2) / ch.SR
    msg = np.zeros(n, np.float32)
    msg[: n // 2] = np.sin(2 * np.pi * 500 * t) + np.sin(2 * np.pi * 4000 * t)
    tilted = ch.ChannelParams(path_tilt_db_per_oct=6.0, snr_db=10.0, noise_kind="white")
    flat = ch.ChannelParams(snr_db=10.0, noise_kind="white")
    y_t = ch.apply_channel(msg, tilted, np.random.default_rng(1))
    y_f = ch.apply_channel(msg, flat, np.random.default_rng(1))
    # the same white noise in the silent half, only rescaled to the message's power
    # (away from the edges: the tilt is applied over the whole buffer, circularly)
    tail_t, tail_f = y_t[n // 2 + ch.SR // 4: n - ch.SR // 4], y_f[n // 2 + ch.SR // 4: n - ch.SR // 4]
    gain = np.sqrt(np.mean(tail_t ** 2) / np.mean(tail_f ** 2))
    np.testing.assert_allclose(tail_t, gain * tail_f, atol=2e-3 * float(np.std(tail_t)))

    def hi_over_lo_db(y):
        spec = np.abs(np.fft.rfft(y[ch.SR // 2: ch.SR * 3 // 2])) ** 2   # 1 s: 1 Hz bins
        return 10 * np.log10(spec[3990:4011].sum() / spec[490:511].sum())
    # 500 Hz is one octave under the 1 kHz pivot (-6 dB), 4 kHz two above (+12)
    assert 17.0 < hi_over_lo_db(y_t) - hi_over_lo_db(y_f) < 19.0

    b = Batches([], 1, 0, p_harsh=0.2, p_room=0.3, p_busy=0.1, p_loud=0.2, p_low=0.1, p_far=0.05)
    assert [b.channel_kind(u) for u in (0.89, 0.91, 0.94, 0.96)] == ["low", "far", "far", "train"]
    old = Batches([], 1, 0, p_harsh=0.2, p_room=0.3, p_busy=0.1, p_loud=0.2, p_low=0.1)
    assert [old.channel_kind(u) for u in (0.89, 0.91, 0.96)] == ["low", "train", "train"]
    finetune_adds_val_set(tmp_path, "--p-far", "far", absent="low", over=("--p-low", "0.6"))


def test_voiced_channel_is_pitched_talkers(tmp_path):
    """The voiced texture is harmonic, unlike the shaped-noise babble (lower
    spectral flatness in short frames), unit power; the voiced channel draws
    it at -10..6 dB, takes its fraction after far (no --p-voiced: the old
    draws), and artoo-finetune-asr adds a 'voiced' validation set."""
    from exporter import channel as ch
    from exporter.finetune_asr import Batches

    def flatness(x):
        fr = x[: len(x) // 512 * 512].reshape(-1, 512) * np.hanning(512)
        p = np.abs(np.fft.rfft(fr, axis=1))[:, 10:112] ** 2 + 1e-12   # 300-3500 Hz
        keep = p.sum(1) > 0.1 * np.median(p.sum(1))                   # voiced frames, not the gaps
        return float(np.median(np.exp(np.log(p[keep]).mean(1)) / p[keep].mean(1)))

    rng = np.random.default_rng(2)
    voices = ch.colored_noise(3 * ch.SR, "voices", rng)
    assert voices.dtype == np.float32 and abs(float(np.mean(voices.astype(np.float64) ** 2)) - 1) < 1e-3
    one = ch.voiced_talker(3 * ch.SR, np.random.default_rng(4))
    assert flatness(one) < 0.5 * flatness(ch.colored_noise(3 * ch.SR, "babble", np.random.default_rng(4)))
    draws = [ch.sample_voiced_channel(rng) for _ in range(300)]
    assert all(p.noise_kind == "voices" and -10 <= p.snr_db <= 6 for p in draws)
    assert min(p.snr_db for p in draws) < -8 and max(p.snr_db for p in draws) > 4

    b = Batches([], 1, 0, p_harsh=0.2, p_room=0.3, p_busy=0.1, p_loud=0.2, p_low=0.1, p_far=0.05, p_voiced=0.04)
    assert [b.channel_kind(u) for u in (0.94, 0.96, 0.98, 0.995)] == ["far", "voiced", "voiced", "train"]
    old = Batches([], 1, 0, p_harsh=0.2, p_room=0.3, p_busy=0.1, p_loud=0.2, p_low=0.1, p_far=0.05)
    assert [old.channel_kind(u) for u in (0.94, 0.96, 0.98)] == ["far", "train", "train"]
    finetune_adds_val_set(tmp_path, "--p-voiced", "voiced", absent="far", over=("--p-far", "0.6"))


def test_microphone_response_tilts_and_colours(tmp_path):
    """channel.tilt makes the slope it is asked for (0 dB at the pivot, capped),
    random_mic stays within the equaliser's deadband, a channel without a
    microphone is untouched, and artoo-finetune-asr --p-mic adds a 'mic'
    validation set and refuses a fraction outside [0, 1]."""
    from exporter import channel as ch

    rng = np.random.default_rng(4)
    x = rng.standard_normal(64_000).astype(np.float32)
    y = ch.tilt(x, 4.0)
    f = np.fft.rfftfreq(len(x), 1.0 / ch.SR)
    ratio_db = 10 * np.log10(np.abs(np.fft.rfft(y)) ** 2 / np.abs(np.fft.rfft(x)) ** 2)
    for hz, want in ((250, -8.0), (1000, 0.0), (2000, 4.0), (4000, 8.0), (8000, 12.0)):
        assert ratio_db[np.argmin(np.abs(f - hz))] == pytest.approx(want, abs=0.05)
    assert ratio_db[np.argmin(np.abs(f - 16000))] == pytest.approx(12.0, abs=0.05)   # capped
    assert np.array_equal(ch.tilt(x, 0.0), x)
    mics = [ch.random_mic(rng, ch.ChannelParams()) for _ in range(300)]
    tilts = [m.mic_tilt_db_per_oct for m in mics]
    assert max(map(abs, tilts)) <= ch.MIC_TILT_DB_PER_OCT and min(tilts) < -2.5 and max(tilts) > 2.5
    assert all(1 <= len(m.mic_eq) <= 3 for m in mics)
    p = ch.ChannelParams(gain_db=-3.0)
    assert np.array_equal(ch.apply_channel(x, p, rng), (x * 10 ** (-3 / 20)).astype(np.float32))
    assert not np.allclose(ch.apply_channel(x, ch.random_mic(rng, ch.ChannelParams()), rng), x)
    finetune_adds_val_set(tmp_path, "--p-mic", "mic", over=("--p-mic", "1.5"))


def test_finetune_asr_ema_validates_and_ships_the_average(tmp_path):
    """--ema D: after one step the shipped weights are D * base + (1 - D) *
    the trained ones (last.pt keeps the trained ones to resume from), the
    BatchNorm statistics are the trained ones, and D outside [0, 1) is refused."""
    from exporter.finetune_asr import main

    args = one_step_finetune(tmp_path, "--ema", "0.75")
    assert main(args) == 0
    base = torch.load(SHIPPED_CKPT, weights_only=False)["asr"]
    last = torch.load(tmp_path / "last.pt", weights_only=False)
    raw, avg = last["finetune"]["raw_asr"], last["asr"]
    assert last["finetune"]["ema"] == 0.75
    moved = [k for k in base if base[k].is_floating_point() and not torch.equal(raw[k], base[k])]
    assert moved
    for k in moved:
        if "running_" in k:
            assert torch.equal(avg[k], raw[k])
        else:
            assert torch.allclose(avg[k], 0.75 * base[k] + 0.25 * raw[k], atol=1e-6)
    best = torch.load(tmp_path / "best.pt", weights_only=False)
    assert "raw_asr" not in best["finetune"]
    args[args.index("--steps") + 1] = "2"
    assert main(args + ["--resume"]) == 0
    again = torch.load(tmp_path / "last.pt", weights_only=False)
    assert again["finetune"]["step"] == 2
    k = next(k for k in moved if "running_" not in k)
    w2 = again["finetune"]["raw_asr"][k]
    assert torch.allclose(again["asr"][k], 0.75 * avg[k] + 0.25 * w2, atol=1e-6)
    assert main(args[:-2] + ["--ema", "1"]) == 2
    # A run from that last.pt keeps the record, not the resumable state, in its chain.
    chained = one_step_finetune(tmp_path / "next", "--checkpoint", str(tmp_path / "last.pt"))
    assert main(chained) == 0
    previous = torch.load(tmp_path / "next" / "last.pt", weights_only=False)["finetune"]["previous"]
    assert previous["step"] == 2 and previous["ema"] == 0.75
    assert not {"opt", "sched", "raw_asr"} & set(previous)


def test_validation_sets_draw_from_their_own_streams():
    """No two validation sets share a channel-draw stream (the old len(name)
    seed gave train/harsh and room/busy/loud the same SNRs and rooms), and a
    set's stream is the same every run."""
    from exporter.finetune_asr import VAL_SET_NAMES, validation_rng

    assert len(set(VAL_SET_NAMES)) == len(VAL_SET_NAMES)
    firsts = {name: tuple(validation_rng(11, name).random(4)) for name in VAL_SET_NAMES}
    assert len(set(firsts.values())) == len(VAL_SET_NAMES)
    assert firsts["busy"] == tuple(validation_rng(11, "busy").random(4))
    assert firsts["busy"] != tuple(np.random.default_rng([11, len("busy")]).random(4))


def test_val_seed_fixes_the_validation_rooms_whatever_the_training_seed():
    """--val-seed: two runs with different --seed validate on the same rooms
    (so their validation CER compares); without it the rooms follow --seed."""
    import argparse

    from exporter import channel as ch
    from exporter.finetune_asr import build_parser, val_seed

    a = build_parser().parse_args(["--checkpoint", "x.pt", "--seed", "5"])
    assert a.val_seed is None and val_seed(a) == 5
    assert val_seed(argparse.Namespace(seed=5, val_seed=9)) == 9
    one = ch.room_banks(1, seed=3, n_val=2, val_seed=7)
    other = ch.room_banks(1, seed=4, n_val=2, val_seed=7)
    plain = ch.room_banks(1, seed=3, n_val=2)
    assert all(np.array_equal(x, y) for x, y in zip(one.val, other.val))
    assert not np.array_equal(one.train[0], other.train[0])
    assert not np.array_equal(one.val[0], plain.val[0])


def test_warm_started_room_cotraining_smoke(tmp_path):
    """--init takes both networks from a checkpoint; --p-room sends the waveform
    path through image-source rooms and adds the room validation row."""
    from exporter.train import main

    shipped = Path(__file__).resolve().parents[1] / "models" / "artoo.pt"
    rc = main(["--init", str(shipped), "--steps", "2", "--batch-size", "4", "--out", str(tmp_path), "--val-every", "2",
               "--val-size", "2", "--quiet", "--workers", "0", "--phase0", "0", "--phase1", "0", "--warmup", "1",
               "--calibrate-steps", "0", "--p-room", "1.0", "--rooms", "2", "--random-frac", "0.1"])
    assert rc == 0
    rows = metrics(tmp_path)
    assert [r["phase"] for r in rows] == [2, 2]
    assert "tts_wav_room" in rows[-1]["val"]
    # Warm: the shipped receiver reads the shipped transmitter from the first step.
    assert rows[-1]["val"]["tts_wav_clean"] < 0.2
    assert main(["--init", str(tmp_path / "missing.pt"), "--out", str(tmp_path)]) == 2


def test_mel_room_tail_energy_level_and_gradient():
    """The differentiable room: the tail carries 10^(-DRR/10) of the direct
    energy, the level is kept, echo reaches later frames only, and the
    gradient reaches the input frames that caused the echo."""
    from exporter import mel_room

    k = mel_room.tail_kernels(torch.tensor([0.6, 1.2]), torch.tensor([0.0, 6.0]), 40, 150)
    assert k.shape == (2, 40, 150)
    assert torch.allclose(k[:, :, 1:].sum(-1) / k[:, :, 0], torch.tensor([[1.0], [10 ** -0.6]]).expand(2, 40), rtol=1e-4)
    assert torch.allclose(k.sum(-1), torch.ones(2, 40), rtol=1e-4)             # level kept
    # The same tail energy in every band, spent sooner in the high ones.
    assert k[0, -1, 1:10].sum() > k[0, 0, 1:10].sum() and k[0, -1, 30:].sum() < k[0, 0, 30:].sum()
    # One loud frame in silence: echo after it, nothing before it.
    x = torch.zeros(1, 60, 40)
    x[0, 10] = 5.0
    x.requires_grad_(True)
    y = mel_room.reverberate(x, torch.tensor([0.8]), torch.tensor([0.0]))
    assert y.shape == x.shape
    yd = y.detach()
    assert float(yd[0, :10].abs().max()) < 1e-4 and float(yd[0, 11:20].min()) > 0.01
    assert float(yd[0, 10].mean()) < 5.0                                        # half its energy went to the tail
    y[0, 20].sum().backward()
    # (the FFT convolution leaves ~1e-9 of round-off on the frames after)
    assert float(x.grad[0, 10].abs().sum()) > 1e-3 and float(x.grad[0, 21:].abs().max()) < 1e-6


def test_fast_chip_cotraining_with_the_mel_room_smoke(tmp_path):
    """--fpt 3 teaches the TTS the fast chip (the duration predictor still
    learns FPT), --p-mel-room sends its mels through the differentiable room,
    and the fast room validation row appears."""
    from exporter.train import main

    shipped = Path(__file__).resolve().parents[1] / "models" / "multirate" / "artoo.pt"
    rc = main(["--init", str(shipped), "--steps", "2", "--batch-size", "4", "--out", str(tmp_path), "--val-every", "2",
               "--val-size", "2", "--quiet", "--workers", "0", "--phase0", "0", "--phase1", "0", "--warmup", "1",
               "--calibrate-steps", "0", "--p-room", "0.5", "--rooms", "2", "--fpt", "3", "--p-mel-room", "1.0"])
    assert rc == 0
    rows = metrics(tmp_path)
    assert "tts_wav_room_fpt3" in rows[-1]["val"] and "ctc_tts_mel" in rows[-1] and "mel" not in rows[-1]
    # The predictor is still asked for FPT frames (which it predicts: ~0.003);
    # asked for the 3 teacher frames it would pay 0.1 * ln(7/4)^2 = 0.031.
    assert all(r["dur"] < 0.015 for r in rows)
    with pytest.raises(SystemExit):
        main(["--fpt", "0,6", "--out", str(tmp_path)])


def test_batches_are_a_function_of_the_seed(monkeypatch):
    """A fine-tune's batches depend on its seed (seed + step on resume) and
    nothing else, not the clock, so a rerun of the same command draws the
    same channels."""
    import itertools
    import time

    import numpy as np
    from exporter.finetune_asr import Batches

    clock = itertools.count(1_700_000_000, 3600)     # an hour passes between reads
    monkeypatch.setattr(time, "time", lambda: float(next(clock)))

    rng = np.random.default_rng(1)
    cache = [([2, 7 + i, 3], rng.standard_normal(2 * 1600).astype(np.float32) * 0.1, 6) for i in range(6)]

    def first(seed: int):
        return next(iter(Batches(cache, 3, seed, p_harsh=0.5)))

    a, b, c = first(5), first(5), first(6)
    assert all(torch_equal(x, y) for x, y in zip(a, b))
    assert not all(torch_equal(x, y) for x, y in zip(a, c))


def torch_equal(x, y) -> bool:
    import torch
    return x.shape == y.shape and bool(torch.equal(x, y))
