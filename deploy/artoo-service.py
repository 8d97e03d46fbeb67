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

* checks the TOML first: bad syntax, an unknown key or a wrong type is a
  usage error, reported as one line naming the file, the key and what it
  expects, exit status 2 (the units say RestartPreventExitStatus=2, so systemd
  does not restart into the same error; rx exits before its backoff);
* turns it into command-line flags (only the settings that are set; a flag
  that the installed CLI does not have is skipped with a warning, so a newer
  config never stops an older runtime from starting);
* rx: backs off between crash restarts (2, 4, 8 ... 60 s on top of
  RestartSec=), e.g. while the USB microphone is unplugged, and resets once the
  receiver has run for a minute;
* tx: passes artoo-tx `--lock` (an exclusive lock held while playing each
  message, so two connections to /run/artoo/tx.sock never play over each
  other, and an idle one blocks nobody) and `--idle-timeout`, and lets at most
  TX_SLOTS connections load the models at once.

`artoo-service rx --print-argv` checks the config, prints the command it would
run and exits (0, or 2 with the error).
Standard library only (tomllib: Python >= 3.11, as on Debian 12).
"""
from __future__ import annotations

import argparse
import difflib
import fcntl
import importlib.util
import json
import math
import os
import shlex
import shutil
import signal
import stat
import subprocess
import sys
import time
from pathlib import Path

DEFAULT_CONFIG = "/etc/artoo/artoo.toml"
BACKOFF_BASE_S = 2.0
BACKOFF_MAX_S = 60.0
STABLE_AFTER_S = 60.0  # a run this long resets the backoff
# Transmit: artoo-tx holds tx.lock only while it plays, so an idle connection
# blocks nobody; after TX_IDLE_S without a line it ends. At most TX_SLOTS
# connections load the models at once (about 100 MiB each: a Pi Zero 2W has
# 512 MB); the others wait in this small wrapper.
TX_IDLE_S = 5.0
TX_SLOTS = 2

# Config key -> (flag candidates, tool). The first candidate that appears in
# the CLI's source is used; see _supported().
VALUE_FLAGS = {
    "rx": {"input_gain": ("--gain", "--input-gain"), "id": ("--id",), "key": ("--key",),
           "accept_from": ("--accept-from",)},
    "tx": {"volume": ("--volume",), "id": ("--id",), "key": ("--key",), "fec": ("--fec",),
           "to": ("--to",), "profile": ("--profile",)},
}
MODEL_FLAGS = ("--models", "--model-dir", "--models-dir")


def log(msg: str) -> None:
    print(f"artoo-service: {msg}", file=sys.stderr, flush=True)


# --- config validation --------------------------------------------------------

EXIT_USAGE = 2  # a malformed config; RestartPreventExitStatus=2 in both units


class ConfigError(Exception):
    """A malformed config file: the one-line message, the service exits 2."""


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)  # TOML true is no id


def _is_number(v) -> bool:
    return (isinstance(v, (int, float)) and not isinstance(v, bool)
            and math.isfinite(v))


def _robot_id(hi: int):
    return lambda v: _is_int(v) and 0 <= v <= hi


def _gain(v) -> bool:
    if isinstance(v, str):  # decibels, as `artoo-rx --input-gain 6dB`
        t = v.strip().lower().replace(" ", "")
        try:
            return t.endswith("db") and math.isfinite(float(t[:-2]))
        except ValueError:
            return False
    return _is_number(v) and v > 0


def _args(v) -> bool:
    if isinstance(v, str):  # one string: split like a shell command line
        try:
            shlex.split(v)
        except ValueError:  # an unbalanced quote
            return False
        return True
    return isinstance(v, list) and all(isinstance(a, str) for a in v)


# edge_runtime.profiles.PROFILES, by name (this script imports nothing of
# edge_runtime before it execs a CLI; tests/test_deploy.py keeps them equal).
PROFILE_NAMES = ("fast", "normal", "robust")
# Every key artoo-service reads: (check, what it expects). "" means "not set"
# for every key (the CLI's default applies), so the checks never see it.
SCHEMA = {
    "device": (lambda v: isinstance(v, str) or (_is_int(v) and v >= 0),
               'a device name substring such as "usb" or "hw:2,0" (a string), '
               'or a PortAudio device index'),
    "id": (_robot_id(63), 'a robot id 0..63 (an integer), or "" for none'),
    "key": (lambda v: isinstance(v, str),
            'the path of the key file (a string such as "/etc/artoo/key"), or "" for none'),
    "models_dir": (lambda v: isinstance(v, str), "a directory (a string)"),
    "accept_from": (lambda v: isinstance(v, list) and all(_robot_id(63)(x) for x in v),
                    'a list of robot ids 0..63 such as [1, 5], or [] / "" for anyone'),
    "input_gain": (_gain, 'a number > 0 (1.0 = unchanged), or decibels as a string such as "6dB"'),
    "output": (lambda v: isinstance(v, str) and v.lower() in ("json", "text"), '"json" or "text"'),
    "exec": (lambda v: isinstance(v, str), 'a command line (a string), or "" for no hook'),
    "ack": (lambda v: isinstance(v, bool), "true or false"),
    "extra_args": (_args, 'a list of strings such as ["--threads", "2"], or one string '
                          "split like a shell command line (balanced quotes)"),
    "fec": (lambda v: _is_int(v) and v in (1, 2, 3), "1, 2 or 3"),
    "profile": (lambda v: isinstance(v, str) and v in PROFILE_NAMES,
                '"fast", "normal" or "robust"'),
    "to": (_robot_id(62), 'a robot id 0..62 (an integer), or "" for broadcast'),
    "reliable": (lambda v: isinstance(v, bool), "true or false"),
    "volume": (lambda v: _is_number(v) and 0.0 <= v <= 1.0, "a number 0.0..1.0"),
}
_SHARED = ("device", "id", "key", "models_dir", "extra_args")
SECTION_KEYS = {
    "rx": _SHARED + ("accept_from", "input_gain", "output", "exec", "ack"),
    "tx": _SHARED + ("fec", "profile", "to", "reliable", "volume"),
}
# Top-level settings apply to both directions, so any key may stand there.
TOP_KEYS = tuple(SCHEMA)


def _show(v, limit: int = 60) -> str:
    """A value as TOML spells it, on one line."""
    if isinstance(v, bool):
        text = "true" if v else "false"
    elif isinstance(v, str):
        text = json.dumps(v, ensure_ascii=False)
    elif isinstance(v, list):
        text = "[" + ", ".join(_show(x, limit) for x in v) + "]"
    elif isinstance(v, dict):
        text = "a table"
    else:
        text = str(v)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _unknown(where: str, key: str) -> ConfigError:
    """Unknown key `key` in [where] ("" = the top level), with the nearest valid one."""
    if where:
        valid = SECTION_KEYS[where]
        shown = f"[{where}] keys are: " + ", ".join(sorted(valid))
    else:
        valid = TOP_KEYS + tuple(SECTION_KEYS)
        shown = ("top-level keys are: " + ", ".join(sorted(TOP_KEYS))
                 + " and the tables " + ", ".join(f"[{t}]" for t in SECTION_KEYS))
    msg = f"unknown key {where + '.' if where else ''}{key}"
    other = [t for t, keys in SECTION_KEYS.items() if key in keys and t != where]
    near = difflib.get_close_matches(key, valid, n=1, cutoff=0.6)
    if other:
        msg += f" (it belongs in [{other[0]}])"
    elif near:
        msg += f" (did you mean {where + '.' if where else ''}{near[0]}?)"
    return ConfigError(f"{msg}; {shown}")


def _check_value(name: str, key: str, value) -> None:
    if isinstance(value, str) and value == "":
        return  # unset
    check, expected = SCHEMA[key]
    if not check(value):
        raise ConfigError(f"{name}: expected {expected}, got {_show(value)}")


def validate_config(cfg: dict) -> None:
    """Raise ConfigError for the first unknown key or wrong value, in file order."""
    for key, value in cfg.items():
        if key in SECTION_KEYS:
            if not isinstance(value, dict):
                raise ConfigError(f"{key}: expected a table ([{key}] section), got {_show(value)}")
            for sub, subvalue in value.items():
                if sub not in SECTION_KEYS[key]:
                    raise _unknown(key, sub)
                _check_value(f"{key}.{sub}", sub, subvalue)
        elif key in SCHEMA:
            _check_value(key, key, value)
        else:
            raise _unknown("", key)


def load_config(path: str) -> dict:
    """The parsed and validated config ({} if the file does not exist).
    Raises ConfigError, its message starting with the path."""
    try:
        import tomllib  # Python >= 3.11
    except ModuleNotFoundError:  # pragma: no cover - Debian 12 has 3.11
        import tomli as tomllib  # type: ignore[no-redef]
    try:
        with open(path, "rb") as fh:
            data = fh.read()
    except FileNotFoundError:
        log(f"{path} not found; using built-in defaults")
        return {}
    except OSError as exc:  # a directory, no permission
        raise ConfigError(f"{path}: cannot read it: {exc.strerror or exc}") from None
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = data[: exc.start].count(b"\n") + 1
        raise ConfigError(f"{path}: not UTF-8 text (byte 0x{data[exc.start]:02x} at line {line}); "
                          "TOML files must be UTF-8") from None
    try:
        cfg = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        detail = " ".join(str(exc).split())
        raise ConfigError(f"{path}: not valid TOML: {detail}") from None
    try:
        validate_config(cfg)
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None
    return cfg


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
    if device is not None:  # device = 0 is PortAudio index 0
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
            if not value:
                continue                  # accept_from = []: anyone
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
        if _supported(source, ("--lock",)) and _supported(source, ("--idle-timeout",)):
            argv += ["--lock", str(_state_dir() / "tx.lock"), "--idle-timeout", f"{TX_IDLE_S:g}"]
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
    if rc == EXIT_USAGE:
        # artoo-rx also exits 2 when its --device is not there (yet), e.g. the
        # USB microphone at boot: that must stay restartable, so only the
        # wrapper's own config errors leave with 2 (RestartPreventExitStatus=2).
        log("artoo-rx exited with status 2 (a usage error, or the audio device "
            "is missing); restarting")
        return 1
    return rc


def _take_slot(state: Path, n: int) -> int | None:
    """Wait for one of ``n`` slot locks; the fd (inherited by artoo-tx, so the
    slot is held until it exits), or None if the files cannot be opened."""
    fds = []
    for i in range(n):
        try:
            fds.append(os.open(state / f"tx.slot{i}", os.O_CREAT | os.O_RDWR, 0o660))
        except OSError as exc:
            log(f"cannot open {state / f'tx.slot{i}'} ({exc})")
    if not fds:
        return None
    while True:
        for fd in fds:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                continue
            for other in fds:
                if other != fd:
                    os.close(other)
            return fd
        time.sleep(0.05)


def run_tx(argv: list[str], env: dict) -> int:
    state = _state_dir()
    if "--lock" in argv:
        # artoo-tx locks the speaker per message; bound the concurrent starts
        fd = _take_slot(state, TX_SLOTS)
    else:
        # an older artoo-tx: hold the speaker lock for the whole connection
        lock_path = state / "tx.lock"
        try:
            fd = os.open(lock_path, os.O_CREAT | os.O_RDWR, 0o660)
        except OSError as exc:
            log(f"cannot open {lock_path} ({exc}); transmitting without the lock")
            fd = None
        else:
            fcntl.flock(fd, fcntl.LOCK_EX)  # wait for any other transmission
    if fd is not None:
        os.set_inheritable(fd, True)  # held by artoo-tx until it exits
    os.execve(argv[0], argv, env)
    return 127  # not reached


def _tell_socket_client(message: str) -> None:
    """tx runs with the connection as stdout (StandardOutput=socket): the
    client gets the reason as a JSON line instead of a bare hang-up."""
    try:
        if not stat.S_ISSOCK(os.fstat(1).st_mode):
            return
        sys.stdout.write(json.dumps({"error": f"artoo-service: {message}", "exit": EXIT_USAGE}) + "\n")
        sys.stdout.flush()
    except (OSError, ValueError):
        pass


def main(args: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="artoo-service", description=__doc__.split("\n")[0])
    ap.add_argument("tool", choices=("rx", "tx"))
    ap.add_argument("--config", default=os.environ.get("ARTOO_CONFIG", DEFAULT_CONFIG))
    ap.add_argument("--prefix", default=sys.prefix, help="the venv (default: this interpreter's)")
    ap.add_argument("--print-argv", action="store_true", help="print the command and exit")
    ns = ap.parse_args(args)

    # Before anything else (rx: before the restart backoff): a malformed config
    # is a usage error, one line for the journal, exit 2.
    try:
        cfg = load_config(ns.config)
    except ConfigError as exc:
        log(f"error: {exc}")
        if ns.tool == "tx" and not ns.print_argv:
            _tell_socket_client(str(exc))
        return EXIT_USAGE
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
