"""Matched detection of an expected frame (edge_runtime.expect) and its use
by the receiver: an ACK with more errors than the FEC repairs is heard by
the robot that waits for it, and by nobody else."""
from __future__ import annotations

import numpy as np
import pytest

from edge_runtime import expect, framing, vocab
from edge_runtime.receiver import Receiver
from edge_runtime.seqstate import SeqStore
from edge_runtime.transmitter import Transmitter
from helpers import PSBundle, feed_all, silence

V = vocab.VOCAB_SIZE


def logp_of(tokens, frames_per_token: int = 2, tail: int = 6) -> np.ndarray:
    """Confident CTC log-posteriors: each token on one frame, then blanks."""
    T = len(tokens) * frames_per_token + tail
    lp = np.full((T, V), -20.0, np.float32)
    lp[:, vocab.BLANK] = 0.0
    for i, t in enumerate(tokens):
        lp[i * frames_per_token] = -20.0
        lp[i * frames_per_token, t] = 0.0
    return lp


def other(t: int) -> int:
    """A speakable symbol other than ``t``."""
    return next(s for s in framing.SPEAKABLE if s != t)


@pytest.fixture(scope="module")
def ack5() -> expect.Expected:
    return expect.expected_ack(5, sender=3, dest=1)


def frame_samples(exp: expect.Expected) -> float:
    # logp_of gives every token 2 CTC frames
    return exp.samples / (2 * len(exp.tokens))


def test_expected_ack_is_the_frame_link_core_sends(ack5):
    sent = framing.frame_message(framing.ack_payload(5), 0, sender=3, dest=1).segments[0]
    assert ack5.tokens.tolist() == list(sent)
    seg = framing.decode_word(list(sent[1:-1]), ack5.level)
    assert seg is not None and framing.parse_ack(seg.payload) == 5
    # every rival is the same peer's ACK of another seq, and differs in its checks
    assert len(ack5.rivals) == framing.SEQ_MOD - 1
    assert all((r[ack5.checks] != ack5.tokens[ack5.checks]).sum() >= 7 for r in ack5.rivals)


def test_match_tolerates_a_few_errors_and_refuses_more(ack5):
    c = ack5.tokens.tolist()
    checks = np.flatnonzero(ack5.checks)
    fl = frame_samples(ack5)
    assert expect.match(logp_of(c), ack5, fl) is not None
    n_tol = int(ack5.checks.sum()) - ack5.min_check_agree
    w = list(c)
    for i in checks[:n_tol]:
        w[i] = other(w[i])
    w[2] = other(w[2])                                 # a header symbol too
    assert expect.match(logp_of(w), ack5, fl) is not None
    w[checks[n_tol]] = other(w[checks[n_tol]])         # one check symbol more
    assert expect.match(logp_of(w), ack5, fl) is None


def test_match_refuses_rivals_and_other_frames(ack5):
    fl = frame_samples(ack5)
    for s in range(framing.SEQ_MOD):
        f = expect.expected_ack(s, sender=3, dest=1)
        assert (expect.match(logp_of(f.tokens.tolist()), ack5, fl) is not None) == (s == 5)
    for dest, sender in ((2, 3), (1, 4)):            # an ACK of seq 5 to someone else, or from someone else
        f = expect.expected_ack(5, sender=sender, dest=dest)
        assert expect.match(logp_of(f.tokens.tolist()), ack5, fl) is None
    data = framing.frame_message(vocab.encode("<STOP> go"), 5, sender=3, dest=1).segments[0]
    assert expect.match(logp_of(list(data)), ack5, fl) is None
    rng = np.random.default_rng(0)
    lp = np.log(rng.dirichlet(np.ones(V) * 0.1, size=60)).astype(np.float32)
    assert expect.match(lp, ack5, fl) is None


def test_match_ignores_noise_read_after_the_frame(ack5):
    # at low SNR the ASR reads the noise after a frame as tokens; a path forced
    # to n tokens over the whole window would drop a weak true token for them
    c = ack5.tokens.tolist()
    # the frame, its tail (blank), then noise read as tokens
    lp = np.concatenate([logp_of(c, tail=3), logp_of([other(3)] * 10, tail=0)])
    lp[4 * 2, c[4]] = -1.0     # a weak (but still the best) <ACK>
    assert expect.match(lp, ack5, frame_samples(ack5)) is not None


def test_false_match_bound_is_small():
    assert expect.false_match_bound(9) < 2e-8
    assert expect.false_match_bound(9) > 0


class Corrupting(PSBundle):
    """PSBundle whose ASR misreads the token slots in ``flips``."""

    def __init__(self, flips: set[int]) -> None:
        super().__init__()
        self.flips = set(flips)

    def asr_logits(self, mel: np.ndarray) -> np.ndarray:
        out = super().asr_logits(mel)
        for j in self.flips:
            if 2 * j < len(out) and out[2 * j].argmax() != vocab.BLANK:
                t = int(out[2 * j].argmax())
                out[2 * j] = -30.0
                out[2 * j, other(t)] = 0.0
        return out


def test_receiver_hears_an_expected_ack_the_fec_cannot_repair():
    exp = expect.expected_ack(5, sender=3, dest=1)
    checks = np.flatnonzero(exp.checks)
    flips = {2, int(checks[0]), int(checks[3])}      # 3 errors: beyond level 2's repair
    bundle = Corrupting(flips)
    tx = Transmitter(bundle=bundle, sender=3, seq_store=SeqStore(persist=False))
    wav = np.concatenate([silence(0.5), tx.synthesize_ids(framing.ack_payload(5), to=1, seq=0),
                          silence(1.5)])

    def heard(expected: expect.Expected | None):
        rx = Receiver(bundle=bundle, my_id=1)
        if expected is not None:
            rx.expect("ack", expected)
        msgs = feed_all(rx, wav)
        return [m for m in msgs if m.valid and m.ack is not None], rx

    plain, rx = heard(None)
    assert plain == [] and rx.stats["detections"] == 1     # the FEC alone cannot
    got, rx = heard(exp)
    assert [(m.sender, m.dest, m.ack) for m in got] == [(3, 1, 5)] and rx.stats["matched"] == 1
    wrong, _ = heard(expect.expected_ack(6, sender=3, dest=1))
    assert wrong == []
    # unexpect: back to the FEC alone
    rx = Receiver(bundle=bundle, my_id=1)
    rx.expect("ack", exp)
    rx.unexpect("ack")
    assert [m for m in feed_all(rx, wav) if m.valid] == []


def test_false_match_bound_matches_monte_carlo(ack5):
    """The per-window term of false_match_bound is the binomial tail of check
    symbols that coincide: draw words whose every check symbol is the
    expected one with probability q (q = 1/3, so that the tail is common
    enough to count), everything else right, no rivals, and count matches."""
    import dataclasses

    q, n_draws = 1.0 / 3.0, 4000
    exp = dataclasses.replace(ack5, rivals=np.zeros((0, len(ack5.tokens)), np.int64))
    rng = np.random.default_rng(7)
    checks = np.flatnonzero(exp.checks)
    fl = frame_samples(exp)
    hits = 0
    for _ in range(n_draws):
        w = exp.tokens.copy()
        for i in checks:
            if rng.random() >= q:
                w[i] = other(int(w[i]))
        hits += expect.match(logp_of(w.tolist()), exp, fl) is not None
    p = expect.false_match_bound(len(checks), windows=1, q=q)
    sd = np.sqrt(p * (1 - p) / n_draws)
    assert abs(hits / n_draws - p) < 4 * sd + 1e-9, (hits / n_draws, p)
