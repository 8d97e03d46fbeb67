"""Peer (baseline) acoustic links for the evaluation harness.

Every baseline is a class with the same small interface, so the harness can
push any of them through the same channel simulator as Artoo::

    link = GGWaveLink("fast")           # or WhisperLink()
    wav = link.transmit("go forward")   # float32 mono, 16 kHz, in [-1, 1]
    text = link.receive(channel(wav))   # str, or None = nothing decoded

* ``name``                 short identifier used in result tables
* ``transmit(text)``       -> ``np.ndarray`` float32, mono, ``SAMPLE_RATE``
* ``receive(wav16k)``      -> ``str | None`` (None = silent drop)
* ``chars_per_second(text)`` -> characters per second of transmitted audio

Robot command tokens such as ``<STOP>`` are sent as literal text by these
peers; the caller decides how to map them.

The heavy third-party imports (``ggwave``, ``faster_whisper``) happen only
when a link is constructed, so importing this package is cheap and works
without them installed.  ``exporter/baselines/setup.sh`` installs them.
"""

from __future__ import annotations

from typing import Optional, Protocol, runtime_checkable

import numpy as np

SAMPLE_RATE = 16000

__all__ = [
    "SAMPLE_RATE",
    "BaselineLink",
    "chars_per_second",
    "GGWaveLink",
    "WhisperLink",
    "ggwave_available",
    "whisper_available",
]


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


def __getattr__(name: str):  # lazy re-exports (PEP 562)
    if name in ("GGWaveLink", "ggwave_available"):
        from . import ggwave_link

        return getattr(ggwave_link, name)
    if name in ("WhisperLink", "whisper_available"):
        from . import whisper_link

        return getattr(whisper_link, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
