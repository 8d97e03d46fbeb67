"""Per-sender sequence numbers that survive across processes.

Two ``artoo-tx`` calls that send the same text must be two messages (a robot
told "turn left" twice turns twice), so the sequence number cannot come from
the text or from a per-process counter. It lives in a small state file per
sender id, updated under an exclusive ``flock`` so that concurrent processes
never take the same value.

Location: ``$ARTOO_STATE_DIR``, else ``$XDG_STATE_HOME/artoo``, else
``~/.local/state/artoo`` (the systemd units set ``StateDirectory=artoo``, i.e.
``/var/lib/artoo``). When the directory cannot be written, the counter falls
back to process memory, started at a random value, with a warning.
"""
from __future__ import annotations

import fcntl
import logging
import os
import secrets
import threading
from pathlib import Path

log = logging.getLogger(__name__)

__all__ = ["SeqStore", "state_dir"]


def state_dir() -> Path:
    env = os.environ.get("ARTOO_STATE_DIR")
    if env:
        return Path(env)
    xdg = os.environ.get("XDG_STATE_HOME")
    return Path(xdg) / "artoo" if xdg else Path.home() / ".local" / "state" / "artoo"


class SeqStore:
    """``reserve(sender, fn)``: under the lock, read the sender's next free
    value q, call ``fn(q)`` which returns the value it actually used (>= q),
    store that + 1, and return fn's result."""

    def __init__(self, directory: str | os.PathLike | None = None, persist: bool = True,
                 start: int | None = None) -> None:
        """``persist=False``: process memory only, every sender starting at
        ``start`` (default random), e.g. for reproducible test audio."""
        self.dir = Path(directory) if directory else state_dir()
        self.persist = bool(persist)
        self._start = start
        self._mem: dict[int, int] = {}
        self._lock = threading.Lock()

    def _path(self, sender: int) -> Path:
        return self.dir / f"seq-{int(sender)}"

    def reserve(self, sender: int, fn):
        with self._lock:
            if self.persist:
                try:
                    return self._reserve_file(sender, fn)
                except OSError as e:
                    log.warning("sequence state in %s not writable (%s); using process memory",
                                self.dir, e.strerror or e)
                    self.persist = False
            first = secrets.randbelow(1 << 16) if self._start is None else int(self._start)
            q = self._mem.setdefault(int(sender), first)
            used, result = fn(q)
            self._mem[int(sender)] = used + 1
            return result

    def _reserve_file(self, sender: int, fn):
        self.dir.mkdir(parents=True, exist_ok=True)
        fd = os.open(self._path(sender), os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX)
            raw = os.pread(fd, 32, 0).decode("ascii", "replace").strip()
            try:
                q = int(raw) if raw else secrets.randbelow(1 << 16)
            except ValueError:
                log.warning("sequence file %s corrupt (%r); restarting the counter",
                            self._path(sender), raw[:20])
                q = secrets.randbelow(1 << 16)
            used, result = fn(q)
            data = f"{used + 1}\n".encode()
            os.ftruncate(fd, 0)
            os.pwrite(fd, data, 0)
            os.fsync(fd)
            return result
        finally:
            os.close(fd)
