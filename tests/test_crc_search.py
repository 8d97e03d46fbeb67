"""CRC-aided list decoding (edge_runtime.crc_search) and the receiver's use of it."""
from __future__ import annotations

import numpy as np
import pytest

from edge_runtime import crc_search, framing, vocab
from edge_runtime.receiver import Receiver

from test_runtime import PSBundle, feed_all, silence  # noqa: F401  (fixtures' helpers)


def _posteriors(tokens: list[int], wrong_at: int | None = None, wrong: int | None = None,
                margin: float = 0.5) -> np.ndarray:
    """Two frames per token (token, blank), as log-probs. With ``wrong_at``,
    that token's frame prefers ``wrong`` over the true token by ``margin``."""
    lp = np.full((2 * len(tokens), vocab.VOCAB_SIZE), -30.0, np.float32)
    lp[:, vocab.BLANK] = 0.0
    for j, t in enumerate(tokens):
        lp[2 * j] = -30.0
        lp[2 * j, t] = 0.0
        if j == wrong_at:
            lp[2 * j, wrong] = 0.0
            lp[2 * j, t] = -margin
    return lp


def test_candidates_are_distinct_bounded_and_exclude_greedy():
    rng = np.random.default_rng(0)
    lp = rng.normal(size=(60, vocab.VOCAB_SIZE)).astype(np.float32)
    greedy = tuple(vocab.ctc_greedy(lp.argmax(1)))
    seen = [tuple(vocab.ctc_greedy(p)) for p in crc_search.flipped_paths(lp)]
    assert 0 < len(seen) <= crc_search.max_candidates() == 55
    assert len(set(seen)) == len(seen) and greedy not in seen


def test_candidates_come_cheapest_first():
    tokens = framing.encode_message(vocab.encode("go left"), 5)[0]
    lp = _posteriors(tokens)
    lp[4, :] = -30.0
    lp[4, vocab.BLANK], lp[4, 40] = 0.0, -0.1      # a near-tie on one frame
    first = next(crc_search.flipped_paths(lp))
    assert first[4] == 40 and (first != lp.argmax(1)).sum() == 1


def test_one_near_miss_substitution_is_found():
    tokens = framing.encode_message(vocab.encode("<STOP> go"), 9)[0]
    crc_pos = len(tokens) - 2
    wrong = framing.digit((tokens[crc_pos] - framing.DIGIT_BASE + 1) % 64)
    lp = _posteriors(tokens, wrong_at=crc_pos, wrong=wrong)
    assert framing.parse_segment(vocab.ctc_greedy(lp.argmax(1))) is None
    hits = [framing.parse_segment(vocab.ctc_greedy(p)) for p in crc_search.flipped_paths(lp)]
    hits = [h for h in hits if h is not None]
    assert hits and vocab.decode(hits[0].payload) == "<STOP> go"


def test_empty_or_degenerate_input_yields_nothing():
    assert list(crc_search.flipped_paths(np.zeros((0, vocab.VOCAB_SIZE)))) == []
    assert list(crc_search.flipped_paths(np.zeros((5, 1)))) == []


class _NearMissASR(PSBundle):
    """Hears 'fake' with its last CRC digit wrong, the right one a close second
    (margin 0.5); ``margin`` large makes it a confident error instead."""

    def __init__(self, margin: float = 0.5) -> None:
        super().__init__()
        self.margin = margin

    def asr_logits(self, mel):
        self.asr_calls += 1
        toks = framing.encode_message(vocab.encode("fake"), 3)[0]
        k = len(toks) - 2
        wrong = framing.digit((toks[k] - framing.DIGIT_BASE + 1) % 64)
        return _posteriors(toks, wrong_at=k, wrong=wrong, margin=self.margin)


@pytest.mark.parametrize("recover", [True, False])
def test_receiver_recovers_a_near_miss_only_when_enabled(recover):
    from edge_runtime.transmitter import Transmitter

    wav = np.concatenate([silence(0.3), Transmitter(bundle=PSBundle()).synthesize("hello"), silence(0.3)])
    rx = Receiver(bundle=_NearMissASR(), recover=recover)
    msgs = feed_all(rx, wav)
    assert [(m.valid, m.text) for m in msgs] == [(recover, "fake")]
    assert rx.stats["recovered"] == int(recover)


def test_confident_error_stays_invalid():
    from edge_runtime.transmitter import Transmitter

    wav = np.concatenate([silence(0.3), Transmitter(bundle=PSBundle()).synthesize("hello"), silence(0.3)])
    rx = Receiver(bundle=_NearMissASR(margin=30.0))
    msgs = feed_all(rx, wav)
    # the runner-up of a margin-30 frame is not the true digit: nothing passes
    assert [(m.valid, m.text) for m in msgs] == [(False, "fake")]
    assert rx.stats["recovered"] == 0
