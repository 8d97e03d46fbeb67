"""Stretched reads: a receiver trained on 60 ms chips reads 30 ms ones from
its log-mel with every frame repeated (artoo.json "asr_stretch"), and a
detection keeps the reading the ASR is surer of (Receiver._choose_reading)."""
from __future__ import annotations

import numpy as np
import pytest

from edge_runtime import Receiver, Transmitter, framing, manifest
from edge_runtime.inference import ModelBundle, ModelError
from edge_runtime.seqstate import SeqStore

from helpers import MODELS, feed_all, models_copy, silence

needs_models = pytest.mark.skipif(not (MODELS / "artoo.json").exists(), reason="models/ not exported")
TEXTS = ("<STOP> go", "66yx88b7", "turn left 90 then stop")


class _Plain:
    """A bundle as ``inner`` but without stretched reads."""

    asr_stretch = 1

    def __init__(self, inner: ModelBundle) -> None:
        self._inner = inner

    def __getattr__(self, name):
        return getattr(self._inner, name)


@pytest.fixture(scope="module")
def stretched() -> ModelBundle:
    """The shipped default: the stride-4 receiver with stretched reads."""
    b = ModelBundle.load(str(MODELS))
    assert b.asr_stretch == 2 and b.manifest["models"]["asr"]["time_stride"] == 4
    return b


def _stream(bundle: ModelBundle, profile: str, texts=TEXTS, noise: float = 0.003, seed: int = 0) -> np.ndarray:
    tx = Transmitter(bundle=bundle, profile=profile, seq_store=SeqStore(persist=False, start=0))
    parts = [silence(0.4)]
    for t in texts:
        parts += [tx.synthesize(t), silence(0.6)]
    x = np.concatenate(parts)
    return (x + noise * np.random.default_rng(seed).standard_normal(len(x))).astype(np.float32)


def test_the_manifest_declares_the_chip_a_stretch_reads():
    base = {"profiles": ["normal", "robust"]}
    assert manifest.decodable_profiles(base) == ("normal", "robust")
    assert manifest.asr_stretch(base) == 1
    assert manifest.decodable_profiles({**base, "asr_stretch": 2}) == ("fast", "normal", "robust")
    # 1/3 of a 60 ms chip is no profile's chip
    assert manifest.decodable_profiles({**base, "asr_stretch": 3}) == ("normal", "robust")
    for bad in (0, 5, "2", True, 1.5):
        with pytest.raises(ModelError, match="asr_stretch must be an integer 1..4"):
            manifest.asr_stretch({**base, "asr_stretch": bad})


@needs_models
def test_a_bad_stretch_is_refused_at_load(tmp_path):
    with pytest.raises(ModelError, match=r"artoo.json: asr_stretch must be an integer 1..4, not 7"):
        ModelBundle.load(str(models_copy(tmp_path, asr_stretch=7)), roles=("asr",))


def test_the_exporter_refuses_a_bad_stretch(tmp_path):
    from exporter import export as ex

    with pytest.raises(SystemExit) as e:
        ex.build_parser().parse_args(["--asr-stretch", "3"])
    assert e.value.code == 2
    with pytest.raises(ex.ExportError, match="asr_stretch must be an integer 1..4"):
        ex.export(tmp_path / "missing.pt", tmp_path, asr_stretch=0)


@needs_models
def test_a_stretched_receiver_reads_fast_chips(stretched):
    x = _stream(stretched, "fast")
    rx = Receiver(bundle=stretched)
    got = [(m.text, m.valid) for m in feed_all(rx, x)]
    assert got == [(t, True) for t in TEXTS]
    assert rx.stats["stretched"] == len(TEXTS)
    # the same audio read plainly only: the 30 ms chips are not read
    plain = Receiver(bundle=_Plain(stretched))
    assert not [m for m in feed_all(plain, x) if m.valid]
    assert plain.stats["stretched"] == 0


@needs_models
def test_a_normal_message_never_takes_the_stretched_read(stretched):
    """A window that decodes plainly is never read stretched: the default
    profile costs what it did (same ASR calls as a plain receiver)."""
    x = _stream(stretched, "normal")
    rx, plain = Receiver(bundle=stretched), Receiver(bundle=_Plain(stretched))
    got = [(m.text, m.valid) for m in feed_all(rx, x)]
    assert got == [(t, True) for t in TEXTS] == [(m.text, m.valid) for m in feed_all(plain, x)]
    assert rx.stats["stretched"] == 0 and rx.stats["decodes"] == plain.stats["decodes"]


@needs_models
def test_the_stretched_read_is_one_of_the_early_attempts(stretched, monkeypatch):
    """A fast message too noisy to decode: the greedy words its detection
    tries before the final schedule, plain and stretched, count against
    framing.EARLY_ATTEMPTS (the false-accept budget; cut to 2 here, so the
    choice's two readings use it up), and once the stretched reading is
    chosen every later read of the detection is stretched."""
    monkeypatch.setattr(framing, "EARLY_ATTEMPTS", 2)
    greedy, reads = [], []
    real_read, real_asr = Receiver._read, Receiver._asr

    def read(self, p, lp, best, n_real, n, shift, full=False):
        if not full and not p.final_read:
            greedy.append(p.chirp_start)
        return real_read(self, p, lp, best, n_real, n, shift, full)

    def asr(self, x, drift, start, noise_mel=None, flip_late=False, stretch=1):
        reads.append(stretch)
        return real_asr(self, x, drift, start, noise_mel, flip_late, stretch)

    monkeypatch.setattr(Receiver, "_read", read)
    monkeypatch.setattr(Receiver, "_asr", asr)
    x = _stream(stretched, "fast", texts=("a message lost in noise",), noise=0.7, seed=3)
    rx = Receiver(bundle=stretched)
    assert not [m for m in feed_all(rx, x) if m.valid]
    assert rx.stats["detections"] == 1 and rx.stats["stretched"] == 1
    assert len(greedy) == 2
    # chosen once: the first window plainly, then stretched, and every read after it
    assert reads[:2] == [1, 2] and len(reads) > 2 and set(reads[2:]) == {2}


class _Corrupting(_Plain):
    """The bundle as ``inner`` (stretched reads kept), with the tokens at
    ``flips`` (indices into the window's greedy non-blank runs, SOS first)
    read as another speakable symbol, whichever reading the window has."""

    def __init__(self, inner: ModelBundle, flips: set[int]) -> None:
        super().__init__(inner)
        self.flips = flips

    @property
    def asr_stretch(self) -> int:
        return self._inner.asr_stretch

    def asr_logits(self, mel: np.ndarray) -> np.ndarray:
        from edge_runtime import vocab

        out = np.array(self._inner.asr_logits(mel), np.float32)
        best = out.argmax(-1)
        run = -1
        for t in range(len(best)):
            if best[t] != vocab.BLANK and (t == 0 or best[t] != best[t - 1]):
                run += 1
            if best[t] != vocab.BLANK and run in self.flips:
                wrong = next(s for s in framing.SPEAKABLE if s != best[t])
                out[t] = out[t].min()
                out[t, wrong] = out[t].max() + 10.0
        return out


@needs_models
def test_an_expected_ack_spoken_fast_is_matched_on_the_stretched_reading(stretched):
    """A robot waiting for a fast ACK hears it through more errors than the
    FEC repairs: the match (edge_runtime.expect) runs on the reading the
    window chose, with that reading's CTC frame length."""
    from edge_runtime import expect

    exp = expect.expected_ack(5, sender=3, dest=1, level=1, profile="fast")
    checks = np.flatnonzero(exp.checks)
    # two errors, one in the checks: beyond level 1's repair (1 error), within
    # the match's tolerance (5 of the 6 check symbols)
    bundle = _Corrupting(stretched, {2, int(checks[0])})
    tx = Transmitter(bundle=stretched, sender=3, profile="fast", seq_store=SeqStore(persist=False))
    assert tx.fec == 1
    wav = np.concatenate([silence(0.5), tx.synthesize_ids(framing.ack_payload(5), to=1, seq=0), silence(1.5)])

    def heard(expected):
        rx = Receiver(bundle=bundle, my_id=1)
        if expected is not None:
            rx.expect("ack", expected)
        return [m for m in feed_all(rx, wav) if m.valid and m.ack is not None], rx

    plain, rx = heard(None)
    assert plain == [] and rx.stats["detections"] == 1 and rx.stats["stretched"] == 1
    got, rx = heard(exp)
    assert [(m.sender, m.dest, m.ack) for m in got] == [(3, 1, 5)]
    assert rx.stats["matched"] == 1 and rx.stats["stretched"] == 1
    wrong, _ = heard(expect.expected_ack(6, sender=3, dest=1, level=1, profile="fast"))
    assert wrong == []


def test_the_export_counts_stretched_chips_as_the_chip_they_were_read_at():
    """artoo-export's "profiles" are the chips the receiver learnt to read
    plainly: a fast chip fine-tuned with --read-stretch 2 reached the ASR as
    a normal one, so only asr_stretch makes fast decodable."""
    from exporter.export import decodable_profiles

    def ft(**args):
        return {"finetune": {"args": {k: str(v) for k, v in args.items()}}}

    assert decodable_profiles(ft(fpt="6,6,3")) == ["fast", "normal", "robust"]
    assert decodable_profiles(ft(fpt="6,6,3", read_stretch=2)) == ["normal", "robust"]
    assert decodable_profiles(ft(fpt="6", read_stretch=2)) == ["normal", "robust"]
    assert decodable_profiles(ft(fpt="3", read_stretch=1)) == ["fast"]
