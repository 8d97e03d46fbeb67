"""Recorded transmissions (tests/recordings/, see make_recordings.py and
manifest.json) through the receive loop, and a live transmit -> receive test
between two processes over the PulseAudio loopback.

* Every recording, fed to the streaming Receiver in 0.1 s chunks (as artoo-rx
  does) and flushed: exactly the manifest's messages arrive valid, in order,
  once each, and nothing else is valid. (A file marked hard in the manifest,
  made through rooms the models are known to miss, requires only the messages
  that decoded when it was made; nothing unsent may ever be valid there either.)
* ``artoo-rx --input`` (in process) prints the same messages as JSON lines.
* live (marker ``live``; skipped unless tests/audio_loopback/setup.sh is up):
  ``artoo-rx --device monitor --json`` and ``artoo-tx --device sink "<STOP> go"``
  as separate processes; the message must arrive valid within 10 s, and rx
  must exit within 1 s of SIGTERM.

Needs the exported models (models/artoo.json, or $ARTOO_MODELS): skipped otherwise.
"""
from __future__ import annotations

import json
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from edge_runtime import audio_io
from edge_runtime.config import AUDIO
from edge_runtime.inference import resolve_models_dir

REPO = Path(__file__).resolve().parents[1]
HERE = REPO / "tests" / "recordings"
MANIFEST = HERE / "manifest.json"
SR = AUDIO.sample_rate
CHUNK = int(0.1 * SR)

needs_models = pytest.mark.skipif(not (resolve_models_dir() / "artoo.json").is_file(),
                                  reason=f"no exported models in {resolve_models_dir()} (run artoo-export)")


def _entries() -> list[dict]:
    if not MANIFEST.is_file():
        return []
    return json.loads(MANIFEST.read_text())["files"]


ENTRIES = _entries()


@pytest.fixture(scope="module")
def bundle():
    from edge_runtime.inference import ModelBundle

    return ModelBundle.load(threads=1)


def test_manifest_describes_the_files():
    assert ENTRIES, "tests/recordings/manifest.json lists no recordings"
    total = 0
    for e in ENTRIES:
        p = HERE / e["file"]
        assert p.is_file(), p
        total += p.stat().st_size
        assert e["messages"] and all(isinstance(m, str) and m for m in e["messages"])
        assert set(e["required"]) <= set(e["messages"])
        assert e["condition"]
        import soundfile as sf

        info = sf.info(str(p))
        assert (info.samplerate, info.channels, info.subtype) == (SR, 1, "PCM_16"), info
        for s in e["sources"]:
            assert s["license"] and s["source"] and s["path"]
            if "CC-BY" in s["license"].replace(" ", "-").upper():
                assert s.get("attribution"), f"{e['file']}: CC-BY source without attribution"
    assert total <= 4_000_000, f"recordings total {total / 1e6:.2f} MB > 4 MB"
    assert any(e["channel"]["loopback"] for e in ENTRIES)
    assert any(e["channel"]["rir"] for e in ENTRIES) and any(e["channel"]["noise"] for e in ENTRIES)


@needs_models
@pytest.mark.parametrize("entry", ENTRIES, ids=[e["file"] for e in ENTRIES])
def test_recording_decodes(bundle, entry):
    from edge_runtime import Receiver

    wav = audio_io.load_wav(HERE / entry["file"])
    rx = Receiver(bundle=bundle)
    msgs = []
    for i in range(0, len(wav), CHUNK):
        msgs += rx.feed(wav[i: i + CHUNK])
    msgs += rx.flush()
    # in stream order (the receiver may emit a message that needed its full
    # window after a later one that decoded early)
    valid = sorted((m for m in msgs if m.valid), key=lambda m: m.start_s)
    texts = [m.text for m in valid]
    why = (f"{entry['file']} ({entry['condition']}): valid {texts}, "
           f"invalid {[m.text for m in msgs if not m.valid]}")
    # nothing valid that was not sent; the sent ones in order, each once
    rest = iter(entry["messages"])
    assert all(any(t == m for m in rest) for t in texts), why
    # every required message arrived (all of them, except in a 'hard' file)
    assert set(entry["required"]) <= set(texts), why
    if entry["required"] == entry["messages"]:
        assert texts == entry["messages"], why
    assert rx.stats["late"] == 0


@needs_models
def test_artoo_rx_input_prints_the_messages(capsys):
    from edge_runtime import cli_rx

    entry = next(e for e in ENTRIES if e["channel"]["loopback"] and e["required"] == e["messages"])
    assert cli_rx.main(["--input", str(HERE / entry["file"]), "--json"]) == 0
    lines = [json.loads(s) for s in capsys.readouterr().out.splitlines() if s.strip()]
    valid = sorted((m for m in lines if m["valid"]), key=lambda m: m["start_s"])
    assert [m["text"] for m in valid] == entry["messages"]


# ------------------------------------------------------------------------------- live
def _loopback_status() -> str | None:
    try:
        audio_io.find_device("sink", "output")
        audio_io.find_device("monitor", "input")
    except audio_io.AudioIOError as e:
        return str(e)
    return None


def _reader(stream, q: "queue.Queue[str | None]") -> None:
    for line in iter(stream.readline, ""):
        q.put(line)
    q.put(None)


@pytest.mark.live
@needs_models
def test_live_tx_rx_processes():
    reason = _loopback_status()
    if reason:
        pytest.skip(reason)
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""),
               PYTHONUNBUFFERED="1")
    rx = subprocess.Popen([sys.executable, "-m", "edge_runtime.cli_rx", "--device", "monitor", "--json", "-v"],
                          cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    out_q: queue.Queue = queue.Queue()
    err_q: queue.Queue = queue.Queue()
    threading.Thread(target=_reader, args=(rx.stdout, out_q), daemon=True).start()
    threading.Thread(target=_reader, args=(rx.stderr, err_q), daemon=True).start()
    err_lines: list[str] = []
    try:
        deadline = time.monotonic() + 60.0      # model load on a busy machine
        while not any("listening" in s for s in err_lines):
            assert rx.poll() is None, f"artoo-rx exited {rx.returncode}: {''.join(err_lines)}"
            assert time.monotonic() < deadline, f"artoo-rx not listening after 60 s: {''.join(err_lines)}"
            try:
                line = err_q.get(timeout=0.2)
            except queue.Empty:
                continue
            if line is not None:
                err_lines.append(line)
        time.sleep(2.0)                         # a monitor's first callback can take ~2 s
        got = None
        # One resend, only when artoo-tx itself reports an output underflow:
        # the host's audio starved the playback (seen under CI load) and the
        # air carried a damaged frame; that is not the loop under test.
        for attempt in range(2):
            tx = subprocess.run([sys.executable, "-m", "edge_runtime.cli_tx", "--device", "sink", "-v", "<STOP> go"],
                                cwd=REPO, env=env, capture_output=True, text=True, timeout=60)
            assert tx.returncode == 0, tx.stderr
            t_sent = time.monotonic()
            while got is None and time.monotonic() - t_sent < 10.0:
                try:
                    line = out_q.get(timeout=0.2)
                except queue.Empty:
                    continue
                if line is None:
                    break
                m = json.loads(line)
                if m["valid"]:
                    got = m
            if got is not None or "underflow" not in tx.stderr:
                break
        while True:
            try:
                line = err_q.get_nowait()
            except queue.Empty:
                break
            if line is not None:
                err_lines.append(line)
        assert got is not None, (f"no valid message within 10 s; artoo-rx log:\n{''.join(err_lines[-20:])}"
                                 f"artoo-tx log:\n{tx.stderr}")
        assert got["text"] == "<STOP> go" and got["tokens"]
        t0 = time.monotonic()
        rx.send_signal(signal.SIGTERM)
        rc = rx.wait(timeout=5.0)
        dt = time.monotonic() - t0
        assert rc == 0, f"artoo-rx exited {rc} on SIGTERM"
        assert dt < 1.0, f"artoo-rx took {dt:.2f} s to exit on SIGTERM"
    finally:
        if rx.poll() is None:
            rx.kill()
            rx.wait()
