"""The transmit socket's contract: an idle connection blocks nobody, two
connections never play at once, at most TX_SLOTS load the models together.
The wrapper (deploy/artoo-service.py) runs a stand-in artoo-tx that uses the
real stdin reader and play lock but only pretends to play, so no audio device
or model is needed. And the stdin reader itself, on real pipes."""
from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import pytest

from edge_runtime import cli_tx
from edge_runtime.playlock import PlayLock

from helpers import wait_for

REPO = Path(__file__).resolve().parents[1]
WRAPPER = REPO / "deploy" / "artoo-service.py"
PLAY_S = 0.5

pytestmark = pytest.mark.skipif(sys.platform != "linux", reason="flock, pipes")


def _wrapper():
    spec = importlib.util.spec_from_file_location("artoo_service", WRAPPER)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture
def fake_tx(tmp_path):
    """A prefix whose bin/artoo-tx reads stdin with the real reader and
    'plays' each line for PLAY_S under the real lock, logging what it does."""
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    exe = bin_dir / "artoo-tx"
    exe.write_text(textwrap.dedent(f"""\
        #!{sys.executable}
        import argparse, os, sys, time
        sys.path.insert(0, {str(REPO)!r})
        from edge_runtime import cli_tx
        from edge_runtime.playlock import PlayLock
        ap = argparse.ArgumentParser()
        ap.add_argument("--lock")
        ap.add_argument("--idle-timeout", type=float)
        a, _ = ap.parse_known_args()
        log = open(os.environ["LOG"], "a", buffering=1)
        log.write(f"up {{os.getpid()}} {{time.time()}}\\n")
        lock = PlayLock(a.lock)
        for line in cli_tx._stdin_lines(a.idle_timeout):
            with lock:
                log.write(f"start {{line}} {{time.time()}}\\n")
                time.sleep({PLAY_S})
                log.write(f"end {{line}} {{time.time()}}\\n")
        time.sleep(float(os.environ.get("LINGER", "0")))
        log.write(f"exit {{os.getpid()}} {{time.time()}}\\n")
        """))
    exe.chmod(0o755)
    log = tmp_path / "log"
    env = dict(os.environ, STATE_DIRECTORY=str(tmp_path), LOG=str(log),
               ARTOO_CONFIG=str(tmp_path / "none.toml"))
    cmd = [sys.executable, str(WRAPPER), "tx", "--prefix", str(tmp_path)]
    return cmd, env, log


def events(log: Path) -> list[tuple[str, str, float]]:
    return [(e[0], e[1], float(e[2])) for e in (ln.split() for ln in log.read_text().splitlines())]


def test_wrapper_passes_the_lock_and_the_idle_timeout(fake_tx, tmp_path):
    cmd, env, _ = fake_tx
    r = subprocess.run(cmd + ["--print-argv"], env=env, capture_output=True, text=True, timeout=30)
    assert r.returncode == 0, r.stderr
    w = _wrapper()
    assert f"--lock {tmp_path}/tx.lock --idle-timeout {w.TX_IDLE_S:g} -" in r.stdout


def test_an_idle_connection_blocks_nobody(fake_tx):
    cmd, env, log = fake_tx
    a = subprocess.Popen(cmd, env=env, stdin=subprocess.PIPE, stderr=subprocess.DEVNULL)
    a.stdin.write(b"first\n")
    a.stdin.flush()                              # ...and the client stays connected
    # the second sender arrives while the first message is playing
    assert wait_for(lambda: log.exists() and "start first" in log.read_text(), 30)
    b = subprocess.Popen(cmd, env=env, stdin=subprocess.PIPE, stderr=subprocess.DEVNULL)
    b.communicate(b"second\n", timeout=30)
    assert b.returncode == 0
    ev = {(k, t): ts for k, t, ts in events(log)}
    # the second message waits only for the first one's playback
    assert ev[("start", "second")] >= ev[("end", "first")] - 0.01
    assert ev[("start", "second")] - ev[("end", "first")] < 1.0
    t0 = time.time()
    assert a.wait(timeout=30) == 0               # the idle client is closed by the timeout
    idle = _wrapper().TX_IDLE_S
    assert time.time() - t0 <= idle + 2
    assert a.stdin is not None
    a.stdin.close()


def test_at_most_tx_slots_connections_start_together(fake_tx):
    cmd, env, log = fake_tx
    env = dict(env, LINGER="1.0")               # each holds its slot for a second
    procs = [subprocess.Popen(cmd, env=env, stdin=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
             for _ in range(4)]
    assert [p.wait(timeout=60) for p in procs] == [0] * 4
    spans = {}
    for kind, pid, ts in events(log):
        if kind in ("up", "exit"):
            spans.setdefault(pid, []).append(ts)
    assert len(spans) == 4
    edges = sorted([(s[0], 1) for s in spans.values()] + [(s[1], -1) for s in spans.values()],
                   key=lambda e: (e[0], e[1]))
    running = peak = 0
    for _, d in edges:
        running += d
        peak = max(peak, running)
    assert peak <= _wrapper().TX_SLOTS


# ---------------------------------------------------------------- the stdin reader
def _read_lines(payload_writer, idle_s):
    r, w = os.pipe()
    got: list[str] = []
    old = sys.stdin
    sys.stdin = os.fdopen(r, "r")
    try:
        th = threading.Thread(target=payload_writer, args=(w,), daemon=True)
        th.start()
        t0 = time.monotonic()
        got = list(cli_tx._stdin_lines(idle_s))
        took = time.monotonic() - t0
    finally:
        sys.stdin.close()
        sys.stdin = old
    return got, took


def test_stdin_reader_stops_when_idle():
    def writer(w):
        os.write(w, b"one\r\ntwo\nthree")             # the last one not yet ended
        time.sleep(5)                                  # still connected, silent
        os.close(w)
    got, took = _read_lines(writer, 0.5)
    assert got == ["one", "two", "three"] and took < 2


def test_stdin_reader_cuts_an_endless_line():
    big = b"x" * (cli_tx.MAX_LINE_BYTES * 3)

    def writer(w):
        with os.fdopen(w, "wb") as f:
            f.write(big + b"\n<STOP> go\n")
    got, _ = _read_lines(writer, 5)
    assert len(got) == 2 and got[1] == "<STOP> go"
    assert len(got[0]) == cli_tx.MAX_LINE_BYTES      # reported as too long, not held whole


def test_play_lock_excludes(tmp_path):
    path = tmp_path / "tx.lock"
    a, b = PlayLock(path), PlayLock(path)
    order = []

    def other():
        with b:
            order.append("b")
    with a:
        th = threading.Thread(target=other)
        th.start()
        time.sleep(0.2)
        order.append("a")
    th.join(5)
    assert order == ["a", "b"]
    with PlayLock(None):                               # no path: no lock
        pass
    with pytest.raises(OSError, match="cannot open the play lock"):
        PlayLock(tmp_path / "no" / "dir" / "lock")


def test_stdin_reader_takes_a_regular_file(tmp_path):
    f = tmp_path / "lines.txt"
    f.write_text("go\n<STOP>\n")
    old = sys.stdin
    with open(f) as sys.stdin:
        try:
            assert list(cli_tx._stdin_lines(0.5)) == ["go", "<STOP>"]
        finally:
            sys.stdin = old


def test_a_broken_config_is_told_to_the_socket_client(tmp_path):
    import json
    import socket

    cfg = tmp_path / "artoo.toml"
    cfg.write_text("[tx]\nfec = 9\n")
    ours, theirs = socket.socketpair()
    env = dict(os.environ, STATE_DIRECTORY=str(tmp_path), ARTOO_CONFIG=str(cfg))
    with ours, theirs:
        r = subprocess.run([sys.executable, str(WRAPPER), "tx", "--prefix", str(tmp_path)],
                           env=env, stdin=theirs, stdout=theirs, stderr=subprocess.PIPE,
                           text=True, timeout=30)
        theirs.close()
        got = ours.makefile().readline()
    assert r.returncode == 2 and "tx.fec" in r.stderr
    line = json.loads(got)
    assert line["exit"] == 2 and "tx.fec: expected 1, 2 or 3" in line["error"]
