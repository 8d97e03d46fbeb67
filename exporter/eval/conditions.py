"""The channel conditions of each experiment (a condition's name is its column
key in the results)."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable


@dataclass(frozen=True)
class Cond:
    name: str
    label: str
    snr: float | None = None
    noise: str = "mixed"           # white pink brown mixed real
    effect: str | None = None      # a measure.ROWS key, or "rir:<file stem>"


def snr_cond(s: float | None) -> Cond:
    """Mixed noise at s dB; None: the clean channel."""
    if s is None:
        return Cond("clean", "clean")
    return Cond(f"mixed_{s:g}", f"{s:g}", s, "mixed")


def room_conds(rir_names: Iterable[str]) -> list[Cond]:
    """One condition per measured room (realdata RIR file stems)."""
    return [Cond(f"rir:{k}", f"Measured room: {k.removeprefix('rir_')}", effect=f"rir:{k}") for k in rir_names]


SNRS: list[float | None] = [-10.0, -5.0, 0.0, 5.0, 10.0, None]
E1_CONDS = [snr_cond(s) for s in SNRS]
E2_CONDS = [Cond("white_5", "Gaussian", 5.0, "white"), Cond("pink_5", "Pink", 5.0, "pink"),
            Cond("brown_5", "Brown", 5.0, "brown"), Cond("real_5", "Real noise", 5.0, "real")]
E3_COND = snr_cond(5.0)
E6_BASE = [Cond("mixed_5", "Noise (5 dB)", 5.0), Cond("mixed_0", "Noise (0 dB)", 0.0),
           Cond("reverb", "Reverb (echo train ×0.4 per 20 ms)", effect="reverb"),
           Cond("reverb_rt60", "Reverb (diffuse tail, RT60 0.4 s, 20 ms)", effect="reverb_rt60_0.4s"),
           Cond("clip_0.5", "Clipping (±0.5)", effect="clip_0.5"),
           Cond("drift_1pct", "Resample drift (±1%)", effect="drift_1pct"),
           Cond("combined", "Combined", effect="combined")]
