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


def test_no_such_robot_gives_up_after_retries(bundle):
    rs = robots(bundle, [(3, vocab.encode("hello"))])
    air = bl.Air(60.0, 0.0, 0)
    bl.simulate(rs, air, 55.0, progress=False)
    out = rs[0].sent[0]
    assert out.state == "failed" and out.tries == 4
    assert out.latency_s is not None and out.latency_s < 30.0
    rep = out.report()
    assert not rep.acknowledged and rep.seq == out.seq % framing.SEQ_MOD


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
        return (first.start + len(first.audio) - bl.TAIL) / bl.SR, mine.start / bl.SR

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
    assert ack.start >= data.start + len(data.audio) - bl.TAIL     # after the last copy
