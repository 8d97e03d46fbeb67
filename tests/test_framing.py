"""Frame v2: layout, FEC limits, identity, whole-message integrity, the
false-accept arithmetic, reassembly."""
from __future__ import annotations

import random

import numpy as np
import pytest

from edge_runtime import framing, rs, vocab
from edge_runtime.auth import Key
from edge_runtime.vocab import BLANK, VOCAB_SIZE
from edge_runtime.framing import (
    BROADCAST,
    DATA_LENGTH,
    FrameError,
    Reassembler,
    correction_symbols,
    crc16,
    decode_word,
    encode_message,
    frame_message,
    parse_segment,
)

TEXT = ("robot two, please move 3.5 m forward, then stop and report: battery ok? "
        "the quick brown fox jumps over the lazy dog! (0123456789) ")
PAYLOAD = sorted(framing.PAYLOAD_IDS)


def text_of(n_chars: int) -> str:
    return (TEXT * (n_chars // len(TEXT) + 1))[:n_chars]


def deliver_all(segs, r=None, t=0.0):
    r = r if r is not None else Reassembler()
    return [m.ids for s in segs if (m := r.add(parse_segment(s), t)) is not None]


def test_crc_check_value():
    assert crc16(b"123456789") == 0x29B1
    assert crc16(b"") == 0xFFFF


@pytest.mark.parametrize("level", framing.LEVELS)
@pytest.mark.parametrize("n_chars", [1, 10, 40, 41, 300])
def test_round_trip(level, n_chars):
    ids = vocab.encode(text_of(n_chars))
    f = frame_message(ids, 100, sender=5, dest=9, level=level)
    assert f.seq >= 100
    for s in f.segments:
        assert s[0] == vocab.SOS and s[-1] == vocab.EOS
        assert len(s) <= framing.MAX_SEGMENT_TOKENS
        assert all(t in framing.SPEAKABLE for t in s[1:-1])     # salting worked
        seg = parse_segment(s)
        assert seg is not None and seg.level == level and seg.corrected == 0
        assert (seg.sender, seg.dest, seg.seq) == (5, 9, f.seq % framing.SEQ_MOD)
    assert deliver_all(f.segments) == [ids]


def test_compact_single_segment():
    """A 10-symbol message: SOS, 3 header digits, payload, parity, EOS."""
    ids = vocab.encode("<STOP> go 42 xy")
    assert len(ids) == 10
    (s,) = encode_message(ids, 0)
    d = 3 + 10
    assert len(s) == 2 + d + framing.parity_symbols(framing.DEFAULT_LEVEL, d)


def test_encode_errors():
    with pytest.raises(FrameError):
        encode_message([], 0)
    for bad in ([0], [1], [2], [3], [5], [128], [-1]):
        with pytest.raises(FrameError):
            encode_message([6] + bad, 0)
    with pytest.raises(FrameError):
        encode_message([6], 0, sender=64)
    with pytest.raises(FrameError):
        encode_message([6], 0, dest=64)
    with pytest.raises(FrameError):
        encode_message([6], 0, level=4)
    limit = 63 * framing.max_payload(2, segmented=True, last=False) + \
        framing.max_payload(2, segmented=True, last=True)
    assert len(encode_message([6] * limit, 0)) == 64
    with pytest.raises(FrameError, match="too long"):
        encode_message([6] * (limit + 1), 0)


@pytest.mark.parametrize("level", framing.LEVELS)
def test_fec_corrects_up_to_design_and_refuses_beyond(level):
    """Every pattern of t errors and e erasures with 2t + e <= c is corrected;
    errors beyond the radius are never turned into a *different* payload
    here (random patterns, fixed seed)."""
    rnd = random.Random(level)
    ids = [rnd.choice(PAYLOAD) for _ in range(framing.max_payload(level))]
    (s,) = encode_message(ids, 3, level=level)
    word = s[1:-1]
    d = DATA_LENGTH[level][len(word)]
    c = correction_symbols(level, d)
    want = parse_segment(s)
    for t in range(c // 2 + 1):
        for e in sorted({0, c - 2 * t, max(0, c - 2 * t - 1)}):
            for _ in range(5):
                pos = rnd.sample(range(len(word)), t + e)
                bad = list(word)
                for p in pos[:t]:
                    bad[p] = rnd.choice([v for v in framing.SPEAKABLE if v != word[p]])
                for p in pos[t:]:
                    bad[p] = rnd.choice(framing.SPEAKABLE)
                seg = decode_word(bad, level, erasures=pos[t:])
                assert seg is not None and seg.payload == want.payload, (t, e)
                assert seg.corrected == sum(bad[p] != word[p] for p in pos[:t]) + e
    # one error past the radius (no erasures): refused or, rarely, a
    # miscorrection that the remaining checks catch; never the payload with
    # corrected > c
    refused = 0
    for _ in range(200):
        bad = list(word)
        for p in rnd.sample(range(len(word)), c // 2 + 1):
            bad[p] = rnd.choice([v for v in framing.SPEAKABLE if v != word[p]])
        seg = decode_word(bad, level)
        refused += seg is None
        assert seg is None or seg.corrected <= c
    assert refused >= 199
    assert decode_word(word, level, erasures=list(range(c + 1))) is None   # more erasures than c


def test_false_accept_formula_matches_monte_carlo(monkeypatch):
    """The budget's per-candidate term, measured: with one check symbol
    instead of four, erasing c symbols of a random word leaves 1 check, so
    the RS decoder accepts with p = ball_fraction = 1/128; the frame's
    structural checks may only lower that."""
    monkeypatch.setattr(framing, "CHECK_SYMBOLS", 1)
    monkeypatch.setattr(framing, "DATA_LENGTH", {lv: framing._data_lengths(lv) for lv in framing.LEVELS})
    lv = 1
    n, d = next((n, d) for n, d in framing.DATA_LENGTH[lv].items() if d == 12)
    r, c = framing.parity_symbols(lv, d), framing.correction_symbols(lv, d)
    theory = framing.ball_fraction(n, r, c, c)
    assert theory == pytest.approx(1 / 128)
    rng = np.random.default_rng(0)
    trials, rs_hits, frame_hits = 20_000, 0, 0
    for _ in range(trials):
        w = rng.choice(framing.SPEAKABLE, n).tolist()
        era = rng.choice(n, c, replace=False).tolist()
        rs_hits += rs.decode(w, r, erasures=era, max_radius=c, fcr=framing.FIRST_ROOT[lv]) is not None
        frame_hits += framing.decode_word(w, lv, era) is not None
    assert 0.7 * theory <= rs_hits / trials <= 1.3 * theory, (rs_hits / trials, theory)
    assert frame_hits <= rs_hits
    # the shipped budget: the union over the receiver's schedule
    monkeypatch.undo()
    assert framing.worst_candidate_bound() == pytest.approx(128.0 ** -framing.CHECK_SYMBOLS)
    assert framing.false_accept_bound() <= 1e-6


def test_random_words_not_accepted_at_real_settings():
    rng = np.random.default_rng(1)
    for lv in framing.LEVELS:
        for n in list(DATA_LENGTH[lv])[::5]:
            for _ in range(200):
                w = rng.choice(framing.SPEAKABLE, n).tolist()
                assert decode_word(w, lv) is None
                c = correction_symbols(lv, DATA_LENGTH[lv][n])
                assert decode_word(w, lv, erasures=list(range(c))) is None


def test_same_text_twice_is_two_messages():
    """STOP, GO, STOP: three sequence numbers, three deliveries."""
    r = Reassembler(dedupe_s=10.0)
    got, q = [], 0
    for text in ("<STOP>", "<GO>", "<STOP>"):
        f = frame_message(vocab.encode(text), q, sender=1)
        q = f.seq + 1
        got += [vocab.decode(m.ids) for s in f.segments if (m := r.add(parse_segment(s), 0.5))]
    assert got == ["<STOP>", "<GO>", "<STOP>"]


def test_same_transmission_twice_is_one_message():
    ids = vocab.encode(text_of(120))
    segs = encode_message(ids, 8)
    r = Reassembler(dedupe_s=10.0)
    assert deliver_all(segs + segs[::-1] + segs, r, t=0.0) == [ids]
    assert len(r) == 0
    assert deliver_all(segs, r, t=5.0) == []
    # past dedupe_s, a copy of the sender's latest message is still a retransmission ...
    assert deliver_all(segs, r, t=30.0) == []
    assert deliver_all(segs, r, t=35.0 + framing.RETRY_S) == [ids]   # ... until retry_s after the last copy


def test_retransmission_of_latest_vs_wrapped_seq():
    """A stop-and-wait sender repeats only its newest message; an old key
    heard again after something newer is a new message (the 4-bit seq wrapped)."""
    stop, go = vocab.encode("<STOP>"), vocab.encode("<GO>")
    a, b = encode_message(stop, 3, sender=4), encode_message(go, 4, sender=4)
    r = Reassembler(dedupe_s=10.0, retry_s=60.0)
    assert deliver_all(a, r, t=0.0) == [stop]
    assert deliver_all(a, r, t=25.0) == []                    # retry, 25 s later
    dup = r.add(parse_segment(a[0]), 26.0, report_duplicates=True)
    assert dup is not None and dup.duplicate and dup.ids == stop and dup.seq == 3
    assert deliver_all(b, r, t=27.0) == [go]
    assert deliver_all(a, r, t=40.0) == [stop]                # not the latest any more: new
    assert deliver_all(a, r, t=45.0) == []                    # and that one is deduped again


def test_segments_of_two_messages_never_splice():
    """A's second segment then B's two segments, same sender and seq: the
    whole-message CRC refuses every mix; B alone is delivered."""
    a = encode_message(vocab.encode(text_of(45)), 11, sender=2)
    b = encode_message(vocab.encode(text_of(46)[::-1]), 11, sender=2)
    assert len(a) == len(b) == 2
    r = Reassembler()
    assert r.add(parse_segment(a[1]), 0.0) is None
    assert r.add(parse_segment(b[0]), 0.1) is None          # A1 + B0 fails the message CRC
    r2 = Reassembler()
    out = [r2.add(parse_segment(s), 0.1) for s in (a[1], b[0], b[1])]
    assert all(m is None or m.ids == vocab.encode(text_of(46)[::-1]) for m in out)
    # exhaustive: every cross-combination is refused
    for x in (a, b):
        for y in (a, b):
            if x is y:
                continue
            r3 = Reassembler()
            assert r3.add(parse_segment(x[0]), 0) is None
            assert r3.add(parse_segment(y[1]), 0) is None


def test_out_of_order_reassembly():
    ids = vocab.encode(text_of(300))
    segs = encode_message(ids, 3)
    order = segs[:]
    random.Random(1).shuffle(order)
    r = Reassembler()
    outs = [r.add(parse_segment(s), 1.0) for s in order]
    assert outs[:-1] == [None] * (len(segs) - 1)
    assert outs[-1].ids == ids and len(r) == 0


def test_authenticated_frame():
    key, other = Key(b"k" * 16), Key(b"x" * 16)
    ids = vocab.encode("<GOTO> bay 3")
    f = frame_message(ids, 40_000, sender=1, dest=2, tag_fn=key.tag)
    seg = parse_segment(f.segments[-1])
    assert seg.authenticated and seg.seq == f.seq % 65536
    assert key.verify(1, 2, seg.seq, list(seg.payload), seg.tag)
    assert not other.verify(1, 2, seg.seq, list(seg.payload), seg.tag)
    assert not key.verify(1, 3, seg.seq, list(seg.payload), seg.tag)     # dest is covered
    long = frame_message(vocab.encode(text_of(90)), 7, tag_fn=key.tag)
    m = [Reassembler().add(parse_segment(s), 0) for s in long.segments][-1]
    assert m is None     # a fresh reassembler per segment: nothing completes
    r = Reassembler()
    m = [r.add(parse_segment(s), 0) for s in long.segments][-1]
    assert m.authenticated and key.verify(0, BROADCAST, m.seq, m.ids, m.tag)


def test_junk_tolerated():
    s = encode_message(vocab.encode("hello"), 9)[0]
    want = parse_segment(s)
    assert want is not None
    assert parse_segment([7, 30, 4] + s + [12, 3, 2]) == want
    assert parse_segment(s[:-1]) is None                       # no EOS
    assert parse_segment([]) is None


def test_timeout_and_memory_bounded():
    segs = encode_message(vocab.encode(text_of(80)), 4)
    assert len(segs) >= 2
    r = Reassembler(timeout_s=60.0)
    assert r.add(parse_segment(segs[0]), 0.0) is None
    assert r.add(parse_segment(segs[1]), 61.0) is None      # segment 0 expired
    r = Reassembler(max_partial=32, max_history=64)
    for i in range(300):
        r.add(parse_segment(encode_message([6 + i % 100] * 41, i, sender=i % 64)[0]), i * 0.01)
        r.add(parse_segment(encode_message([6 + i % 100, 8], i, sender=(i + 7) % 64)[0]), i * 0.01)
        assert len(r) <= 32 and len(r._history) <= 64


def test_unsaltable_single_segment_falls_back_to_the_segmented_layout(monkeypatch):
    """With one sequence value to try, most strong-level frames cannot be
    salted by the seq: they go out segmented (count 1) with a SALT digit."""
    monkeypatch.setattr(framing, "SEQ_MOD", 1)
    rnd = random.Random(3)
    fallbacks = 0
    for _ in range(30):
        ids = [rnd.choice(PAYLOAD) for _ in range(12)]
        f = frame_message(ids, 9, level=3)
        fallbacks += parse_segment(f.segments[-1]).msg_crc is not None   # segmented layout
        r = Reassembler()
        assert [r.add(parse_segment(s), 0) for s in f.segments][-1].ids == ids
    assert fallbacks >= 10


def test_a_different_payload_under_a_recent_key_is_a_new_message():
    """The on-air seq is 4 bits: 16 messages later the key comes back. A
    different payload under it is delivered; the same one is a duplicate."""
    r = Reassembler(dedupe_s=10.0)
    a = encode_message(vocab.encode("<LEFT>"), 3, sender=1)[0]
    b = encode_message(vocab.encode("<RIGHT>"), 3 + 16, sender=1)[0]
    assert parse_segment(a).seq == parse_segment(b).seq
    assert r.add(parse_segment(a), 0.0).ids == vocab.encode("<LEFT>")
    assert r.add(parse_segment(b), 1.0).ids == vocab.encode("<RIGHT>")
    assert r.add(parse_segment(b), 2.0) is None


def _span_logposteriors(word: list[int], lost: set[int], extra: dict[int, int], seed: int = 0):
    """Frame log-posteriors of a span that reads ``word`` two frames a token,
    except the positions in ``lost`` (blank wins, the token is the runner-up
    at its first frame, as with the ASR) and with ``extra[i]`` read right
    after position i (one frame, an insertion). Returns (lp, greedy body,
    peak frame of each body token)."""
    rng = np.random.default_rng(seed)
    rows, body, peak = [], [], []
    for i, tok in enumerate(word):
        for t in ([tok, BLANK] if i not in lost else [-tok, BLANK]) + ([extra[i]] if i in extra else []):
            row = np.full(VOCAB_SIZE, -12.0)
            if t < 0:                          # lost: blank over the token
                row[BLANK], row[-t] = 0.0, -1.0
                rows.append(row)
                continue
            row[t] = 0.0
            if t != BLANK:
                row[rng.choice(framing.SPEAKABLE)] = -rng.uniform(2.0, 8.0)   # a runner-up
                body.append(t)
                peak.append(len(rows))
            rows.append(row)
    lp = np.asarray(rows, np.float32)
    lp = lp - np.log(np.exp(lp).sum(1, keepdims=True))
    return lp, body, np.asarray(peak)


@pytest.mark.parametrize("lost, extra", [({4, 5}, {}), ({-2, -1}, {}), ({9, 20}, {}), ({8, 9, 10}, {}),
                                         (set(), {6: 90, 17: 91})])
def test_two_lost_or_extra_tokens_are_recovered_and_three_are_not(monkeypatch, lost, extra):
    """A tripled token read once, the last two symbols swallowed, or two
    spurious tokens: the m +- 2 words of the receiver's final schedule
    recover the segment, which the m +- 1 schedule alone cannot; three lost
    tokens stay lost."""
    from edge_runtime.receiver import Receiver

    ids = vocab.encode("<ACK><ACK><ACK> dock 7b, bay 12 ok")
    segs = framing.frame_message(ids, 3, sender=5).segments
    assert len(segs) == 1
    word = segs[0][1:-1]                  # header 0..2, the tripled <ACK> 3..5
    lost = {i % len(word) for i in lost}
    lp, body, peak = _span_logposteriors(word, lost, extra)
    rx = Receiver(bundle=object())
    got = rx._decode_span(lp, body, peak, 0, lp.shape[0], True)
    if len(lost) == 3:
        assert got is None
        return
    assert got is not None and list(got.payload) == ids and got.sender == 5
    monkeypatch.setattr(framing, "WIDE_OFFSETS", ())
    assert rx._decode_span(lp, body, peak, 0, lp.shape[0], True) is None


def test_wide_words_are_counted_in_the_budget(monkeypatch):
    full = framing.false_accept_bound()
    monkeypatch.setattr(framing, "WIDE_OFFSETS", ())
    assert 0.5e-7 < full - framing.false_accept_bound() < 1.5e-7
    assert all(c not in framing.wide_erasure_steps(c) for c in range(1, 30))


@pytest.mark.parametrize("seed", range(20))
def test_length_candidates_have_the_asked_length(seed):
    """Every candidate word of length n = m +- 1, m +- 2 has n symbols, n
    margins and only speakable symbols; a word with fillers keeps the greedy
    body in order around them."""
    from edge_runtime.receiver import _length_candidates

    rng = np.random.default_rng(seed)
    m = int(rng.integers(4, 30))
    body = rng.choice(framing.SPEAKABLE, m).tolist()
    peak = np.sort(rng.choice(np.arange(1, 3 * m), m, replace=False))
    marg = rng.uniform(0, 6, m).astype(np.float32)
    lp = np.log(rng.dirichlet(np.ones(VOCAB_SIZE), 3 * m + 2)).astype(np.float32)
    for k in (-2, -1, 1, 2):
        for word, wm, greedy in _length_candidates(lp, body, marg, peak, 0, lp.shape[0], m + k):
            assert len(word) == len(wm) == m + k and not greedy
            assert all(t in framing.SPEAKABLE for t in word)
            if k > 0 and np.isinf(wm).sum() == k:          # the gap words: fillers erased
                assert [t for t, x in zip(word, wm) if np.isfinite(x)] == body


def _grid_span(word: list[int], lost: set[int], junk: int, period: float = 1.5, seed: int = 0):
    """Frame log-posteriors of ``word`` spoken one token per ``period`` CTC
    frames (60 ms chips at 40 ms frames), the tokens in ``lost`` read as blank
    (runner-up underneath), then ``junk`` spurious tokens where the EOS
    should be (noise read after a missed EOS). Returns (lp, body, peaks)."""
    rng = np.random.default_rng(seed)
    n = len(word) + junk
    T = int(np.ceil(period * n)) + 2
    lp = np.full((T, VOCAB_SIZE), -12.0, np.float32)
    lp[:, BLANK] = 0.0
    toks = list(word) + rng.choice(framing.SPEAKABLE, junk).tolist()
    body, peak = [], []
    for i, tok in enumerate(toks):
        t = int(round(period * i))
        lp[t, rng.choice(framing.SPEAKABLE)] = -rng.uniform(3.0, 8.0)     # a runner-up
        if i in lost:
            lp[t, tok] = -1.0
            continue
        lp[t, BLANK], lp[t, tok] = -12.0, 0.0
        body.append(tok)
        peak.append(t)
    lp = lp - np.log(np.exp(lp).sum(1, keepdims=True))
    return lp, body, np.asarray(peak)


@pytest.mark.parametrize("lost, junk", [({9, 20, 31}, 5), ({3, 12}, 9), ({15, 16, 17, 18}, 0)])
def test_slot_words_recover_what_the_greedy_schedule_cannot(lost, junk):
    """Tokens lost mid-word and noise read after a missed EOS shift every
    later symbol of the greedy body; no greedy, length or prefix candidate
    decodes, and the slot words (one symbol per chip slot) do."""
    from edge_runtime.receiver import Receiver

    ids = vocab.encode("<GOTO> dock 7b, bay 12 ok")
    word = framing.frame_message(ids, 3, sender=5).segments[0][1:-1]
    lp, body, peak = _grid_span(word, lost, junk)
    rx = Receiver(bundle=object())
    assert rx._decode_span(lp, body, peak, 0, lp.shape[0], True) is None
    got = rx._decode_span(lp, body, peak, 0, lp.shape[0], True, {}, (1.5,))
    assert got is not None and list(got.payload) == ids and got.sender == 5
    assert rx.stats["slot_words"] == 1
    # the grid must be the chip's: at another period the same span fails
    assert Receiver(bundle=object())._decode_span(lp, body, peak, 0, lp.shape[0], True, {}, (2.0,)) is None


def test_slot_periods_follow_the_bundle_and_the_stride():
    """One grid per distinct chip of the bundle's profiles, in CTC frames: a
    stride-4 receiver reads 60 ms chips at 1.5 frames, a stride-2 multi-rate
    one 60 and 30 ms chips at 3.0 and 1.5; drift was undone before the ASR."""
    from edge_runtime.receiver import Receiver

    class Stub:
        profiles = ("fast", "normal", "robust")

    assert Receiver(bundle=object())._slot_periods(76, 48000, 0.0) == (1.5,)
    assert Receiver(bundle=object())._slot_periods(76, 48960, 0.02) == (1.5,)
    assert Receiver(bundle=Stub())._slot_periods(151, 48000, 0.0) == (1.5, 3.0)
    assert Receiver(bundle=object())._slot_periods(3, 1600, 0.0) == ()


def test_slot_words_are_counted_in_the_budget():
    """Slot words cost 1-3e-9 per chip and never use the three largest
    erasure counts (the budget's dominant terms); the whole budget stays
    under 1e-6 for a bundle with two chips."""
    one, none, two = (framing.false_accept_bound(slot_chips=k) for k in (1, 0, 2))
    assert 1e-9 < one - none < 3e-9 and two - one == pytest.approx(one - none)
    assert two <= 1e-6
    for c in range(1, 30):
        assert not set(framing.erasure_steps(c)[:3]) & set(framing.slot_erasure_steps(c))
