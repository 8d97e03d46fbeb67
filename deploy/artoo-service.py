#!/usr/bin/env python3
"""artoo-service: start artoo-rx / artoo-tx with the settings in /etc/artoo/artoo.toml.

The systemd units run this with the venv's interpreter:

    ExecStart=/opt/artoo/bin/python3 /opt/artoo/bin/artoo-service rx
    ExecStart=/opt/artoo/bin/python3 /opt/artoo/bin/artoo-service tx

Why a wrapper and not an EnvironmentFile: the config is TOML (typed values, a
list of extra arguments, an exec hook with spaces and quotes in it), which an
EnvironmentFile cannot express without a second quoting layer, and systemd 252
(Debian 12) has no restart backoff of its own (RestartSteps= needs 254). The
wrapper therefore

* turns the TOML into command-line flags (only the settings that are set; a
  flag that the installed CLI does not have is skipped with a warning, so a
  config never stops the service from starting);
* rx: backs off between crash restarts (2, 4, 8 ... 60 s on top of
  RestartSec=), e.g. while the USB microphone is unplugged, and resets once the
  receiver has run for a minute;
* tx: holds an exclusive lock while transmitting, so two connections to
  /run/artoo/tx.sock never play over each other.

`artoo-service rx --print-argv` prints the command it would run and exits.
Standard library only (tomllib: Python >= 3.11, as on Debian 12).
"""
from __future__ import annotations

import argparse
import fcntl
import importlib.util
import json
import os
import shlex
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

DEFAULT_CONFIG = "/etc/artoo/artoo.toml"
BACKOFF_BASE_S = 2.0
BACKOFF_MAX_S = 60.0
STABLE_AFTER_S = 60.0  # a run this long resets the backoff

# Config key -> (flag candidates, tool). The first candidate that appears in
# the CLI's source is used; see _supported().
VALUE_FLAGS = {
    "rx": {"input_gain": ("--gain", "--input-gain"), "id": ("--id",), "key": ("--key",),
           "accept_from": ("--accept-from",)},
    "tx": {"volume": ("--volume",), "id": ("--id",), "key": ("--key",), "fec": ("--fec",),
           "to": ("--to",)},
}
MODEL_FLAGS = ("--models", "--model-dir", "--models-dir")


def log(msg: str) -> None:
    print(f"artoo-service: {msg}", file=sys.stderr, flush=True)


def load_config(path: str) -> dict:
    try:
        import tomllib  # Python >= 3.11
    except ModuleNotFoundError:  # pragma: no cover - Debian 12 has 3.11
        import tomli as tomllib  # type: ignore[no-redef]
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        log(f"{path} not found; using built-in defaults")
        return {}


def setting(cfg: dict, tool: str, key: str, default=None):
    """[rx]/[tx] table first, then the top level."""
    section = cfg.get(tool, {})
    if isinstance(section, dict) and section.get(key) not in (None, ""):
        return section[key]
    value = cfg.get(key)
    return default if value in (None, "") else value


def _runtime_source() -> str | None:
    """The text of the installed edge_runtime package (all its modules: a CLI
    may define its options in a shared module). Read, not imported: importing
    the CLI pulls in onnxruntime, which takes seconds on a Pi Zero."""
    try:
        spec = importlib.util.find_spec("edge_runtime")
    except (ImportError, ValueError):
        return None
    if spec is None or not spec.submodule_search_locations:
        return None
    parts = []
    for location in spec.submodule_search_locations:
        for path in sorted(Path(location).rglob("*.py")):
            try:
                parts.append(path.read_text(encoding="utf-8", errors="replace"))
            except OSError:
                pass
    return "\n".join(parts) or None


def _supported(source: str | None, candidates: tuple[str, ...]) -> str | None:
    """The first candidate flag that the edge runtime defines."""
    if source is None:
        return candidates[0]  # cannot tell: trust the documented name
    for flag in candidates:
        if f'"{flag}"' in source or f"'{flag}'" in source:
            return flag
    return None


def build_argv(tool: str, cfg: dict, prefix: str) -> list[str]:
    exe = os.path.join(prefix, "bin", f"artoo-{tool}")
    if not os.path.exists(exe):
        exe = shutil.which(f"artoo-{tool}") or exe
    argv = [exe]
    source = _runtime_source()

    models = setting(cfg, tool, "models_dir", os.path.join(prefix, "models"))
    flag = _supported(source, MODEL_FLAGS) if source is not None else None
    if flag and os.path.isdir(models):
        argv += [flag, str(models)]

    device = setting(cfg, tool, "device")
    if device:
        argv += ["--device", str(device)]

    for key, candidates in VALUE_FLAGS[tool].items():
        value = setting(cfg, tool, key)
        if value is None:
            continue
        flag = _supported(source, candidates)
        if flag is None:
            log(f"artoo-{tool} has no {'/'.join(candidates)} option; "
                f"ignoring {key} = {value!r}")
            continue
        if isinstance(value, list):       # accept_from = [1, 5]
            value = ",".join(str(v) for v in value)
        argv += [flag, str(value)]

    if tool == "rx":
        fmt = str(setting(cfg, "rx", "output", "json")).lower()
        if fmt == "json":
            argv.append("--json")
        elif fmt != "text":
            log(f"output = {fmt!r} is neither 'json' nor 'text'; using text")
        hook = setting(cfg, "rx", "exec")
        if hook:
            argv += ["--exec", str(hook)]
        if setting(cfg, "rx", "ack", False) is True:
            # acknowledge on the speaker the transmit socket uses
            argv += ["--ack-device", str(setting(cfg, "tx", "device") or "default")]
    else:
        if setting(cfg, "tx", "reliable", False) is True:
            if setting(cfg, "tx", "to") is None:
                log("reliable = true needs `to` (broadcasts are never acknowledged); "
                    "sending without acknowledgements")
            else:
                # the delivery result goes back to the socket client as a JSON line
                argv += ["--reliable", "--listen", str(setting(cfg, "rx", "device") or "default"),
                         "--json"]
        argv.append("-")  # one message per line on stdin (the socket)

    extra = setting(cfg, tool, "extra_args", [])
    if isinstance(extra, str):
        extra = shlex.split(extra)
    argv += [str(a) for a in extra]
    return argv


def _state_dir() -> Path:
    # systemd sets $STATE_DIRECTORY for StateDirectory=artoo (/var/lib/artoo).
    return Path(os.environ.get("STATE_DIRECTORY", "/var/lib/artoo").split(":")[0])


def _read_failures(path: Path) -> int:
    try:
        return int(json.loads(path.read_text())["failures"])
    except (OSError, ValueError, KeyError, TypeError):
        return 0


def _write_failures(path: Path, n: int) -> None:
    try:
        path.write_text(json.dumps({"failures": n, "time": time.time()}))
    except OSError as exc:
        log(f"cannot record restart state in {path}: {exc}")


def run_rx(argv: list[str], env: dict) -> int:
    state = _state_dir() / "rx-backoff.json"
    failures = _read_failures(state)
    if failures:
        delay = min(BACKOFF_BASE_S * 2 ** (failures - 1), BACKOFF_MAX_S)
        log(f"{failures} failed start(s) in a row; waiting {delay:.0f} s")
        time.sleep(delay)

    stopping = False
    try:
        child = subprocess.Popen(argv, env=env)
    except OSError as exc:
        log(f"cannot start {argv[0]}: {exc}")
        _write_failures(state, failures + 1)
        return 127

    def forward(signum, _frame):
        nonlocal stopping
        stopping = True
        child.send_signal(signum)

    for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP):
        signal.signal(sig, forward)
    started = time.monotonic()
    rc = child.wait()
    ran = time.monotonic() - started

    if stopping or rc == 0 or ran >= STABLE_AFTER_S:
        _write_failures(state, 0)
    else:
        _write_failures(state, failures + 1)
    if stopping:
        return 0  # asked to stop: a clean stop, not a failure
    if rc < 0:
        log(f"artoo-rx killed by signal {-rc}")
        return 128 - rc
    return rc


def run_tx(argv: list[str], env: dict) -> int:
    lock_path = _state_dir() / "tx.lock"
    try:
        fd = os.open(lock_path, os.O_CREAT | os.O_RDWR, 0o660)
    except OSError as exc:
        log(f"cannot open {lock_path} ({exc}); transmitting without the lock")
    else:
        fcntl.flock(fd, fcntl.LOCK_EX)  # wait for any other transmission
        os.set_inheritable(fd, True)  # held by artoo-tx until it exits
    os.execve(argv[0], argv, env)
    return 127  # not reached


def main(args: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="artoo-service", description=__doc__.split("\n")[0])
    ap.add_argument("tool", choices=("rx", "tx"))
    ap.add_argument("--config", default=os.environ.get("ARTOO_CONFIG", DEFAULT_CONFIG))
    ap.add_argument("--prefix", default=sys.prefix, help="the venv (default: this interpreter's)")
    ap.add_argument("--print-argv", action="store_true", help="print the command and exit")
    ns = ap.parse_args(args)

    cfg = load_config(ns.config)
    argv = build_argv(ns.tool, cfg, ns.prefix)
    env = dict(os.environ)
    env.setdefault("PYTHONUNBUFFERED", "1")
    # per-sender sequence numbers and the replay table live in StateDirectory=
    env.setdefault("ARTOO_STATE_DIR", str(_state_dir()))
    env.setdefault("ARTOO_MODELS", str(setting(cfg, ns.tool, "models_dir",
                                               os.path.join(ns.prefix, "models"))))
    if ns.print_argv:
        print(shlex.join(argv))
        return 0
    log("exec " + shlex.join(argv))
    return run_rx(argv, env) if ns.tool == "rx" else run_tx(argv, env)


if __name__ == "__main__":
    sys.exit(main())
