"""edge_runtime.audio_io: files, resampling, device selection, ring buffer, live loopback.

The live test needs the headless loopback (as root: tests/audio_loopback/setup.sh) and
is skipped when it is not running.
"""
from __future__ import annotations

import importlib.abc
import importlib.util
import os
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import soundfile as sf

from edge_runtime import audio_io
from edge_runtime.audio_io import (
    AudioIOError,
    RingBuffer,
    find_device,
    format_device_list,
    list_devices,
    load_wav,
    resample,
    write_wav,
)

REPO = Path(__file__).resolve().parents[1]


def _sine(f, sr, dur, amp=0.5, phase=0.3):
    t = np.arange(int(round(dur * sr))) / sr
    return amp * np.sin(2 * np.pi * f * t + phase)


def _err_db(y, f, sr_out, amp=0.5, phase=0.3, skip_s=0.05):
    ref = _sine(f, sr_out, len(y) / sr_out, amp, phase)[: len(y)]
    k = int(skip_s * sr_out)
    return 20 * np.log10(np.max(np.abs(y[k:-k] - ref[k:-k])) / amp + 1e-300)


# ---------------------------------------------------------------------------------------
# resample / load_wav / write_wav
# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("sr_in", [44100, 48000, 22050, 8000])
@pytest.mark.parametrize("f", [200.0, 1000.0, 3500.0])
def test_resample_sine_accuracy(sr_in, f):
    x = _sine(f, sr_in, 3.0)   # 3 s: several FFT blocks, so block seams are covered
    y = resample(x, sr_in, 16000)
    assert y.dtype == np.float32
    assert len(y) == -(-len(x) * 16000 // sr_in)
    assert _err_db(y, f, 16000) < -80.0


@pytest.mark.parametrize("sr_in", [44100, 48000])
def test_resample_passband_edge_and_stopband(sr_in):
    # 7 kHz (inside the 0.95 x 8 kHz passband) comes through at full level...
    y = resample(_sine(7000.0, sr_in, 1.0), sr_in, 16000)
    assert _err_db(y, 7000.0, 16000) < -80.0
    # ...while 10 kHz (would alias to 6 kHz) and 12 kHz are removed.
    for f in (10000.0, 12000.0):
        y = resample(_sine(f, sr_in, 1.0), sr_in, 16000)
        assert 20 * np.log10(np.max(np.abs(y[800:-800])) / 0.5) < -90.0


def test_resample_identity_empty_and_multichannel():
    x = np.random.default_rng(0).standard_normal(1000).astype(np.float32)
    np.testing.assert_array_equal(resample(x, 16000, 16000), x)
    assert resample(np.zeros(0), 48000, 16000).shape == (0,)
    st = np.stack([_sine(440, 48000, 0.5), _sine(880, 48000, 0.5)], axis=1)
    y = resample(st, 48000, 16000)
    assert y.shape == (8000, 2)
    assert _err_db(y[:, 1], 880, 16000) < -80.0
    with pytest.raises(ValueError):
        resample(x, 0, 16000)


def test_resample_is_fast():
    x = np.random.default_rng(1).standard_normal(60 * 48000).astype(np.float32)
    resample(x[:48000], 48000, 16000)          # warm the plan caches
    best = min(_timed(lambda: resample(x, 48000, 16000)) for _ in range(3))
    assert best < 1.0, f"60 s @ 48 kHz took {best:.2f} s"   # typically ~0.05 s


def _timed(fn):
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


@pytest.mark.parametrize("sr,subtype", [(44100, "PCM_16"), (48000, "PCM_24"), (48000, "FLOAT")])
def test_load_wav_resamples_to_16k(tmp_path, sr, subtype):
    p = tmp_path / f"tone_{sr}_{subtype}.wav"
    sf.write(p, _sine(1000.0, sr, 1.0), sr, subtype=subtype)
    y = load_wav(p)
    assert y.dtype == np.float32 and y.ndim == 1 and len(y) == 16000
    assert _err_db(y, 1000.0, 16000) < (-80.0 if subtype != "PCM_16" else -70.0)


def test_load_wav_stereo_downmix(tmp_path):
    a, b = _sine(500.0, 16000, 0.5), _sine(1500.0, 16000, 0.5, amp=0.25)
    p = tmp_path / "st.wav"
    sf.write(p, np.stack([a, b], axis=1), 16000, subtype="FLOAT")
    np.testing.assert_allclose(load_wav(p), (a + b) / 2, atol=1e-6)
    sf.write(p, np.stack([a, -a], axis=1), 16000, subtype="FLOAT")       # cancels
    assert np.max(np.abs(load_wav(p))) < 1e-6
    p4 = tmp_path / "quad48.wav"                                        # 4 ch, 48 kHz
    sf.write(p4, np.stack([a.repeat(3)] * 4, axis=1)[: 24000], 48000, subtype="FLOAT")
    assert len(load_wav(p4)) == 8000


def test_load_wav_other_rate_argument(tmp_path):
    p = tmp_path / "t.wav"
    sf.write(p, _sine(1000.0, 16000, 1.0), 16000)
    assert len(load_wav(p, sample_rate=8000)) == 8000


def _assert_clean_error(exc_info, path, *words):
    msg = str(exc_info.value)
    assert "\n" not in msg, msg
    assert os.fspath(path) in msg, msg
    for w in words:
        assert w in msg.lower(), msg


def test_load_wav_errors(tmp_path):
    missing = tmp_path / "nope.wav"
    with pytest.raises(AudioIOError) as e:
        load_wav(missing)
    _assert_clean_error(e, missing, "not found")

    with pytest.raises(AudioIOError) as e:
        load_wav(tmp_path)
    _assert_clean_error(e, tmp_path, "directory")

    zero_bytes = tmp_path / "zero.wav"
    zero_bytes.write_bytes(b"")
    with pytest.raises(AudioIOError) as e:
        load_wav(zero_bytes)
    _assert_clean_error(e, zero_bytes, "empty")

    no_frames = tmp_path / "noframes.wav"
    sf.write(no_frames, np.zeros(0, np.float32), 16000)
    assert no_frames.stat().st_size > 0
    with pytest.raises(AudioIOError) as e:
        load_wav(no_frames)
    _assert_clean_error(e, no_frames, "0 frames")

    corrupt = tmp_path / "corrupt.wav"
    corrupt.write_bytes(np.random.default_rng(0).bytes(4096))
    with pytest.raises(AudioIOError) as e:
        load_wav(corrupt)
    _assert_clean_error(e, corrupt, "cannot read")

    bad_header = tmp_path / "badheader.wav"
    bad_header.write_bytes(b"RIFF\x24\x00\x00\x00WAVEfmt \x10\x00\x00\x00" + b"\xff" * 40)
    with pytest.raises(AudioIOError) as e:
        load_wav(bad_header)
    _assert_clean_error(e, bad_header)


def test_write_wav_pcm16_clips(tmp_path):
    p = tmp_path / "out.wav"
    x = np.array([0.0, 0.5, -0.5, 1.0, -1.0, 2.0, -3.0, np.nan, np.inf], np.float32)
    write_wav(p, x, 16000)
    info = sf.info(p)
    assert (info.samplerate, info.channels, info.subtype) == (16000, 1, "PCM_16")
    pcm = sf.read(p, dtype="int16")[0]
    np.testing.assert_array_equal(pcm, [0, 16384, -16384, 32767, -32768, 32767, -32768, 0, 32767])
    y = np.random.default_rng(2).uniform(-0.9, 0.9, 16000).astype(np.float32)
    write_wav(p, y)
    np.testing.assert_allclose(load_wav(p), y, atol=0.5 / 32768 + 1e-9)
    with pytest.raises(AudioIOError) as e:
        write_wav(tmp_path / "no" / "such" / "dir.wav", y)
    assert "\n" not in str(e.value) and "dir.wav" in str(e.value)


# ---------------------------------------------------------------------------------------
# Device selection (sounddevice.query_devices monkeypatched; no audio hardware needed)
# ---------------------------------------------------------------------------------------
FAKE_DEVICES = [
    {"name": "HDA Intel PCH: ALC3246 Analog (hw:0,0)", "hostapi": 0, "max_input_channels": 2,
     "max_output_channels": 2, "default_samplerate": 44100.0},
    {"name": "USB Audio Device: Mic (hw:1,0)", "hostapi": 0, "max_input_channels": 1,
     "max_output_channels": 0, "default_samplerate": 48000.0},
    {"name": "USB Audio Device: Speaker (hw:1,1)", "hostapi": 0, "max_input_channels": 0,
     "max_output_channels": 2, "default_samplerate": 48000.0},
    {"name": "loop_sink", "hostapi": 0, "max_input_channels": 32, "max_output_channels": 32,
     "default_samplerate": 44100.0},
    {"name": "loop_monitor", "hostapi": 0, "max_input_channels": 32, "max_output_channels": 32,
     "default_samplerate": 44100.0},
    {"name": "pulse", "hostapi": 0, "max_input_channels": 32, "max_output_channels": 32,
     "default_samplerate": 44100.0},
    {"name": "default", "hostapi": 0, "max_input_channels": 32, "max_output_channels": 32,
     "default_samplerate": 44100.0},
]
for _i, _d in enumerate(FAKE_DEVICES):
    _d["index"] = _i


class _FakePortAudioError(Exception):
    pass


def _fake_query_devices(device=None, kind=None):
    if kind is not None:
        return dict(FAKE_DEVICES[6])      # "default" is the default in and out
    if device is not None:
        return dict(FAKE_DEVICES[device])
    return [dict(d) for d in FAKE_DEVICES]


@pytest.fixture
def fake_sd(monkeypatch):
    """The real sounddevice module with query_* patched, or a stub if PortAudio is absent."""
    try:
        import sounddevice as sd
    except (OSError, ImportError):
        import types
        sd = types.ModuleType("sounddevice")
        sd.PortAudioError = _FakePortAudioError
        monkeypatch.setitem(sys.modules, "sounddevice", sd)
    monkeypatch.setattr(sd, "query_devices", _fake_query_devices, raising=False)
    monkeypatch.setattr(sd, "query_hostapis", lambda: [{"name": "ALSA"}], raising=False)
    return sd


def test_list_devices_filters_by_kind(fake_sd):
    names_in = [d["name"] for d in list_devices("input")]
    names_out = [d["name"] for d in list_devices("output")]
    assert "USB Audio Device: Speaker (hw:1,1)" not in names_in
    assert "USB Audio Device: Mic (hw:1,0)" not in names_out
    d = list_devices(None)[1]
    assert d == {"index": 1, "name": "USB Audio Device: Mic (hw:1,0)", "hostapi": "ALSA",
                 "max_input_channels": 1, "max_output_channels": 0,
                 "default_samplerate": 48000.0, "default_input": False,
                 "default_output": False}
    text = format_device_list("input")
    assert "* " in text and "USB Audio Device: Mic" in text and "Speaker" not in text
    with pytest.raises(ValueError):
        list_devices("both")


def test_find_device_substring_and_index(fake_sd):
    assert find_device(None, "input") is None
    assert find_device("", "output") is None
    assert find_device("monitor", "input") == 4
    assert find_device("SINK", "output") == 3                 # case-insensitive
    assert find_device("mic", "input") == 1                   # only input devices considered
    assert find_device("usb", "output") == 2                  # the Mic has no outputs
    assert find_device("3", "output") == 3                    # pure integer = index
    assert find_device(5, None) == 5
    assert find_device("pulse", "input") == 5
    assert find_device("default", "input") == 6


def test_find_device_ambiguous_lists_candidates(fake_sd):
    with pytest.raises(AudioIOError) as e:
        find_device("loop", "input")
    msg = str(e.value)
    first, *rest = msg.splitlines()
    assert "matches 2" in first and "'loop'" in first
    assert len(rest) == 2 and "loop_sink" in rest[0] and "loop_monitor" in rest[1]
    with pytest.raises(AudioIOError) as e:
        find_device("usb audio", None)
    assert "matches 2" in str(e.value)


def test_find_device_no_match_and_bad_index(fake_sd):
    with pytest.raises(AudioIOError) as e:
        find_device("bluetooth", "output")
    first, *rest = str(e.value).splitlines()
    assert "no output device" in first and "'bluetooth'" in first
    assert any("Speaker" in line for line in rest) and not any("Mic" in line for line in rest)
    with pytest.raises(AudioIOError) as e:
        find_device("42", "input")
    assert "index 42" in str(e.value).splitlines()[0]
    with pytest.raises(AudioIOError):
        find_device("2", "input")                         # exists, but output-only


class _NoPortAudio(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    """Makes `import sounddevice` fail the way it does without libportaudio2."""

    def find_spec(self, name, path=None, target=None):
        return importlib.util.spec_from_loader(name, self) if name == "sounddevice" else None

    def create_module(self, spec):
        return None

    def exec_module(self, module):
        raise OSError("PortAudio library not found")


def test_missing_portaudio_message(monkeypatch):
    monkeypatch.delitem(sys.modules, "sounddevice", raising=False)
    monkeypatch.setattr(sys, "meta_path", [_NoPortAudio()] + sys.meta_path)
    for call in (lambda: list_devices(), lambda: find_device("x", "input"),
                 lambda: audio_io.play(np.zeros(10), None)):
        with pytest.raises(AudioIOError) as e:
            call()
        assert "apt-get install libportaudio2" in str(e.value)
        assert "\n" not in str(e.value)


def test_file_io_never_imports_sounddevice_torch_or_scipy(tmp_path):
    p = tmp_path / "a.wav"
    sf.write(p, _sine(440.0, 48000, 0.2), 48000)
    code = textwrap.dedent(f"""
        import sys
        sys.modules["sounddevice"] = None      # any import of it would raise ImportError
        from edge_runtime import audio_io
        y = audio_io.load_wav({str(p)!r})
        audio_io.write_wav({str(tmp_path / 'b.wav')!r}, y)
        bad = [m for m in ("torch", "scipy", "sounddevice") if sys.modules.get(m) is not None]
        assert not bad, bad
        print(len(y))
    """)
    r = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True,
                       env={**os.environ, "PYTHONPATH": str(REPO)}, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "3200"


# ---------------------------------------------------------------------------------------
# RingBuffer
# ---------------------------------------------------------------------------------------
def test_ringbuffer_fifo_and_wraparound():
    rb = RingBuffer(8)
    assert rb.read_available().shape == (0,)
    rb.write(np.arange(5))
    np.testing.assert_array_equal(rb.read_available(), np.arange(5))
    rb.write(np.arange(5, 11))                 # wraps around the end of the storage
    assert rb.available == 6
    np.testing.assert_array_equal(rb.read_available(), np.arange(5, 11))
    assert (rb.overflows, rb.dropped) == (0, 0)
    rb.write(np.stack([np.ones(3), 3 * np.ones(3)], axis=1))   # 2-D: channel average
    np.testing.assert_array_equal(rb.read_available(), [2, 2, 2])


def test_ringbuffer_counts_overflows_and_keeps_newest():
    rb = RingBuffer(10)
    rb.write(np.arange(6))
    rb.write(np.arange(6, 12))                 # 2 samples too many: oldest two dropped
    assert (rb.overflows, rb.dropped) == (1, 2)
    np.testing.assert_array_equal(rb.read_available(), np.arange(2, 12))
    rb.write(np.arange(100, 125))              # chunk larger than the ring
    assert (rb.overflows, rb.dropped) == (2, 17)
    np.testing.assert_array_equal(rb.read_available(), np.arange(115, 125))
    rb.write(np.arange(3))
    rb.write(np.arange(3, 13))                 # 3 unread + 10 new: 3 dropped
    assert (rb.overflows, rb.dropped) == (3, 20)
    np.testing.assert_array_equal(rb.read_available(), np.arange(3, 13))
    rb.write(np.arange(4))
    rb.clear()                                 # clearing is not an overflow
    assert rb.available == 0 and rb.overflows == 3
    assert rb.total_written == 6 + 6 + 25 + 3 + 10 + 4


def test_ringbuffer_threaded_producer_consumer():
    rb = RingBuffer(4096)
    n_chunks, chunk = 400, 160
    got = []

    def producer():
        for i in range(n_chunks):
            rb.write(np.arange(i * chunk, (i + 1) * chunk, dtype=np.float32))
            if i % 50 == 0:
                time.sleep(0.001)

    t = threading.Thread(target=producer)
    t.start()
    while t.is_alive() or rb.available:
        rb.wait(1, timeout=0.05)
        got.append(rb.read_available())
    t.join()
    out = np.concatenate(got)
    if rb.overflows == 0:                      # consumer kept up: exact, in order
        np.testing.assert_array_equal(out, np.arange(n_chunks * chunk))
    else:                                      # otherwise in order, and the count adds up
        assert np.all(np.diff(out) > 0) and len(out) + rb.dropped == n_chunks * chunk
    assert rb.wait(1, timeout=0.01) is False


# ---------------------------------------------------------------------------------------
# Microphone: reopen, backoff, stall, overflow accounting (fake streams, no PortAudio)
# ---------------------------------------------------------------------------------------
class FakeInput:
    """Writes `audio` into the ring in 1600-sample blocks at ~10x real time,
    then stops (active -> False, as after a PortAudio error), keeps sending
    silence (`after="silence"`), or goes quiet while staying active
    (`after="stall"`). `overflow_at`: report a device input overflow there."""

    def __init__(self, ring, audio, after="die", overflow_at=None):
        self.ring, self.audio, self.after, self.overflow_at = ring, audio, after, overflow_at
        self.active = False
        self.closed = False
        self._halt = threading.Event()

    def start(self):
        self.active = True
        threading.Thread(target=self._run, daemon=True).start()

    def _run(self):
        pos = 0
        while not self._halt.is_set():
            if pos < len(self.audio):
                if self.overflow_at is not None and pos <= self.overflow_at < pos + 1600:
                    self.ring.note_input_overflow()
                self.ring.write(self.audio[pos: pos + 1600])
                pos += 1600
            elif self.after == "die":
                self.active = False
                return
            elif self.after == "silence":
                self.ring.write(np.zeros(1600, np.float32))
            time.sleep(0.01)

    def abort(self):
        self._halt.set()
        self.active = False

    def close(self):
        self.abort()
        self.closed = True


def _collect(mic, until, timeout=10.0):
    """Events of `mic` (chunks concatenated between Gaps) until `until(events)`."""
    events, audio = [], []
    deadline = time.monotonic() + timeout
    for x in mic:
        if isinstance(x, audio_io.Gap):
            if audio:
                events.append(np.concatenate(audio))
                audio = []
            events.append(x)
        else:
            audio.append(x)
        if until(events, audio) or time.monotonic() > deadline:
            mic.close()
    if audio:
        events.append(np.concatenate(audio))
    return events


def test_microphone_reopens_with_growing_backoff_and_reports_the_gap(monkeypatch):
    monkeypatch.setattr(audio_io.Microphone, "BACKOFF_MIN_S", 0.1)
    a1 = np.arange(8000, dtype=np.float32) / 8000
    a2 = -np.arange(4800, dtype=np.float32) / 4800
    opens = []

    def open_stream(device, ring):
        assert device == "usb"
        opens.append(time.monotonic())
        if len(opens) == 1:
            return FakeInput(ring, a1)
        if len(opens) in (2, 3):
            raise AudioIOError("no input device name contains 'usb'")
        return FakeInput(ring, a2, after="silence")

    mic = audio_io.Microphone("usb", 16000, 0.1, open_stream=open_stream)
    ev = _collect(mic, lambda e, a: len(e) >= 3 and sum(map(len, a)) >= len(a2))
    assert len(opens) == 4
    gaps = np.diff(opens)                      # backoff grows: 0.1, 0.2, 0.4 s
    assert gaps[0] >= 0.09 and gaps[1] >= 0.18 and gaps[2] >= 0.38 and gaps[2] > gaps[1]
    assert isinstance(ev[0], np.ndarray) and isinstance(ev[3], np.ndarray)
    np.testing.assert_array_equal(ev[0], a1)             # everything before the loss, in order
    assert ev[1] == audio_io.Gap(0, overflow=False, lost=True)
    np.testing.assert_array_equal(ev[3][: len(a2)], a2)   # the new stream from its start
    # the time the device was gone: from its last sample to the reopen
    gone = [x for x in ev if isinstance(x, audio_io.Gap) and not x.lost]
    assert len(gone) == 1 and not gone[0].overflow
    assert 0.6 * 16000 <= gone[0].n_samples <= 3.0 * 16000, gone[0]
    assert mic.dropped == 0 and mic.input_overflows == 0


def test_microphone_stall_is_a_lost_device(monkeypatch):
    monkeypatch.setattr(audio_io.Microphone, "BACKOFF_MIN_S", 0.05)
    monkeypatch.setattr(audio_io.Microphone, "STALL_S", 0.4)
    streams = []

    def open_stream(device, ring):
        streams.append(FakeInput(ring, np.ones(3200, np.float32),
                                 after="stall" if not streams else "silence"))
        return streams[-1]

    mic = audio_io.Microphone(None, 16000, 0.1, open_stream=open_stream)
    t0 = time.monotonic()
    ev = _collect(mic, lambda e, a: len(streams) == 2 and sum(map(len, a)) >= 3200)
    gaps = [x for x in ev if isinstance(x, audio_io.Gap)]
    assert gaps[0].lost and not gaps[1].lost and gaps[1].n_samples >= 0.4 * 16000
    assert streams[0].closed and streams[0].active is False    # the stalled stream was closed
    assert time.monotonic() - t0 < 5


def test_microphone_counts_overflows_and_reports_dropped_audio():
    ring_holder = {}

    def open_stream(device, ring):
        ring_holder["ring"] = ring
        return FakeInput(ring, np.ones(16000, np.float32), after="silence", overflow_at=4800)

    mic = audio_io.Microphone(None, 16000, 0.1, open_stream=open_stream, ring_s=0.5)
    it = iter(mic)
    first = next(it)
    assert isinstance(first, np.ndarray)
    time.sleep(1.0)                            # decoding falls behind by 1 s > the 0.5 s ring
    ev = []
    for x in it:
        ev.append(x)
        if isinstance(x, audio_io.Gap):
            break
    gap = ev[-1]
    assert gap.overflow and not gap.lost
    assert gap.n_samples == mic.dropped == ring_holder["ring"].dropped > 0
    assert mic.input_overflows == 1
    mic.close()
    assert all(isinstance(x, np.ndarray) for x in it)


def test_microphone_default_opener_rescans_before_a_reopen(monkeypatch):
    """The first open uses PortAudio's list as it is; every retry re-scans
    (refresh_devices) before resolving the device name again."""
    calls = []
    monkeypatch.setattr(audio_io.Microphone, "BACKOFF_MIN_S", 0.01)
    monkeypatch.setattr(audio_io, "refresh_devices", lambda: calls.append("refresh"))

    def find_device(query, kind=None):
        calls.append(("find", query, kind))
        if calls.count(("find", query, kind)) < 3:
            raise AudioIOError("no input device name contains 'usb'")
        return 7

    def open_input_stream(idx, sr, blocksize=0, ring=None):
        calls.append(("open", idx, sr, blocksize))
        return FakeInput(ring, np.ones(1600, np.float32), after="silence")

    monkeypatch.setattr(audio_io, "find_device", find_device)
    monkeypatch.setattr(audio_io, "open_input_stream", open_input_stream)
    with audio_io.Microphone("usb", 16000, 0.1) as mic:
        assert isinstance(next(iter(mic)), np.ndarray)
    assert calls == [("find", "usb", "input"), "refresh", ("find", "usb", "input"), "refresh",
                     ("find", "usb", "input"), ("open", 7, 16000, 1600)]
    calls.clear()
    with audio_io.Microphone("usb", 16000, 0.1, refresh=False) as mic:   # another stream open
        next(iter(mic))
    assert "refresh" not in calls


def test_microphone_close_ends_the_iteration_promptly_and_yields_the_rest():
    stream = {}

    def failing(device, ring):
        raise AudioIOError("no input device")

    mic = audio_io.Microphone(None, 16000, 0.1, open_stream=failing)
    threading.Timer(0.3, mic.close).start()    # during the backoff wait
    t0 = time.monotonic()
    assert list(mic) == []
    assert time.monotonic() - t0 < 1.0

    def open_stream(device, ring):
        stream["s"] = FakeInput(ring, np.zeros(0, np.float32), after="stall")
        return stream["s"]

    mic = audio_io.Microphone(None, 16000, 0.1, open_stream=open_stream)
    it = iter(mic)
    threading.Timer(0.3, lambda: (mic.ring.write(np.full(100, 0.5, np.float32)),
                                  mic.close())).start()
    rest = list(it)
    assert stream["s"].closed
    assert sum(len(x) for x in rest) == 100 and all(isinstance(x, np.ndarray) for x in rest)


# ---------------------------------------------------------------------------------------
# Live: headless PulseAudio loopback (tests/audio_loopback/setup.sh)
# ---------------------------------------------------------------------------------------
PLAYER = """
import sys
from edge_runtime.audio_io import find_device, load_wav, play
wav = load_wav(sys.argv[1])
print("underflows", play(wav, find_device("sink", "output"), 16000, volume=float(sys.argv[2])))
"""


def live_tone(f: float, dur: float, sr: int = 16000) -> np.ndarray:
    t = np.arange(int(sr * dur)) / sr
    tone = np.sin(2 * np.pi * f * t).astype(np.float32)
    ramp = np.linspace(0, 1, 80, dtype=np.float32)      # 5 ms fades
    tone[:80] *= ramp
    tone[-80:] *= ramp[::-1]
    return tone


@pytest.mark.live
def test_live_loopback_tone_between_processes(tmp_path, loopback):
    """A subprocess plays a tone on the device matching "sink"; this process records it
    on the device matching "monitor" and must get it back sample for sample."""
    loopback()
    sr, f, dur, volume = 16000, 1000.0, 0.6, 0.5
    wav_path = tmp_path / "tone.wav"
    write_wav(wav_path, live_tone(f, dur, sr), sr)
    ring = RingBuffer(sr * 20)
    dev_in = find_device("monitor", "input")
    stream = audio_io.open_input_stream(dev_in, sr, 320, ring)
    with stream:
        # A monitor source may take ~2 s to deliver its first block: wait for it.
        assert ring.wait(1, timeout=5.0), "no audio callback from the monitor within 5 s"
        time.sleep(0.2)
        ring.clear()
        r = subprocess.run([sys.executable, "-c", PLAYER, str(wav_path), str(volume)],
                           cwd=REPO, capture_output=True, text=True, timeout=60,
                           env={**os.environ, "PYTHONPATH": str(REPO)})
        assert r.returncode == 0, r.stderr
        time.sleep(0.5)                        # let the tail reach the monitor
        rec = ring.read_available()
    assert rec.size > int(0.8 * sr), rec.size
    assert ring.overflows == 0

    ref = volume * load_wav(wav_path)
    assert np.max(np.abs(rec)) > 0.4, f"nothing recorded (max |x| = {np.max(np.abs(rec)):.2e})"
    lag = int(np.argmax(np.correlate(rec, ref, "valid")))
    got = rec[lag: lag + len(ref)]
    # the whole tone, start to end, arrives intact (null sink = unity gain, s16 storage)
    err = np.abs(got - ref)
    assert err.max() < 2e-3, f"max error {err.max():.3g} at sample {int(err.argmax())}"
    # nothing but silence around it
    assert np.max(np.abs(rec[:lag]), initial=0.0) < 1e-3
    assert np.max(np.abs(rec[lag + len(ref):]), initial=0.0) < 1e-3
    spec = np.abs(np.fft.rfft(got * np.hanning(len(got)), 8 * sr))
    assert abs(np.argmax(spec) / 8 - f) < 2.0
