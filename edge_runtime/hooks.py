"""The --exec hook: one command per delivered message, in arrival order.

Why one worker and a queue rather than a process per message: a robot's
command handler must see ``<STOP>`` after the ``go`` that preceded it, and a
slow hook must never make the receiver skip a message. So

* hooks run one at a time, in the order the messages arrived;
* the queue holds ``queue_size`` messages. At the bound the receiver's
  choice depends on where the audio comes from: a recording (``block=True``)
  waits for room, since nothing is lost by waiting; a live microphone cannot
  wait without losing audio, so the message is refused by the hook *loudly*
  (an ERROR line naming it, and ``stats["refused"]``); it was still printed on
  stdout;
* each hook runs in its own process group with ``timeout_s``; at the timeout
  the whole group gets SIGTERM, then SIGKILL after ``KILL_GRACE_S``;
* the hook's stdout and stderr go to the log (line by line, at most
  ``MAX_LOG_BYTES`` per hook), never into the JSON stream on our stdout;
* :meth:`HookRunner.close` either drains the queue (``drain=True``: end of a
  recording) or kills the running hook and reports what was not run.

Environment of a hook: ``ARTOO_TEXT``, ``ARTOO_FROM``, ``ARTOO_TO`` ("" for a
broadcast), ``ARTOO_SEQ``, ``ARTOO_AUTHENTICATED`` ("1"/"0"); the message JSON
(one line) on standard input. Quote the variables: ``"$ARTOO_TEXT"``.
"""
from __future__ import annotations

import logging
import os
import queue
import signal
import subprocess
import threading
import time
from dataclasses import dataclass
from typing import Any

log = logging.getLogger("artoo-rx.exec")

DEFAULT_TIMEOUT_S = 10.0
DEFAULT_QUEUE = 100
KILL_GRACE_S = 1.0
MAX_LOG_BYTES = 64 * 1024       # a chatty hook must not flood the journal either
_STOP = object()


@dataclass(frozen=True)
class HookJob:
    text: str
    json_line: str
    env: dict[str, str]


def job_for(message: Any) -> HookJob:
    """The environment and stdin of one message's hook."""
    env = {
        "ARTOO_TEXT": message.text,
        "ARTOO_FROM": "" if message.sender is None else str(message.sender),
        "ARTOO_TO": "" if message.dest is None else str(message.dest),
        "ARTOO_SEQ": "" if message.seq is None else str(message.seq),
        "ARTOO_AUTHENTICATED": "1" if getattr(message, "authenticated", False) else "0",
    }
    return HookJob(message.text, message.to_json(), env)


class HookRunner:
    """Runs ``command`` (a shell command line) for each submitted message."""

    def __init__(self, command: str, timeout_s: float = DEFAULT_TIMEOUT_S,
                 queue_size: int = DEFAULT_QUEUE) -> None:
        if timeout_s <= 0:
            raise ValueError("hook timeout must be > 0")
        if queue_size < 1:
            raise ValueError("hook queue size must be >= 1")
        self.command, self.timeout_s = command, float(timeout_s)
        if log.getEffectiveLevel() > logging.INFO:
            log.setLevel(logging.INFO)   # the hook's own output is shown without -v
        self._queue: queue.Queue = queue.Queue(maxsize=queue_size)
        self._lock = threading.Lock()
        self._running: subprocess.Popen | None = None
        self._abandon = threading.Event()
        self.stats = {"run": 0, "failed": 0, "timed_out": 0, "refused": 0, "not_run": 0}
        self._worker = threading.Thread(target=self._work, name="artoo-exec", daemon=True)
        self._worker.start()

    # -------------------------------------------------------------- producer side
    def submit(self, message: Any, block: bool = False) -> bool:
        """Queue the hook for ``message``; False if refused at the bound."""
        job = job_for(message)
        if block:
            self._queue.put(job)
            return True
        try:
            self._queue.put_nowait(job)
            return True
        except queue.Full:
            self.stats["refused"] += 1
            log.error("--exec: %d hooks already queued; NOT running the hook for %r "
                      "(the message was printed; raise --exec-queue or speed up the hook)",
                      self._queue.qsize(), job.text)
            return False

    @property
    def pending(self) -> int:
        return self._queue.qsize()

    def close(self, drain: bool) -> None:
        """Stop the worker. ``drain``: run every queued hook first (each still
        bounded by the timeout); otherwise kill the running one and report the
        queued ones as not run."""
        if not drain:
            self._abandon.set()
            with self._lock:
                proc = self._running
            if proc is not None:
                _kill_group(proc, "artoo-rx is stopping")
        self._queue.put(_STOP)   # after every queued job: FIFO
        self._worker.join()
        if self.stats["not_run"]:
            log.warning("--exec: %d queued hook(s) not run at exit", self.stats["not_run"])

    # -------------------------------------------------------------- worker side
    def _work(self) -> None:
        while True:
            job = self._queue.get()
            if job is _STOP:
                return
            if self._abandon.is_set():
                self.stats["not_run"] += 1
                log.warning("--exec: not running the hook for %r (stopping)", job.text)
                continue
            self._run(job)

    def _run(self, job: HookJob) -> None:
        try:
            proc = subprocess.Popen(
                self.command, shell=True, env={**os.environ, **job.env},
                stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                start_new_session=True)     # its own process group: the timeout kills all of it
        except OSError as e:
            self.stats["failed"] += 1
            log.error("--exec: cannot run %r: %s", self.command, e)
            return
        with self._lock:
            self._running = proc
        reader = threading.Thread(target=_log_output, args=(proc, job.text), daemon=True)
        reader.start()
        try:
            assert proc.stdin is not None
            proc.stdin.write((job.json_line + "\n").encode("utf-8"))
            proc.stdin.close()
        except OSError:  # the command did not read its stdin: fine
            pass
        t0 = time.monotonic()
        try:
            rc = proc.wait(timeout=self.timeout_s)
        except subprocess.TimeoutExpired:
            self.stats["timed_out"] += 1
            log.error("--exec: hook for %r still running after %.1f s; killing it",
                      job.text, self.timeout_s)
            _kill_group(proc, "timeout")
            rc = proc.returncode
        with self._lock:
            self._running = None
        reader.join(timeout=KILL_GRACE_S)
        self.stats["run"] += 1
        if rc != 0 and not self._abandon.is_set():
            self.stats["failed"] += 1
            log.warning("--exec: hook for %r exited with status %s after %.2f s",
                        job.text, rc, time.monotonic() - t0)


def _kill_group(proc: subprocess.Popen, why: str) -> None:
    """SIGTERM to the hook's process group, SIGKILL if it outlives the grace."""
    for sig in (signal.SIGTERM, signal.SIGKILL):
        try:
            os.killpg(proc.pid, sig)
        except (ProcessLookupError, PermissionError):
            pass
        try:
            proc.wait(timeout=KILL_GRACE_S)
            return
        except subprocess.TimeoutExpired:
            log.warning("--exec: hook (pid %d) ignored SIGTERM (%s); SIGKILL", proc.pid, why)
    proc.wait()


def _log_output(proc: subprocess.Popen, text: str) -> None:
    """The hook's output, a line per log record; beyond MAX_LOG_BYTES read and
    counted, not logged (a hook that floods must not block on a full pipe)."""
    assert proc.stdout is not None
    logged = discarded = 0
    for raw in proc.stdout:
        if logged < MAX_LOG_BYTES:
            logged += len(raw)
            log.info("hook[%r]: %s", text, raw.decode("utf-8", "replace").rstrip("\n"))
        else:
            discarded += len(raw)
    if discarded:
        log.warning("--exec: hook for %r wrote %d more bytes (not logged)", text, discarded)
