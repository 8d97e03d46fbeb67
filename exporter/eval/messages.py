"""The evaluation messages: the same seeded sample of the corpus test split
for every system, and messages of an exact length for experiment 4."""
from __future__ import annotations

import numpy as np

from edge_runtime import vocab

_TEST: list = []  # the test split, built once per process


def message_set(n: int, seed: int) -> list[list[int]]:
    """The seeded evaluation messages: a seeded permutation of the test split
    (nested: the first n of a larger set are the smaller set)."""
    if not _TEST:
        from ..corpus import build_corpus

        _TEST.append(build_corpus()["test"])
    test = _TEST[0]
    order = np.random.default_rng([seed, 17]).permutation(len(test))
    return [test[int(j)] for j in order[: min(n, len(test))]]


def length_message(pool: list[list[int]], length: int, j: int, seed: int) -> list[int]:
    """A message of exactly `length` characters (of its text), built from test
    messages joined by spaces; a robot command is one token of 3-8 characters."""
    rng = np.random.default_rng([seed, 29, length, j])
    ids: list[int] = []
    size = 0
    while True:
        msg = pool[int(rng.integers(len(pool)))]
        for t in ([vocab.SPACE] if ids else []) + list(msg):
            w = len(vocab.TOKENS[t])
            if t == vocab.SPACE and (not ids or ids[-1] == vocab.SPACE or size + 1 >= length):
                continue
            if size + w <= length:
                ids.append(t)
                size += w
            if size == length:
                assert vocab.encode(vocab.decode(ids)) == ids
                return ids
