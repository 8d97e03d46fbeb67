"""CRC-aided list decoding of CTC posteriors.

When the greedy CTC path of a window fails its segment checks, the receiver
does not give up at once: the errors that remain after a good ASR are mostly
one or two frames where the best and second-best labels were close (a token
read as its neighbour, a short token dropped to blank or a blank read as a
token). :func:`flipped_paths` yields the greedy path with the ``k <= max_flips``
lowest-margin frames switched to their runner-up, most probable first, and the
receiver keeps the first candidate whose span passes framing.parse_segment.

Why this is safe: a candidate is delivered only if it passes the same checks
as any greedy decode (structure, header ranges and the CRC-16, 18 bits with the
two zero top bits). A wrong candidate passes with probability about 2^-18, so
the search adds at most ``max_candidates(pool, max_flips) * 2^-18`` wrong-valid
segments per failed window: 55 candidates -> 2.1e-4 for the defaults. The
candidates are distinct collapsed token strings, so that bound counts what is
actually checked.
"""
from __future__ import annotations

import itertools
from math import comb
from typing import Iterator

import numpy as np

from .vocab import ctc_greedy

__all__ = ["flipped_paths", "max_candidates", "POOL", "MAX_FLIPS"]

POOL = 10        # the lowest-margin frames considered
MAX_FLIPS = 2    # at most this many of them switched at once


def max_candidates(pool: int = POOL, max_flips: int = MAX_FLIPS) -> int:
    """Upper bound on the candidate paths :func:`flipped_paths` yields."""
    return sum(comb(pool, k) for k in range(1, max_flips + 1))


def flipped_paths(logp: np.ndarray, pool: int = POOL,
                  max_flips: int = MAX_FLIPS) -> Iterator[np.ndarray]:
    """Frame label paths near the greedy one, in order of increasing cost.

    ``logp``: (frames, vocab) log-posteriors. The cost of a candidate is the sum
    of the (best - second best) log-posterior margins of the frames it flips,
    i.e. how much less probable the path is than the greedy one. Paths whose
    CTC collapse equals the greedy one's, or an earlier candidate's, are
    skipped. The greedy path itself is not yielded.
    """
    lp = np.asarray(logp, dtype=np.float32)
    if lp.ndim != 2 or lp.shape[0] == 0 or lp.shape[1] < 2:
        return
    rows = np.arange(lp.shape[0])
    best = lp.argmax(axis=1)
    runner = lp.copy()
    runner[rows, best] = -np.inf
    second = runner.argmax(axis=1)
    margin = lp[rows, best] - lp[rows, second]
    frames = np.argsort(margin, kind="stable")[: max(0, int(pool))]
    combos = [(float(margin[list(c)].sum()), c)
              for k in range(1, int(max_flips) + 1)
              for c in itertools.combinations(frames.tolist(), k)]
    combos.sort(key=lambda kc: kc[0])
    seen = {tuple(ctc_greedy(best))}
    for _, c in combos:
        path = best.copy()
        path[list(c)] = second[list(c)]
        key = tuple(ctc_greedy(path))
        if key in seen:
            continue
        seen.add(key)
        yield path
