"""--exec hooks (edge_runtime.hooks): arrival order, a bounded queue that
refuses loudly, a timeout that kills the hook's whole process group, output
to the log, and an end that either drains or kills. No models needed."""
from __future__ import annotations

import json
import logging
import os
import shlex
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import pytest

from edge_runtime import hooks

from helpers import wait_for

pytestmark = pytest.mark.skipif(os.name != "posix", reason="process groups, sh")


@dataclass
class Msg:
    text: str
    sender: int | None = 1
    dest: int | None = None
    seq: int | None = 0
    authenticated: bool = False

    def to_json(self) -> str:
        return json.dumps(asdict(self))


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # a zombie still answers kill(0): look at its state
    try:
        return Path(f"/proc/{pid}/stat").read_text().split()[2] != "Z"
    except OSError:
        return False


def test_hooks_run_in_arrival_order_and_none_is_dropped(tmp_path):
    inbox = tmp_path / "inbox"
    # a slow hook whose duration varies: concurrent hooks would reorder
    cmd = f'sleep 0.0$(( ARTOO_SEQ % 3 )); printf "%s\\n" "$ARTOO_TEXT" >> {shlex.quote(str(inbox))}'
    runner = hooks.HookRunner(cmd, timeout_s=5, queue_size=100)
    texts = [f"<GO> {i}" for i in range(12)]
    for i, t in enumerate(texts):
        assert runner.submit(Msg(t, seq=i % 16))
    runner.close(drain=True)
    assert inbox.read_text().splitlines() == texts
    assert runner.stats["run"] == 12 and runner.stats["refused"] == 0


def test_environment_and_stdin(tmp_path):
    out = tmp_path / "out"
    q = shlex.quote(str(out))
    cmd = (f'printf "%s\\n" "$ARTOO_TEXT" "$ARTOO_FROM" "$ARTOO_TO" "$ARTOO_SEQ" '
           f'"$ARTOO_AUTHENTICATED" > {q}; cat >> {q}')
    runner = hooks.HookRunner(cmd)
    m = Msg("/e?c/p?ss?d *", sender=5, dest=None, seq=9, authenticated=True)
    runner.submit(m)
    runner.close(drain=True)
    lines = out.read_text().splitlines()
    assert lines[:5] == ["/e?c/p?ss?d *", "5", "", "9", "1"]   # quoted: no globbing
    assert json.loads(lines[5]) == asdict(m)


def test_timeout_kills_the_whole_process_group(tmp_path, caplog):
    pids = tmp_path / "pids"
    # the hook leaves a background child behind and then hangs
    cmd = f"sleep 60 & echo $! > {shlex.quote(str(pids))}; sleep 60"
    runner = hooks.HookRunner(cmd, timeout_s=0.5)
    t0 = time.monotonic()
    with caplog.at_level(logging.INFO, logger="artoo-rx.exec"):
        runner.submit(Msg("hang"))
        runner.submit(Msg("after"))
        runner.close(drain=True)
    took = time.monotonic() - t0
    assert runner.stats["timed_out"] == 2 and runner.stats["run"] == 2
    assert took < 2 * (0.5 + hooks.KILL_GRACE_S) + 2
    child = int(pids.read_text().split()[0])
    assert wait_for(lambda: not alive(child), 3), "the hook's background child survived"
    assert "still running after 0.5 s; killing it" in caplog.text


def test_output_goes_to_the_log_with_a_cap(capfd, caplog):
    big = hooks.MAX_LOG_BYTES * 4
    cmd = f"echo to-stdout; echo to-stderr >&2; head -c {big} /dev/zero | tr '\\0' 'x' | fold -w 100"
    with caplog.at_level(logging.INFO, logger="artoo-rx.exec"):
        runner = hooks.HookRunner(cmd)
        runner.submit(Msg("chatty"))
        runner.close(drain=True)
    cap = capfd.readouterr()
    assert cap.out == ""                                    # nothing on our stdout
    assert "to-stdout" in caplog.text and "to-stderr" in caplog.text
    logged = sum(len(r.getMessage()) for r in caplog.records if "xxxx" in r.getMessage())
    assert logged <= hooks.MAX_LOG_BYTES * 2
    assert "more bytes (not logged)" in caplog.text


def test_the_bound_refuses_loudly_or_waits(tmp_path, caplog):
    inbox = tmp_path / "inbox"
    cmd = f'sleep 0.3; printf "%s\\n" "$ARTOO_TEXT" >> {shlex.quote(str(inbox))}'
    runner = hooks.HookRunner(cmd, queue_size=2)
    with caplog.at_level(logging.ERROR, logger="artoo-rx.exec"):
        accepted = [runner.submit(Msg(f"m{i}")) for i in range(6)]
    # one running (maybe not yet taken), two waiting: at least three refused
    assert accepted[:2] == [True, True] and accepted.count(False) >= 3
    assert runner.stats["refused"] == accepted.count(False)
    refused = [f"m{i}" for i, ok in enumerate(accepted) if not ok]
    assert all(f"NOT running the hook for {t!r}" in caplog.text for t in refused)
    t0 = time.monotonic()
    for i in range(6, 9):                                   # a recording: wait for room
        assert runner.submit(Msg(f"m{i}"), block=True)
    assert time.monotonic() - t0 > 0.25
    runner.close(drain=True)
    ran = inbox.read_text().splitlines()
    assert ran == [f"m{i}" for i, ok in enumerate(accepted) if ok] + ["m6", "m7", "m8"]


def test_close_without_drain_kills_and_reports(tmp_path, caplog):
    runner = hooks.HookRunner("sleep 60", timeout_s=60)
    for i in range(3):
        runner.submit(Msg(f"m{i}"))
    assert wait_for(lambda: runner.pending <= 2)
    t0 = time.monotonic()
    with caplog.at_level(logging.WARNING, logger="artoo-rx.exec"):
        runner.close(drain=False)
    assert time.monotonic() - t0 < hooks.KILL_GRACE_S * 2 + 1
    assert runner.stats["not_run"] == 2
    assert "2 queued hook(s) not run at exit" in caplog.text


def test_bad_arguments():
    with pytest.raises(ValueError):
        hooks.HookRunner("true", timeout_s=0)
    with pytest.raises(ValueError):
        hooks.HookRunner("true", queue_size=0)
