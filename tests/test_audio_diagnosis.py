"""Audio errors that name their cause (edge_runtime.audio_diagnosis), without
a sound card or an audio server: the native libraries' lines are faked on fd 2
and the audio server is a Unix socket of the test's own."""
from __future__ import annotations

import os
import socket

import pytest

from edge_runtime import audio_diagnosis as diag
from edge_runtime import audio_io

REFUSED = "ALSA lib pulse.c:242:(pulse_connect) PulseAudio: Unable to connect: Connection refused"


def test_native_lines_are_caught_and_the_rest_passed_on(capfd):
    lines: list[str] = []
    with diag.native_stderr(lines):
        os.write(2, (REFUSED + "\n").encode())
        os.write(2, b"Expression 'ret' failed in 'src/hostapi/alsa/pa_linux_alsa.c', line: 1736\n")
        os.write(2, b"artoo-rx: WARNING: from another thread\n")
    err = capfd.readouterr().err
    assert lines[0] == REFUSED and len(lines) == 2
    assert "pulse_connect" not in err and "Expression" not in err
    assert "from another thread" in err


def test_explain_names_the_server():
    why = diag.explain([REFUSED], "Illegal combination of I/O devices [PaErrorCode -9993]")
    assert "audio server" in why and "Connection refused" in why
    busy = "ALSA lib pcm_hw.c:1829:(_snd_pcm_hw_open) open '/dev/snd/pcmC1D0c' failed (-16): Device or resource busy"
    assert "busy" in diag.explain([busy], "x")
    assert diag.explain([], "some other PortAudio error") == ""


def test_a_stale_server_socket_is_connection_refused(tmp_path, monkeypatch):
    path = tmp_path / "native"
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.bind(str(path))            # bound, never listening: what a killed server leaves
    try:
        monkeypatch.setenv("PULSE_SERVER", f"unix:{path}")
        report = diag.system_report()
        assert f"no audio server at unix:{path} (connection refused)" in report
        why = diag.explain([], "Error querying device -1")
        assert why.startswith("PortAudio finds no usable device (") and "connection refused" in why
    finally:
        s.close()
    monkeypatch.setenv("PULSE_SERVER", f"unix:{tmp_path / 'absent'}")
    assert "not running: no socket" in diag.system_report()


def test_a_live_server_socket_answers(tmp_path, monkeypatch):
    path = tmp_path / "native"
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.bind(str(path))
    s.listen(1)
    try:
        monkeypatch.setenv("PULSE_SERVER", f"unix:{path}")
        assert f"an audio server answers at unix:{path}" in diag.system_report()
    finally:
        s.close()


def test_no_devices_message_carries_the_cause(tmp_path, monkeypatch):
    monkeypatch.setenv("PULSE_SERVER", f"unix:{tmp_path / 'absent'}")
    monkeypatch.setattr(audio_io, "list_devices", lambda kind=None: [])
    with pytest.raises(audio_io.AudioIOError) as e:
        audio_io.find_device("usb", kind="input")
    assert "(none: " in str(e.value) and "not running: no socket" in str(e.value)


@pytest.mark.parametrize("target, expect", [
    ("{tmp}/no/such/dir/x.wav", "the directory {tmp}/no/such/dir does not exist"),
    ("{tmp}/file/x.wav", "the directory {tmp}/file is not a directory"),
    ("{tmp}", "is a directory, not a file name"),
])
def test_write_errors_name_the_cause(tmp_path, target, expect):
    (tmp_path / "file").write_text("x")
    with pytest.raises(audio_io.AudioIOError) as e:
        audio_io.write_wav(target.format(tmp=tmp_path), [0.0, 0.1])
    assert expect.format(tmp=tmp_path) in str(e.value)
