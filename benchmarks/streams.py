"""Seeded multi-message test streams through simulated and measured channels,
decoded by the real streaming Receiver, and scored.

    python -m benchmarks.streams [--n 100] [--seed 0] [--models DIR] [--conditions a,b]
    python benchmarks/bench_streams.py ...          (the same CLI)

A stream is: 1 s of lead-in, then N messages from the held-out corpus split
(``exporter.corpus.build_corpus()["test"]``, decoded to text, distinct texts),
each transmitted by the real :class:`edge_runtime.Transmitter`, separated by
random gaps of 0.3-2 s, then 1.5 s of run-out. The clean stream goes through one
channel condition (``CONDITIONS``):

* ``mixed 0 dB`` / ``mixed 5 dB``: white+pink+brown noise;
* ``room + real 10 dB``: every transmission convolved with a measured room
  impulse response (``realdata/rir``, cycled over the 6 rooms; the reverberant
  transmission scaled back to the dry one's active power, so the SNR holds per
  message), plus real noise (``realdata/noise``, all 12 recordings looped, each
  at unit power) at 10 dB;
* ``drift +2%`` / ``drift -2%``: the receiver's clock 2 % fast / slow, plus mixed
  noise at 10 dB;
* ``hard clip``: the speaker hard-clips at 0.25 (peak 0.9 before), plus mixed
  noise at 10 dB.

SNR is active-signal power over noise power (``exporter.channel.active_power``:
frames within 30 dB of the loudest frame), measured on the stream after the room,
clipping and drift, before the noise.

The Receiver is fed in 0.1 s chunks (as ``artoo-rx`` does) and flushed at the end.
Scores per condition (rates per sent message):

* **EM** (exact match): the sent message was received valid with identical text
  (at the right place in the stream: start within 0.5 s of its chirp);
* **wrong-valid**: a valid message whose text matches no sent message;
* **duplicates**: a sent message received valid more than once;
* **invalid**: detections reported ``valid=False`` (failed CRC; not errors);
* **latency**: stream time from the end of a message's tokens to the moment
  ``feed`` returned it (median / 95th percentile).

Plus **noise only**: 60 s of real noise alone (5 s from each of the 12 recordings,
concatenated, seeded offsets) must give no valid message.

``realdata`` is used for evaluation and testing only (never training). Its
location: $ARTOO_REALDATA, else ``<repo>/data/realdata`` (see data/README.md).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import asdict, dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if not __package__ and str(REPO) not in sys.path:  # run as a script (python benchmarks/x.py)
    sys.path.insert(0, str(REPO))

from edge_runtime import profiles, vocab  # noqa: E402
from edge_runtime.audio_io import load_wav  # noqa: E402
from edge_runtime.config import AUDIO, FRAME  # noqa: E402
from edge_runtime.transmitter import SEGMENT_GAP_S  # noqa: E402

SR = AUDIO.sample_rate
CHUNK_S = 0.1
LEAD_IN_S = 1.0
RUN_OUT_S = 1.5
GAP_S = (0.3, 2.0)
MATCH_TOL_S = 0.5

TARGETS = {"em_5db": 0.95, "wrong_valid": 0.005, "noise_valid": 0}


# ----------------------------------------------------------------------------- realdata
def realdata_dir() -> Path:
    env = os.environ.get("ARTOO_REALDATA")
    return Path(env) if env else REPO / "data" / "realdata"


def realdata_manifest() -> dict[str, dict]:
    """path (e.g. 'noise/noise_max_rain.wav') -> its realdata manifest entry."""
    p = realdata_dir() / "manifest.json"
    return {e["path"]: e for e in json.loads(p.read_text())}


@lru_cache(maxsize=1)
def noise_files() -> tuple[str, ...]:
    files = sorted((realdata_dir() / "noise").glob("*.wav"))
    if not files:
        raise FileNotFoundError(f"no noise recordings in {realdata_dir() / 'noise'}")
    return tuple(str(f.relative_to(realdata_dir())) for f in files)


@lru_cache(maxsize=1)
def rir_files() -> tuple[str, ...]:
    files = sorted((realdata_dir() / "rir").glob("*.wav"))
    if not files:
        raise FileNotFoundError(f"no room impulse responses in {realdata_dir() / 'rir'}")
    return tuple(str(f.relative_to(realdata_dir())) for f in files)


@lru_cache(maxsize=32)
def _load_real(rel: str) -> np.ndarray:
    x = load_wav(realdata_dir() / rel, SR)
    x.setflags(write=False)
    return x


@lru_cache(maxsize=32)
def load_noise(rel: str) -> np.ndarray:
    """A real noise recording, DC removed, scaled to unit power (float32, read-only, cached)."""
    x = _load_real(rel).astype(np.float64)
    x = x - x.mean()
    y = (x / np.sqrt(np.mean(x**2) + 1e-20)).astype(np.float32)
    y.setflags(write=False)
    return y


def load_rir(rel: str) -> np.ndarray:
    return np.asarray(_load_real(rel), np.float32)


class NoiseLoop:
    """Endless real noise at unit power, read in pieces of any size: the
    recordings in a seeded shuffled order (reshuffled each round), each entered
    at a random offset in its first half, joined with 20 ms equal-power
    crossfades. Reads from the cached recordings without copying them, so an
    hour costs no more memory than a minute."""

    XFADE = int(0.02 * SR)

    def __init__(self, rng: np.random.Generator, files: Sequence[str] | None = None) -> None:
        self.rng = rng
        self.files = list(files or noise_files())
        self._order: list[str] = []
        self.used: set[str] = set()
        self._cur = self._pick()
        self._pos = 0
        self._xfade = np.zeros(0, np.float32)   # pending crossfaded head of the next file

    def _pick(self) -> np.ndarray:
        if not self._order:
            self._order = [self.files[i] for i in self.rng.permutation(len(self.files))]
        rel = self._order.pop()
        self.used.add(rel)
        x = load_noise(rel)
        return x[int(self.rng.integers(0, max(1, len(x) // 2))):]

    def read(self, n: int) -> np.ndarray:
        out = np.empty(n, np.float32)
        got = 0
        while got < n:
            if len(self._xfade):
                take = min(n - got, len(self._xfade))
                out[got: got + take] = self._xfade[:take]
                self._xfade = self._xfade[take:]
                got += take
                continue
            left = len(self._cur) - self._pos - self.XFADE
            if left <= 0:
                tail = self._cur[self._pos:]
                nxt = self._pick()
                while len(nxt) < 2 * self.XFADE:
                    nxt = self._pick()
                w = np.linspace(0.0, 1.0, len(tail), dtype=np.float32)
                self._xfade = nxt[: len(tail)] * np.sqrt(w) + tail * np.sqrt(1.0 - w)
                self._cur, self._pos = nxt, len(tail)
                continue
            take = min(n - got, left)
            out[got: got + take] = self._cur[self._pos: self._pos + take]
            self._pos += take
            got += take
        return out


def noise_only(seconds: float = 60.0, seed: int = 0, rms: float = 0.1) -> tuple[np.ndarray, list[str]]:
    """``seconds`` of real noise: an equal share of every recording (5 s each for
    60 s), seeded offsets, concatenated, at ``rms``. Returns (audio, files)."""
    rng = np.random.default_rng(seed + 7_000)
    files = noise_files()
    each = int(round(seconds * SR / len(files)))
    parts = []
    for rel in files:
        x = load_noise(rel)
        if len(x) < each:
            x = np.tile(x, -(-each // len(x)))
        start = int(rng.integers(0, len(x) - each + 1))
        parts.append(x[start: start + each])
    return (np.concatenate(parts) * np.float32(rms)).astype(np.float32), list(files)


# ----------------------------------------------------------------------------- messages
@lru_cache(maxsize=1)
def _test_split() -> tuple[tuple[int, ...], ...]:
    from exporter.corpus import build_corpus

    return tuple(tuple(m) for m in build_corpus()["test"])


def test_messages(n: int, seed: int = 0, distinct: bool = True) -> list[str]:
    """``n`` messages (text) drawn from the held-out corpus split, seeded."""
    return [vocab.decode(ids) for ids in test_payloads(n, seed, random_frac=0.0, distinct=distinct)]


def test_payloads(n: int, seed: int = 0, random_frac: float = 0.5,
                  distinct: bool = True) -> list[list[int]]:
    """``n`` payloads (token ids): ``random_frac`` of them uniformly random
    (:func:`exporter.corpus.random_payload`, on a seed stream the fine-tune
    never drew from), the rest from the held-out corpus split, interleaved."""
    from exporter.corpus import random_payload

    n_rand = int(round(n * random_frac))
    test = _test_split()
    rng = np.random.default_rng(seed)
    corpus: list[list[int]] = []
    seen: set[str] = set()
    for i in rng.permutation(len(test)):
        text = vocab.decode(test[int(i)])
        if distinct and text in seen:
            continue
        seen.add(text)
        corpus.append(list(test[int(i)]))
        if len(corpus) == n - n_rand:
            break
    while len(corpus) < n - n_rand:   # more than the split holds: allow repeats
        corpus.append(corpus[len(corpus) % max(1, len(corpus))])
    rrng = np.random.default_rng([seed, 2026, 12, 16])   # not the fine-tune's [seed, 99]
    rand = [random_payload(rrng) for _ in range(n_rand)]
    out: list[list[int]] = []
    for k in range(n):
        src = rand if (k % 2 == 1 and rand) or not corpus else corpus
        out.append(src.pop(0))
    return out


# ----------------------------------------------------------------------------- channel
@dataclass(frozen=True)
class Condition:
    name: str
    snr_db: float | None = None
    noise: str = "mixed"          # "real" (realdata/noise), or a kind exporter.channel.colored_noise
                                  # makes: "mixed" (white+pink+brown) or a texture ("babble", "bursts", ...)
    room: bool = False            # convolve each transmission with a realdata RIR
    drift: float = 0.0            # receiver clock (1 + drift) x the sender's
    clip: float | None = None     # hard clip level (the token audio peaks at 0.9)
    rt60: float | None = None     # synthetic diffuse tail (exporter.channel.exp_rir), tail energy = direct
    noise_file: str | None = None # one real recording instead of the loop over all 12
    room_file: str | None = None  # with room: one measured room instead of the cycle over all 6
    sim_room_m: float | None = None  # simulated shoebox (channel.shoebox_rir), speaker-mic distance
    sim_rt60: tuple[float, float] = (0.3, 0.8)   # its RT60 range, drawn per message
    tilt_db_oct: float | None = None  # microphone/mount tilt: +-this dB/octave (sign drawn per message)

    def __post_init__(self) -> None:
        # a one-file choice without its switch would be ignored without a word
        if self.room_file and not self.room:
            raise ValueError(f"condition {self.name}: room_file needs room=True")
        if self.noise_file and self.noise != "real":
            raise ValueError(f"condition {self.name}: noise_file needs noise='real'")

    def describe(self) -> str:
        bits = []
        if self.room:
            bits.append(Path(self.room_file).stem.replace("rir_", "") if self.room_file else "measured rooms")
        if self.sim_room_m:
            bits.append(f"sim. room {self.sim_room_m:g} m")
        if self.tilt_db_oct:
            bits.append(f"tilt ±{self.tilt_db_oct:g} dB/oct")
        if self.rt60:
            bits.append(f"diffuse RT60 {self.rt60:g} s")
        if self.noise_file:
            bits.append(Path(self.noise_file).stem.replace("noise_", ""))
        if self.clip is not None:
            bits.append(f"hard clip {self.clip:g}")
        if self.drift:
            bits.append(f"drift {self.drift:+.0%}")
        if self.snr_db is not None:
            bits.append(f"{self.noise} noise {self.snr_db:g} dB")
        return ", ".join(bits) or "clean"


CONDITIONS: dict[str, Condition] = {c.name: c for c in [
    Condition("clean"),
    Condition("mixed_-10dB", snr_db=-10.0),
    Condition("mixed_-5dB", snr_db=-5.0),
    Condition("mixed_0dB", snr_db=0.0),
    Condition("mixed_5dB", snr_db=5.0),
    Condition("room_real_10dB", snr_db=10.0, noise="real", room=True),
    Condition("drift+2%", snr_db=10.0, drift=0.02),
    Condition("drift-2%", snr_db=10.0, drift=-0.02),
    Condition("clip", snr_db=10.0, clip=0.25),
    Condition("reverb_rt60_2.5s", rt60=2.5),
    # Simulated rooms (pyroomacoustics image source, RT60 0.3-0.8 s, a small
    # speaker's band) with real noise: issue "Codec v2"'s room rows.
    Condition("simroom_1m_real_10dB", snr_db=10.0, noise="real", sim_room_m=1.0),
    Condition("simroom_3m_real_5dB", snr_db=5.0, noise="real", sim_room_m=3.0),
    # A microphone or mount that tilts the spectrum (an ear-like housing lifts
    # the highs, a muffled one the lows): +-6 dB/octave about 1.1 kHz, in a
    # simulated 1 m room.
    Condition("tilt6_simroom_1m_real_10dB", snr_db=10.0, noise="real", sim_room_m=1.0, tilt_db_oct=6.0),
    # Synthetic non-stationary noise (exporter.channel.texture_noise): design
    # data for receiver stages meant for the real recordings, which stay
    # evaluation-only.
    Condition("babble_0dB", snr_db=0.0, noise="babble"),
    Condition("babble_-5dB", snr_db=-5.0, noise="babble"),
    Condition("bursts_-5dB", snr_db=-5.0, noise="bursts"),
    Condition("clicks_-5dB", snr_db=-5.0, noise="clicks"),
    # Voiced talkers and shouters (exporter.channel.voiced_talker): a crowd
    # that speaks or cheers, harmonic and tonal like the tokens themselves.
    Condition("voices_0dB", snr_db=0.0, noise="voices"),
    Condition("voices_-5dB", snr_db=-5.0, noise="voices"),
]}


def real_noise_conditions(snr_db: float = 0.0) -> dict[str, Condition]:
    """One condition per real noise recording (``real_0dB:<name>``)."""
    out = {}
    for rel in noise_files():
        name = Path(rel).stem.replace("noise_", "")
        c = Condition(f"real_{snr_db:g}dB:{name}", snr_db=snr_db, noise="real", noise_file=rel)
        out[c.name] = c
    return out


def resolve_conditions(names: Sequence[str] | None) -> list[Condition]:
    """Condition names; ``real_0dB`` expands to every recording."""
    out: list[Condition] = []
    for name in (names or list(CONDITIONS)):
        if name in CONDITIONS:
            out.append(CONDITIONS[name])
        elif name == "real_0dB":
            out += list(real_noise_conditions(0.0).values())
        elif name.startswith("real_0dB:") and name in real_noise_conditions(0.0):
            out.append(real_noise_conditions(0.0)[name])
        else:
            raise KeyError(name)
    return out


@dataclass
class Sent:
    text: str
    chirp_s: float                # chirp start in the received stream (drift applied)
    end_s: float                  # end of the tokens in the received stream
    rir: str | None = None


@dataclass
class Stream:
    wav: np.ndarray
    sent: list[Sent]
    condition: Condition
    seed: int
    sources: list[str] = field(default_factory=list)   # realdata files used

    @property
    def seconds(self) -> float:
        return len(self.wav) / SR


class Synth:
    """Transmitter front with a cache: each distinct payload is synthesised once.

    Sequence numbers are fixed by the order of first use (a counter of this
    object, not the state file), so a stream's audio does not depend on what
    else the process or the machine sent before."""

    def __init__(self, tx: Any, gap_s: float = SEGMENT_GAP_S) -> None:
        self.tx = tx
        self.gap_s = float(gap_s)      # silence between the segments of a message
        self.frame = getattr(tx, "air_frame", FRAME)   # the layout it speaks
        self._cache: dict[tuple[int, ...], tuple[np.ndarray, int]] = {}
        self._next_seq = 0

    def __call__(self, ids: Sequence[int] | str) -> tuple[np.ndarray, int]:
        """(transmission audio, samples from its start to the end of its tokens)."""
        key = tuple(self.tx.encode(ids) if isinstance(ids, str) else ids)
        hit = self._cache.get(key)
        if hit is None:
            wav = self.tx.synthesize_ids(list(key), seq=self._next_seq, gap_s=self.gap_s)
            self._next_seq = self.tx.last_seq + 1
            end = len(wav) - int(round(self.frame.tail_s * SR))   # the transmission's tail
            hit = (wav, end)
            self._cache[key] = hit
        return hit


def build_stream(synth: Synth, texts: Sequence[str], cond: Condition, seed: int = 0,
                 noise_len_s: float | None = None) -> Stream:
    """Clean transmissions with random gaps -> the condition's channel.

    The noise is drawn for the stream's length, so streams of different
    lengths (another segment gap, another profile) hear different
    realisations of it; ``noise_len_s`` draws it for that many seconds
    instead and cuts it to the stream, so that they hear the same one."""
    from exporter import channel as ch

    # Seeded per (seed, condition name): the same stream every run and process.
    rng = np.random.default_rng([seed, *cond.name.encode()])
    rooms = ([cond.room_file] if cond.room_file else list(rir_files())) if cond.room else []
    pieces: list[tuple[int, np.ndarray]] = []
    sent: list[Sent] = []
    pos = int(LEAD_IN_S * SR)
    off = int(round(synth.frame.lead_s * SR))       # transmission start -> chirp start
    for k, msg in enumerate(texts):
        text = msg if isinstance(msg, str) else vocab.decode(msg)
        wav, end = synth(msg)
        rir = None
        if cond.clip is not None:
            wav = ch.hard_clip(wav, cond.clip)
        if rooms:
            rir = rooms[k % len(rooms)]
            dry = ch.active_power(wav)
            wav = fftconv(wav, load_rir(rir))
            # Every reverberant transmission at the dry one's active power, so the
            # SNR holds per message whatever the room's gain.
            wav = wav * np.float32(np.sqrt(dry / max(ch.active_power(wav), 1e-20)))
        if cond.sim_room_m:
            dry = ch.active_power(wav)
            h = ch.shoebox_rir(float(rng.uniform(*cond.sim_rt60)), cond.sim_room_m, rng)
            wav = fftconv(ch.small_speaker(wav), h)
            wav = wav * np.float32(np.sqrt(dry / max(ch.active_power(wav), 1e-20)))
        if cond.tilt_db_oct:
            dry = ch.active_power(wav)
            wav = spectral_tilt(wav, cond.tilt_db_oct * float(rng.choice([-1.0, 1.0])))
            wav = wav * np.float32(np.sqrt(dry / max(ch.active_power(wav), 1e-20)))
        if cond.rt60:
            dry = ch.active_power(wav)
            wav = fftconv(wav, ch.exp_rir(cond.rt60, delay_s=0.02, rng=rng))
            wav = wav * np.float32(np.sqrt(dry / max(ch.active_power(wav), 1e-20)))
        pieces.append((pos, wav))
        sent.append(Sent(text, (pos + off) / SR, (pos + end) / SR, rir))
        pos += (end + int(round(0.15 * SR))) + int(round(rng.uniform(*GAP_S) * SR))
    total = max(pos, max(p + len(w) for p, w in pieces)) + int(RUN_OUT_S * SR)
    x = np.zeros(total, np.float32)
    for p, w in pieces:
        x[p: p + len(w)] += w
    if cond.drift:
        x = ch.drift(x, cond.drift)
        for s in sent:
            s.chirp_s *= 1.0 + cond.drift
            s.end_s *= 1.0 + cond.drift
    sources = sorted({s.rir for s in sent if s.rir})
    if cond.snr_db is not None:
        ps = ch.active_power(x)
        n = len(x)
        if noise_len_s is not None:
            n = int(round(noise_len_s * SR))
            if n < len(x):
                raise ValueError(f"noise_len_s {noise_len_s} s is shorter than the stream ({len(x) / SR:.1f} s)")
        if cond.noise == "real":
            loop = NoiseLoop(rng, [cond.noise_file] if cond.noise_file else None)
            noise = loop.read(n)
            sources += sorted(loop.used)
        else:
            noise = ch.colored_noise(n, cond.noise, rng)
        noise = noise[: len(x)]
        x = (x + noise * np.float32(np.sqrt(ps / 10 ** (cond.snr_db / 10)))).astype(np.float32)
    return Stream(x, sent, cond, seed, sources)


def spectral_tilt(x: np.ndarray, db_per_oct: float, pivot_hz: float = 1100.0) -> np.ndarray:
    """``x`` through a filter of ``db_per_oct`` (power) about ``pivot_hz``,
    flat below 100 Hz (zero phase, by FFT)."""
    n = len(x)
    f = np.fft.rfftfreq(n, 1.0 / SR)
    g = 10.0 ** (db_per_oct * np.log2(np.maximum(f, 100.0) / pivot_hz) / 20.0)
    return np.fft.irfft(np.fft.rfft(x) * g, n).astype(np.float32)


def fftconv(x: np.ndarray, h: np.ndarray) -> np.ndarray:
    """``x`` through the response ``h``, full length (unlike
    exporter.channel.convolve, which keeps ``len(x)``): a stream keeps the tail
    that rings on after a transmission."""
    from scipy import signal

    return signal.fftconvolve(x, h).astype(np.float32)   # full length: the tail rings on


# ----------------------------------------------------------------------------- receive
@dataclass
class Received:
    text: str
    valid: bool
    start_s: float
    end_s: float
    at_s: float                   # stream time when feed()/flush() returned it
    confidence: float
    sender: int | None = None
    ack: int | None = None        # the seq an ACK frame names

    @classmethod
    def of(cls, m: Any, at_s: float) -> "Received":
        return cls(m.text, bool(m.valid), float(m.start_s), float(m.end_s), float(at_s),
                   float(m.confidence), getattr(m, "sender", None), getattr(m, "ack", None))


def receive(rx: Any, wav: np.ndarray, chunk_s: float = CHUNK_S) -> list[Received]:
    """Feed ``wav`` in ``chunk_s`` chunks, then flush; every message with its time."""
    step = max(1, int(round(chunk_s * SR)))
    out: list[Received] = []
    for i in range(0, len(wav), step):
        msgs = rx.feed(wav[i: i + step])
        if msgs:
            t = rx.time_s
            out += [Received.of(m, t) for m in msgs]
    t = rx.time_s
    out += [Received.of(m, t) for m in rx.flush()]
    return out


@dataclass
class Score:
    n: int
    em: int = 0
    wrong_valid: int = 0
    duplicates: int = 0
    misplaced: int = 0            # right text, but nowhere near that message (should be 0)
    invalid: int = 0
    latencies: list[float] = field(default_factory=list)
    missed: list[str] = field(default_factory=list)
    wrong: list[str] = field(default_factory=list)

    @property
    def em_rate(self) -> float:
        return self.em / self.n if self.n else 0.0

    @property
    def wrong_rate(self) -> float:
        return self.wrong_valid / self.n if self.n else 0.0

    def latency(self, q: float) -> float | None:
        return float(np.percentile(self.latencies, q)) if self.latencies else None

    def to_dict(self) -> dict:
        d = asdict(self)
        d.pop("latencies")
        d.update(em_rate=self.em_rate, wrong_rate=self.wrong_rate,
                 latency_p50_s=self.latency(50), latency_p95_s=self.latency(95))
        return d


def score(sent: Sequence[Sent], received: Iterable[Received], tol_s: float = MATCH_TOL_S) -> Score:
    """Match valid messages to sent ones by text, then by time (the message's
    start within ``tol_s`` of the transmission's air span)."""
    sc = Score(n=len(sent))
    by_text: dict[str, list[int]] = {}
    for i, s in enumerate(sent):
        by_text.setdefault(s.text, []).append(i)
    got: set[int] = set()
    for r in received:
        if not r.valid:
            sc.invalid += 1
            continue
        cands = by_text.get(r.text)
        if not cands:
            sc.wrong_valid += 1
            sc.wrong.append(r.text)
            continue
        # a message may be read from any of its copies (robust profile): the
        # distance is to the transmission's air span, first chirp to last token
        def off(j: int) -> float:
            return max(sent[j].chirp_s - r.start_s, r.start_s - sent[j].end_s, 0.0)

        i = min(cands, key=off)
        if off(i) > tol_s:
            sc.misplaced += 1
            continue
        if i in got:
            sc.duplicates += 1
            continue
        got.add(i)
        sc.em += 1
        sc.latencies.append(r.at_s - sent[i].end_s)
    sc.missed = [s.text for i, s in enumerate(sent) if i not in got]
    return sc


# ----------------------------------------------------------------------------- running
def load_bundle(models_dir: str | None = None, threads: int = 1) -> Any:
    from edge_runtime.inference import ModelBundle

    return ModelBundle.load(models_dir, threads=threads)


def run_condition(bundle: Any, synth: Synth, texts: Sequence[str], cond: Condition,
                  seed: int = 0, noise_len_s: float | None = None) -> dict:
    from edge_runtime import Receiver

    stream = build_stream(synth, texts, cond, seed, noise_len_s)
    rx = Receiver(bundle=bundle)
    t0 = time.perf_counter()
    got = receive(rx, stream.wav)
    wall = time.perf_counter() - t0
    sc = score(stream.sent, got)
    res = dict(condition=cond.name, describe=cond.describe(), stream_s=stream.seconds,
               rx_wall_s=wall, rtf=wall / stream.seconds, stats=dict(rx.stats),
               sources=stream.sources, **sc.to_dict())
    if cond.room:
        res["per_room_em"] = per_room_em(stream.sent, sc)
    return res


def per_room_em(sent: Sequence[Sent], sc: Score) -> dict[str, float]:
    """Exact-match rate per measured room (the RIR each message went through)."""
    per: dict[str, list[int]] = {}
    hit = {s.text for s in sent} - set(sc.missed)
    for s in sent:
        per.setdefault(Path(s.rir or "").stem, []).append(int(s.text in hit))
    return {k: float(np.mean(v)) for k, v in per.items()}


def run_noise_only(bundle: Any, seconds: float = 60.0, seed: int = 0) -> dict:
    from edge_runtime import Receiver

    wav, files = noise_only(seconds, seed)
    rx = Receiver(bundle=bundle)
    got = receive(rx, wav)
    return dict(condition="noise_only", stream_s=len(wav) / SR, files=files,
                valid=sum(r.valid for r in got), invalid=sum(not r.valid for r in got),
                valid_texts=[r.text for r in got if r.valid], stats=dict(rx.stats))


def run_all(n: int = 100, seed: int = 0, models_dir: str | None = None,
            conditions: Sequence[str] | None = None, noise_s: float = 60.0,
            bundle: Any = None, log: Any = None, fec: int | None = None,
            random_frac: float = 0.5, profile: str = "normal", segment_gap_s: float | None = None,
            noise_len_s: float | None = None) -> dict:
    from edge_runtime import Transmitter

    bundle = bundle if bundle is not None else load_bundle(models_dir)
    tx = Transmitter(bundle=bundle, fec=fec, profile=profile)
    fec = tx.fec
    segment_gap_s = SEGMENT_GAP_S if segment_gap_s is None else float(segment_gap_s)
    synth = Synth(tx, segment_gap_s)
    texts = test_payloads(n, seed, random_frac=random_frac)
    results = []
    for cond in resolve_conditions(conditions):
        name = cond.name
        t0 = time.perf_counter()
        r = run_condition(bundle, synth, texts, cond, seed, noise_len_s)
        results.append(r)
        if log:
            log(f"  {name}: EM {r['em_rate']:.1%}, wrong-valid {r['wrong_valid']}, "
                f"{time.perf_counter() - t0:.0f} s")
    noise = run_noise_only(bundle, noise_s, seed) if noise_s > 0 else None
    models = getattr(bundle, "manifest", {}) or {}
    return dict(n=n, seed=seed, fec=fec, profile=tx.profile.name, random_frac=random_frac,
                segment_gap_s=segment_gap_s, noise_len_s=noise_len_s, models=str(getattr(bundle, "models_dir", "")),
                checkpoint=(models.get("checkpoint") or {}), provenance=getattr(bundle, "provenance", None),
                conditions=results, noise=noise)


# ----------------------------------------------------------------------------- report
def _pct(x: float) -> str:
    return f"{100 * x:6.1f}%"


def format_report(res: dict) -> str:
    lines = []
    ck = res.get("checkpoint") or {}
    lines.append(f"Artoo streams: {res['n']} messages per condition "
                 f"({100 * res.get('random_frac', 0):.0f}% uniformly random payloads), "
                 f"--profile {res.get('profile', 'normal')} --fec {res.get('fec')}, "
                 f"seed {res['seed']}, "
                 f"models {res['models']} ({res.get('provenance') or 'step ' + str(ck.get('step', '?'))})")
    hdr = (f"{'condition':<22} {'channel':<38} {'N':>4} {'EM':>7} {'wrong':>7} {'dup':>4} "
           f"{'invalid':>7} {'lat p50':>8} {'lat p95':>8} {'RTF':>6}")
    lines += [hdr, "-" * len(hdr)]
    for r in res["conditions"]:
        p50 = "-" if r["latency_p50_s"] is None else f"{r['latency_p50_s']:.2f} s"
        p95 = "-" if r["latency_p95_s"] is None else f"{r['latency_p95_s']:.2f} s"
        lines.append(f"{r['condition']:<22} {r['describe']:<38} {r['n']:>4} {_pct(r['em_rate']):>7} "
                     f"{_pct(r['wrong_rate']):>7} {r['duplicates']:>4} {r['invalid']:>7} "
                     f"{p50:>8} {p95:>8} {r['rtf']:>6.3f}")
    for r in res["conditions"]:
        if "per_room_em" in r:
            rooms = ", ".join(f"{k.replace('rir_', '')} {100 * v:.0f}%" for k, v in r["per_room_em"].items())
            lines.append(f"  {r['condition']} per room: {rooms}")
    real = [r for r in res["conditions"] if r["condition"].startswith("real_0dB:")]
    if real:
        em, n = sum(r["em"] for r in real), sum(r["n"] for r in real)
        worst = min(real, key=lambda r: r["em_rate"])
        lines.append(f"  real noise 0 dB overall: {em}/{n} = {_pct(em / n).strip()}, "
                     f"worst {worst['condition']} {_pct(worst['em_rate']).strip()}")
    noise = res.get("noise")
    if noise:
        lines.append(f"{'noise_only':<16} {'real noise alone (12 recordings)':<38} "
                     f"{noise['stream_s']:>3.0f}s  valid {noise['valid']}, invalid {noise['invalid']}, "
                     f"detections {noise['stats']['detections']}")
    lines.append("")
    lines.append("targets:")
    by = {r["condition"]: r for r in res["conditions"]}
    if "mixed_5dB" in by:
        em = by["mixed_5dB"]["em_rate"]
        lines.append(f"  EM at 5 dB mixed noise     >= 95%   {_pct(em).strip():>7}  "
                     f"{'PASS' if em >= TARGETS['em_5db'] else 'MISS'}")
    worst = max((r["wrong_rate"] for r in res["conditions"]), default=0.0)
    total_wrong = sum(r["wrong_valid"] for r in res["conditions"])
    total_n = sum(r["n"] for r in res["conditions"])
    lines.append(f"  wrong-valid (worst cond.)  <= 0.5%  {_pct(worst).strip():>7}  "
                 f"{'PASS' if worst <= TARGETS['wrong_valid'] else 'MISS'}   "
                 f"(all conditions: {total_wrong} / {total_n})")
    if noise:
        lines.append(f"  valid from {noise['stream_s']:.0f} s of noise    == 0     {noise['valid']:>7}  "
                     f"{'PASS' if noise['valid'] == 0 else 'MISS'}")
    wrong = [(r["condition"], w) for r in res["conditions"] for w in r["wrong"]]
    if wrong:
        lines.append("wrong valid messages: " + "; ".join(f"[{c}] {w!r}" for c, w in wrong[:20]))
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="bench_streams", description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=100, help="messages per condition (default 100)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--models", default=None, help="models directory (default: $ARTOO_MODELS or models/)")
    ap.add_argument("--conditions", default=None,
                    help="comma-separated subset of: " + ", ".join(CONDITIONS).replace("%", "%%"))
    ap.add_argument("--noise-s", type=float, default=60.0, help="seconds of noise alone (0: skip)")
    ap.add_argument("--profile", default="normal", choices=list(profiles.PROFILES),
                    help="transmitter speaking-rate profile (default normal)")
    ap.add_argument("--fec", type=int, default=None, choices=(1, 2, 3),
                    help="transmitter FEC level (default: the profile's)")
    ap.add_argument("--random-frac", type=float, default=0.5,
                    help="share of uniformly random payloads beside corpus messages (default 0.5)")
    ap.add_argument("--segment-gap", type=float, default=None, metavar="S",
                    help="silence between the segments of a message (default: the transmitter's, 0.1 s)")
    ap.add_argument("--noise-len-s", type=float, default=None, metavar="S",
                    help="draw each row's noise for S seconds and cut it to the stream, so that streams "
                         "of different lengths (another --segment-gap) hear the same realisation "
                         "(default: drawn for the stream's length)")
    ap.add_argument("--json", metavar="FILE", help="also write the full results as JSON")
    ap.add_argument("-q", "--quiet", action="store_true")
    a = ap.parse_args(argv)
    if a.segment_gap is not None and a.segment_gap < 0:
        ap.error(f"--segment-gap must be >= 0, got {a.segment_gap}")
    conds = [c.strip() for c in a.conditions.split(",")] if a.conditions else None
    try:
        resolve_conditions(conds)
    except KeyError as e:
        ap.error(f"unknown condition {e}; choose from {', '.join(CONDITIONS)}, real_0dB[:name]")
    log = None if a.quiet else (lambda s: print(s, file=sys.stderr, flush=True))
    t0 = time.perf_counter()
    try:
        res = run_all(a.n, a.seed, a.models, conds, a.noise_s, log=log, fec=a.fec,
                      random_frac=a.random_frac, profile=a.profile, segment_gap_s=a.segment_gap,
                      noise_len_s=a.noise_len_s)
    except ValueError as e:          # e.g. a --noise-len-s shorter than a stream
        ap.error(str(e))
    res["wall_s"] = time.perf_counter() - t0
    print(format_report(res))
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
