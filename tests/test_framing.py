"""Segment framing: layout, CRC, parsing, reassembly."""
from __future__ import annotations

import random

import pytest

from edge_runtime import vocab
from edge_runtime.config import FRAME
from edge_runtime.framing import (
    OVERHEAD,
    Reassembler,
    Segment,
    crc16,
    encode_message,
    new_msg_id,
    parse_segment,
)

TEXT = ("robot two, please move 3.5 m forward, then stop and report: battery ok? "
        "the quick brown fox jumps over the lazy dog! (0123456789) ")


def text_of(n_chars: int) -> str:
    return (TEXT * (n_chars // len(TEXT) + 1))[:n_chars]


def deliver_all(segs: list[list[int]], r: Reassembler | None = None, t: float = 0.0):
    r = r if r is not None else Reassembler()
    out = [m for s in segs if (m := r.add(parse_segment(s), t)) is not None]
    return out


def test_crc_check_value():
    assert crc16(b"123456789") == 0x29B1
    assert crc16(b"") == 0xFFFF


@pytest.mark.parametrize("n_chars", [1, 40, 41, 1500])
def test_round_trip(n_chars):
    ids = vocab.encode(text_of(n_chars))
    assert ids
    segs = encode_message(ids, msg_id=17)
    n = FRAME.max_payload_tokens
    assert len(segs) == -(-len(ids) // n)
    for k, s in enumerate(segs):
        assert s[0] == vocab.SOS and s[-1] == vocab.EOS
        assert len(s) == OVERHEAD + min(n, len(ids) - k * n)
        assert all(0 <= t < vocab.VOCAB_SIZE for t in s)
        seg = parse_segment(s)
        assert seg == Segment(17, k, len(segs), tuple(ids[k * n : (k + 1) * n]))
    out = deliver_all(segs)
    assert out == [ids]
    assert vocab.decode(out[0]) == vocab.decode(ids)


def test_segment_counts():
    assert len(encode_message(vocab.encode("a" * 40), 0)) == 1
    assert len(encode_message(vocab.encode("a" * 41), 0)) == 2
    assert len(encode_message(vocab.encode(text_of(1500)), 0)) <= 38
    assert len(encode_message([6] * (64 * 40), 63)) == 64


def test_encode_errors():
    with pytest.raises(ValueError):
        encode_message([], 0)
    with pytest.raises(ValueError):
        encode_message([6] * (64 * 40 + 1), 0)
    for bad in ([0], [1], [2], [3], [128], [-1]):
        with pytest.raises(ValueError):
            encode_message([6] + bad, 0)
    for mid in (-1, 64):
        with pytest.raises(ValueError):
            encode_message([6], mid)


def test_every_single_substitution_rejected():
    # a full segment, a short last segment and a 1-token message
    segs = encode_message(vocab.encode(text_of(45)), 5) + encode_message([127], 63)
    for s in segs:
        for pos in range(len(s)):
            for v in range(vocab.VOCAB_SIZE):
                if v == s[pos]:
                    continue
                bad = list(s)
                bad[pos] = v
                assert parse_segment(bad) is None, (pos, v)


def test_junk_tolerated():
    s = encode_message(vocab.encode("hello"), 9)[0]
    want = parse_segment(s)
    assert want is not None
    assert parse_segment([7, 30, 4] + s + [12, 3, 2]) == want
    assert parse_segment([2, 7, 2, 30] + s) == want          # stray SOS in front
    assert parse_segment([2, 7, 3] + s + [3]) == want          # stray SOS...EOS in front
    assert parse_segment(s[:-1]) is None                       # no EOS
    assert parse_segment(s[1:]) is None                        # no SOS
    assert parse_segment(s[:5] + [0] + s[5:]) is None          # blank inside
    assert parse_segment([]) is None


def test_crc_top_bits_checked():
    s = encode_message(vocab.encode("hi"), 1)[0]
    bad = list(s)
    bad[-4] += 16  # CRC_a digit value >= 16 (same low bits mod 16)
    assert parse_segment(bad) is None


def test_out_of_order_reassembly():
    ids = vocab.encode(text_of(300))
    segs = encode_message(ids, 3)
    rnd = random.Random(1)
    order = segs[:]
    rnd.shuffle(order)
    r = Reassembler()
    outs = [r.add(parse_segment(s), 1.0) for s in order]
    assert outs[:-1] == [None] * (len(segs) - 1)
    assert outs[-1] == ids
    assert len(r) == 0


def test_duplicates_suppressed():
    ids = vocab.encode(text_of(120))
    segs = encode_message(ids, 8)
    r = Reassembler(dedupe_s=10.0)
    assert deliver_all(segs + segs[::-1] + segs, r, t=0.0) == [ids]
    assert len(r) == 0                      # late duplicates left no partials behind
    assert deliver_all(segs, r, t=5.0) == []
    assert deliver_all(segs, r, t=10.5) == [ids]   # dedupe window over
    one = encode_message(vocab.encode("<STOP>"), 2)[0]
    r = Reassembler()
    assert r.add(parse_segment(one), 0.0) == [vocab.TOKEN_TO_ID["<STOP>"]]
    assert r.add(parse_segment(one), 1.0) is None


def test_timeout_drops_stale_partials():
    segs = encode_message(vocab.encode(text_of(80)), 4)
    assert len(segs) == 2
    r = Reassembler(timeout_s=60.0)
    assert r.add(parse_segment(segs[0]), 0.0) is None
    assert r.add(parse_segment(segs[1]), 61.0) is None   # segment 0 expired
    assert r.add(parse_segment(segs[0]), 62.0) is not None


def test_memory_bounded():
    r = Reassembler(max_partial=32, max_history=64)
    for i in range(500):
        segs = encode_message([6 + i % 100] * 41 + [7], i % 64)
        r.add(parse_segment(segs[0]), i * 0.01)
        assert len(r) <= 32
        one = encode_message([6 + i % 100, 8 + i % 50], i % 64)[0]
        r.add(parse_segment(one), i * 0.01)
        assert len(r._history) <= 64


def test_msg_id_reuse_restarts_partial():
    a = encode_message(vocab.encode(text_of(60)), 11)
    b = encode_message(vocab.encode(text_of(70)[::-1]), 11)
    assert len(a) == len(b) == 2 and a[0] != b[0]
    r = Reassembler()
    assert r.add(parse_segment(a[0]), 0.0) is None
    assert r.add(parse_segment(b[0]), 0.1) is None
    out = r.add(parse_segment(b[1]), 0.2)
    assert out == vocab.encode(text_of(70)[::-1])


def test_new_msg_id():
    ids = vocab.encode("status report")
    got = [new_msg_id(ids) for _ in range(200)]
    assert all(0 <= g < 64 for g in got)
    assert all(x != y for x, y in zip(got, got[1:]))
