"""Receiver: a stream of microphone samples -> decoded Artoo messages.

Pipeline per segment transmission::

    PreambleScanner (chirp)  ->  window that starts at the first token
    -> undo clock drift (np.interp)  -> normalize_rms -> logmel
    -> ASR (ONNX) log-probs -> greedy CTC -> framing.parse_segment (CRC)
    [-> on failure, with artoo.json asr_stretch: the other reading (the
        log-mel's frames repeated, for chips shorter than the trained one),
        the surer one kept (Receiver._choose_reading)]
    [-> on failure: lengths m +- 1 (align.constrained_path) and erasures
        of the least certain symbols, framing.decode_word]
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
  detection. Once the full window has arrived it is read with the full FEC
  schedule, and combined with earlier failed copies if no earlier detection
  is still pending (``_last_reads``). Otherwise it is finalised once the
  detector's latency has passed too (so a later chirp inside the window has
  cut it), or at the next flush()/skip(); a final failure with at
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
from collections import OrderedDict, deque
from dataclasses import asdict, dataclass, field
from typing import Any, Callable, Iterable, Sequence

import numpy as np

from . import align, equalize, framing, profiles, vocab
from .auth import Key, ReplayGuard
from .config import AUDIO, FRAME, FrameConfig
from .expect import Expected, match as match_expected
from .mel import logmel, normalize_rms, stretch_frames
from .preamble import DEFAULT_BLOCK, DEFAULT_THRESHOLD, MIN_SPACING_S, PreambleScanner, chirp

log = logging.getLogger(__name__)

__all__ = ["Message", "Receiver", "max_window_samples"]

SR = AUDIO.sample_rate
HOP = AUDIO.hop
def max_window_samples(frame: FrameConfig = FRAME) -> int:
    """Longest ASR window after a first token (receiver samples)."""
    model = frame.max_tts_frames * HOP
    return int(math.ceil(model * (1.0 + frame.max_drift))) + int(round(frame.tail_s * SR))


def _chirp_guard_samples(frame: FrameConfig = FRAME) -> int:
    """Chirp start -> first token."""
    return len(chirp(frame)) + int(round(frame.guard_s * SR))


def report_latency_samples(frame: FrameConfig = FRAME) -> int:
    """Chirp start -> its detection reported, at most: one scanner block, its
    peak-picking spacing, and the chirp with its guard (twice: the window
    must end after any chirp inside it could be reported)."""
    return DEFAULT_BLOCK + int(round(MIN_SPACING_S * SR)) + 2 * _chirp_guard_samples(frame)


def decided_within_s(frame: FrameConfig = FRAME) -> float:
    """The latest a detection is decided after its chirp starts: its full
    window has arrived (first token + max_window_samples) and the reporting
    latency passed. A peer's answer may start this late."""
    return (_chirp_guard_samples(frame) + max_window_samples(frame) + report_latency_samples(frame)) / SR


@dataclass
class Message:
    """One received message (or, with valid=False, a detection that failed its
    checks, or a message refused for the ``reason`` given)."""

    text: str
    tokens: list[int]          # payload ids (for invalid ones: a best-effort guess)
    valid: bool
    start_s: float             # chirp of the first segment, stream seconds
    end_s: float               # last token of the last segment, stream seconds
    confidence: float          # mean max posterior over the emitted tokens, 0..1
    snr_db: float | None       # window power vs noise before the chirp; None if unmeasurable
    segments: int
    sender: int | None = None  # "from" in JSON
    dest: int | None = None    # "to" in JSON; None = broadcast
    seq: int | None = None
    authenticated: bool = False
    corrected: int = 0         # symbols the FEC corrected, all segments
    reason: str | None = None  # why a message is not valid ("duplicate": a copy of one delivered)
    ack: int | None = None     # an acknowledgement (framing.ack_payload) of this seq of ``dest``

    def to_dict(self) -> dict:
        d = asdict(self)
        sender, dest = d.pop("sender"), d.pop("dest")
        head = {k: d.pop(k) for k in ("text", "tokens", "valid")}
        d = {**head, "from": sender, "to": dest, **d}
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
    full_done: bool = False    # already given the full schedule (Receiver._early)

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
    noise_mel: np.ndarray | None = None   # mean mel power before the chirp (equalize)
    tried: set = field(default_factory=set)
    best: _Attempt | None = None
    longest: _Attempt | None = None
    attempts: list = field(default_factory=list)   # every window decoded (<= EARLY_ATTEMPTS)
    full_runs: int = 0         # windows given the full schedule so far (<= FINAL_WINDOWS in all)
    # how the ASR reads this detection's windows: each log-mel frame this many
    # times (1: plainly; Receiver._choose_reading); None until first chosen
    stretch: int | None = None
    final_read: bool = False   # _final's schedule has run (Receiver._last_reads: once)
    combined: bool = False     # the combined reads have run (once)
    # (word, level, erasures) -> decode_word result: windows of one detection
    # often read the same tokens, and a word is never worth decoding twice
    memo: dict = field(default_factory=dict)

    @property
    def reading(self) -> int:
        """The stretch this detection's reads use now (plain until chosen)."""
        return self.stretch or 1


@dataclass
class _SegInfo:
    chirp_start: int
    end: int
    posteriors: list[float]
    snr_db: float | None


def _reading_confidence(lp: np.ndarray) -> float:
    """Mean over CTC frames of the best label's log-probability (blank
    included): how sure the ASR is of a reading. A reading at the wrong chip
    is unsure throughout (benchmarks/chip_stretch.py: 0.05-0.5 nats a frame
    below the right one's on whole segments, in noise down to -5 dB)."""
    return float(np.mean(np.max(lp, axis=1))) if lp.size else -np.inf


def _margins(lp: np.ndarray, frames: np.ndarray, labels: Sequence[int]) -> np.ndarray:
    """Per token: log-prob of its label minus the best other non-blank label,
    at the token's best frame (low = a likely error, erased first)."""
    if len(labels) == 0:
        return np.zeros(0, np.float32)
    rows = lp[frames]
    lab = np.asarray(labels, np.int64)
    chosen = rows[np.arange(len(lab)), lab]
    other = rows.copy()
    other[:, vocab.BLANK] = -np.inf
    other[np.arange(len(lab)), lab] = -np.inf
    return (chosen - other.max(axis=1)).astype(np.float32)


ALIGN_LAG = 48   # samples: how far two copies' detected token starts may disagree
ALIGN_SPAN = 1 << 15   # samples (2 s) of each window the correlation looks at
ALIGN_SKIP = 6400      # samples (0.4 s: SOS and the header) the score leaves out
DECODED_MATCH = 10.0   # _align score above which a window is taken for a copy of a decoded one


def _align(cur: np.ndarray, x: np.ndarray, max_lag: int = ALIGN_LAG) -> tuple[int, float]:
    """(lag, score): ``cur[t] ~ x[t - lag]`` at the peak of the phase-only
    (PHAT) cross-correlation in the token band within +-``max_lag``, and that
    peak over the spread of the correlation far from it (about 3 for
    unrelated noise). Whitening matters: plain correlation is dominated by
    low-frequency noise. The first ``ALIGN_SKIP`` samples are left out: the
    SOS and header tokens of one sender's frames are the same audio. Measured
    on 10 message pairs, both copies at -7.5 dB: copies 13.6-31.5, different
    frames (and ACKs of other seqs) at most 6.0; both at -10 dB: 10.6-22.4
    and 3.8."""
    m = min(len(x), len(cur), ALIGN_SPAN)
    skip = ALIGN_SKIP if m >= 2 * ALIGN_SKIP else 0
    a, b = cur[skip:m], x[skip:m]
    m -= skip
    if m < HOP * 4:
        return 0, 0.0
    nfft = 1 << int(np.ceil(np.log2(2 * m + 1)))
    cross = np.fft.rfft(a, nfft) * np.conj(np.fft.rfft(b, nfft))
    f = np.fft.rfftfreq(nfft, 1.0 / SR)
    cross = np.where((f > 300.0) & (f < 4000.0), cross / (np.abs(cross) + 1e-20), 0.0)
    xc = np.fft.irfft(cross, nfft)
    lags = np.r_[xc[: max_lag + 1], xc[-max_lag:]]
    k = int(np.argmax(lags))
    lag = k if k <= max_lag else k - len(lags)
    far = np.r_[xc[4 * max_lag: m // 2], xc[-(m // 2): -4 * max_lag]]
    spread = float(np.std(far)) if far.size else 0.0
    return lag, float(lags[k]) / spread if spread > 0 else 0.0


def _coherent_mean(olds: list[np.ndarray], cur: np.ndarray, max_lag: int = ALIGN_LAG,
                   lags: list[int] | None = None) -> np.ndarray:
    """Sample-aligned mean of identical transmissions heard in independent
    noise (each old copy shifted onto ``cur`` by its ``lags`` entry, found by
    :func:`_align` when not given): the signal adds in phase, the noise does
    not, so k copies read like one at +10 log10(k) dB."""
    n = len(cur)
    acc = cur.astype(np.float64).copy()
    cnt = np.ones(n)
    for j, x in enumerate(olds):
        m = min(len(x), n)
        if m < HOP * 4:
            continue
        lag = lags[j] if lags is not None else _align(cur, x, max_lag)[0]
        lo, hi = max(0, lag), min(n, m + lag)
        acc[lo:hi] += x[lo - lag: hi - lag]
        cnt[lo:hi] += 1
    return (acc / cnt).astype(np.float32)


def _length_candidates(lp: np.ndarray, body: list[int], marg: np.ndarray, peak: np.ndarray,
                       f0: int, f1: int, n: int) -> list[tuple[list[int], np.ndarray, bool]]:
    """Words of length n = m +- 1 or m +- 2 from a greedy body of m tokens, as
    (word, margins, is_greedy). Chips are evenly spaced in time, so a lost
    token leaves the widest gap between token peaks and an extra one sits in
    the narrowest. For m +- 1 the framing.LENGTH_CANDIDATES - 1 most likely
    places get an erased filler (lost) or lose their less certain token
    (extra). For m +- 2 (framing.WIDE_CANDIDATES - 1 = one word): both
    fillers go into the widest gap (a tripled token read once, or the last
    two swallowed by the tail), or the two narrowest gaps each lose a token.
    The last candidate is always the length-constrained CTC path
    (align.constrained_path)."""
    m = len(body)
    out: list[tuple[list[int], np.ndarray, bool]] = []
    k = framing.LENGTH_CANDIDATES - 1
    fill = framing.SPEAKABLE[0]

    def insert(gaps: list[int]) -> tuple[list[int], np.ndarray, bool]:
        word, wm = list(body), list(marg)
        for g in sorted(gaps, reverse=True):     # the filler goes before body[g]
            word.insert(g, fill)
            wm.insert(g, -np.inf)
        return word, np.asarray(wm, np.float32), False

    def drop(pairs: list[int]) -> tuple[list[int], np.ndarray, bool]:
        gone = {g if marg[g] <= marg[g + 1] else g + 1 for g in pairs}
        keep = [i for i in range(m) if i not in gone]
        return [body[i] for i in keep], marg[keep], False

    # gaps between token peaks (and the span's ends), widest first / narrowest first
    wide = np.argsort(-np.diff(np.concatenate(([f0 - 1], peak, [f1]))), kind="stable")
    narrow = np.argsort(np.diff(peak), kind="stable")
    if m >= 1 and n == m + 1:
        out += [insert([int(g)]) for g in wide[:k]]
    elif m >= 2 and n == m - 1:
        out += [drop([int(g)]) for g in narrow[:k]]
    elif m >= 2 and n == m + 2:
        out.append(insert([int(wide[0])] * 2))
    elif m >= 4 and n == m - 2:
        pairs = [int(narrow[0])]
        pairs += [int(g) for g in narrow[1:] if abs(int(g) - pairs[0]) > 1][:1]
        if len(pairs) == 2:
            out.append(drop(pairs))
    al = align.constrained_path(lp[f0:f1], n, allowed=_SPEAKABLE_MASK) if f1 > f0 else None
    if al is not None:
        out.append((list(al.tokens), np.asarray(al.margin, np.float32), False))
    return out


_SPEAKABLE_MASK = np.zeros(vocab.VOCAB_SIZE, bool)
_SPEAKABLE_MASK[list(framing.SPEAKABLE)] = True


class Receiver:
    """Streaming decoder. ``feed(chunk)`` any number of samples (float, mono,
    at ``sample_rate``), get the messages completed so far; ``flush()`` at the
    end of the stream decodes whatever is pending.

    ``bundle``: anything with ``asr_logits(mel (T, 40)) -> (T', 128)`` log-probs
    (a :class:`edge_runtime.inference.ModelBundle` or a test stand-in); when
    omitted the ONNX models are loaded from ``models_dir``.

    ``stats``: detections, decodes, segments (valid), valid (messages),
    invalid, recovered (segments saved by the CRC list search), slot_words
    (segments only the slot words decoded), overflows,
    skipped_samples, late (detections whose audio had already left the
    buffer: should stay 0).
    """

    def __init__(self, models_dir: str | None = None, bundle: Any = None, threads: int = 1,
                 sample_rate: int = AUDIO.sample_rate, *, threshold: float = DEFAULT_THRESHOLD,
                 early_step_s: float = 0.5, dedupe_s: float = 10.0, retry_s: float = framing.RETRY_S,
                 min_invalid_tokens: int = 4, recover: bool = True, equalize: bool = True,
                 my_id: int | None = None, accept_from: Iterable[int] | None = None,
                 key: Key | None = None, replay_state: str | None = None,
                 levels: Sequence[int] = framing.LEVELS, combine_s: float = 30.0) -> None:
        if bundle is None:
            from .inference import ModelBundle  # lazy: onnxruntime import is slow on a Pi

            bundle = ModelBundle.load(models_dir, threads=threads, roles=("asr",))
        self.bundle = bundle
        # The bundle's manifest settings (lead and tail, the detector's drift
        # search); a stand-in without them gets the runtime's.
        self.frame: FrameConfig = getattr(bundle, "frame", FRAME)
        if int(sample_rate) <= 0:
            raise ValueError(f"sample_rate must be positive, got {sample_rate}")
        self.sample_rate = int(sample_rate)
        self._resampler = None if self.sample_rate == SR else self._new_resampler()
        self.threshold = float(threshold)
        self.early_step = max(HOP, int(round(early_step_s * SR)))
        self.min_invalid_tokens = int(min_invalid_tokens)
        self.window = max_window_samples(self.frame)
        self.min_len = int(round(0.5 * SR))                  # shortest early window
        self.noise_len = int(round(0.2 * SR))                 # noise look-back before a chirp
        self.noise_guard = int(round(0.01 * SR))
        self.quiet_hops = int(round(0.15 * SR / HOP))         # silence that ends the tokens
        self.tail_pad = int(round(0.08 * SR))                 # kept after the last loud hop
        self.max_sos = int(round(0.3 * SR))                   # SOS must be emitted this early
        self.recover = bool(recover)
        self.equalize = bool(equalize)
        # Link layer: which messages are ours, who we listen to, the shared key.
        self.my_id = None if my_id is None else int(my_id)
        self.accept_from = None if accept_from is None else frozenset(int(a) for a in accept_from)
        self.key = key
        self.replay = ReplayGuard(replay_state) if key is not None else None
        lv = [int(x) for x in levels]
        if not lv or any(x not in framing.LEVELS for x in lv):
            raise ValueError(f"levels must be a non-empty subset of {framing.LEVELS}, got {levels}")
        # the default level first: most traffic uses it
        self.levels = tuple(sorted(dict.fromkeys(lv), key=lambda x: x != framing.DEFAULT_LEVEL))
        # Slot words (_slot_words): one grid per distinct chip (mel frames a
        # token) of the profiles this bundle's ASR reads; a stand-in without
        # the list reads the default profile's.
        self.slot_fpts = profiles.chip_frames(getattr(bundle, "profiles", None))
        # Stretched reads (artoo.json "asr_stretch"): a window that fails is
        # also read the other way (plain, or from its log-mel with every frame
        # repeated), and the detection keeps the reading the ASR is surer of.
        self.asr_stretch = int(getattr(bundle, "asr_stretch", 1))
        # ASR input cap (after undoing drift): the model window plus the tail
        self.max_model_samples = self.frame.max_tts_frames * HOP + int(round(self.frame.tail_s * SR))
        self.latency = report_latency_samples(self.frame)
        self.capacity = self.window + self.latency + self.noise_len + _chirp_guard_samples(self.frame) + SR
        self.reassembler = framing.Reassembler(dedupe_s=dedupe_s, retry_s=retry_s)
        self.stats = dict(detections=0, decodes=0, segments=0, valid=0, invalid=0,
                          recovered=0, corrected=0, not_for_us=0, refused=0, duplicates=0,
                          acks=0, own=0, combined=0, equalized=0, dereverberated=0, matched=0, overflows=0, skipped_samples=0,
                          late=0, stale_combined=0, inside=0, second_opinion=0, slot_words=0,
                          stretched=0)
        # per sender: (chirp sample, seq) of its latest data frame heard (_superseded)
        self._heard_data: dict[int, tuple[int, int]] = {}
        self._buf = np.zeros(0, np.float32)
        self._buf_start = 0            # absolute index of self._buf[0]
        self._end = 0                  # absolute index just past the last sample
        self._scanner = PreambleScanner(threshold=self.threshold, frame=self.frame)
        self._scan_offset = 0          # absolute index of the scanner's sample 0
        self._pending: list[_Pending] = []
        self.recent_chirps: deque[float] = deque(maxlen=16)   # chirp starts (stream s), newest last
        # stream time until which a message's next segment is still due (a
        # segment other than the last was decoded): tail + gap + lead + chirp
        self.more_until = -1.0
        self.segment_gap_s = self.frame.tail_s + 0.5 + self.frame.lead_s + self.frame.preamble_s
        # failed detections kept for combining with a later copy (_combine):
        # (chirp start, the audio of its longest window)
        self._failed: deque[tuple[int, np.ndarray]] = deque(maxlen=8)
        # ... and decoded ones: a later copy that fails alone (a retry whose
        # ACK is owed again) is read with the copy that was decoded
        self._decoded: deque[tuple[int, np.ndarray]] = deque(maxlen=4)
        # (chirp start, token end) of the segments decoded lately (_inside_decoded)
        self._spans: deque[tuple[int, int]] = deque(maxlen=8)
        self.combine_s = float(combine_s)
        self._seg_info: OrderedDict[tuple[int, int], dict[int, _SegInfo]] = OrderedDict()
        self._expected: dict[Any, Expected] = {}
        # end times (stream s) of frames an ACK may answer that are not ours to
        # answer: data to another robot, or a detection that failed its checks
        # (a link keeps the air free for that ACK: LinkTiming.nav_s)
        self.nav_events: deque[float] = deque(maxlen=16)

    # ------------------------------------------------------------------ public
    def expect(self, key: Any, frame: Expected) -> None:
        """Watch for ``frame`` (an :class:`edge_runtime.expect.Expected`, e.g.
        the ACK a link waits for): a detection that fails its checks is also
        matched against it (:func:`edge_runtime.expect.match`) and, if it
        matches, reported as that frame. ``key`` names it for :meth:`unexpect`."""
        self._expected[key] = frame

    def unexpect(self, key: Any) -> None:
        """Stop watching for the frame registered under ``key`` (no error if none)."""
        self._expected.pop(key, None)

    @property
    def time_s(self) -> float:
        """Stream time (seconds) of the end of the audio fed so far."""
        return self._end / SR

    @property
    def pending(self) -> int:
        return len(self._pending)

    @property
    def pending_chirps(self) -> list[float]:
        """Chirp starts (stream seconds) of the detections still being decoded.
        Not one whose whole window, full schedule and combined reads have all
        failed already (``_last_reads``): only a greedy read of its window cut
        by a later chirp is left, so a link may answer before its final (an
        owed ACK waits while a later frame is undecided)."""
        return [p.chirp_start / SR for p in self._pending if not (p.final_read and p.combined)]

    @property
    def buffered_samples(self) -> int:
        return len(self._buf)

    def _new_resampler(self) -> Any:
        from .audio_io import StreamResampler   # soundfile is not needed at 16 kHz

        return StreamResampler(self.sample_rate, SR)

    def feed(self, chunk: np.ndarray) -> list[Message]:
        """Add samples; returns the messages that became complete."""
        x = np.asarray(chunk, dtype=np.float32)
        if x.ndim == 2:                      # (n, channels)
            from .audio_io import downmix

            x = downmix(x) if x.shape[1] else np.zeros(0, np.float32)
        x = x.reshape(-1)
        if x.size and not np.all(np.isfinite(x)):
            x = np.nan_to_num(x, nan=0.0, posinf=1.0, neginf=-1.0)
        if self._resampler is not None:
            x = self._resampler.process(x)
        return self._feed16(x)

    def flush(self) -> list[Message]:
        """End of stream: decode every pending detection with the audio there is.
        The receiver stays usable (stream time continues)."""
        out: list[Message] = []
        if self._resampler is not None:
            out += self._feed16(self._resampler.flush())
            self._resampler = self._new_resampler()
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
        self._scanner = PreambleScanner(threshold=self.threshold, frame=self.frame)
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

    def _noise_mel(self, chirp_start: int) -> np.ndarray | None:
        if not self.equalize:
            return None
        a = max(chirp_start - self.noise_len, self._buf_start, 0)
        return equalize.noise_mel(self._slice(a, chirp_start - self.noise_guard))

    def _new_detections(self, dets: list) -> list[Message]:
        for d in dets:
            chirp_start = int(d.chirp_start) + self._scan_offset
            token_start = int(d.token_start) + self._scan_offset
            self.stats["detections"] += 1
            self.recent_chirps.append(chirp_start / SR)
            if token_start < self._buf_start:
                self.stats["late"] += 1
                log.warning("detection at %.2f s arrived after its audio left the buffer",
                            chirp_start / SR)
            # The earlier window stops before this chirp, unless only the room
            # rule found it: token audio sometimes passes that rule, and cutting
            # a message short for it would lose the message.
            for p in self._pending:
                if p.token_start < chirp_start and not d.room:
                    p.limit = min(p.limit, chirp_start)
            p = _Pending(chirp_start=chirp_start, token_start=token_start,
                         drift=float(d.drift), score=float(d.score),
                         limit=token_start + self.window,
                         noise_power=self._noise_power(chirp_start), next_len=self.min_len,
                         noise_mel=self._noise_mel(chirp_start))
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
            att = self._last_reads(p, n_av, combine=True)
            if att is not None:
                return True, self._accept(p, att)
            self._remember_failed(p)
            return True, self._reject(p)
        if n_av < self.min_len:
            return False, []
        if self._end >= p.limit and not p.final_read and p.limit - p.token_start == self.window:
            # the whole window is here: read it with the full schedule now
            # rather than after the scanner's latency (~1.8 s more). Not a
            # window a later chirp has cut: its final comes within that
            # latency of the cut anyway, and reads the windows fitted to it.
            # Combining waits for an earlier copy still pending (a robust
            # profile's): the pool is complete only once it is decided
            att = self._last_reads(p, n_av, combine=not any(q.chirp_start < p.chirp_start for q in self._pending))
            if att is not None and att.segment is not None:
                return True, self._accept(p, att)
            return False, []
        reliable, end = self._energy_end(p, avail)
        if end is not None:
            n = min(end + self.tail_pad, p.limit) - p.token_start
            if self._key(n) not in p.tried:
                att = self._early(p, self._attempt(p, n))
                if att.segment is not None:
                    return True, self._accept(p, att)
            return False, []
        if not reliable and n_av >= p.next_len:
            p.next_len = n_av + self.early_step
            att = self._early(p, self._attempt(p, n_av))
            if att.segment is not None:
                return True, self._accept(p, att)
        return False, []

    def _closed(self, p: _Pending, w: _Attempt) -> bool:
        """Does ``w`` hold a whole SOS..EOS span with audio after its EOS?
        (A window cut inside the tokens ends in an EOS the ASR adds at the edge.)"""
        return (w.logp is not None and bool(w.tokens) and w.tokens[0] == vocab.SOS
                and w.tokens[-1] == vocab.EOS
                and p.token_start + w.shift + w.length - w.end >= self.tail_pad)

    def _early(self, p: _Pending, att: _Attempt) -> _Attempt:
        """A failed window whose span is closed gets the full schedule now,
        not at the detection's end (up to ~3 s later): a link's ACK is owed
        as soon as the frame can be read. Such runs count against
        framing.FINAL_WINDOWS, so the false-accept budget does not grow."""
        if (att.segment is not None or not self.recover or p.full_runs >= framing.FINAL_WINDOWS
                or not self._closed(p, att)):
            return att
        assert att.logp is not None
        p.full_runs += 1
        att.full_done = True
        full = self._read(p, att.logp, att.logp.argmax(axis=1), att.n_real, att.length, att.shift,
                          full=True)
        if full.segment is not None:
            self.stats["recovered"] += 1
            log.debug("detection at %.2f s decoded early by the full FEC schedule", p.chirp_start / SR)
            return full
        return att

    def _last_reads(self, p: _Pending, n: int, combine: bool) -> _Attempt | None:
        """The reads a detection gets once its whole window is in: that window
        (``n`` samples from its first token) greedy, ``_final``'s full
        schedule, and with ``combine`` the combined reads of ``_combine``,
        each at most once, so that the false-accept budget counts them once.
        Run as soon as an uncut window has arrived, not a scanner latency
        later (~1.8 s): at mixed noise -7.5 dB most frames that decode at all
        decode only here (the ASR reads the noise after the tokens as more
        tokens, so no early window closes; the full schedule's
        length-constrained paths read them), and waiting put them ~5.1 s
        after the chirp, a link's ACK past its sender's wait (docs/link.md).
        A chirp found later inside the window cuts it too late for these
        reads; the final then only tries the cut window greedily (and
        combines, if that was not done yet)."""
        if n > 0 and self._key(n) not in p.tried:
            att = self._attempt(p, n)
            if att.segment is not None:
                return att
        att = None
        if not p.final_read:
            p.final_read = True
            att = self._final(p)
        if att is None and combine and not p.combined:
            p.combined = True
            att = self._combine(p)
        return att

    @staticmethod
    def _key(n: int) -> int:
        return int(n) // HOP

    # -- decoding -----------------------------------------------------------
    def _attempt(self, p: _Pending, n: int) -> _Attempt:
        if len(p.tried) >= framing.EARLY_ATTEMPTS:   # the false-accept budget counts these
            return _Attempt([], [], None, p.token_start, n)
        p.tried.add(self._key(n))
        att = self._decode(p, n)
        if att.segment is None and att.logp is not None:
            att = self._choose_reading(p, att)
        if att.segment is None and self._expected and att.logp is not None:
            att = self._match(p, att)
        p.attempts.append(att)
        if p.best is None or att.score > p.best.score:
            p.best = att
        if p.longest is None or att.length >= p.longest.length:
            p.longest = att
        return att

    def _decode(self, p: _Pending, n: int, shift: int = 0) -> _Attempt:
        self.stats["decodes"] += 1
        start = p.token_start + shift
        lp, n_real = self._asr(self._slice(start, start + n), p.drift, start, p.noise_mel,
                               stretch=p.reading)
        if lp is None:
            return _Attempt([], [], None, start, n, shift=shift)
        return self._read(p, lp, lp.argmax(axis=1), n_real, n, shift)

    def _choose_reading(self, p: _Pending, att: _Attempt) -> _Attempt:
        """With ``asr_stretch`` k > 1, the other reading of a window that
        failed (``att``): read plainly, or from its log-mel with every frame
        repeated k times, which is how a receiver trained on 60 ms chips reads
        30 ms ones. The reading whose frames the ASR is surer of
        (:func:`_reading_confidence`, over the same audio) becomes the
        detection's (``p.stretch``): every later read starts with it, and the
        final schedule, the combined reads and the second opinion use it.
        The other reading's greedy word is tried at a detection's first failed
        window whichever reading wins (a fast message whose stretched word
        decodes although its plain read looked surer), and later only when
        that reading wins. Every such word is one of the detection's
        framing.EARLY_ATTEMPTS, and the full-schedule reads are counted per
        window whatever their reading, so framing.false_accept_bound holds
        as it is. Deciding at every failed window, not once, lets a longer
        window overrule a short first one (the misreadings of one-shot
        choices on 0.6 s windows: docs/profiles.md)."""
        first = p.stretch is None
        cur = p.stretch = p.reading
        if self.asr_stretch <= 1 or len(p.tried) >= framing.EARLY_ATTEMPTS:
            return att
        other = self.asr_stretch if cur == 1 else 1
        start = p.token_start + att.shift
        self.stats["decodes"] += 1
        lp, n_real = self._asr(self._slice(start, start + att.length), p.drift, start, p.noise_mel,
                               stretch=other)
        if lp is None:
            return att
        assert att.logp is not None
        (st, st_n), (pl, pl_n) = ((lp, n_real), (att.logp, att.n_real)) if other > 1 else \
            ((att.logp, att.n_real), (lp, n_real))
        # over the same audio: a stretched read is capped at half the model
        # window, and the plain read's frames past that (a long window's
        # reverberant or noisy end) would weigh on its confidence alone
        pl = pl[: max(1, int(round(pl.shape[0] * min(1.0, st_n / max(pl_n, 1)))))]
        stretched_surer = _reading_confidence(st) > _reading_confidence(pl)
        other_wins = stretched_surer == (other > 1)
        if not (other_wins or first):
            return att
        p.tried.add(-len(p.tried) - 1)       # an early attempt of its own (never a window key)
        alt = self._read(p, lp, lp.argmax(axis=1), n_real, att.length, att.shift)
        if alt.segment is None and not other_wins:
            return att
        p.stretch = other
        self.stats["stretched"] += other > 1
        return alt

    def _asr(self, x: np.ndarray, drift: float, start: int,
             noise_mel: np.ndarray | None = None, flip_late: bool = False,
             stretch: int = 1) -> tuple[np.ndarray | None, int]:
        """CTC log-posteriors of the window ``x`` (receiver samples from
        ``start``, resampled by the detection's ``drift``), and the receiver
        samples they span; (None, 0) for a window too short or a model failure.
        ``noise_mel``: the noise before the chirp, for the tilt equaliser.
        ``flip_late``: the other side of the late-tail gate (``_second_opinion``).
        ``stretch``: every log-mel frame this many times (``_choose_reading``)."""
        n_real = len(x)
        ratio = 1.0
        if abs(drift) > 1e-3 and n_real > 1:
            ratio = 1.0 + drift
            m = int(round(n_real / ratio))
            pos = np.arange(m, dtype=np.float64) * ratio
            x = np.interp(pos, np.arange(n_real, dtype=np.float64), x).astype(np.float32)
        cap = self.max_model_samples // stretch   # never longer than the model's window + tail
        if len(x) > cap:
            x = x[:cap]
            n_real = min(n_real, int(round(len(x) * ratio)))
        if len(x) < HOP * 4:
            return None, 0
        try:
            if self.equalize:
                xn = normalize_rms(x)
                gain2 = float(np.mean(xn.astype(np.float64) ** 2) / max(np.mean(x.astype(np.float64) ** 2), 1e-20))
                feats, fix, late = equalize.equalized_logmel(xn, None if noise_mel is None else noise_mel * gain2,
                                                             flip_late=flip_late)
                self.stats["equalized"] += bool(fix)
                self.stats["dereverberated"] += late
            else:
                feats = logmel(normalize_rms(x))
            feats = stretch_frames(feats, stretch)
            lp = np.asarray(self.bundle.asr_logits(feats), np.float32)
        except Exception as e:  # a model failure must not stop the stream
            log.warning("ASR failed on the window at %.2f s: %s", start / SR, e)
            return None, 0
        if lp.ndim != 2 or lp.shape[0] == 0:
            return None, 0
        # a no-op for the bundle's log-probs; stand-ins may return logits
        return align.log_softmax(lp), n_real

    def _match(self, p: _Pending, att: _Attempt) -> _Attempt:
        """``att`` as the expected frame it matches, if any (module expect)."""
        assert att.logp is not None
        frame_len = att.n_real / att.logp.shape[0]
        for exp in self._expected.values():
            al = match_expected(att.logp, exp, frame_len)
            if al is None:
                continue
            seg = framing.decode_word(exp.tokens[1:-1].tolist(), exp.level)
            if seg is None:        # not a codeword at that level: a caller's mistake
                log.warning("expected frame %s is not a level-%d codeword", exp.tokens.tolist(), exp.level)
                continue
            self.stats["matched"] += 1
            end = p.token_start + att.shift + int(round((int(al.frames[-1]) + 1) * frame_len))
            log.debug("detection at %.2f s matched an expected frame", p.chirp_start / SR)
            return _Attempt(exp.tokens.tolist(), [float(v) for v in al.posterior], seg, end,
                            att.length, logp=att.logp, n_real=att.n_real, shift=att.shift)
        return att

    def _final(self, p: _Pending) -> _Attempt | None:
        """Last chance for a detection none of whose greedy decodes passed: the
        full candidate schedule (``_decode_span(full=True)``) on a window
        fitted to the most confident SOS..EOS span (ending tail_pad after its
        EOS), then on the windows with the most confident closed spans, then
        the best and the longest (at most framing.FINAL_WINDOWS in all)."""
        if not self.recover:
            return None
        # Windows whose span is closed by an EOS, most confident first (the
        # posterior *sum* of p.best favours long windows full of noise tokens).
        # A window cut inside the tokens ends in an EOS the ASR adds at the
        # edge: only spans with audio after their EOS count as complete.
        closed = sorted((w for w in p.attempts if self._closed(p, w)), key=lambda w: -w.confidence)
        windows: list[_Attempt] = []
        if closed:
            # the window the ASR was trained on ends just after the tokens:
            # one tail_pad after the EOS of the most confident span
            n_fit = min(closed[0].end + self.tail_pad, p.limit) - p.token_start
            if n_fit >= self.min_len and self._key(n_fit) not in {self._key(w.length) for w in closed}:
                windows.append(self._decode(p, n_fit))
        windows += closed
        for w in (p.best, p.longest):
            if w is not None and w.logp is not None and all(w is not v for v in windows):
                windows.append(w)
        first = next((w for w in windows if w.logp is not None), None)
        # windows read early (``_early``) already had it, and count in the budget;
        # a window whose ASR call failed has nothing to read
        windows = [w for w in windows if not w.full_done and w.logp is not None]
        for w in windows[: max(0, framing.FINAL_WINDOWS - p.full_runs)]:
            lp = w.logp
            att = self._read(p, lp, lp.argmax(axis=1), w.n_real, w.length, w.shift, full=True)
            if att.segment is not None:
                self.stats["recovered"] += 1
                log.debug("detection at %.2f s decoded by the full FEC schedule", p.chirp_start / SR)
                return att
        return self._second_opinion(p, first) if first is not None else None

    def _full_read(self, p: _Pending, lp: np.ndarray, n_real: int, length: int, shift: int) -> _Attempt:
        """The full FEC schedule on a fresh ASR read (combined or second
        opinion), then, if it fails, the frames a link expects (an ACK;
        counted in expect.false_match_bound)."""
        att = self._read(p, lp, lp.argmax(axis=1), n_real, length, shift, full=True)
        if att.segment is None and self._expected and att.logp is not None:
            att = self._match(p, att)
        return att

    def _second_opinion(self, p: _Pending, w: _Attempt) -> _Attempt | None:
        """The first final window once more, through the ASR with the other
        side of the late-tail gate (module dereverb), and the full schedule
        (framing.SECOND_OPINIONS in the false-accept budget). The gate is a
        hard call on one statistic: under a diffuse RT60 2.5 s tail it lets
        some tails through, and on frames it leaves alone a suppressed read
        is a second, different look at the same audio. bench_streams
        (100 messages a row, seed 0): RT60 2.5 s 94 -> 98, mixed -5 dB
        98 -> 99, sim. room 1 m 95 -> 97, 3 m 82 -> 84, measured rooms
        69 -> 71, no message lost, 0 wrong valid (docs/frame_v2.md)."""
        if not self.equalize or framing.SECOND_OPINIONS < 1:
            return None
        start = p.token_start + w.shift
        lp, n_real = self._asr(self._slice(start, start + w.length), p.drift, start, p.noise_mel,
                               flip_late=True, stretch=p.reading)
        if lp is None:
            return None
        att = self._full_read(p, lp, n_real, w.length, w.shift)
        if att.segment is None:
            return None
        self.stats["second_opinion"] += 1
        log.debug("detection at %.2f s decoded by the second opinion", p.chirp_start / SR)
        return att

    def _remember_failed(self, p: _Pending) -> None:
        w = p.longest
        if w is not None and w.logp is not None and w.logp.shape[0] >= 8:
            a = p.token_start + w.shift
            self._failed.append((p.chirp_start, self._slice(a, a + w.length).copy()))

    def _combine(self, p: _Pending) -> _Attempt | None:
        """Combining of copies (chase combining, as in HARQ): a link repeats
        an unacknowledged frame identically, and the robust profile speaks
        every segment three times. Copies of one transmission are the same
        audio through the same room in independent noise, so their windows,
        each from its own first token and aligned to the sample by
        cross-correlation, are averaged before the ASR (:func:`_coherent_mean`:
        k copies read like one at +10 log10 k dB). The mean goes through the
        full FEC schedule (and the expected-frame match): this detection with
        each of the framing.COMBINE_WINDOWS earlier failed detections of the
        last ``combine_s`` that correlate best with it, then with both
        (framing.COMBINED_READS reads in all, counted in
        framing.false_accept_bound and expect.false_match_bound).

        Measured against adding the copies' CTC log-posteriors instead (100
        messages at mixed noise -10 dB, each segment sent three times): 59 %
        delivered that way, 97 % with the audio mean."""
        cur = p.longest
        if not self.recover or cur is None or cur.logp is None:
            return None
        a = p.token_start + cur.shift
        cur_audio = self._slice(a, a + cur.length)
        # the earlier failures most like this one (on a shared air the copy of
        # this frame need not be the newest failure): by correlation
        horizon = p.chirp_start - int(self.combine_s * SR)

        def scored(pool: deque) -> list[tuple[float, int, int, np.ndarray, int]]:
            """(score, lag, index in pool, audio, chirp) of the pool's recent windows."""
            return [(*_align(cur_audio, audio)[::-1], i, audio, t_old)
                    for i, (t_old, audio) in enumerate(pool)
                    if t_old >= horizon and len(audio) >= HOP * 4]

        cand = scored(self._failed)
        # a decoded copy only when it is surely this frame (else a stray
        # detection would read as a copy of it: a duplicate, and a needless ACK)
        cand += [(sc, lag, -1, audio, t) for sc, lag, _, audio, t in scored(self._decoded) if sc >= DECODED_MATCH]
        best = sorted(cand, key=lambda c: -c[0])[: framing.COMBINE_WINDOWS]
        groups = [[c] for c in best] + ([best] if len(best) >= 2 else [])
        for group in groups[: framing.COMBINED_READS]:
            mean = _coherent_mean([c[3] for c in group], cur_audio, lags=[c[1] for c in group])
            lp, n_real = self._asr(mean, p.drift, a, p.noise_mel, stretch=p.reading)
            if lp is None:
                continue
            att = self._full_read(p, lp, n_real, cur.length, cur.shift)
            if att.segment is not None and self._superseded(att.segment, max(c[4] for c in group), p):
                # the old copies read alone through a different frame: that
                # message is not on the air now (its sender has moved on)
                self.stats["stale_combined"] += 1
                log.debug("combined read at %.2f s is an older message of robot %d: dropped",
                          p.chirp_start / SR, att.segment.sender)
                continue
            if att.segment is not None:
                used = {c[2] for c in group} - {-1}
                self._failed = deque((f for i, f in enumerate(self._failed) if i not in used),
                                     maxlen=self._failed.maxlen)
                self.stats["combined"] += 1
                log.debug("detection at %.2f s decoded combined with %d earlier one(s)",
                          p.chirp_start / SR, len(group))
                return att
        return None

    def _superseded(self, seg: Any, newest_copy: int, p: _Pending) -> bool:
        """Has ``seg``'s sender been heard with another data frame (another
        seq) since the newest earlier copy a combined read used? A sender
        repeats its message until it moves on (one in flight; its ACKs to
        others do not count), so a read of older copies is then stale."""
        last = self._heard_data.get(seg.sender)
        return last is not None and last[1] != seg.seq and newest_copy < last[0] < p.chirp_start

    def _read(self, p: _Pending, lp: np.ndarray, best: np.ndarray, n_real: int, n: int,
              shift: int, full: bool = False) -> _Attempt:
        """Greedy CTC collapse of the frame label path ``best``, then the
        frame's FEC decode on the span that belongs to this transmission.
        ``full``: also the final schedule (lengths m +- 1 through the
        length-constrained path, and erasures of the least certain symbols)."""
        start = p.token_start + shift
        n_out = len(best)
        run_start = np.flatnonzero(np.concatenate(([True], best[1:] != best[:-1])))
        run_last = np.append(run_start[1:], n_out) - 1
        keep = best[run_start] != vocab.BLANK
        frame_lp = lp[np.arange(n_out), best]
        run_post = np.exp(np.maximum.reduceat(frame_lp, run_start))
        tokens: list[int] = best[run_start][keep].tolist()
        post: list[float] = run_post[keep].tolist()
        first = run_start[keep]
        last = run_last[keep]
        # each token's most confident frame (for its erasure margin)
        peak = np.array([a + int(np.argmax(frame_lp[a : b + 1])) for a, b in zip(first, last)],
                        np.int64)
        frame_len = n_real / lp.shape[0]          # receiver samples per output frame
        end = start + int(round(((int(last[-1]) if len(last) else -1) + 1) * frame_len))
        extra = dict(logp=lp, n_real=n_real, shift=shift)
        # The segment starts at this window's first token: only an SOS emitted
        # in the first max_sos counts, and the span ends at the first EOS (or
        # the next SOS), so a later transmission that falls inside the window
        # (before its own chirp was reported) is never taken for this one.
        max_frame = self.max_sos * lp.shape[0] / max(n_real, 1)
        i = next((k for k, t in enumerate(tokens) if t == vocab.SOS and first[k] <= max_frame), None)
        if i is None:
            if not full or not tokens or first[0] > max_frame:
                return _Attempt(tokens, post, None, end, n, **extra)
            b0, f0 = 0, 0                      # SOS lost: the span starts at the first token
        else:
            b0, f0 = i + 1, int(last[i]) + 1
        j = next((k for k in range(b0, len(tokens)) if tokens[k] in (vocab.SOS, vocab.EOS)), None)
        if j is None and not full:
            return _Attempt(tokens, post, None, end, n, **extra)
        b1 = len(tokens) if j is None else j
        f1 = lp.shape[0] if j is None else int(first[j])
        lo = i if i is not None else b0
        hi = b1 + 1 if j is not None else b1
        span_toks, span_post = tokens[lo:hi], post[lo:hi]
        end = start + int(round((int(last[hi - 1]) + 1) * frame_len)) if hi > lo else end
        body = tokens[b0:b1]
        periods = self._slot_periods(lp.shape[0], n_real, p.drift) if full else ()
        seg = self._decode_span(lp, body, peak[b0:b1], f0, f1, full, p.memo, periods)
        return _Attempt(span_toks, span_post, seg, end, n, **extra)

    def _slot_periods(self, frames: int, n_real: int, drift: float) -> tuple[float, ...]:
        """CTC frames per chip for each of ``slot_fpts``, in a window of
        ``n_real`` receiver samples read as ``frames`` CTC frames: the ASR's
        time stride is the window's mel frames per CTC frame, rounded (4, or
        2 for a multi-rate receiver or a stretched read); drift was undone
        before the ASR."""
        if frames < 4:
            return ()
        stride = max(1, int(round(n_real / (1.0 + drift) / HOP / frames)))
        # a chip shorter than a CTC frame cannot be read slot by slot (a
        # stretched bundle's 30 ms chip on a plain read)
        return tuple(f / stride for f in self.slot_fpts if f >= stride)

    def _decode_span(self, lp: np.ndarray, body: list[int], peak: np.ndarray, f0: int, f1: int,
                     full: bool, memo: dict | None = None,
                     periods: Sequence[float] = ()) -> framing.Segment | None:
        """Candidate words for one span, in order (all counted by
        framing.false_accept_bound): the greedy body at every level; then, if
        ``full``, for every level the greedy body and the words of length
        m - 1 and m + 1 of :func:`_length_candidates`, each with c, c - 2,
        ... erasures of the least certain symbols (framing.erasure_steps);
        then every shorter codeword prefix; then the words of length m - 2
        and m + 2, short of the full radius (framing.wide_erasure_steps);
        last the slot words at each chip of ``periods`` (_slot_words)."""
        memo = {} if memo is None else memo

        def decode(word: list[int], lv: int, era: tuple[int, ...] = ()) -> framing.Segment | None:
            key = (tuple(word), lv, era)
            if key not in memo:
                memo[key] = framing.decode_word(word, lv, era)
            return memo[key]

        m = len(body)
        for lv in self.levels:
            seg = decode(body, lv)
            if seg is not None:
                return seg
        if not full or m == 0:
            return None
        marg = _margins(lp, peak, body)
        words: dict[int, list[tuple[list[int], np.ndarray, bool]]] = {m: [(body, marg, True)]}

        def lengths(offsets: Sequence[int], steps: Callable[[int], list[int]]) -> framing.Segment | None:
            """Every level x length m + offset x candidate word x erasure count."""
            for lv in self.levels:
                for n in (m + k for k in offsets):
                    d = framing.DATA_LENGTH[lv].get(n)
                    if d is None:
                        continue
                    if n not in words:
                        words[n] = _length_candidates(lp, body, marg, peak, f0, f1, n)
                    for word, wm, greedy in words[n]:
                        order = np.argsort(wm, kind="stable")
                        for e in steps(framing.correction_symbols(lv, d)):
                            if greedy and e == 0:
                                continue                      # tried above
                            seg = decode(word, lv, tuple(sorted(order[:e].tolist())))
                            if seg is not None:
                                return seg
            return None

        seg = lengths(framing.LENGTH_OFFSETS, framing.erasure_steps)
        if seg is not None:
            return seg
        # In low SNR the ASR often misreads the EOS and reads the noise
        # after the frame as tokens (then an EOS, or none): every shorter
        # codeword length is a candidate prefix (greedy only; counted in
        # framing.false_accept_bound).
        for lv in self.levels:
            for n in sorted(framing.DATA_LENGTH[lv]):
                if n >= m - 1:
                    break
                seg = decode(body[:n], lv)
                if seg is not None:
                    return seg
        # Two tokens lost or gained: after every word above, so that those are
        # read as before, and short of the full radius (framing.wide_erasure_steps).
        # Both misses of the shipped receiver on 1000 clean random payloads
        # (random_payloads.py, seed 5) decode this way: a tripled <ACK> read
        # once, and the last two symbols dropped.
        seg = lengths(framing.WIDE_OFFSETS, framing.wide_erasure_steps)
        if seg is not None:
            return seg
        return self._slot_words(lp, peak, periods, decode)

    def _slot_words(self, lp: np.ndarray, peak: np.ndarray, periods: Sequence[float],
                    decode: Callable[..., framing.Segment | None]) -> framing.Segment | None:
        """The words of align.slot_read: one symbol per chip slot, anchored on
        the first greedy tokens, cut at every codeword length of every level,
        with framing.slot_erasure_steps erasures of the least certain slots.
        At -10 dB the greedy path loses and invents tokens mid-word and reads
        noise after a missed EOS; each lost token shifts every later symbol,
        so a word within the code's radius symbol by symbol fails as a
        sequence. On 60 messages at --fec 3 (seed 0), slot words decoded 41
        of the 96 reads that every other candidate failed, none wrongly."""
        for period in periods:
            anchor = align.slot_anchor(peak, period)
            if anchor is None:
                continue
            toks, marg = align.slot_read(lp, anchor, period, allowed=_SPEAKABLE_MASK)
            for lv in self.levels:
                for n, d in framing.DATA_LENGTH[lv].items():
                    if n > len(toks):
                        continue
                    word = toks[:n].tolist()
                    order = np.argsort(marg[:n], kind="stable")
                    for e in framing.slot_erasure_steps(framing.correction_symbols(lv, d)):
                        seg = decode(word, lv, tuple(sorted(order[:e].tolist())))
                        if seg is not None:
                            self.stats["slot_words"] += 1
                            return seg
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
        self._spans.append((p.chirp_start, att.end))
        if self.recover:
            a = p.token_start + att.shift
            self._decoded.append((p.chirp_start, self._slice(a, a + max(att.length, HOP * 4)).copy()))
        self.stats["corrected"] += seg.corrected
        if self.my_id is not None and seg.sender == self.my_id:
            self.stats["own"] += 1        # our own voice, heard back from the room
            return []
        if seg.count == 1 and framing.parse_ack(seg.payload) is not None:
            return self._ack(p, att, seg)
        self._heard_data[seg.sender] = (p.chirp_start, seg.seq)
        if self.my_id is not None and seg.dest not in (self.my_id, framing.BROADCAST) and seg.last:
            self.nav_events.append(att.end / SR)
        key = (seg.sender, seg.seq % framing.SEQ_MOD)
        info = self._seg_info.pop(key, {})
        # Forgotten as the reassembler forgets a partial message: after
        # timeout_s without a segment (counting from its first segment would
        # lose the start of a message longer than timeout_s).
        horizon = p.chirp_start - int(self.reassembler.timeout_s * SR)
        if info and max(s.chirp_start for s in info.values()) < horizon:
            info = {}
        info[seg.index] = _SegInfo(p.chirp_start, att.end, att.posteriors, self._snr_db(p, att.end))
        self._seg_info[key] = info
        while len(self._seg_info) > 64:
            self._seg_info.popitem(last=False)
        log.debug("segment %d/%d from %d seq %d at %.2f s (%d tokens, %d corrected)",
                  seg.index + 1, seg.count, seg.sender, seg.seq, p.chirp_start / SR,
                  len(seg.payload), seg.corrected)
        msg = self.reassembler.add(seg, p.token_start / SR, report_duplicates=True)
        if not seg.last:
            # the next segment follows after the inter-segment gap: the air is
            # not free for a link's ACK in between (see more_until), even when
            # this segment completed the message with an earlier copy's others
            self.more_until = max(self.more_until, att.end / SR + self.segment_gap_s)
        if msg is None:
            return []
        if msg.duplicate:
            info = {seg.index: info[seg.index]}
        else:
            self._seg_info.pop(key, None)
        parts = [info[i] for i in sorted(info) if i < seg.count]
        posts = [q for s in parts for q in s.posteriors]
        snrs = [s.snr_db for s in parts if s.snr_db is not None]
        out = Message(
            text=vocab.decode(msg.ids), tokens=list(msg.ids), valid=True,
            start_s=min(s.chirp_start for s in parts) / SR,
            end_s=max(s.end for s in parts) / SR,
            confidence=float(np.mean(posts)) if posts else 0.0,
            snr_db=float(np.mean(snrs)) if snrs else None,
            segments=seg.count, sender=msg.sender,
            dest=None if msg.dest == framing.BROADCAST else msg.dest, seq=msg.seq,
            authenticated=False, corrected=sum(s.corrected for s in msg.segments))
        if not self._for_us(msg.sender, msg.dest):
            return []
        if msg.duplicate:
            # Not delivered again; reported (valid: false) so that a link
            # acknowledges a retransmission whose first ACK was lost.
            self.stats["duplicates"] += 1
            out.valid, out.reason = False, "duplicate"
            out.authenticated = self.key is not None and msg.authenticated
            return [out]
        reason = self._authenticate(msg, out)
        if reason is not None:
            self.reassembler.forget(msg.sender, msg.seq)  # a forgery must not mask the real one
            self.stats["refused"] += 1
            out.valid, out.reason = False, reason
            log.info("message from %d seq %d refused: %s", msg.sender, msg.seq, reason)
            return [out]
        self.stats["valid"] += 1
        return [out]

    def _for_us(self, sender: int, dest: int) -> bool:
        if self.my_id is not None and dest not in (self.my_id, framing.BROADCAST):
            self.stats["not_for_us"] += 1
            log.debug("frame from %d to %d ignored (we are %d)", sender, dest, self.my_id)
            return False
        if self.accept_from is not None and sender not in self.accept_from:
            self.stats["not_for_us"] += 1
            log.debug("frame from %d ignored (--accept-from)", sender)
            return False
        return True

    def _ack(self, p: _Pending, att: _Attempt, seg: framing.Segment) -> list[Message]:
        """An acknowledgement: never reassembled or de-duplicated; with a key
        its tag must verify (an ACK names the acknowledged seq itself, so it
        needs no replay check of its own)."""
        if not self._for_us(seg.sender, seg.dest):
            return []
        out = Message(text=vocab.decode(seg.payload[:1]), tokens=list(seg.payload), valid=True,
                      start_s=p.chirp_start / SR, end_s=att.end / SR,
                      confidence=att.confidence, snr_db=self._snr_db(p, att.end), segments=1,
                      sender=seg.sender,
                      dest=None if seg.dest == framing.BROADCAST else seg.dest, seq=seg.seq,
                      corrected=seg.corrected, ack=framing.parse_ack(seg.payload))
        if self.key is not None:
            if not seg.authenticated or seg.tag is None or not self.key.verify(
                    seg.sender, seg.dest, seg.seq, list(seg.payload), seg.tag):
                self.stats["refused"] += 1
                out.valid, out.reason = False, "not authenticated" if not seg.authenticated else "bad tag"
                return [out]
            out.authenticated = True
        self.stats["acks"] += 1
        log.debug("ACK from %d for seq %s", seg.sender, out.ack)
        return [out]

    def _authenticate(self, msg: framing.Assembled, out: Message) -> str | None:
        """None if the message may be delivered, else the reason it may not."""
        if self.key is None:
            return None        # an authenticated message is delivered unverified (authenticated: false)
        if not msg.authenticated:
            return "not authenticated"
        assert msg.tag is not None and self.replay is not None
        if not self.key.verify(msg.sender, msg.dest, msg.seq, msg.ids, msg.tag):
            return "bad tag"
        if not self.replay.check(msg.sender, msg.seq):
            return "replay"
        self.replay.accept(msg.sender, msg.seq)
        out.authenticated = True
        return None

    def _inside_decoded(self, p: _Pending) -> bool:
        """Is ``p``'s chirp inside the tokens of a segment that decoded? Then
        it is token audio the scanner took for a chirp (about 1 in 20
        segments on a clean stream: 6 of 123), not a frame: a second frame
        cannot begin on the air until the first has ended, and one that did
        (a collision) seldom decodes. It is still read, and delivered if it
        decodes; if not, it is not reported as an invalid message (nor as a
        frame an ACK may answer: nav_events). While it is read it holds the
        air like any detection (pending_chirps): releasing it early took
        bench_link seed 0 from 0 collisions to 8."""
        guard = _chirp_guard_samples(self.frame)
        return any(c + guard < p.chirp_start < end - guard for c, end in self._spans)

    def _reject(self, p: _Pending) -> list[Message]:
        att = p.best
        if att is None or len(att.tokens) < self.min_invalid_tokens:
            return []
        if self._inside_decoded(p):
            self.stats["inside"] += 1
            log.debug("detection at %.2f s lay inside a decoded segment: not a frame", p.chirp_start / SR)
            return []
        self.stats["invalid"] += 1
        self.nav_events.append(max(att.end, p.token_start) / SR)
        payload = framing.guess_payload(att.tokens)
        log.debug("detection at %.2f s failed its checks (%d tokens)", p.chirp_start / SR,
                  len(att.tokens))
        return [Message(text=vocab.decode(payload), tokens=payload, valid=False,
                        start_s=p.chirp_start / SR, end_s=max(att.end, p.token_start) / SR,
                        confidence=att.confidence, snr_db=self._snr_db(p, att.end),
                        segments=1, reason="checks failed")]
