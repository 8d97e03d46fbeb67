"""The receiver's spectral-tilt equaliser (edge_runtime.equalize): its
reference slope matches the shipped TTS, it measures a tilt through noise,
it leaves ordinary windows exactly alone, and a strongly tilted message is
read with it and not without."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from edge_runtime import equalize, mel
from edge_runtime.config import AUDIO
from edge_runtime.preamble import message_offset
from edge_runtime.seqstate import SeqStore
from helpers import feed_all, silence

REPO = Path(__file__).resolve().parents[1]
needs_models = pytest.mark.skipif(not (REPO / "models" / "artoo.json").exists(), reason="models/ not exported")
TEXTS = ["<GOTO> bay 3", "<STOP> go", "hello robot 42", "x7q9 zz", "turn left 90", "<REPORT> battery"]


def tilt(x: np.ndarray, db_per_oct: float) -> np.ndarray:
    from benchmarks.streams import spectral_tilt

    return spectral_tilt(np.asarray(x, np.float32), db_per_oct)


def slope_of(x: np.ndarray, noise: np.ndarray | None = None) -> float | None:
    spec = mel.stft(x)
    return equalize.slope((np.abs(spec) ** 2) @ mel.mel_filterbank().T, equalize.noise_mel(noise))


@pytest.fixture(scope="module")
def tts_windows():
    from edge_runtime import Transmitter
    from edge_runtime.inference import ModelBundle

    bundle = ModelBundle.load(str(REPO / "models"))
    tx = Transmitter(bundle=bundle, sender=5, seq_store=SeqStore(persist=False, start=0))
    off = message_offset()
    return bundle, tx, [tx.synthesize(t)[off:] for t in TEXTS]


@needs_models
def test_reference_slope_is_the_shipped_tts(tts_windows):
    _, _, wins = tts_windows
    s = np.array([slope_of(w) for w in wins])
    assert abs(s.mean() - equalize.REFERENCE_DB_PER_OCT) < 0.5, s
    assert all(equalize.correction(v) == 0.0 for v in s), s


@needs_models
@pytest.mark.parametrize("db", [-6.0, 6.0])
def test_slope_measures_a_tilt_through_noise(tts_windows, db):
    _, _, wins = tts_windows
    rng = np.random.default_rng(0)
    for w in wins[:3]:
        base = slope_of(w)
        y = tilt(w, db)
        noise = 0.3 * np.sqrt(np.mean(y**2)) * rng.standard_normal(len(y) + 3200).astype(np.float32)
        got = slope_of(y + noise[3200:], noise[:3200])   # noise heard before the chirp
        assert got - base == pytest.approx(db, abs=1.0)
        assert np.sign(equalize.correction(got)) == -np.sign(db)


@needs_models
def test_ordinary_windows_are_left_exactly_alone(tts_windows):
    _, _, wins = tts_windows
    for w in wins:
        feats, fix, late = equalize.equalized_logmel(w)
        assert fix == 0.0 and not late
        assert np.array_equal(feats, mel.logmel(w))


@needs_models
@pytest.mark.parametrize("db", [-13.5, 15.0])
def test_a_strongly_tilted_message_is_read_with_the_equaliser(tts_windows, db):
    """An extreme mount at 20 dB white noise. At -13.5 dB/octave the equaliser
    reads all four messages, the receiver alone fewer; at +15 the receiver
    alone reads all four, and the equaliser, which engages, costs nothing.
    Both arms hear the same audio (sequence numbers 0..3 from a fresh store,
    so the result does not depend on which tests ran before).

    (Stage 6 alone read at most 1 of 4 at +-12; stage 7, trained on
    microphone tilts within +-3 dB/octave, 2 at -12 and 3 at +12; stage 8 0
    at -12 but all 4 at +12 and +13, 3 at +14. Stage 14, trained on path
    tilts up to +-8 dB/octave, read all 4 alone at -13, -12 and +14, and 3 at
    -13.5 and at +15 to +18; stage 15 all 4 alone at -13.5 and 1 at -14. The
    default since 2026-12-25 (the co-trained transmitter, its receiver
    fine-tuned on it) reads 2 / 1 / 0 of 4 alone at -13 / -13.5 / -14, where
    the equaliser reads 4 / 4 / 3, and all 4 alone at +15 to +16, with the
    equaliser too; at +16.5 and +17.5 both read 3. At -14.5 and beyond the
    equaliser's 15 dB cap is reached and it no longer reads every message.
    Receiver GS, the default since 2026-12-25 (newest), reads 1 / 2 of 4
    alone at -13.5 / -13, the equaliser 4 / 4; alone all 4 at +14 to +15.5
    and 3 at +16 and +16.5, the equaliser 4 at +14 and +15 and 3 at +15.5
    to +16.5: at +15.5 it costs one message. Over six noise draws at +16,
    GF read 23 and GS 22 of 24 with the equaliser, 20 and 18 without.)"""
    from edge_runtime import Receiver, Transmitter
    from exporter import channel as ch

    bundle = tts_windows[0]
    tx = Transmitter(bundle=bundle, sender=5, seq_store=SeqStore(persist=False, start=0))
    heard = []
    for i, t in enumerate(TEXTS[:4]):
        x = tilt(np.concatenate([silence(0.5), tx.synthesize(t), silence(1.5)]), db)
        noise = ch.colored_noise(len(x), "white", np.random.default_rng(i))
        heard.append((t, (x + noise * np.float32(np.sqrt(ch.active_power(x) / 100.0))).astype(np.float32)))
    got = {}
    for eq in (False, True):
        ok = n_eq = 0
        for t, x in heard:
            rx = Receiver(bundle=bundle, equalize=eq)
            ok += [m.text for m in feed_all(rx, x) if m.valid] == [t]
            n_eq += rx.stats["equalized"]
        got[eq] = (ok, n_eq > 0)
    assert got[True] == (4, True)
    if db < 0:
        assert got[False][0] < 4 and not got[False][1]
    else:
        assert got[False] == (4, False)


# ---------------------------------------------------------------------------- late reverberation
def mel_power(x: np.ndarray) -> np.ndarray:
    return (np.abs(mel.stft(x)) ** 2) @ mel.mel_filterbank().T


def exp_tail(x: np.ndarray, rt60: float, rng) -> np.ndarray:
    """Direct path + a diffuse tail of the direct path's energy (0 dB DRR)."""
    from exporter import channel as ch

    h = ch.exp_rir(rt60, delay_s=0.02, rng=rng)
    y = np.convolve(x, h)[: len(x)]             # a window ends soon after the tokens
    return (y * np.sqrt(np.mean(x**2) / np.mean(y**2))).astype(np.float32)


@needs_models
def test_late_ratio_sees_a_long_tail_and_nothing_else(tts_windows):
    from edge_runtime import dereverb

    _, _, wins = tts_windows
    rng = np.random.default_rng(1)
    for w in wins[:4]:
        assert dereverb.late_ratio(mel_power(w)) < 0.05
        wet = exp_tail(w, 2.5, rng)
        assert dereverb.late_ratio(mel_power(wet)) >= dereverb.LATE_RATIO_GATE
        # stationary noise as loud as the tokens, its floor known from before the chirp
        noise = np.sqrt(np.mean(w**2)) * rng.standard_normal(len(w) + 8000).astype(np.float32)
        assert dereverb.late_ratio(mel_power(w + noise[8000:]), equalize.noise_mel(noise[:8000])) \
            < dereverb.LATE_RATIO_GATE
        _, _, late = equalize.equalized_logmel(wet, equalize.noise_mel(1e-4 * noise[:8000]))
        assert late


def test_suppress_removes_the_late_tail_only():
    from edge_runtime import dereverb

    hop_s = mel.AUDIO.hop / mel.AUDIO.sample_rate
    t = np.arange(300) * hop_s
    direct = np.zeros(300)
    direct[10] = 1.0
    # the exponential tail the suppressor models, after a direct frame
    tail = np.where(t > t[10], (1 - np.exp(-6.91 * 2 * hop_s / dereverb.RT60_S))
                    * np.exp(-6.91 * 2 * (t - t[10]) / dereverb.RT60_S), 0.0)
    m = np.repeat((direct + tail)[:, None], mel.AUDIO.n_mels, axis=1).astype(np.float32)
    out = dereverb.suppress(m)
    late = int(round(dereverb.LATE_AFTER_S / hop_s)) + 11
    assert np.allclose(out[:late - 1], m[:late - 1])             # direct and early: untouched
    assert np.all(out[late:60] <= dereverb.FLOOR * m[late:60] * 1.001)   # the late tail: down to the floor
    assert np.all(out >= dereverb.FLOOR * m - 1e-9)


@needs_models
def test_flip_late_takes_the_other_side_of_the_gate(tts_windows):
    """The receiver's second opinion: the same window with the late-tail
    suppression the gate did not choose (and without the one it chose)."""
    x = tts_windows[2][0]
    noise = np.full(AUDIO.n_mels, 1e-6, np.float32)
    plain, _, late = equalize.equalized_logmel(x, noise)
    other, _, flipped = equalize.equalized_logmel(x, noise, flip_late=True)
    assert flipped is (not late)
    assert not np.allclose(plain, other)
    back, _, _ = equalize.equalized_logmel(x, noise, flip_late=False)
    np.testing.assert_array_equal(back, plain)
