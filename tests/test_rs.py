"""Reed-Solomon over GF(2^7) (edge_runtime.rs): encoding, errors-and-erasures
decoding inside the radius, safe failure beyond it, and the false-accept rate
on random words against the exact ball-volume fraction."""
from __future__ import annotations

from math import comb

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from edge_runtime import rs


def _is_codeword(word: list[int], nparity: int) -> bool:
    return not np.any(rs.syndromes(word, nparity))


def test_field_basics():
    assert rs.gf_mul(64, 2) == 0x09  # x^6 * x = x^7 = x^3 + 1
    assert rs.gf_mul(0, 77) == 0 and rs.gf_mul(1, 77) == 77
    x, seen = 1, set()
    for _ in range(127):  # alpha = 2 generates all 127 nonzero elements
        seen.add(x)
        x = rs.gf_mul(x, 2)
    assert x == 1 and len(seen) == 127
    for a in range(1, 128):
        assert any(rs.gf_mul(a, b) == 1 for b in range(1, 128))
    with pytest.raises(ValueError):
        rs.gf_mul(128, 1)


def test_generator_known_answer():
    # (x - a)(x - a^2) = x^2 + (a + a^2) x + a^3 with a = 2 (no reduction needed): 1, 6, 8
    a, a2, a3 = 2, 4, 8
    expected = (1, a ^ a2, a3)
    assert rs.generator_poly(2) == expected == (1, 6, 8)
    assert rs.encode([1], 2) == [1, 6, 8]  # x^2 mod g(x) = 6x + 8, so the codeword is g itself
    assert rs.encode([0, 0, 0], 4) == [0] * 7


@given(st.integers(1, 16), st.data())
def test_encode_gives_codeword(nparity, data):
    msg = data.draw(st.lists(st.integers(0, 127), max_size=127 - nparity))
    c = rs.encode(msg, nparity)
    assert c[: len(msg)] == msg and len(c) == len(msg) + nparity
    assert _is_codeword(c, nparity)
    assert rs.decode(c, nparity) == (c, 0, 0)


@st.composite
def _corrupted(draw, beyond: bool = False):
    """(codeword, received, erasures, nparity, radius, n_errors) with 2t + e <= radius
    (or > radius when ``beyond``)."""
    nparity = draw(st.integers(2, 16))
    k = draw(st.integers(0, min(60, 127 - nparity)))
    n = k + nparity
    radius = draw(st.integers(0 if beyond else 1, nparity))
    c = rs.encode(draw(st.lists(st.integers(0, 127), min_size=k, max_size=k)), nparity)
    if beyond:
        e = draw(st.integers(0, min(n, radius + 3)))
        t_min = max(0, (radius - e) // 2 + 1)
        if t_min > n - e:
            e, t_min = n, 0
        t = draw(st.integers(t_min, max(t_min, min(n - e, t_min + 3))))
        assume(2 * t + e > radius)      # a word shorter than the radius cannot be beyond it
    else:
        e = draw(st.integers(0, radius))
        t = draw(st.integers(0, (radius - e) // 2))
    pos = draw(st.permutations(range(n)))[: t + e]
    errs, eras = pos[:t], pos[t:]
    r = list(c)
    for p in errs:
        r[p] ^= draw(st.integers(1, 127))
    for p in eras:
        r[p] = draw(st.integers(0, 127))
    return c, r, eras, nparity, radius, t


@settings(max_examples=300)
@given(_corrupted())
def test_corrects_within_radius(case):
    c, r, eras, nparity, radius, t = case
    assert rs.decode(r, nparity, eras, max_radius=radius) == (c, t, len(eras))
    if radius == nparity:
        assert rs.decode(r, nparity, eras) == (c, t, len(eras))


@settings(max_examples=300)
@given(_corrupted(beyond=True))
def test_beyond_radius_never_returns_a_non_codeword(case):
    c, r, eras, nparity, radius, t = case
    out = rs.decode(r, nparity, eras, max_radius=radius)
    if out is None:
        return
    word, n_err, n_eras = out
    assert word != c and n_eras == len(eras) and 2 * n_err + n_eras <= radius
    assert _is_codeword(word, nparity)
    diff = [p for p in range(len(r)) if p not in eras and word[p] != r[p]]
    assert len(diff) == n_err


def _accept_rate(n: int, nparity: int, radius: int, n_eras: int, trials: int, seed: int) -> float:
    rng = np.random.default_rng(seed)
    words = rng.integers(0, 128, size=(trials, n)).tolist()
    eras = list(range(0, 2 * n_eras, 2))  # spread out, fixed
    hits = 0
    for w in words:
        out = rs.decode(w, nparity, eras, max_radius=radius)
        if out is not None:
            assert _is_codeword(out[0], nparity)
            hits += 1
    return hits / trials


def _ball_fraction(n: int, nparity: int, radius: int, n_eras: int) -> float:
    """Exact: the code punctured at the erasures is MDS with nparity - e checks, and
    the decoder accepts iff the rest lies within (radius - e) // 2 of it."""
    t = (radius - n_eras) // 2
    ball = sum(comb(n - n_eras, i) * 127**i for i in range(t + 1))
    return ball / 128 ** (nparity - n_eras)


@pytest.mark.parametrize("n, nparity, radius, n_eras, trials", [
    (20, 4, 4, 0, 6000),   # t = 2: ~1.1e-2
    (20, 3, 2, 0, 20000),  # t = 1 with a radius below nparity: ~1.2e-3
    (20, 4, 4, 2, 3000),   # t = 1 after 2 erasures: ~1.4e-1
    (20, 5, 5, 1, 6000),   # t = 2 after 1 erasure: ~1.0e-2
])
def test_random_word_accept_rate_matches_ball_volume(n, nparity, radius, n_eras, trials):
    rate = _accept_rate(n, nparity, radius, n_eras, trials, seed=nparity * 10 + n_eras)
    theory = _ball_fraction(n, nparity, radius, n_eras)
    assert theory / 2 <= rate <= theory * 2, (rate, theory)


def test_bad_arguments_raise_value_error():
    c = rs.encode(list(range(10)), 4)
    for eras in ([-1], [14], [3, 3]):
        with pytest.raises(ValueError):
            rs.decode(c, 4, eras)
    for bad in ([128] + c[1:], [-1] + c[1:], [1.5] + c[1:]):
        with pytest.raises(ValueError):
            rs.decode(bad, 4)
        with pytest.raises(ValueError):
            rs.encode(bad, 4)
    for radius in (-1, 5):
        with pytest.raises(ValueError):
            rs.decode(c, 4, max_radius=radius)
    for nparity in (0, 127):
        with pytest.raises(ValueError):
            rs.encode([1, 2], nparity)
    with pytest.raises(ValueError):
        rs.encode([0] * 120, 8)  # 128 > 127
    with pytest.raises(ValueError):
        rs.decode([0] * 3, 4)  # shorter than the parity


def test_too_many_erasures_is_none():
    c = rs.encode(list(range(10)), 4)
    assert rs.decode(c, 4, [0, 1, 2, 3, 4]) is None
    assert rs.decode(c, 4, [0, 1, 2], max_radius=2) is None
    assert rs.decode(c, 4, [0, 1, 2, 3]) == (c, 0, 4)


@settings(max_examples=300)
@given(st.integers(1, 16), st.data())
def test_arbitrary_words_never_crash(nparity, data):
    word = data.draw(st.lists(st.integers(0, 127), min_size=nparity, max_size=127))
    eras = data.draw(st.lists(st.integers(0, len(word) - 1), unique=True, max_size=nparity + 2))
    radius = data.draw(st.none() | st.integers(0, nparity))
    out = rs.decode(word, nparity, eras, max_radius=radius)
    if out is not None:
        fixed, n_err, n_eras = out
        assert len(fixed) == len(word) and _is_codeword(fixed, nparity)
        assert n_eras == len(eras) and 2 * n_err + n_eras <= (nparity if radius is None else radius)


def test_matches_brute_force_nearest_codeword():
    """A tiny code (n=5, k=2) small enough to list: decode accepts exactly when some
    codeword c has 2*d(c, r) + e <= radius off the erasures, and then returns it."""
    n, nparity = 5, 3
    cws = np.array([rs.encode([a, b], nparity) for a in range(128) for b in range(128)])
    rng = np.random.default_rng(7)
    for trial in range(400):
        w = cws[rng.integers(len(cws))].copy() if trial % 2 else rng.integers(0, 128, n)
        for p in rng.choice(n, rng.integers(0, 3), replace=False):
            w[p] ^= rng.integers(1, 128)
        e = int(rng.integers(0, nparity + 1))
        eras = sorted(rng.choice(n, e, replace=False).tolist())
        radius = int(rng.integers(0, nparity + 1))
        keep = np.ones(n, bool)
        keep[eras] = False
        dist = (cws[:, keep] != w[keep]).sum(axis=1)
        near = np.flatnonzero(2 * dist + e <= radius)
        out = rs.decode(w.tolist(), nparity, eras, max_radius=radius)
        if len(near) == 0:
            assert out is None
        else:
            assert out == (cws[near[0]].tolist(), int(dist[near[0]]), e)
