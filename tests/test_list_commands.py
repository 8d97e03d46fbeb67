"""artoo-tx --list-commands: the <CMD> tokens, one per line (--json: one
array); needs no models and no audio device."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

from edge_runtime.vocab import COMMANDS, encode

REPO = Path(__file__).resolve().parents[1]


def tx(*args: str) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(REPO), ARTOO_MODELS="/nonexistent")
    return subprocess.run([sys.executable, "-m", "edge_runtime.cli_tx", *args],
                          capture_output=True, text=True, cwd=REPO, env=env, timeout=60)


def test_plain_one_per_line():
    r = tx("--list-commands")
    assert r.returncode == 0 and r.stderr == "", r.stderr
    lines = r.stdout.splitlines()
    assert lines == [f"<{c}>" for c in COMMANDS] and lines[0] == "<STOP>"
    assert all(len(encode(t)) == 1 for t in lines)       # each is one token of the vocabulary


def test_json_array():
    r = tx("--list-commands", "--json")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout) == [f"<{c}>" for c in COMMANDS]
    assert len(r.stdout.splitlines()) == 1


def test_in_help():
    assert "--list-commands" in tx("--help").stdout
