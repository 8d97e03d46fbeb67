"""Property tests for Frame v2: parsing never crashes, never returns a segment
that was not sent, corrects what it promises; the reassembler never yields a
wrong message."""
from __future__ import annotations

import dataclasses

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from edge_runtime import framing
from edge_runtime.framing import Reassembler, encode_message, frame_message, parse_segment

FAST = settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.too_slow])

payload_id = st.sampled_from(sorted(framing.PAYLOAD_IDS))
message = st.lists(payload_id, min_size=1, max_size=90)


@FAST
@given(st.lists(st.integers(-(2**70), 2**70), max_size=80))
def test_arbitrary_ints_never_crash(tokens):
    parse_segment(tokens)
    framing.decode_word(tokens, 2)


@FAST
@given(st.lists(st.one_of(st.sampled_from([2, 3, 2, 3, 0, 1]), st.integers(0, 130)), max_size=60))
def test_token_like_sequences_never_valid(tokens):
    # a random token string is accepted with p <~ 1e-8: never in 80 examples
    assert parse_segment([2, *tokens, 3]) is None


@FAST
@given(message, st.integers(0, 10_000), st.data())
def test_mutated_segments_corrected_or_refused(ids, seq, data):
    f = frame_message(ids, seq, sender=3)
    k = data.draw(st.integers(0, len(f.segments) - 1))
    s = list(f.segments[k])
    original = parse_segment(s)
    assert original is not None
    n_edits = data.draw(st.integers(1, 4))
    for _ in range(n_edits):
        op = data.draw(st.sampled_from(["sub", "ins", "del"]))
        pos = data.draw(st.integers(1, max(1, len(s) - 2)))
        if op == "sub":
            s[pos] = data.draw(st.sampled_from(framing.SPEAKABLE))
        elif op == "ins":
            s.insert(pos, data.draw(st.sampled_from(framing.SPEAKABLE)))
        elif len(s) > 3:
            del s[pos]
    seg = parse_segment(s)
    # within the FEC's reach the original comes back; a miscorrection into
    # another valid segment is a ~1e-9 event, never seen here
    assert seg is None or seg.payload == original.payload


@FAST
@given(message, st.integers(0, 63), st.data())
def test_substitutions_within_radius_always_corrected(ids, sender, data):
    f = frame_message(ids, 5, sender=sender)
    s = list(data.draw(st.sampled_from(f.segments)))
    word = s[1:-1]
    lv = framing.DEFAULT_LEVEL
    c = framing.correction_symbols(lv, framing.DATA_LENGTH[lv][len(word)])
    pos = data.draw(st.lists(st.integers(0, len(word) - 1), max_size=c // 2, unique=True))
    for p in pos:
        word[p] = data.draw(st.sampled_from([v for v in framing.SPEAKABLE if v != word[p]]))
    seg = parse_segment([2, *word, 3])
    assert seg == dataclasses.replace(parse_segment(s), corrected=len(pos))


@FAST
@given(st.lists(message, min_size=1, max_size=3, unique_by=tuple), st.data())
def test_reassembler_never_wrong(messages, data):
    originals = {}
    pool = []
    for k, ids in enumerate(messages):
        f = frame_message(ids, 4 * k, sender=k)
        originals[k] = (ids, f.segments)
        pool += f.segments
    picked = data.draw(st.lists(st.sampled_from(pool), max_size=3 * len(pool)))
    r = Reassembler()
    delivered = []
    for i, s in enumerate(picked):
        out = r.add(parse_segment(s), 0.01 * i)
        if out is not None:
            delivered.append(out.ids)
    for out in delivered:
        assert out in messages
    assert len(delivered) == len({tuple(m) for m in delivered})
    for ids, segs in originals.values():
        if all(s in picked for s in segs):
            assert ids in delivered
        else:
            assert ids not in delivered
