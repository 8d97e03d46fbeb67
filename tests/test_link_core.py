"""edge_runtime.link.LinkCore on a simulated air (benchmarks/bench_link.py's
timeline, the shipped models): acknowledgements, retransmission after a lost
ACK, once-only delivery, give-up, and the usage rules."""
from __future__ import annotations

import numpy as np
import pytest

from benchmarks import bench_link as bl
from edge_runtime import framing, vocab
from edge_runtime.link import LinkTiming


@pytest.fixture(scope="module")
def bundle():
    return bl.load_bundle(None)


def robots(bundle, plan1, ids=(1, 2)):
    t = LinkTiming()
    return [bl.make_robot(i, bundle, plan1 if i == ids[0] else [], True, 0, t) for i in ids]


def test_acknowledged_once_each_on_quiet_air(bundle):
    msgs = [(2, vocab.encode(x)) for x in ("<STOP>", "<GO>", "<STOP>")]
    rs = robots(bundle, msgs)
    air = bl.Air(40.0, 0.0, 0)
    bl.simulate(rs, air, 35.0, progress=False)
    sent = rs[0].sent
    assert [o.state for o in sent] == ["acknowledged"] * 3
    assert [o.tries for o in sent] == [1, 1, 1]
    assert [m.text for _, m in rs[1].got] == ["<STOP>", "<GO>", "<STOP>"]   # the repeat is not swallowed
    assert rs[1].core.stats["ack_tx"] == 3 and rs[0].core.rx.stats["own"] >= 3
    # stop and wait: the next message goes out only after the previous ACK
    assert all(b.first_on_air_s >= a.done_s for a, b in zip(sent, sent[1:]))


def test_lost_ack_means_retransmission_delivered_once(bundle):
    """The first ACK never reaches the air: robot 1 retransmits the same seq,
    robot 2 acknowledges it again but delivers the message only once."""
    rs = robots(bundle, [(2, vocab.encode("<GOTO> bay 3"))])
    air = bl.Air(40.0, 0.0, 0)
    dropped = []

    class DropFirstAck(list):
        def append(self, o):
            if o.kind == "ack" and not dropped:
                dropped.append(o)
                o.aborted = True      # never heard
            super().append(o)
    air.on_air = DropFirstAck()
    bl.simulate(rs, air, 35.0, progress=False)
    out = rs[0].sent[0]
    assert dropped and out.state == "acknowledged" and out.tries == 2
    assert [m.text for _, m in rs[1].got] == ["<GOTO> bay 3"]
    assert rs[1].core.rx.stats["duplicates"] == 1 and rs[1].core.stats["ack_tx"] == 2
    # the ACK of the copy is spoken at the robust profile: three copies
    first, second = [o for o in air.on_air if o.kind == "ack"]
    assert len(second.audio) > 3 * len(first.audio)


def test_no_such_robot_gives_up_after_retries(bundle):
    rs = robots(bundle, [(3, vocab.encode("hello"))])
    air = bl.Air(60.0, 0.0, 0)
    bl.simulate(rs, air, 55.0, progress=False)
    out = rs[0].sent[0]
    assert out.state == "failed" and out.tries == 4
    assert out.latency_s is not None and out.latency_s < 30.0
    rep = out.report()
    assert not rep.acknowledged and rep.seq == out.seq % framing.SEQ_MOD


def test_give_up_is_bounded_by_the_retry_window(bundle):
    """4 tries to a robot that is not there: whatever the seed draws, the
    retries' backoffs (CW 4 rounds) keep the give-up well inside the 30 s a
    CLI has, and the seeds differ by no more than those backoffs."""
    from benchmarks.bench_giveup import give_up_s

    t, times = LinkTiming(), []
    for seed in (0, 1, 2, 3):
        s, tries = give_up_s(bundle, "<GOTO> bay 3", seed)    # raises unless it gave up
        assert tries == 4
        times.append(s)
    spread = 3 * (t.cw_retry - 1) * t.classes * t.slot_s
    assert max(times) - min(times) <= spread + 0.05, times
    assert max(times) < 26.0, times


def test_reliable_broadcast_is_a_usage_error(bundle):
    rs = robots(bundle, [])
    with pytest.raises(ValueError, match="destination"):
        rs[0].core.submit(vocab.encode("hi"), to=None, reliable=True)


def test_ack_payload_roundtrip_and_not_a_message():
    for auth in (False, True):
        for seq in (0, 5, 15, 40_000):
            p = framing.ack_payload(seq, auth)
            assert framing.parse_ack(p) == seq % (framing.AUTH_SEQ_MOD if auth else framing.SEQ_MOD)
    assert framing.parse_ack(vocab.encode("<ACK> ok")) is None     # text after <ACK>: a message
    assert framing.parse_ack(vocab.encode("hello")) is None


def test_chirp_sensor_sees_a_talker_within_its_lead(bundle):
    """The onset is sensed 40 ms into the chirp, whatever the chunk size, and
    real noise stays under the threshold."""
    from benchmarks.streams import load_noise, noise_files
    from edge_runtime.preamble import ChirpSensor, assemble

    sig = assemble(np.zeros(4000, np.float32))
    x = np.concatenate([np.zeros(5000, np.float32), sig])
    for chunk in (320, 1600):
        s = ChirpSensor()
        first = next(i for i in range(0, len(x), chunk) if s.push(x[i: i + chunk])[0])
        assert first + chunk >= 5000 + 1600 and first <= 5000 + 1600 + 640 + chunk
    for rel in noise_files()[:4]:
        s = ChirpSensor()
        y = load_noise(rel) * np.float32(0.1)
        assert not any(s.push(y[i: i + 320])[0] for i in range(0, len(y), 320)), rel


def test_no_retry_starts_after_the_retry_span(bundle):
    """Retries must fall inside the receivers' de-duplication window
    (framing.RETRY_S, counted from the latest copy): a send whose next try
    would start later than retry_span_s after its first gives up instead."""
    t = LinkTiming(retry_span_s=4.0)
    rs = [bl.make_robot(1, bundle, [(3, vocab.encode("hello"))], True, 0, t)]
    air = bl.Air(30.0, 0.0, 0)
    bl.simulate(rs, air, 25.0, progress=False)
    out = rs[0].sent[0]
    starts = [o.start / bl.SR for o in air.on_air if o.kind == "data"]
    assert out.state == "failed" and 1 <= out.tries < 4
    assert max(starts) - min(starts) <= 4.0 + 1e-6
    assert LinkTiming().retry_span_s < framing.RETRY_S


def test_nav_keeps_the_air_for_a_third_robots_ack(bundle):
    """Robot 2 hears robot 1's frame to robot 3 (absent here, so no ACK comes)
    and holds its own data frame for nav_s after that frame: the time robot 3
    would need to decode it and answer. Without the NAV it goes earlier."""
    def run(timing: LinkTiming) -> tuple[float, float]:
        rs = [bl.make_robot(1, bundle, [(3, vocab.encode("<GOTO> bay 3"))], True, 0, timing),
              bl.make_robot(2, bundle, [(1, vocab.encode("hi"))], True, 0, timing)]
        rs[1].next_at = 1e9

        class SubmitWhileRobot1Talks(list):
            def append(self, o):
                if o.robot == 1 and o.kind == "data" and rs[1].next_at == 1e9:
                    rs[1].next_at = o.start / bl.SR + 0.5
                super().append(o)
        air = bl.Air(20.0, 0.0, 0)
        air.on_air = SubmitWhileRobot1Talks()
        bl.simulate(rs, air, 18.0, progress=False)
        first = next(o for o in air.on_air if o.robot == 1)
        mine = next(o for o in air.on_air if o.robot == 2 and o.kind == "data")
        assert rs[1].core.rx.stats["not_for_us"] >= 1
        return first.audible[1] / bl.SR, mine.start / bl.SR

    nav = LinkTiming().nav_s
    end1, with_nav = run(LinkTiming())
    assert with_nav >= end1 + nav
    end0, without = run(LinkTiming(nav_s=0.0))    # the same backoff draw, no reservation
    assert end0 == end1 and with_nav - without >= nav - 0.2


def test_robust_send_is_acknowledged_after_its_last_copy(bundle):
    """A robust frame is spoken three times: the receiver decodes the first
    copy, hears the other two as duplicates, and its owed ACK stays due
    until the air frees (each copy refreshes it), so one try is enough."""
    from edge_runtime import profiles

    rs = robots(bundle, [(2, vocab.encode("<GOTO> bay 3"))])
    rs[0].core.tx.profile = profiles.get("robust")
    air = bl.Air(40.0, 0.0, 0)
    bl.simulate(rs, air, 35.0, progress=False)
    out = rs[0].sent[0]
    assert out.state == "acknowledged" and out.tries == 1
    assert [m.text for _, m in rs[1].got] == ["<GOTO> bay 3"]
    assert rs[1].core.rx.stats["duplicates"] == 2 and rs[1].core.stats["acks_stale"] == 0
    ack = next(o for o in air.on_air if o.kind == "ack")
    data = next(o for o in air.on_air if o.kind == "data")
    assert ack.start >= data.audible[1]     # after the last copy


def test_robots_one_to_four_never_start_in_the_same_slot(bundle):
    """Four robots, all with something to send at once, again and again on a
    quiet air: each speaks only in its slot (id % 4) of a round laid from the
    latest chirp, so no two data frames ever overlap and all are acknowledged."""
    t = LinkTiming()
    ids = (1, 2, 3, 4)
    # Four messages each: most starts find the air idle long enough for
    # immediate access, so the contended ones are few (5 of 16 with the
    # stage-5 and the stage-6 receiver; with three messages each, stage 6
    # left only 3 of 12).
    rs = [bl.make_robot(i, bundle, [(ids[(k + 1) % 4], vocab.encode(w)) for w in ("<STOP>", "hi", "<GO>", "ok")],
                        True, 0, t) for k, i in enumerate(ids)]
    air = bl.Air(120.0, 0.0, 0)
    bl.simulate(rs, air, 115.0, progress=False)
    assert all(o.state == "acknowledged" for r in rs for o in r.sent) and sum(len(r.sent) for r in rs) == 16
    hit, n, pairs = bl.collisions(air)
    assert hit == 0, pairs
    # every data frame started at its robot's slot of a round laid from the
    # latest chirp before it (one-segment messages: one chirp each), unless
    # the air had been idle for difs_s and a whole round (immediate access)
    played = [o for o in air.on_air if not o.aborted]
    chirps = sorted((o.start + bl.LEAD) / bl.SR for o in played)
    in_slot = 0
    for o in played:
        if o.kind != "data":
            continue
        s = o.start / bl.SR
        ref = max((c for c in chirps if c < s), default=None)
        if ref is None:
            continue
        phase = (s - ref) % (t.classes * t.slot_s) - (o.robot % t.classes) * t.slot_s
        quiet_since = max((p.start + len(p.audio)) / bl.SR for p in played if p.start < o.start)
        if s - quiet_since >= t.difs_s + t.classes * t.slot_s:
            continue
        assert -0.005 <= phase < t.slot_start_s + 0.005, (o.robot, s, ref)   # chirps as detected
        in_slot += 1
    assert in_slot >= 4          # the contended starts


class _FakeCore:
    def __init__(self, tr):
        self.now, self._tr, self.aborted, self.is_busy = 0.0, tr, [], False

    def next_transmission(self):
        tr, self._tr = self._tr, None
        return tr

    def busy(self):
        return self.is_busy

    def abort(self, tr):
        self.aborted.append(tr)


class _FakeSpeaker(list):
    def put(self, tr):
        self.append(tr)


def _lead_tr():
    from edge_runtime.config import FRAME
    from edge_runtime.link import Transmission

    lead = int(round(FRAME.lead_s * bl.SR))
    return Transmission(np.concatenate([np.zeros(lead, np.float32), np.ones(800, np.float32)]),
                        "data", 0.0), lead


def test_playout_listens_through_the_lead_then_plays_the_rest():
    from edge_runtime.link import Playout

    tr, lead = _lead_tr()
    core, spk = _FakeCore(tr), _FakeSpeaker()
    p = Playout(core, spk, chunk_s=0.02)
    for k in range(10):
        core.now = k * 0.02
        p.step()
    assert len(spk) == 1 and not core.aborted
    played = spk[0].audio
    # released one step before the lead ends; the silence listened through is cut
    assert 800 < len(played) <= 800 + 0.02 * bl.SR + 1 and played[-800:].min() == 1.0


def test_playout_yields_when_someone_starts_in_the_lead():
    from edge_runtime.link import Playout

    tr, _ = _lead_tr()
    core, spk = _FakeCore(tr), _FakeSpeaker()
    p = Playout(core, spk, chunk_s=0.02)
    p.step()
    core.now, core.is_busy = 0.04, True
    p.step()
    assert core.aborted == [tr] and not spk


def test_playout_with_steps_as_long_as_the_lead_holds_nothing():
    from edge_runtime.config import FRAME
    from edge_runtime.link import Playout

    tr, _ = _lead_tr()
    core, spk = _FakeCore(tr), _FakeSpeaker()
    Playout(core, spk, chunk_s=FRAME.lead_s).step()
    assert len(spk) == 1 and len(spk[0].audio) == len(tr.audio)


def test_a_combined_read_of_a_superseded_message_is_dropped():
    """Old failed copies of robot 2's seq 14, read through a later detection
    of some other frame, decode as seq 14; but robot 2 has since been heard
    with seq 0, and a sender repeats a message only until it moves on, so the
    read is stale (it was delivered out of order once on the benchmark air)."""
    from types import SimpleNamespace

    from edge_runtime.receiver import Receiver

    rx = Receiver.__new__(Receiver)          # only the bookkeeping _superseded reads
    rx._heard_data = {2: (int(610.3 * bl.SR), 0)}
    p = SimpleNamespace(chirp_start=int(623.3 * bl.SR))
    old = int(595.0 * bl.SR)
    assert rx._superseded(SimpleNamespace(sender=2, seq=14), old, p)
    # the same message (a retry read with its earlier copies), another
    # sender, or copies newer than what was heard: not stale
    assert not rx._superseded(SimpleNamespace(sender=2, seq=0), old, p)
    assert not rx._superseded(SimpleNamespace(sender=3, seq=14), old, p)
    assert not rx._superseded(SimpleNamespace(sender=2, seq=14), int(615.0 * bl.SR), p)


def test_ack_that_began_in_the_wait_is_awaited(bundle):
    """Robot 2 reads the frame late (as a receiver does in a detection's final
    window) and its ACK starts just before robot 1's wait runs out: robot 1,
    on its last try, waits for that frame to be decoded instead of giving up
    over it."""
    rs = robots(bundle, [(2, vocab.encode("<GOTO> bay 3"))])
    rs[0].core.retries = 0                    # one try: giving up is the only alternative
    rx2, late = rs[1].core.rx, []
    feed = rx2.feed

    def delayed(chunk):                       # deliver data messages 2.3 s late
        late.extend((rx2.time_s + 2.3, m) for m in feed(chunk))
        due = [m for t, m in late if t <= rx2.time_s]
        late[:] = [(t, m) for t, m in late if t > rx2.time_s]
        return due
    rx2.feed = delayed
    air = bl.Air(30.0, 0.0, 0)
    bl.simulate(rs, air, 25.0, progress=False)
    out = rs[0].sent[0]
    ack = next(o for o in air.on_air if o.kind == "ack")
    # the ACK began inside the wait and ended after it ...
    assert ack.start / bl.SR < out.ack_deadline_s < (ack.start + len(ack.audio)) / bl.SR
    # ... and was waited for
    assert out.state == "acknowledged" and out.tries == 1


@pytest.fixture(scope="module")
def multirate():
    return bl.load_bundle("models/multirate")


def test_a_fast_sender_yields_only_in_its_own_lead(multirate):
    """The fast profile speaks 50 ms of lead, not the frame's 100 ms: its
    transmissions may be aborted only while nothing of theirs sounds, and its
    own chirp, heard from 50 ms on, is its own voice. (The link took the
    frame's lead for every profile, sensed its own chirp as another talker's
    and aborted every try: 44 aborts and nothing sent on this air.)"""
    from edge_runtime import profiles

    rs = robots(multirate, [(2, vocab.encode(x)) for x in ("<STOP>", "<GO>", "<STOP>")])
    for r in rs:
        r.core.tx.profile = profiles.get("fast")
    out = rs[0].core.submit(vocab.encode("<GO>"), to=2)
    lead = int(round(out.lead_s * bl.SR))
    assert out.lead_s == profiles.get("fast").lead_s
    assert not out.audio[:lead].any() and out.audio[lead: lead + 160].any()
    rs[0].core.queue.clear()
    air = bl.Air(40.0, 0.0, 0)
    bl.simulate(rs, air, 35.0, progress=False)
    assert rs[0].core.stats["aborted"] == 0
    assert [o.state for o in rs[0].sent] == ["acknowledged"] * 3
    assert [m.text for _, m in rs[1].got] == ["<STOP>", "<GO>", "<STOP>"]
    assert all(o.tr.abortable_s == out.lead_s for o in air.on_air if o.kind == "data")
