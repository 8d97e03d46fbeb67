"""Real noise recordings and measured room impulse responses (evaluation only,
never training): data/realdata, or $ARTOO_REALDATA, or --realdata."""
from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np

from edge_runtime.config import AUDIO

from .paths import REPO

SR = AUDIO.sample_rate
DEFAULT_REALDATA = REPO / "data" / "realdata"


class RealData:
    """Real noise and measured RIRs (evaluation only), loaded lazily."""

    def __init__(self, root: Path):
        self.root = Path(root)
        self._noise: list[tuple[str, np.ndarray]] | None = None
        self._rir: dict[str, np.ndarray] | None = None

    def _load(self, sub: str) -> list[tuple[str, np.ndarray]]:
        d = self.root / sub
        if not d.is_dir():
            return []
        import soundfile as sf

        out = []
        for f in sorted(d.glob("*.wav")):
            x, sr = sf.read(str(f), dtype="float32", always_2d=True)
            x = x.mean(axis=1)
            if sr != SR:
                from scipy.signal import resample_poly

                g = math.gcd(SR, sr)
                x = resample_poly(x, SR // g, sr // g).astype(np.float32)
            out.append((f.stem, x))
        return out

    @property
    def noise(self) -> list[tuple[str, np.ndarray]]:
        if self._noise is None:
            self._noise = self._load("noise")
        return self._noise

    @property
    def rir(self) -> dict[str, np.ndarray]:
        if self._rir is None:
            self._rir = dict(self._load("rir"))
        return self._rir


# One process-wide set, swapped by --realdata; readers call current() each
# time so they see the swap.
_current = RealData(Path(os.environ.get("ARTOO_REALDATA", DEFAULT_REALDATA)))


def current() -> RealData:
    """The real data the channels, the plan and the report use now."""
    return _current


def use(root: Path) -> RealData:
    """Use the real data under root from now on (--realdata)."""
    global _current
    _current = RealData(root)
    return _current
