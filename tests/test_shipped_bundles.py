"""The shipped bundles.

Since 2026-12-25 (docs/profiles.md, first section) ``models/`` and
``models/multirate`` share one transmitter, the TTS re-co-trained for fast
chips in rooms, and differ in their receivers: the default's is stride 4
(40 ms CTC frames, fast chips read stretched), fine-tuned on that TTS;
multirate's has 20 ms CTC frames. A fleet should run one of them, but each
receiver reads the other's transmitter, so robots updated one at a time keep
talking."""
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
TEXTS = ["<STOP>", "<GO> 3", "<STOP>", "dock 7b"]


@pytest.fixture(scope="module")
def bundles() -> tuple[ModelBundle, ModelBundle]:
    return ModelBundle.load(str(DEFAULT)), ModelBundle.load(str(MULTIRATE))


def test_one_transmitter_two_receivers(bundles):
    default, multirate = bundles
    # both decode every profile: the default reads fast chips stretched (asr_stretch 2)
    assert default.profiles == multirate.profiles == ("fast", "normal", "robust")
    assert default.asr_stretch == 2 and multirate.asr_stretch == 1
    tokens = [2, *np.random.default_rng(4).integers(6, 128, size=30).tolist(), 3]
    a, b = default.tts_mel(tokens), multirate.tts_mel(tokens)
    assert a.shape == b.shape and np.allclose(a, b, atol=1e-5)                     # one transmitter
    strides = [m.manifest["models"]["asr"]["time_stride"] for m in bundles]
    assert strides == [4, 2]                                                        # two receivers
    mel = np.random.default_rng(5).standard_normal((120, 40)).astype(np.float32)
    assert default.asr_logits(mel).shape[0] == 30 and multirate.asr_logits(mel).shape[0] == 60


def _repeated_commands(tx_bundle: ModelBundle, rx_bundle: ModelBundle, tmp_path: Path) -> list[tuple[str, int]]:
    tx = Transmitter(bundle=tx_bundle, sender=5, seq_store=SeqStore(tmp_path / "seq.json"))
    wav = np.concatenate([np.concatenate([tx.synthesize(t), silence(0.5)]) for t in TEXTS])
    return [(m.text, m.sender) for m in feed_all(Receiver(bundle=rx_bundle), wav) if m.valid]


@pytest.mark.parametrize("tx_rx", ["default->default", "multirate->multirate", "default->multirate",
                                   "multirate->default"])
def test_repeated_commands_with_their_sender_across_bundles(bundles, tmp_path, tx_rx):
    by_name = dict(zip(("default", "multirate"), bundles))
    tx_name, rx_name = tx_rx.split("->")
    assert _repeated_commands(by_name[tx_name], by_name[rx_name], tmp_path) == [(t, 5) for t in TEXTS]
