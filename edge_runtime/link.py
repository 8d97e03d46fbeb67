"""Reliable delivery on a shared air: acknowledgements, retransmission and
listen-before-talk (the link layer above :mod:`edge_runtime.framing`).

:class:`LinkCore` is the protocol without any I/O: feed it what the
microphone heard (:meth:`LinkCore.hear`), ask it what to play now
(:meth:`LinkCore.next_transmission`). Its clock is the microphone stream
(samples heard), so the live :class:`Link` (threads, PortAudio) and the
in-process simulation of ``benchmarks/bench_link.py`` run the same rules.

Protocol, per robot:

* **Stop and wait.** One data message is in flight at a time. A reliable
  send goes out, then waits ``ack_timeout_s`` after its last sample for an
  acknowledgement from the destination naming its sequence number
  (:func:`framing.ack_payload`); without one it is sent again, identical
  (same seq), up to ``retries`` more times. Broadcasts are never acknowledged.
* **Acknowledging.** Every valid message addressed to this robot is
  acknowledged, and so is every copy of it that the receiver reports as a
  duplicate (the first ACK may have been lost); the application sees it once.
  A receiver de-duplicates a retransmission by (sender, seq, payload)
  (:class:`framing.Reassembler`), so "acknowledged" implies "delivered".
  The ACK that answers such a copy (so our earlier ACK was lost) is spoken
  at the robust profile: three copies, which the sender's receiver averages
  (rate fallback, as 802.11 lowers its rate on retries). A sender's ACK
  deadline need not grow for it: a retry waits for idle air anyway, and an
  ACK heard late still ends the wait.
* **Matched ACKs.** A sender knows every symbol of the ACK it waits for, so
  its receiver also accepts a detection that holds that one frame with a few
  errors more than the FEC repairs (:mod:`edge_runtime.expect`; its own
  false-match bound, 1.5e-8 per detection).
* **Listen before talk** (802.11's DCF, in seconds instead of microseconds).
  The air is busy while this robot's receiver has a detection in progress
  (a chirp was found), or the short-term energy is ``busy_db`` over the noise
  floor (:class:`CarrierSense`). Time is divided into backoff *rounds* of
  ``classes`` slots (4 of 0.1 s), laid from the latest chirp heard, which
  every robot that heard it places to the sample; a robot starts only at the
  start of its own slot of a round, number ``id % classes``, after ``difs_s``
  of idle air. A data frame goes in the
  first round if the air has been idle for ``difs_s`` (at once if it has been
  idle for a whole round more and no backoff is pending); otherwise it draws a
  backoff of 0..CW-1 rounds (CW 8), which counts down only during idle air and
  freezes while someone talks. Two robots can start together only if they
  share a slot number *and* a round, so robots numbered 1..4 never do (with
  random slots, CW 32, two contenders met in the same slot 1 time in 32, and
  with DCF's frozen counters that was 6-12 % of data frames on the benchmark
  air). A retry draws from a smaller window (CW 4), not a larger one: most
  losses here are noise, not collisions, and a message that has waited a try
  already should not wait longer; it also bounds the give-up. An
  ACK that had to wait for the air also waits for its slot, so two owed ACKs
  do not answer together. After each of its own data frames a robot draws a
  post-backoff, so a busy sender cannot hog the air. An ACK waits only
  ``sifs_s`` of idle air (plus its slot, all under ``difs_s``), so it wins
  over new traffic.
* **Undecided frames.** A detection the receiver is still decoding past the
  longest frame after its chirp no longer makes the air busy (the receiver
  keeps a failed one for itself), but its addressee may still be decoding it
  and owe an ACK: until the receiver decides (and for at most ``nav_s`` more)
  it reserves the air against our data (NAV), and an owed ACK does not go
  while a later frame than the one it answers is undecided (it may be the
  next segment of a frame whose start we could not sense).
* **Yield.** A frame that has been handed to the speaker cannot be recalled;
  the caller may, in the transmission's lead silence, check :meth:`LinkCore.busy`
  and abort (see ``Transmission.abortable_s``): :class:`Playout` does, for the
  live :class:`Link` and ``artoo-rx --ack-device``, and so does the simulation.
* A robot ignores its own transmissions (the receiver drops frames whose
  sender is this robot's id) and does not sense its own voice.
"""
from __future__ import annotations

import logging
import threading
import time
from collections import deque
from dataclasses import dataclass, field, replace
from typing import Any, Iterator, Sequence

import numpy as np

from . import expect, framing, profiles
from .config import AUDIO, FRAME
from .preamble import ChirpSensor, message_offset
from .receiver import decided_within_s

log = logging.getLogger(__name__)

__all__ = ["LinkTiming", "CarrierSense", "Outgoing", "Transmission", "LinkCore",
           "DeliveryReport", "DeliveryError", "Speaker", "Playout", "Link", "frame_air_s"]

SR = AUDIO.sample_rate
HOP = AUDIO.hop
ACK_PROFILE = profiles.get("normal")


def frame_air_s(n_tokens: int, profile: profiles.Profile | None = None) -> float:
    """Seconds on the air of one segment of ``n_tokens`` (SOS..EOS) spoken
    at ``profile`` (default: normal): lead, chirp, guard, tokens, tail."""
    prof = profiles.get(profile)
    chip = prof.frames_per_token * HOP
    return (message_offset(prof.frame) + n_tokens * chip) / SR + prof.frame.tail_s


@dataclass(frozen=True)
class LinkTiming:
    """Timing rules of the link (seconds unless named otherwise)."""

    difs_s: float = 0.4        # idle air before a data frame (longer than a receiver's decode + sifs)
    sifs_s: float = 0.05       # idle air before an ACK
    # A slot must outlast the time to sense a talker who started one slot
    # earlier (chirp head 40 ms + a 20 ms hop + the lead-silence check)
    slot_s: float = 0.1
    classes: int = 4           # slots per backoff round; a robot speaks in slot id % classes
    slot_start_s: float = 0.04  # a robot starts within this of its slot's start (> one 20 ms audio step)
    cw: int = 8                # backoff window, rounds: a first try on a busy air, and the post-backoff
    # a retry's window: no growth (most losses are noise, not collisions), and
    # smaller, so that 4 tries to a robot that is not there end well inside
    # the 30 s a CLI has (with cw 8: median 26.8 s, max 29.6 s of 40 seeds)
    cw_retry: int = 4
    ack_margin_s: float = 0.7  # ack wait = decode + sifs + ACK air time + decode + this
    ack_stale_s: float = 3.0   # an ACK not on the air this long after its message is dropped (the sender retries by then)
    echo_s: float = 0.1        # after our own transmission (its 0.15 s tail included): audio I/O latency
    max_energy_busy_s: float = 4.0  # energy alone holds the air at most this long (noise, not a frame)
    chirp_hold_s: float = 2.5  # a sensed chirp holds the air until the receiver takes it over, at most this
    # no retry starts later than this after the first try: every copy then falls
    # inside the receivers' de-duplication window (framing.RETRY_S, from the latest copy)
    retry_span_s: float = framing.RETRY_S - 5.0
    # NAV (802.11's virtual carrier sense): after someone else's frame to a third
    # robot, or one we could not read, the air stays reserved this long for
    # its ACK, whose receiver may need until the end of its detection to decode
    nav_s: float = 2.5
    # rate fallback (802.11 lowers its rate on retries): the last try speaks
    # every segment twice, which the receiver averages with each other and
    # with the earlier tries (+3 dB). Twice, not three times: a send to a
    # robot that is not there still gives up within 30 s. 1: never
    last_try_copies: int = 2


class CarrierSense:
    """Energy carrier sense on 10 ms hops: busy when the mean power of the
    last ``window`` hops is ``busy_db`` over the noise floor, the 20th
    percentile of the last ``floor_s`` of hops that were not our own voice.
    Energy catches a talker within ~30 ms at moderate SNR; below about 0 dB it
    cannot, and the receiver's chirp detection (slower) takes over."""

    def __init__(self, busy_db: float = 6.0, floor_s: float = 8.0, window: int = 3) -> None:
        self.factor = 10.0 ** (busy_db / 10.0)
        self.window = int(window)
        self._hist: deque[float] = deque(maxlen=int(floor_s * SR / HOP))
        self._recent: deque[float] = deque(maxlen=self.window)
        self._rest = np.zeros(0, np.float32)
        self._floor = 0.0
        self._since_floor = 0

    def push(self, x: np.ndarray, own: bool = False) -> list[bool]:
        """Add samples; returns one busy flag per completed hop."""
        x = np.concatenate([self._rest, np.asarray(x, np.float32)])
        k = len(x) // HOP
        self._rest = x[k * HOP:].copy()
        if k == 0:
            return []
        pw = np.mean(x[: k * HOP].astype(np.float64).reshape(k, HOP) ** 2, axis=1)
        out = []
        for p in pw:
            self._recent.append(float(p))
            if not own:
                self._hist.append(float(p))
                self._since_floor += 1
            if self._since_floor >= 10 or not self._floor:
                if self._hist:
                    self._floor = float(np.percentile(self._hist, 20))
                self._since_floor = 0
            cur = sum(self._recent) / len(self._recent)
            out.append((not own) and cur > max(self._floor * self.factor, 1e-9))
        return out


@dataclass
class Outgoing:
    """One message handed to the link. ``state``: queued, on_air, ack_wait,
    acknowledged, sent (not reliable: played once), failed."""

    ids: list[int]
    to: int | None
    reliable: bool
    audio: np.ndarray
    seq: int
    authenticated: bool
    submitted_s: float
    state: str = "queued"
    tries: int = 0
    first_on_air_s: float | None = None
    done_s: float | None = None
    ack_deadline_s: float | None = None
    on_air_until_s: float | None = None   # end of the latest try (its ACK is answered after it)
    repeated_audio: np.ndarray | None = field(default=None, repr=False)   # LinkTiming.last_try_copies
    # the lead silence of ``audio`` and ``repeated_audio`` (their profiles'):
    # fast speaks 50 ms, not the frame's 100 ms
    lead_s: float = FRAME.lead_s
    repeated_lead_s: float = FRAME.lead_s
    done: threading.Event = field(default_factory=threading.Event, repr=False)

    @property
    def finished(self) -> bool:
        return self.state in ("acknowledged", "sent", "failed")

    @property
    def latency_s(self) -> float | None:
        return None if self.done_s is None else self.done_s - self.submitted_s

    def report(self) -> "DeliveryReport":
        # the seq as it goes on the air (what the receiver prints)
        seq = self.seq % (framing.AUTH_SEQ_MOD if self.authenticated else framing.SEQ_MOD)
        return DeliveryReport(to=self.to, seq=seq, tries=self.tries,
                              acknowledged=self.state == "acknowledged",
                              latency_s=self.latency_s, reliable=self.reliable)


@dataclass(frozen=True)
class DeliveryReport:
    to: int | None
    seq: int
    tries: int
    acknowledged: bool
    latency_s: float | None    # submit -> acknowledgement (reliable) or end of playback
    reliable: bool

    def to_dict(self) -> dict:
        d = {"to": self.to, "seq": self.seq, "tries": self.tries,
             "acknowledged": self.acknowledged, "reliable": self.reliable,
             "latency_s": None if self.latency_s is None else round(self.latency_s, 3)}
        return d


class DeliveryError(Exception):
    """A reliable send that no acknowledgement confirmed."""

    def __init__(self, report: DeliveryReport) -> None:
        self.report = report
        super().__init__(f"no acknowledgement from {report.to} after {report.tries} "
                         f"{'try' if report.tries == 1 else 'tries'}")


@dataclass
class Transmission:
    """Audio the caller should play now. ``abortable_s``: the lead silence at
    its start, during which a caller that can still stop playback may check
    :meth:`LinkCore.busy` and call :meth:`LinkCore.abort` (someone else began)."""

    audio: np.ndarray
    kind: str                  # "data" or "ack"
    start_s: float
    outgoing: Outgoing | None = None
    abortable_s: float = FRAME.lead_s
    ack_job: Any = None

    @property
    def duration_s(self) -> float:
        return len(self.audio) / SR

    @property
    def end_s(self) -> float:
        return self.start_s + self.duration_s


@dataclass
class _AckJob:
    to: int
    seq: int
    authenticated: bool
    due_s: float               # stale after this
    after_s: float = 0.0       # chirp of the frame it answers (stream s)
    delay_s: float = 0.0       # extra idle time it waits (its slot, once it had to defer)
    deferred: bool = False
    robust: bool = False       # spoken at the robust profile (the answer to a retry)


class LinkCore:
    """The protocol (see the module doc) for one robot, without I/O.

    ``tx``: a :class:`edge_runtime.transmitter.Transmitter` whose ``sender``
    is this robot; ``rx``: a :class:`edge_runtime.receiver.Receiver` with the
    same ``my_id``. ``ack``: acknowledge messages addressed to us.
    ``ack_fec``: FEC level of ACK frames (default 2: at -7 dB mixed noise an ACK
    gets through 50% of the time at level 1, 67% at 2, 77% at 3). ACKs are
    spoken at the normal profile whatever ``tx.profile`` is, so that a sender
    knows how long an ACK takes without knowing the receiver's profile.
    ``match_acks``: while waiting, the receiver also looks for the exact ACK
    frame expected (:mod:`edge_runtime.expect`): at -7.5 dB mixed noise an ACK
    is then heard 87% of the time instead of 75%.
    ``robust_acks``: the ACK that answers a copy of a message already
    delivered (our earlier ACK was lost) is spoken at the robust profile,
    three copies that the sender's receiver averages (rate fallback).
    """

    def __init__(self, tx: Any, rx: Any, *, ack: bool = True, retries: int = 3,
                 timing: LinkTiming = LinkTiming(), ack_fec: int = framing.DEFAULT_LEVEL,
                 seed: int | None = None, match_acks: bool = True, robust_acks: bool = True) -> None:
        if rx.my_id is None or int(rx.my_id) != int(tx.sender):
            raise ValueError(f"the receiver's my_id ({rx.my_id}) must be the transmitter's "
                             f"sender id ({tx.sender})")
        if retries < 0:
            raise ValueError(f"retries must be >= 0, got {retries}")
        if timing.sifs_s + (timing.classes - 1) * timing.slot_s >= timing.difs_s:
            raise ValueError("every ACK slot (sifs_s + slot) must end before difs_s: ACKs go first")
        self.tx, self.rx = tx, rx
        self.my_id = int(tx.sender)
        self.ack_enabled = bool(ack)
        self.retries = int(retries)
        self.t = timing
        self.ack_fec = int(ack_fec)
        self.match_acks = bool(match_acks)
        self.robust_acks = bool(robust_acks)
        self.rng = np.random.default_rng(seed)
        self.sense = CarrierSense()
        self.chirps = ChirpSensor()
        self._sensed: list[float] = []     # chirp onsets sensed, not yet detected by the receiver
        auth = tx.key is not None
        ack_tokens = len(framing.frame_message(framing.ack_payload(0, auth), 0, sender=0, dest=0,
                                               level=self.ack_fec,
                                               tag_fn=(lambda *a: 0) if auth else None).segments[0])
        self.ack_air_s = frame_air_s(ack_tokens, ACK_PROFILE)
        # receiver decode after the end of a frame: quiet detection + decode
        decode_s = 0.5
        self.ack_timeout_s = decode_s + timing.sifs_s + self.ack_air_s + decode_s + timing.ack_margin_s
        # an ACK at the robust profile: its copies follow the first within this
        robust = profiles.get("robust")
        self._robust_ack_s = robust.copies * frame_air_s(ack_tokens, robust)
        # longest hold of an ACK wait for a frame that began in it: a robust
        # ACK's last copy, read in its final window (Receiver: W + latency)
        self._answer_hold_s = self._robust_ack_s + decided_within_s()
        # the longest frame anyone may be sending, whatever their profile
        self._max_frame_s = max(frame_air_s(p.max_segment_tokens, p)
                                for p in profiles.PROFILES.values()) - FRAME.lead_s
        self.queue: deque[Outgoing] = deque()
        self.heard: list[Any] = []
        self.acks: deque[_AckJob] = deque()
        self._ack_audio: dict[tuple[int, int, bool], np.ndarray] = {}
        self._talk_from = self._talk_until = -1.0   # our own voice (stream seconds)
        self._idle_since = 0.0
        self._energy_busy_since: float | None = None
        self._busy = False
        self._frame_until = -1.0           # a frame we decoded early is on the air until then
        self._nav_until = -1.0             # no data frame of ours before then (LinkTiming.nav_s)
        self._backoff: int | None = None   # rounds left; None: none drawn
        self._slot = self.my_id % timing.classes
        self._round_s = timing.classes * timing.slot_s
        self._own_chirp_s = self._prev_own_chirp_s = 0.0   # chirp start of our latest transmission
        self._round_clock = 0.0            # idle time counted towards the next round
        self.stats = dict(data_tx=0, ack_tx=0, retries=0, acknowledged=0, failed=0,
                          aborted=0, delivered=0, acks_heard=0, acks_stale=0)

    # ------------------------------------------------------------------ clock
    @property
    def now(self) -> float:
        return float(self.rx.time_s)

    # ------------------------------------------------------------------ API
    def submit(self, ids: Sequence[int], to: int | None = None, reliable: bool = False) -> Outgoing:
        """Queue a message (payload ids). Synthesis happens here, once: every
        retransmission is the same audio with the same sequence number."""
        if reliable and to is None:
            raise ValueError("a reliable send needs a destination (broadcasts are never acknowledged)")
        audio = self.tx.synthesize_ids(list(ids), to=to)
        out = Outgoing(ids=[int(i) for i in ids], to=to, reliable=bool(reliable), audio=audio,
                       seq=int(self.tx.last_seq), authenticated=self.tx.key is not None,
                       submitted_s=self.now, lead_s=self._lead_s(self._tx_profile()))
        self.queue.append(out)
        return out

    def busy(self) -> bool:
        """Is the air busy (someone else, or our own voice once past its lead silence)?"""
        return self._busy

    def hear(self, chunk: np.ndarray) -> list[Any]:
        """Feed microphone samples (16 kHz, mono). Returns the data messages
        delivered to the application (valid, for us or broadcast, once each);
        handles ACKs and schedules our own."""
        chunk = np.asarray(chunk, np.float32).reshape(-1)
        t0 = self.now
        own = self._own(t0)
        flags = self.sense.push(chunk, own=own)
        onset, _ = self.chirps.push(chunk)
        if onset and not own:
            self._sensed.append(t0)
        msgs = self.rx.feed(chunk)
        self.heard = msgs                  # everything the receiver reported (for printing)
        delivered = self._handle(msgs)
        self._update_air(t0, flags)
        return delivered

    def next_transmission(self) -> Transmission | None:
        """What to play now, if the rules allow anything: an ACK first, else
        the head of the queue (first try, or a retry whose ACK wait ran out)."""
        now = self.now
        self._expire(now)
        if now < self._talk_until:
            return None
        idle = 0.0 if self._busy else now - self._idle_since
        while self.acks and self.acks[0].due_s < now:
            job = self.acks.popleft()
            self.stats["acks_stale"] += 1
            log.debug("ACK to %d for seq %d dropped (stale)", job.to, job.seq)
        if self.acks and self._busy and not self.acks[0].deferred:
            # someone else has the air: when it frees, other robots may owe
            # ACKs too, so answer in our own slot
            self.acks[0].deferred = True
            self.acks[0].delay_s = self.t.slot_s * self._slot
        if (self.acks and idle >= self.t.sifs_s + self.acks[0].delay_s
                and not self._undecided_after(self.acks[0].after_s)):
            job = self.acks.popleft()
            log.debug("ACK to %d for seq %d", job.to, job.seq)
            return self._start(Transmission(self._ack_wav(job), "ack", now, ack_job=job,
                                            abortable_s=self._lead_s(ACK_PROFILE)))
        head = self._head()
        if head is None or head.state == "ack_wait":
            return None
        if head.tries and self._past_retry_span(head, now):
            self._give_up(head, now)
            return None
        if self._busy or now < self._nav_until:
            # DCF: a frame that finds the air busy backs off. One whose backoff
            # already ran out keeps it: its slot is the rest of its count, so
            # it goes first when the air frees, after lower slots at zero
            if self._backoff is None:
                self._draw_backoff(head.tries)
            return None
        idle = now - max(self._idle_since, self._nav_until)
        if self._backoff is None and head.tries:
            self._draw_backoff(head.tries)
        if self._backoff is None and idle >= self.t.difs_s + self._round_s:
            # a first try, with no backoff pending, on an air idle for a whole
            # round: anyone else at zero would have spoken in it (802.11's
            # immediate access; waiting for our slot cost quiet air 0.2 s)
            return self._start_data(head, now)
        if not self._backoff and idle >= self.t.difs_s and self._in_my_slot():
            # a first try that found the air idle, or a backoff that ran out
            self._backoff = None
            return self._start_data(head, now)
        return None

    def abort(self, tr: Transmission) -> None:
        """The caller stopped ``tr`` in its lead silence (nothing was heard of
        it): it goes again in its slot once the air frees."""
        self.stats["aborted"] += 1
        log.debug("%s yielded in its lead silence", tr.kind)
        self._talk_from = self._talk_until = -1.0
        self._own_chirp_s = self._prev_own_chirp_s      # it never sounded
        if tr.kind == "ack":
            if tr.ack_job is not None:
                self.acks.appendleft(tr.ack_job)   # still owed: after the other talker
            return
        out = tr.outgoing
        assert out is not None
        out.tries -= 1
        out.state = "queued"
        out.ack_deadline_s = None
        self.stats["data_tx"] -= 1
        self._backoff = 0         # a lower slot won this round: ours is next when the air frees

    def pending(self) -> bool:
        """Anything still to send or to wait for?"""
        return bool(self.queue or self.acks)

    # ------------------------------------------------------------------ internals
    def _head(self) -> Outgoing | None:
        while self.queue and self.queue[0].finished:
            self.queue.popleft()
        return self.queue[0] if self.queue else None

    def _draw_backoff(self, tries: int) -> None:
        cw = self.t.cw_retry if tries else self.t.cw
        self._backoff = int(self.rng.integers(0, cw))
        self._round_clock = 0.0

    def _in_my_slot(self) -> bool:
        """Is now the start of our slot of a round? Rounds are laid from the
        latest chirp start heard (or our own), an instant every robot that
        heard it shares to the sample; each robot's own idle time would not
        do: when its busy state ends depends on what its receiver decoded."""
        det = self.rx.recent_chirps
        ref = max(det[-1] if det else 0.0, self._own_chirp_s)
        phase = (self.now - ref) % self._round_s - self._slot * self.t.slot_s
        # start early in the slot: the next robot's slot begins slot_s later
        return -1e-6 <= phase < self.t.slot_start_s

    def _others_pending(self) -> list[float]:
        """Chirp times of the receiver's undecided detections, our own voice left out."""
        return [c for c in self.rx.pending_chirps if not self._own(c)]

    def _undecided_after(self, t_s: float) -> bool:
        """Is a detection of a frame later than ``t_s`` still being decoded
        (at most ``max_frame + nav_s`` after its chirp)?"""
        now = self.now
        return any(c > t_s + 0.3 and now - c < self._max_frame_s + self.t.nav_s
                   for c in self._others_pending())

    def _own(self, t: float) -> bool:
        """Is what the microphone hears at ``t`` our own voice? Not in a
        transmission's lead silence: that is when we can still yield."""
        return self._talk_from <= t < self._talk_until + self.t.echo_s

    def _start(self, tr: Transmission) -> Transmission:
        self._talk_from = tr.start_s + tr.abortable_s
        self._prev_own_chirp_s, self._own_chirp_s = self._own_chirp_s, tr.start_s + tr.abortable_s
        self._talk_until = tr.end_s
        self.stats["ack_tx" if tr.kind == "ack" else "data_tx"] += 1
        return tr

    def _start_data(self, out: Outgoing, now: float) -> Transmission:
        out.tries += 1
        if out.tries > 1:
            self.stats["retries"] += 1
        out.state = "on_air"
        if out.first_on_air_s is None:
            out.first_on_air_s = now
        audio, lead = out.audio, out.lead_s
        if out.tries == self.retries + 1 and self.retries and self.t.last_try_copies > 1:
            audio, lead = self._repeated_audio(out), out.repeated_lead_s
        tr = Transmission(audio, "data", now, outgoing=out, abortable_s=lead)
        end = tr.end_s
        out.on_air_until_s = end
        if out.reliable:
            out.ack_deadline_s = end + self.ack_timeout_s
            if out.tries == 1 and self.match_acks and hasattr(self.rx, "expect"):
                # we know the ACK's every symbol: let the receiver look for it
                key = self.tx.key
                self.rx.expect(("ack", id(out)), expect.expected_ack(
                    out.report().seq, sender=int(out.to), dest=self.my_id, level=self.ack_fec,
                    tag_fn=key.tag if key is not None else None, profile=ACK_PROFILE))
        else:
            out.ack_deadline_s = end
        # post-backoff: the next frame of ours waits its turn behind others
        self._draw_backoff(0)
        log.debug("data seq %d to %s, try %d, %.2f s", out.seq, out.to, out.tries, tr.duration_s)
        return self._start(tr)

    def _repeated_audio(self, out: Outgoing) -> np.ndarray:
        """``out``'s frame (same seq and FEC) with every segment spoken
        ``last_try_copies`` times, as the robust profile speaks it; its own
        audio if its profile repeats already or the models lack robust."""
        if out.repeated_audio is None:
            prof = self._tx_profile()
            if prof.copies >= self.t.last_try_copies or not self._robust_declared():
                out.repeated_audio, out.repeated_lead_s = out.audio, out.lead_s
            else:
                twice = replace(profiles.get("robust"), copies=self.t.last_try_copies,
                                length_scale=prof.length_scale)
                out.repeated_audio = self._synthesize_as(twice, self.tx.fec, out.ids, out.to, out.seq)
                out.repeated_lead_s = self._lead_s(twice)
        return out.repeated_audio

    def _tx_profile(self) -> profiles.Profile:
        return getattr(self.tx, "profile", ACK_PROFILE)

    def _lead_s(self, profile: profiles.Profile) -> float:
        """The lead silence of a transmission spoken at ``profile``: the
        window in which it can still yield, and where its chirp begins."""
        return profile.frame_on(getattr(self.tx, "frame", FRAME)).lead_s

    def _synthesize_as(self, profile: profiles.Profile, fec: int, ids: Sequence[int],
                       to: int | None, seq: int) -> np.ndarray:
        """``ids`` framed with ``seq`` at ``fec`` and spoken at ``profile``,
        leaving the transmitter's own profile, FEC and last seq as they were."""
        saved = (self._tx_profile(), self.tx.fec, self.tx.last_seq)
        self.tx.profile, self.tx.fec = profile, fec
        try:
            return self.tx.synthesize_ids(ids, to=to, seq=seq)
        finally:
            self.tx.profile, self.tx.fec, self.tx.last_seq = saved

    def _robust_declared(self) -> bool:
        """Do the models decode the robust profile (every receiver runs them)?"""
        known = getattr(getattr(self.tx, "bundle", None), "profiles", None)
        return known is None or "robust" in known

    def _expire(self, now: float) -> None:
        head = self._head()
        if head is None or head.ack_deadline_s is None or now < head.ack_deadline_s:
            if head is not None and head.state == "on_air" and now >= self._talk_until:
                head.state = "ack_wait" if head.reliable else head.state
            return
        if not head.reliable:
            self._finish(head, "sent", now)
        elif self._answer_undecided(head, now):
            return     # a frame that began in the wait is still being read: it may be the ACK
        elif head.tries > self.retries or self._past_retry_span(head, now):
            self._give_up(head, now)
        else:
            head.state = "queued"
            head.ack_deadline_s = None
            self._draw_backoff(head.tries)

    def _answer_undecided(self, out: Outgoing, now: float) -> bool:
        """Did someone start a frame after ``out``'s try ended and before its
        ACK wait ran out (or within a robust ACK's copies of that), and is it
        still being decoded? It may be the ACK: a receiver decides a hard
        frame only once its whole window is in (~3.3 s after the chirp, up to
        ``decided_within_s()`` if a later chirp cut it), and answers a copy of
        a message it already has at the robust profile, ~4 s long. Retrying
        over it lost the ACK (bench_link seed 0: 3 of 4 given-up messages
        had been delivered, their ACK heard 0.4-3 s after the give-up).
        Holds at most ``_answer_hold_s`` past the deadline."""
        assert out.ack_deadline_s is not None
        if out.on_air_until_s is None or now >= out.ack_deadline_s + self._answer_hold_s:
            return False
        lo, hi = out.on_air_until_s - 0.3, out.ack_deadline_s + self._robust_ack_s
        starts = self._others_pending() + self._sensed
        return any(lo < c <= hi for c in starts)

    def _past_retry_span(self, out: Outgoing, now: float) -> bool:
        """Would a try starting now fall outside LinkTiming.retry_span_s of the first?"""
        return now - (out.first_on_air_s or now) > self.t.retry_span_s

    def _give_up(self, out: Outgoing, now: float) -> None:
        self._finish(out, "failed", now)
        self.stats["failed"] += 1
        log.info("no acknowledgement from %d for seq %d after %d tries", out.to, out.seq, out.tries)

    def _finish(self, out: Outgoing, state: str, now: float) -> None:
        if hasattr(self.rx, "unexpect"):
            self.rx.unexpect(("ack", id(out)))
        out.state = state
        out.done_s = now
        out.done.set()

    def _ack_wav(self, job: _AckJob) -> np.ndarray:
        robust = job.robust and self._robust_declared()
        key = (job.to, job.seq, job.authenticated, robust)
        wav = self._ack_audio.get(key)
        if wav is None:
            wav = self._synthesize_as(profiles.get("robust") if robust else ACK_PROFILE, self.ack_fec,
                                      framing.ack_payload(job.seq, job.authenticated), job.to, 0)
            if len(self._ack_audio) > 32:
                self._ack_audio.clear()
            self._ack_audio[key] = wav
        return wav

    def _handle(self, msgs: list[Any]) -> list[Any]:
        delivered = []
        now = self.now
        events = getattr(self.rx, "nav_events", None)
        while events:
            # a frame to a third robot, or one we could not read: its ACK may follow
            self._nav_until = max(self._nav_until, events.popleft() + self.t.nav_s)
        for m in msgs:
            # decoded before its tail had passed: the frame holds the air until it ends
            self._frame_until = max(self._frame_until, float(m.end_s) + FRAME.tail_s)
            if m.ack is not None:
                if m.valid and m.dest == self.my_id:
                    self.stats["acks_heard"] += 1
                    self._on_ack(m.sender, m.ack, now)
                continue
            to_us = m.dest == self.my_id
            if not m.valid:
                log.debug("from %s seq %s not delivered: %s", m.sender, m.seq, m.reason)
            if m.valid:
                delivered.append(m)
                self.stats["delivered"] += 1
                log.debug("delivered from %d seq %d: %s", m.sender, m.seq, m.text)
            if to_us and self.ack_enabled and (m.valid or m.reason in ("duplicate", "replay")):
                auth = self.tx.key is not None   # with a key only verified messages get here
                job = next((j for j in self.acks if j.to == m.sender and j.seq == m.seq), None)
                if job is None:
                    # a copy of a message we delivered before: our ACK was lost,
                    # so this one is spoken at the robust profile (rate fallback)
                    self.acks.append(_AckJob(m.sender, int(m.seq), auth, now + self.t.ack_stale_s,
                                             after_s=float(m.start_s),
                                             robust=not m.valid and self.robust_acks))
                else:
                    # another copy (a robust profile's next one, or a retry):
                    # the sender is still talking, so the owed ACK is not stale
                    job.due_s = max(job.due_s, now + self.t.ack_stale_s)
        return delivered

    def _on_ack(self, sender: int, seq: int, now: float) -> None:
        head = self._head()
        if head is None or not head.reliable or head.to != sender or head.tries == 0:
            return
        mod = framing.AUTH_SEQ_MOD if head.authenticated else framing.SEQ_MOD
        if seq % mod != head.seq % mod:
            return
        self.stats["acknowledged"] += 1
        self._finish(head, "acknowledged", now)
        log.debug("seq %d acknowledged by %d after %d tries", head.seq, sender, head.tries)

    def _update_air(self, t0: float, flags: list[bool]) -> None:
        """Advance the idle/busy state and the backoff over the hops just heard."""
        # a detection in progress holds the air for at most the longest frame
        # after its chirp (the receiver keeps a failed one longer, for itself)
        chirps = self.rx.pending_chirps
        pending = not self._own(t0) and any(self.now - c < self._max_frame_s for c in chirps)
        # past that, a detection still undecided keeps our data off the air
        # (its addressee may owe an ACK; see the module doc), for at most nav_s
        undecided = [c + self._max_frame_s + self.t.nav_s for c in self._others_pending()
                     if c + self._max_frame_s <= self.now]
        if undecided and not self._own(t0):
            self._nav_until = max(self._nav_until, min(self.now, max(undecided)))
        # a sensed onset holds the air until the receiver has its detection
        # (then ``pending`` speaks for it) or chirp_hold_s has passed
        now = self.now
        det = self.rx.recent_chirps
        self._sensed = [tc for tc in self._sensed if now - tc < self.t.chirp_hold_s
                        and not any(abs(d - tc) < 0.3 for d in det)]
        pending = pending or bool(self._sensed)
        hop_s = HOP / SR
        for i, eb in enumerate(flags):
            t = t0 + (i + 1) * hop_s
            if eb:
                if self._energy_busy_since is None:
                    self._energy_busy_since = t
                if t - self._energy_busy_since > self.t.max_energy_busy_s:
                    eb = False              # a noise that never stops is not a talker
            else:
                self._energy_busy_since = None
            # our own voice is on the air too: no idle time (and no slots) during it
            busy = (eb or pending or t < self._frame_until or t < self.rx.more_until
                    or self._own(t))
            if busy:
                self._busy = True
                continue
            if self._busy:
                self._busy = False
                self._idle_since = t
            # a backoff counts rounds of idle air after difs_s, the part of a
            # round an idle spell leaves kept for the next (idle spells on a
            # busy air are mostly shorter than a round: counting only whole
            # ones starved the robots that had drawn a long backoff)
            if self._backoff and t - max(self._idle_since, self._nav_until) >= self.t.difs_s:
                self._round_clock += hop_s
                if self._round_clock >= self._round_s - 1e-9:
                    self._round_clock -= self._round_s
                    self._backoff -= 1
                    if not self._backoff and self._head() is None:
                        # a post-backoff run out with nothing to send: the next
                        # frame may take immediate access (802.11). Not with a
                        # frame waiting: robots whose idle time ends together
                        # would then start together, off their slots
                        self._backoff = None
        if not flags and pending and not self._busy:
            self._busy = True


# ---------------------------------------------------------------------------- live
class Speaker:
    """Plays the link's transmissions, in order, on one output device, from a
    thread of its own (playback blocks; the microphone must keep flowing)."""

    def __init__(self, device: int | str | None = None, volume: float = 1.0,
                 play: Any = None) -> None:
        if play is None:
            from .audio_io import play
        self._play = play
        self.device, self.volume = device, float(volume)
        self._q: deque[Transmission] = deque()
        self._cv = threading.Condition()
        self._stop = False
        self.played = 0
        self._th = threading.Thread(target=self._run, name="artoo-speaker", daemon=True)
        self._th.start()

    def put(self, tr: Transmission) -> None:
        with self._cv:
            self._q.append(tr)
            self._cv.notify_all()

    def idle(self) -> bool:
        with self._cv:
            return not self._q and not getattr(self, "_busy", False)

    def close(self, wait_s: float = 10.0) -> None:
        """Play what is queued (up to ``wait_s``), then stop."""
        deadline = time.monotonic() + wait_s
        while not self.idle() and time.monotonic() < deadline:
            time.sleep(0.02)
        with self._cv:
            self._stop = True
            self._cv.notify_all()
        self._th.join(timeout=1.0)

    def _run(self) -> None:
        while True:
            with self._cv:
                while not self._q and not self._stop:
                    self._cv.wait(0.2)
                if self._stop:
                    return
                tr = self._q.popleft()
                self._busy = True
            try:
                self._play(tr.audio * np.float32(self.volume), device=self.device, sample_rate=SR)
                self.played += 1
            except Exception as e:  # noqa: BLE001 - a lost frame: the link retries it
                log.warning("playback failed: %s", e)
            finally:
                with self._cv:
                    self._busy = False


class Playout:
    """Plays a :class:`LinkCore`'s transmissions on a :class:`Speaker` with
    the yield rule of the simulation: a transmission is held, listening,
    for its lead silence, and aborted if someone else starts meanwhile;
    otherwise what follows the lead goes to the speaker (whose playback adds
    its own start-up silence; with audio steps as long as the lead, nothing
    is held). Two robots whose slots are one slot apart
    then do not both speak: the later one hears the earlier one's chirp
    before its own would sound. Call :meth:`step` after each
    :meth:`LinkCore.hear`."""

    def __init__(self, core: LinkCore, speaker: Any, chunk_s: float = 0.02) -> None:
        self.core, self.speaker, self.chunk_s = core, speaker, float(chunk_s)
        self._held: Transmission | None = None

    def step(self) -> None:
        tr = self._held
        if tr is None:
            tr = self.core.next_transmission()
            if tr is None:
                return
            self._held = tr
        lead_end = tr.start_s + tr.abortable_s
        if self.core.busy() and self.core.now < lead_end:
            self.core.abort(tr)          # someone else began: nothing of ours has sounded
            self._held = None
        elif self.core.now + self.chunk_s >= lead_end:
            # the lead we listened through is not played (the chirp keeps its time)
            waited = int(round(min(max(self.core.now - tr.start_s, 0.0), tr.abortable_s) * SR))
            self.speaker.put(Transmission(tr.audio[waited:], tr.kind, self.core.now, tr.outgoing,
                                          tr.abortable_s - waited / SR, tr.ack_job))
            self._held = None


class Link:
    """A robot's two-way link on real audio devices.

        link = Link(id=1, mic="monitor", speaker="sink")
        report = link.send("<GOTO> bay 3", to=2, reliable=True)   # DeliveryReport, or DeliveryError
        for msg in link.messages():                               # Receiver.Message, once each
            ...

    ``mic``/``speaker``: device name substrings or indices (None: default).
    ``ack``: acknowledge messages addressed to us (default True). ``pack``:
    send long prose packed (:class:`edge_runtime.Transmitter`). A capture
    thread feeds the microphone to :class:`LinkCore` in 20 ms steps and hands
    what it asks for to a :class:`Speaker`.
    """

    CHUNK_S = 0.02

    def __init__(self, id: int, mic: str | int | None = None, speaker: str | int | None = None, *,
                 models: str | None = None, key: Any = None, fec: int | None = None,
                 profile: str | None = None,
                 ack: bool = True, retries: int = 3, accept_from: Sequence[int] | None = None,
                 timing: LinkTiming = LinkTiming(), bundle: Any = None, seq_store: Any = None,
                 replay_state: str | None = None, volume: float = 1.0,
                 play: Any = None, pack: bool = False) -> None:
        from . import audio_io
        from .receiver import Receiver
        from .transmitter import Transmitter

        if bundle is None:
            from .inference import ModelBundle

            bundle = ModelBundle.load(models)
        mic_idx = audio_io.find_device(mic, kind="input") if mic is not None else None
        spk_idx = audio_io.find_device(speaker, kind="output") if speaker is not None else None
        tx = Transmitter(bundle=bundle, sender=id, fec=fec, key=key, seq_store=seq_store,
                         profile=profile, pack=pack)
        rx = Receiver(bundle=bundle, my_id=id, accept_from=accept_from, key=key,
                      replay_state=replay_state)
        self.core = LinkCore(tx, rx, ack=ack, retries=retries, timing=timing)
        self.speaker = Speaker(spk_idx, volume, play=play)   # play: e.g. PlayLock.wrap
        self._playout = Playout(self.core, self.speaker, self.CHUNK_S)
        self._lock = threading.Condition()
        self._inbox: deque[Any] = deque()
        self._stop = threading.Event()
        self._ring = audio_io.RingBuffer(int(10 * SR))
        self._stream = audio_io.open_input_stream(mic_idx, SR, blocksize=int(self.CHUNK_S * SR),
                                                  ring=self._ring)
        self._stream.start()
        self._th = threading.Thread(target=self._capture, name="artoo-link-rx", daemon=True)
        self._th.start()

    # -- public ---------------------------------------------------------------
    def send(self, text: str, to: int | None = None, reliable: bool = False,
             timeout: float | None = None) -> DeliveryReport:
        """Send ``text`` (listen-before-talk); with ``reliable`` wait for the
        acknowledgement. Raises :class:`DeliveryError` when none came after
        every retry, ValueError for a reliable broadcast or a bad text."""
        from .transmitter import Transmitter

        ids = Transmitter.encode(text)
        with self._lock:
            out = self.core.submit(ids, to=to, reliable=reliable)
        if not out.done.wait(timeout):
            raise TimeoutError(f"send to {to} still in progress after {timeout} s")
        rep = out.report()
        if reliable and not rep.acknowledged:
            raise DeliveryError(rep)
        return rep

    def messages(self, timeout: float | None = None) -> Iterator[Any]:
        """Received messages (valid, for us or broadcast), each once, until
        :meth:`close`, or until ``timeout`` seconds pass without one."""
        while not self._stop.is_set():
            with self._lock:
                if not self._inbox:
                    self._lock.wait(timeout if timeout is not None else 0.2)
                    if not self._inbox:
                        if timeout is not None:
                            return
                        continue
                m = self._inbox.popleft()
            yield m

    def close(self) -> None:
        self._stop.set()
        with self._lock:
            self._lock.notify_all()
        self._th.join(timeout=2.0)
        self.speaker.close(wait_s=0.0)
        try:
            self._stream.stop()
            self._stream.close()
        except Exception:  # noqa: BLE001 - PortAudio on the way out
            pass

    def __enter__(self) -> "Link":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- thread ---------------------------------------------------------------
    def _capture(self) -> None:
        step = int(self.CHUNK_S * SR)
        while not self._stop.is_set():
            self._ring.wait(step, timeout=0.2)
            chunk = self._ring.read_available()
            if not chunk.size:
                continue
            with self._lock:
                got = self.core.hear(chunk)
                self._playout.step()
                if got:
                    self._inbox.extend(got)
                self._lock.notify_all()
