"""Frame v2 through the Transmitter and Receiver: identity, repeated
commands, addressing, authentication, replay."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from edge_runtime import audio_io, framing
from edge_runtime.auth import Key, ReplayGuard, newer
from edge_runtime.receiver import Receiver
from edge_runtime.seqstate import SeqStore
from edge_runtime.transmitter import Transmitter
from helpers import PSBundle, feed_all, silence

REPO = Path(__file__).resolve().parents[1]
KEY = Key(b"0123456789abcdef-robots")


@pytest.fixture(scope="module")
def ps() -> PSBundle:
    return PSBundle()


def tx_for(ps, tmp_path, **kw) -> Transmitter:
    # a fixed first seq: with a random one the audio changed from run to run,
    # and for some seqs (40965 of 24 tried) the stand-in bundle reports an
    # extra invalid detection between two frames (on the code of 583d172 too),
    # failing an exact list of messages about one run in 24
    return Transmitter(bundle=ps, seq_store=SeqStore(tmp_path / "state", start=0), **kw)


def stream(*parts: np.ndarray, gap: float = 0.6) -> np.ndarray:
    out = [silence(0.3)]
    for p in parts:
        out += [p, silence(gap)]
    return np.concatenate(out)


def test_sequence_numbers_survive_processes(tmp_path):
    store_a, store_b = SeqStore(tmp_path), SeqStore(tmp_path)      # two "processes"
    got = [store.reserve(7, lambda q: (q, q)) for store in (store_a, store_b, store_a)]
    assert got[1] == got[0] + 1 and got[2] == got[0] + 2
    assert store_a.reserve(8, lambda q: (q + 3, q + 3)) + 1 == store_b.reserve(8, lambda q: (q, q))


def test_repeated_command_three_processes(tmp_path):
    """STOP, GO, STOP from three artoo-tx processes: three deliveries."""
    env = dict(os.environ, ARTOO_STATE_DIR=str(tmp_path / "state"))
    files = []
    for k, text in enumerate(["<STOP>", "<GO>", "<STOP>"]):
        f = tmp_path / f"{k}.wav"
        subprocess.run([sys.executable, "-m", "edge_runtime.cli_tx", "--id", "4", "--out", str(f),
                        text], check=True, env=env, cwd=REPO, timeout=120)
        files.append(audio_io.load_wav(f))
    msgs = feed_all(Receiver(), stream(*files, gap=1.0))
    assert [(m.text, m.valid, m.sender) for m in msgs] == [("<STOP>", True, 4), ("<GO>", True, 4),
                                                            ("<STOP>", True, 4)]
    assert len({m.seq for m in msgs}) == 3


def test_same_audio_twice_is_one_delivery(ps, tmp_path):
    a = tx_for(ps, tmp_path).synthesize("<LEFT> 90")
    msgs = feed_all(Receiver(bundle=ps), stream(a, a))
    assert [m.text for m in msgs if m.valid] == ["<LEFT> 90"]
    # the copy is reported, not delivered (a link acknowledges it again)
    assert [(m.reason, m.text) for m in msgs if not m.valid] == [("duplicate", "<LEFT> 90")]


def test_addressing_and_accept_from(ps, tmp_path):
    t1 = tx_for(ps, tmp_path, sender=1)
    t5 = tx_for(ps, tmp_path, sender=5)
    wav = stream(t1.synthesize("to two", to=2), t1.synthesize("to three", to=3),
                 t5.synthesize("all"), t1.synthesize("all too"))
    texts = lambda **kw: [(m.text, m.sender, m.dest) for m in feed_all(Receiver(bundle=ps, **kw), wav)]
    assert texts() == [("to two", 1, 2), ("to three", 1, 3), ("all", 5, None), ("all too", 1, None)]
    assert texts(my_id=2) == [("to two", 1, 2), ("all", 5, None), ("all too", 1, None)]
    assert texts(my_id=2, accept_from={5}) == [("all", 5, None)]


def test_authenticated_delivery_bad_tag_and_replay(ps, tmp_path):
    signed = tx_for(ps, tmp_path, sender=1, key=KEY)
    a, b = signed.synthesize("<GOTO> bay 3", to=2), signed.synthesize("<STOP>", to=2)
    plain = tx_for(ps, tmp_path, sender=1).synthesize("<GO>")
    # the right key: both delivered and marked authenticated
    rx = Receiver(bundle=ps, my_id=2, key=KEY, replay_state=str(tmp_path / "replay.json"))
    msgs = feed_all(rx, stream(a, b))
    assert [(m.text, m.valid, m.authenticated) for m in msgs] == [("<GOTO> bay 3", True, True),
                                                                  ("<STOP>", True, True)]
    # a recording of `a` replayed after the dedupe window: refused as a replay
    msgs = feed_all(rx, np.concatenate([silence(11.0), a]))
    assert [(m.text, m.valid, m.reason) for m in msgs] == [("<GOTO> bay 3", False, "replay")]
    # ... also by a receiver restarted with the same state file
    rx2 = Receiver(bundle=ps, my_id=2, key=KEY, replay_state=str(tmp_path / "replay.json"))
    assert [m.reason for m in feed_all(rx2, stream(b))] == ["replay"]
    # a wrong key, and an unsigned message: not valid, with the reason
    wrong = Receiver(bundle=ps, key=Key(b"another key, 16+ bytes"))
    assert [(m.valid, m.reason) for m in feed_all(wrong, stream(a))] == [(False, "bad tag")]
    keyed = Receiver(bundle=ps, key=KEY)
    assert [(m.valid, m.reason) for m in feed_all(keyed, stream(plain))] == [(False, "not authenticated")]
    # a receiver without a key delivers signed messages, unverified
    m = feed_all(Receiver(bundle=ps), stream(a))[0]
    assert m.valid and m.text == "<GOTO> bay 3" and m.authenticated is False


def test_a_forgery_does_not_mask_the_real_message(ps, tmp_path):
    """A forged frame with the sender's next sequence number, heard first,
    must not make the receiver drop the genuine one as a duplicate."""
    bad_key = Key(b"not the network key!")
    for q in range(500, 700):      # a seq both frames can use unsalted
        fake = framing.frame_message([85], q, sender=1, tag_fn=bad_key.tag)      # <GO>
        good = framing.frame_message([84], q, sender=1, tag_fn=KEY.tag)          # <STOP>
        if fake.seq == good.seq == q:
            break
    tx = tx_for(ps, tmp_path)
    msgs = feed_all(Receiver(bundle=ps, key=KEY),
                    stream(tx.segments_audio(fake.segments), tx.segments_audio(good.segments)))
    assert [(m.text, m.valid, m.reason, m.seq) for m in msgs] == [("<GO>", False, "bad tag", q),
                                                                  ("<STOP>", True, None, q)]


def test_replay_guard_serial_arithmetic(tmp_path):
    assert newer(1, 0) and newer(0, 65535) and not newer(5, 5) and not newer(4, 5)
    assert not newer(5 + 32768, 5)
    g = ReplayGuard(tmp_path / "r.json")
    assert g.check(3, 100)
    g.accept(3, 100)
    assert not g.check(3, 100) and not g.check(3, 99) and g.check(3, 101) and g.check(4, 1)
    assert not ReplayGuard(tmp_path / "r.json").check(3, 100)       # persisted


def test_key_file_errors(tmp_path):
    from edge_runtime.auth import KeyError_

    short = tmp_path / "k"
    short.write_bytes(b"short")
    with pytest.raises(KeyError_, match="at least 16"):
        Key.from_file(short)
    with pytest.raises(KeyError_, match="cannot read"):
        Key.from_file(tmp_path / "missing")
    (tmp_path / "hex").write_text("00112233445566778899aabbccddeeff\n")
    k = Key.from_file(tmp_path / "hex")
    assert 0 <= k.tag(1, 2, 3, [6, 7]) < 2 ** 36


def test_frame_overhead_of_identity_is_bounded():
    """The identity header costs 3 digits; one-segment messages carry no
    segment fields, no message CRC and no SOS/EOS beyond the two delimiters."""
    (s,) = framing.encode_message([6] * 10, 0)
    assert len(s) == 2 + 3 + 10 + framing.parity_symbols(framing.DEFAULT_LEVEL, 13)
