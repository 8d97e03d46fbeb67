"""artoo-tx / artoo-rx: error handling (subprocess: exit 2, one line, no
traceback), the file round trip with the PS stand-in bundle (in process),
live capture with a fake stream (device loss and reconnect), SIGTERM, and
the real-model round trip once models/ has been exported."""
from __future__ import annotations

import importlib.util
import io
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from edge_runtime import audio_io, cli_rx, cli_tx, preamble, vocab
from edge_runtime.audio_io import AudioIOError, RingBuffer, write_wav
from edge_runtime.receiver import Receiver

from helpers import PSBundle, silence

REPO = Path(__file__).resolve().parents[1]
TESTS = Path(__file__).resolve().parent
SR = 16000
HAVE_MODELS = (REPO / "models" / "artoo.json").exists()


def run(*args: str, stdin: str | None = None, timeout: float = 60, env_extra=None):
    env = dict(os.environ, PYTHONPATH=str(REPO))
    env.pop("ARTOO_MODELS", None)
    env.update(env_extra or {})
    return subprocess.run([sys.executable, *args], input=stdin, capture_output=True, text=True,
                          cwd=REPO, env=env, timeout=timeout)


def assert_usage_error(r, prog: str, *needles: str) -> None:
    assert r.returncode == 2, (r.returncode, r.stdout, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    assert lines[0].startswith(f"{prog}: error: "), r.stderr
    assert "Traceback" not in r.stderr
    for n in needles:
        assert n in lines[0], (n, lines[0])


@pytest.fixture()
def ps(monkeypatch):
    """Both CLIs get the PS stand-in instead of the ONNX models."""
    b = PSBundle()
    monkeypatch.setattr(cli_tx, "load_bundle", lambda *a, **k: b)
    monkeypatch.setattr(cli_rx, "load_bundle", lambda *a, **k: b)
    return b


def json_lines(text: str) -> list[dict]:
    return [json.loads(line) for line in text.splitlines() if line.strip()]


# ----------------------------------------------------------------------------- help / usage
@pytest.mark.parametrize("mod", ["edge_runtime.cli_tx", "edge_runtime.cli_rx"])
def test_help(mod):
    r = run("-m", mod, "--help")
    assert r.returncode == 0 and "usage:" in r.stdout and "--models" in r.stdout
    assert "--list-devices" in r.stdout


@pytest.mark.parametrize("args,needles", [
    ([], ["no message"]),
    (["", "--out", "x.wav"], ["empty message"]),
    (["   "], ["empty message"]),
    (["hello ☃ world"], ["'☃'", "allowed"]),
    (["ok", "bad ♥"], ["message 2", "'♥'"]),
    (["--volume", "1.5", "hi"], ["--volume"]),
    (["--gap", "-1", "hi"], ["--gap"]),
    (["--bogus", "hi"], ["--bogus"]),
    (["-", "-"], ["only once"]),
    (["--to", "63", "hi"], ["--to", "0..62"]),
    (["--id", "64", "hi"], ["--id"]),
    (["--fec", "4", "hi"], ["--fec"]),
    (["--profile", "fastest", "hi"], ["--profile", "fast", "normal", "robust"]),
    (["--key", "/no/such/key", "hi"], ["cannot read key file"]),
    (["x" * 2000], ["too long", "at most"]),
    (["<FOO> go"], ["unknown command: <FOO>", "nearest: <FOLLOW>"]),
    (["<stpo>"], ["unknown command: <STPO>", "nearest: <STOP>"]),
    (["--out", "/nonexistent/dir/x.wav", "go"], ["the directory /nonexistent/dir does not exist"]),
    (["--idle-timeout", "1", "go"], ["--idle-timeout", "standard input"]),
    (["--lock", "/tmp/l", "--out", "x.wav", "go"], ["--lock", "--out"]),
])
def test_tx_bad_usage(args, needles, tmp_path):
    assert_usage_error(run("-m", "edge_runtime.cli_tx", *args), "artoo-tx", *needles)


def test_tx_accents_are_not_an_error_and_missing_models_is(tmp_path):
    r = run("-m", "edge_runtime.cli_tx", "--models", str(tmp_path / "nope"), "--out",
            str(tmp_path / "m.wav"), "Café <stop>")
    assert_usage_error(r, "artoo-tx")
    assert "vocabulary" not in r.stderr
    assert not (tmp_path / "m.wav").exists()


def test_tx_unknown_device():
    r = run("-m", "edge_runtime.cli_tx", "--device", "no-such-device-xyz", "hi")
    assert_usage_error(r, "artoo-tx")
    assert "no-such-device-xyz" in r.stderr or "PortAudio" in r.stderr


def test_rx_unknown_device():
    r = run("-m", "edge_runtime.cli_rx", "--device", "no-such-device-xyz")
    assert_usage_error(r, "artoo-rx")
    assert "no-such-device-xyz" in r.stderr or "PortAudio" in r.stderr


def test_rx_bad_files(tmp_path):
    empty = tmp_path / "empty.wav"
    empty.write_bytes(b"")
    corrupt = tmp_path / "corrupt.wav"
    corrupt.write_bytes(b"RIFF\x10\x00\x00\x00WAVEjunkjunkjunk" + os.urandom(300))
    noframes = tmp_path / "noframes.wav"
    write_wav(noframes, np.zeros(0, np.float32))
    for path in (tmp_path / "missing.wav", empty, corrupt, noframes, tmp_path):
        r = run("-m", "edge_runtime.cli_rx", "--input", str(path))
        assert_usage_error(r, "artoo-rx", str(path))


@pytest.mark.parametrize("args,needles", [
    (["--input-gain", "0"], ["--input-gain"]),
    (["--input-gain", "loud"], ["--input-gain"]),
    (["--device", "x", "--input", "y.wav"], ["not allowed"]),
    (["--frobnicate"], ["--frobnicate"]),
    (["--accept-from", "1,x"], ["--accept-from"]),
    (["--id", "-1"], ["--id"]),
])
def test_rx_bad_usage(args, needles):
    assert_usage_error(run("-m", "edge_runtime.cli_rx", *args), "artoo-rx", *needles)


def test_rx_missing_models(tmp_path):
    wav = tmp_path / "s.wav"
    write_wav(wav, np.zeros(SR, np.float32))
    r = run("-m", "edge_runtime.cli_rx", "--models", str(tmp_path / "nope"), "--input", str(wav))
    assert_usage_error(r, "artoo-rx")


def test_gain_parsing():
    assert cli_rx.parse_gain("1.0") == 1.0
    assert cli_rx.parse_gain("6dB") == pytest.approx(1.9953, abs=1e-3)
    assert cli_rx.parse_gain("-6 dB") == pytest.approx(0.5012, abs=1e-3)


def test_deploy_wrapper_finds_the_flags():
    spec = importlib.util.spec_from_file_location("artoo_service", REPO / "deploy" / "artoo-service.py")
    w = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(w)
    src = "\n".join(p.read_text() for p in (REPO / "edge_runtime").glob("*.py"))
    assert w._supported(src, w.VALUE_FLAGS["rx"]["input_gain"]) == "--input-gain"
    assert w._supported(src, w.VALUE_FLAGS["tx"]["volume"]) == "--volume"
    assert w._supported(src, w.MODEL_FLAGS) == "--models"
    assert cli_rx.build_parser().parse_args(["--input-gain", "1.0", "--models", "m", "--json"])
    assert cli_tx.build_parser().parse_args(["--volume", "1.0", "--models", "m", "-"])


# ----------------------------------------------------------------------------- round trips (PS)
def test_file_roundtrip_json(ps, tmp_path, capsys):
    out = tmp_path / "m.wav"
    assert cli_tx.main(["--out", str(out), "--gap", "0.7", "<STOP> go", "Héllo, robot!"]) == 0
    wav = audio_io.load_wav(out)
    assert len(preamble.find_preambles(wav)) == 2
    capsys.readouterr()
    assert cli_rx.main(["--input", str(out), "--json"]) == 0
    got = json_lines(capsys.readouterr().out)
    assert [g["text"] for g in got] == ["<STOP> go", "hello, robot!"]
    for g in got:
        assert g["valid"] is True and g["segments"] == 1 and isinstance(g["seq"], int)
        assert g["from"] == 0 and g["to"] is None and g["authenticated"] is False
        assert set(g) == {"text", "tokens", "valid", "from", "to", "seq", "start_s", "end_s",
                          "confidence", "snr_db", "segments", "authenticated", "corrected",
                          "reason", "ack"}
        assert g["tokens"] == vocab.encode(g["text"])
    assert got[0]["start_s"] == pytest.approx(0.1, abs=0.01)
    assert got[0]["end_s"] < got[1]["start_s"]

    assert cli_rx.main(["--input", str(out)]) == 0          # plain text
    assert capsys.readouterr().out.splitlines() == ["<STOP> go", "hello, robot!"]


def test_tx_volume_and_resampled_input(ps, tmp_path, capsys):
    a, b = tmp_path / "a.wav", tmp_path / "b.wav"
    assert cli_tx.main(["--out", str(a), "hi"]) == 0
    assert cli_tx.main(["--out", str(b), "--volume", "0.25", "hi"]) == 0
    wa, wb = audio_io.load_wav(a), audio_io.load_wav(b)
    assert np.max(np.abs(wb)) == pytest.approx(0.25 * np.max(np.abs(wa)), rel=1e-2)
    # a 44.1 kHz stereo recording, quiet: gain and resampling are handled
    st = np.stack([wb, wb], axis=1)
    c = tmp_path / "c.wav"
    write_wav(c, audio_io.resample(st, SR, 44100), 44100)
    capsys.readouterr()
    assert cli_rx.main(["--input", str(c), "--input-gain", "6dB"]) == 0
    assert capsys.readouterr().out.splitlines() == ["hi"]


def test_tx_stdin_lines(ps, tmp_path, capsys, monkeypatch):
    out = tmp_path / "s.wav"
    monkeypatch.setattr(sys, "stdin", io.StringIO("hello\n\n  \nbad ☃ line\n<LEFT> 90\n"))
    assert cli_tx.main(["--out", str(out), "-"]) == 2        # one bad line, the rest sent
    err = capsys.readouterr().err
    assert "stdin line 4" in err and "'☃'" in err and "Traceback" not in err
    assert cli_rx.main(["--input", str(out), "--json"]) == 0
    assert [g["text"] for g in json_lines(capsys.readouterr().out)] == ["hello", "<LEFT> 90"]


def test_rx_show_invalid_and_exec(ps, tmp_path, capsys):
    from edge_runtime.seqstate import SeqStore
    from edge_runtime.transmitter import Transmitter

    tx = Transmitter(bundle=ps, seq_store=SeqStore(persist=False, start=0))   # the same audio every run
    good = tx.synthesize("<STOP> now")
    bad = tx.synthesize("wrong crc here").copy()
    a = preamble.message_offset() + 5 * 960
    bad[a : a + 12 * 960] = bad[a : a + 12 * 960][::-1].copy()   # 12 chips reversed: past the FEC
    f = tmp_path / "mix.wav"
    write_wav(f, np.concatenate([silence(0.2), bad, silence(0.5), good, silence(0.3)]))
    hook_out = tmp_path / "hook.jsonl"
    cmd = f"cat >> {hook_out}; echo $ARTOO_TEXT >> {hook_out}"
    capsys.readouterr()
    assert cli_rx.main(["--input", str(f), "--exec", cmd]) == 0
    assert capsys.readouterr().out.splitlines() == ["<STOP> now"]
    assert cli_rx.main(["--input", str(f), "--show-invalid"]) == 0
    # (a valid message is out early; a failed detection only once its whole
    # window has been tried, so the order of the lines is not the stream order)
    lines = sorted(capsys.readouterr().out.splitlines())
    assert lines[0] == "<STOP> now" and lines[1].startswith("[INVALID] ")
    assert cli_rx.main(["--input", str(f), "--show-invalid", "--json"]) == 0
    got = sorted(json_lines(capsys.readouterr().out), key=lambda g: g["start_s"])
    assert [g["valid"] for g in got] == [False, True]
    assert got[0]["seq"] is None and got[0]["reason"] == "checks failed"
    assert got[0]["start_s"] == pytest.approx(0.3, abs=0.01)
    lines = hook_out.read_text().splitlines()          # --input waits for its hooks
    assert json.loads(lines[0])["text"] == "<STOP> now" and lines[1] == "<STOP> now"


def test_exec_failure_is_logged_not_fatal(ps, tmp_path, capsys):
    f = tmp_path / "m.wav"
    assert cli_tx.main(["--out", str(f), "a", "b"]) == 0
    capsys.readouterr()
    assert cli_rx.main(["--input", str(f), "--exec", "exit 3"]) == 0
    cap = capsys.readouterr()
    assert cap.out.splitlines() == ["a", "b"]
    assert "exited with status 3" in cap.err


def test_exec_output_stays_out_of_the_message_stream(ps, tmp_path, capfd):
    f = tmp_path / "m.wav"
    assert cli_tx.main(["--out", str(f), "a", "b"]) == 0
    capfd.readouterr()
    hook = 'echo "hook says $ARTOO_TEXT"; echo oops >&2'
    assert cli_rx.main(["--input", str(f), "--json", "--exec", hook]) == 0
    cap = capfd.readouterr()
    assert [json.loads(x)["text"] for x in cap.out.splitlines()] == ["a", "b"]
    assert "hook says a" in cap.err and "hook says b" in cap.err and "oops" in cap.err


# ----------------------------------------------------------------------------- live capture
class FakeStream:
    """Writes `audio` into the ring at ~10x real time, then either stops
    (active -> False, as after a PortAudio error) or keeps sending silence."""

    def __init__(self, ring: RingBuffer, audio: np.ndarray, die: bool) -> None:
        self.ring, self.audio, self.die = ring, audio, die
        self.active = False
        self._halt = threading.Event()

    def start(self) -> None:
        self.active = True
        threading.Thread(target=self._run, daemon=True).start()

    def _run(self) -> None:
        pos = 0
        while not self._halt.is_set():
            if pos < len(self.audio):
                self.ring.write(self.audio[pos : pos + 1600])
                pos += 1600
            elif self.die:
                self.active = False
                return
            else:
                self.ring.write(np.zeros(1600, np.float32))
            time.sleep(0.01)

    def abort(self) -> None:
        self._halt.set()
        self.active = False

    def close(self) -> None:
        self.abort()


def test_live_device_loss_and_reconnect(ps, monkeypatch):
    from edge_runtime.seqstate import SeqStore
    from edge_runtime.transmitter import Transmitter

    tx = Transmitter(bundle=ps, seq_store=SeqStore(persist=False, start=0))   # the same audio every run
    m1 = np.concatenate([silence(0.3), tx.synthesize("first"), silence(2.5)])
    m2 = np.concatenate([silence(0.3), tx.synthesize("<ACK> second"), silence(2.5)])
    monkeypatch.setattr(audio_io.Microphone, "BACKOFF_MIN_S", 0.1)
    opens = []

    def open_stream(device, ring):
        opens.append(time.monotonic())
        if len(opens) == 1:
            return FakeStream(ring, m1, die=True)
        if len(opens) in (2, 3):
            raise AudioIOError("no input device name contains 'usb'")
        return FakeStream(ring, m2, die=False)

    rx = Receiver(bundle=ps)
    out = cli_rx.Output(as_json=True, show_invalid=False, exec_cmd=None)
    printed: list = []
    out._print = printed.append  # type: ignore[method-assign]
    stop = cli_rx.StopFlag()
    done = threading.Event()

    def watchdog():
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and len(printed) < 2:
            time.sleep(0.05)
        stop.event.set()
        done.set()

    threading.Thread(target=watchdog, daemon=True).start()
    cli_rx.run_live("usb", rx, out, stop, 1.0, open_stream=open_stream)
    assert done.wait(5)
    got = [json.loads(p) for p in printed]
    assert [g["text"] for g in got] == ["first", "<ACK> second"]
    assert len(opens) == 4
    gaps = np.diff(opens)                           # backoff grows: 0.1, 0.2, 0.4 s
    assert gaps[1] >= 0.18 and gaps[2] >= 0.38 and gaps[2] > gaps[1]
    assert got[1]["start_s"] > got[0]["end_s"]


def test_sigterm_stops_within_a_second(tmp_path):
    """A long recording is being decoded; SIGTERM ends it cleanly (exit 0)."""
    runner = tmp_path / "run_rx.py"
    runner.write_text(
        "import sys\n"
        f"sys.path[:0] = [{str(REPO)!r}, {str(TESTS)!r}]\n"
        "from helpers import PSBundle\n"
        "import edge_runtime.cli_rx as c\n"
        "c.load_bundle = lambda *a, **k: PSBundle()\n"
        "sys.exit(c.main(sys.argv[1:]))\n")
    rng = np.random.default_rng(0)
    f = tmp_path / "long.wav"
    write_wav(f, (0.01 * rng.standard_normal(900 * SR)).astype(np.float32))
    proc = subprocess.Popen([sys.executable, str(runner), "--input", str(f), "-v"], cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        # wait until it is decoding (it logs the file length first)
        t0 = time.monotonic()
        line = proc.stderr.readline()
        assert "s of audio" in line, line
        time.sleep(0.5)
        assert proc.poll() is None, "finished before the signal: make the file longer"
        t_sig = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(timeout=5)
        assert time.monotonic() - t_sig < 1.0
        assert rc == 0
        err = proc.stderr.read()
        assert "Traceback" not in err
        assert t_sig - t0 < 60
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


# ----------------------------------------------------------------------------- real models
@pytest.mark.skipif(not HAVE_MODELS, reason="models/artoo.json not exported yet")
def test_real_model_roundtrip(tmp_path):
    wav = tmp_path / "m.wav"
    models = str(REPO / "models")
    r = run("-m", "edge_runtime.cli_tx", "--models", models, "--out", str(wav), "<STOP> go",
            timeout=300)
    assert r.returncode == 0, r.stderr
    r = run("-m", "edge_runtime.cli_rx", "--models", models, "--input", str(wav), "--json",
            timeout=300)
    assert r.returncode == 0, r.stderr
    got = json_lines(r.stdout)
    assert [g["text"] for g in got] == ["<STOP> go"] and got[0]["valid"] is True
