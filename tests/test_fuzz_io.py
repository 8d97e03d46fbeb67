"""Property tests (hypothesis) for the runtime's inputs from the outside world:

* the tokenizer (``edge_runtime.vocab.encode``) on arbitrary unicode: strict mode
  returns valid payload ids or raises the documented VocabError, nothing else;
  ``strict=False`` never raises; ids are always valid; decode/encode round-trips;
* the WAV loader (``edge_runtime.audio_io.load_wav``) on arbitrary bytes and on
  mangled RIFF/WAVE headers: returns finite float32 mono or raises AudioIOError,
  nothing else;
* the streaming Receiver fed garbage chunks (NaN, inf, huge, denormal, DC,
  clicks, random lengths and shapes, chirps followed by garbage): never crashes,
  never reports a valid message. With the real models when they are installed;
  a garbage-emitting ASR stand-in otherwise (always).

Framing fuzz is in tests/test_framing_fuzz.py.
"""
from __future__ import annotations

import os
import struct
import tempfile
import unicodedata
import warnings

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from edge_runtime import preamble, synth, vocab
from edge_runtime.audio_io import AudioIOError, load_wav
from edge_runtime.config import AUDIO
from edge_runtime.inference import resolve_models_dir
from edge_runtime.receiver import Receiver

SR = AUDIO.sample_rate


def _settings(n: int) -> settings:
    return settings(max_examples=n, deadline=None, database=None, derandomize=True,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                           HealthCheck.filter_too_much])


# ------------------------------------------------------------------------------ tokenizer
VOCAB_CHARS = [t for t in vocab.TOKENS[vocab.SPACE:] if t != "<unk>"]
# Text built from pieces that exercise the tokenizer's branches: vocabulary
# tokens, bracket fragments, case and accents, whitespace, arbitrary unicode.
PIECES = st.one_of(
    st.sampled_from(VOCAB_CHARS),
    st.sampled_from(["<", ">", "<<", "<>", "<stop", "STOP>", "<r99>", "<R25>", "<Stop>", "<unk>",
                     "<sos>", "<blank>", "\t", "\n", "\u00a0", "\u3000", "\u200b"]),
    st.sampled_from(["é", "Å", "ß", "ﬀ", "İ", "Ω", "€", "ǅ", "①", "ｆ", "\u0301", "\u0000", "\ufeff"]),
    st.text(max_size=3),
)
TEXT = st.one_of(st.text(max_size=80), st.lists(PIECES, max_size=30).map("".join))
PAYLOAD_OK = frozenset(range(vocab.SPACE, vocab.VOCAB_SIZE)) - {vocab.UNK}


def _folds_to_space(ch: str) -> bool:
    """Spacing diacritics (U+00A8 ¨, U+00AF ¯, U+00B4 ´, U+02DC ˜, ... 52 in all)
    are not whitespace but NFKD-decompose to a space + combining mark."""
    return not ch.isspace() and " " in unicodedata.normalize("NFKD", ch.casefold())


def _check_ids(ids: list[int], allow_unk: bool, text: str) -> None:
    assert isinstance(ids, list) and all(type(i) is int for i in ids)
    allowed = PAYLOAD_OK | ({vocab.UNK} if allow_unk else set())
    assert all(i in allowed for i in ids), ids
    assert not ids or ids[-1] != vocab.SPACE
    if not any(_folds_to_space(c) for c in text):   # see test_spacing_diacritics_*
        # whitespace runs collapse to one space, none at either end
        assert not ids or ids[0] != vocab.SPACE
        assert all(not (a == b == vocab.SPACE) for a, b in zip(ids, ids[1:]))


@_settings(600)
@given(TEXT)
def test_encode_strict_returns_valid_ids_or_vocab_error(text):
    try:
        ids = vocab.encode(text)
    except vocab.VocabError as e:
        assert str(e).startswith(("characters outside the Artoo vocabulary: ",
                                  "unknown command"))
        assert "\n" not in str(e).replace("'\\n'", "")
        with pytest.raises(vocab.VocabError):   # deterministic
            vocab.encode(text)
        return
    _check_ids(ids, allow_unk=False, text=text)


@_settings(600)
@given(TEXT)
def test_encode_lenient_never_raises_and_agrees_with_strict(text):
    ids = vocab.encode(text, strict=False)
    _check_ids(ids, allow_unk=True, text=text)
    if vocab.UNK in ids:
        with pytest.raises(vocab.VocabError):
            vocab.encode(text)
    else:
        assert vocab.encode(text) == ids


@pytest.mark.parametrize("text", ["\u00af0", "a \u00b4b", "a\u00a8\u00a8b"])
def test_spacing_diacritics_are_refused_not_spoken_as_spaces(text):
    """Found by fuzzing: '¯0' used to encode as [' ', '0'] (a leading space)."""
    with pytest.raises(vocab.VocabError):
        vocab.encode(text)
    ids = vocab.encode(text, strict=False)
    assert vocab.UNK in ids and (not ids or ids[0] != vocab.SPACE)
    assert all(not (a == b == vocab.SPACE) for a, b in zip(ids, ids[1:]))


@_settings(400)
@given(st.lists(st.sampled_from(sorted(PAYLOAD_OK)), max_size=60))
def test_decode_encode_round_trip(ids):
    # normal form of a payload: no leading/trailing/double spaces
    norm: list[int] = []
    for i in ids:
        if i == vocab.SPACE and (not norm or norm[-1] == vocab.SPACE):
            continue
        norm.append(i)
    while norm and norm[-1] == vocab.SPACE:
        norm.pop()
    assert vocab.encode(vocab.decode(norm)) == norm


@_settings(300)
@given(st.text(alphabet="abcdefghijklmnopqrstuvwxyz0123456789 .,!?", max_size=40),
       st.lists(st.integers(0, 40), max_size=6), st.sampled_from(["\u0301", "\u0308", "\u030a", "\u0327"]))
def test_encode_ignores_case_and_accents(text, where, mark):
    """Upper case and combining accents (NFKD-stripped) never change the ids."""
    accented = list(text.upper())
    for w in sorted(where, reverse=True):
        accented.insert(min(w, len(accented)), mark)
    assert vocab.encode("".join(accented)) == vocab.encode(text)
    assert vocab.encode(unicodedata.normalize("NFC", "".join(accented))) == vocab.encode(text)


# ------------------------------------------------------------------------------ WAV loader
@pytest.fixture(scope="module")
def wav_dir():
    with tempfile.TemporaryDirectory(prefix="artoo-fuzz-") as d:
        yield d


_counter = [0]


def _load(wav_dir: str, data: bytes) -> None:
    _counter[0] += 1
    path = os.path.join(wav_dir, f"f{_counter[0] % 8}.wav")
    with open(path, "wb") as f:
        f.write(data)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            x = load_wav(path)
    except AudioIOError as e:
        msg = str(e)
        assert msg and "\n" not in msg and path in msg, msg
        return
    assert isinstance(x, np.ndarray) and x.dtype == np.float32 and x.ndim == 1 and x.size > 0
    assert np.all(np.isfinite(x))


@_settings(400)
@given(st.binary(max_size=4096))
def test_load_wav_random_bytes(wav_dir, data):
    _load(wav_dir, data)


def riff(fmt_tag: int, channels: int, rate: int, bits: int, body: bytes, *, byte_rate: int | None = None,
         block_align: int | None = None, riff_size: int | None = None, data_size: int | None = None,
         fmt_size: int = 16, extra: bytes = b"", chunks: bytes = b"") -> bytes:
    ba = block_align if block_align is not None else (channels * bits // 8) & 0xFFFF
    br = byte_rate if byte_rate is not None else (rate * ba) & 0xFFFFFFFF
    fmt = struct.pack("<HHIIHH", fmt_tag & 0xFFFF, channels & 0xFFFF, rate & 0xFFFFFFFF, br, ba, bits & 0xFFFF)
    fmt = (fmt + extra)[:fmt_size].ljust(fmt_size, b"\0")
    data = b"data" + struct.pack("<I", (len(body) if data_size is None else data_size) & 0xFFFFFFFF) + body
    payload = b"WAVE" + b"fmt " + struct.pack("<I", fmt_size) + fmt + chunks + data
    size = len(payload) if riff_size is None else riff_size
    return b"RIFF" + struct.pack("<I", size & 0xFFFFFFFF) + payload


# Sample rates a header may claim: common ones, anything load_wav accepts
# (audio_io.MIN_RATE..MAX_RATE), and any 32-bit value (refused with AudioIOError
# outside that range; see test_load_wav_absurd_sample_rate).
RATES = st.one_of(st.sampled_from([8000, 11025, 16000, 22050, 44100, 48000, 96000, 192000]),
                  st.integers(1_000, 768_000), st.integers(0, 2**32 - 1))


def _mostly(common, rare):
    """`common` three times out of four (hypothesis picks one_of branches evenly)."""
    return st.one_of(common, common, common, rare)


HEADERS = st.builds(
    riff,
    fmt_tag=_mostly(st.sampled_from([1, 3, 0xFFFE]), st.one_of(st.sampled_from([2, 6, 7, 0x11, 0x55]),
                                                              st.integers(0, 0xFFFF))),
    channels=_mostly(st.integers(1, 2), st.one_of(st.integers(0, 8), st.integers(0, 0xFFFF))),
    rate=RATES,
    bits=_mostly(st.sampled_from([8, 16, 24, 32]), st.one_of(st.sampled_from([0, 4, 12, 64]),
                                                             st.integers(0, 0xFFFF))),
    body=st.binary(max_size=2048),
    byte_rate=_mostly(st.none(), st.integers(0, 2**32 - 1)),
    block_align=_mostly(st.none(), st.integers(0, 0xFFFF)),
    riff_size=_mostly(st.none(), st.integers(0, 2**32 - 1)),
    data_size=_mostly(st.none(), st.integers(0, 2**32 - 1)),
    fmt_size=_mostly(st.just(16), st.sampled_from([14, 18, 40])),
    extra=st.binary(max_size=24),
    chunks=_mostly(st.just(b""), st.binary(max_size=32).map(
        lambda b: b"LIST" + struct.pack("<I", len(b)) + b + b"\0" * (len(b) % 2))),
)
CUTS = _mostly(st.just(0), st.integers(1, 4096))


@_settings(400)
@given(HEADERS, CUTS, _mostly(st.just(b""), st.binary(max_size=16)))
def test_load_wav_mangled_headers(wav_dir, data, cut, junk):
    """Well-formed-looking RIFF/WAVE files with arbitrary fields, truncated or
    with junk appended."""
    _load(wav_dir, (data[: max(12, len(data) - cut)] if cut else data) + junk)


def test_load_wav_absurd_sample_rate(wav_dir):
    """Found by fuzzing: a 2 kB WAV whose header claims 2**31-1 Hz used to
    end in MemoryError; now it is a one-line AudioIOError."""
    body = bytes(range(256)) * 8
    path = os.path.join(wav_dir, "absurd.wav")
    with open(path, "wb") as f:
        f.write(riff(1, 1, 2**31 - 1, 16, body))
    with pytest.raises(AudioIOError, match="unsupported sample rate"):
        load_wav(path)


# ------------------------------------------------------------------------------ receiver
FLOATS = st.floats(allow_nan=True, allow_infinity=True, width=32)
SPECIAL = st.sampled_from([0.0, -0.0, 1.0, -1.0, 1e-38, 1e-45, 3e38, -3e38, np.nan, np.inf, -np.inf, 0.5])


@st.composite
def garbage_chunk(draw) -> np.ndarray:
    n = draw(st.one_of(st.integers(0, 64), st.integers(0, 4000), st.sampled_from([1600, 8000, 16000, 40000])))
    kind = draw(st.sampled_from(["floats", "special", "gauss", "uniform", "dc", "clicks", "square",
                                 "tokens", "chirp", "chirp+gauss", "stereo"]))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    if kind == "floats":
        return np.array(draw(st.lists(FLOATS, min_size=min(n, 64), max_size=min(n, 64))), np.float32)
    if kind == "special":
        return np.full(n, draw(SPECIAL), np.float32)
    if kind == "gauss":
        return (rng.standard_normal(n) * draw(st.sampled_from([1e-6, 0.01, 0.3, 1.0, 100.0, 1e30]))).astype(np.float32)
    if kind == "uniform":
        return rng.uniform(-1, 1, n).astype(np.float32)
    if kind == "dc":
        return np.full(n, draw(st.floats(-2, 2)), np.float32)
    if kind == "clicks":
        x = np.zeros(n, np.float32)
        if n:
            x[rng.integers(0, n, size=max(1, n // 500))] = 1.0
        return x
    if kind == "square":
        per = draw(st.integers(2, 400))
        return np.where((np.arange(n) // per) % 2 == 0, 0.9, -0.9).astype(np.float32)
    if kind == "tokens":   # procedural-synth chips of random token ids: token-like audio
        return synth.synthesize(rng.integers(0, vocab.VOCAB_SIZE, size=max(1, n // 960))) * 0.9
    if kind.startswith("chirp"):  # a real preamble, then garbage in the token slot
        c = preamble.message_offset()
        x = np.zeros(c + max(n, SR // 2), np.float32)
        x[int(0.1 * SR): int(0.1 * SR) + len(preamble.chirp())] = preamble.chirp()
        tail = rng.standard_normal(len(x) - c) * 0.3
        if kind == "chirp":
            tail = synth.synthesize(rng.integers(4, vocab.VOCAB_SIZE, size=len(tail) // 960 + 1))[: len(tail)]
        x[c:] = tail
        return x
    # stereo: (n, channels)
    ch = draw(st.integers(0, 3))
    return rng.standard_normal((n, ch)).astype(np.float32)


def _feed_garbage(rx: Receiver, chunks: list[np.ndarray]) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        msgs = []
        for c in chunks:
            msgs += rx.feed(c)
        msgs += rx.flush()
    assert not [m for m in msgs if m.valid], [m.text for m in msgs if m.valid]
    for m in msgs:
        assert isinstance(m.text, str) and np.isfinite(m.start_s) and np.isfinite(m.confidence)
    assert rx.buffered_samples <= rx.capacity + SR


class GarbageASR:
    """An ASR stand-in that emits garbage: random logits, NaNs, wrong shapes,
    token runs with SOS/EOS in them, or raises. (TTS: the synthesizer's mel.)"""

    def __init__(self, seed: int) -> None:
        self.rng = np.random.default_rng(seed)

    def tts_mel(self, ids, length_scale=1.0):
        from edge_runtime.mel import logmel, normalize_rms

        return logmel(normalize_rms(synth.synthesize(list(ids))))

    def asr_logits(self, mel):
        t = max(1, (np.asarray(mel).shape[0] - 1) // 4 + 1)
        r = self.rng.integers(0, 7)
        if r == 0:
            return self.rng.standard_normal((t, vocab.VOCAB_SIZE)).astype(np.float32) * 10
        if r == 1:
            return np.full((t, vocab.VOCAB_SIZE), np.nan, np.float32)
        if r == 2:
            return np.zeros((0, vocab.VOCAB_SIZE), np.float32)
        if r == 3:
            return np.zeros((t, 7), np.float32)
        if r == 4:
            raise RuntimeError("model failure")
        # a confident path: SOS, random digits/tokens, EOS
        path = [vocab.SOS] + list(self.rng.integers(4, vocab.VOCAB_SIZE, size=self.rng.integers(4, 50))) + [vocab.EOS]
        out = np.full((max(t, 2 * len(path)), vocab.VOCAB_SIZE), -20.0, np.float32)
        out[:, vocab.BLANK] = 0.0
        for k, tok in enumerate(path):
            out[2 * k, tok] = 5.0
        return out[:t] if r == 5 else out


@_settings(60)
@given(st.lists(garbage_chunk(), min_size=1, max_size=12), st.integers(0, 2**16),
       st.sampled_from([SR, 8000, 44100, 48000]))
def test_receiver_garbage_stand_in(chunks, seed, rate):
    _feed_garbage(Receiver(bundle=GarbageASR(seed), sample_rate=rate), chunks)


def _have_models() -> bool:
    return (resolve_models_dir() / "artoo.json").is_file()


@pytest.fixture(scope="module")
def model_bundle():
    if not _have_models():
        pytest.skip(f"no exported models in {resolve_models_dir()} (run artoo-export)")
    from edge_runtime.inference import ModelBundle

    return ModelBundle.load(threads=1)


@_settings(80)
@given(chunks=st.lists(garbage_chunk(), min_size=1, max_size=10),
       rate=st.sampled_from([SR, SR, 48000]))
def test_receiver_garbage_real_models(model_bundle, chunks, rate):
    _feed_garbage(Receiver(bundle=model_bundle, sample_rate=rate), chunks)
