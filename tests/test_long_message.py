"""Issue: a 1,500-character message round-trips exactly through --out and --input."""
import json
import subprocess
import sys
from pathlib import Path

import pytest

from edge_runtime import vocab

ROOT = Path(__file__).resolve().parent.parent
pytestmark = pytest.mark.skipif(not (ROOT / "models" / "artoo.json").exists(), reason="no shipped models")


def _text(n: int) -> str:
    words = "<STOP> go to bay 3, grab the red box (42 kg) and <ACK>! then <GOTO> dock #7; wait 5.5 s? ok".split()
    out, i = [], 0
    while len(" ".join(out)) < n:
        out.append(words[i % len(words)])
        i += 1
    return " ".join(out)[:n].rstrip()


def test_1500_character_message_round_trips(tmp_path):
    text = _text(1500)
    assert len(text) >= 1490
    wav = tmp_path / "long.wav"
    tx = subprocess.run([sys.executable, "-m", "edge_runtime.cli_tx", "--out", str(wav), text],
                        capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert tx.returncode == 0, tx.stderr
    rx = subprocess.run([sys.executable, "-m", "edge_runtime.cli_rx", "--input", str(wav), "--json", "--show-invalid"],
                        capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert rx.returncode == 0, rx.stderr
    msgs = [json.loads(line) for line in rx.stdout.splitlines() if line.strip()]
    valid = [m for m in msgs if m["valid"]]
    assert len(valid) == 1, [m["text"][:40] for m in msgs]
    assert valid[0]["text"] == vocab.decode(vocab.encode(text))
    assert valid[0]["segments"] >= 30
    # start_s is the first segment's chirp (just after the lead silence), even
    # though the message is longer on the air than the 60 s reassembly window
    assert valid[0]["end_s"] - valid[0]["start_s"] > 60
    assert 0.0 <= valid[0]["start_s"] < 0.5
