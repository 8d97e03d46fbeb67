"""Packed long messages (edge_runtime.packing and its place in the frame)."""
from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from edge_runtime import framing, packing, profiles, vocab
from edge_runtime.auth import Key

PROSE = ("battery is low, please return soon. the package has arrived at the north door, "
         "waiting for the next order")
payload_ids = st.lists(st.sampled_from(packing.SYMBOLS), min_size=1, max_size=160)


@settings(max_examples=150, deadline=None)
@given(payload_ids)
def test_every_message_round_trips(ids):
    wire = packing.pack(ids)
    assert all(t in framing.PAYLOAD_IDS for t in wire)
    assert packing.unpack(wire) == ids


@settings(max_examples=300, deadline=None)
@given(st.lists(st.integers(-5, 300), max_size=60))
def test_any_word_unpacks_to_its_canonical_message_or_is_refused(word):
    try:
        ids = packing.unpack(word)
    except packing.PackError:
        return
    assert packing.pack(ids) == word       # only the canonical digits of a message unpack


def test_prose_packs_to_about_half_and_noise_does_not():
    ids = vocab.encode(PROSE)
    assert len(packing.pack(ids)) <= 0.62 * len(ids)
    rng = np.random.default_rng(0)
    noise = [int(t) for t in rng.choice(packing.SYMBOLS, size=60)]
    assert len(packing.pack(noise)) > len(noise)        # uniformly random ids: no gain


def test_the_table_is_the_protocol_one():
    table = Path(packing.__file__).with_name(packing.MODEL_FILE)
    assert hashlib.sha256(table.read_bytes()).hexdigest() == packing.PACK_MODEL_SHA256
    freq = np.load(table)
    assert freq.shape == (packing.N_CONTEXTS, packing.N_SYMBOLS)
    assert (freq.astype(np.int64).sum(axis=1) == packing.TOTAL).all()
    assert (freq[1:] >= 1).all() and (freq[0, :packing.END] >= 1).all() and freq[0, packing.END] == 0


@pytest.mark.skipif(not list(Path("/usr/share/common-licenses").glob("*")), reason="no licence texts here")
def test_the_generator_rebuilds_the_shipped_table(tmp_path):
    from exporter import pack_model

    out = tmp_path / "t.npy"
    assert pack_model.main(["--out", str(out)]) == 0
    assert hashlib.sha256(out.read_bytes()).hexdigest() == packing.PACK_MODEL_SHA256


def _deliver(segments, reassembler=None):
    r = reassembler or framing.Reassembler()
    out = None
    for s in segments:
        seg = framing.parse_segment(s)
        assert seg is not None
        out = r.add(seg, 0.0) or out
    return out


@pytest.mark.parametrize("level", framing.LEVELS)
def test_long_prose_goes_out_packed_in_fewer_segments(level):
    ids = vocab.encode(PROSE)
    raw = framing.frame_message(ids, 3, level=level, pack=False)
    packed = framing.frame_message(ids, 3, level=level, pack=True)
    assert len(packed.segments) < len(raw.segments)
    assert sum(map(len, packed.segments)) < sum(map(len, raw.segments))
    assert framing.parse_segment(packed.segments[-1]).packed
    msg = _deliver(packed.segments)
    assert msg is not None and msg.ids == ids and msg.seq == 3


def test_short_messages_and_random_payloads_go_out_as_they_are():
    rng = np.random.default_rng(1)
    for ids in [vocab.encode("<STOP> go"), vocab.encode("<GOTO> bay 3 go"),
                [int(t) for t in rng.choice(sorted(framing.PAYLOAD_IDS), size=90)]]:
        assert framing.frame_message(ids, 5, pack=True).segments == framing.frame_message(ids, 5).segments


def test_the_packed_flag_is_covered_by_the_message_crc():
    """The same wire ids with the flag cleared (a bit error in the CRC field
    that the FEC took for the truth, or a forger) do not pass, and with the
    flag the message does."""
    from dataclasses import replace

    segs = [framing.parse_segment(s) for s in framing.frame_message(vocab.encode(PROSE), 7, pack=True).segments]
    assert len(segs) >= 2 and segs[-1].packed and not any(s.packed for s in segs[:-1])
    r = framing.Reassembler()
    assert all(r.add(s, 0.0) is None for s in [*segs[:-1], replace(segs[-1], packed=False)])
    r = framing.Reassembler()
    assert [r.add(s, 0.0) is not None for s in segs][-1]


def test_segments_of_a_packed_and_a_raw_message_never_join():
    """A packed message's first segment and a raw message's last under the
    same (sender, seq) and count: refused."""
    a = framing.frame_message(vocab.encode(PROSE), 4, pack=True).segments
    rng = np.random.default_rng(2)
    b = next(f for n in range(30, 120)
             if len(f := framing.frame_message([int(t) for t in rng.choice(packing.SYMBOLS, size=n)], 4)
                    .segments) == len(a))
    assert len(a) == len(b) >= 2
    assert framing.parse_segment(a[-1]).packed and not framing.parse_segment(b[-1]).packed
    r = framing.Reassembler()
    assert r.add(framing.parse_segment(a[0]), 0.0) is None
    assert r.add(framing.parse_segment(b[1]), 0.0) is None


def test_an_authenticated_packed_message_carries_the_tag_of_its_text():
    key = Key(b"k" * 32)
    ids = vocab.encode(PROSE)
    f = framing.frame_message(ids, 9, sender=3, tag_fn=key.tag, pack=True)
    assert framing.parse_segment(f.segments[-1]).packed
    msg = _deliver(f.segments)
    assert msg.ids == ids and msg.authenticated
    assert key.verify(msg.sender, msg.dest, msg.seq, msg.ids, msg.tag)


def test_packing_is_an_option_of_the_transmitter():
    from edge_runtime import Transmitter

    from helpers import PSBundle

    ids = vocab.encode(PROSE)
    for p in ("fast", "normal", "robust"):
        plain = Transmitter(bundle=PSBundle(), profile=p).segments(ids, seq=1)
        packed = Transmitter(bundle=PSBundle(), profile=p, pack=True).segments(ids, seq=1)
        assert plain == framing.frame_message(ids, 1, level=profiles.get(p).fec,
                                              max_tokens=profiles.get(p).max_segment_tokens).segments
        assert not framing.parse_segment(plain[-1]).packed and framing.parse_segment(packed[-1]).packed
        assert sum(map(len, packed)) < sum(map(len, plain))


@pytest.mark.skipif(not (Path(__file__).resolve().parents[1] / "models" / "artoo.json").exists(),
                    reason="no shipped models")
def test_a_packed_fast_message_is_delivered_by_the_real_receiver():
    from edge_runtime import Receiver, Transmitter
    from edge_runtime.inference import ModelBundle
    from edge_runtime.seqstate import SeqStore

    from helpers import feed_all, silence

    bundle = ModelBundle.load(str(Path(__file__).resolve().parents[1] / "models"))
    tx = Transmitter(bundle=bundle, profile="fast", sender=2, pack=True,
                     seq_store=SeqStore(persist=False, start=0))
    ids = vocab.encode(PROSE)
    assert len(tx.segments(ids, seq=0)) < len(framing.frame_message(
        ids, 0, level=tx.fec, max_tokens=tx.profile.max_segment_tokens).segments)
    wav = np.concatenate([silence(0.3), tx.synthesize_ids(ids), silence(0.5)])
    msgs = [m for m in feed_all(Receiver(bundle=bundle), wav) if m.valid]
    assert [(m.text, m.sender) for m in msgs] == [(vocab.decode(ids), 2)]


@pytest.mark.skipif(not (Path(__file__).resolve().parents[1] / "models" / "artoo.json").exists(),
                    reason="no shipped models")
def test_artoo_tx_pack_round_trips_through_artoo_rx(tmp_path, capsys, monkeypatch):
    import json

    from edge_runtime import cli_rx, cli_tx

    monkeypatch.setenv("ARTOO_STATE_DIR", str(tmp_path / "state"))
    out = {}
    for flag in ("--pack", None):
        wav = tmp_path / f"{flag}.wav"
        assert cli_tx.main(["--out", str(wav), *([flag] if flag else []), PROSE]) == 0
        capsys.readouterr()
        assert cli_rx.main(["--input", str(wav), "--json"]) == 0
        got = [json.loads(line) for line in capsys.readouterr().out.splitlines() if line.strip()]
        assert [g["text"] for g in got if g["valid"]] == [PROSE]
        out[flag] = (got[0]["segments"], wav.stat().st_size)
    assert out["--pack"][0] < out[None][0] and out["--pack"][1] < out[None][1]
