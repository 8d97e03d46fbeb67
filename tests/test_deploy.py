"""deploy/: install.sh --dry-run, shellcheck, the unit templates and the
artoo-service wrapper. Fast (a few seconds); needs bash, not root, no network."""
from __future__ import annotations

import importlib.util
import os
import re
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
    for unit in tmp_path.iterdir():  # every @PLACEHOLDER@ is filled in
        assert not re.search(r"@[A-Z_]+@", unit.read_text()), unit.name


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


def test_wrapper_knows_every_profile():
    from edge_runtime import profiles

    assert _wrapper().PROFILE_NAMES == tuple(profiles.PROFILES)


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
    assert argv[-1] == "-" and "--device hw:2,0" in " ".join(argv)
    text = w.build_argv("rx", {"rx": {"output": "text"}}, str(tmp_path))
    assert "--json" not in text and "--device" not in text
    # reliable delivery: the receiver acknowledges on the tx speaker, the socket waits
    cfg2 = {"id": 2, "device": "usb", "rx": {"ack": True}, "tx": {"device": "hw:2,0"}}
    rx = w.build_argv("rx", cfg2, str(tmp_path))
    assert rx[rx.index("--ack-device") + 1] == "hw:2,0"
    tx = w.build_argv("tx", {"id": 1, "tx": {"reliable": True, "to": 2}, "rx": {"device": "mic"}},
                      str(tmp_path))
    assert "--to 2 --reliable --listen mic --json" in " ".join(tx) and tx[-1] == "-"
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
    # artoo-rx exits 2 for a missing --device too (the USB mic at boot): that
    # must not hit RestartPreventExitStatus=2, which is for config errors only
    assert w.run_rx([sys.executable, "-c", "raise SystemExit(2)"], dict(os.environ)) == 1



# --- the sandbox (systemd-analyze security) -----------------------------------

SECURITY_MAX = 3.0  # as SECURITY_MAX in deploy/check.sh


def _systemd_version() -> int:
    exe = shutil.which("systemd-analyze")
    if exe is None:
        return 0
    r = subprocess.run([exe, "--version"], capture_output=True, text=True)
    first = (r.stdout.split() or ["", "0"])
    return int(first[1]) if len(first) > 1 and first[1].isdigit() else 0


@needs_bash
def test_units_sandbox_score(tmp_path):
    """Both services score <= SECURITY_MAX in `systemd-analyze security --offline`."""
    if shutil.which("systemd-analyze") is None:
        pytest.skip("systemd-analyze not found")
    if _systemd_version() < 250:
        pytest.skip("systemd-analyze security --offline needs systemd >= 250")
    r = install("--prefix", "/opt/artoo", "--render-units", str(tmp_path))
    assert r.returncode == 0, r.stderr
    (tmp_path / "artoo-tx@0.service").write_text((tmp_path / "artoo-tx@.service").read_text())
    for unit in ("artoo-rx.service", "artoo-tx@0.service"):
        out = subprocess.run(
            ["systemd-analyze", "security", "--offline=true", "--no-pager", str(tmp_path / unit)],
            capture_output=True, text=True, timeout=60)
        assert out.returncode == 0, out.stdout + out.stderr
        scores = re.findall(r"Overall exposure level for [^:]*: ([0-9.]+)", out.stdout)
        assert scores, out.stdout + out.stderr
        score = float(scores[-1])
        assert score <= SECURITY_MAX, f"{unit}: {score}\n" + "\n".join(
            line for line in out.stdout.splitlines() if line.startswith("✗"))


@needs_bash
def test_units_hardening_contract(tmp_path):
    """What the services need survives the sandbox, and a config error is final."""
    r = install("--prefix", "/opt/artoo", "--render-units", str(tmp_path))
    assert r.returncode == 0, r.stderr
    for unit in ("artoo-rx.service", "artoo-tx@.service"):
        lines = [line.strip() for line in (tmp_path / unit).read_text().splitlines()
                 if line.strip() and not line.lstrip().startswith("#")]
        assert "RestartPreventExitStatus=2" in lines, unit
        assert "SupplementaryGroups=audio" in lines, unit          # /dev/snd is group audio
        assert "DeviceAllow=char-alsa rw" in lines and "DevicePolicy=closed" in lines, unit
        assert "StateDirectory=artoo" in lines and "ProtectSystem=strict" in lines, unit
        assert "RestrictAddressFamilies=AF_UNIX" in lines, unit
        assert not any(line.startswith(("PrivateDevices=", "MemoryDenyWriteExecute=",
                                        "PrivateUsers=", "ProcSubset="))
                       for line in lines), unit
    tx = (tmp_path / "artoo-tx@.service").read_text()
    assert "StandardInput=socket" in tx and "StandardOutput=socket" in tx


# --- config validation: a malformed config is a usage error (exit 2) ----------

def _service(tmp_path, tool: str, config: Path, *extra: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, str(WRAPPER), tool, "--print-argv", "--config", str(config),
         "--prefix", str(tmp_path), *extra],
        capture_output=True, text=True, timeout=30,
        env=dict(os.environ, STATE_DIRECTORY=str(tmp_path)))


BAD_CONFIGS = [
    # (id, file content, text the message must contain)
    ("syntax", b'device = "usb"\n[rx\n', "not valid TOML"),
    ("syntax-value", b"id = 3 4\n", "line 1"),
    ("not-utf8", b'# comment\ndevice = "\xff\xfeusb"\n', "not UTF-8"),
    ("extra-args-int", b"[rx]\nextra_args = 5\n", "rx.extra_args: expected a list of strings"),
    ("extra-args-item", b'[tx]\nextra_args = ["--threads", 2]\n', "tx.extra_args: expected"),
    ("extra-args-quote", b'[rx]\nextra_args = "--x \\"open"\n', "rx.extra_args: expected"),
    ("device-bool", b"device = true\n", "device: expected a device name"),
    ("rx-device-list", b'[rx]\ndevice = ["usb"]\n', "rx.device: expected"),
    ("rx-not-table", b'rx = "oops"\n', "rx: expected a table"),
    ("unknown-top", b'devcie = "usb"\n', "unknown key devcie (did you mean device?)"),
    ("unknown-rx", b'[rx]\ndevcie = "usb"\n', "unknown key rx.devcie (did you mean rx.device?)"),
    ("wrong-table", b"[rx]\nvolume = 0.5\n", "unknown key rx.volume (it belongs in [tx])"),
    ("unknown-table", b"[rxx]\ngain = 1\n", "unknown key rxx (did you mean rx?)"),
    ("id-range", b"id = 64\n", "id: expected a robot id 0..63"),
    ("id-bool", b"id = true\n", "id: expected a robot id 0..63"),
    ("id-string", b'id = "3"\n', "id: expected a robot id 0..63"),
    ("to-range", b"[tx]\nto = 63\n", "tx.to: expected a robot id 0..62"),
    ("fec-range", b"[tx]\nfec = 4\n", "tx.fec: expected 1, 2 or 3"),
    ("fec-float", b"[tx]\nfec = 2.0\n", "tx.fec: expected 1, 2 or 3"),
    ("profile-name", b'[tx]\nprofile = "fastest"\n', 'tx.profile: expected "fast", "normal" or "robust"'),
    ("volume-range", b"[tx]\nvolume = 1.5\n", "tx.volume: expected a number 0.0..1.0"),
    ("volume-nan", b"[tx]\nvolume = nan\n", "tx.volume: expected a number 0.0..1.0"),
    ("gain-zero", b"[rx]\ninput_gain = 0\n", "rx.input_gain: expected a number > 0"),
    ("gain-word", b'[rx]\ninput_gain = "loud"\n', "rx.input_gain: expected"),
    ("accept-from-item", b'[rx]\naccept_from = [1, "x"]\n',
     "rx.accept_from: expected a list of robot ids"),
    ("accept-from-range", b"[rx]\naccept_from = [64]\n", "rx.accept_from: expected"),
    ("accept-from-int", b"[rx]\naccept_from = 5\n", "rx.accept_from: expected"),
    ("output", b'[rx]\noutput = "xml"\n', 'rx.output: expected "json" or "text"'),
    ("ack-string", b'[rx]\nack = "yes"\n', "rx.ack: expected true or false"),
    ("reliable-int", b"[tx]\nreliable = 1\n", "tx.reliable: expected true or false"),
    ("exec-list", b'[rx]\nexec = ["/bin/hook"]\n', "rx.exec: expected a command line"),
    ("key-int", b"key = 5\n", "key: expected the path of the key file"),
]


@needs_tomllib
@pytest.mark.parametrize("content,expect", [c[1:] for c in BAD_CONFIGS],
                         ids=[c[0] for c in BAD_CONFIGS])
def test_config_error_is_usage_error(tmp_path, content, expect):
    cfg = tmp_path / "artoo.toml"
    cfg.write_bytes(content)
    for tool in ("rx", "tx"):  # the whole file is checked, whichever service reads it
        r = _service(tmp_path, tool, cfg)
        assert r.returncode == 2, (tool, r.stdout, r.stderr)
        assert r.stdout == ""
        lines = r.stderr.splitlines()
        assert len(lines) == 1, r.stderr            # one line, no traceback
        assert lines[0].startswith(f"artoo-service: error: {cfg}: "), lines[0]
        assert expect in lines[0], lines[0]


@needs_tomllib
def test_config_unknown_key_lists_valid_keys(tmp_path):
    cfg = tmp_path / "artoo.toml"
    cfg.write_text('[tx]\nvolumn = 0.5\n')
    r = _service(tmp_path, "tx", cfg)
    assert r.returncode == 2
    assert "unknown key tx.volumn (did you mean tx.volume?)" in r.stderr
    assert ("[tx] keys are: device, extra_args, fec, id, key, models_dir, profile, reliable, to, volume"
            in r.stderr)


@needs_tomllib
def test_config_unreadable(tmp_path):
    r = _service(tmp_path, "rx", tmp_path)  # a directory
    assert r.returncode == 2 and len(r.stderr.splitlines()) == 1, r.stderr
    assert f"{tmp_path}: cannot read it" in r.stderr
    r = _service(tmp_path, "rx", tmp_path / "missing.toml")  # absent: built-in defaults
    assert r.returncode == 0, r.stderr
    assert "not found; using built-in defaults" in r.stderr


@needs_tomllib
def test_default_config_is_valid(tmp_path):
    for tool in ("rx", "tx"):
        r = _service(tmp_path, tool, DEPLOY / "artoo.toml")
        assert r.returncode == 0, r.stderr
        assert "error" not in r.stderr
    w = _wrapper()
    cfg = w.load_config(str(DEPLOY / "artoo.toml"))
    # every key the shipped config documents is one the wrapper knows
    assert set(cfg) - {"rx", "tx"} <= set(w.TOP_KEYS)
    for tool in ("rx", "tx"):
        assert set(cfg[tool]) <= set(w.SECTION_KEYS[tool])
    # and every key the wrapper knows is documented there (models_dir as a comment)
    text = (DEPLOY / "artoo.toml").read_text()
    for key in w.SCHEMA:
        assert re.search(rf"^#? ?{key} = ", text, re.M), key


@needs_tomllib
def test_config_valid_variants(tmp_path):
    cfg = tmp_path / "artoo.toml"
    cfg.write_text(textwrap.dedent("""\
        device = 0
        id = 7
        key = ""
        [rx]
        accept_from = []
        input_gain = "6dB"
        output = "TEXT"
        ack = ""
        extra_args = "--threads 2 --show-invalid"
        [tx]
        fec = 3
        profile = "robust"
        to = 62
        volume = 1
        reliable = false
        extra_args = ["--gap", "0.2"]
    """))
    r = _service(tmp_path, "rx", cfg)
    assert r.returncode == 0, r.stderr
    assert "--device 0" in r.stdout and "--id 7" in r.stdout
    assert "--accept-from" not in r.stdout and "--json" not in r.stdout
    assert r.stdout.rstrip().endswith("--threads 2 --show-invalid")
    r = _service(tmp_path, "tx", cfg)
    assert r.returncode == 0, r.stderr
    assert "--fec 3" in r.stdout and "--to 62" in r.stdout and "--gap 0.2" in r.stdout
    assert "--profile robust" in r.stdout


@needs_tomllib
def test_config_error_before_rx_backoff(tmp_path, monkeypatch):
    """A config error exits 2 at once: no backoff sleep, no restart bookkeeping."""
    w = _wrapper()
    state = tmp_path / "rx-backoff.json"
    state.write_text('{"failures": 5, "time": 0}')
    monkeypatch.setenv("STATE_DIRECTORY", str(tmp_path))
    monkeypatch.setattr(w.time, "sleep", lambda s: pytest.fail(f"slept {s} s"))
    monkeypatch.setattr(w, "run_rx", lambda *a: pytest.fail("run_rx called"))
    monkeypatch.setattr(w, "run_tx", lambda *a: pytest.fail("run_tx called"))
    cfg = tmp_path / "artoo.toml"
    cfg.write_text("[rx]\ndevice = true\n")
    for tool in ("rx", "tx"):
        assert w.main([tool, "--config", str(cfg), "--prefix", str(tmp_path)]) == 2
    assert w._read_failures(state) == 5
