"""Best CTC path constrained to emit exactly ``n`` tokens.

The receiver knows from the frame layout how many tokens a segment must hold.
The greedy CTC path sometimes drops a token (a short token read as blank) or
emits an extra one (a blank, or a boundary inside a long token, read as a
token). :func:`constrained_path` finds the single most probable frame path
whose CTC collapse has exactly ``n`` tokens, so such a deletion or insertion
becomes a substitution at a low-confidence position; the per-token ``margin``
and ``posterior`` let the Reed-Solomon decoder rank those positions as
erasures.

The DP is exact Viterbi over CTC frame paths. ``X_t[c, v]`` is the best score
of a path over frames 0..t that has emitted ``c`` tokens and is, at frame t,

* in blank, for ``v == 0``;
* inside the run of token ``c`` with label ``v``, for ``v >= 1``.

With ``lp`` the frame log-posteriors::

    X_t[c, 0] = lp[t, 0] + max_u X_{t-1}[c, u]                    # blank
    X_t[c, v] = lp[t, v] + max(X_{t-1}[c, v],                     # run goes on
                               max_{u != v} X_{t-1}[c-1, u])      # token c starts

The ``u != v`` is the CTC collapse rule: a token may follow a blank or a token
with a different label, never directly a token with the same label ("a a"
needs a blank between). For all ``v`` at once it is the best entry of row
``c-1`` except at that row's own argmax, which takes the second best, so one
argmax pair per count covers the whole label axis. Everything is vectorised
over (count, label); only frames are looped (about 16 numpy calls a frame on
(n + 1, V) float32 arrays). Backpointers: one bool per (frame, count, label)
(did the run go on?) plus the best and second-best column of every
(frame, count). With an ``allowed`` mask the DP runs on blank + the allowed
labels only, which is proportionally cheaper.

Cost: O(T * n * V) time, T * n * V bytes of backpointers (0.5 MB for
T=100, n=40, V=128).

:func:`slot_read` is the other way round: it ignores the CTC collapse and
reads one token per chip slot of a grid fixed by the chip length. The
transmitter speaks every token for exactly one chip, so token ``i`` is
centred ``i`` chips after the first; at low SNR the greedy path drops and
invents tokens (deletions shift every later symbol, which Reed-Solomon sees
as a burst of errors), but the grid keeps every symbol in its place.

numpy + stdlib only.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Alignment", "constrained_path", "greedy_runs", "log_softmax", "slot_anchor", "slot_read", "BLANK"]

BLANK = 0
_NEG = np.float32(-np.inf)


@dataclass(frozen=True)
class Alignment:
    """The best frame path with exactly ``len(tokens)`` collapsed tokens.

    ``tokens``: the collapsed labels (never blank). ``score``: total log-prob of
    the path (sum over all frames, blanks included; float32 accumulation).
    ``frames``: (n,) the frame of each token's run where its label is most
    probable. ``margin``: (n,) log-prob of the chosen label minus that of the
    best other *allowed* non-blank label at that frame (>= 0: the frame's
    favourite among labels; blank is not a competitor; ``inf`` when no other
    label is allowed). ``posterior``: (n,) probability of the chosen label at
    that frame. Low margin / low posterior marks an erasure candidate.
    """

    tokens: list[int]
    score: float
    frames: np.ndarray
    margin: np.ndarray
    posterior: np.ndarray


def log_softmax(x: np.ndarray) -> np.ndarray:
    """Log-softmax over the last axis, float32 (CTC logits -> log-posteriors)."""
    m = np.max(x, axis=-1, keepdims=True)
    z = x - m
    return (z - np.log(np.sum(np.exp(z), axis=-1, keepdims=True))).astype(np.float32, copy=False)


def constrained_path(logp: np.ndarray, n: int,
                     allowed: np.ndarray | None = None) -> Alignment | None:
    """Most probable CTC path of ``logp`` (T, V) whose collapse has exactly ``n`` tokens.

    ``allowed``: optional (V,) bool mask of labels that may be emitted; blank
    (id 0) is never emitted as a token whatever the mask says, and blank
    frames are always possible. Rows must be free of NaN; -inf entries are
    fine. Returns None if ``n < 1``, if ``logp`` is empty, or if no such path
    exists (too few frames: ``n`` tokens with ``k``
    adjacent equal labels need ``n + k`` frames; or no allowed label).
    """
    n = int(n)
    lp = np.asarray(logp)
    if lp.ndim != 2:
        raise ValueError(f"logp must be (T, V), got shape {lp.shape}")
    T, V = lp.shape
    if n < 1 or T < n or V < 2:
        return None
    full = np.array(lp, dtype=np.float32, copy=True)  # disallowed labels -> -inf
    cols = None                    # label axis of the DP -> label id, when masked
    if allowed is not None:
        mask = np.asarray(allowed, dtype=bool).reshape(-1)
        if mask.shape[0] != V:
            raise ValueError(f"allowed has {mask.shape[0]} entries, logp has {V} labels")
        keep = mask.copy()
        keep[BLANK] = True                             # blank frames always possible
        if keep.sum() < 2:
            return None
        full[:, ~keep] = _NEG
        if keep.sum() < V:         # run the DP on blank + allowed labels only
            cols = np.flatnonzero(keep)                # cols[0] == BLANK
    lab = full if cols is None else np.ascontiguousarray(full[:, cols])
    V = lab.shape[1]
    C = n + 1                                          # counts 0..n

    # -- preallocated state and backpointers ---------------------------------
    X = np.full((C, V), _NEG, np.float32)
    X[0, BLANK] = 0.0              # virtual frame -1: in blank, nothing emitted
    Xn = np.full((C, V), _NEG, np.float32)             # row 0 labels stay -inf
    E = np.empty((n, V), np.float32)   # E[c-1, v] = max_{u != v} X_{t-1}[c-1, u]
    Ef = E.reshape(-1)
    off = np.arange(C, dtype=np.intp) * V
    flat = np.empty(C, np.intp)        # flat index of each row's best entry
    flat2 = np.empty(C, np.intp)       # ... and of its runner-up
    best1 = np.empty(C, np.float32)
    best2 = np.empty(C, np.float32)
    stay = np.empty((T, n, V), bool)    # stay[t, c-1, v]: X_t[c, v] continued its run
    idx1: list[np.ndarray] = []         # idx1[t][c]: argmax_u X_{t-1}[c, u]
    idx2: list[np.ndarray] = []         # idx2[t][c]: the runner-up
    add, copyto = np.add, np.copyto
    maximum, greater_equal = np.maximum, np.greater_equal
    # fixed views, and those of the two ping-pong buffers (flat, rows 1.., blank column)
    b1_col, b2_n, flat_n = best1[:n, None], best2[:n], flat[:n]
    cur = (X, X.reshape(-1), X[1:], X[:, BLANK])
    nxt = (Xn, Xn.reshape(-1), Xn[1:], Xn[:, BLANK])

    for t in range(T):
        X, Xf, X1, _ = cur
        Y, _, Y1, Y0 = nxt
        # best and runner-up entry of every row (blank column included)
        i1 = X.argmax(axis=1)
        add(off, i1, out=flat)
        Xf.take(flat, out=best1)
        Xf[flat] = _NEG                  # hide the best, find the runner-up ...
        i2 = X.argmax(axis=1)
        add(off, i2, out=flat2)
        Xf.take(flat2, out=best2)
        Xf[flat] = best1                 # ... and put the best back
        idx1.append(i1)
        idx2.append(i2)
        # entering token c with label v: best of row c-1 except column v
        copyto(E, b1_col)
        Ef[flat_n] = b2_n
        greater_equal(X1, E, out=stay[t])
        maximum(X1, E, out=Y1)
        Y0[...] = best1
        add(Y, lab[t], out=Y)
        cur, nxt = nxt, cur
    X = cur[0]

    # -- best final state and backtrack ---------------------------------------
    v = int(X[n].argmax())
    score = float(X[n, v])
    if not np.isfinite(score):
        return None
    c = n
    labels = [0] * n
    start = [0] * n
    end = [0] * n
    for t in range(T - 1, -1, -1):
        if v == BLANK:
            v = int(idx1[t][c])          # blank or the run it follows
            continue
        k = c - 1
        if labels[k] == 0:
            labels[k] = v
            end[k] = t
        start[k] = t
        if stay[t, k, v]:
            continue
        # token c starts at frame t; at frame t-1 the path was in row c-1
        u = int(idx1[t][k])
        v = int(idx2[t][k]) if u == v else u
        c = k
    if c != 0 or v != BLANK:                           # pragma: no cover
        raise AssertionError("CTC backtrack did not reach the start")

    frames = np.empty(n, dtype=np.intp)
    for k in range(n):
        s, e = start[k], end[k]
        frames[k] = s + int(lab[s:e + 1, labels[k]].argmax())
    if cols is not None:
        labels = cols[labels].tolist()
    tok = np.asarray(labels, dtype=np.intp)
    rows = full[frames]                      # (n, V); disallowed labels at -inf
    rows[:, BLANK] = _NEG
    ar = np.arange(n)
    chosen = rows[ar, tok].copy()
    rows[ar, tok] = _NEG
    margin = (chosen - rows.max(axis=1)).astype(np.float32)
    posterior = np.exp(chosen).astype(np.float32)
    return Alignment(tokens=labels, score=score, frames=frames,
                     margin=margin, posterior=posterior)


def greedy_runs(logp: np.ndarray) -> tuple[list[int], np.ndarray, np.ndarray]:
    """Greedy CTC collapse of ``argmax(logp)``: (tokens, start frames, end frames).

    ``start[k]`` / ``end[k]`` (inclusive) delimit the frames of token k's run.
    """
    best = np.asarray(logp).argmax(axis=1)
    if best.size == 0:
        return [], np.zeros(0, np.intp), np.zeros(0, np.intp)
    change = np.flatnonzero(np.diff(best)) + 1
    starts = np.concatenate(([0], change))
    ends = np.concatenate((change - 1, [best.size - 1]))
    keep = best[starts] != BLANK
    return (best[starts][keep].tolist(), starts[keep].astype(np.intp),
            ends[keep].astype(np.intp))


# slot_read: a frame d frames off a slot's centre scores d^2 * this less,
# so a token is read from its own slot unless a neighbour's frame is far
# more certain. Chosen on -10 dB reads (2 for 1.5 frames a chip); 1 and 4
# rescued the same reads.
SLOT_SHARPNESS = 2.0
SLOT_REACH = 2          # frames either side of a slot's centre that may vote


def slot_anchor(peaks: np.ndarray, period: float, first: int = 10) -> float | None:
    """The frame of slot 0: the grid phase that puts the most of the first
    greedy token peaks on slot centres (each peak counts its distance to the
    nearest centre, capped at half a slot, so a lost or invented token
    between them shifts no later peak off the grid), taking the slot nearest
    the first peak as slot 0. None without peaks."""
    p = np.asarray(peaks, np.float64)[:first]
    if p.size == 0 or period <= 0:
        return None
    cand = p[0] + period * (np.arange(16) / 16.0 - 0.5)            # (16,) phases
    d = p[None, :] - cand[:, None]
    resid = np.abs(d - period * np.round(d / period))
    cost = np.minimum(resid, period / 2).sum(axis=1) + 1e-6 * np.abs(cand - p[0])
    return float(cand[int(np.argmin(cost))])


def slot_read(logp: np.ndarray, anchor: float, period: float,
              allowed: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """One token per chip slot: slot ``i`` is centred on frame
    ``anchor + i * period``, for i = 0, 1, ... while the centre lies inside
    ``logp`` (T, V). Returns (tokens, margins): each slot's best allowed
    non-blank label, scored by its best frame within SLOT_REACH of the centre
    less SLOT_SHARPNESS x the squared distance, and that score less the
    runner-up's (low = erase first; -inf for a slot with no frame in reach).
    Empty arrays when slot 0's centre is outside ``logp``."""
    lp = np.asarray(logp, np.float32)
    T, V = lp.shape
    if period <= 0 or T == 0 or V < 3 or not -0.5 <= anchor < T - 0.5:
        return np.zeros(0, np.intp), np.zeros(0, np.float32)
    n = int(np.floor((T - 0.5 - anchor) / period)) + 1
    centre = anchor + period * np.arange(n)
    near = np.rint(centre)[:, None].astype(np.intp) + np.arange(-SLOT_REACH, SLOT_REACH + 1)[None, :]
    inside = (near >= 0) & (near < T)
    frames = np.clip(near, 0, T - 1)
    pen = np.where(inside, -SLOT_SHARPNESS * (frames - centre[:, None]) ** 2, -np.inf).astype(np.float32)
    score = (lp[frames] + pen[:, :, None]).max(axis=1)           # (slots, V)
    score[:, BLANK] = -np.inf
    if allowed is not None:
        score[:, ~np.asarray(allowed, bool)] = -np.inf
    order = np.argsort(-score, axis=1, kind="stable")[:, :2]
    top = np.take_along_axis(score, order, axis=1)
    with np.errstate(invalid="ignore"):
        margin = np.where(np.isfinite(top[:, 0]), top[:, 0] - top[:, 1], -np.inf).astype(np.float32)
    return order[:, 0].astype(np.intp), margin
