"""Reed-Solomon codec over GF(2^7) with errors-and-erasures decoding (numpy + stdlib).

Token ids 0..127 *are* the field elements, so a token stream can be protected
without any symbol mapping. The field is GF(2)[x] / (x^7 + x^3 + 1) and
alpha = 2 is primitive; the code is narrow-sense (first consecutive root
fcr = 1): g(x) = prod_{i=1..nparity} (x - alpha^i).

Position convention: ``word[0]`` is the highest-degree coefficient, i.e. the
first transmitted symbol, so a word of length n is r(x) = sum_p word[p]
x^(n-1-p) and position p has locator X_p = alpha^(n-1-p). Systematic layout:
``encode(msg)`` is ``msg + parity``. Any n <= 127 is allowed (shortened code);
the decoder only ever places errors inside the n positions.

``decode`` is a bounded-distance decoder: it accepts only if
2*n_errors + n_erasures <= max_radius, and every answer it returns is a
codeword (syndromes re-checked), so a failure is ``None``, never garbage.
"""
from __future__ import annotations

from functools import lru_cache
from operator import index
from typing import Sequence

import numpy as np

__all__ = ["PRIM_POLY", "FIELD", "gf_mul", "generator_poly", "encode", "syndromes", "decode"]

PRIM_POLY = 0x89  # x^7 + x^3 + 1, alpha = 2 is primitive
FIELD = 128
_ORDER = FIELD - 1  # multiplicative group order; also the longest code length


def _build_tables() -> tuple[np.ndarray, np.ndarray]:
    exp = np.zeros(2 * _ORDER, np.int64)  # doubled, so exp[la + lb] needs no "% 127"
    log = np.zeros(FIELD, np.int64)  # log[0] is a dummy; callers mask zeros
    x = 1
    for i in range(_ORDER):
        exp[i] = exp[i + _ORDER] = x
        log[x] = i
        x <<= 1
        if x & FIELD:
            x ^= PRIM_POLY
    assert x == 1 and len(set(exp[:_ORDER].tolist())) == _ORDER, "alpha is not primitive"
    return exp, log


EXP, LOG = _build_tables()
# Python-list copies: scalar indexing of lists is ~5x faster than of numpy arrays,
# which matters in the (short) scalar loops of Berlekamp-Massey and Forney.
_EXP: list[int] = EXP.tolist()
_LOG: list[int] = LOG.tolist()


def _mul(a: int, b: int) -> int:
    return _EXP[_LOG[a] + _LOG[b]] if a and b else 0


def _div(a: int, b: int) -> int:  # b != 0 is the caller's duty
    return _EXP[_LOG[a] - _LOG[b] + _ORDER] if a else 0


def gf_mul(a: int, b: int) -> int:
    """Product in GF(2^7); a, b in 0..127 (ValueError otherwise)."""
    if not (0 <= a < FIELD and 0 <= b < FIELD):
        raise ValueError(f"field elements must be 0..{FIELD - 1}, got {a}, {b}")
    return _mul(a, b)


def _poly_eval(p: Sequence[int], x: int) -> int:
    """p given low-degree first; Horner."""
    y = 0
    for c in reversed(p):
        y = _mul(y, x) ^ c
    return y


def _poly_mul(p: Sequence[int], q: Sequence[int]) -> list[int]:
    if len(p) < 3 or len(q) < 3:     # the erasure locator's (1 + X x) factors
        out = [0] * (len(p) + len(q) - 1)
        for i, a in enumerate(p):
            if a:
                la = _LOG[a]
                for j, b in enumerate(q):
                    if b:
                        out[i + j] ^= _EXP[la + _LOG[b]]
        return out
    # Larger products (Forney syndromes, Omega): the outer product in the log
    # domain, then XOR-accumulated one shifted row at a time.
    pa, qa = np.asarray(p, np.int64), np.asarray(q, np.int64)
    m = EXP[LOG[pa][:, None] + LOG[qa][None, :]]
    m[pa == 0, :] = 0
    m[:, qa == 0] = 0
    out = np.zeros(len(p) + len(q) - 1, np.int64)
    nq = len(q)
    for i in range(len(p)):
        out[i : i + nq] ^= m[i]
    return out.tolist()


def _check_nparity(nparity: int) -> int:
    nparity = index(nparity)
    if not 1 <= nparity < _ORDER:
        raise ValueError(f"nparity must be 1..{_ORDER - 1}, got {nparity}")
    return nparity


def _symbols(word: Sequence[int]) -> list[int]:
    """Validated copy as plain ints (numpy ints accepted)."""
    try:
        w = [index(s) for s in word]
    except TypeError as exc:
        raise ValueError(f"symbols must be integers: {exc}") from None
    if any(not 0 <= s < FIELD for s in w):
        raise ValueError(f"symbols must be 0..{FIELD - 1}")
    if len(w) > _ORDER:
        raise ValueError(f"word length {len(w)} > {_ORDER}")
    return w


@lru_cache(maxsize=None)
def generator_poly(nparity: int, fcr: int = 1) -> tuple[int, ...]:
    """g(x) = prod_{i=fcr..fcr+nparity-1} (x - alpha^i), highest degree first
    (monic). Codes with disjoint root ranges are not nested: a codeword of
    one is a codeword of another only by chance (p = 128^-nparity)."""
    g = [1]  # low-degree first while building
    for i in range(fcr, fcr + _check_nparity(nparity)):
        g = _poly_mul(g, [_EXP[i % _ORDER], 1])
    return tuple(reversed(g))


def encode(msg: Sequence[int], nparity: int, fcr: int = 1) -> list[int]:
    """Systematic encoding: ``list(msg) + parity`` with parity = msg(x) x^nparity mod g(x).

    len(msg) + nparity <= 127 (shorter lengths are the shortened code).
    """
    nparity = _check_nparity(nparity)
    m = _symbols(msg)
    if len(m) + nparity > _ORDER:
        raise ValueError(f"len(msg) + nparity = {len(m) + nparity} > {_ORDER}")
    taps = [(j, _LOG[c]) for j, c in enumerate(generator_poly(nparity, int(fcr))[1:]) if c]
    reg = [0] * nparity  # LFSR division: reg holds the running remainder, high first
    for s in m:
        fb = s ^ reg[0]
        reg = reg[1:] + [0]
        if fb:
            lf = _LOG[fb]
            for j, lg in taps:
                reg[j] ^= _EXP[lf + lg]
    return m + reg


@lru_cache(maxsize=512)
def _syndrome_exponents(n: int, nparity: int, fcr: int = 1) -> np.ndarray:
    """(nparity, n) table of j * (n-1-p) mod 127, j = fcr..fcr+nparity-1."""
    j = np.arange(fcr, fcr + nparity)[:, None]
    k = np.arange(n - 1, -1, -1)[None, :]
    return (j * k) % _ORDER


def _syndromes(w: Sequence[int], nparity: int, fcr: int = 1) -> np.ndarray:
    r = np.asarray(w, np.int64)
    if r.size == 0:
        return np.zeros(nparity, np.int64)
    terms = EXP[_syndrome_exponents(r.size, nparity, fcr) + LOG[r]]  # r_p * alpha^(j k_p)
    terms[:, r == 0] = 0
    return np.bitwise_xor.reduce(terms, axis=1)


def syndromes(word: Sequence[int], nparity: int, fcr: int = 1) -> np.ndarray:
    """S_j = r(alpha^j), j = fcr..fcr+nparity-1 (int64 array); all zero iff
    ``word`` is a codeword."""
    nparity = _check_nparity(nparity)
    return _syndromes(_symbols(word), nparity, int(fcr) % _ORDER)


def _berlekamp_massey(s: Sequence[int]) -> tuple[list[int], int]:
    """Shortest LFSR (connection poly C, low first, C[0] = 1; length L) generating s."""
    c, b, ln, m, bd = [1], [1], 0, 1, 1
    for i, si in enumerate(s):
        d = si
        for k in range(1, min(ln, len(c) - 1) + 1):
            d ^= _mul(c[k], s[i - k])
        if d == 0:
            m += 1
            continue
        coef = _div(d, bd)
        t = c + [0] * max(0, len(b) + m - len(c))
        for k, bk in enumerate(b):
            t[k + m] ^= _mul(coef, bk)
        if 2 * ln <= i:
            b, ln, bd, m = c, i + 1 - ln, d, 1
        else:
            m += 1
        c = t
    while len(c) > 1 and c[-1] == 0:
        c.pop()
    return c, ln


def decode(word: Sequence[int], nparity: int, erasures: Sequence[int] = (),
           max_radius: int | None = None, fcr: int = 1) -> tuple[list[int], int, int] | None:
    """Errors-and-erasures bounded-distance decoding.

    Returns (corrected codeword, n_errors, n_erasures) if a codeword lies within
    2*n_errors + n_erasures <= max_radius (default nparity) of ``word``, else
    None. Erased positions' received values are ignored. A smaller max_radius
    trades correction power for a lower false-accept rate on garbage input.
    ValueError only for bad arguments (symbols, positions, radius, lengths).
    """
    nparity = _check_nparity(nparity)
    w = _symbols(word)
    n = len(w)
    if n < nparity:
        raise ValueError(f"word length {n} < nparity {nparity}")
    radius = nparity if max_radius is None else index(max_radius)
    if not 0 <= radius <= nparity:
        raise ValueError(f"max_radius must be 0..{nparity}, got {max_radius}")
    eras = [index(p) for p in erasures]
    if len(set(eras)) != len(eras) or any(not 0 <= p < n for p in eras):
        raise ValueError(f"erasures must be distinct positions in 0..{n - 1}")
    rho = len(eras)
    if rho > radius:
        return None
    for p in eras:
        w[p] = 0  # ignore the received value; Forney then yields the true symbol
    fcr = int(fcr) % _ORDER
    synd = _syndromes(w, nparity, fcr).tolist()
    if not any(synd):
        return w, 0, rho

    # Erasure locator Gamma(x) = prod (1 + X_p x); Forney syndromes T = Gamma S mod x^nparity.
    gamma = [1]
    for p in eras:
        gamma = _poly_mul(gamma, [1, _EXP[n - 1 - p]])
    fsyn = _poly_mul(gamma, synd)[:nparity]
    # The error locator sigma is the shortest LFSR generating T_rho .. T_{nparity-1}.
    sigma, nu = _berlekamp_massey(fsyn[rho:])
    if len(sigma) - 1 != nu or 2 * nu + rho > radius:
        return None

    # Chien search over the word's own positions only: sigma(X_p^-1) == 0.
    k = np.arange(n - 1, -1, -1)
    vals = np.zeros(n, np.int64)
    for i, c in enumerate(sigma):
        if c:
            vals ^= EXP[(_LOG[c] - i * k) % _ORDER]
    errs = np.flatnonzero(vals == 0).tolist()
    if len(errs) != nu or set(errs) & set(eras):
        return None  # roots outside the (shortened) word, repeated, or on an erasure

    # Forney: e_p = X^(1-fcr) Omega(X^-1) / Psi'(X^-1), Psi = sigma * Gamma, Omega = S Psi mod x^nparity.
    psi = _poly_mul(sigma, gamma)
    omega = _poly_mul(synd, psi)[:nparity]
    dpsi = [c if i % 2 == 0 else 0 for i, c in enumerate(psi[1:])]  # formal derivative, char 2
    for p in errs + eras:
        xinv = _EXP[(_ORDER - (n - 1 - p)) % _ORDER]
        den = _poly_eval(dpsi, xinv)
        if den == 0:
            return None
        mag = _div(_poly_eval(omega, xinv), den)
        if fcr != 1 and mag:
            mag = _EXP[(_LOG[mag] + (1 - fcr) * (n - 1 - p)) % _ORDER]
        w[p] ^= mag
    if any(_syndromes(w, nparity, fcr).tolist()):
        return None
    return w, nu, rho
