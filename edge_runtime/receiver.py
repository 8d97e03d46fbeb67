"""Receiver: a stream of microphone samples -> decoded Artoo messages.

Pipeline per segment transmission::

    PreambleScanner (chirp)  ->  window that starts at the first token
    -> undo clock drift (np.interp)  -> normalize_rms -> logmel
    -> ASR (ONNX) log-probs -> greedy CTC -> framing.parse_segment (CRC)
    [-> on failure: CRC-aided list search, crc_search, of the best window and
        of that window shifted by +-1/2 and +-1/4 hop]
    -> framing.Reassembler -> Message

Streaming design (all lengths at 16 kHz):

* A bounded buffer keeps the most recent audio with absolute sample offsets:
  one maximum window ``W`` after the oldest pending first token, plus the
  detector's reporting latency (one scanner block + its min spacing + chirp),
  plus the noise look-back in front of a chirp. ``W`` = the TTS/ASR model
  window (FRAME.max_tts_frames * hop = 3.0 s) stretched by 1 + max_drift, plus
  the transmission's tail (0.15 s) = 51,360 samples (3.21 s). The buffer is
  capped at ``W`` + 2.7 s (~5.9 s, ~375 kB); nothing else grows with time.
* A detection's window is [first token, first token + W), cut before the next
  detection's chirp.
* Early decode: while audio after a detection arrives, the window is decoded
  (a) as soon as the signal has been quiet for 150 ms after the tokens (energy
  end-of-tokens estimate, needs >= 13 dB SNR over the pre-chirp noise), cut
  80 ms after the last loud hop, as the training windows are; and (b) when the
  energy estimate is unreliable (low SNR), every ``early_step_s`` (0.5 s) of
  new audio. The first decode whose tokens pass parse_segment (CRC) ends the
  detection. Otherwise it is finalised on the full window once that has
  arrived and the detector's latency has passed (so a later chirp inside the
  window has cut it), or at the next flush()/skip(); a final failure with at
  least ``min_invalid_tokens`` emitted tokens is reported as ``valid=False``.
* Valid segments go to a :class:`framing.Reassembler` (which also suppresses
  duplicates within ``dedupe_s`` of stream time); a complete message is
  emitted ``valid=True``. Nothing is valid without a CRC pass.

Times (``start_s`` / ``end_s``) are seconds of stream time since the first
sample fed (dropped/skipped audio included).
"""
from __future__ import annotations

import json
import logging
import math
from collections import OrderedDict
from dataclasses import asdict, dataclass, field
from typing import Any, Sequence

import numpy as np

from . import crc_search, framing, vocab
from .config import AUDIO, FRAME
from .mel import logmel, normalize_rms
from .preamble import DEFAULT_BLOCK, DEFAULT_THRESHOLD, MIN_SPACING_S, PreambleScanner, chirp

log = logging.getLogger(__name__)

__all__ = ["Message", "Receiver", "max_window_samples"]

SR = AUDIO.sample_rate
HOP = AUDIO.hop
# Window shifts (samples) the failure recovery re-decodes (Receiver._recover):
# the STFT grid falls differently on the chips.
RECOVER_SHIFTS = (-HOP // 2, HOP // 2, -HOP // 4, HOP // 4)


def max_window_samples() -> int:
    """Longest ASR window after a first token (receiver samples)."""
    model = FRAME.max_tts_frames * HOP
    return int(math.ceil(model * (1.0 + FRAME.max_drift))) + int(round(FRAME.tail_s * SR))


@dataclass
class Message:
    """One received message (or, with valid=False, a detection that failed its CRC)."""

    text: str
    tokens: list[int]          # payload ids (for invalid ones: a best-effort guess)
    valid: bool
    start_s: float             # chirp of the first segment, stream seconds
    end_s: float               # last token of the last segment, stream seconds
    confidence: float          # mean max posterior over the emitted tokens, 0..1
    snr_db: float | None       # window power vs noise before the chirp; None if unmeasurable
    segments: int
    msg_id: int | None

    def to_dict(self) -> dict:
        d = asdict(self)
        d["tokens"] = [int(t) for t in self.tokens]
        d["start_s"] = round(float(self.start_s), 3)
        d["end_s"] = round(float(self.end_s), 3)
        d["confidence"] = round(float(self.confidence), 4)
        d["snr_db"] = None if self.snr_db is None else round(float(self.snr_db), 1)
        return d

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), ensure_ascii=False)


@dataclass
class _Attempt:
    tokens: list[int]          # the segment's SOS..EOS span when one was found
    posteriors: list[float]
    segment: framing.Segment | None
    end: int                   # absolute sample just after the last emitted token
    length: int                # window length (receiver samples)
    logp: np.ndarray | None = None  # the window's CTC log-posteriors (for the list search)
    n_real: int = 0            # receiver samples the ASR frames span
    shift: int = 0             # window start relative to the detection's first token

    @property
    def confidence(self) -> float:
        return float(np.mean(self.posteriors)) if self.posteriors else 0.0

    @property
    def score(self) -> float:
        return float(np.sum(self.posteriors))


@dataclass
class _Pending:
    chirp_start: int
    token_start: int
    drift: float
    score: float
    limit: int                 # absolute end of the longest window
    noise_power: float | None
    next_len: int              # next ladder length (samples after token_start)
    tried: set = field(default_factory=set)
    best: _Attempt | None = None


@dataclass
class _SegInfo:
    chirp_start: int
    end: int
    posteriors: list[float]
    snr_db: float | None


class _StreamResampler:
    """Chunk-size independent band-limited resampling on overlapping blocks
    (audio_io.resample on [margin | core | margin], the core kept)."""

    def __init__(self, sr_in: int, sr_out: int) -> None:
        from . import audio_io

        self._resample = audio_io.resample
        self.sr_in, self.sr_out = int(sr_in), int(sr_out)
        g = math.gcd(self.sr_in, self.sr_out)
        self.up, self.down = self.sr_out // g, self.sr_in // g
        d = self.down
        self.margin = -(-max(int(0.05 * sr_in), 2048) // d) * d
        self.core = -(-int(0.25 * sr_in) // d) * d
        self._buf = np.zeros(self.margin, np.float32)   # left context (virtual zeros)
        self._in = 0          # real input samples received
        self._out = 0         # output samples produced

    def push(self, x: np.ndarray) -> np.ndarray:
        self._buf = np.concatenate([self._buf, np.asarray(x, np.float32)])
        self._in += len(x)
        m, c, up, d = self.margin, self.core, self.up, self.down
        outs = []
        while len(self._buf) >= 2 * m + c:
            y = self._resample(self._buf[: 2 * m + c], self.sr_in, self.sr_out)
            outs.append(y[m * up // d : (m + c) * up // d])
            self._buf = self._buf[c:]
        out = np.concatenate(outs) if outs else np.zeros(0, np.float32)
        self._out += len(out)
        return out

    def flush(self) -> np.ndarray:
        m, up, d = self.margin, self.up, self.down
        total = -(-self._in * up // d)
        rest = len(self._buf) - m
        if rest <= 0 or total <= self._out:
            return np.zeros(0, np.float32)
        blk = np.concatenate([self._buf, np.zeros(m, np.float32)])
        y = self._resample(blk, self.sr_in, self.sr_out)
        out = y[m * up // d :][: total - self._out]
        self._out += len(out)
        self._buf = self._buf[-m:]
        return out


def _log_softmax(x: np.ndarray) -> np.ndarray:
    m = x.max(axis=1, keepdims=True)
    return x - (m + np.log(np.exp(x - m).sum(axis=1, keepdims=True)))


def _guess_payload(tokens: Sequence[int]) -> list[int]:
    """Best-effort payload of a segment that failed its checks: after the first
    SOS and the 3 header digits, before EOS and the 3 CRC digits."""
    toks = [int(t) for t in tokens]
    if vocab.SOS in toks:
        toks = toks[toks.index(vocab.SOS) + 1 + framing.HEADER_LEN :]
        if vocab.EOS in toks:
            toks = toks[: max(0, toks.index(vocab.EOS) - framing.CRC_LEN)]
    return [t for t in toks if t >= vocab.SPACE and t != vocab.UNK]


class Receiver:
    """Streaming decoder. ``feed(chunk)`` any number of samples (float, mono,
    at ``sample_rate``), get the messages completed so far; ``flush()`` at the
    end of the stream decodes whatever is pending.

    ``bundle``: anything with ``asr_logits(mel (T, 40)) -> (T', 128)`` log-probs
    (a :class:`edge_runtime.inference.ModelBundle` or a test stand-in); when
    omitted the ONNX models are loaded from ``models_dir``.

    ``stats``: detections, decodes, segments (valid), valid (messages),
    invalid, recovered (segments saved by the CRC list search), overflows,
    skipped_samples, late (detections whose audio had already left the
    buffer: should stay 0).
    """

    def __init__(self, models_dir: str | None = None, bundle: Any = None, threads: int = 1,
                 sample_rate: int = AUDIO.sample_rate, *, threshold: float = DEFAULT_THRESHOLD,
                 early_step_s: float = 0.5, dedupe_s: float = 10.0,
                 min_invalid_tokens: int = 4, recover: bool = True) -> None:
        if bundle is None:
            from .inference import ModelBundle  # lazy: onnxruntime import is slow on a Pi

            bundle = ModelBundle.load(models_dir, threads=threads)
        self.bundle = bundle
        if int(sample_rate) <= 0:
            raise ValueError(f"sample_rate must be positive, got {sample_rate}")
        self.sample_rate = int(sample_rate)
        self._resampler = (None if self.sample_rate == SR
                           else _StreamResampler(self.sample_rate, SR))
        self.threshold = float(threshold)
        self.early_step = max(HOP, int(round(early_step_s * SR)))
        self.min_invalid_tokens = int(min_invalid_tokens)
        self.window = max_window_samples()
        self.min_len = int(round(0.5 * SR))                  # shortest early window
        self.noise_len = int(round(0.2 * SR))                 # noise look-back before a chirp
        self.noise_guard = int(round(0.01 * SR))
        self.quiet_hops = int(round(0.15 * SR / HOP))         # silence that ends the tokens
        self.tail_pad = int(round(0.08 * SR))                 # kept after the last loud hop
        self.max_sos = int(round(0.3 * SR))                   # SOS must be emitted this early
        self.recover = bool(recover)
        # ASR input cap (after undoing drift): the model window plus the tail
        self.max_model_samples = FRAME.max_tts_frames * HOP + int(round(FRAME.tail_s * SR))
        chirp_guard = len(chirp()) + int(round(FRAME.guard_s * SR))
        # chirp start -> detection reported: at most one scanner block + spacing + chirp.
        self.latency = DEFAULT_BLOCK + int(round(MIN_SPACING_S * SR)) + 2 * chirp_guard
        self.capacity = self.window + self.latency + self.noise_len + chirp_guard + SR
        self.reassembler = framing.Reassembler(dedupe_s=dedupe_s)
        self.stats = dict(detections=0, decodes=0, segments=0, valid=0, invalid=0,
                          recovered=0, overflows=0, skipped_samples=0, late=0)
        self._buf = np.zeros(0, np.float32)
        self._buf_start = 0            # absolute index of self._buf[0]
        self._end = 0                  # absolute index just past the last sample
        self._scanner = PreambleScanner(threshold=self.threshold)
        self._scan_offset = 0          # absolute index of the scanner's sample 0
        self._pending: list[_Pending] = []
        self._seg_info: OrderedDict[tuple[int, int], dict[int, _SegInfo]] = OrderedDict()

    # ------------------------------------------------------------------ public
    @property
    def time_s(self) -> float:
        """Stream time (seconds) of the end of the audio fed so far."""
        return self._end / SR

    @property
    def pending(self) -> int:
        return len(self._pending)

    @property
    def buffered_samples(self) -> int:
        return len(self._buf)

    def feed(self, chunk: np.ndarray) -> list[Message]:
        """Add samples; returns the messages that became complete."""
        x = np.asarray(chunk, dtype=np.float32)
        if x.ndim == 2:                      # (n, channels): downmix
            x = x.mean(axis=1, dtype=np.float32) if x.shape[1] else np.zeros(0, np.float32)
        x = x.reshape(-1)
        if x.size and not np.all(np.isfinite(x)):
            x = np.nan_to_num(x, nan=0.0, posinf=1.0, neginf=-1.0)
        if self._resampler is not None:
            x = self._resampler.push(x)
        return self._feed16(x)

    def flush(self) -> list[Message]:
        """End of stream: decode every pending detection with the audio there is.
        The receiver stays usable (stream time continues)."""
        out: list[Message] = []
        if self._resampler is not None:
            out += self._feed16(self._resampler.flush())
            self._resampler = _StreamResampler(self.sample_rate, SR)
        # Zeros for the scanner only (not the buffer or the clock): every chirp
        # in the real audio is scored in full and decided by push() itself,
        # whatever flush() does at the very end of its stream.
        pad = np.zeros(self.latency, np.float32)
        out += self._new_detections(self._scanner.push(pad) + self._scanner.flush())
        out += self._service(final=True)
        self._restart_scanner()
        return out

    def skip(self, n_samples: int, overflow: bool = True) -> list[Message]:
        """The input lost ``n_samples`` (ring overflow, device gone): finish what
        is pending, then advance the stream clock past the gap."""
        out = self.flush()
        n = max(0, int(round(int(n_samples) * SR / self.sample_rate)))
        self._end += n
        self._buf = np.zeros(0, np.float32)
        self._buf_start = self._end
        self._restart_scanner()
        self.stats["skipped_samples"] += n
        if overflow:
            self.stats["overflows"] += 1
        return out

    # ------------------------------------------------------------------ internals
    def _restart_scanner(self) -> None:
        self._scanner = PreambleScanner(threshold=self.threshold)
        self._scan_offset = self._end

    def _feed16(self, x: np.ndarray) -> list[Message]:
        out: list[Message] = []
        # Process in bounded pieces, so one huge chunk neither grows the buffer
        # nor skips the detections' early decodes.
        piece = SR // 2
        for i in range(0, len(x), piece):
            part = x[i : i + piece]
            self._append(part)
            out += self._new_detections(self._scanner.push(part))
            out += self._service(final=False)
            self._trim()
        return out

    def _append(self, x: np.ndarray) -> None:
        self._buf = np.concatenate([self._buf, x]) if len(self._buf) else x.copy()
        self._end += len(x)

    def _trim(self) -> None:
        keep_from = self._end - (self.latency + self.noise_len)
        for p in self._pending:
            keep_from = min(keep_from, p.token_start)
        keep_from = max(keep_from, self._end - self.capacity)
        cut = keep_from - self._buf_start
        if cut > 0:
            cut = min(cut, len(self._buf))
            self._buf = self._buf[cut:].copy()
            self._buf_start += cut

    def _slice(self, a: int, b: int) -> np.ndarray:
        a0 = max(a, self._buf_start) - self._buf_start
        b0 = min(b, self._end) - self._buf_start
        if b0 <= a0:
            return np.zeros(0, np.float32)
        return self._buf[a0:b0]

    def _noise_power(self, chirp_start: int) -> float | None:
        a, b = chirp_start - self.noise_len, chirp_start - self.noise_guard
        if a < self._buf_start or a < 0:
            a = max(self._buf_start, 0)
        x = self._slice(a, b).astype(np.float64)
        k = len(x) // HOP
        if k < 4:
            return None
        return float(np.median(np.mean(x[: k * HOP].reshape(k, HOP) ** 2, axis=1)))

    def _new_detections(self, dets: list) -> list[Message]:
        for d in dets:
            chirp_start = int(d.chirp_start) + self._scan_offset
            token_start = int(d.token_start) + self._scan_offset
            self.stats["detections"] += 1
            if token_start < self._buf_start:
                self.stats["late"] += 1
                log.warning("detection at %.2f s arrived after its audio left the buffer",
                            chirp_start / SR)
            for p in self._pending:               # the earlier window stops before this chirp
                if p.token_start < chirp_start:
                    p.limit = min(p.limit, chirp_start)
            p = _Pending(chirp_start=chirp_start, token_start=token_start,
                         drift=float(d.drift), score=float(d.score),
                         limit=token_start + self.window,
                         noise_power=self._noise_power(chirp_start), next_len=self.min_len)
            log.debug("preamble at %.3f s (score %.2f, drift %+.4f)", chirp_start / SR,
                      p.score, p.drift)
            self._pending.append(p)
        self._pending.sort(key=lambda q: q.token_start)
        return []

    # -- scheduling ---------------------------------------------------------
    def _energy_end(self, p: _Pending, avail: int) -> tuple[bool, int | None]:
        """(reliable, end): the absolute end of the tokens if the signal after
        them has been quiet for quiet_hops, from the hop energies."""
        if p.noise_power is None:
            return False, None
        x = self._slice(p.token_start, avail).astype(np.float64)
        k = len(x) // HOP
        if k < 20:
            return False, None
        pw = np.mean(x[: k * HOP].reshape(k, HOP) ** 2, axis=1)
        sig = float(np.median(pw[: min(k, 40)]))
        noise = max(p.noise_power, 1e-10)
        if sig < 20.0 * noise:
            return False, None
        thr = max(math.sqrt(sig * noise), 0.01 * sig)
        sm = np.convolve(pw, np.ones(3) / 3.0, mode="same")
        loud = np.flatnonzero(sm >= thr)
        if loud.size == 0:
            return True, None
        last = int(loud[-1]) + 1
        if k - last < self.quiet_hops or last * HOP < int(0.3 * SR):
            return True, None
        return True, p.token_start + last * HOP

    def _service(self, final: bool) -> list[Message]:
        out: list[Message] = []
        still: list[_Pending] = []
        for p in self._pending:
            done, msgs = self._advance(p, final)
            out += msgs
            if not done:
                still.append(p)
        self._pending = still
        return out

    def _advance(self, p: _Pending, final: bool) -> tuple[bool, list[Message]]:
        avail = min(self._end, p.limit)
        n_av = avail - p.token_start
        # Finalise only once the scanner has had time to report a chirp inside
        # the window (which would have cut p.limit).
        if final or self._end >= p.limit + self.latency:
            if n_av > 0 and self._key(n_av) not in p.tried:
                att = self._attempt(p, n_av)
                if att.segment is not None:
                    return True, self._accept(p, att)
            att = self._recover(p)
            if att is not None:
                return True, self._accept(p, att)
            return True, self._reject(p)
        if n_av < self.min_len:
            return False, []
        reliable, end = self._energy_end(p, avail)
        if end is not None:
            n = min(end + self.tail_pad, p.limit) - p.token_start
            if self._key(n) not in p.tried:
                att = self._attempt(p, n)
                if att.segment is not None:
                    return True, self._accept(p, att)
            return False, []
        if not reliable and n_av >= p.next_len:
            p.next_len = n_av + self.early_step
            att = self._attempt(p, n_av)
            if att.segment is not None:
                return True, self._accept(p, att)
        return False, []

    @staticmethod
    def _key(n: int) -> int:
        return int(n) // HOP

    # -- decoding -----------------------------------------------------------
    def _attempt(self, p: _Pending, n: int) -> _Attempt:
        p.tried.add(self._key(n))
        att = self._decode(p, n)
        if p.best is None or att.score > p.best.score:
            p.best = att
        return att

    def _decode(self, p: _Pending, n: int, shift: int = 0) -> _Attempt:
        self.stats["decodes"] += 1
        start = p.token_start + shift
        x = self._slice(start, start + n)
        n_real = len(x)
        ratio = 1.0
        if abs(p.drift) > 1e-3 and n_real > 1:
            ratio = 1.0 + p.drift
            m = int(round(n_real / ratio))
            pos = np.arange(m, dtype=np.float64) * ratio
            x = np.interp(pos, np.arange(n_real, dtype=np.float64), x).astype(np.float32)
        if len(x) > self.max_model_samples:   # never longer than the model's window + tail
            x = x[: self.max_model_samples]
            n_real = min(n_real, int(round(len(x) * ratio)))
        empty = _Attempt([], [], None, start, n, shift=shift)
        if len(x) < HOP * 4:
            return empty
        try:
            lp = np.asarray(self.bundle.asr_logits(logmel(normalize_rms(x))), np.float32)
        except Exception as e:  # a model failure must not stop the stream
            log.warning("ASR failed on the window at %.2f s: %s", start / SR, e)
            return empty
        if lp.ndim != 2 or lp.shape[0] == 0:
            return empty
        lp = _log_softmax(lp)   # a no-op for the bundle's log-probs; stand-ins may return logits
        return self._read(p, lp, lp.argmax(axis=1), n_real, n, shift)

    def _read(self, p: _Pending, lp: np.ndarray, best: np.ndarray, n_real: int, n: int,
              shift: int) -> _Attempt:
        """Greedy CTC collapse of the frame label path ``best`` and the
        segment checks on the span that belongs to this transmission."""
        start = p.token_start + shift
        # A token is a run of equal non-blank frames; its posterior is the
        # run's best frame.
        n_out = len(best)
        run_start = np.flatnonzero(np.concatenate(([True], best[1:] != best[:-1])))
        run_last = np.append(run_start[1:], n_out) - 1
        keep = best[run_start] != vocab.BLANK
        run_post = np.exp(np.maximum.reduceat(lp[np.arange(n_out), best], run_start))
        tokens: list[int] = best[run_start][keep].tolist()
        post: list[float] = run_post[keep].tolist()
        first: list[int] = run_start[keep].tolist()   # first and last frame of each emitted token
        last: list[int] = run_last[keep].tolist()
        frame_len = n_real / lp.shape[0]          # receiver samples per output frame
        end = start + int(round(((last[-1] if last else -1) + 1) * frame_len))
        extra = dict(logp=lp, n_real=n_real, shift=shift)
        # The segment must start at this window's first token: only an SOS
        # emitted in the first max_sos_s counts, and only its own SOS..EOS span
        # is checked, so a later transmission that falls inside the window
        # (before its own chirp was reported) is never taken for this one.
        max_frame = self.max_sos * lp.shape[0] / max(n_real, 1)
        span: tuple[int, int] | None = None     # for a failure: the first early SOS..EOS
        for i, tok in enumerate(tokens):
            if first[i] > max_frame:
                break
            if tok != vocab.SOS:
                continue
            j = next((k for k in range(i + 1, len(tokens)) if tokens[k] == vocab.EOS), None)
            if j is None:
                break
            seg = framing.parse_segment(tokens[i : j + 1])
            if seg is not None:
                end = start + int(round((last[j] + 1) * frame_len))
                return _Attempt(tokens[i : j + 1], post[i : j + 1], seg, end, n, **extra)
            span = span or (i, j)
        if span is not None:   # report what belongs to this transmission only
            i, j = span
            end = start + int(round((last[j] + 1) * frame_len))
            return _Attempt(tokens[i : j + 1], post[i : j + 1], None, end, n, **extra)
        return _Attempt(tokens, post, None, end, n, **extra)

    def _recover(self, p: _Pending) -> _Attempt | None:
        """Last chance for a detection none of whose decodes passed: CRC-aided
        list decoding (crc_search) of the best window, then of that window
        moved by RECOVER_SHIFTS (half and a quarter hop either way). Bounded:
        at most len(RECOVER_SHIFTS) + 1 windows x crc_search.max_candidates()
        candidate paths."""
        base = p.best
        if not self.recover or base is None or base.logp is None:
            return None
        windows = [base]
        for s in RECOVER_SHIFTS:
            if p.token_start + s < self._buf_start:
                continue
            att = self._decode(p, base.length, s)
            if att.segment is not None:
                self.stats["recovered"] += 1
                return att
            if att.logp is not None:
                windows.append(att)
        for w in windows:
            # Only windows whose greedy decode already framed a segment (an
            # early SOS .. EOS span): a near miss, not noise that set off the
            # detector. On 200 RT60-0.4 s windows every recovery had one.
            if not (w.tokens and w.tokens[0] == vocab.SOS and w.tokens[-1] == vocab.EOS):
                continue
            for path in crc_search.flipped_paths(w.logp):
                att = self._read(p, w.logp, path, w.n_real, w.length, w.shift)
                if att.segment is not None:
                    self.stats["recovered"] += 1
                    log.debug("detection at %.2f s recovered by the CRC list search",
                              p.chirp_start / SR)
                    return att
        return None

    def _snr_db(self, p: _Pending, end: int) -> float | None:
        if p.noise_power is None or p.noise_power <= 1e-12:
            return None
        x = self._slice(p.token_start, max(end, p.token_start + HOP)).astype(np.float64)
        if x.size == 0:
            return None
        sig = float(np.mean(x**2)) - p.noise_power
        return 10.0 * math.log10(max(sig, 1e-3 * p.noise_power) / p.noise_power)

    # -- results ------------------------------------------------------------
    def _accept(self, p: _Pending, att: _Attempt) -> list[Message]:
        seg = att.segment
        assert seg is not None
        self.stats["segments"] += 1
        key = (seg.msg_id, seg.count)
        info = self._seg_info.pop(key, {})
        horizon = p.chirp_start - int(self.reassembler.timeout_s * SR)
        info = {i: s for i, s in info.items() if s.chirp_start >= horizon}
        info[seg.index] = _SegInfo(p.chirp_start, att.end, att.posteriors, self._snr_db(p, att.end))
        self._seg_info[key] = info
        while len(self._seg_info) > 64:
            self._seg_info.popitem(last=False)
        ids = self.reassembler.add(seg, p.token_start / SR)
        log.debug("segment %d/%d of msg %d at %.2f s (%d tokens, window %.2f s)", seg.index + 1,
                  seg.count, seg.msg_id, p.chirp_start / SR, len(seg.payload), att.length / SR)
        if ids is None:
            return []
        self._seg_info.pop(key, None)
        parts = [info[i] for i in sorted(info) if i < seg.count]
        posts = [q for s in parts for q in s.posteriors]
        snrs = [s.snr_db for s in parts if s.snr_db is not None]
        self.stats["valid"] += 1
        return [Message(
            text=vocab.decode(ids), tokens=list(ids), valid=True,
            start_s=min(s.chirp_start for s in parts) / SR,
            end_s=max(s.end for s in parts) / SR,
            confidence=float(np.mean(posts)) if posts else 0.0,
            snr_db=float(np.mean(snrs)) if snrs else None,
            segments=seg.count, msg_id=seg.msg_id)]

    def _reject(self, p: _Pending) -> list[Message]:
        att = p.best
        if att is None or len(att.tokens) < self.min_invalid_tokens:
            return []
        self.stats["invalid"] += 1
        payload = _guess_payload(att.tokens)
        log.debug("detection at %.2f s failed its checks (%d tokens)", p.chirp_start / SR,
                  len(att.tokens))
        return [Message(text=vocab.decode(payload), tokens=payload, valid=False,
                        start_s=p.chirp_start / SR, end_s=max(att.end, p.token_start) / SR,
                        confidence=att.confidence, snr_db=self._snr_db(p, att.end),
                        segments=1, msg_id=None)]

