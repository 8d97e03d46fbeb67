"""benchmarks/streams.py: the stream builder and scorer (always, with the
PS stand-in bundle, tests/helpers.py), and a small CI version of the stream
benchmark with the exported models (skipped when models/artoo.json is absent):
10 messages at 5 dB mixed noise must give no wrong valid message and >= 80 %
exact matches (loose: `python benchmarks/bench_streams.py` reports the real
figure against the 95 % target), and 10 s of real noise alone no valid message.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from benchmarks import streams as S
from edge_runtime import preamble
from edge_runtime.inference import resolve_models_dir

needs_models = pytest.mark.skipif(not (resolve_models_dir() / "artoo.json").is_file(),
                                  reason=f"no exported models in {resolve_models_dir()} (run artoo-export)")


# ----------------------------------------------------------------------------- plumbing
@pytest.fixture(scope="module")
def ps_synth(ps_bundle):
    from edge_runtime import Transmitter

    return S.Synth(Transmitter(bundle=ps_bundle))


def test_messages_are_seeded_distinct_test_split():
    a, b = S.test_messages(30, seed=3), S.test_messages(30, seed=3)
    assert a == b and len(set(a)) == 30 and S.test_messages(30, seed=4) != a


def test_noise_loop_is_chunk_size_independent():
    a = S.NoiseLoop(np.random.default_rng(5)).read(16000 * 70)
    loop = S.NoiseLoop(np.random.default_rng(5))
    sizes = [1, 3, 1600, 250_000] + [16000] * 50
    b = np.concatenate([loop.read(k) for k in sizes] + [loop.read(len(a) - sum(sizes))])
    np.testing.assert_array_equal(a, b)
    assert 0.9 < np.std(a) < 1.1 and np.all(np.isfinite(a))


@pytest.mark.parametrize("name", ["mixed_5dB", "drift+2%", "drift-2%", "room_real_10dB", "clip", "babble_-5dB",
                                  "simroom_3m_real_5dB"])
def test_stream_places_chirps_where_it_says(ps_synth, name):
    if S.CONDITIONS[name].sim_room_m:
        pytest.importorskip("pyroomacoustics")
    texts = S.test_messages(4, seed=1)
    st = S.build_stream(ps_synth, texts, S.CONDITIONS[name], seed=1)
    st2 = S.build_stream(ps_synth, texts, S.CONDITIONS[name], seed=1)
    np.testing.assert_array_equal(st.wav, st2.wav)            # seeded
    assert st.wav.dtype == np.float32 and np.all(np.isfinite(st.wav))
    # every sent chirp is where the stream says (a low threshold: a measured
    # room can push a chirp's score below the detector's 0.3)
    found = [d.chirp_start / S.SR for d in preamble.find_preambles(st.wav, threshold=0.15)]
    # in a simulated room a reflection can merge with the direct path
    tol = 0.025 if S.CONDITIONS[name].sim_room_m else 0.01
    for s in st.sent:
        assert min(abs(s.chirp_s - f) for f in found) < tol, (s.chirp_s, found)
    if not (S.CONDITIONS[name].room or S.CONDITIONS[name].sim_room_m):
        assert len(preamble.find_preambles(st.wav)) == len(texts)
    gaps = [b.chirp_s - a.end_s for a, b in zip(st.sent, st.sent[1:])]
    k = 1.0 + S.CONDITIONS[name].drift
    assert all(0.3 * k <= g <= (2.0 + 0.4) * k for g in gaps), gaps   # + tail and lead
    if name.startswith("room"):
        assert all(s.rir for s in st.sent) and any(src.startswith("noise/") for src in st.sources)


def test_one_room_condition_sends_every_message_through_that_room(ps_synth):
    """Condition(room_file=...) (benchmarks/room_diagnosis.py) convolves every
    transmission with that one room; room=True alone cycles over all six."""
    rel = S.rir_files()[2]
    texts = S.test_messages(4, seed=1)
    one = S.build_stream(ps_synth, texts, S.Condition("one", room=True, room_file=rel), seed=1)
    assert [s.rir for s in one.sent] == [rel] * 4 and one.sources == [rel]
    cyc = S.build_stream(ps_synth, texts, S.Condition("cyc", room=True), seed=1)
    assert [s.rir for s in cyc.sent] == list(S.rir_files()[:4])
    assert S.Condition("one", room=True, room_file=rel).describe() == Path(rel).stem.replace("rir_", "")



def test_a_fixed_noise_length_shares_the_realisation_across_segment_gaps(ps_bundle):
    """--noise-len-s: streams of different lengths (two segment gaps) hear the
    same noise, up to the SNR's scale; drawn for the stream's length, they do not."""
    from edge_runtime import Transmitter

    tx = Transmitter(bundle=ps_bundle)
    texts = ["the quick brown fox jumps over the lazy dog, then <GOTO> 42 and <STOP>; "
             "battery at 87 percent, all systems nominal, over and out"] * 2
    cond = S.CONDITIONS["mixed_5dB"]
    lead = int(S.LEAD_IN_S * S.SR) - 1600        # noise alone, before the first transmission

    def lead_in(gap, noise_len_s):
        st = S.build_stream(S.Synth(tx, gap), texts, cond, seed=3, noise_len_s=noise_len_s)
        return len(st.wav), st.wav[:lead]

    (n3, a), (n1, b) = lead_in(0.3, 120.0), lead_in(0.1, 120.0)
    assert n3 > n1                                # the segments really are closer
    assert np.corrcoef(a, b)[0, 1] > 0.999
    (_, c), (_, d) = lead_in(0.3, None), lead_in(0.1, None)
    assert abs(np.corrcoef(c, d)[0, 1]) < 0.5
    with pytest.raises(ValueError, match="shorter than the stream"):
        lead_in(0.1, 1.0)


def test_a_one_file_choice_without_its_switch_is_refused():
    with pytest.raises(ValueError, match="room_file needs room=True"):
        S.Condition("x", room_file=S.rir_files()[0])
    with pytest.raises(ValueError, match="noise_file needs noise='real'"):
        S.Condition("x", snr_db=0.0, noise_file=S.noise_files()[0])

def test_score_counts():
    sent = [S.Sent("a", 1.0, 2.0), S.Sent("b", 5.0, 6.0), S.Sent("c", 9.0, 10.0)]
    R = lambda t, v, s, at=0.0: S.Received(t, v, s, s + 1, at, 0.9)  # noqa: E731
    got = [R("a", True, 1.01, 2.3), R("a", True, 1.02, 2.5), R("x", True, 5.0), R("b", False, 5.0),
           R("c", True, 3.0)]
    sc = S.score(sent, got)
    assert (sc.em, sc.duplicates, sc.wrong_valid, sc.invalid, sc.misplaced) == (1, 1, 1, 1, 1)
    assert sc.missed == ["b", "c"] and sc.latencies == [pytest.approx(0.3)]


def test_noise_only_uses_every_recording():
    wav, files = S.noise_only(12.0, seed=0)
    assert len(wav) == 12 * S.SR and len(files) == len(S.noise_files()) == 12


# ----------------------------------------------------------------------------- with models
@pytest.fixture(scope="module")
def bundle():
    return S.load_bundle()


@needs_models
def test_stream_5db_small(bundle):
    from edge_runtime import Receiver, Transmitter

    texts = S.test_messages(10, seed=11)
    st = S.build_stream(S.Synth(Transmitter(bundle=bundle)), texts, S.CONDITIONS["mixed_5dB"], seed=11)
    rx = Receiver(bundle=bundle)
    sc = S.score(st.sent, S.receive(rx, st.wav))
    assert sc.wrong_valid == 0 and sc.misplaced == 0, sc.wrong
    assert sc.em >= 8, f"EM {sc.em}/10 at 5 dB; missed {sc.missed}"
    assert rx.stats["late"] == 0


@needs_models
def test_real_noise_alone_gives_nothing_valid(bundle):
    from edge_runtime import Receiver

    wav, _ = S.noise_only(10.0, seed=11)
    got = S.receive(Receiver(bundle=bundle), wav)
    assert not [r.text for r in got if r.valid]


def test_compare_streams_sums_the_rows_every_file_has(tmp_path):
    """compare_streams: a row one file lacks shows '-' and stays out of the
    sum; wrong-valid is summed over every row; a missing file exits 2."""
    import json

    from benchmarks.compare_streams import main, table

    def row(name, em, wrong=0):
        return {"condition": name, "em": em, "n": 100, "wrong_valid": wrong}

    a = {"conditions": [row("clean", 100), row("mixed_-10dB", 42, 1)]}
    b = {"conditions": [row("clean", 99), row("mixed_-10dB", 50), row("babble_0dB", 97)]}
    runs = [{r["condition"]: r for r in x["conditions"]} for x in (a, b)]
    lines = table(runs, ["a", "b"]).splitlines()
    assert lines[0].split() == ["row", "a", "b"]
    assert lines[3].split() == ["babble_0dB", "-", "97/100"]
    assert lines[4].split() == ["sum", "(2", "rows)", "142/200", "149/200"]
    assert lines[5].split() == ["wrong", "valid", "1", "0"]
    fa, fb = tmp_path / "a.json", tmp_path / "b.json"
    fa.write_text(json.dumps(a))
    fb.write_text(json.dumps(b))
    assert main([str(fa), str(fb), "--labels", "x,y"]) == 0
    with pytest.raises(SystemExit) as e:
        main([str(fa), str(tmp_path / "missing.json")])
    assert e.value.code == 2
