"""artoo-rx --input -: standard input as it arrives (a WAV from artoo-tx
--out through a pipe; raw s16le PCM with --raw-rate, resampled and
downmixed), the usage errors (exit 2 before the models load), and a SIGTERM
while the pipe's writer is silent."""
from __future__ import annotations

import io
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from edge_runtime import audio_io

REPO = Path(__file__).resolve().parents[1]
HAVE_MODELS = (REPO / "models" / "artoo.json").exists()
needs_models = pytest.mark.skipif(not HAVE_MODELS, reason="models/ not exported")
TEXTS = ["<STOP> go", "hello"]


def cli(mod: str, *args: str, stdin: bytes | None = None, timeout: float = 120):
    env = dict(os.environ, PYTHONPATH=str(REPO))
    env.pop("ARTOO_MODELS", None)
    return subprocess.run([sys.executable, "-m", f"edge_runtime.{mod}", *args], input=stdin,
                          capture_output=True, cwd=REPO, env=env, timeout=timeout)


@pytest.fixture(scope="module")
def sent_wav(tmp_path_factory) -> Path:
    f = tmp_path_factory.mktemp("stdin") / "m.wav"
    r = cli("cli_tx", "--out", str(f), *TEXTS)
    assert r.returncode == 0, r.stderr
    return f


def texts(stdout: bytes) -> list[str]:
    return [json.loads(x)["text"] for x in stdout.decode().splitlines() if x.strip()]


@needs_models
def test_wav_through_a_pipe(sent_wav):
    # a real pipe (not a file redirect): what `arecord -t wav | artoo-rx --input -` gives
    cat = subprocess.Popen(["cat", str(sent_wav)], stdout=subprocess.PIPE)
    env = dict(os.environ, PYTHONPATH=str(REPO))
    env.pop("ARTOO_MODELS", None)
    r = subprocess.run([sys.executable, "-m", "edge_runtime.cli_rx", "--input", "-", "--json"],
                       stdin=cat.stdout, capture_output=True, cwd=REPO, env=env, timeout=120)
    cat.stdout.close()
    cat.wait()
    assert r.returncode == 0, r.stderr
    assert texts(r.stdout) == TEXTS


@needs_models
def test_raw_pcm_48k_stereo(sent_wav):
    x = audio_io.resample(audio_io.load_wav(sent_wav), 16000, 48000)
    stereo = np.stack([x, 0.5 * x], axis=1)
    pcm = np.clip(np.round(stereo * 32767), -32768, 32767).astype("<i2").tobytes()
    r = cli("cli_rx", "--input", "-", "--raw-rate", "48000", "--raw-channels", "2", "--json",
            stdin=pcm)
    assert r.returncode == 0, r.stderr
    assert texts(r.stdout) == TEXTS
    r = cli("cli_rx", "--input", "-", stdin=pcm)        # no header, no --raw-rate
    assert r.returncode == 2
    assert b"cannot read as audio" in r.stderr and b"--raw-rate" in r.stderr


def test_iter_audio_reads_open_files_and_raw_pcm(tmp_path):
    sr = 22050
    t = np.arange(sr) / sr
    x = (0.5 * np.sin(2 * np.pi * 440 * t)).astype(np.float32)
    f = tmp_path / "a.wav"
    audio_io.write_wav(f, x, sr)
    ref = audio_io.load_wav(f)                                   # 16 kHz, whole-file resample
    got = np.concatenate(list(audio_io.iter_audio(io.BytesIO(f.read_bytes()), 16000, 4096)))
    np.testing.assert_allclose(got, ref, atol=1e-6)
    pcm = np.clip(np.round(x.astype(np.float64) * 32768), -32768, 32767).astype("<i2")
    raw = np.concatenate(list(audio_io.iter_audio(io.BytesIO(pcm.tobytes()), 16000, 4096,
                                                  raw_rate=sr)))
    np.testing.assert_allclose(raw, ref, atol=1e-6)
    with open(f, "rb") as fh:                                    # a descriptor, as stdin is
        blocks = audio_io.iter_audio(fh, 16000, name="standard input")
        np.testing.assert_allclose(np.concatenate(list(blocks)), ref, atol=1e-6)
    with pytest.raises(audio_io.AudioIOError, match="standard input: cannot read as audio"):
        audio_io.iter_audio(io.BytesIO(pcm.tobytes()), 16000, name="standard input")


@pytest.mark.parametrize("args, stdin, needle", [
    (["--raw-rate", "16000"], b"", "--raw-rate and --raw-channels describe an --input"),
    (["--input", "-", "--raw-channels", "2"], b"", "--raw-channels needs --raw-rate"),
    (["--input", "-", "--raw-rate", "5"], b"\0\0", "unsupported raw PCM: 5 Hz"),
    (["--input", "-", "--raw-rate", "16000"], b"", "contains no audio"),
    (["--input", "-"], b"RIFF....WAVEjunk", "cannot read as audio"),
])
def test_usage_errors(args, stdin, needle):
    r = cli("cli_rx", *args, stdin=stdin, timeout=60)
    lines = r.stderr.decode().strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1 and needle in lines[0], r.stderr


@needs_models
def test_sigterm_while_the_writer_is_silent(sent_wav):
    """The writer sends a message, then nothing, and keeps the pipe open:
    SIGTERM still stops artoo-rx at once, with what it heard printed."""
    pcm = (np.clip(audio_io.load_wav(sent_wav), -1, 1) * 32767).astype("<i2").tobytes()
    env = dict(os.environ, PYTHONPATH=str(REPO))
    env.pop("ARTOO_MODELS", None)
    p = subprocess.Popen([sys.executable, "-m", "edge_runtime.cli_rx", "--input", "-",
                          "--raw-rate", "16000", "-v"], stdin=subprocess.PIPE,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=REPO, env=env)
    try:
        p.stdin.write(pcm)
        p.stdin.flush()
        line = p.stdout.readline()               # the first message: decoded as it arrived
        assert line.decode().strip() == TEXTS[0]
        time.sleep(0.3)
        t0 = time.monotonic()
        p.send_signal(signal.SIGTERM)
        out, err = p.communicate(timeout=10)
        assert time.monotonic() - t0 < 3.0
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    assert p.returncode == 0, err
    assert out.decode().split("\n")[0] == TEXTS[1]     # flushed at the stop
