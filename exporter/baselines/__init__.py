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

Robot command tokens such as ``<STOP>`` are sent as literal text by
GGWave; WhisperLink speaks them as words behind a carrier ("command stop")
and maps the transcript back to tokens (``speech_text``).

The shared pieces (``SAMPLE_RATE``, ``BaselineLink``, ``chars_per_second``)
live in ``common``; the adapter modules import them from there, never from
this package's ``__init__``.

The heavy third-party imports (``ggwave``, ``faster_whisper``) happen only
when a link is constructed, so importing this package is cheap and works
without them installed.  ``exporter/baselines/setup.sh`` installs them.
"""

from __future__ import annotations

from .common import SAMPLE_RATE, BaselineLink, chars_per_second

__all__ = [
    "SAMPLE_RATE",
    "BaselineLink",
    "chars_per_second",
    "GGWaveLink",
    "WhisperLink",
    "ggwave_available",
    "whisper_available",
]


def __getattr__(name: str):  # lazy re-exports (PEP 562)
    if name in ("GGWaveLink", "ggwave_available"):
        from . import ggwave_link

        return getattr(ggwave_link, name)
    if name in ("WhisperLink", "whisper_available"):
        from . import whisper_link

        return getattr(whisper_link, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
