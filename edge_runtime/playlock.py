"""One speaker, several senders: an exclusive file lock held while playing.

The transmit socket starts one artoo-tx per connection. Each prepares its
audio on its own and takes the lock only for the playback itself, so a
client that stays connected without sending holds nothing, and the next
sender's message starts as soon as the current one has been played.
"""
from __future__ import annotations

import fcntl
import logging
import os
import time
from typing import Any, Callable

log = logging.getLogger("artoo.playlock")


class PlayLock:
    """``with lock: play(...)``; ``path`` None = no lock (a no-op)."""

    def __init__(self, path: str | os.PathLike | None) -> None:
        self.path = None if path is None else os.fspath(path)
        self._fd: int | None = None
        if self.path is not None:
            try:
                self._fd = os.open(self.path, os.O_CREAT | os.O_RDWR | os.O_CLOEXEC, 0o660)
            except OSError as e:
                raise OSError(f"cannot open the play lock {self.path}: {e.strerror}") from e

    def __enter__(self) -> "PlayLock":
        if self._fd is not None:
            t0 = time.monotonic()
            fcntl.flock(self._fd, fcntl.LOCK_EX)
            waited = time.monotonic() - t0
            if waited > 0.05:
                log.info("waited %.2f s for the speaker (%s)", waited, self.path)
        return self

    def __exit__(self, *exc: Any) -> None:
        if self._fd is not None:
            fcntl.flock(self._fd, fcntl.LOCK_UN)

    def close(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None

    def wrap(self, play: Callable[..., Any]) -> Callable[..., Any]:
        """``play`` with the lock held for each call."""
        def locked(*args: Any, **kwargs: Any) -> Any:
            with self:
                return play(*args, **kwargs)
        return locked

