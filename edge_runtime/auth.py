"""Optional message authentication: a pre-shared key and a truncated HMAC.

A network of robots that shares a key file (``--key FILE``: at least 16 bytes
of secret; in the service config the file is 0640 root:artoo) tags every
message with HMAC-SHA256 over (sender, destination, 16-bit sequence number,
payload), truncated to :data:`TAG_BITS` = 36 bits and carried in the frame's
last segment (:mod:`edge_runtime.framing`). A receiver that holds the key
reports a message whose tag does not verify as not valid (``reason: "bad
tag"``), and one whose sequence number is not newer than the last one it
accepted from that sender as not valid (``reason: "replay"``).

Sequence numbers compare in serial-number arithmetic (RFC 1982) modulo 2^16:
a sender is "newer" when it moved forward by 1..32767. A recording replayed
after the sender has sent 32,768 further messages would be accepted again;
receivers keep their last-accepted table in a state file so that a restart
does not reopen the window.
"""
from __future__ import annotations

import hashlib
import hmac
import json
import logging
import os
from pathlib import Path
from typing import Sequence

log = logging.getLogger(__name__)

TAG_BITS = 36
MIN_KEY_BYTES = 16
SEQ_MOD = 1 << 16
_DOMAIN = b"artoo-frame-v2"

__all__ = ["Key", "KeyError_", "ReplayGuard", "TAG_BITS"]


class KeyError_(ValueError):
    """A key file that cannot be used (missing, unreadable, too short)."""


class Key:
    """A pre-shared key; :meth:`tag` is the frame's ``tag_fn``."""

    def __init__(self, secret: bytes) -> None:
        if len(secret) < MIN_KEY_BYTES:
            raise KeyError_(f"key must be at least {MIN_KEY_BYTES} bytes, got {len(secret)}")
        self._secret = bytes(secret)

    @classmethod
    def from_file(cls, path: str | os.PathLike) -> "Key":
        """Read a key file: its bytes, surrounding whitespace stripped (so a
        hex or base64 string written with echo works as well as raw bytes)."""
        p = Path(path)
        try:
            data = p.read_bytes().strip()
        except OSError as e:
            raise KeyError_(f"cannot read key file {p}: {e.strerror or e}") from None
        try:
            return cls(data)
        except KeyError_ as e:
            raise KeyError_(f"{p}: {e}") from None

    def tag(self, sender: int, dest: int, seq16: int, ids: Sequence[int]) -> int:
        msg = _DOMAIN + bytes([sender, dest]) + int(seq16 % SEQ_MOD).to_bytes(2, "big") + \
            bytes(int(i) for i in ids)
        mac = hmac.new(self._secret, msg, hashlib.sha256).digest()
        return int.from_bytes(mac[:5], "big") >> (40 - TAG_BITS)

    def verify(self, sender: int, dest: int, seq16: int, ids: Sequence[int], tag: int) -> bool:
        return hmac.compare_digest(self.tag(sender, dest, seq16, ids).to_bytes(5, "big"),
                                   int(tag).to_bytes(5, "big"))


def newer(seq: int, last: int) -> bool:
    """RFC 1982 comparison modulo 2^16: seq is 1..32767 ahead of last."""
    return 0 < (int(seq) - int(last)) % SEQ_MOD < SEQ_MOD // 2


class ReplayGuard:
    """The last accepted sequence number per sender, optionally persisted."""

    def __init__(self, path: str | os.PathLike | None = None) -> None:
        self.path = Path(path) if path else None
        self._last: dict[int, int] = {}
        if self.path and self.path.exists():
            try:
                self._last = {int(k): int(v) for k, v in json.loads(self.path.read_text()).items()}
            except (OSError, ValueError) as e:
                log.warning("replay state %s unreadable (%s); starting empty", self.path, e)

    def check(self, sender: int, seq16: int) -> bool:
        last = self._last.get(int(sender))
        return last is None or newer(seq16, last)

    def accept(self, sender: int, seq16: int) -> None:
        self._last[int(sender)] = int(seq16) % SEQ_MOD
        if self.path:
            try:
                tmp = self.path.with_suffix(".tmp")
                tmp.write_text(json.dumps(self._last))
                os.replace(tmp, self.path)
            except OSError as e:
                log.warning("cannot persist replay state %s: %s", self.path, e)
