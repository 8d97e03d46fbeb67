"""GGWave peer: the ``ggwave`` data-over-sound library (PyPI ``ggwave``).

ggwave works natively at 48 kHz with float32 samples (its default
``sampleFormatOut``/``Inp`` = 5 = F32).  ``transmit`` encodes at 48 kHz and
resamples to the 16 kHz harness rate; ``receive`` resamples the 16 kHz
channel output back to 48 kHz and feeds ggwave's streaming decoder in
``samplesPerFrame`` (1024-sample) chunks.

Only the three *audible* protocols are exposed (99 % of their energy lies
between ~1.87 and ~6.33 kHz, under the 8 kHz Nyquist limit of a 16 kHz
stream; the ultrasound ones would not survive it):

=========  ==========  ================================
name       protocolId  ggwave name
=========  ==========  ================================
normal     0           GGWAVE_PROTOCOL_AUDIBLE_NORMAL
fast       1           GGWAVE_PROTOCOL_AUDIBLE_FAST
fastest    2           GGWAVE_PROTOCOL_AUDIBLE_FASTEST
=========  ==========  ================================
"""

from __future__ import annotations

from math import gcd
from typing import Iterator, Optional, Union

import numpy as np
from .common import SAMPLE_RATE


def _resample_poly(x, up, down):
    from scipy.signal import resample_poly  # scipy: the [train] extra

    return resample_poly(x, up, down)

GGWAVE_RATE = 48000
MAX_PAYLOAD_BYTES = 140  # ggwave's variable-length payload limit
PROTOCOLS = {"normal": 0, "fast": 1, "fastest": 2}

_UP = GGWAVE_RATE // gcd(GGWAVE_RATE, SAMPLE_RATE)  # 3
_DOWN = SAMPLE_RATE // gcd(GGWAVE_RATE, SAMPLE_RATE)  # 1


def ggwave_available() -> bool:
    try:
        import ggwave  # noqa: F401
        import scipy.signal  # noqa: F401
    except Exception:
        return False
    return True


def _import_ggwave():
    import ggwave

    # The C library logs every decode step to stderr; keep the harness quiet.
    if hasattr(ggwave, "disableLog"):
        ggwave.disableLog()
    return ggwave


class GGWaveLink:
    """GGWave audible link: ``GGWaveLink("normal" | "fast" | "fastest")``.

    ``protocol`` may also be the integer protocolId 0, 1 or 2.
    ``volume`` is ggwave's 0-100 volume (50 gives a peak of ~0.5).
    """

    def __init__(self, protocol: Union[str, int] = "normal", volume: int = 50):
        if isinstance(protocol, str):
            if protocol not in PROTOCOLS:
                raise ValueError(f"unknown ggwave protocol {protocol!r}; use one of {sorted(PROTOCOLS)}")
            self.protocol_id = PROTOCOLS[protocol]
            self.protocol = protocol
        else:
            ids = {v: k for k, v in PROTOCOLS.items()}
            if protocol not in ids:
                raise ValueError(f"unsupported ggwave protocolId {protocol!r}; use 0, 1 or 2")
            self.protocol_id = int(protocol)
            self.protocol = ids[self.protocol_id]
        if not 0 < int(volume) <= 100:
            raise ValueError("volume must be in 1..100")
        self.volume = int(volume)
        self.name = f"ggwave-{self.protocol}"
        self._gg = _import_ggwave()
        params = self._gg.getDefaultParameters()
        self._frame = int(params.get("samplesPerFrame", 1024))

    # -- TX -------------------------------------------------------------
    def transmit(self, text: str) -> np.ndarray:
        payload = text.encode("utf-8")
        if len(payload) == 0:
            raise ValueError("ggwave cannot send an empty message")
        if len(payload) > MAX_PAYLOAD_BYTES:
            raise ValueError(
                f"ggwave message is {len(payload)} bytes; the limit is {MAX_PAYLOAD_BYTES}"
            )
        raw = self._gg.encode(text, protocolId=self.protocol_id, volume=self.volume)
        wav48 = np.frombuffer(raw, dtype=np.float32)
        wav16 = _resample_poly(wav48, _DOWN, _UP).astype(np.float32)
        return np.clip(wav16, -1.0, 1.0)

    # -- RX -------------------------------------------------------------
    def _decoded(self, wav16k: np.ndarray) -> Iterator[tuple[float, str]]:
        """(time in s of the end of the 48 kHz frame that completed it, text)
        for every payload one decoder instance finds in ``wav16k``."""
        x = np.asarray(wav16k, dtype=np.float32).reshape(-1)
        if x.size == 0:
            return
        x = np.nan_to_num(x, nan=0.0, posinf=0.0, neginf=0.0)
        wav48 = _resample_poly(x, _UP, _DOWN).astype(np.float32)
        # Trailing silence lets the decoder see the end marker and finish
        # analysing even if the channel cut the tail short.
        pad = np.zeros(8 * self._frame, dtype=np.float32)
        wav48 = np.clip(np.concatenate([wav48, pad]), -1.0, 1.0)
        n = len(wav48) // self._frame * self._frame + self._frame
        wav48 = np.concatenate([wav48, np.zeros(n - len(wav48), np.float32)])

        inst = self._gg.init()
        try:
            for k in range(0, n, self._frame):
                res = self._gg.decode(inst, wav48[k : k + self._frame].tobytes())
                if res:
                    yield (k + self._frame) / GGWAVE_RATE, bytes(res).decode("utf-8", errors="replace")
        finally:
            self._gg.free(inst)

    def receive(self, wav16k: np.ndarray) -> Optional[str]:
        """The first payload decoded in ``wav16k`` (one message's audio), or None."""
        return next((text for _, text in self._decoded(wav16k)), None)

    def receive_stream(self, wav16k: np.ndarray) -> list[tuple[float, str]]:
        """Every payload one decoder instance finds in a long 16 kHz stream,
        as a robot listening all the time would: (stream time in s of the end
        of the frame that completed it, text)."""
        return list(self._decoded(wav16k))

    def chars_per_second(self, text: str) -> float:
        return len(text) / (len(self.transmit(text)) / SAMPLE_RATE)

    def __repr__(self) -> str:
        return f"GGWaveLink({self.protocol!r}, volume={self.volume})"
