"""deploy/: install.sh --dry-run, shellcheck, the unit templates and the
artoo-service wrapper. Fast (a few seconds); needs bash, not root, no network."""
from __future__ import annotations

import importlib.util
import os
import shutil
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
DEPLOY = REPO / "deploy"
INSTALL = DEPLOY / "install.sh"
WRAPPER = DEPLOY / "artoo-service.py"

needs_bash = pytest.mark.skipif(shutil.which("bash") is None, reason="bash not found")
needs_tomllib = pytest.mark.skipif(sys.version_info < (3, 11), reason="tomllib needs Python 3.11")


def install(*args: str, arch: str | None = "arm64") -> subprocess.CompletedProcess:
    env = dict(os.environ)
    env.pop("ARTOO_ARCH", None)
    if arch is not None:
        env["ARTOO_ARCH"] = arch  # as on the Pi, whatever this machine is
    return subprocess.run(
        ["bash", str(INSTALL), *args],
        capture_output=True, text=True, env=env, timeout=60, cwd=REPO,
    )


@needs_bash
@pytest.mark.parametrize("arch", ["arm64", None])
def test_dry_run_install(tmp_path, arch):
    prefix = tmp_path / "opt-artoo"
    r = install("--dry-run", "--prefix", str(prefix), arch=arch)
    out = r.stdout
    assert r.returncode == 0, r.stdout + r.stderr
    assert "[dry-run]" in out
    assert "artoo-rx.service" in out
    assert f"-m venv {prefix}" in out
    assert f"{prefix}/bin/python3 -m pip install" in out
    assert f"ExecStart={prefix}/bin/python3 {prefix}/bin/artoo-service rx" in out
    assert "Restart=on-failure" in out and "User=artoo" in out
    assert "@PREFIX@" not in out and "@USER@" not in out and "@CONFIG@" not in out
    assert "artoo-tx.socket" not in out.replace("artoo-tx.socket is installed", "")
    assert not prefix.exists(), "--dry-run must not create the prefix"


@needs_bash
def test_dry_run_with_tx(tmp_path):
    r = install("--dry-run", "--with-tx", "--prefix", str(tmp_path / "p"))
    assert r.returncode == 0, r.stdout + r.stderr
    for text in ("artoo-tx.socket", "artoo-tx@.service", "ListenStream=/run/artoo/tx.sock",
                 "Accept=yes", "StandardInput=socket", "systemctl enable artoo-tx.socket"):
        assert text in r.stdout, text


@needs_bash
def test_dry_run_uninstall(tmp_path):
    r = install("--dry-run", "--uninstall")
    assert r.returncode == 0, r.stdout + r.stderr
    assert "artoo-rx.service" in r.stdout and "/opt/artoo" in r.stdout
    assert "keeping /etc/artoo" in r.stdout

    # An installed-looking prefix is what --uninstall removes; --dry-run must not.
    prefix = tmp_path / "installed"
    (prefix / "bin").mkdir(parents=True)
    (prefix / ".artoo-install").write_text("prefix\n")
    r = install("--dry-run", "--uninstall", "--purge", "--prefix", str(prefix))
    assert r.returncode == 0, r.stdout + r.stderr
    assert f"[dry-run] rm -rf -- {prefix}" in r.stdout
    assert (prefix / ".artoo-install").exists()


@needs_bash
def test_refuses_32bit_arm():
    for arch in ("armhf", "armv7l"):
        r = install("--dry-run", arch=arch)
        assert r.returncode == 1
        assert "64-bit" in r.stderr and "onnxruntime" in r.stderr


@needs_bash
def test_options():
    r = install("--help")
    assert r.returncode == 0 and "--with-tx" in r.stdout and "--dry-run" in r.stdout
    assert install("--no-such-option").returncode == 2
    assert install("--dry-run", "--prefix", "relative").returncode == 1
    assert install("--dry-run", "--purge").returncode == 1


@needs_bash
def test_render_units(tmp_path):
    r = install("--prefix", "/srv/artoo", "--render-units", str(tmp_path))
    assert r.returncode == 0, r.stderr
    rx = (tmp_path / "artoo-rx.service").read_text()
    assert "ExecStart=/srv/artoo/bin/python3 /srv/artoo/bin/artoo-service rx" in rx
    assert "SupplementaryGroups=audio" in rx and "RestartSec=" in rx
    sock = (tmp_path / "artoo-tx.socket").read_text()
    assert "ListenStream=/run/artoo/tx.sock" in sock and "Accept=yes" in sock
    assert "@" not in rx.replace("artoo-tx@", "")


def test_shellcheck():
    if shutil.which("shellcheck") is None:
        pytest.skip("shellcheck not on PATH (deploy/check.sh installs it)")
    scripts = sorted(str(p) for p in DEPLOY.glob("*.sh"))
    r = subprocess.run(["shellcheck", "-x", *scripts], capture_output=True, text=True, cwd=REPO)
    assert r.returncode == 0, r.stdout + r.stderr


# --- the artoo-service wrapper ------------------------------------------------

def _wrapper():
    spec = importlib.util.spec_from_file_location("artoo_service", WRAPPER)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@needs_tomllib
def test_default_config_parses():
    import tomllib

    cfg = tomllib.loads((DEPLOY / "artoo.toml").read_text())
    assert cfg["device"] == ""
    assert cfg["rx"]["output"] in ("json", "text")
    assert "exec" in cfg["rx"] and "input_gain" in cfg["rx"] and "volume" in cfg["tx"]


@needs_tomllib
def test_wrapper_argv(tmp_path):
    (tmp_path / "bin").mkdir()
    cfg = tmp_path / "artoo.toml"
    cfg.write_text(textwrap.dedent("""\
        device = "usb"
        [rx]
        output = "json"
        exec = "/usr/local/bin/hook --flag"
        extra_args = ["--verbose"]
        [tx]
        device = "hw:2,0"
    """))
    r = subprocess.run(
        [sys.executable, str(WRAPPER), "rx", "--print-argv", "--config", str(cfg),
         "--prefix", str(tmp_path)],
        capture_output=True, text=True, timeout=30,
    )
    assert r.returncode == 0, r.stderr
    assert r.stdout.split()[0].endswith("artoo-rx")
    assert "--device usb --json --exec '/usr/local/bin/hook --flag' --verbose" in r.stdout

    w = _wrapper()
    argv = w.build_argv("tx", w.load_config(str(cfg)), str(tmp_path))
    assert argv[-3:] == ["--device", "hw:2,0", "-"]
    text = w.build_argv("rx", {"rx": {"output": "text"}}, str(tmp_path))
    assert "--json" not in text and "--device" not in text
    # reliable delivery: the receiver acknowledges on the tx speaker, the socket waits
    cfg2 = {"id": 2, "device": "usb", "rx": {"ack": True}, "tx": {"device": "hw:2,0"}}
    rx = w.build_argv("rx", cfg2, str(tmp_path))
    assert rx[rx.index("--ack-device") + 1] == "hw:2,0"
    tx = w.build_argv("tx", {"id": 1, "tx": {"reliable": True, "to": 2}, "rx": {"device": "mic"}},
                      str(tmp_path))
    assert " ".join(tx).endswith("--to 2 --reliable --listen mic --json -")
    no_dest = w.build_argv("tx", {"tx": {"reliable": True}}, str(tmp_path))
    assert "--reliable" not in no_dest


def test_wrapper_flag_probe():
    w = _wrapper()
    src = 'p.add_argument("--input-gain", type=float)\n'
    assert w._supported(src, ("--gain", "--input-gain")) == "--input-gain"
    assert w._supported(src, ("--volume",)) is None
    assert w._supported(None, ("--volume",)) == "--volume"


def test_wrapper_rx_backoff(tmp_path, monkeypatch):
    w = _wrapper()
    monkeypatch.setenv("STATE_DIRECTORY", str(tmp_path))
    monkeypatch.setattr(w, "BACKOFF_BASE_S", 0.0)
    fail = [sys.executable, "-c", "raise SystemExit(3)"]
    assert w.run_rx(fail, dict(os.environ)) == 3
    assert w.run_rx(fail, dict(os.environ)) == 3
    assert w._read_failures(tmp_path / "rx-backoff.json") == 2
    assert w.run_rx([sys.executable, "-c", "pass"], dict(os.environ)) == 0
    assert w._read_failures(tmp_path / "rx-backoff.json") == 0
    assert w.run_rx([str(tmp_path / "missing")], dict(os.environ)) == 127


@pytest.mark.skipif(sys.platform != "linux", reason="flock + exec")
def test_wrapper_tx_serialises(tmp_path):
    """Two connections at once: the second waits for the first to finish."""
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    fake = bin_dir / "artoo-tx"
    fake.write_text("#!/bin/sh\necho start $(date +%s.%N) >> \"$LOG\"\nsleep 0.4\n"
                    "echo end $(date +%s.%N) >> \"$LOG\"\n")
    fake.chmod(0o755)
    log = tmp_path / "log"
    env = dict(os.environ, STATE_DIRECTORY=str(tmp_path), LOG=str(log),
               ARTOO_CONFIG=str(tmp_path / "none.toml"))
    cmd = [sys.executable, str(WRAPPER), "tx", "--prefix", str(tmp_path)]
    procs = [subprocess.Popen(cmd, env=env, stdin=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]
    time.sleep(0.1)
    procs.append(subprocess.Popen(cmd, env=env, stdin=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
    assert [p.wait(timeout=20) for p in procs] == [0, 0]
    events = [line.split() for line in log.read_text().splitlines()]
    assert [e[0] for e in events] == ["start", "end", "start", "end"]
