"""Exactly-n-token CTC alignment (edge_runtime.align)."""
from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from edge_runtime import align
from edge_runtime.align import Alignment, constrained_path, greedy_runs

V = 128


def _log_rows(probs: np.ndarray) -> np.ndarray:
    p = np.asarray(probs, dtype=np.float64)
    p = p / p.sum(axis=1, keepdims=True)
    return np.log(p).astype(np.float32)


def _peaked(rng: np.random.Generator, path: list[int], vocab: int = V,
            peak: float = 6.0) -> np.ndarray:
    """Log-softmax rows with random logits and a bump of ``peak`` on ``path[t]``."""
    logits = rng.normal(size=(len(path), vocab))
    logits[np.arange(len(path)), path] += peak
    logits -= logits.max(axis=1, keepdims=True)
    return (logits - np.log(np.exp(logits).sum(axis=1, keepdims=True))).astype(np.float32)


def _collapse(path) -> list[int]:
    out, prev = [], 0
    for p in path:
        if p != 0 and p != prev:
            out.append(int(p))
        prev = p
    return out


def _frames_from_tokens(tokens: list[int], run: int = 2, gap: int = 1) -> list[int]:
    path: list[int] = [0]
    for tk in tokens:
        path += [tk] * run + [0] * gap
    return path


def _check_fields(a: Alignment, logp: np.ndarray, n: int, allowed=None) -> None:
    assert len(a.tokens) == n and all(t != 0 for t in a.tokens)
    assert a.frames.shape == a.margin.shape == a.posterior.shape == (n,)
    assert np.all(np.diff(a.frames) > 0)
    tok = np.asarray(a.tokens)
    np.testing.assert_allclose(a.posterior, np.exp(logp[a.frames, tok]), rtol=1e-5)
    rows = logp[a.frames].astype(np.float64).copy()
    rows[:, 0] = -np.inf
    if allowed is not None:
        rows[:, ~np.asarray(allowed)] = -np.inf
    chosen = rows[np.arange(n), tok].copy()
    rows[np.arange(n), tok] = -np.inf
    np.testing.assert_allclose(a.margin, chosen - rows.max(axis=1), rtol=1e-5, atol=1e-5)


# -- agreement with the greedy path --------------------------------------------

@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n_tok=st.integers(1, 25),
       peak=st.floats(1.0, 8.0))
def test_matches_greedy_when_greedy_has_n_tokens(seed, n_tok, peak):
    rng = np.random.default_rng(seed)
    tokens = rng.integers(1, V, size=n_tok).tolist()
    path = _frames_from_tokens(tokens, run=int(rng.integers(1, 4)), gap=int(rng.integers(0, 3)))
    lp = _peaked(rng, path, peak=peak)
    greedy = _collapse(lp.argmax(axis=1))
    if not greedy:
        return
    a = constrained_path(lp, len(greedy))
    assert a is not None
    assert a.tokens == greedy
    assert a.score == pytest.approx(float(lp.max(axis=1).astype(np.float64).sum()), abs=1e-3)
    assert greedy_runs(lp)[0] == greedy
    _check_fields(a, lp, len(greedy))


def test_greedy_runs_spans():
    lp = _log_rows(np.eye(4)[[0, 1, 1, 0, 2, 3, 3, 3, 0]] + 1e-3)
    tokens, start, end = greedy_runs(lp)
    assert tokens == [1, 2, 3]
    assert start.tolist() == [1, 4, 5] and end.tolist() == [2, 4, 7]
    assert greedy_runs(np.zeros((0, 4), np.float32))[0] == []


# -- brute force on tiny cases -----------------------------------------------

def _brute(lp: np.ndarray, n: int, allowed=None):
    T, v = lp.shape
    labels = [0] + [u for u in range(1, v) if allowed is None or allowed[u]]
    best, best_tokens = -np.inf, None
    for path in itertools.product(labels, repeat=T):
        toks = _collapse(path)
        if len(toks) != n:
            continue
        s = float(lp[np.arange(T), path].astype(np.float64).sum())
        if s > best:
            best, best_tokens = s, toks
    return best, best_tokens


@settings(max_examples=80, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), T=st.integers(1, 6), v=st.sampled_from([3, 4]),
       masked=st.booleans())
def test_brute_force_tiny(seed, T, v, masked):
    rng = np.random.default_rng(seed)
    lp = _log_rows(rng.dirichlet(np.full(v, 0.7), size=T) + 1e-6)
    allowed = None
    if masked:
        allowed = rng.random(v) < 0.7
        allowed[0] = bool(rng.integers(2))          # blank in the mask has no effect
    for n in range(1, 4):
        best, toks = _brute(lp, n, allowed)
        a = constrained_path(lp, n, allowed)
        if toks is None:
            assert a is None
            continue
        assert a is not None
        assert a.score == pytest.approx(best, abs=1e-4)
        assert a.tokens == toks
        if allowed is not None:
            assert all(allowed[t] for t in a.tokens)
        _check_fields(a, lp, n, allowed)


# -- deletions and insertions ----------------------------------------------------

def _row(spec: dict[int, float], eps: float = 1e-4) -> np.ndarray:
    r = np.full(V, eps)
    for k, p in spec.items():
        r[k] = p
    return r


def test_deletion_recovered_at_lowest_margin():
    tokens = [5, 9, 12, 7, 20, 9]
    weak = 2
    rows = [_row({0: 0.95})]
    for j, tk in enumerate(tokens):
        if j == weak:   # token 12 read mostly as blank, 40 a close runner-up
            rows += [_row({0: 0.6, tk: 0.2, 40: 0.15}), _row({0: 0.8, tk: 0.1})]
        else:
            rows += [_row({tk: 0.9, 0: 0.05}), _row({tk: 0.6, 0: 0.35})]
        rows.append(_row({0: 0.95}))
    lp = _log_rows(np.array(rows))
    greedy = greedy_runs(lp)[0]
    assert greedy == tokens[:weak] + tokens[weak + 1:]
    a = constrained_path(lp, len(greedy) + 1)
    assert a is not None and a.tokens == tokens
    assert int(np.argmin(a.margin)) == weak
    assert int(np.argmin(a.posterior)) == weak
    assert a.frames[weak] == 1 + 3 * weak                 # its better frame
    assert a.margin[weak] == pytest.approx(np.log(0.2 / 0.15), abs=1e-4)


def test_insertion_removed():
    tokens = [3, 17, 17, 44, 8]
    rows = [_row({0: 0.95})]
    for j, tk in enumerate(tokens):
        rows += [_row({tk: 0.9, 0: 0.05}), _row({tk: 0.7, 0: 0.25})]
        # the blank after token 1 is read weakly as a spurious 60
        rows.append(_row({60: 0.45, 0: 0.4}) if j == 1 else _row({0: 0.95}))
    lp = _log_rows(np.array(rows))
    greedy = greedy_runs(lp)[0]
    assert greedy == [3, 17, 60, 17, 44, 8]
    a = constrained_path(lp, len(greedy) - 1)
    assert a is not None and a.tokens == tokens      # 17 17 still needs its blank
    # the dropped insertion costs log(0.45 / 0.4) relative to the greedy path
    assert a.score == pytest.approx(float(lp.max(axis=1).astype(np.float64).sum())
                                    - np.log(0.45 / 0.4), abs=1e-3)


def test_split_run_insertion():
    # "7 7 _ 7 7" greedy is "7 7"; with n=1 the blank frame must become a 7
    rows = [_row({7: 0.9})] * 2 + [_row({0: 0.5, 7: 0.45})] + [_row({7: 0.9})] * 2
    lp = _log_rows(np.array(rows))
    assert greedy_runs(lp)[0] == [7, 7]
    a = constrained_path(lp, 1)
    assert a is not None and a.tokens == [7] and a.frames[0] in (0, 1, 3, 4)


# -- the CTC collapse rule ---------------------------------------------------------

def test_same_label_needs_a_blank():
    three = np.array([[0.01, 0.98, 0.01]] * 2)
    lp = _log_rows(three)                                  # "a" on both frames
    a = constrained_path(lp, 2)
    assert a is not None and a.tokens in ([1, 2], [2, 1])  # "a a" impossible in 2 frames
    only_a = np.array([False, True, False])
    assert constrained_path(lp, 2, only_a) is None
    lp3 = _log_rows(np.array([[0.01, 0.98, 0.01], [0.3, 0.69, 0.01], [0.01, 0.98, 0.01]]))
    assert greedy_runs(lp3)[0] == [1]
    a3 = constrained_path(lp3, 2)
    assert a3 is not None and a3.tokens == [1, 1]
    assert a3.frames.tolist() == [0, 2]                    # the middle frame is the blank
    assert a3.score == pytest.approx(float(np.log(0.98) * 2 + np.log(0.3)), abs=1e-4)


def test_adjacent_different_labels_need_no_blank():
    lp = _log_rows(np.array([[0.02, 0.97, 0.01], [0.02, 0.01, 0.97]]))
    a = constrained_path(lp, 2)
    assert a is not None and a.tokens == [1, 2]


# -- impossible requests and the mask ------------------------------------------

def test_impossible_lengths():
    rng = np.random.default_rng(1)
    lp = _peaked(rng, [0, 5, 0, 6, 0])
    assert constrained_path(lp, 0) is None
    assert constrained_path(lp, -3) is None
    assert constrained_path(lp, 6) is None                 # more tokens than frames
    assert constrained_path(lp, 5) is not None
    one = np.zeros(V, bool)
    one[9] = True
    assert constrained_path(lp, 3, one) is not None        # 9 _ 9 _ 9
    assert constrained_path(lp, 4, one) is None            # would need 7 frames
    assert constrained_path(lp, 1, np.zeros(V, bool)) is None
    only_blank = np.zeros(V, bool)
    only_blank[0] = True
    assert constrained_path(lp, 1, only_blank) is None
    assert constrained_path(np.zeros((0, V), np.float32), 1) is None


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 20))
def test_mask_respected(seed, n):
    rng = np.random.default_rng(seed)
    tokens = rng.integers(1, V, size=n).tolist()
    lp = _peaked(rng, _frames_from_tokens(tokens), peak=3.0)
    allowed = rng.random(V) < 0.3
    allowed[tokens[0]] = False                             # the favourite is banned
    a = constrained_path(lp, n, allowed)
    assert a is not None
    assert all(allowed[t] for t in a.tokens)
    _check_fields(a, lp, n, allowed)
    # the mask only removes candidates: the free path is at least as good
    free = constrained_path(lp, n)
    assert free is not None and free.score >= a.score - 1e-4
    # a full mask is the same as none
    full = constrained_path(lp, n, np.ones(V, bool))
    assert full is not None and full.tokens == free.tokens
    assert full.score == pytest.approx(free.score)


def test_bad_shapes():
    with pytest.raises(ValueError):
        constrained_path(np.zeros(5, np.float32), 1)
    with pytest.raises(ValueError):
        constrained_path(np.zeros((4, V), np.float32), 1, np.ones(V - 1, bool))


def _grid_logp(tokens: list[int], period: float, lost: set[int] = frozenset(), V: int = 16) -> np.ndarray:
    """Log-posteriors of ``tokens`` spoken one per ``period`` frames: each
    token wins the frame nearest its slot centre, blank wins the rest; a
    token in ``lost`` is only the runner-up under blank (a CTC deletion)."""
    T = int(np.ceil(period * len(tokens))) + 1
    lp = np.full((T, V), -9.0, np.float32)
    lp[:, 0] = 0.0
    for i, tok in enumerate(tokens):
        t = int(round(period * i))
        if i in lost:
            lp[t, tok] = -1.0
        else:
            lp[t, 0], lp[t, tok] = -9.0, 0.0
    return lp


@pytest.mark.parametrize("period", [1.5, 3.0])
def test_slot_read_keeps_every_symbol_in_its_slot(period):
    """A token the greedy path loses (blank wins its frame) is still read from
    its slot, so the symbols after it do not shift; slot_anchor finds slot 0
    from the first peaks even when one of them is misplaced."""
    toks = [3, 4, 5, 8, 6, 7, 3, 9, 10, 11, 12, 2]
    lp = _grid_logp(toks, period, lost={4, 5})
    greedy, _, _ = align.greedy_runs(lp)
    assert len(greedy) == len(toks) - 2
    got, margin = align.slot_read(lp, 0.0, period)
    assert got[: len(toks)].tolist() == toks
    assert np.all(margin[[4, 5]] < margin[[0, 1]])       # the lost ones are the least certain
    peaks = np.round(period * np.arange(6)).astype(int)
    peaks[2] += 1
    assert align.slot_anchor(peaks, period) == pytest.approx(0.0, abs=0.5)
    assert align.slot_anchor(np.zeros(0), period) is None


def test_slot_read_edges():
    lp = _grid_logp([3, 4, 5], 1.5)
    allowed = np.zeros(16, bool)
    allowed[[4, 5]] = True
    got, _ = align.slot_read(lp, 0.0, 1.5, allowed=allowed)
    assert 3 not in got.tolist() and 0 not in got.tolist()  # never blank, never a masked label
    assert align.slot_read(lp, float(lp.shape[0]), 1.5)[0].size == 0
    assert align.slot_read(lp, -3.0, 1.5)[0].size == 0
    assert align.slot_read(lp, 0.0, 0.0)[0].size == 0
