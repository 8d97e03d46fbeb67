"""Sync preamble: a linear chirp in front of every segment's tokens.

A transmission is  [lead silence][chirp][guard][token audio][tail silence].
The receiver finds the chirp and starts its ASR window right after the guard.
"""
from __future__ import annotations

from functools import lru_cache

import numpy as np

from .config import AUDIO, FRAME, AudioConfig, FrameConfig

CHIRP_AMPLITUDE = 0.8


@lru_cache(maxsize=4)
def chirp(frame: FrameConfig = FRAME, cfg: AudioConfig = AUDIO, drift: float = 0.0) -> np.ndarray:
    """The preamble waveform; `drift` returns the chirp as a receiver whose clock
    runs (1 + drift) times the transmitter's would see it."""
    sr = cfg.sample_rate
    dur = frame.preamble_s * (1.0 + drift)
    n = int(round(dur * sr))
    t = np.arange(n) / sr
    f0, f1 = frame.preamble_f0 / (1 + drift), frame.preamble_f1 / (1 + drift)
    phase = 2 * np.pi * (f0 * t + 0.5 * (f1 - f0) / dur * t**2)
    fade = int(0.005 * sr)
    w = np.ones(n)
    ramp = 0.5 - 0.5 * np.cos(np.pi * np.arange(fade) / fade)
    w[:fade], w[-fade:] = ramp, ramp[::-1]
    out = (CHIRP_AMPLITUDE * np.sin(phase) * w).astype(np.float32)
    out.setflags(write=False)
    return out


def message_offset(frame: FrameConfig = FRAME, cfg: AudioConfig = AUDIO) -> int:
    """Samples from the start of a transmission to its first token."""
    sr = cfg.sample_rate
    return int(round(frame.lead_s * sr)) + len(chirp(frame, cfg)) + int(round(frame.guard_s * sr))


def assemble(token_audio: np.ndarray, frame: FrameConfig = FRAME, cfg: AudioConfig = AUDIO) -> np.ndarray:
    """Wrap one segment's token audio with lead, chirp, guard and tail."""
    sr = cfg.sample_rate
    lead = np.zeros(int(round(frame.lead_s * sr)), np.float32)
    guard = np.zeros(int(round(frame.guard_s * sr)), np.float32)
    tail = np.zeros(int(round(frame.tail_s * sr)), np.float32)
    return np.concatenate([lead, chirp(frame, cfg), guard, np.asarray(token_audio, np.float32), tail])


# --------------------------------------------------------------------------
# Detector
#
# Normalised matched filter on the analytic (complex) signal, numpy only:
#   y      = w * x         fixed linear-phase FIR: band-pass 500-3800 Hz with a
#                          +3 dB/octave tilt, so brown/pink noise, hum and
#                          rumble outside the chirp band carry no weight;
#   z      = analytic y decimated 2x (the positive-frequency half of the
#            block's FFT, so it costs one half-length inverse FFT);
#   b_k    = the same for w * chirp(drift_k), a bank over +-max_drift;
#   s_k[l] = |sum_n z[l+n] conj(b_k[n])| / sqrt(sum_n |z[l+n]|^2 * sum_n |b_k[n]|^2)
# which lies in [0, 1] (Cauchy-Schwarz) and is independent of level. The
# envelope (|.|) makes the score insensitive to carrier phase, which residual
# drift and reverberation rotate. Computed block-wise (overlap-save, 16384-
# sample blocks, templates in complex64); detections are maxima of max_k s_k
# that reach the threshold and are the largest within +-min_spacing_s; the
# peak lag is refined by a parabola (sub-sample), the drift by a parabola
# through the bank (9 templates, 0.5 % apart for the default +-2 %).
#
# Default threshold 0.3: real noise recordings (12 files, 222 s: boat, city,
# cafe, train, wind, dishes, bike, engine, crowd, rain, typing) never exceed
# ~0.22 and PS token audio ~0.19, while a chirp scores ~0.95 at 0 dB mixed
# noise, ~0.75 under RT60 0.4 s reverb at 0 dB direct-to-reverberant ratio,
# and stays above 0.3 down to about -15 dB SNR.
#
# Rooms. s_k divides one path's share by the energy of every path in the
# window, so where early reflections carry most of the energy (a far speaker,
# a small live room) a clean chirp scores only sqrt(direct share): 0.25-0.40
# in simulated shoebox rooms at 3-5 m. A second, room statistic keeps the
# energy of the reflections: for each of the chirp's REVERB_PARTS thirds h
# (zero drift; 33 ms each, so +-2 % drift moves a third by < 1 ms),
#   r_h[l] = sqrt( sum_{j in l + [-W/4, 3W/4)} |c_h[j]|^2 / (G_h |b_h|^2 E_h[l]) )
# with W = REVERB_WINDOW_S of lags, E_h the energy over that third's span
# widened by the window, and G_h the template's own autocorrelation energy
# (so a clean chirp scores 1). That is the share of the received energy that
# the chirp's delayed copies (any room response up to W long) explain. A third
# alone is not enough: a short click or an onset in an otherwise empty window
# is explained by W shifts of any template; requiring every third
# (r = min_h r_h) rules that out, since a click lies in one third's window
# only. A lag then qualifies if s >= threshold, or if s >= REVERB_FLOOR and r
# (max over +-W/2, since s peaks at the strongest arrival, not the first) >=
# REVERB_THRESHOLD. Both were set on simulated rooms and synthetic streams,
# never on the measured rooms: shoebox 3 m / 5 m at real noise 5 dB score r
# 0.42-0.56; token audio and the real noise recordings scored at most 0.36 in
# that sample. In streams, token audio inside a message does pass now and then
# (6 detections in 100 clean messages), so such detections carry
# ``Detection.room`` and the receiver does not let them cut a window short;
# the real noise recordings alone never pass (0 in 222 s).
# --------------------------------------------------------------------------
from dataclasses import dataclass  # noqa: E402

DEFAULT_THRESHOLD = 0.3
DRIFT_STEPS = 9             # templates spread evenly over +-max_drift
FIR_TAPS = 255
BAND_HZ = (500.0, 3800.0)
TILT_DB_PER_OCT = 3.0
DECIM = 2
MIN_SPACING_S = 0.5
DEFAULT_BLOCK = 16_384
_EDGE = 16                  # decimated samples of slack at block edges
_CELL = 32                  # peak-picking cell (decimated lags)
REVERB_PARTS = 3
REVERB_WINDOW_S = 0.01
REVERB_THRESHOLD = 0.40
REVERB_FLOOR = 0.23
FIRST_ARRIVAL_S = 0.03
FIRST_ARRIVAL_FRAC = 0.7


@dataclass(frozen=True)
class Detection:
    """A preamble found in the received stream.

    token_start: sample index (in the scanned stream) of the first token, i.e.
        chirp start + (chirp + guard) * (1 + drift).
    chirp_start: sample index where the chirp starts.
    drift: estimated clock drift (the receiver's clock runs 1 + drift times
        the transmitter's; chirp(drift=...) convention).
    score: normalised matched-filter score in [0, 1].
    room: found by the room rule only (score under the threshold): a weaker
        claim, which a receiver should not let cut short an earlier window.
    """

    token_start: int
    chirp_start: int
    drift: float
    score: float
    room: bool = False


@lru_cache(maxsize=4)
def _fir(cfg: AudioConfig) -> np.ndarray:
    """Linear-phase band-pass FIR (frequency sampling + Blackman window)."""
    n_design = 4096
    f = np.fft.rfftfreq(n_design, 1.0 / cfg.sample_rate)
    lo, hi = BAND_HZ
    gain = (np.maximum(f, lo) / lo) ** (TILT_DB_PER_OCT / (20 * np.log10(2)))
    mag = np.where((f >= lo) & (f <= hi), gain, 0.0)
    h = np.fft.irfft(mag, n_design)
    h = np.roll(h, FIR_TAPS // 2)[:FIR_TAPS] * np.blackman(FIR_TAPS)
    h /= np.sqrt(np.sum(h**2))
    h.setflags(write=False)
    return h


@dataclass(frozen=True)
class _Bank:
    block: int
    bins: slice          # rfft bins that form the decimated baseband
    wf: np.ndarray       # FIR response on those bins
    bf: np.ndarray       # (K, Nd) conj spectra of the decimated templates (complex64)
    norms: np.ndarray    # (K,) |b_k|
    win: int             # energy window (decimated samples)
    left: int            # first valid decimated lag in a block
    drifts: np.ndarray   # (K,)
    pf: np.ndarray       # (P, Nd) conj spectra of the chirp's parts (room statistic)
    pden: np.ndarray     # (P,) G_h |b_h|^2
    pspan: np.ndarray    # (P, 2) decimated energy span of part h, relative to the lag
    rw: int              # room window (decimated lags); sums over l + [-rw//4, rw - rw//4)


@lru_cache(maxsize=8)
def _bank(frame: FrameConfig, cfg: AudioConfig, block: int) -> _Bank:
    w = _fir(cfg)
    m = len(w)
    nd = block // DECIM
    fc = 0.5 * (BAND_HZ[0] + BAND_HZ[1])
    b0 = int(round(fc * block / cfg.sample_rate)) - nd // 2
    b0 = min(max(b0, 0), block // 2 + 1 - nd)
    bins = slice(b0, b0 + nd)
    wf = np.fft.rfft(w, block)[bins]
    drifts = np.linspace(-frame.max_drift, frame.max_drift, DRIFT_STEPS)
    n_max = max(int(round(frame.preamble_s * (1 + d) * cfg.sample_rate)) for d in drifts)
    win = -(-(n_max + m - 1) // DECIM) + 2
    bfs, norms = [], []
    for d in drifts:
        c = np.asarray(chirp.__wrapped__(frame, cfg, float(d)), np.float64)
        b = np.fft.ifft(np.fft.rfft(c, block)[bins] * wf)
        b[win:] = 0.0                       # exact finite support => score <= 1
        bfs.append(np.conj(np.fft.fft(b)))
        norms.append(np.sqrt(np.sum(np.abs(b) ** 2)))
    left = -(-(m - 1) // DECIM) + _EDGE
    pf, pden, pspan, rw = _parts(frame, cfg, block, bins, wf, win)
    return _Bank(block, bins, wf, np.stack(bfs).astype(np.complex64), np.array(norms), win, left, drifts,
                 pf, pden, pspan, rw)


def _parts(frame: FrameConfig, cfg: AudioConfig, block: int, bins: slice, wf: np.ndarray,
           win: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """Templates and normalisers of the room statistic (see the comment above)."""
    c = np.asarray(chirp.__wrapped__(frame, cfg, 0.0), np.float64)
    n, m = len(c), FIR_TAPS
    q = n // REVERB_PARTS
    rw = int(round(REVERB_WINDOW_S * cfg.sample_rate / DECIM))
    fade = min(q // 4, int(0.0015 * cfg.sample_rate))
    ramp = 0.5 - 0.5 * np.cos(np.pi * np.arange(fade) / fade)
    taper = np.ones(q)
    taper[:fade], taper[-fade:] = ramp, ramp[::-1]
    full = np.fft.ifft(np.fft.rfft(c, block)[bins] * wf)          # the chirp as the scanner sees it
    pe = np.concatenate(([0.0], np.cumsum(np.abs(full) ** 2)))
    pfs, dens, spans = [], [], []
    for h in range(REVERB_PARTS):
        t = np.zeros(n)
        t[h * q:(h + 1) * q] = c[h * q:(h + 1) * q] * taper
        b = np.fft.ifft(np.fft.rfft(t, block)[bins] * wf)
        b[win:] = 0.0
        bconj = np.conj(np.fft.fft(b))
        nb2 = float(np.sum(np.abs(b) ** 2))
        lo = (h * q) // DECIM - rw // 4
        hi = -(-((h + 1) * q + m - 1) // DECIM) + rw - rw // 4
        # G_h: the autocorrelation energy against the whole chirp at lag 0, so
        # that the clean chirp's statistic is exactly 1 there
        auto = np.abs(np.fft.ifft(np.fft.fft(full) * bconj)) ** 2
        g = float(auto.sum()) / (nb2 * float(pe[min(hi, len(full))] - pe[max(lo, 0)]))
        pfs.append(bconj)
        dens.append(g * nb2)
        spans.append((lo, hi))
    return (np.stack(pfs).astype(np.complex64), np.array(dens), np.array(spans, int), rw)


class PreambleScanner:
    """Streaming preamble detector.

    ``push(chunk)`` feeds samples (any length) and returns the detections that
    became final, positions counted from the first sample ever pushed. A
    detection is final once ``min_spacing_s`` of scores beyond it exist, i.e.
    it comes out at most one block (~1 s) + 0.5 s after the chirp. ``flush()``
    ends the stream and returns the rest. Memory is one block of samples plus
    a few candidates; blocks overlap by one template, so every chirp is scored
    exactly once. find_preambles() on the whole stream gives the same result.
    """

    def __init__(self, threshold: float = DEFAULT_THRESHOLD, frame: FrameConfig = FRAME,
                 cfg: AudioConfig = AUDIO, block: int = DEFAULT_BLOCK,
                 min_spacing_s: float = MIN_SPACING_S, room: bool = True,
                 room_threshold: float = REVERB_THRESHOLD, room_floor: float = REVERB_FLOOR) -> None:
        self.threshold = float(threshold)
        self.room = bool(room) and room_floor < threshold
        self.room_threshold, self.room_floor = float(room_threshold), float(room_floor)
        self.frame, self.cfg = frame, cfg
        block = int(block)
        if block % DECIM or block < 8192:
            raise ValueError(f"block must be a multiple of {DECIM} and >= 8192")
        self._bk = bk = _bank(frame, cfg, block)
        nd = block // DECIM
        n_lags = nd - _EDGE - bk.win - bk.left + 1   # decimated lags per block
        self._n_lags = (n_lags // _CELL) * _CELL
        self._hop = self._n_lags * DECIM
        # Peak picking works on cells of _CELL decimated lags (4 ms): a cell is
        # a detection if its maximum reaches the threshold and beats every cell
        # within +-min_spacing_s (ties: the earlier one wins).
        self._k = max(1, int(round(min_spacing_s * cfg.sample_rate / (_CELL * DECIM))))
        self._after = (frame.preamble_s + frame.guard_s) * cfg.sample_rate
        # The buffer starts with virtual zeros so a chirp at sample 0 is found;
        # lag 0 (the first scored chirp start) is then absolute sample 0.
        self._buf = np.zeros(bk.left * DECIM, np.float64)
        self._cmax = np.zeros(0)         # cell maxima, cells _c0 .. _c0+len-1
        self._c0 = 0
        self._n_cells = 0                # cells scored so far
        self._decided = 0                # cells < this are decided
        self._info: dict[int, tuple[int, float, np.ndarray, bool]] = {}  # cell -> (pos, score, per-template, room)
        self._done = False
        self._lookback = int(round(FIRST_ARRIVAL_S * cfg.sample_rate / DECIM)) + 1
        self._tail = np.zeros(0)

    # -- core ---------------------------------------------------------------
    def _score_block(self, blk: np.ndarray, n_lags: int) -> None:
        """Score one block; n_lags decimated lags from the current cell on."""
        bk = self._bk
        xf = np.fft.rfft(blk)[bk.bins] * bk.wf
        p = np.abs(np.fft.ifft(xf)) ** 2
        c = np.abs(np.fft.ifft(xf.astype(np.complex64)[None, :] * bk.bf, axis=1))
        e = np.concatenate(([0.0], np.cumsum(p)))
        l0 = bk.left
        en = e[l0 + bk.win : l0 + bk.win + n_lags] - e[l0 : l0 + n_lags]
        # Energy floor relative to the block (float32 rounding of the
        # correlation must not turn digital silence into a perfect match).
        floor = 1e-6 * e[-1] * bk.win / len(p) + 1e-15
        den = np.sqrt(np.maximum(en, 0.0) + floor)
        s = c[:, l0 : l0 + n_lags] / (bk.norms[:, None] * den[None, :])
        best = s.max(axis=0)
        if self.room:
            # a lag counts if it reaches the threshold, or if a room explains it
            weak = np.flatnonzero((best >= self.room_floor) & (best < self.threshold))
            if weak.size:
                r = self._room(xf.astype(np.complex64), e, floor, n_lags, weak)
                weak = weak[r >= self.room_threshold]
            stat = np.where(best >= self.threshold, best, -1.0)
            stat[weak] = best[weak]
        else:
            stat = best
        n_cells = -(-n_lags // _CELL)
        padded = np.full(n_cells * _CELL, -1.0)
        padded[:n_lags] = stat
        cells = padded.reshape(n_cells, _CELL)
        arg = cells.argmax(axis=1)
        cm = cells[np.arange(n_cells), arg]
        first = self._n_cells
        hits = np.flatnonzero(cm >= min(self.threshold, self.room_floor if self.room else 1.0))
        if hits.size:
            # necessary condition inside this block: beat cells within +-k
            k = self._k
            ext = np.concatenate((np.full(k, -np.inf), cm, np.full(k, -np.inf)))
            for j in hits:
                left, right = ext[j : j + k], ext[j + k + 1 : j + 2 * k + 1]
                if cm[j] <= left.max() or cm[j] < right.max():
                    continue
                i = int(j * _CELL + arg[j])
                room = bool(best[i] < self.threshold)
                o = len(self._tail)
                arr = np.concatenate((self._tail, best))      # lags from -o on
                if room:
                    i = self._first_arrival(arr, i + o) - o
                frac = 0.0
                if -o < i < n_lags - 1:
                    a, b_, c_ = arr[i + o - 1], arr[i + o], arr[i + o + 1]
                    d2 = a - 2 * b_ + c_
                    if d2 < 0:
                        frac = float(np.clip(0.5 * (a - c_) / d2, -0.5, 0.5))
                ks = s[:, max(0, i - 8) : max(9, i + 9)].max(axis=1)
                pos = int(round((first * _CELL + i + frac) * DECIM))
                sc = float(min(arr[i + o], 1.0))
                self._info[first + int(j)] = (pos, sc, ks, room)
        self._cmax = np.concatenate((self._cmax, cm))
        self._n_cells += n_cells
        # the lags just before the next block, for its first-arrival search
        self._tail = np.concatenate((self._tail, best))[-self._lookback:]

    def _first_arrival(self, best: np.ndarray, i: int) -> int:
        """A room detection's strongest arrival is often a reflection up to
        ~20 ms after the direct path, which is where the tokens start: take the
        earliest local maximum within FIRST_ARRIVAL_S before it that reaches
        FIRST_ARRIVAL_FRAC of its score."""
        lo = max(1, i - int(round(FIRST_ARRIVAL_S * self.cfg.sample_rate / DECIM)))
        seg = best[lo - 1 : i + 1]
        peak = (seg[1:-1] >= seg[:-2]) & (seg[1:-1] >= seg[2:]) & (seg[1:-1] >= FIRST_ARRIVAL_FRAC * best[i])
        hit = np.flatnonzero(peak)
        return int(lo + hit[0]) if hit.size else i

    def _room(self, xf: np.ndarray, e: np.ndarray, floor: float, n_lags: int,
              at: np.ndarray) -> np.ndarray:
        """The room statistic r (module comment), max-pooled over +-W/2, at lags ``at``."""
        bk = self._bk
        l0, rw = bk.left, bk.rw
        a = np.abs(np.fft.ifft(xf[None, :] * bk.pf, axis=1)) ** 2
        ca = np.concatenate((np.zeros((len(a), 1)), np.cumsum(a, axis=1)), axis=1)
        lags = np.arange(l0, l0 + n_lags)
        w0 = lags - rw // 4
        r = np.full(n_lags, np.inf)
        for h in range(len(a)):
            num = ca[h, w0 + rw] - ca[h, w0]
            lo, hi = bk.pspan[h]
            # the last third's span may reach ~3 ms past the block at its last
            # lags; it is cut there (those few lags read a little high)
            en = e[np.minimum(lags + hi, len(e) - 1)] - e[lags + lo]
            r = np.minimum(r, num / (bk.pden[h] * (np.maximum(en, 0.0) + floor)))
        k = rw // 2
        near = np.clip(at[:, None] + np.arange(-k, k + 1)[None, :], 0, n_lags - 1)
        return np.sqrt(np.maximum(r[near].max(axis=1), 0.0))

    def _finalize(self, final_all: bool = False) -> list[Detection]:
        """Decide every cell whose +-k neighbourhood is scored."""
        k = self._k
        upto = self._n_cells if final_all else self._n_cells - k
        out: list[Detection] = []
        for j in sorted(c for c in self._info if c < upto):
            pos, sc, ks, room = self._info.pop(j)
            lo, hi = max(j - k, self._c0), min(j + k + 1, self._n_cells)
            win = self._cmax[lo - self._c0 : hi - self._c0]
            rel = j - lo
            if win[rel] >= win.max() and int(np.argmax(win >= win[rel])) == rel:
                out.append(self._detection(pos, sc, ks, room))
        self._decided = max(self._decided, upto)
        # keep k cells before the first undecided cell
        drop = max(0, self._decided - k) - self._c0
        if drop > 0:
            self._cmax = self._cmax[drop:]
            self._c0 += drop
        return out

    def _detection(self, p: int, sc: float, ks: np.ndarray, room: bool) -> Detection:
        d = self._bk.drifts
        k = int(np.argmax(ks))
        drift = float(d[k])
        if 0 < k < len(d) - 1:
            a, b, c = ks[k - 1], ks[k], ks[k + 1]
            den = a - 2 * b + c
            if den < 0:
                drift += float(np.clip(0.5 * (a - c) / den, -0.5, 0.5)) * float(d[1] - d[0])
        tok = p + int(round(self._after * (1.0 + drift)))
        return Detection(token_start=tok, chirp_start=p, drift=drift, score=sc, room=room)

    # -- public -------------------------------------------------------------
    def push(self, chunk: np.ndarray) -> list[Detection]:
        if self._done:
            raise RuntimeError("scanner was flushed")
        x = np.asarray(chunk, np.float64).reshape(-1)
        if x.size:
            self._buf = np.concatenate((self._buf, x))
        block = self._bk.block
        while len(self._buf) >= block:
            self._score_block(self._buf[:block], self._n_lags)
            self._buf = self._buf[self._hop :]
        return self._finalize()

    def flush(self) -> list[Detection]:
        """End of stream: score what is left and decide every candidate."""
        out: list[Detection] = []
        if not self._done:
            bk = self._bk
            # The stream is taken to continue with silence, so a chirp that
            # ends exactly at the last sample is still scored in full.
            out += self.push(np.zeros(bk.win * DECIM))
            n_real = len(self._buf)
            n_lags = min(self._n_lags, (n_real // DECIM) - bk.win - bk.left + 1)
            if n_lags > 0:
                blk = np.zeros(bk.block)
                blk[:n_real] = self._buf
                self._score_block(blk, n_lags)
            self._done = True
            self._buf = np.zeros(0)
        return out + self._finalize(final_all=True)


def find_preambles(wav: np.ndarray, threshold: float = DEFAULT_THRESHOLD, frame: FrameConfig = FRAME,
                   cfg: AudioConfig = AUDIO) -> list[Detection]:
    """All preambles in a recording (batch form of :class:`PreambleScanner`)."""
    sc = PreambleScanner(threshold=threshold, frame=frame, cfg=cfg)
    return sc.push(wav) + sc.flush()


class ChirpSensor:
    """Low-latency chirp *onset* sensing for listen-before-talk.

    The scanner above reports a chirp up to ~1.5 s after it (one 16384-sample
    block plus the peak-picking spacing), too late to keep a second robot off
    the air. This sensor scores only the chirp's first ``head_s`` against each
    new position as samples arrive (the same band-passed analytic matched
    filter, zero drift only, no peak picking), so a talker is seen ~``head_s``
    after its chirp starts. Threshold 0.5: with the 40 ms head, a chirp scores
    ~0.76 at -10 dB mixed noise (white + pink + brown, against the token
    audio's active power) and the 12 real noise recordings at most 0.37.

    ``push(x)`` returns the scores' maximum over the positions completed by
    ``x`` and whether it reached ``threshold``.
    """

    def __init__(self, head_s: float = 0.04, threshold: float = 0.5,
                 frame: FrameConfig = FRAME, cfg: AudioConfig = AUDIO, n_fft: int = 4096) -> None:
        self.threshold = float(threshold)
        tmpl = np.asarray(chirp(frame, cfg), np.float64)[: int(round(head_s * cfg.sample_rate))]
        self.m = len(tmpl)
        self.n_fft = int(n_fft)
        self.keep = self.n_fft // 2
        if self.m + FIR_TAPS >= self.keep // 2:
            raise ValueError("head_s too long for n_fft")
        h = np.fft.fft(_fir(cfg), self.n_fft)
        h[self.n_fft // 2:] = 0.0           # analytic: positive frequencies only
        self._w = h
        b = np.fft.fft(tmpl, self.n_fft) * h
        self._bconj = np.conj(b)
        self._bnorm = float(np.sqrt(np.sum(np.abs(np.fft.ifft(b)) ** 2)))
        self._buf = np.zeros(0, np.float64)
        self._new = 0                        # samples not yet scored as a window end

    def push(self, x: np.ndarray) -> tuple[bool, float]:
        x = np.asarray(x, np.float64).reshape(-1)
        step = self.keep - self.m - FIR_TAPS     # new positions one FFT can score
        if len(x) > step:
            res = [self._push(x[i: i + step]) for i in range(0, len(x), step)]
            return any(r[0] for r in res), max(r[1] for r in res)
        return self._push(x)

    def _push(self, x: np.ndarray) -> tuple[bool, float]:
        self._buf = np.concatenate((self._buf, x))[-self.keep:]
        self._new = min(self._new + len(x), len(self._buf) - self.m)
        if self._new <= 0 or len(self._buf) < self.m + 1:
            return False, 0.0
        z_f = np.fft.fft(self._buf, self.n_fft) * self._w
        corr = np.abs(np.fft.ifft(z_f * self._bconj))
        z = np.fft.ifft(z_f)
        # The band-passed template spans m + FIR_TAPS - 1 samples, so the
        # energy window does too (Cauchy-Schwarz: the score stays in [0, 1]).
        mw = self.m + FIR_TAPS - 1
        e = np.concatenate(([0.0], np.cumsum(np.abs(z[: len(self._buf) + FIR_TAPS]) ** 2)))
        n_lags = len(self._buf) - self.m + 1
        lags = np.arange(n_lags - self._new, n_lags)
        en = e[lags + mw] - e[lags]
        # relative floor as in the scanner, plus an absolute one: digital
        # near-silence must not score as a perfect match
        floor = 1e-6 * e[-1] * mw / max(1, len(self._buf)) + 1e-7 * mw
        s = corr[lags] / (self._bnorm * np.sqrt(np.maximum(en, 0.0) + floor))
        self._new = 0
        peak = float(min(s.max(), 1.0)) if s.size else 0.0
        return peak >= self.threshold, peak
