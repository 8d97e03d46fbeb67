"""Segment framing for Artoo messages (the paper has none).

A message (token ids 4..127 from :func:`edge_runtime.vocab.encode`) is split
into segments of at most ``FRAME.max_payload_tokens`` (40) payload tokens.
Each segment goes on the air as its own transmission (preamble + tokens)::

    SOS  MSGID  SEGIDX  SEGCOUNT  payload(1..40)  CRC_a  CRC_b  CRC_c  EOS
     2   digit  digit   digit     ids 4..127      digit  digit  digit   3

*Digit tokens* carry a base-64 digit d (0..63) as token id ``6 + d`` (ids
6..69). They reuse ordinary letter/digit/punctuation/reserved ids; their
meaning is purely positional, so no vocabulary slots are spent on framing.

* MSGID (0..63) tells segments of different messages apart
  (:func:`new_msg_id`).
* SEGIDX is the 0-based segment index, SEGCOUNT is the segment count minus 1,
  sent rotated by 32 (digit (count - 1 + 32) mod 64) so that a one-segment
  frame does not repeat a token in its header; a message has at most 64 segments = 2560 payload tokens (a 1,500-character
  message needs 38).
* CRC = CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection, no final
  xor) over the bytes ``[MSGID, SEGIDX, SEGCOUNT, *payload]`` where the three
  header fields are the digit *values* (0..63) and payload ids are the token
  ids (4..127), one byte each. It is sent most significant digit first in
  three base-64 digits (18 bits); the top two bits are always zero, so
  ``CRC_a`` (bits 17..12) must be a digit 0..15.

Why this layout: the ASR can drop, insert or substitute tokens. A 16-bit CRC
detects every error burst of <= 16 bytes, in particular every single-token
substitution, and any other corruption is accepted with probability about
2^-16 per candidate span; the structural checks (digit ranges, CRC_a <= 3,
SEGIDX <= SEGCOUNT, no framing ids inside, payload ids 4..127) reject a
further large fraction of random token strings first (a random in-range span
of the right shape passes only with probability ~ 2^-16 * 1/4 * 1/2), so a
garbled segment is delivered as a wrong message far less than once in 10^5
received segments. This module does not correct errors; the receiver's bounded
CRC-aided list search (edge_runtime.crc_search) may try up to a few hundred
near-greedy candidates for a failed window, which keeps the wrong-valid rate
per failed window below ~1e-3 by the same arithmetic. A missing segment means the
message is not delivered (the application retransmits).

Known limitation: segments are tied together only by MSGID (6 bits) and
SEGCOUNT. A sender must not reuse a MSGID for a different message of the
same segment count within ``Reassembler.timeout_s``; :func:`new_msg_id` makes
consecutive ids differ. The reassembler restarts a partial message when it
sees a *different* valid payload for a segment index it already holds, which
catches most reuse.
"""
from __future__ import annotations

import itertools
import threading
from collections import OrderedDict
from dataclasses import dataclass
from typing import Sequence

from .config import FRAME
from .vocab import EOS, SOS, SPACE, VOCAB_SIZE

DIGIT_BASE = 6          # digit d is token id DIGIT_BASE + d
N_DIGITS = 64
MAX_SEGMENTS = 64
MIN_PAYLOAD_ID = SPACE  # 4
MAX_PAYLOAD_ID = VOCAB_SIZE - 1
HEADER_LEN = 3          # MSGID, SEGIDX, SEGCOUNT
CRC_LEN = 3
OVERHEAD = 1 + HEADER_LEN + CRC_LEN + 1  # SOS ... EOS = 8 tokens per segment
_FRAMING_IDS = frozenset({0, 1, SOS, EOS})


def crc16(data: bytes) -> int:
    """CRC-16/CCITT-FALSE (check value: crc16(b"123456789") == 0x29B1)."""
    crc = 0xFFFF
    for byte in data:
        crc ^= byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) if crc & 0x8000 else (crc << 1)
            crc &= 0xFFFF
    return crc


# Table-driven version of the same CRC (parse_segment is on the receive path).
_CRC_TABLE: list[int] = []
for _b in range(256):
    _c = _b << 8
    for _ in range(8):
        _c = ((_c << 1) ^ 0x1021) if _c & 0x8000 else (_c << 1)
    _CRC_TABLE.append(_c & 0xFFFF)
del _b, _c


def _crc16_fast(data: Sequence[int]) -> int:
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
    """Token id -> digit value, or -1 if the token is not a digit token."""
    d = tok - DIGIT_BASE
    return d if 0 <= d < N_DIGITS else -1


@dataclass(frozen=True)
class Segment:
    msg_id: int
    index: int
    count: int
    payload: tuple[int, ...]


# SEGCOUNT goes on the air rotated by half the digit range. Unrotated, every
# single-segment frame would carry SEGIDX=0, SEGCOUNT-1=0 as the same token
# twice in a row, and a repeated token is the one thing a CTC receiver of
# 6-frame chips (1.5 encoder frames each) finds hard to keep apart.
_COUNT_ROTATION = 32


def _segment_tokens(msg_id: int, index: int, count: int, payload: Sequence[int]) -> list[int]:
    header = [msg_id, index, count - 1]
    crc = _crc16_fast(header + list(payload))
    crc_digits = [crc >> 12, (crc >> 6) & 0x3F, crc & 0x3F]
    on_air = [msg_id, index, (count - 1 + _COUNT_ROTATION) % N_DIGITS]
    return [SOS, *(digit(h) for h in on_air), *payload, *(digit(c) for c in crc_digits), EOS]


def encode_message(ids: list[int], msg_id: int) -> list[list[int]]:
    """Split a message into framed segments (one token list per segment).

    Raises ValueError for an empty message, ids outside 4..127, a msg_id
    outside 0..63, or a message that needs more than 64 segments.
    """
    ids = [int(i) for i in ids]
    if not ids:
        raise ValueError("empty message")
    if not 0 <= int(msg_id) < N_DIGITS:
        raise ValueError(f"msg_id must be 0..63, got {msg_id}")
    bad = [i for i in ids if not MIN_PAYLOAD_ID <= i <= MAX_PAYLOAD_ID]
    if bad:
        raise ValueError(f"payload ids must be {MIN_PAYLOAD_ID}..{MAX_PAYLOAD_ID}, got {sorted(set(bad))[:8]}")
    n = FRAME.max_payload_tokens
    chunks = [ids[i : i + n] for i in range(0, len(ids), n)]
    if len(chunks) > MAX_SEGMENTS:
        raise ValueError(f"message too long: {len(ids)} tokens needs {len(chunks)} segments (max {MAX_SEGMENTS})")
    return [_segment_tokens(int(msg_id), k, len(chunks), c) for k, c in enumerate(chunks)]


def _parse_span(body: Sequence[int]) -> Segment | None:
    """body = tokens strictly between SOS and EOS (no framing ids inside)."""
    n_payload = len(body) - HEADER_LEN - CRC_LEN
    if not 1 <= n_payload <= FRAME.max_payload_tokens:
        return None
    header = [_undigit(t) for t in body[:HEADER_LEN]]
    crc_d = [_undigit(t) for t in body[-CRC_LEN:]]
    if min(header) < 0 or min(crc_d) < 0 or crc_d[0] > 15:
        return None
    msg_id, index, count_m1 = header[0], header[1], (header[2] - _COUNT_ROTATION) % N_DIGITS
    header = [msg_id, index, count_m1]
    if index > count_m1:
        return None
    payload = tuple(body[HEADER_LEN:-CRC_LEN])
    for t in payload:
        if not MIN_PAYLOAD_ID <= t <= MAX_PAYLOAD_ID:
            return None
    carried = (crc_d[0] << 12) | (crc_d[1] << 6) | crc_d[2]
    if _crc16_fast(header + list(payload)) != carried:
        return None
    return Segment(msg_id=msg_id, index=index, count=count_m1 + 1, payload=payload)


def parse_segment(tokens: Sequence[int]) -> Segment | None:
    """Find and validate a segment in a decoded token sequence.

    Junk before SOS and after EOS is tolerated. Candidate spans are SOS...EOS
    pairs with no other SOS/EOS between them (so a stray SOS in the junk in
    front does not hide the real one); they are tried in order and the first
    that passes every check is returned. Returns None if none does; never
    raises for any sequence of ints (or int-like values).
    """
    try:
        toks = [int(t) for t in tokens]
    except (TypeError, ValueError, OverflowError):
        return None
    start = -1
    for i, t in enumerate(toks):
        if t == SOS:
            start = i
        elif t == EOS:
            if start >= 0:
                body = toks[start + 1 : i]
                if not any(b in _FRAMING_IDS or b < 0 for b in body):
                    seg = _parse_span(body)
                    if seg is not None:
                        return seg
            start = -1
    return None


_counter = itertools.count()
_counter_lock = threading.Lock()
_last_id = [-1]


def new_msg_id(ids: Sequence[int]) -> int:
    """A message id 0..63 for a new message: (CRC-16 of the content + a
    process-wide call counter) mod 64, bumped by one if it equals the id this
    function returned last time. Deterministic for a given call sequence (not
    random); consecutive calls never return the same id, so a receiver never
    mixes the segments of two back-to-back messages. Retransmitting the same
    encoded segments keeps their id, so the receiver's dedupe suppresses them.
    """
    data = bytes(int(i) & 0xFF for i in ids)
    with _counter_lock:
        mid = (crc16(data) + next(_counter)) % N_DIGITS
        if mid == _last_id[0]:
            mid = (mid + 1) % N_DIGITS
        _last_id[0] = mid
    return mid


@dataclass
class _Partial:
    last_t: float  # when its latest segment arrived
    segments: dict[int, tuple[int, ...]]


class Reassembler:
    """Collects segments into messages.

    ``add(seg, t)`` returns the full message ids once every segment of it has
    arrived (immediately for one-segment messages), else None. Segments are
    keyed by (msg_id, count). Behaviour:

    * a segment already held is ignored; a *different* payload for an index
      already held means the sender reused the msg_id: the partial restarts;
    * a message delivered within ``dedupe_s`` seconds is not delivered again,
      and late duplicates of its segments are swallowed instead of starting a
      new partial;
    * partial messages that got no new segment for ``timeout_s`` seconds
      are dropped; at most ``max_partial`` partials and ``max_history``
      delivered messages are remembered (oldest evicted first), so memory is
      bounded (<= (max_partial + max_history) * 2560 ids).

    ``t`` is a caller-supplied monotonic time in seconds.
    """

    def __init__(self, dedupe_s: float = 10.0, timeout_s: float = 60.0,
                 max_partial: int = 32, max_history: int = 64) -> None:
        self.dedupe_s = float(dedupe_s)
        self.timeout_s = float(timeout_s)
        self.max_partial = int(max_partial)
        self.max_history = int(max_history)
        self._partials: OrderedDict[tuple[int, int], _Partial] = OrderedDict()
        # (msg_id, count) -> (delivery time, per-index payloads)
        self._history: OrderedDict[tuple[int, int], tuple[float, tuple[tuple[int, ...], ...]]] = OrderedDict()

    def __len__(self) -> int:
        """Number of partial messages held."""
        return len(self._partials)

    def _expire(self, t: float) -> None:
        for key in [k for k, p in self._partials.items() if t - p.last_t > self.timeout_s]:
            del self._partials[key]
        for key in [k for k, (td, _) in self._history.items() if t - td > self.dedupe_s]:
            del self._history[key]

    def add(self, seg: Segment, t: float) -> list[int] | None:
        if not (0 <= seg.index < seg.count <= MAX_SEGMENTS) or not seg.payload:
            return None
        t = float(t)
        self._expire(t)
        key = (seg.msg_id, seg.count)
        hist = self._history.get(key)
        if hist is not None and hist[1][seg.index] == seg.payload:
            return None  # late duplicate of a message we just delivered
        part = self._partials.get(key)
        if part is not None:
            held = part.segments.get(seg.index)
            if held == seg.payload:
                return None
            if held is not None:  # msg_id reused for another message
                del self._partials[key]
                part = None
        if part is None:
            part = _Partial(last_t=t, segments={})
            self._partials[key] = part
            while len(self._partials) > self.max_partial:
                self._partials.popitem(last=False)
        part.segments[seg.index] = seg.payload
        # Stale means no progress for timeout_s: a 64-segment message takes
        # over three minutes on the air, far longer than the timeout.
        part.last_t = t
        if len(part.segments) < seg.count:
            return None
        del self._partials[key]
        payloads = tuple(part.segments[i] for i in range(seg.count))
        if hist is not None and hist[1] == payloads:
            return None
        self._history[key] = (t, payloads)
        self._history.move_to_end(key)
        while len(self._history) > self.max_history:
            self._history.popitem(last=False)
        return [i for p in payloads for i in p]
