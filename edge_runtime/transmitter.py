"""Transmitter: text -> the waveform of a whole Artoo transmission.

    text --vocab.encode--> ids --framing.frame_message (packing, FEC, seq, tag)--> segments
    segment tokens --TTS (ONNX)--> 40-bin log-mel --Griffin-Lim--> token audio
    token audio --peak 0.9--> preamble.assemble (lead, chirp, guard, tokens, tail)

Every segment is its own transmission (own chirp); segments of one message
are separated by ``gap_s`` of silence. The result is float32 at 16 kHz.
"""
from __future__ import annotations

import logging
from typing import Any, Sequence

import numpy as np

from . import framing, profiles, vocab
from .config import AUDIO, FRAME, FrameConfig
from .griffinlim import vocode
from .preamble import assemble
from .seqstate import SeqStore

log = logging.getLogger(__name__)

PEAK = 0.9  # token audio is peak-normalised to this (the training channel assumes it)
# Silence between the segments of one message, as between robust's copies
# (profiles.COPY_GAP_S): each segment keeps its own lead and tail, and the
# receiver finalises one before the next one's chirp.
SEGMENT_GAP_S = 0.1

__all__ = ["Transmitter", "PEAK", "SEGMENT_GAP_S"]


def _peak_normalize(x: np.ndarray, peak: float = PEAK) -> np.ndarray:
    x = np.asarray(x, np.float32)
    m = float(np.max(np.abs(x))) if x.size else 0.0
    return (x * np.float32(peak / m)).astype(np.float32) if m > 0 else x


class Transmitter:
    """Text -> transmission audio.

    ``bundle``: anything with ``tts_mel(ids) -> (T, 40) float32`` (a
    :class:`edge_runtime.inference.ModelBundle`, or a stand-in in tests); when
    omitted the ONNX models are loaded from ``models_dir`` (or $ARTOO_MODELS,
    see :func:`edge_runtime.inference.resolve_models_dir`). The transmitter
    runs on the bundle's ``audio`` and ``frame`` settings (its manifest's:
    Griffin-Lim iterations and momentum, lead and tail silence); a stand-in
    without them gets the runtime's (edge_runtime.config). ``gl_iters``
    overrides the manifest's iteration count.

    ``profile``: the speaking rate, ``"fast"``, ``"normal"`` (default) or
    ``"robust"`` (:mod:`edge_runtime.profiles`); only one the bundle declares
    (``ModelBundle.profiles``), since receivers run the same export.

    Link layer (:mod:`edge_runtime.framing`): ``sender`` is this robot's id
    (0..63), ``fec`` the FEC level (1 light, 2 default, 3 strong; default:
    the profile's), ``key`` an
    optional :class:`edge_runtime.auth.Key` that signs every message, and
    ``seq_store`` where the per-sender sequence number lives (default: the
    state file of :mod:`edge_runtime.seqstate`, shared by every process).
    ``pack``: send a message packed (:mod:`edge_runtime.packing`) when that
    takes fewer tokens. Off by default: packed symbols read like random
    payloads, which the receiver reads worse than prose in rooms and loud
    noise (docs/frame_v2.md, "Packed long messages"); every receiver of this
    version reads both.
    """

    def __init__(self, models_dir: str | None = None, bundle: Any = None,
                 gl_iters: int | None = None, threads: int = 1, *, sender: int = 0,
                 fec: int | None = None, key: Any = None,
                 seq_store: SeqStore | None = None,
                 profile: str | profiles.Profile | None = None, pack: bool = False) -> None:
        if not 0 <= int(sender) < framing.N_DIGITS:
            raise framing.FrameError(f"sender id must be 0..63, got {sender}")
        self.profile = profiles.get(profile)
        fec = self.profile.fec if fec is None else int(fec)
        framing.correction_symbols(fec, 1)   # validates the level early
        if bundle is None:
            from .inference import ModelBundle  # lazy: onnxruntime import is slow on a Pi

            bundle = ModelBundle.load(models_dir, threads=threads, roles=("tts",))
        known = getattr(bundle, "profiles", None)
        if known is not None and self.profile.name not in known:
            # Receivers run the same export: speaking a rate its ASR never
            # learnt would put undecodable audio on the air.
            where = getattr(bundle, "models_dir", "these models")
            raise profiles.ProfileError(
                f"profile {self.profile.name}: the models in {where} decode {', '.join(known)} only; "
                f"use models that decode it (the shipped models/ and models/multirate decode every profile) "
                f"on every robot")
        self.bundle = bundle
        self.audio = getattr(bundle, "audio", AUDIO)
        self.frame = getattr(bundle, "frame", FRAME)
        self.gl_iters = self.audio.gl_iters if gl_iters is None else int(gl_iters)
        self.sample_rate = self.audio.sample_rate
        self.sender = int(sender)
        self.fec = int(fec)
        self.key = key
        self.pack = bool(pack)
        self.seq_store = seq_store if seq_store is not None else SeqStore()
        self.last_seq: int | None = None

    @property
    def air_frame(self) -> FrameConfig:
        """The frame layout this transmitter speaks: the bundle's frame with
        its profile's lead and tail silence. Whatever locates a chirp or a
        token in its audio (benchmarks, the soak) reads the layout here."""
        return self.profile.frame_on(self.frame)

    # -- building blocks ----------------------------------------------------
    def token_audio(self, seg_tokens: Sequence[int]) -> np.ndarray:
        """TTS + Griffin-Lim for one framed segment, peak-normalised to 0.9."""
        mel = np.asarray(self.bundle.tts_mel([int(t) for t in seg_tokens],
                                             length_scale=self.profile.length_scale), np.float32)
        if mel.ndim != 2 or mel.shape[1] != self.audio.n_mels:
            raise ValueError(f"TTS returned a mel of shape {mel.shape}, expected (T, {self.audio.n_mels})")
        return _peak_normalize(vocode(mel, n_iter=self.gl_iters, cfg=self.audio))

    def segment_audio(self, seg_tokens: Sequence[int]) -> np.ndarray:
        """One segment's complete transmission: lead, chirp, guard, tokens, tail."""
        return assemble(self.token_audio(seg_tokens), self.air_frame, self.audio)

    # -- whole messages -----------------------------------------------------
    def segments(self, ids: Sequence[int], to: int | None = None,
                 seq: int | None = None) -> list[list[int]]:
        """Frame payload ids. ``seq`` given: frame with it (no state touched,
        salted upward if needed); else take the next value from the store."""
        ids = [int(i) for i in ids]
        if not ids:
            raise ValueError("empty message")
        dest = framing.BROADCAST if to is None else int(to)
        if not 0 <= dest <= framing.BROADCAST:
            raise framing.FrameError(f"destination must be 0..{framing.MAX_ID} (or broadcast), got {to}")
        tag_fn = self.key.tag if self.key is not None else None

        def frame(q: int):
            f = framing.frame_message(ids, q, sender=self.sender, dest=dest, level=self.fec,
                                      tag_fn=tag_fn, max_tokens=self.profile.max_segment_tokens,
                                      pack=self.pack)
            return f.seq, f

        if seq is not None:
            f = frame(int(seq))[1]
        else:
            f = self.seq_store.reserve(self.sender, frame)
        self.last_seq = f.seq
        return f.segments

    def synthesize_ids(self, ids: Sequence[int], gap_s: float = SEGMENT_GAP_S, to: int | None = None,
                       seq: int | None = None) -> np.ndarray:
        """Payload ids (4, 6..127) -> all segments' audio, ``gap_s`` silence between them."""
        if gap_s < 0:
            raise ValueError(f"gap must be >= 0, got {gap_s}")
        segs = self.segments(ids, to=to, seq=seq)
        return self.segments_audio(segs, gap_s)

    def segments_audio(self, segs: Sequence[Sequence[int]], gap_s: float = SEGMENT_GAP_S) -> np.ndarray:
        """Every segment's transmission, ``gap_s`` of silence between segments;
        a profile with ``copies`` > 1 speaks each segment that many times,
        ``profiles.COPY_GAP_S`` apart (the receiver averages failed copies)."""
        gap = np.zeros(int(round(gap_s * self.sample_rate)), np.float32)
        copy_gap = np.zeros(int(round(profiles.COPY_GAP_S * self.sample_rate)), np.float32)
        parts: list[np.ndarray] = []
        for k, seg in enumerate(segs):
            if k:
                parts.append(gap)
            one = self.segment_audio(seg)
            for c in range(self.profile.copies):
                if c:
                    parts.append(copy_gap)
                parts.append(one)
        log.debug("%d segment(s) x %d, %.2f s", len(segs), self.profile.copies,
                  sum(len(p) for p in parts) / self.sample_rate)
        return np.concatenate(parts).astype(np.float32)

    def synthesize(self, text: str, gap_s: float = SEGMENT_GAP_S, to: int | None = None) -> np.ndarray:
        """Text -> whole transmission (float32, 16 kHz); ``to``: destination
        robot id (default broadcast). The sequence number used is
        ``self.last_seq`` afterwards.

        Raises ValueError("empty message") for text without tokens,
        :class:`edge_runtime.vocab.VocabError` (a ValueError) naming any
        character outside the vocabulary, and
        :class:`edge_runtime.framing.FrameError` for a message that is too long.
        """
        ids = self.encode(text)
        return self.synthesize_ids(ids, gap_s=gap_s, to=to)

    @staticmethod
    def encode(text: str) -> list[int]:
        """vocab.encode plus the empty-message check (what synthesize() applies)."""
        if not isinstance(text, str):
            raise TypeError(f"text must be str, got {type(text).__name__}")
        ids = vocab.encode(text)
        if not ids:
            raise ValueError("empty message")
        return ids
