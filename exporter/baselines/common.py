"""Shared pieces of the peer links (kept out of ``__init__`` so the adapter
modules never import their own package's ``__init__`` for them)."""

from __future__ import annotations

from typing import Optional, Protocol, runtime_checkable

import numpy as np

SAMPLE_RATE = 16000


@runtime_checkable
class BaselineLink(Protocol):
    """Structural interface every peer system implements."""

    name: str

    def transmit(self, text: str) -> np.ndarray:  # pragma: no cover - protocol
        ...

    def receive(self, wav16k: np.ndarray) -> Optional[str]:  # pragma: no cover
        ...


def chars_per_second(link: BaselineLink, text: str) -> float:
    """Characters of ``text`` per second of audio that ``link`` sends for it."""
    wav = link.transmit(text)
    seconds = len(wav) / float(SAMPLE_RATE)
    return len(text) / seconds if seconds > 0 else float("inf")
