"""Preamble detector: position accuracy under drift, noise and reverb; false
alarms on real noise; streaming == batch; speed."""
from __future__ import annotations

import glob
from pathlib import Path
import time

import numpy as np
import pytest

from edge_runtime import framing, synth, vocab
from edge_runtime.preamble import (
    DEFAULT_THRESHOLD,
    Detection,
    PreambleScanner,
    assemble,
    chirp,
    find_preambles,
    message_offset,
)

SR = 16_000
TOL = int(0.002 * SR)  # +-2 ms
NOISE_FILES = sorted(glob.glob(str(Path(__file__).resolve().parents[1] / "data" / "realdata" / "noise" / "*.wav")))


def make_stream(seed: int = 0):
    """A few transmissions (framed segments) with gaps; returns (wav, truth)."""
    rng = np.random.default_rng(seed)
    ids = vocab.encode("robot two: move forward 3 m, then stop and report battery status. " * 2)
    parts = [assemble(synth.synthesize(s)) for s in framing.encode_message(ids, 7)]
    wav, truth, pos = [np.zeros(int(rng.integers(3000, 9000)), np.float32)], [], 0
    pos = len(wav[0])
    for p in parts:
        truth.append(pos + message_offset())
        gap = np.zeros(int(rng.integers(2000, 12000)), np.float32)
        wav += [p, gap]
        pos += len(p) + len(gap)
    return np.concatenate(wav).astype(np.float64), np.array(truth)


def drifted(x: np.ndarray, drift: float) -> np.ndarray:
    """What a receiver whose clock runs (1 + drift) times faster records."""
    n = int(len(x) * (1 + drift))
    return np.interp(np.arange(n) / (1 + drift), np.arange(len(x)), x)


def colored(n: int, alpha: float, rng) -> np.ndarray:
    f = np.fft.rfftfreq(n)
    f[0] = f[1]
    spec = (rng.standard_normal(len(f)) + 1j * rng.standard_normal(len(f))) / f ** (alpha / 2)
    x = np.fft.irfft(spec, n)
    return x / x.std()


def mixed_noise(n: int, rng) -> np.ndarray:
    """Equal-power white + pink + brown, unit RMS."""
    x = colored(n, 0, rng) + colored(n, 1, rng) + colored(n, 2, rng)
    return x / x.std()


def add_noise(x: np.ndarray, snr_db: float, rng) -> np.ndarray:
    """SNR over the active (non-silent) part of the signal."""
    p_sig = np.mean(x[np.abs(x) > 1e-6] ** 2)
    return x + mixed_noise(len(x), rng) * np.sqrt(p_sig / 10 ** (snr_db / 10))


def rir(rt60: float, drr_db: float, rng) -> np.ndarray:
    """Direct path at 0 + exponentially decaying diffuse tail (60 dB in rt60)."""
    n = int(rt60 * SR)
    t = np.arange(n) / SR
    h = rng.standard_normal(n) * np.exp(-6.91 * t / rt60)
    h[: int(0.001 * SR)] = 0.0
    h *= np.sqrt(10 ** (-drr_db / 10) / np.sum(h**2))
    h[0] = 1.0
    return h


def reverberate(x: np.ndarray, h: np.ndarray) -> np.ndarray:
    n = len(x) + len(h) - 1
    return np.fft.irfft(np.fft.rfft(x, n) * np.fft.rfft(h, n), n)[: len(x)]


def check(dets: list[Detection], truth: np.ndarray, tol: int = TOL) -> np.ndarray:
    got = np.array([d.token_start for d in dets])
    assert len(got) == len(truth), (got, truth)
    err = got - truth
    assert np.all(np.abs(err) <= tol), err
    return err


@pytest.mark.parametrize("drift", [0.0, 0.02, -0.02])
@pytest.mark.parametrize("snr_db", [None, 0.0])
def test_position_drift_noise(drift, snr_db):
    rng = np.random.default_rng(1)
    x, truth = make_stream(seed=2)
    y = drifted(x, drift)
    if snr_db is not None:
        y = add_noise(y, snr_db, rng)
    dets = find_preambles(y)
    check(dets, truth * (1 + drift))
    for d in dets:
        assert abs(d.drift - drift) < 0.003
        assert DEFAULT_THRESHOLD <= d.score <= 1.0


def test_intermediate_drift_between_templates():
    x, truth = make_stream(seed=3)
    y = drifted(x, 0.0137)
    dets = find_preambles(y)
    check(dets, truth * 1.0137)
    assert all(abs(d.drift - 0.0137) < 0.002 for d in dets)


@pytest.mark.parametrize("snr_db", [None, 0.0])
def test_reverb(snr_db):
    rng = np.random.default_rng(4)
    x, truth = make_stream(seed=5)
    y = reverberate(x, rir(0.4, 0.0, rng))
    if snr_db is not None:
        y = add_noise(y, snr_db, rng)
    dets = find_preambles(y)
    check(dets, truth)


def test_reverb_with_drift_and_noise():
    rng = np.random.default_rng(6)
    x, truth = make_stream(seed=7)
    y = drifted(reverberate(x, rir(0.4, 0.0, rng)), -0.015)
    dets = find_preambles(add_noise(y, 0.0, rng))
    check(dets, truth * 0.985)


def early_reflections(drr_db: float, rng, span_s: float = 0.03, rt60: float = 0.3) -> np.ndarray:
    """Direct path at 0 + a dense 30 ms cluster of early reflections (a far
    speaker in a small live room) + a weak diffuse tail."""
    n = int(rt60 * SR)
    t = np.arange(n) / SR
    h = rng.standard_normal(n) * np.where(t < span_s, 1.0, 0.3 * np.exp(-6.91 * (t - span_s) / rt60))
    h[: int(0.001 * SR)] = 0.0
    h *= np.sqrt(10 ** (-drr_db / 10) / np.sum(h**2))
    h[0] = 1.0
    return h


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_room_rule_finds_chirps_the_coherent_score_misses(seed):
    # At -12 dB direct-to-early ratio the chirp's coherent score is ~0.28,
    # under the 0.3 threshold; the room statistic finds every chirp, and the
    # first-arrival step puts the tokens within 5 ms (a tenth of a chip; the
    # cluster's arrivals are nearly equal) although the strongest arrival is a
    # reflection up to 30 ms late.
    rng = np.random.default_rng(seed)
    x, truth = make_stream(seed=5)
    y = add_noise(reverberate(x, early_reflections(-12.0, rng)), 10.0, rng)
    plain = PreambleScanner(room=False)
    assert plain.push(y) + plain.flush() == []
    dets = find_preambles(y)
    check(dets, truth, tol=int(0.005 * SR))
    assert all(d.room and d.score < DEFAULT_THRESHOLD for d in dets)


def test_room_rule_ignores_clicks_onsets_and_tones():
    # What a template's delayed copies explain trivially: an isolated click,
    # a click train, a burst that starts from silence, and steady tones.
    rng = np.random.default_rng(3)
    n = 6 * SR
    x = 1e-3 * rng.standard_normal(n)
    for t in rng.integers(SR // 2, n - SR // 2, size=40):
        x[t] += rng.choice([-1, 1]) * rng.uniform(0.2, 1.0)
    x[2 * SR: 3 * SR] += 0.3 * rng.standard_normal(SR)
    tt = np.arange(n) / SR
    x[4 * SR:] += 0.2 * np.sin(2 * np.pi * 1000 * tt[4 * SR:]) + 0.1 * np.sin(2 * np.pi * 2300 * tt[4 * SR:])
    click = np.zeros(3 * SR)
    click[SR] = 1.0                                   # a click in digital silence
    for y in (x, click):
        assert find_preambles(y) == []
        # the room statistic alone, at every lag whatever its coherent score
        sc = PreambleScanner(room_floor=0.0)
        assert sc.push(y) + sc.flush() == []


def test_edges_and_silence():
    c = np.asarray(chirp(), np.float64)
    assert find_preambles(np.zeros(SR * 3)) == []
    # chirp at the very first sample and as the very last thing in the stream
    x = np.concatenate([c, np.zeros(SR), c])
    dets = find_preambles(x)
    assert [d.chirp_start for d in dets] == [0, len(c) + SR]
    assert abs(dets[0].token_start - int(round((0.1 + 0.02) * SR))) <= 8
    assert all(d.score > 0.99 for d in dets)
    # level independence
    quiet = find_preambles(1e-4 * x)
    assert [d.chirp_start for d in quiet] == [d.chirp_start for d in dets]


def test_chirp_at_end_of_any_length_stream():
    # the end of the stream falls anywhere relative to the internal blocks
    c = np.asarray(chirp(), np.float64)
    for n in range(13_000, 19_000, 331):
        x = np.zeros(n)
        x[n - len(c) - 400 : n - 400] = c
        x[2000 : 2000 + len(c)] = c
        got = [d.chirp_start for d in find_preambles(x)]
        assert got == [2000, n - len(c) - 400], (n, got)


def test_tokens_alone_do_not_trigger():
    rng = np.random.default_rng(8)
    x = synth.synthesize(rng.integers(4, 128, size=600))
    assert find_preambles(x) == []


def test_min_spacing():
    c = np.asarray(chirp(), np.float64)
    x = np.concatenate([np.zeros(1000), c, np.zeros(int(0.2 * SR)), 0.5 * c, np.zeros(SR), c, np.zeros(1000)])
    dets = find_preambles(x + 1e-3 * np.random.default_rng(0).standard_normal(len(x)))
    # the second chirp is within 0.5 s of the first: only one of them counts
    assert len(dets) == 2
    assert dets[0].chirp_start in (1000, 1000 + len(c) + int(0.2 * SR))
    assert dets[1].chirp_start == 1000 + 2 * len(c) + int(1.2 * SR)


@pytest.mark.parametrize("seed", [0, 1])
def test_streaming_matches_batch(seed):
    rng = np.random.default_rng(seed)
    x, truth = make_stream(seed=seed)
    x = add_noise(drifted(x, 0.01), 0.0, rng)
    batch = find_preambles(x)
    sc = PreambleScanner()
    got, i = [], 0
    while i < len(x):
        n = int(rng.integers(1, 6000))
        got += sc.push(x[i : i + n])
        i += n
        assert len(sc._buf) <= sc._bk.block + 6000 and len(sc._cmax) <= 4 * sc._k + 1000
    got += sc.flush()
    assert [(d.chirp_start, d.token_start) for d in got] == [(d.chirp_start, d.token_start) for d in batch]
    check(got, truth * 1.01)


def test_streaming_latency():
    x, truth = make_stream(seed=9)
    sc = PreambleScanner()
    seen_at = {}
    for i in range(0, len(x), 1600):
        for d in sc.push(x[i : i + 1600]):
            seen_at[d.chirp_start] = i + 1600
    assert len(seen_at) >= len(truth) - 1
    for start, at in seen_at.items():
        assert at - start < 2.2 * SR


@pytest.mark.skipif(not NOISE_FILES, reason="no real noise recordings")
def test_false_alarms_real_noise(capsys):
    sf = pytest.importorskip("soundfile")
    total, seconds, worst, room = 0, 0.0, 0.0, 0
    for path in NOISE_FILES:
        x, sr = sf.read(path, dtype="float32")
        assert sr == SR
        if x.ndim > 1:
            x = x[:, 0]
        # Peak picking does not depend on the threshold (a cell must beat all
        # scores within +-0.5 s), so the detections at the default threshold
        # are exactly those of a low-threshold scan that reach it.
        dets = find_preambles(x, threshold=0.1)
        total += sum(d.score >= DEFAULT_THRESHOLD for d in dets)
        worst = max([worst] + [d.score for d in dets])
        seconds += len(x) / sr
        # the default scanner, room rule included
        room += len(find_preambles(x))
    with capsys.disabled():
        print(f"\n[preamble] false alarms on {len(NOISE_FILES)} real noise files ({seconds:.0f} s): "
              f"{total} at threshold {DEFAULT_THRESHOLD}; highest noise score {worst:.3f}; "
              f"{room} with the room rule")
    assert total <= 2
    assert room == 0


def test_scan_speed():
    x = np.random.default_rng(0).standard_normal(60 * SR).astype(np.float32)
    find_preambles(x[: SR * 2])
    best = np.inf
    for _ in range(2):
        t0 = time.process_time()
        find_preambles(x)
        best = min(best, time.process_time() - t0)
    assert best < 0.5, best
