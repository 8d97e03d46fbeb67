"""The shared numpy core: vocabulary, PS, mel front end, Griffin-Lim."""
import numpy as np
import pytest

from edge_runtime import griffinlim, mel, synth, vocab
from edge_runtime.config import AUDIO


def test_vocab_layout_matches_reference():
    assert vocab.TOKENS[0] == "<blank>" and vocab.TOKENS[4] == " "
    assert vocab.TOKENS[6] == "a" and vocab.TOKENS[31] == "z"
    assert vocab.TOKENS[32] == "0" and vocab.TOKENS[41] == "9"
    assert vocab.TOKENS[42:58] == list(".,!?-:;'\"()/@#_+")
    assert vocab.TOKENS[58] == "<R0>" and vocab.TOKENS[83] == "<R25>"
    assert vocab.TOKENS[84] == "<STOP>" and vocab.TOKENS[108] == "<ACK>" and vocab.TOKENS[127] == "<ERROR>"


@pytest.mark.parametrize("text", ["<STOP> go", "hello, world! 123", "<GOTO> bay 3; <ACK>", "<R7><R25> x", "a-b_c+d#e@f/g(h)i'j\"k"])
def test_vocab_round_trip(text):
    ids = vocab.encode(text)
    assert vocab.decode(ids) == text
    assert vocab.encode(vocab.decode(ids)) == ids


def test_vocab_case_folding_and_commands():
    assert vocab.encode("<stop> GO") == vocab.encode("<STOP> go")
    assert vocab.encode("<STOP>")[0] == 84 and len(vocab.encode("<STOP><GO>")) == 2
    assert vocab.encode("Café") == vocab.encode("cafe")  # accents transliterated
    assert vocab.encode("a   b") == [6, 4, 7]  # whitespace runs fold to one space
    with pytest.raises(vocab.VocabError, match="'€'"):
        vocab.encode("pay 5€")
    assert vocab.UNK in vocab.encode("pay 5€", strict=False)


def test_ctc_greedy_collapse():
    assert vocab.ctc_greedy([0, 6, 6, 0, 6, 7, 7, 0]) == [6, 6, 7]


def test_ps_deterministic_and_distinct():
    ids = vocab.encode("<STOP> go 42")
    a, b = synth.synthesize(ids), synth.synthesize(ids)
    assert a.dtype == np.float32 and len(a) == len(ids) * AUDIO.chip_samples
    assert np.array_equal(a, b)
    assert np.max(np.abs(a)) <= 0.9 + 1e-6
    plan = synth.frequency_plan()
    centers = mel.mel_centers_hz()
    bins = {tuple(sorted(int(np.argmin(abs(centers - f))) for f in row)) for row in plan[2:]}
    assert len(bins) == vocab.VOCAB_SIZE - 2  # every speakable token lights a distinct set of mel bins
    for tid in range(vocab.FIRST_COMMAND, vocab.VOCAB_SIZE):  # the paper's golden-ratio first tone
        i = tid - vocab.FIRST_COMMAND
        assert plan[tid, 0] == pytest.approx(300 + (i * synth.PHI * 83) % 3500)


def test_mel_shapes_and_filterbank():
    fb = mel.mel_filterbank()
    assert fb.shape == (40, 257) and np.all(fb >= 0)
    wav = np.random.default_rng(0).standard_normal(16000).astype(np.float32)
    m = mel.logmel(wav)
    assert m.shape == (101, 40) and m.dtype == np.float32 and np.all(m >= 0)


@pytest.mark.parametrize("text", ["<SCAN> zone a", "hello world 123", "abcdefghijklmnopqrstuvwxyz"])
def test_griffin_lim_round_trip_keeps_the_mel(text):
    ids = vocab.encode(text)
    m = mel.logmel(synth.synthesize(ids))
    wav = griffinlim.vocode(m)
    assert len(wav) == (len(m) - 1) * AUDIO.hop
    back = mel.logmel(wav)[: len(m)]
    # pinv(F_mel) smears energy into neighbouring bins (a neighbour of the
    # loudest tone can edge past the third one by a few hundredths), but each
    # chip's three tones keep their level through vocoding: within 0.75 log
    # units (measured worst case 0.57 at 8 iterations, 0.71 at 4, 0.29 at 32).
    for k in range(len(ids)):
        f = 6 * k + 3
        top3 = np.argsort(m[f])[-3:]
        assert np.abs(back[f][top3] - m[f][top3]).max() < 0.75, k


def test_istft_inverts_stft():
    wav = np.random.default_rng(1).standard_normal(8000).astype(np.float32)
    spec = mel.stft(wav)
    back = griffinlim.istft(spec)
    n = len(back)
    assert np.max(np.abs(back[600 : n - 600] - wav[600 : n - 600])) < 1e-4
