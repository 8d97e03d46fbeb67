"""Soak (benchmarks/soak.py): real noise at 10 dB with messages spread through it,
fed to the streaming Receiver in 0.1 s chunks, faster than real time. Criteria:
no wrong message reported valid, >= 99 % of the messages received, resident
memory growing <= 10 MB from the first minute to the last, no valid message
from noise alone. CI runs 5 minutes (25 messages); the full hour (300 messages)
is marked slow (`pytest -m slow tests/test_soak.py`, or
`python benchmarks/soak.py`). Needs the exported models.

The 5-minute version asserts every criterion as the issue states it except
"received": 25 messages cannot resolve 99 % (one miss is 96 %), so CI asks for
>= 90 % (at most 2 misses) and the hour asserts the real 99 %. Zero wrong
valid, zero valid from noise and <= 10 MB growth are strict in both.
"""
from __future__ import annotations

import pytest

from benchmarks import soak
from edge_runtime.inference import resolve_models_dir

pytestmark = pytest.mark.skipif(not (resolve_models_dir() / "artoo.json").is_file(),
                                reason=f"no exported models in {resolve_models_dir()} (run artoo-export)")


def _check(res: dict, received: float = 0.99) -> None:
    report = soak.format_report(res)
    assert res["wrong_valid"] == 0, report
    assert res["noise_valid"] == 0, report
    assert res["received_rate"] >= received, report
    assert res["rss_growth_mb"] <= 10.0, report
    assert res["stats"]["late"] == 0, report


def test_soak_repeats_a_text_as_a_new_message():
    """Where two cycles of the pool meet, a text can follow itself; it goes out
    with the next sequence number, and the receiver delivers both (the hour on
    seed 8 used to replay the first copy's audio, which is a retransmission)."""
    import numpy as np

    from benchmarks.streams import load_bundle
    from edge_runtime import Receiver, Transmitter

    bundle = load_bundle()
    msgs = soak.sequenced(Transmitter(bundle=bundle), ["<STOP> now", "<GO>"], [0, 0, 1])
    assert [m[0] for m in msgs] == ["<STOP> now", "<STOP> now", "<GO>"]
    assert not np.array_equal(msgs[0][1], msgs[1][1])
    gap = np.zeros(16000, np.float32)
    rx = Receiver(bundle=bundle)
    got = rx.feed(np.concatenate([gap, msgs[0][1], gap, msgs[1][1], gap])) + rx.flush()
    assert [(m.text, m.valid) for m in got] == [("<STOP> now", True)] * 2
    assert got[0].seq != got[1].seq


def test_soak_5_minutes():
    from benchmarks.streams import load_bundle

    _check(soak.run_soak(load_bundle(), minutes=5, n_messages=25, snr_db=10.0, seed=0), received=0.90)


@pytest.mark.slow
def test_soak_one_hour():
    from benchmarks.streams import load_bundle

    _check(soak.run_soak(load_bundle(), minutes=60, n_messages=300, snr_db=10.0, seed=0))
