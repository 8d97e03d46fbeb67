"""The shipped bundles: one transmitter, several receivers.

``models/`` (the default receiver, fine-tuned for loud places and rooms,
docs/busy_finetune.md) and ``models/multirate`` (20 ms CTC frames) share the
co-trained TTS, so robots on either bundle speak the same audio and a robot
may change its receiver alone."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from edge_runtime import Receiver, Transmitter
from edge_runtime.inference import ModelBundle
from edge_runtime.seqstate import SeqStore

from helpers import feed_all, silence

REPO = Path(__file__).resolve().parents[1]
DEFAULT, MULTIRATE = REPO / "models", REPO / "models" / "multirate"
pytestmark = pytest.mark.skipif(not (DEFAULT / "artoo.json").exists() or not (MULTIRATE / "artoo.json").exists(),
                                reason="models/ not exported")


@pytest.fixture(scope="module")
def bundles() -> tuple[ModelBundle, ModelBundle]:
    return ModelBundle.load(str(DEFAULT)), ModelBundle.load(str(MULTIRATE))


def test_same_transmitter_other_receiver(bundles):
    default, multirate = bundles
    assert default.profiles == ("normal", "robust")
    tokens = [2, *np.random.default_rng(4).integers(6, 128, size=30).tolist(), 3]
    assert np.array_equal(default.tts_mel(tokens), multirate.tts_mel(tokens))     # bit-identical audio
    mel = np.random.default_rng(5).standard_normal((1, 120, 40)).astype(np.float32)
    a, b = default.asr_logits(mel), multirate.asr_logits(mel)
    assert a.shape != b.shape or not np.array_equal(a, b)                           # another receiver


def test_default_receiver_reads_repeated_commands_with_their_sender(bundles, tmp_path):
    default, _ = bundles
    tx = Transmitter(bundle=default, sender=5, seq_store=SeqStore(tmp_path / "seq.json"))
    texts = ["<STOP>", "<GO> 3", "<STOP>", "dock 7b"]
    wav = np.concatenate([np.concatenate([tx.synthesize(t), silence(0.5)]) for t in texts])
    got = [(m.text, m.sender) for m in feed_all(Receiver(bundle=default), wav) if m.valid]
    assert got == [(t, 5) for t in texts]
