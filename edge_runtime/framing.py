"""Frame v2: the link layer of an Artoo transmission.

A message (payload token ids from :func:`edge_runtime.vocab.encode`) goes on
the air as one or more *segments*, each behind its own chirp::

    SOS  [ header | payload | extras ]  [ parity ]  EOS
          <------- data, d symbols ------>  r symbols

Every symbol between SOS and EOS is a token id, and the token ids 0..127 are
the elements of GF(2^7) (:mod:`edge_runtime.rs`): data and parity form one
systematic Reed-Solomon codeword of length ``d + r``. Each FEC level has its
own generator roots (:data:`FIRST_ROOT`), so the receiver can try every level
without a level field in the header.

Header (base-64 *digits*, token id ``6 + value``):

* single segment: ``SENDER  DEST  FLAGS|SEQ``;
* segmented: ``SENDER  DEST  FLAGS|SEQ  INDEX  COUNT-1  SALT``.

``SENDER`` 0..63; ``DEST`` 0..62, or 63 = broadcast; the third digit is
``segmented << 5 | authenticated << 4 | seq mod 16``. The sequence number is
per sender and survives across processes (:mod:`edge_runtime.seqstate`), so
two ``artoo-tx`` calls with the same text are two messages; receivers drop
duplicates by (sender, seq) only.

Packing (:mod:`.packing`, an option: ``pack``, off by default). A packing
transmitter sends a message *packed* when that takes fewer tokens: its
payload is then the base-123 arithmetic code of its ids under a frozen model
of English text, always in the segmented layout, with bit 16 of the
message-CRC field set (the CRC covers the flag). The receiver always
unpacks such a message after reassembly and refuses it unless it is the
canonical code of some message. Prose packs to about 0.6 of its tokens;
commands, codes and random ids never gain, so they go out as they are.

Extras, in the *last* segment only: a segmented message carries a CRC-16 over
the whole message (3 digits; bit 16 is the packed flag) so that segments of
different messages can never be delivered as one; an authenticated message carries seq bits 4..15
(2 digits) and a 36-bit truncated HMAC-SHA256 tag (6 digits, :mod:`.auth`).

Why SOS and EOS stay: without them the shipped ASR (trained on SOS..EOS frames)
reads an SOS over the first token and an EOS over the last (token error rate
at -5 dB 1.8% with both, 13.7% with neither, first token wrong in 77 of 80;
``python benchmarks/frame_layout.py``). They are never parity symbols.

Speakable symbols. The ASR cannot emit blank (0) or pad (1) and never learnt
unk (5); SOS/EOS delimit the span. A parity symbol is arbitrary, so the
transmitter *salts* the codeword: it advances the sequence number (single
segment, 16 values on the air) or the SALT digit (segmented, 64) until every
parity symbol is speakable (p ~ (123/128)^r per try; 1.6 tries on average at
r = 12). When no sequence value works (p ~ 2e-3 at --fec 3), a one-segment
message goes out in the segmented layout; a packed message that cannot be
salted goes out unpacked. A decoded codeword with an
unspeakable symbol is rejected.

Parity and the FEC level (``--fec``). ``r = CHECK_SYMBOLS + c`` where the
decoder spends at most ``c`` on corrections (an erasure costs 1, an error 2)
and never touches the ``CHECK_SYMBOLS`` = 4 check symbols:

==========  ======================  =====================================
level       c (correction symbols)  payload tokens per segment (single)
==========  ======================  =====================================
1 light     2 + d // 10             34
2 default   4 + d // 4              28
3 strong    6 + d                   15
==========  ======================  =====================================

False-accept budget (what a *wrong* valid segment costs). A bounded-distance
decoder of radius c accepts a uniformly random word of length n with
probability ``B(n, r, c, e) = sum_{i <= (c - e)/2} C(n - e, i) 127^i / 128^(r - e)``
for e erasures; the worst case over e is e = c, i.e. ``128^-4 = 3.7e-9`` per
candidate, and every error the decoder may correct instead of an erasure
divides that by about 128 / n. The receiver's whole schedule per detection
(levels x candidate words x erasure counts x windows, all counted by
:func:`false_accept_bound`: the greedy, erasure and length candidates of up
to 3 final windows, 3 combined ones (a failed copy averaged with each of
the two newest earlier failed ones, and with both) and 1 second opinion (the
first final window with the other late-tail choice), plus every shorter
codeword prefix of each, then the words of length m +- 2 short of the
full radius, and last the slot words of each read (one symbol per chip
slot, every codeword length, never at the SLOT_SKIP largest erasure counts:
1.8e-9 per chip length the bundle reads) sums to 9.4e-7 wrong-valid
segments per detection, under the 1e-6 target, before the structural
checks (header digit ranges: 1/8; speakable parity; dest filter) that reject
most of the remaining words. A bundle with stretched reads (artoo.json
``asr_stretch``: Receiver._choose_reading) reads a failed window both ways:
each extra greedy word is one of the EARLY_ATTEMPTS, and the full-schedule
reads count per window whichever reading they use, so the sum is the same
(with a second slot grid: 9.39e-7). A segmented message additionally needs its
CRC-16 (2^-16) over the reassembled message; an authenticated one its tag
(2^-36 against forgery). A robot waiting for an ACK also matches the one
ACK frame it expects (:mod:`edge_runtime.expect`), which adds at most
``expect.false_match_bound(9)`` = 1.5e-8 per detection while it waits (7 of
9 check symbols, each taken to coincide with probability 1/32).
``tests/test_framing.py`` checks the formula against
a Monte-Carlo run at a reduced check count, and ``benchmarks/false_accept.py``
measures garbage windows through the TTS, Griffin-Lim and the real receiver.
"""
from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass, field
from math import comb
from typing import Callable, Iterable, Sequence

from . import packing, rs
from .config import FRAME
from .vocab import BLANK, EOS, PAD, PAYLOAD_ALPHABET, SOS, TOKENS, UNK, VOCAB_SIZE

DIGIT_BASE = 6          # digit d is token id DIGIT_BASE + d
N_DIGITS = 64
BROADCAST = 63
MAX_ID = 62             # robot ids 0..62 may be addressed; 63 is broadcast
MAX_SEGMENTS = 64
# A copy of a sender's latest message heard within this long of the previous
# copy is a retransmission, not a new message (Reassembler; a link's retries
# must all start within it: link.LinkTiming.retry_span_s). On an air shared
# by three robots in noise, tries of one message are 15-20 s apart, but a
# robot that keeps losing the air waits far longer: at RETRY_S 120 (115 s
# span) bench_link.py seeds 0-9 gave up 3 messages after their third try,
# on a span that ran out (595/600 acknowledged); at 240, 599/600, and the
# one miss had its 4 tries (docs/link.md). Safe to be long: only a copy of
# the sender's *latest* message, same seq mod 16 and payload, is a
# retransmission, so a new message is swallowed only if it repeats the
# payload of one 16 (32, ...) messages earlier and the receiver missed
# every message between them.
RETRY_S = 240.0
SEQ_MOD = 16            # seq bits on the air (16 bits with authentication)
AUTH_SEQ_MOD = 1 << 16
LEVELS = (1, 2, 3)
DEFAULT_LEVEL = 2
CHECK_SYMBOLS = 4
MAX_SEGMENT_TOKENS = FRAME.max_segment_tokens
SINGLE_HEADER = 3
SEG_HEADER = 6
MSG_CRC_DIGITS = 3
SEQ_EXT_DIGITS = 2
TAG_DIGITS = 6          # 36 bits
FLAG_SEGMENTED = 0x20
FLAG_AUTH = 0x10
# Bit 16 of the message-CRC field (18 bits on the air): the message is
# packed (edge_runtime.packing).
MSG_PACKED = 1 << 16

FORBIDDEN = frozenset({BLANK, PAD, SOS, EOS, UNK})
SPEAKABLE = tuple(i for i in range(VOCAB_SIZE) if i not in FORBIDDEN)
PAYLOAD_IDS = frozenset(PAYLOAD_ALPHABET)
_SPEAKABLE = bytes(0 if i in FORBIDDEN else 1 for i in range(VOCAB_SIZE))

# Candidate words the receiver may try per detection (see Receiver): up to
# EARLY_ATTEMPTS windows x levels on the greedy span (errors only), plus the
# final schedule on FINAL_WINDOWS windows (fitted to the span, the best and the
# longest): levels x
# lengths (m, m - 1, m + 1) x the erasure counts of :func:`erasure_steps`.
EARLY_ATTEMPTS = 8
FINAL_WINDOWS = 3
LENGTH_OFFSETS = (0, -1, 1)
LENGTH_CANDIDATES = 3     # words per length m +- 1 (receiver._length_candidates)
# Two tokens lost or gained together (a tripled token read once; the last two
# symbols swallowed by the tail): lengths m +- 2, tried after everything else,
# two words each, never at the full radius (wide_erasure_steps): 1.0e-7 of
# the false-accept budget.
WIDE_OFFSETS = (-2, 2)
WIDE_CANDIDATES = 2       # words per length m +- 2
COMBINE_WINDOWS = 2       # earlier failed detections a failed one is combined with (receiver._combine)
COMBINED_READS = 3        # ... each alone, then both together: full-schedule reads per failed detection
SECOND_OPINIONS = 1       # full-schedule reads of a failed final window with the other late-tail choice (receiver._second_opinion)
# Slot words (align.slot_read: one symbol per chip slot, every codeword
# length that fits the window), the very last candidates of a read, tried
# without the SLOT_SKIP largest erasure counts: those carry almost all of a
# candidate's acceptance of a random word (128^-4 at e = c), and the slot
# words' rescues on -10 dB reads came at the small ones (41 of 96 failed
# level-3 reads either way). Per chip length a bundle reads: 1.8e-9.
SLOT_SKIP = 3


class FrameError(ValueError):
    """A message that cannot be framed (too long, bad ids, bad addresses)."""


def correction_symbols(level: int, d: int) -> int:
    """Symbols the decoder may spend on corrections for d data symbols."""
    if level == 1:
        return 2 + d // 10
    if level == 2:
        return 4 + d // 4
    if level == 3:
        return 6 + d
    raise FrameError(f"FEC level must be one of {LEVELS}, got {level}")


# First generator root per level: disjoint root ranges, so that a codeword of
# one level is not also a codeword of another (RS codes with roots 1..r are
# nested: every level-2 word would decode at level 1 with a longer payload).
FIRST_ROOT = {1: 1, 2: 43, 3: 85}


def parity_symbols(level: int, d: int) -> int:
    return CHECK_SYMBOLS + correction_symbols(level, d)


def codeword_length(level: int, d: int) -> int:
    return d + parity_symbols(level, d)


def _data_lengths(level: int) -> dict[int, int]:
    """codeword length n -> data length d (each n has at most one d)."""
    out = {}
    d = 1
    while codeword_length(level, d) + 2 <= MAX_SEGMENT_TOKENS:
        out[codeword_length(level, d)] = d
        d += 1
    return out


DATA_LENGTH = {lv: _data_lengths(lv) for lv in LEVELS}


def erasure_steps(c: int) -> list[int]:
    """Erasure counts tried, most first (generalised minimum distance
    decoding): c, c - 2, c - 4, ... and 0. Counts of the same parity as c
    use the whole radius. (c - 1 was tried too and never decoded a window
    the others missed: 0 of 146 recoveries under RT60 2.5 s and -5 dB.)"""
    return list(dict.fromkeys([*range(c, -1, -2), 0]))


def wide_erasure_steps(c: int) -> list[int]:
    """Erasure counts for the m +- 2 words: :func:`erasure_steps` without the
    full radius c, whose acceptance of a random word (128^-CHECK_SYMBOLS) is
    the largest term of the budget. Two of the erasures are the fillers of a
    word that lost two tokens, so at least one error can still be corrected
    beside them whenever c >= 4."""
    return erasure_steps(c)[1:]


def slot_erasure_steps(c: int) -> list[int]:
    """Erasure counts for the slot words: :func:`erasure_steps` without the
    SLOT_SKIP largest."""
    return erasure_steps(c)[SLOT_SKIP:]


def max_payload(level: int, *, segmented: bool = False, last: bool = True,
                auth: bool = False, max_tokens: int = MAX_SEGMENT_TOKENS) -> int:
    """Payload tokens that fit in one segment of this kind, ``max_tokens``
    SOS..EOS at most (a slow profile's is below MAX_SEGMENT_TOKENS)."""
    d_max = max(d for n, d in DATA_LENGTH[level].items() if n + 2 <= max_tokens)
    extra = (SEG_HEADER if segmented else SINGLE_HEADER)
    if last and segmented:
        extra += MSG_CRC_DIGITS
    if last and auth:
        extra += SEQ_EXT_DIGITS + TAG_DIGITS
    return d_max - extra


def ball_fraction(n: int, r: int, c: int, e: int) -> float:
    """Probability that the radius-c decoder accepts a uniformly random word of
    length n with e given erasures (r parity symbols)."""
    if e > c:
        return 0.0
    vol = sum(comb(n - e, i) * 127**i for i in range((c - e) // 2 + 1))
    return vol / 128 ** (r - e)


def worst_candidate_bound() -> float:
    """The largest per-candidate acceptance probability over every level,
    length and erasure count the receiver uses (128^-CHECK_SYMBOLS)."""
    worst = 0.0
    for lv in LEVELS:
        for n, d in DATA_LENGTH[lv].items():
            r, c = parity_symbols(lv, d), correction_symbols(lv, d)
            worst = max(worst, max(ball_fraction(n, r, c, e) for e in range(c + 1)))
    return worst


def false_accept_bound(levels: Sequence[int] = LEVELS, slot_chips: int = 1) -> float:
    """Design bound on wrong-valid segments per detection (union bound over
    the receiver's whole candidate schedule, each (level, length) at its
    worst codeword length). ``slot_chips``: the chip lengths the receiver
    reads slot words at (one per distinct chip of the bundle's profiles)."""
    total = 0.0
    reads = FINAL_WINDOWS + COMBINED_READS + SECOND_OPINIONS
    for lv in levels:
        # slot words: every codeword length, each at its own size
        total += reads * slot_chips * sum(
            ball_fraction(n, parity_symbols(lv, d), correction_symbols(lv, d), e)
            for n, d in DATA_LENGTH[lv].items()
            for e in slot_erasure_steps(correction_symbols(lv, d)))
        worst_early = worst_final = worst_wide = 0.0
        for n, d in DATA_LENGTH[lv].items():
            r, c = parity_symbols(lv, d), correction_symbols(lv, d)
            worst_early = max(worst_early, ball_fraction(n, r, c, 0))
            worst_final = max(worst_final, sum(ball_fraction(n, r, c, e) for e in erasure_steps(c)))
            worst_wide = max(worst_wide, sum(ball_fraction(n, r, c, e) for e in wide_erasure_steps(c)))
        total += EARLY_ATTEMPTS * worst_early
        words = 1 + (len(LENGTH_OFFSETS) - 1) * LENGTH_CANDIDATES
        total += reads * words * worst_final
        # open-ended spans: every shorter codeword length, greedy (receiver._decode_span)
        total += reads * len(DATA_LENGTH[lv]) * worst_early
        # the m +- 2 words, last (receiver._decode_span)
        total += reads * len(WIDE_OFFSETS) * WIDE_CANDIDATES * worst_wide
    return total


# ----------------------------------------------------------------------------- CRC
def _crc_table() -> list[int]:
    tab = []
    for b in range(256):
        c = b << 8
        for _ in range(8):
            c = ((c << 1) ^ 0x1021) if c & 0x8000 else (c << 1)
        tab.append(c & 0xFFFF)
    return tab


_CRC_TABLE = _crc_table()


def crc16(data: Iterable[int]) -> int:
    """CRC-16/CCITT-FALSE (check value: crc16(b"123456789") == 0x29B1)."""
    crc = 0xFFFF
    tab = _CRC_TABLE
    for byte in data:
        crc = ((crc << 8) & 0xFFFF) ^ tab[((crc >> 8) ^ byte) & 0xFF]
    return crc


def digit(d: int) -> int:
    """Digit value 0..63 -> token id."""
    if not 0 <= d < N_DIGITS:
        raise ValueError(f"digit out of range: {d}")
    return DIGIT_BASE + d


def _undigit(tok: int) -> int:
    d = tok - DIGIT_BASE
    return d if 0 <= d < N_DIGITS else -1


def _to_digits(value: int, n: int) -> list[int]:
    return [digit((value >> (6 * (n - 1 - i))) & 0x3F) for i in range(n)]


def _from_digits(toks: Sequence[int]) -> int:
    v = 0
    for t in toks:
        d = _undigit(t)
        if d < 0:
            return -1
        v = (v << 6) | d
    return v


def message_crc(sender: int, dest: int, seq: int, count: int, ids: Sequence[int],
                packed: bool = False) -> int:
    """CRC-16 over a segmented message as it is on the air (``ids``: the
    packed payload of a packed one, whose flag it covers too)."""
    return crc16([sender, dest, seq % SEQ_MOD, (count - 1) | (0x80 if packed else 0), *ids])


def _crc_field(crc: int, packed: bool) -> int:
    return crc | (MSG_PACKED if packed else 0)


# ----------------------------------------------------------------------------- segments
@dataclass(frozen=True)
class Segment:
    """One decoded segment (all checks that need only this segment passed)."""

    sender: int
    dest: int
    seq: int                   # mod 16, or mod 65536 when authenticated
    index: int
    count: int
    payload: tuple[int, ...]
    level: int = DEFAULT_LEVEL
    authenticated: bool = False
    msg_crc: int | None = None  # last segment of a segmented message
    tag: int | None = None      # last segment of an authenticated message
    corrected: int = 0          # symbols the FEC corrected (errors + erasures)
    packed: bool = False        # last segment of a packed message

    @property
    def last(self) -> bool:
        return self.index == self.count - 1


@dataclass(frozen=True)
class Framed:
    """The segments of one message and the sequence number they went out with."""

    segments: list[list[int]]
    seq: int                   # full counter value used (the caller stores seq + 1)


TagFn = Callable[[int, int, int, Sequence[int]], int]


def _speakable(word: Sequence[int]) -> bool:
    return all(_SPEAKABLE[t] for t in word)


def _check_addr(name: str, v: int, hi: int) -> int:
    v = int(v)
    if not 0 <= v <= hi:
        raise FrameError(f"{name} must be 0..{hi}, got {v}")
    return v


def _split(ids: list[int], level: int, auth: bool, segmented: bool = False,
           max_tokens: int = MAX_SEGMENT_TOKENS) -> list[list[int]]:
    if not segmented and len(ids) <= max_payload(level, auth=auth, max_tokens=max_tokens):
        return [ids]
    full = max_payload(level, segmented=True, last=False, max_tokens=max_tokens)
    last = max_payload(level, segmented=True, last=True, auth=auth, max_tokens=max_tokens)
    chunks = []
    rest = ids
    while len(rest) > last:       # every chunk but the last full; the last <= `last`
        take = min(full, len(rest) - 1)
        chunks.append(rest[:take])
        rest = rest[take:]
    return chunks + [rest]


def frame_message(ids: Sequence[int], seq: int = 0, *, sender: int = 0, dest: int = BROADCAST,
                  level: int = DEFAULT_LEVEL, tag_fn: TagFn | None = None,
                  max_tries: int = 256, max_tokens: int = MAX_SEGMENT_TOKENS,
                  pack: bool = False) -> Framed:
    """Frame a message. ``seq`` is the sender's next free counter value; the
    frame uses the first value >= seq whose parity is speakable (salting) and
    reports it. ``tag_fn(sender, dest, seq16, ids) -> 36-bit tag`` turns on
    authentication (:func:`edge_runtime.auth.Key.tag`). ``max_tokens``: the
    longest segment, SOS..EOS (:attr:`edge_runtime.profiles.Profile.max_segment_tokens`).
    ``pack``: send the message packed (:mod:`edge_runtime.packing`, always in
    the segmented layout) when that takes fewer tokens than sending it as it is.

    Raises FrameError for an empty message, ids outside the payload alphabet
    (4, 6..127), addresses out of range, a bad level, or too many segments.
    """
    ids = [int(i) for i in ids]
    if not ids:
        raise FrameError("empty message")
    bad = sorted({i for i in ids if i not in PAYLOAD_IDS})
    if bad:
        raise FrameError(f"payload ids must be 4 or 6..127, got {bad[:8]}")
    sender = _check_addr("sender id", sender, N_DIGITS - 1)
    dest = _check_addr("destination", dest, BROADCAST)
    correction_symbols(level, 1)  # validates the level
    if not min(DATA_LENGTH[level]) + 2 <= int(max_tokens) <= MAX_SEGMENT_TOKENS:
        raise FrameError(f"max_tokens must be {min(DATA_LENGTH[level]) + 2}..{MAX_SEGMENT_TOKENS}, got {max_tokens}")
    auth = tag_fn is not None
    if len(ids) > max_payload(level, auth=auth, max_tokens=max_tokens) and \
            max_payload(level, segmented=True, last=True, auth=auth, max_tokens=max_tokens) < 1:
        raise FrameError(f"--fec {level} leaves no payload in a segment of {max_tokens} tokens"
                         f"{' with authentication' if auth else ''}; use a lower level or a faster profile")
    chunks = _split(ids, level, auth, max_tokens=max_tokens)
    limit = (MAX_SEGMENTS - 1) * max_payload(level, segmented=True, last=False, max_tokens=max_tokens) + \
        max_payload(level, segmented=True, last=True, auth=auth, max_tokens=max_tokens)
    if len(ids) > limit:
        raise FrameError(f"message too long: {len(ids)} tokens (at most {limit} at --fec {level})")
    seq = int(seq)

    def done(raw: Framed) -> Framed:
        return _frame_packed(ids, raw, sender, dest, level, tag_fn, max_tokens) if pack else raw

    if len(chunks) == 1:
        # A single segment is salted by its sequence number, which has only
        # SEQ_MOD values on the air (AUTH_SEQ_MOD with a tag). At --fec 3
        # (r up to 28) all 16 can fail (p ~ 2e-3): then the message goes out
        # in the segmented layout, whose SALT digit has 64 more tries.
        for q in range(seq, seq + min(max_tries, SEQ_MOD)):
            segs = _frame_all(chunks, ids, q, sender, dest, level, tag_fn)
            if segs is not None:
                return done(Framed(segs, q))
        if max_payload(level, segmented=True, last=True, auth=auth, max_tokens=max_tokens) < 1:
            raise FrameError("could not salt the frame (no speakable parity)")
        chunks = _split(ids, level, auth, segmented=True, max_tokens=max_tokens)
    segs = _frame_all(chunks, ids, seq, sender, dest, level, tag_fn, segmented=True)
    if segs is None:   # p ~ 0.67^64 per segment at --fec 3
        raise FrameError("could not salt the frame (no speakable parity)")
    return done(Framed(segs, seq))


def _tokens(segments: list[list[int]]) -> int:
    return sum(len(s) for s in segments)


def _frame_packed(ids: list[int], raw: Framed, sender: int, dest: int, level: int,
                  tag_fn: TagFn | None, max_tokens: int) -> Framed:
    """``raw``, or the packed framing of ``ids`` (same seq) if it is shorter."""
    raw_head = SINGLE_HEADER if len(raw.segments) == 1 else SEG_HEADER + MSG_CRC_DIGITS
    if len(ids) + raw_head <= 1 + SEG_HEADER + MSG_CRC_DIGITS:
        return raw                  # a command or two: packing cannot pay for its header
    wire = packing.pack(ids)
    if len(wire) + SEG_HEADER + MSG_CRC_DIGITS >= len(ids) + raw_head:
        return raw                  # no shorter, even before parity and segment overhead
    chunks = _split(wire, level, tag_fn is not None, segmented=True, max_tokens=max_tokens)
    if len(chunks) > MAX_SEGMENTS:
        return raw
    segs = _frame_all(chunks, wire, raw.seq, sender, dest, level, tag_fn, segmented=True,
                      msg_ids=ids)
    return raw if segs is None or _tokens(segs) >= _tokens(raw.segments) else Framed(segs, raw.seq)


def _frame_all(chunks, ids, q, sender, dest, level, tag_fn,
               segmented: bool = False, msg_ids: Sequence[int] | None = None) -> list[list[int]] | None:
    """Segments of ``chunks`` (``ids`` split), or None if some segment has no
    speakable parity. ``msg_ids``: the message a packed ``ids`` packs (its
    tag is over the message itself)."""
    count = len(chunks)
    segmented = segmented or count > 1
    auth = tag_fn is not None
    packed = msg_ids is not None
    flags = (FLAG_SEGMENTED if segmented else 0) | (FLAG_AUTH if auth else 0)
    head = [digit(sender), digit(dest), digit(flags | (q % SEQ_MOD))]
    extras: list[int] = []
    if segmented:
        extras += _to_digits(_crc_field(message_crc(sender, dest, q, count, ids, packed), packed),
                             MSG_CRC_DIGITS)
    if auth:
        q16 = q % AUTH_SEQ_MOD
        extras += _to_digits(q16 >> 4, SEQ_EXT_DIGITS)
        extras += _to_digits(tag_fn(sender, dest, q16, ids if msg_ids is None else msg_ids), TAG_DIGITS)
    out = []
    for k, chunk in enumerate(chunks):
        tail = extras if k == count - 1 else []
        if not segmented:
            data = head + chunk + tail
            word = rs.encode(data, parity_symbols(level, len(data)), FIRST_ROOT[level])
            if not _speakable(word):
                return None         # next seq
        else:
            for salt in range(N_DIGITS):
                data = head + [digit(k), digit(count - 1), digit(salt)] + chunk + tail
                word = rs.encode(data, parity_symbols(level, len(data)), FIRST_ROOT[level])
                if _speakable(word):
                    break
            else:
                return None
        out.append([SOS, *word, EOS])
    return out


def encode_message(ids: Sequence[int], seq: int = 0, **kw) -> list[list[int]]:
    """:func:`frame_message`, segments only."""
    return frame_message(ids, seq, **kw).segments


def _parse_data(data: Sequence[int], level: int, corrected: int) -> Segment | None:
    if len(data) < SINGLE_HEADER + 1:
        return None
    sender, dest, fs = (_undigit(t) for t in data[:3])
    if min(sender, dest, fs) < 0 or fs & 0xC0:
        return None
    segmented, auth, seq = bool(fs & FLAG_SEGMENTED), bool(fs & FLAG_AUTH), fs % SEQ_MOD
    if segmented:
        if len(data) < SEG_HEADER + 1:
            return None
        index, count_m1, salt = (_undigit(t) for t in data[3:6])
        if min(index, count_m1, salt) < 0 or index > count_m1:
            return None
        body, count = list(data[SEG_HEADER:]), count_m1 + 1
    else:
        index, count, body = 0, 1, list(data[SINGLE_HEADER:])
    last = index == count - 1
    msg_crc = tag = None
    packed = False
    if last and auth:
        if len(body) < SEQ_EXT_DIGITS + TAG_DIGITS + 1:
            return None
        hi = _from_digits(body[-(SEQ_EXT_DIGITS + TAG_DIGITS):-TAG_DIGITS])
        tag = _from_digits(body[-TAG_DIGITS:])
        if hi < 0 or tag < 0:
            return None
        seq = (hi << 4) | seq
        body = body[: -(SEQ_EXT_DIGITS + TAG_DIGITS)]
    if last and segmented:
        if len(body) < MSG_CRC_DIGITS + 1:
            return None
        field = _from_digits(body[-MSG_CRC_DIGITS:])
        if not 0 <= field <= 0xFFFF | MSG_PACKED:
            return None
        msg_crc, packed = field & 0xFFFF, bool(field & MSG_PACKED)
        body = body[:-MSG_CRC_DIGITS]
    if not body or any(t not in PAYLOAD_IDS for t in body):
        return None
    return Segment(sender, dest, seq, index, count, tuple(body), level, auth, msg_crc, tag,
                   corrected, packed)


def guess_payload(tokens: Sequence[int]) -> list[int]:
    """Best-effort payload of a segment that failed its checks (for reports
    and diagnostics, never delivered): the SOS..EOS span without the header
    digits and the parity a default-level frame of that length would carry."""
    toks = [int(t) for t in tokens]
    if toks and toks[0] == SOS:
        toks = toks[1:]
    if toks and toks[-1] == EOS:
        toks = toks[:-1]
    d = DATA_LENGTH[DEFAULT_LEVEL].get(len(toks))
    body = toks[SINGLE_HEADER: d] if d else toks[SINGLE_HEADER: -CHECK_SYMBOLS]
    return [t for t in body if t in PAYLOAD_IDS]


def decode_word(word: Sequence[int], level: int, erasures: Sequence[int] = ()) -> Segment | None:
    """FEC-decode the symbols between SOS and EOS (one candidate) and parse
    them. ``erasures``: positions whose symbols are unreliable. Never raises
    for any sequence of ints."""
    try:
        w = [int(t) for t in word]
    except (TypeError, ValueError, OverflowError):
        return None
    d = DATA_LENGTH.get(level, {}).get(len(w))
    if d is None or any(not 0 <= t < VOCAB_SIZE for t in w):
        return None
    r, c = parity_symbols(level, d), correction_symbols(level, d)
    if len(erasures) > c:
        return None
    res = rs.decode(w, r, erasures=list(erasures), max_radius=c, fcr=FIRST_ROOT[level])
    if res is None:
        return None
    cw, n_err, n_era = res
    if not _speakable(cw):
        return None
    return _parse_data(cw[:d], level, n_err + n_era)


def parse_segment(tokens: Sequence[int], levels: Sequence[int] = LEVELS) -> Segment | None:
    """Find and decode a segment in a decoded token sequence (errors only, no
    erasures): the first SOS..EOS span, tried at every level. Junk before SOS
    and after EOS is tolerated; never raises."""
    try:
        toks = [int(t) for t in tokens]
    except (TypeError, ValueError, OverflowError):
        return None
    if SOS not in toks:
        return None
    i = toks.index(SOS)
    j = next((k for k in range(i + 1, len(toks)) if toks[k] in (SOS, EOS)), None)
    if j is None or toks[j] != EOS:
        return None
    body = toks[i + 1 : j]
    for lv in levels:
        seg = decode_word(body, lv)
        if seg is not None:
            return seg
    return None


# ----------------------------------------------------------------------------- reassembly
@dataclass
class _Partial:
    last_t: float
    count: int
    segments: dict[int, Segment] = field(default_factory=dict)


@dataclass(frozen=True)
class Assembled:
    """A complete message: its segments passed their checks and, for a
    segmented message, the whole-message CRC."""

    sender: int
    dest: int
    seq: int
    ids: list[int]
    segments: tuple[Segment, ...]
    duplicate: bool = False    # a copy of a message delivered before (add(report_duplicates=True))

    @property
    def authenticated(self) -> bool:
        return self.segments[-1].authenticated

    @property
    def tag(self) -> int | None:
        return self.segments[-1].tag


class Reassembler:
    """Collects segments into messages and drops duplicates.

    ``add(seg, t)`` returns an :class:`Assembled` once every segment of a
    message has arrived (at once for one-segment messages), else None.
    Messages are keyed by (sender, seq): the same text sent twice is two
    messages; the same transmission heard again is delivered once if it comes
    (a) within ``dedupe_s`` of the last copy (an echo, a second
    microphone), or (b) within ``retry_s`` of it and nothing newer has been heard
    from that sender since: a stop-and-wait sender (:mod:`edge_runtime.link`)
    repeats a message until it is acknowledged and never goes back, so a copy
    of its latest message is a retransmission, while one from 16 messages ago
    is a new message whose 4-bit seq wrapped. A *different* payload under a
    key delivered recently is a new message (the seq wrapped, or the sender's
    counter was reset). With ``report_duplicates=True`` the last segment of a
    duplicate returns the earlier message with ``duplicate=True`` (so a link
    can acknowledge a retransmission again) instead of None.

    Partials without progress for ``timeout_s`` are dropped; at most
    ``max_partial`` partials and ``max_history`` delivered keys are
    remembered, so memory is bounded. ``t`` is a caller-supplied monotonic
    time in seconds.
    """

    def __init__(self, dedupe_s: float = 10.0, timeout_s: float = 60.0,
                 max_partial: int = 32, max_history: int = 256, retry_s: float = RETRY_S) -> None:
        self.dedupe_s = float(dedupe_s)
        self.retry_s = max(float(retry_s), self.dedupe_s)
        self.timeout_s = float(timeout_s)
        self.max_partial = int(max_partial)
        self.max_history = int(max_history)
        self._partials: OrderedDict[tuple[int, int], _Partial] = OrderedDict()
        # (sender, seq mod 16) -> (delivery time, the message)
        self._history: OrderedDict[tuple[int, int], tuple[float, Assembled]] = OrderedDict()
        self._latest: dict[int, tuple[int, int]] = {}   # sender -> key of its newest message

    def __len__(self) -> int:
        return len(self._partials)

    def _expire(self, t: float) -> None:
        for k in [k for k, p in self._partials.items() if t - p.last_t > self.timeout_s]:
            del self._partials[k]
        for k in [k for k, (td, _) in self._history.items() if t - td > self.retry_s]:
            del self._history[k]

    def forget(self, sender: int, seq: int) -> None:
        """Undo a delivery (the receiver refused the message, e.g. a bad tag)."""
        key = (int(sender), int(seq) % SEQ_MOD)
        self._history.pop(key, None)
        if self._latest.get(key[0]) == key:
            del self._latest[key[0]]

    def _duplicate(self, seg: Segment, key: tuple[int, int], t: float) -> Assembled | None | bool:
        """The earlier message if ``seg`` repeats it, False if ``key`` now
        names another message, None if ``key`` is free."""
        hist = self._history.get(key)
        if hist is None:
            return None
        td, held = hist
        if len(held.segments) != seg.count or held.segments[seg.index].payload != seg.payload:
            return False
        if t - td <= self.dedupe_s or self._latest.get(seg.sender) == key:
            return held
        return False

    def add(self, seg: Segment, t: float, report_duplicates: bool = False) -> Assembled | None:
        if not (0 <= seg.index < seg.count <= MAX_SEGMENTS) or not seg.payload:
            return None
        t = float(t)
        self._expire(t)
        key = (seg.sender, seg.seq % SEQ_MOD)
        dup = self._duplicate(seg, key, t)
        if dup:
            assert isinstance(dup, Assembled)
            # retry_s counts from the latest copy: retries of one message may
            # together span longer than retry_s on a busy air
            self._history[key] = (t, dup)
            if report_duplicates and seg.last:
                return Assembled(dup.sender, dup.dest, dup.seq, dup.ids, dup.segments, duplicate=True)
            return None
        if dup is False:
            del self._history[key]    # another message under a reused key
        part = self._partials.get(key)
        if part is not None and (part.count != seg.count or
                                 (seg.index in part.segments and
                                  part.segments[seg.index].payload != seg.payload)):
            del self._partials[key]   # a different message under a reused seq
            part = None
        if part is None:
            part = _Partial(last_t=t, count=seg.count)
            self._partials[key] = part
            while len(self._partials) > self.max_partial:
                self._partials.popitem(last=False)
        part.segments.setdefault(seg.index, seg)
        part.last_t = t
        if len(part.segments) < seg.count:
            return None
        del self._partials[key]
        segs = tuple(part.segments[i] for i in range(seg.count))
        ids = [i for s in segs for i in s.payload]
        lastseg = segs[-1]
        packed = lastseg.packed
        if lastseg.msg_crc is not None and lastseg.msg_crc != message_crc(
                seg.sender, lastseg.dest, lastseg.seq, seg.count, ids, packed):
            return None               # segments of different messages
        if packed:
            try:
                ids = packing.unpack(ids)
            except packing.PackError:
                return None
        msg = Assembled(lastseg.sender, lastseg.dest, lastseg.seq, ids, segs)
        self._history[key] = (t, msg)
        self._history.move_to_end(key)
        self._latest[seg.sender] = key
        while len(self._history) > self.max_history:
            self._history.popitem(last=False)
        return msg


# ----------------------------------------------------------------------------- acknowledgements
ACK = TOKENS.index("<ACK>")     # 108 in the shared vocabulary
ACK_SEQ_DIGITS = {False: 1, True: 3}   # seq mod 16 / the full 16-bit authenticated seq


def ack_payload(seq: int, authenticated: bool = False) -> list[int]:
    """The payload of an acknowledgement of message ``seq``: ``<ACK>`` and the
    acknowledged sequence number in digits. The frame's SENDER is the
    acknowledging robot and its DEST the robot acknowledged; an ACK is one
    short segment that bypasses reassembly and de-duplication (every copy of
    a retransmitted message is acknowledged again)."""
    mod = AUTH_SEQ_MOD if authenticated else SEQ_MOD
    return [ACK, *_to_digits(int(seq) % mod, ACK_SEQ_DIGITS[bool(authenticated)])]


def parse_ack(ids: Sequence[int]) -> int | None:
    """The sequence number an acknowledgement payload names, else None. A
    payload of ``<ACK>`` plus exactly 1 (or 3) digit tokens is an ACK."""
    if len(ids) < 2 or ids[0] != ACK or len(ids) - 1 not in ACK_SEQ_DIGITS.values():
        return None
    v = _from_digits(ids[1:])
    return v if v >= 0 else None
