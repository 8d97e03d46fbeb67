"""Matched detection of a frame the receiver knows is coming.

A robot waiting for an acknowledgement knows the exact frame its peer will
send: sender, destination, the acknowledged seq, and so every check symbol
(CRC, Reed-Solomon parity, tag). Decoding that frame from scratch needs the
FEC to repair every error; deciding *whether this one frame is there* needs
much less evidence. :func:`match` takes a window's CTC log-posteriors, reads
the most probable path with exactly as many tokens as the expected frame
(:func:`edge_runtime.align.constrained_path`), and accepts if

* at least ``n - max_mismatch`` of its tokens agree with the frame, and
* at least ``min_check_agree`` of the frame's check symbols agree, and
* for every rival (the same peer's ACK of any other seq: the frames that
  could be on the air and share the header) it agrees with the expected
  check symbols by ``rival_margin`` more than with the rival's.

Why this is safe. The check symbols of any *other* frame are pseudo-random
with respect to the expected one's: Reed-Solomon is MDS, so two codewords that
differ in j information symbols differ in at least ``r + 1 - j`` of the ``r``
parity positions, and the CRC and tag are hashes. A frame that is not the
expected one is accepted only if the channel turned at least
``min_check_agree`` of its check symbols (less the few that coincide by
structure, which the rival rule covers for the closest frames) into the
expected ones exactly. With ``k`` check symbols and a per-position
coincidence probability ``q`` that is at most 1/32 for this vocabulary (a
deliberate overestimate: the speakable alphabet has 121 symbols), the chance
per window is at most the binomial tail ``sum_{i >= a} C(k, i) q^i (1 - q)^(k - i)``
(:func:`false_match_bound`); for the default ACK (k = 9, a = 7) that is
1.0e-9 per window, 1.5e-8 per detection over the receiver's 15 windows
(early, final, combined and the second opinion).

numpy + stdlib only.
"""
from __future__ import annotations

from dataclasses import dataclass
from math import comb
from typing import Callable

import numpy as np

from . import align, framing, profiles
from .config import AUDIO

__all__ = ["Expected", "expected_ack", "match", "false_match_bound", "COINCIDENCE_Q"]

COINCIDENCE_Q = 1.0 / 32.0   # per-position chance that a wrong symbol reads as the expected one (bound)
RIVAL_MARGIN = 4


@dataclass(frozen=True)
class Expected:
    """One frame a receiver waits for. ``tokens``: SOS..EOS. ``checks``: bool
    mask over ``tokens`` of the check symbols (everything after header and
    payload). ``rivals``: (R, n) frames of the same length it must beat."""

    tokens: np.ndarray
    checks: np.ndarray
    rivals: np.ndarray
    level: int
    samples: int               # its tokens' duration on the air (16 kHz samples)

    @property
    def min_check_agree(self) -> int:
        k = int(self.checks.sum())
        return k - k // 4

    @property
    def max_mismatch(self) -> int:
        return len(self.tokens) // 3


def min_check_agree(n_checks: int) -> int:
    """Check symbols that must agree: all but a quarter (7 of the ACK's 9)."""
    return n_checks - n_checks // 4


def expected_ack(seq: int, *, sender: int, dest: int, level: int = framing.DEFAULT_LEVEL,
                 tag_fn: Callable[..., int] | None = None,
                 profile: profiles.Profile | str | None = None) -> Expected:
    """The ACK of ``seq`` that ``sender`` sends to ``dest`` (as
    :class:`edge_runtime.link.LinkCore` builds it), with the same sender's
    ACKs to ``dest`` of every other seq value as rivals (with a tag: the 16
    seqs either side, the only ones a stop-and-wait peer can still be
    acknowledging). ``profile``: the rate the ACK is spoken at (default normal)."""
    auth = tag_fn is not None
    mod = framing.AUTH_SEQ_MOD if auth else framing.SEQ_MOD

    def frame(s: int) -> list[int]:
        return list(framing.frame_message(framing.ack_payload(s, auth), 0, sender=sender, dest=dest,
                                          level=level, tag_fn=tag_fn).segments[0])

    tokens = frame(seq)
    n_info = 1 + framing.SINGLE_HEADER + len(framing.ack_payload(seq, auth))   # SOS + header + payload
    checks = np.zeros(len(tokens), bool)
    checks[n_info:-1] = True
    others = range(1, mod) if not auth else [d for d in range(-16, 17) if d]
    rivals = [r for r in (frame((seq + d) % mod) for d in others) if len(r) == len(tokens)]
    chip = profiles.get(profile).frames_per_token * AUDIO.hop
    return Expected(np.asarray(tokens, np.int64), checks,
                    np.asarray(rivals, np.int64).reshape(-1, len(tokens)), int(level),
                    len(tokens) * chip)


def match(logp: np.ndarray, exp: Expected, frame_samples: float) -> align.Alignment | None:
    """The alignment if the window ``logp`` (T, V), starting at the frame's
    first token, ``frame_samples`` samples a CTC frame, holds ``exp`` (see
    the module doc), else None. Only the frames the expected tokens span
    (plus one) are read: at low SNR the ASR reads the noise after a frame as
    tokens, and a path forced to n tokens over the whole window would trade
    a weak true token for them."""
    n = len(exp.tokens)
    cut = int(np.ceil(exp.samples / max(frame_samples, 1.0))) + 1
    al = align.constrained_path(logp[:cut], n)
    if al is None:
        return None
    h = np.asarray(al.tokens, np.int64)
    agree = h == exp.tokens
    if int(agree.sum()) < n - exp.max_mismatch:
        return None
    check_agree = int(agree[exp.checks].sum())
    if check_agree < exp.min_check_agree:
        return None
    if len(exp.rivals):
        rival_agree = (exp.rivals == h)
        if int(rival_agree[:, exp.checks].sum(axis=1).max()) > check_agree - RIVAL_MARGIN:
            return None
        if int(rival_agree.sum(axis=1).max()) > int(agree.sum()) - RIVAL_MARGIN:
            return None
    return al


def false_match_bound(n_checks: int,
                      windows: int = (framing.EARLY_ATTEMPTS + framing.FINAL_WINDOWS + framing.COMBINED_READS
                                   + framing.SECOND_OPINIONS),
                      q: float = COINCIDENCE_Q) -> float:
    """Design bound on a wrong frame accepted as the expected one per
    detection: ``windows`` tries, each at most sum_{k >= a} C(n, k) q^k."""
    a = min_check_agree(n_checks)
    per = sum(comb(n_checks, k) * q**k * (1 - q) ** (n_checks - k) for k in range(a, n_checks + 1))
    return windows * per

