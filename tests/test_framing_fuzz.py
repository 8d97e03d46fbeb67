"""Property tests for framing: parse_segment never crashes or accepts a bad
CRC; the reassembler never yields a wrong message."""
from __future__ import annotations

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from edge_runtime.framing import (
    Reassembler,
    Segment,
    _segment_tokens,
    crc16,
    encode_message,
    parse_segment,
)

FAST = settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.too_slow])

payload_id = st.integers(4, 127)
message = st.lists(payload_id, min_size=1, max_size=130)


def contains(seq: list[int], sub: list[int]) -> bool:
    n = len(sub)
    return any(seq[i : i + n] == sub for i in range(len(seq) - n + 1))


def check_valid(tokens: list[int], seg: Segment) -> None:
    """A returned segment must be CRC-valid and literally present in tokens."""
    assert 0 <= seg.msg_id < 64 and 0 <= seg.index < seg.count <= 64
    assert 1 <= len(seg.payload) <= 40 and all(4 <= t <= 127 for t in seg.payload)
    header = bytes([seg.msg_id, seg.index, seg.count - 1])
    crc = crc16(header + bytes(seg.payload))
    framed = _segment_tokens(seg.msg_id, seg.index, seg.count, seg.payload)
    assert contains(list(tokens), framed)
    assert (framed[-4] - 6) * 4096 + (framed[-3] - 6) * 64 + (framed[-2] - 6) == crc


@FAST
@given(st.lists(st.integers(-(2**70), 2**70), max_size=80))
def test_arbitrary_ints_never_crash(tokens):
    seg = parse_segment(tokens)
    if seg is not None:
        check_valid(tokens, seg)


@FAST
@given(st.lists(st.one_of(st.sampled_from([2, 3, 2, 3, 0, 1]), st.integers(0, 130)), max_size=60))
def test_token_like_sequences(tokens):
    seg = parse_segment(tokens)
    if seg is not None:
        check_valid(tokens, seg)


@FAST
@given(message, st.integers(0, 63), st.data())
def test_mutated_segments(ids, msg_id, data):
    segs = encode_message(ids, msg_id)
    s = list(data.draw(st.sampled_from(segs)))
    original = parse_segment(s)
    assert original is not None
    n_edits = data.draw(st.integers(1, 4))
    for _ in range(n_edits):
        op = data.draw(st.sampled_from(["sub", "ins", "del"]))
        pos = data.draw(st.integers(0, max(0, len(s) - 1)))
        if op == "sub" and s:
            s[pos] = data.draw(st.integers(0, 127))
        elif op == "ins":
            s.insert(pos, data.draw(st.integers(0, 127)))
        elif s:
            del s[pos]
    seg = parse_segment(s)
    if seg is not None:
        check_valid(s, seg)


@FAST
@given(message, st.integers(0, 63), st.integers(0, 50), st.integers(0, 127), st.data())
def test_single_substitution_always_rejected(ids, msg_id, pos, value, data):
    s = list(data.draw(st.sampled_from(encode_message(ids, msg_id))))
    pos %= len(s)
    if s[pos] == value:
        return
    original = parse_segment(s)
    s[pos] = value
    seg = parse_segment(s)
    if value in (2, 3):
        # a stray SOS/EOS shortens the span: rejected unless the shorter span
        # happens to be a CRC-valid segment of its own (p ~ 2^-16)
        if seg is not None:
            check_valid(s, seg)
            assert seg != original
    else:
        # CRC-16 catches every single-byte change; digit changes alter the CRC
        assert seg is None


@FAST
@given(st.lists(message, min_size=1, max_size=3, unique_by=tuple), st.data())
def test_reassembler_never_wrong(messages, data):
    # distinct msg ids per message (the framing contract)
    originals = {}
    pool = []
    for k, ids in enumerate(messages):
        mid = (k * 21 + 5) % 64
        originals[mid] = ids
        for s in encode_message(ids, mid):
            pool.append(s)
    # truncate, duplicate and reorder
    picked = data.draw(st.lists(st.sampled_from(pool), max_size=3 * len(pool)))
    r = Reassembler()
    delivered = []
    for i, s in enumerate(picked):
        out = r.add(parse_segment(s), 0.01 * i)
        if out is not None:
            delivered.append(out)
    # every delivery is one of the sent messages, each at most once
    # (all within the dedupe window)
    for out in delivered:
        assert out in messages
    assert len(delivered) == len({tuple(m) for m in delivered})
    # a message whose segments were all seen is delivered
    for mid, ids in originals.items():
        segs = encode_message(ids, mid)
        if all(s in picked for s in segs):
            assert ids in delivered
        else:
            assert ids not in delivered
