"""When the receiver decides: a frame that only the full FEC schedule or the
combining of copies can read is decided as soon as its whole window has
arrived, not a scanner latency later (a link's ACK is owed by then)."""
from __future__ import annotations

import numpy as np
import pytest

from benchmarks import bench_link as bl
from edge_runtime.config import FRAME
from edge_runtime.preamble import chirp
from edge_runtime.receiver import Receiver, decided_within_s, max_window_samples, report_latency_samples
from edge_runtime.seqstate import SeqStore
from edge_runtime.transmitter import Transmitter

SR = 16000


@pytest.fixture(scope="module")
def bundle():
    return bl.load_bundle(None)


def test_decided_within_is_window_plus_latency():
    first_token = len(chirp(FRAME)) + int(round(FRAME.guard_s * SR))
    assert decided_within_s() == pytest.approx((first_token + max_window_samples() + report_latency_samples()) / SR)
    assert 4.5 < decided_within_s() < 5.5


def test_hard_frames_are_decided_when_their_window_has_arrived(bundle):
    """Short commands, each sent twice 4 s apart (a link's retry), in mixed
    noise at -9 dB, where most reads need the full schedule or the copies."""
    from exporter import channel as ch

    rng = np.random.default_rng([5, 9])
    tx = Transmitter(bundle=bundle, sender=1, seq_store=SeqStore(persist=False, start=0))
    chirps, pos, parts = [], SR, []
    for text in ("<STOP>", "<GO> 3", "<LEFT> 90", "<GOTO> bay 2", "<LIFT> 7", "<SCAN>", "<HOME>", "<WAIT> 5"):
        w = tx.synthesize(text, to=2)
        for _ in range(2):
            parts.append((pos, w))
            chirps.append(pos + int(round(FRAME.lead_s * SR)))
            pos += len(w) + 4 * SR
    x = np.zeros(pos + 6 * SR, np.float32)
    for p, w in parts:
        x[p:p + len(w)] += w
    x += ch.colored_noise(len(x), "mixed", rng) * np.float32(bl.noise_rms_for(bundle, -9.0))
    rx = Receiver(bundle=bundle, my_id=2)
    waits = []
    for i in range(0, len(x), 320):
        for m in rx.feed(x[i:i + 320]):
            if m.valid or m.reason == "duplicate":
                c = min(chirps, key=lambda c: abs(c / SR - m.start_s))
                waits.append(rx.time_s - c / SR)
    assert len(waits) >= 6
    # the whole window arrives this long after the chirp; the final waits ~1.8 s more
    window_s = decided_within_s() - report_latency_samples() / SR
    assert max(waits) < window_s + 0.1, sorted(np.round(waits, 2))
