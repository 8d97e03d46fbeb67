"""Speaking-rate profiles: how fast a transmitter speaks, the way GGWave
offers normal / fast / fastest.

A profile scales the TTS's token durations (``length_scale``, piper's
convention: above 1 is slower), picks the default FEC level, and says how
many times each segment is spoken (``copies``). The receiver is told nothing
and the framing carries nothing profile-specific, but an ASR reads only the
chips it was trained on: the export says which profiles (``artoo.json``
"profiles"), and a profile at the chip of a listed one reads as well
(edge_runtime.manifest.decodable_profiles). The default models' receiver
was trained on 60 ms chips (``normal``, and ``robust``'s copies) and reads
``fast`` ones from its log-mel with every frame repeated twice
(``"asr_stretch": 2``; Receiver._choose_reading reads a failed window both
ways and keeps the surer reading); ``models/multirate`` (20 ms CTC frames, so even the 30 ms chip
gets 1.5 frames a token) reads all three plainly, at 1.4-1.5x the receive
cost; both speak one co-trained transmitter (docs/profiles.md).

=======  =====  ===========  ======  ======  ================================================
profile  chip   length_scale  --fec  copies  for
=======  =====  ===========  ======  ======  ================================================
fast     30 ms  0.5          1       1       short range, quiet rooms: the most symbols a second
                                             (and 50 / 80 ms of lead / tail silence, not 100 / 150)
normal   60 ms  1.0          2       1       the default: rooms, noise down to about -5 dB
robust   60 ms  1.0          2       3       loud noise (-10 dB), long reverb, far rooms
=======  =====  ===========  ======  ======  ================================================

Robust speaks every segment three times in a row, ``COPY_GAP_S`` apart, at
a third of normal's rate. A receiver that fails a copy keeps its audio and
averages it, aligned to the sample, with the next copies
(Receiver._combine): three copies read like one at +4.8 dB. Its first
design, 90 ms chips, delivered less than normal does at -10 dB and under
long reverb (docs/profiles.md): a longer chip puts little more energy in a
token than the ASR already integrates, and leaves fewer tokens in the
model's 3 s window.
"""
from __future__ import annotations

import difflib
from dataclasses import dataclass, replace
from typing import Iterable

from .config import AUDIO, FRAME, FrameConfig


@dataclass(frozen=True)
class Profile:
    name: str
    length_scale: float     # TTS durations x this
    fec: int                # default FEC level (edge_runtime.framing.LEVELS)
    summary: str
    # Silence around each segment, None: the frame's own (the manifest's, on
    # a bundle). audio_io.play already pads 30 ms in front and the tail
    # PortAudio drops, so the fast profile keeps only a margin.
    lead_s: float | None = None
    tail_s: float | None = None
    copies: int = 1         # every segment spoken this many times in a row

    def frame_on(self, base: FrameConfig) -> FrameConfig:
        """The frame layout this profile speaks: ``base`` (a bundle's
        ``frame``) with this profile's lead and tail where it sets them."""
        return replace(base, lead_s=base.lead_s if self.lead_s is None else self.lead_s,
                       tail_s=base.tail_s if self.tail_s is None else self.tail_s)

    @property
    def frame(self) -> FrameConfig:
        """The frame layout this profile speaks on the runtime's FRAME."""
        return self.frame_on(FRAME)

    @property
    def frames_per_token(self) -> int:
        return max(1, int(round(AUDIO.frames_per_token * self.length_scale)))

    @property
    def chip_s(self) -> float:
        return self.frames_per_token * AUDIO.hop / AUDIO.sample_rate

    @property
    def max_segment_tokens(self) -> int:
        """SOS..EOS of one segment: what fits the model window, two chips of margin."""
        return min(FRAME.max_segment_tokens, FRAME.max_tts_frames // self.frames_per_token - 2)


PROFILES: dict[str, Profile] = {
    p.name: p for p in (
        Profile("fast", 0.5, 1, "30 ms chips, light FEC: short range and quiet rooms",
                lead_s=0.05, tail_s=0.08),
        Profile("normal", 1.0, 2, "60 ms chips, default FEC: rooms and everyday noise"),
        Profile("robust", 1.0, 2, "60 ms chips, every segment three times: loud noise, long reverb, far rooms",
                copies=3),
    )
}
DEFAULT_PROFILE = "normal"
# Silence between the copies of a segment (each copy has its own lead, chirp
# and tail): the receiver finalises one copy before the next one's chirp.
COPY_GAP_S = 0.1


def chip_frames(names: Iterable[str] | None) -> tuple[int, ...]:
    """The distinct chip lengths (mel frames a token) of the named profiles,
    shortest first; names that are not profiles are skipped. No names (a
    bundle or stand-in that lists none): the default profile's."""
    names = tuple(names or ()) or (DEFAULT_PROFILE,)
    return tuple(sorted({PROFILES[n].frames_per_token for n in names if n in PROFILES}))


class ProfileError(ValueError):
    """An unknown profile name."""


def get(profile: str | Profile | None = None) -> Profile:
    """A profile by name (None: the default). Raises ProfileError naming the
    nearest valid names."""
    if isinstance(profile, Profile):
        return profile
    name = DEFAULT_PROFILE if profile is None else str(profile).strip().lower()
    if name in PROFILES:
        return PROFILES[name]
    near = difflib.get_close_matches(name, list(PROFILES), n=1)
    hint = f" (did you mean {near[0]}?)" if near else ""
    raise ProfileError(f"unknown profile {profile!r}{hint}; profiles are: {', '.join(PROFILES)}")
