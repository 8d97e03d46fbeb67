"""Packing: a long message goes on the air as an arithmetic code of its text.

Every payload token is one of 123 ids and costs one chip, whatever it says;
English prose carries about 4 bits a character, so a 140-character sentence
spoken token by token wastes almost half its air time. A transmitter that
packs (``--pack``, off by default) sends a message *packed* when that takes
fewer tokens (:func:`edge_runtime.framing.frame_message`): its payload ids
are replaced by the base-123 digits, each again a payload id, of an
arithmetic code under a frozen order-1 model (which token follows which,
``pack_model.npy``, built by ``exporter/pack_model.py`` from ordinary English
prose). Commands, codes and random ids never get shorter, so they go out as
they are. Off by default: packed symbols read like random ids, which the
receiver reads worse than prose in rooms and loud noise (docs/frame_v2.md).

The code is exact (Python integers, no rounding): the message's interval is
``[low, low + width) / den``, narrowed by each token's frequency and last by
END; the digits are the shortest base-123 fraction inside it. Decoding reads
tokens until END and then encodes them again: only the canonical digit
string of a message unpacks, so a word that is not one (noise that passed
the RS checks and the message CRC) is refused rather than turned into text.
"""
from __future__ import annotations

import hashlib
from functools import lru_cache
from pathlib import Path
from typing import Sequence

import numpy as np

from .vocab import PAYLOAD_ALPHABET

MODEL_FILE = "pack_model.npy"
# The table is part of the protocol: both ends must hold this one.
PACK_MODEL_SHA256 = "b37a5225f2d41caad4834a6a1f46df14ea26b580bc98eaf34d67d39a2923de73"
# Payload ids in order: digit j of a packed word is SYMBOLS[j].
SYMBOLS = PAYLOAD_ALPHABET
INDEX = {t: j for j, t in enumerate(SYMBOLS)}
BASE = len(SYMBOLS)               # 123
END = BASE                        # the model's end-of-message symbol
N_SYMBOLS = BASE + 1
N_CONTEXTS = 1 + BASE             # the start, then one per previous token
TOTAL = 1 << 15                   # every row of the table sums to this
MAX_IDS = 4096                    # longer than any framable message


class PackError(ValueError):
    """Digits that are no packed message."""


@lru_cache(maxsize=1)
def _model() -> tuple[np.ndarray, np.ndarray]:
    path = Path(__file__).with_name(MODEL_FILE)
    raw = path.read_bytes()
    if hashlib.sha256(raw).hexdigest() != PACK_MODEL_SHA256:
        raise RuntimeError(f"{path} is not the table of this protocol version (sha256 mismatch)")
    freq = np.load(path).astype(np.int64)
    if freq.shape != (N_CONTEXTS, N_SYMBOLS) or not (freq.sum(axis=1) == TOTAL).all():
        raise RuntimeError(f"{path}: bad table shape or row sums")
    cum = np.concatenate([np.zeros((N_CONTEXTS, 1), np.int64), np.cumsum(freq, axis=1)], axis=1)
    return freq, cum


def _symbols(ids: Sequence[int]) -> list[int]:
    try:
        return [INDEX[int(t)] for t in ids] + [END]
    except KeyError as e:
        raise PackError(f"not a payload id: {e.args[0]}") from None


def _interval(symbols: Sequence[int]) -> tuple[int, int, int]:
    """(low, width, den) of a symbol sequence's interval."""
    freq, cum = _model()
    low, width, den, ctx = 0, 1, 1, 0
    for s in symbols:
        f = int(freq[ctx, s])
        if f == 0:
            raise PackError("a message has at least one token")
        low = low * TOTAL + width * int(cum[ctx, s])
        width *= f
        den *= TOTAL
        ctx = 1 + s
    return low, width, den


def pack(ids: Sequence[int]) -> list[int]:
    """Payload ids -> the packed payload (payload ids). Raises PackError for
    an empty message or ids outside the payload alphabet."""
    if not len(ids):
        raise PackError("empty message")
    low, width, den = _interval(_symbols(ids))
    k, scale = 1, BASE
    while True:
        x = -(-low * scale // den)              # the first k-digit fraction >= low
        if x * den < (low + width) * scale:
            break
        k, scale = k + 1, scale * BASE
    digits = []
    for _ in range(k):
        x, d = divmod(x, BASE)
        digits.append(SYMBOLS[d])
    return digits[::-1]


def unpack(packed: Sequence[int]) -> list[int]:
    """The packed payload -> the message's payload ids. Raises PackError for
    a word that is not the packed form of any message."""
    try:
        digits = [INDEX[int(t)] for t in packed]
    except (KeyError, TypeError, ValueError):
        raise PackError("not a packed payload") from None
    if not digits:
        raise PackError("empty")
    x = 0
    for d in digits:
        x = x * BASE + d
    scale = BASE ** len(digits)
    freq, cum = _model()
    low, width, den, ctx = 0, 1, 1, 0
    out: list[int] = []
    while True:
        # where x / scale falls in the current interval, in row units
        pos = (x * den - low * scale) * TOTAL // (width * scale)
        s = int(np.searchsorted(cum[ctx], pos, side="right")) - 1
        low = low * TOTAL + width * int(cum[ctx, s])
        width *= int(freq[ctx, s])
        den *= TOTAL
        if s == END:
            break
        out.append(SYMBOLS[s])
        if len(out) > MAX_IDS:
            raise PackError("no end of message")
        ctx = 1 + s
    if pack(out) != list(packed):
        raise PackError("not the canonical packing of its message")
    return out
