"""examples/: send.py into a file (decoded by artoo-rx), and send.py playing
on the loopback's "sink" while receive_from_microphone.py listens on its
"monitor" (skipped without the loopback); each example stays short."""
from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
EXAMPLES = REPO / "examples"
HAVE_MODELS = (REPO / "models" / "artoo.json").exists()
pytestmark = pytest.mark.skipif(not HAVE_MODELS, reason="models/ not exported")
ENV = {k: v for k, v in os.environ.items() if k != "ARTOO_MODELS"} | {"PYTHONPATH": str(REPO)}


def py(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, *args], capture_output=True, text=True, cwd=REPO,
                          env=ENV, timeout=timeout)


def unique_text() -> str:
    """Other tests may share the loopback's air: ours is told apart by its digits."""
    return f"<STOP> example {random.randrange(10**5):05d}"


@pytest.mark.parametrize("name", ["send.py", "receive_from_microphone.py", "ping_pong.py"])
def test_examples_are_short(name):
    assert len((EXAMPLES / name).read_text().splitlines()) <= 40


def test_send_to_a_file(tmp_path):
    text, wav = unique_text(), tmp_path / "m.wav"
    r = py(str(EXAMPLES / "send.py"), "--out", str(wav), text)
    assert r.returncode == 0, r.stderr
    r = py("-m", "edge_runtime.cli_rx", "--input", str(wav))
    assert r.returncode == 0, r.stderr
    assert r.stdout.splitlines() == [text]


@pytest.mark.live
def test_send_and_receive_on_the_loopback(loopback):
    loopback()
    text = unique_text()
    rx = subprocess.Popen([sys.executable, str(EXAMPLES / "receive_from_microphone.py"),
                           "--device", "monitor"], stdout=subprocess.PIPE,
                          stderr=subprocess.PIPE, text=True, cwd=REPO, env=ENV)
    lines: list[str] = []
    heard = threading.Event()

    def read() -> None:
        for line in rx.stdout:
            lines.append(line.rstrip("\n"))
            if lines[-1] == text:
                heard.set()

    try:
        # said once the first block has arrived (a PulseAudio monitor delivers
        # it late, later still on a loaded machine), so nothing sent is missed
        assert "listening on monitor" in rx.stderr.readline()
        threading.Thread(target=read, daemon=True).start()
        time.sleep(0.5)
        r = py(str(EXAMPLES / "send.py"), "--device", "sink", text)
        assert r.returncode == 0, r.stderr
        assert heard.wait(20), (lines, rx.poll())
        rx.send_signal(signal.SIGINT)                             # Ctrl-C: a clean exit
        assert rx.wait(10) == 0
    finally:
        if rx.poll() is None:
            rx.kill()
            rx.wait()
    assert text in lines
