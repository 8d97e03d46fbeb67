"""Audio files and sound devices for the edge runtime (numpy + soundfile + sounddevice).

Files
    load_wav(path, sample_rate)   any rate / channel count / subtype -> float32 mono
    write_wav(path, wav, sample_rate)   16-bit PCM, clipped to [-1, 1]
    resample(x, sr_in, sr_out)    band-limited, numpy only (no scipy)

Devices (PortAudio via sounddevice, imported lazily so that file-only use, e.g.
``--input FILE``, works on a machine without PortAudio)
    list_devices(kind) / format_device_list(kind) / find_device(query, kind)
    RingBuffer + open_input_stream(...)   streaming capture for the receiver
    Microphone(device)            live input that reopens a lost device: chunks and Gap events
    play(wav, device, sample_rate, volume)   blocking playback via an OutputStream

Every user-facing failure is an AudioIOError with a short message (one line, or one
line plus an indented device list) that names the file or device; callers print
``str(err)`` instead of a traceback.
"""
from __future__ import annotations

import logging
import math
import os
import stat
import threading
import time
from functools import lru_cache
from typing import Any, Iterator

import numpy as np
import soundfile as sf

from .audio_diagnosis import explain, native_stderr
from .config import AUDIO
from .errors import one_line

log = logging.getLogger("artoo.audio")

__all__ = [
    "AudioIOError",
    "load_wav",
    "write_wav",
    "resample",
    "list_devices",
    "find_device",
    "format_device_list",
    "RingBuffer",
    "open_input_stream",
    "refresh_devices",
    "Microphone",
    "Gap",
    "play",
    "PLAY_LEAD_S",
    "PLAY_TAIL_S",
]

# Silence appended by play(): PortAudio (ALSA/pulse) drops the last ~30 ms of a stream.
PLAY_TAIL_S = 0.15
# Silence prepended by play(): PulseAudio drops the first ~10-20 ms of every new
# playback stream (measured on the loopback with PortAudio, aplay and pacat alike).
PLAY_LEAD_S = 0.03


class AudioIOError(Exception):
    """A user-facing audio file or device error; ``str(err)`` is meant to be printed."""


# ----------------------------------------------------------------------------------------
# Resampling
# ----------------------------------------------------------------------------------------
# FFT-based, processed in overlapping blocks ("overlap-save"):
#   * each block of the (zero-padded) input, with `margin` extra samples on both sides,
#     is low-pass filtered in the frequency domain by a Kaiser-windowed sinc FIR h
#     (stopband attenuation _ATTEN_DB) and its spectrum is truncated / zero-extended to
#     the output length, which evaluates the band-limited signal at the output instants;
#   * only the block's centre is kept. The margin covers h's half length plus a guard for
#     the interpolation kernel, so block seams are not measurable (< -100 dB).
# Passband: flat (ripple ~1e-5) up to 0.95 x the lower Nyquist frequency
# (7.6 kHz at 16 kHz out); stopband >= _ATTEN_DB from min(out Nyquist, 0.98 x in
# Nyquist). Aligned so that output sample j sits at input time j * sr_in / sr_out.
_ATTEN_DB = 100.0
_PASS_FRAC = 0.95
_BLOCK_TARGET = 1 << 14          # input samples per FFT segment (at least)
_BATCH_SAMPLES = 1 << 17         # segment samples per numpy FFT call (cache-sized)


@lru_cache(maxsize=16)
def _resample_plan(sr_in: int, sr_out: int) -> tuple[int, int, int, np.ndarray]:
    """(up, down, margin_in, h) for sr_in -> sr_out; h is the FIR at the input rate."""
    g = math.gcd(sr_in, sr_out)
    up, down = sr_out // g, sr_in // g
    nyq_in, nyq_out = sr_in / 2.0, sr_out / 2.0
    f_stop = min(nyq_out, 0.98 * nyq_in)
    f_pass = f_stop - (1.0 - _PASS_FRAC) * min(nyq_in, nyq_out)
    cutoff = 0.5 * (f_pass + f_stop) / sr_in           # cycles / input sample
    width = (f_stop - f_pass) / sr_in
    n_taps = int(math.ceil((_ATTEN_DB - 7.95) / (2.285 * 2.0 * math.pi * width))) | 1
    beta = 0.1102 * (_ATTEN_DB - 8.7)
    half = n_taps // 2
    n = np.arange(-half, half + 1, dtype=np.float64)
    h = 2.0 * cutoff * np.sinc(2.0 * cutoff * n) * np.kaiser(n_taps, beta)
    # Guard for the implicit interpolation kernel: its length scales with the gap
    # between the stopband edge and the input Nyquist frequency.
    gap = (nyq_in - f_stop) / sr_in
    guard = int(math.ceil(4.0 / gap)) + 8
    margin = -(-(half + guard) // down) * down         # multiple of `down`
    return up, down, margin, h


@lru_cache(maxsize=16)
def _filter_spectrum(sr_in: int, sr_out: int, seg_in: int, seg_out: int) -> np.ndarray:
    """Real frequency response of h on the first min(seg_in, seg_out)//2+1 bins, scaled."""
    _, _, _, h = _resample_plan(sr_in, sr_out)
    half = len(h) // 2
    buf = np.zeros(seg_in, dtype=np.float64)
    buf[: half + 1] = h[half:]                         # centred at sample 0 (circularly)
    buf[seg_in - half:] = h[:half]
    n_bins = min(seg_in, seg_out) // 2 + 1
    H = (np.fft.rfft(buf)[:n_bins].real * (seg_out / seg_in)).astype(np.float32)
    H.setflags(write=False)                            # shared via the cache
    return H


def _resample_1d(x: np.ndarray, sr_in: int, sr_out: int) -> np.ndarray:
    up, down, margin, _ = _resample_plan(sr_in, sr_out)
    n_in = x.shape[0]
    n_out = -(-n_in * up // down)
    q_margin = margin // down
    # Segment = down * q_seg input samples (q_seg a power of two: FFT-friendly sizes).
    want = max(4 * q_margin, -(-min(_BLOCK_TARGET, n_in + 2 * margin) // down))
    q_seg = 1 << max(0, (want - 1).bit_length())
    q_core = q_seg - 2 * q_margin
    seg_in, seg_out = down * q_seg, up * q_seg
    core_in, core_out, margin_out = down * q_core, up * q_core, up * q_margin
    n_blocks = max(1, -(-n_in // core_in))
    xpad = np.zeros(2 * margin + n_blocks * core_in, dtype=np.float32)
    xpad[margin: margin + n_in] = x
    out = _filter_blocks(xpad, n_blocks, sr_in, sr_out, q_seg, q_margin)
    return out[:n_out]


def _filter_blocks(xpad: np.ndarray, n_blocks: int, sr_in: int, sr_out: int,
                   q_seg: int, q_margin: int) -> np.ndarray:
    """The cores of ``n_blocks`` overlapping segments of ``xpad`` (which starts
    with the left margin), resampled."""
    up, down, _, _ = _resample_plan(sr_in, sr_out)
    q_core = q_seg - 2 * q_margin
    seg_in, seg_out = down * q_seg, up * q_seg
    core_in, core_out, margin_out = down * q_core, up * q_core, up * q_margin
    H = _filter_spectrum(sr_in, sr_out, seg_in, seg_out)
    n_bins = H.shape[0]
    segs = np.lib.stride_tricks.sliding_window_view(xpad, seg_in)[::core_in][:n_blocks]
    out = np.empty(n_blocks * core_out, dtype=np.float32)
    per_batch = max(1, _BATCH_SAMPLES // seg_in)
    for b0 in range(0, n_blocks, per_batch):
        X = np.fft.rfft(segs[b0: b0 + per_batch], axis=-1)
        Y = np.zeros((X.shape[0], seg_out // 2 + 1), dtype=X.dtype)
        Y[:, :n_bins] = X[:, :n_bins] * H
        y = np.fft.irfft(Y, n=seg_out, axis=-1)
        out[b0 * core_out: (b0 + X.shape[0]) * core_out] = (
            y[:, margin_out: margin_out + core_out].reshape(-1))
    return out


class StreamResampler:
    """:func:`resample` for audio that arrives in pieces, in bounded memory:
    the same overlap-save blocks, each filtered once enough input is there.
    The output is ``resample(whole)`` to within the block-seam error
    (< -100 dB), and has the same length once :meth:`flush` is called."""

    def __init__(self, sr_in: int, sr_out: int) -> None:
        self.sr_in, self.sr_out = int(sr_in), int(sr_out)
        self.up, self.down, margin, _ = _resample_plan(self.sr_in, self.sr_out)
        self.q_margin = margin // self.down
        want = max(4 * self.q_margin, -(-_BLOCK_TARGET // self.down))
        self.q_seg = 1 << max(0, (want - 1).bit_length())
        q_core = self.q_seg - 2 * self.q_margin
        self.core_in = self.down * q_core
        self.seg_in = self.down * self.q_seg
        self._buf = np.zeros(margin, np.float32)          # the left margin
        self.n_in = self.n_out = 0

    def process(self, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x, np.float32).reshape(-1)
        self.n_in += x.shape[0]
        self._buf = np.concatenate([self._buf, x])
        n_blocks = max(0, (self._buf.shape[0] - self.seg_in) // self.core_in + 1)
        return self._emit(n_blocks)

    def flush(self) -> np.ndarray:
        total = -(-self.n_in * self.up // self.down)
        need = total - self.n_out
        if need <= 0:
            return np.zeros(0, np.float32)
        core_out = self.core_in * self.up // self.down
        n_blocks = -(-need // core_out)
        pad = n_blocks * self.core_in + (self.seg_in - self.core_in) - self._buf.shape[0]
        if pad > 0:
            self._buf = np.concatenate([self._buf, np.zeros(pad, np.float32)])
        return self._emit(n_blocks)[:need]

    def _emit(self, n_blocks: int) -> np.ndarray:
        if n_blocks <= 0:
            return np.zeros(0, np.float32)
        out = _filter_blocks(self._buf, n_blocks, self.sr_in, self.sr_out, self.q_seg,
                             self.q_margin)
        self._buf = self._buf[n_blocks * self.core_in:].copy()
        self.n_out += out.shape[0]
        return out


def resample(x: np.ndarray, sr_in: int, sr_out: int) -> np.ndarray:
    """Band-limited resampling of ``x`` (shape (n,) or (n, channels)) to float32.

    numpy-only FFT/overlap-save implementation with a Kaiser-windowed sinc low-pass
    (>= 100 dB stopband, flat to 0.95 x the lower Nyquist). The output has
    ceil(n * sr_out / sr_in) samples; sample j is at input time j * sr_in / sr_out.
    60 s of 48 kHz audio takes well under 0.1 s.
    """
    for name, sr in (("sr_in", sr_in), ("sr_out", sr_out)):
        if not float(sr).is_integer() or sr <= 0:
            raise ValueError(f"{name} must be a positive integer sample rate, got {sr!r}")
    sr_in, sr_out = int(sr_in), int(sr_out)
    x = np.asarray(x, dtype=np.float32)
    if x.ndim not in (1, 2):
        raise ValueError(f"resample expects shape (n,) or (n, channels), got {x.shape}")
    if sr_in == sr_out:
        return x.copy()
    if x.shape[0] == 0:
        n_out = 0
        return np.zeros((n_out,) + x.shape[1:], dtype=np.float32)
    if x.ndim == 1:
        return _resample_1d(x, sr_in, sr_out)
    return np.stack([_resample_1d(x[:, c], sr_in, sr_out) for c in range(x.shape[1])], axis=1)


# ----------------------------------------------------------------------------------------
# Files
# ----------------------------------------------------------------------------------------
_SF_ERRORS: tuple[type[BaseException], ...] = (RuntimeError, OSError, ValueError, TypeError)
if hasattr(sf, "LibsndfileError"):
    _SF_ERRORS = (sf.LibsndfileError,) + _SF_ERRORS   # type: ignore[attr-defined]


def _sf_reason(err: BaseException) -> str:
    reason = getattr(err, "error_string", None) or str(err)
    return one_line(reason).rstrip(".")


def downmix(x: np.ndarray) -> np.ndarray:
    """(n, ch) -> (n,) channel average (column sums: far faster than mean(axis=1))."""
    if x.shape[1] == 1:
        return x[:, 0]
    mono = x[:, 0].astype(np.float32, copy=True)
    for c in range(1, x.shape[1]):
        mono += x[:, c]
    mono *= np.float32(1.0 / x.shape[1])
    return mono


MIN_RATE, MAX_RATE = 1_000, 768_000


# A header may claim anything; libsndfile sizes a whole-file read by it (a
# 10 KB FLAC claiming 2**36 frames asked for 256 GiB). Even digital silence
# does not compress below a few bytes per 4096-sample FLAC block, so more than
# this many frames per byte of file is a lie.
MAX_FRAMES_PER_BYTE = 2048
MAX_CHANNELS = 64


def _check_path(p: str) -> None:
    if os.path.isdir(p):
        raise AudioIOError(f"{p}: is a directory, not an audio file")
    if not os.path.exists(p):
        raise AudioIOError(f"{p}: audio file not found")
    if not os.access(p, os.R_OK):
        raise AudioIOError(f"{p}: permission denied")
    if os.path.getsize(p) == 0:
        raise AudioIOError(f"{p}: file is empty (0 bytes), not an audio file")


RAW_FORMAT = "s16le"    # headerless input (raw_rate=...): signed 16-bit little-endian PCM


def _stream_size(src: Any) -> int | None:
    """Bytes in an open regular file (``< rec.wav``), None for a pipe."""
    try:
        fd = src if isinstance(src, int) else src.fileno()
        st = os.fstat(fd)
    except (AttributeError, OSError, ValueError):
        return None
    return st.st_size if stat.S_ISREG(st.st_mode) else None


def _open_checked(p: str, src: Any = None, raw_rate: int | None = None,
                  raw_channels: int = 1) -> Any:
    """sf.SoundFile(p) whose header is plausible (raises AudioIOError, having
    allocated nothing for the audio). ``src``: an open binary file or a file
    descriptor to read instead (from where it stands; never closed), ``p``
    naming it in messages. ``raw_rate``: headerless RAW_FORMAT PCM of that
    rate and ``raw_channels`` channels."""
    kw: dict[str, Any] = {}
    if raw_rate is not None:
        if not MIN_RATE <= int(raw_rate) <= MAX_RATE or not 0 < int(raw_channels) <= MAX_CHANNELS:
            raise AudioIOError(f"{p}: unsupported raw PCM: {raw_rate} Hz, {raw_channels} "
                               f"channel(s) (expected {MIN_RATE}..{MAX_RATE} Hz, "
                               f"1..{MAX_CHANNELS} channels)")
        kw = dict(format="RAW", subtype="PCM_16", endian="LITTLE", samplerate=int(raw_rate),
                  channels=int(raw_channels))
    if src is None:
        _check_path(p)
        size = None
    else:
        size = _stream_size(src)
        if size == 0:
            raise AudioIOError(f"{p}: is empty (0 bytes), not audio")
        kw["closefd"] = False
    try:
        f = sf.SoundFile(p if src is None else src, **kw)
    except _SF_ERRORS as e:
        raise AudioIOError(f"{p}: cannot read as audio ({_sf_reason(e)})") from e
    sr_in, ch, frames = int(f.samplerate), int(f.channels), int(f.frames)
    if src is None:
        size = os.path.getsize(p)
    why = None
    if not 0 < ch <= MAX_CHANNELS or sr_in <= 0:
        why = f"invalid audio header ({ch} channels, {sr_in} Hz)"
    # Found by fuzzing: a header claiming 2**31-1 Hz made the resampler ask for
    # a 34M-tap filter (MemoryError). Real recordings are 1 kHz..768 kHz.
    elif not MIN_RATE <= sr_in <= MAX_RATE:
        why = f"unsupported sample rate {sr_in} Hz (expected {MIN_RATE}..{MAX_RATE})"
    elif size is not None and f.seekable() and frames > MAX_FRAMES_PER_BYTE * max(1, size):
        why = (f"the header claims {frames} frames ({frames / sr_in / 3600:.0f} h), "
               f"impossible for a {size}-byte file")
    if why is not None:
        f.close()
        raise AudioIOError(f"{p}: {why}")
    return f


def iter_audio(path: str | os.PathLike | Any, sample_rate: int = AUDIO.sample_rate,
               block_frames: int = 1 << 16, *, name: str | None = None,
               raw_rate: int | None = None, raw_channels: int = 1) -> Iterator[np.ndarray]:
    """The file as float32 mono blocks at ``sample_rate``, read and resampled a
    block at a time: memory stays bounded whatever the file's length.
    Same checks and errors as :func:`load_wav`, raised by this call (before
    the first block) where the header is at fault, by the iteration where the
    data is.

    ``path`` may also be an open binary file or a file descriptor, e.g.
    standard input (a pipe: read as it arrives, up to ``block_frames`` frames
    at a time; never closed), ``name`` naming it in messages. Through a pipe
    libsndfile reads WAV, AU and the like, not FLAC or Ogg (they seek).
    ``raw_rate``: the input has no header: RAW_FORMAT (s16le) PCM, that rate,
    ``raw_channels`` interleaved channels."""
    src = None
    if isinstance(path, (str, os.PathLike)):
        p = os.fspath(path)
    else:
        src = path
        try:
            src = path.fileno()        # libsndfile reads a pipe by its descriptor
        except (AttributeError, OSError, ValueError):
            pass                       # a file object only (io.BytesIO)
        p = name or getattr(path, "name", None) or "input"
        if not isinstance(p, str):
            p = "input"
    f = _open_checked(p, src, raw_rate, raw_channels)
    if f.seekable() and raw_rate is None:
        log.info("%s: %.2f s of audio (header), %d Hz, %d channel(s)", p,
                 f.frames / f.samplerate, f.samplerate, f.channels)
    else:
        log.info("%s: %s, %d Hz, %d channel(s), read as it arrives", p,
                 "raw PCM " + RAW_FORMAT if raw_rate is not None else f"{f.format} {f.subtype}",
                 f.samplerate, f.channels)
    return _blocks(p, f, sample_rate, block_frames)


def _blocks(p: str, f: Any, sample_rate: int, block_frames: int) -> Iterator[np.ndarray]:
    sr_in = int(f.samplerate)
    rs = StreamResampler(sr_in, sample_rate) if sr_in != sample_rate else None
    got = 0
    try:
        while True:
            try:
                data = f.read(block_frames, dtype="float32", always_2d=True)
            except _SF_ERRORS as e:
                raise AudioIOError(f"{p}: cannot read as audio after {got / sr_in:.1f} s "
                                   f"({_sf_reason(e)})") from e
            if data.shape[0] == 0:
                break
            got += data.shape[0]
            mono = downmix(data)
            if not np.all(np.isfinite(mono)):
                mono = np.nan_to_num(mono, nan=0.0, posinf=1.0, neginf=-1.0)
            out = mono if rs is None else rs.process(mono)
            if out.size:
                yield np.ascontiguousarray(out, dtype=np.float32)
        if got == 0:
            raise AudioIOError(f"{p}: contains no audio (0 frames)")
        if rs is not None:
            tail = rs.flush()
            if tail.size:
                yield tail
    finally:
        f.close()


def load_wav(path: str | os.PathLike, sample_rate: int = AUDIO.sample_rate) -> np.ndarray:
    """Read an audio file as float32 mono at ``sample_rate``.

    Any format/subtype libsndfile reads (WAV, FLAC, OGG, ...), any rate and channel
    count: channels are averaged, the rate is converted with :func:`resample`.
    Raises AudioIOError (one line, naming the file) for a missing file, a directory,
    an unreadable/corrupt file or a file without audio frames.
    """
    p = os.fspath(path)
    try:
        with _open_checked(p) as f:
            sr_in = int(f.samplerate)
            data = f.read(dtype="float32", always_2d=True)
    except _SF_ERRORS as e:
        raise AudioIOError(f"{p}: cannot read as audio ({_sf_reason(e)})") from e
    if data.shape[0] == 0:
        raise AudioIOError(f"{p}: contains no audio (0 frames)")
    mono = downmix(data)
    if not np.all(np.isfinite(mono)):   # float files can carry NaN/inf; never pass them on
        mono = np.nan_to_num(mono, nan=0.0, posinf=1.0, neginf=-1.0)
    if sr_in != sample_rate:
        mono = resample(mono, sr_in, sample_rate)
    return np.ascontiguousarray(mono, dtype=np.float32)


def write_wav(path: str | os.PathLike, wav: np.ndarray,
              sample_rate: int = AUDIO.sample_rate) -> None:
    """Write ``wav`` (float, shape (n,) or (n, channels)) as 16-bit PCM WAV.

    Samples are clipped to [-1, 1] (NaN -> 0, +-inf -> +-1) and scaled by 32768 with
    saturation at the int16 limits, so nothing wraps and load_wav() reads back within
    half an LSB.
    """
    p = os.fspath(path)
    x = np.asarray(wav, dtype=np.float32)
    if x.ndim not in (1, 2):
        raise ValueError(f"write_wav expects shape (n,) or (n, channels), got {x.shape}")
    x = np.clip(np.nan_to_num(x, nan=0.0, posinf=1.0, neginf=-1.0), -1.0, 1.0)
    # x * 32768 (libsndfile's read scale, so write/read round-trips within 1/2 LSB),
    # clipped to the int16 range: +1.0 -> 32767, -1.0 -> -32768, never wraps.
    pcm = np.clip(np.round(x.astype(np.float64) * 32768.0), -32768, 32767).astype(np.int16)
    check_writable(p)
    try:
        sf.write(p, pcm, int(sample_rate), subtype="PCM_16", format="WAV")
    except _SF_ERRORS as e:
        raise AudioIOError(f"{p}: cannot write WAV ({_sf_reason(e)})") from e


def check_writable(path: str | os.PathLike) -> None:
    """Raise AudioIOError naming the cause if ``path`` cannot be created:
    libsndfile only says "System error"."""
    p = os.fspath(path)
    parent = os.path.dirname(os.path.abspath(p))
    if os.path.isdir(p):
        raise AudioIOError(f"{p}: is a directory, not a file name")
    if not os.path.isdir(parent):
        what = "is not a directory" if os.path.exists(parent) else "does not exist"
        raise AudioIOError(f"{p}: cannot write: the directory {parent} {what}")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise AudioIOError(f"{p}: cannot write: no permission to write in {parent}")
    if os.path.exists(p) and not os.access(p, os.W_OK):
        raise AudioIOError(f"{p}: cannot write: the file is read-only")


# ----------------------------------------------------------------------------------------
# Devices
# ----------------------------------------------------------------------------------------
_KINDS = ("input", "output", None)


def _sd() -> Any:
    """Import sounddevice on first use, turning a missing PortAudio into AudioIOError."""
    native: list[str] = []
    try:
        with native_stderr(native):       # importing runs Pa_Initialize, which is chatty
            import sounddevice
    except OSError as e:   # sounddevice raises OSError('PortAudio library not found')
        raise AudioIOError(
            "PortAudio library not found; install it with `sudo apt-get install "
            "libportaudio2` (only live audio needs it; --input FILE works without)") from e
    except ImportError as e:
        raise AudioIOError(
            "python package 'sounddevice' is not installed; `pip install sounddevice` "
            "(only live audio needs it)") from e
    return sounddevice


def _check_kind(kind: str | None) -> None:
    if kind not in _KINDS:
        raise ValueError(f"kind must be 'input', 'output' or None, got {kind!r}")


def _default_index(sd: Any, kind: str) -> int | None:
    try:
        d = sd.query_devices(kind=kind)
        return int(d["index"]) if d is not None else None
    except Exception:   # no default device of that kind (PortAudioError) or odd backend
        return None


def list_devices(kind: str | None = None) -> list[dict]:
    """Devices PortAudio offers, optionally only those with input/output channels.

    Each dict: index, name, hostapi (name), max_input_channels, max_output_channels,
    default_samplerate, default_input, default_output (bools).
    """
    _check_kind(kind)
    sd = _sd()
    native: list[str] = []
    try:
        with native_stderr(native):
            devices = list(sd.query_devices())
    except Exception as e:
        raise AudioIOError(f"cannot list audio devices: {_cause(native, e)}") from e
    try:
        hostapis = [str(h["name"]) for h in sd.query_hostapis()]
    except Exception:
        hostapis = []
    def_in, def_out = _default_index(sd, "input"), _default_index(sd, "output")
    result = []
    for pos, d in enumerate(devices):
        n_in = int(d.get("max_input_channels", 0))
        n_out = int(d.get("max_output_channels", 0))
        if (kind == "input" and n_in < 1) or (kind == "output" and n_out < 1):
            continue
        index = int(d.get("index", pos))
        api = d.get("hostapi", "")
        api_name = hostapis[api] if isinstance(api, int) and 0 <= api < len(hostapis) else str(api)
        result.append({
            "index": index,
            "name": str(d.get("name", f"device {index}")),
            "hostapi": api_name,
            "max_input_channels": n_in,
            "max_output_channels": n_out,
            "default_samplerate": float(d.get("default_samplerate", 0.0)),
            "default_input": index == def_in,
            "default_output": index == def_out,
        })
    return result


def _device_line(d: dict) -> str:
    mark = {(True, True): "*", (True, False): ">", (False, True): "<"}.get(
        (d["default_input"], d["default_output"]), " ")
    api = f", {d['hostapi']}" if d["hostapi"] else ""
    return (f"{mark} {d['index']:>3}  {d['name']}{api} "
            f"({d['max_input_channels']} in, {d['max_output_channels']} out, "
            f"{d['default_samplerate']:.0f} Hz)")


def _kind_word(kind: str | None) -> str:
    return f"{kind} device" if kind else "audio device"


def format_device_list(kind: str | None = None) -> str:
    """Human-readable device table for ``--list-devices`` (> default input, < default
    output, * both)."""
    devices = list_devices(kind)
    if not devices:
        return f"no {_kind_word(kind)}s found"
    title = f"{_kind_word(kind).capitalize()}s (> default input, < default output, * both):"
    return "\n".join([title] + ["  " + _device_line(d) for d in devices])


def _candidates(devices: list[dict]) -> str:
    if not devices:
        from .audio_diagnosis import system_report

        report = system_report()
        return f"    (none{': ' + report if report else ''})"
    return "\n".join("    " + _device_line(d) for d in devices)


def find_device(query: str | int | None, kind: str | None = None) -> int | None:
    """Resolve a user's device choice to a PortAudio index (None = the default device).

    ``query``: None/"" -> None; a pure integer ("3") -> that index; otherwise a
    case-insensitive substring of the device name (an exact name wins over substring
    matches). ``kind`` restricts the search to devices with input/output channels.
    Raises AudioIOError listing the candidates when nothing or several devices match.
    """
    _check_kind(kind)
    if query is None:
        return None
    if isinstance(query, (int, np.integer)) and not isinstance(query, bool):
        q = str(int(query))
    else:
        q = str(query).strip()
    if not q:
        return None
    devices = list_devices(kind)
    what = _kind_word(kind)
    if q.isdigit():
        idx = int(q)
        for d in devices:
            if d["index"] == idx:
                return idx
        raise AudioIOError(f"no {what} with index {idx}; {what}s are:\n" + _candidates(devices))
    ql = q.lower()
    matches = [d for d in devices if ql in d["name"].lower()]
    if len(matches) == 1:
        return matches[0]["index"]
    exact = [d for d in matches if d["name"].lower() == ql]
    if len(exact) == 1:
        return exact[0]["index"]
    if not matches:
        raise AudioIOError(f"no {what} name contains '{q}'; {what}s are:\n" + _candidates(devices))
    raise AudioIOError(
        f"'{q}' matches {len(matches)} {what}s; use a longer part of the name or the "
        f"index:\n" + _candidates(matches))


def _resolve(device: int | str | None, kind: str) -> int | None:
    if device is None or isinstance(device, (int, np.integer)):
        return None if device is None else int(device)
    return find_device(device, kind)


# ----------------------------------------------------------------------------------------
# Streaming capture
# ----------------------------------------------------------------------------------------
class RingBuffer:
    """Fixed-capacity float32 FIFO from the audio callback thread to the main thread.

    Concurrency: one producer (the PortAudio callback calls :meth:`write`) and any
    consumer (normally the main thread calls :meth:`read_available`). All state is
    guarded by one ``threading.Lock``, held only for the copy of one chunk (no
    allocation, no I/O), so the callback never waits long.

    Overflow policy: when a write does not fit, the *oldest* unread samples are
    discarded, so the reader always gets the most recent ``capacity`` samples and
    latency stays bounded. ``overflows`` counts writes that had to discard and
    ``dropped`` the samples lost. ``input_overflows`` counts PortAudio's own
    ``status.input_overflow`` events (set by :func:`open_input_stream`).
    """

    def __init__(self, capacity: int):
        if capacity < 1:
            raise ValueError("RingBuffer capacity must be >= 1")
        self.capacity = int(capacity)
        self._buf = np.zeros(self.capacity, dtype=np.float32)
        self._cond = threading.Condition(threading.Lock())
        self._written = 0      # samples ever written
        self._read = 0         # absolute position of the oldest unread sample
        self.overflows = 0
        self.dropped = 0
        self.input_overflows = 0

    @property
    def available(self) -> int:
        with self._cond:
            return self._written - self._read

    @property
    def total_written(self) -> int:
        with self._cond:
            return self._written

    def write(self, chunk: np.ndarray) -> None:
        """Append samples (shape (n,) or (n, channels): channels are averaged)."""
        x = np.asarray(chunk, dtype=np.float32)
        if x.ndim == 2:
            x = downmix(x)
        x = x.reshape(-1)
        n, cap = x.shape[0], self.capacity
        if n == 0:
            return
        with self._cond:
            unread = self._written - self._read
            if n >= cap:                       # the chunk alone fills the ring
                self.dropped += unread + (n - cap)
                self.overflows += 1
                self._written += n
                self._read = self._written - cap
                tail = x[n - cap:]
                start = self._read % cap      # where the oldest kept sample belongs
                self._buf[start:] = tail[: cap - start]
                self._buf[:start] = tail[cap - start:]
            else:
                excess = unread + n - cap
                if excess > 0:
                    self.overflows += 1
                    self.dropped += excess
                    self._read += excess
                start = self._written % cap
                first = min(n, cap - start)
                self._buf[start: start + first] = x[:first]
                if first < n:
                    self._buf[: n - first] = x[first:]
                self._written += n
            self._cond.notify_all()

    def read_available(self) -> np.ndarray:
        """Return (and consume) every unread sample, oldest first (may be empty)."""
        with self._cond:
            n = self._written - self._read
            start = self._read % self.capacity
            first = min(n, self.capacity - start)
            out = np.empty(n, dtype=np.float32)
            out[:first] = self._buf[start: start + first]
            out[first:] = self._buf[: n - first]
            self._read = self._written
            return out

    def clear(self) -> None:
        """Discard unread samples (not counted as overflow)."""
        with self._cond:
            self._read = self._written

    def wait(self, min_available: int = 1, timeout: float | None = None) -> bool:
        """Block until at least ``min_available`` unread samples exist; False on timeout."""
        with self._cond:
            return self._cond.wait_for(
                lambda: self._written - self._read >= min_available, timeout)

    def note_input_overflow(self) -> None:
        with self._cond:
            self.input_overflows += 1


def open_input_stream(device: int | str | None, sample_rate: int = AUDIO.sample_rate,
                      blocksize: int = 0, ring: RingBuffer | None = None) -> Any:
    """Open (not start) a mono float32 ``sounddevice.InputStream`` feeding ``ring``.

    Use it as ``with open_input_stream(dev, 16000, 320, ring) as s: ...`` (or
    ``s.start()``/``s.close()``). The callback copies each block into ``ring`` and
    counts ``status.input_overflow`` in ``ring.input_overflows``. Note: a PulseAudio
    monitor source can take up to ~2 s to deliver its first block; wait with
    ``ring.wait(1, timeout=...)`` before relying on the capture.
    """
    if ring is None:
        raise ValueError("open_input_stream needs a RingBuffer")
    sd = _sd()
    dev = _resolve(device, "input")

    def callback(indata, frames, time_info, status):  # PortAudio thread
        if status.input_overflow:
            ring.note_input_overflow()
        ring.write(indata[:, 0] if indata.shape[1] == 1 else downmix(indata))

    native: list[str] = []
    try:
        with native_stderr(native):
            return sd.InputStream(device=dev, samplerate=float(sample_rate),
                                  blocksize=int(blocksize), channels=1, dtype="float32",
                                  callback=callback)
    except Exception as e:
        raise AudioIOError(f"cannot open input device {_describe(dev, 'input')} at "
                           f"{sample_rate} Hz: {_cause(native, e)}") from e


def _cause(native: list[str], e: BaseException) -> str:
    """PortAudio's message, then the cause if it can be found."""
    why = explain(native, e)
    return f"{one_line(e)}; cause: {why}" if why else one_line(e)


def refresh_devices() -> None:
    """Re-scan the devices (PortAudio keeps the list it found at start-up, so a
    USB microphone plugged in later, or a restarted audio server, is not seen).
    Only call it with no stream open."""
    sd = _sd()
    native: list[str] = []
    try:
        with native_stderr(native):
            sd._terminate()
            sd._initialize()
    except Exception as e:  # noqa: BLE001 - keep the old list; the open will say why
        log.debug("PortAudio re-initialisation failed: %s", one_line(e))


def _describe(dev: int | None, kind: str) -> str:
    if dev is None:
        return f"(default {kind})"
    try:
        return f"{dev} ({_sd().query_devices(dev)['name']})"
    except Exception:
        return str(dev)


class Gap:
    """An event of :class:`Microphone`, in stream order between the chunks:
    audio that did not arrive.

    ``n_samples``: how many samples are missing here; ``overflow``: True when
    decoding fell behind and the ring dropped the oldest samples, False for
    the time the device was gone; ``lost``: the device has just gone away
    (``n_samples`` is 0: the gap's length comes in a second Gap once the
    device is back). :meth:`apply` does what a Receiver should do with it."""

    __slots__ = ("n_samples", "overflow", "lost")

    def __init__(self, n_samples: int, overflow: bool, lost: bool = False) -> None:
        self.n_samples, self.overflow, self.lost = int(n_samples), bool(overflow), bool(lost)

    def apply(self, rx: Any) -> list:
        """``rx.flush()`` for a lost device (finish what is pending now), else
        ``rx.skip(n_samples, overflow)``; returns the messages."""
        return rx.flush() if self.lost else rx.skip(self.n_samples, overflow=self.overflow)

    def __eq__(self, other: object) -> bool:
        return (isinstance(other, Gap) and (self.n_samples, self.overflow, self.lost)
                == (other.n_samples, other.overflow, other.lost))

    def __repr__(self) -> str:
        return f"Gap({self.n_samples}, overflow={self.overflow}, lost={self.lost})"


def _close_quietly(stream: Any) -> None:
    """Abort and close a stream in a helper thread: on a vanished USB device
    PortAudio calls can hang, and the capture must stay responsive."""
    def work() -> None:
        for name in ("abort", "close"):
            try:
                getattr(stream, name)()
            except Exception as e:  # noqa: BLE001 - anything PortAudio throws
                log.debug("stream.%s: %s", name, e)
    t = threading.Thread(target=work, daemon=True)
    t.start()
    t.join(timeout=0.5)


class Microphone:
    """Live input as an iterator that survives the device: yields float32 mono
    chunks (about ``chunk_s`` each, at ``sample_rate``) and :class:`Gap` events,
    until :meth:`close` (or ``stop``, a threading.Event, is set)::

        rx = Receiver()
        with Microphone("usb") as mic:
            for x in mic:
                msgs = x.apply(rx) if isinstance(x, Gap) else rx.feed(x)

    The device is opened on the first ``next()``. A device that fails to open,
    stops, or delivers nothing for STALL_S seconds is closed (a Gap with
    ``lost``) and reopened with exponential backoff (BACKOFF_MIN_S ..
    BACKOFF_MAX_S, reset after STABLE_S of good capture); the devices are
    re-scanned before every reopen (:func:`refresh_devices`: a re-plugged USB
    microphone gets a new index) unless ``refresh`` is False (another stream
    is open). When the device is back, a Gap gives the time it was gone.
    Decoding that falls behind by more than ``ring_s`` loses the oldest audio
    (a Gap with ``overflow``); overflows the device reports are counted in
    ``input_overflows`` and logged. At the end the audio still buffered is
    yielded, then the iteration stops.

    ``device``: index or name query (:func:`find_device`), None = default.
    ``open_stream(device, ring)`` (tests) replaces the default opener and
    returns a stream with start()/abort()/close() and ``active``.
    """

    STALL_S = 5.0               # no samples for this long: the device is gone
    BACKOFF_MIN_S, BACKOFF_MAX_S = 0.5, 10.0
    STABLE_S = 10.0             # a stream that delivered this long resets the backoff

    def __init__(self, device: int | str | None = None, sample_rate: int = AUDIO.sample_rate,
                 chunk_s: float = 0.1, *, open_stream: Any = None, refresh: bool = True,
                 stop: threading.Event | None = None, ring_s: float = 10.0) -> None:
        self.device, self.sample_rate, self.chunk_s = device, int(sample_rate), float(chunk_s)
        self.refresh = refresh
        self._open_stream = open_stream
        self._stop = stop if stop is not None else threading.Event()
        self.ring = RingBuffer(int(ring_s * self.sample_rate))
        self.opens = 0              # attempts so far
        self.input_overflows = 0    # reported by the device
        self.dropped = 0            # samples the ring dropped (decoding fell behind)
        self._stream: Any = None
        self._lock = threading.Lock()
        self._busy = False          # the iteration is running (not paused at a yield)
        self._it: Iterator[np.ndarray | Gap] | None = None

    def __iter__(self) -> Iterator[np.ndarray | Gap]:
        if self._it is None:
            self._it = self._run()
        return self._it

    def __enter__(self) -> "Microphone":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    @property
    def closed(self) -> bool:
        return self._stop.is_set()

    def close(self) -> None:
        """End the iteration (it yields what is buffered, then stops). Safe
        from another thread or a signal handler; the stream is closed here
        when no iteration is running, else by the iteration, within a chunk."""
        self._stop.set()
        if not self._busy:
            self._shutdown()

    def _shutdown(self) -> None:
        with self._lock:
            stream, self._stream = self._stream, None
        if stream is not None:
            _close_quietly(stream)

    def _open(self) -> Any:
        if self._open_stream is not None:
            return self._open_stream(self.device, self.ring)
        if self.opens > 1 and self.refresh:
            refresh_devices()              # a re-plugged USB mic gets a new index
        idx = find_device(self.device, kind="input")
        return open_input_stream(idx, self.sample_rate,
                                 blocksize=int(self.chunk_s * self.sample_rate), ring=self.ring)

    def _run(self) -> Iterator[np.ndarray | Gap]:
        self._busy = True
        try:
            yield from self._capture()
            self._shutdown()
            rest = self.ring.read_available()
            if rest.size:
                self._busy = False
                yield rest
                self._busy = True
        finally:
            self._busy = False
            self._shutdown()

    def _yield(self, item: np.ndarray | Gap) -> Iterator[np.ndarray | Gap]:
        self._busy = False
        yield item
        self._busy = True

    def _capture(self) -> Iterator[np.ndarray | Gap]:
        sr, ring, stop = self.sample_rate, self.ring, self._stop
        step = int(self.chunk_s * sr)
        backoff = self.BACKOFF_MIN_S
        lost_at: float | None = None
        opened_at = last_data = 0.0
        seen_dropped = seen_ovf = 0
        while not stop.is_set():
            if self._stream is None:
                stream = None
                try:
                    ring.clear()
                    self.opens += 1
                    stream = self._open()
                    stream.start()
                except Exception as e:  # AudioIOError, PortAudioError, ...
                    if stream is not None:
                        _close_quietly(stream)
                    log.warning("cannot open the input device (%s); retrying in %.1f s",
                                one_line(e), backoff)
                    stop.wait(backoff)
                    backoff = min(backoff * 2.0, self.BACKOFF_MAX_S)
                    continue
                with self._lock:
                    self._stream = stream
                if stop.is_set():          # closed while opening
                    break
                now = time.monotonic()
                opened_at = last_data = now
                if lost_at is not None:
                    log.warning("input device back after %.1f s", now - lost_at)
                    yield from self._yield(Gap(int((now - lost_at) * sr), overflow=False))
                    lost_at = None
                    if stop.is_set():
                        break
                else:
                    log.info("listening (device %s)", self.device or "default")
            ring.wait(step, timeout=self.chunk_s * 2)
            chunk = ring.read_available()
            now = time.monotonic()
            dropped, in_ovf = ring.dropped, ring.input_overflows
            if in_ovf != seen_ovf:
                n = in_ovf - seen_ovf
                self.input_overflows += n
                log.warning("input overflow reported by the device (%d, %d in total)", n, in_ovf)
                seen_ovf = in_ovf
            if dropped != seen_dropped:
                n = dropped - seen_dropped
                seen_dropped = dropped
                self.dropped += n
                log.warning("decoding fell behind: %.2f s of input dropped", n / sr)
                yield from self._yield(Gap(n, overflow=True))
                if stop.is_set():
                    break
            if chunk.size:
                last_data = now
                yield from self._yield(chunk)
                if stop.is_set():
                    break
                if now - opened_at > self.STABLE_S:
                    backoff = self.BACKOFF_MIN_S
            try:
                active = bool(self._stream.active)
            except Exception:  # noqa: BLE001
                active = False
            if not active or now - last_data > self.STALL_S:
                why = "stream stopped" if not active else f"no audio for {now - last_data:.1f} s"
                log.warning("input device lost (%s); reopening", why)
                self._shutdown()
                lost_at = last_data
                yield from self._yield(Gap(0, overflow=False, lost=True))
                stop.wait(backoff)
                backoff = min(backoff * 2.0, self.BACKOFF_MAX_S)


def play(wav: np.ndarray, device: int | str | None = None,
         sample_rate: int = AUDIO.sample_rate, volume: float = 1.0,
         lead_s: float = PLAY_LEAD_S) -> int:
    """Play ``wav`` (float, mono) and block until PortAudio has played all of it.

    The signal is scaled by ``volume``, clipped to [-1, 1] and padded with
    PLAY_TAIL_S (150 ms) of silence at the end, since PortAudio loses the last
    ~30 ms of a stream, and ``lead_s`` (default 30 ms) at the start, since PulseAudio
    drops the first ~10-20 ms of a new stream. ``device``: index, name query (see
    find_device) or None for the default output. Uses a callback OutputStream (no
    full-duplex playrec, which underruns at 16 kHz). Returns the number of
    output-underflow events PortAudio reported.
    """
    if not volume >= 0:
        raise ValueError(f"volume must be >= 0, got {volume!r}")
    x = np.asarray(wav, dtype=np.float32)
    if x.ndim == 2:
        x = downmix(x)
    x = np.clip(np.nan_to_num(x.reshape(-1), nan=0.0) * np.float32(volume), -1.0, 1.0)
    x = np.concatenate([np.zeros(int(round(max(0.0, lead_s) * sample_rate)), np.float32), x,
                        np.zeros(int(round(PLAY_TAIL_S * sample_rate)), np.float32)])
    sd = _sd()
    dev = _resolve(device, "output")
    done = threading.Event()
    state = {"pos": 0, "underflows": 0}

    def callback(outdata, frames, time_info, status):  # PortAudio thread
        if status.output_underflow:
            state["underflows"] += 1
        pos = state["pos"]
        chunk = x[pos: pos + frames]
        n = chunk.shape[0]
        outdata[:n, 0] = chunk
        if n < frames:
            outdata[n:] = 0.0
            raise sd.CallbackStop
        state["pos"] = pos + n

    native: list[str] = []
    try:
        with native_stderr(native):
            stream = sd.OutputStream(device=dev, samplerate=float(sample_rate), channels=1,
                                     dtype="float32", callback=callback,
                                     finished_callback=done.set)
    except Exception as e:
        raise AudioIOError(f"cannot open output device {_describe(dev, 'output')} at "
                           f"{sample_rate} Hz: {_cause(native, e)}") from e
    duration = x.shape[0] / float(sample_rate)
    with stream:
        if not done.wait(timeout=duration + 10.0):
            raise AudioIOError(f"playback on {_describe(dev, 'output')} did not finish "
                               f"within {duration + 10.0:.1f} s (device stalled?)")
    return int(state["underflows"])
