"""models/loud: the opt-in receiver for loud places (docs/busy_finetune.md).
Its transmitter half is the default one, so a robot may switch receivers
alone: the default transmitters' audio must read on it unchanged."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from edge_runtime import Receiver, Transmitter
from edge_runtime.inference import ModelBundle
from edge_runtime.seqstate import SeqStore

from helpers import feed_all, silence

REPO = Path(__file__).resolve().parents[1]
LOUD = REPO / "models" / "loud"
pytestmark = pytest.mark.skipif(not (LOUD / "artoo.json").exists() or not (REPO / "models" / "artoo.json").exists(),
                                reason="models/ not exported")


@pytest.fixture(scope="module")
def bundles() -> tuple[ModelBundle, ModelBundle]:
    return ModelBundle.load(str(REPO / "models")), ModelBundle.load(str(LOUD))


def test_same_transmitter_other_receiver(bundles):
    default, loud = bundles
    assert loud.profiles == default.profiles == ("normal", "robust")
    tokens = [2, *np.random.default_rng(4).integers(6, 128, size=30).tolist(), 3]
    assert np.array_equal(default.tts_mel(tokens), loud.tts_mel(tokens))     # bit-identical audio
    mel = np.random.default_rng(5).standard_normal((1, 120, 40)).astype(np.float32)
    assert not np.array_equal(default.asr_logits(mel), loud.asr_logits(mel))         # another receiver


def test_loud_receiver_reads_the_default_transmitter(bundles, tmp_path):
    default, loud = bundles
    tx = Transmitter(bundle=default, sender=5, seq_store=SeqStore(tmp_path / "seq.json"))
    texts = ["<STOP>", "<GO> 3", "<STOP>", "dock 7b"]
    wav = np.concatenate([np.concatenate([tx.synthesize(t), silence(0.5)]) for t in texts])
    got = [(m.text, m.sender) for m in feed_all(Receiver(bundle=loud), wav) if m.valid]
    assert got == [(t, 5) for t in texts]
