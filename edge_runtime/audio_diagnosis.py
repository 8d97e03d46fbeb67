"""Why an audio device cannot be opened, in one line a robot builder can act on.

PortAudio's own errors hide the cause: a PulseAudio server that went away is
reported as "Illegal combination of I/O devices [PaErrorCode -9993]", no audio
server at all as "Error querying device -1". The real reason is printed by
ALSA and PortAudio straight to file descriptor 2, among a dozen lines of
debugging noise. So PortAudio calls run inside :func:`native_stderr`, which
catches those lines (logged at DEBUG, not shown), and :func:`explain` turns
them, plus a look at the sound cards and the audio server's socket, into the
cause.
"""
from __future__ import annotations

import contextlib
import logging
import os
import re
import socket
import sys
import tempfile
import threading
from pathlib import Path
from typing import Iterator

log = logging.getLogger("artoo.audio")

# Lines that ALSA, its PulseAudio plugin, PortAudio's debug build and JACK's
# client library write on their own.
_NATIVE = re.compile(r"^(ALSA lib |Expression '|PaAlsa|Cannot connect to server|jack server|"
                     r"JackShm|connect\(2\) call to|attempt to connect to server failed)")
_lock = threading.Lock()


@contextlib.contextmanager
def native_stderr(lines: list[str]) -> Iterator[None]:
    """Run a PortAudio call with fd 2 caught: the native libraries' lines are
    appended to ``lines``; anything else written meanwhile (a log record from
    another thread) is passed on to stderr afterwards."""
    with _lock:
        try:
            sys.stderr.flush()
        except (OSError, ValueError, AttributeError):
            pass
        try:
            saved = os.dup(2)
            tmp = tempfile.TemporaryFile()
        except OSError:   # no fd 2 or no temp dir: run uncaught
            yield
            return
        try:
            os.dup2(tmp.fileno(), 2)
            try:
                yield
            finally:
                try:
                    sys.stderr.flush()
                except (OSError, ValueError, AttributeError):
                    pass
                os.dup2(saved, 2)
                tmp.seek(0)
                text = tmp.read().decode("utf-8", "replace")
        finally:
            os.close(saved)
            tmp.close()
    for line in text.splitlines():
        if _NATIVE.match(line):
            lines.append(line)
            log.debug("native: %s", line)
        elif line.strip():
            try:
                sys.stderr.write(line + "\n")
            except (OSError, ValueError):
                pass


def _pulse_addresses() -> list[str]:
    """Where a PulseAudio (or PipeWire-pulse) client would connect."""
    out = []
    env = os.environ.get("PULSE_SERVER")
    if env:
        out += [a for a in env.split() if a]
    for conf in [Path("/etc/pulse/client.conf"), *sorted(Path("/etc/pulse/client.conf.d").glob("*.conf"))]:
        try:
            for line in conf.read_text(errors="replace").splitlines():
                m = re.match(r"\s*default-server\s*=\s*(\S+)", line)
                if m:
                    out.append(m.group(1))
        except OSError:
            pass
    if not out:    # the per-user default, where nothing else is configured
        runtime = os.environ.get("XDG_RUNTIME_DIR") or f"/run/user/{os.getuid()}"
        out.append(f"unix:{runtime}/pulse/native")
    return list(dict.fromkeys(out))


def _probe_unix(address: str) -> str | None:
    """None if a server answers at ``unix:PATH``, else why not."""
    path = address[5:] if address.startswith("unix:") else address
    if not path.startswith("/"):
        return None          # tcp: addresses are not probed
    if not os.path.exists(path):
        return "not running: no socket"
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.settimeout(0.5)
    try:
        s.connect(path)
        return None
    except OSError as e:
        return e.strerror or type(e).__name__
    finally:
        s.close()


def _alsa_routes_to_pulse() -> bool:
    files = [Path("/etc/asound.conf"), Path.home() / ".asoundrc",
             *sorted(Path("/etc/alsa/conf.d").glob("*.conf"))]
    for f in files:
        try:
            if re.search(r"type\s+pulse", f.read_text(errors="replace")):
                return True
        except OSError:
            pass
    return False


def _sound_cards() -> list[str] | None:
    try:
        text = Path("/proc/asound/cards").read_text(errors="replace")
    except OSError:
        return None
    return [ln.strip() for ln in text.splitlines() if re.match(r"\s*\d+ \[", ln)]


def system_report() -> str:
    """What this machine offers for audio, for a message that nothing works."""
    parts = []
    cards = _sound_cards()
    if cards is not None:
        parts.append(f"{len(cards)} ALSA sound card(s)" if cards
                     else "no ALSA sound card (/proc/asound/cards is empty)")
    snd = Path("/dev/snd")
    if snd.is_dir() and not os.access(snd, os.R_OK | os.X_OK):
        parts.append("no permission to open /dev/snd (add the user to group 'audio')")
    addresses = _pulse_addresses()
    for addr in addresses:
        why = _probe_unix(addr)
        if why is None:
            parts.append(f"an audio server answers at {addr}")
            break
        # an unconfigured per-user socket only matters where ALSA is routed to it
        if why.endswith("no socket") and not os.environ.get("PULSE_SERVER") \
                and not _alsa_routes_to_pulse():
            continue
        parts.append(f"no audio server at {addr} ({why.lower()})")
    return "; ".join(parts)


_CAUSES = [
    (re.compile(r"PulseAudio: Unable to connect: (.+)"),
     "the audio server (PulseAudio/PipeWire) is not reachable: {0}; is it running? (pactl info)"),
    (re.compile(r"Device or resource busy"),
     "the device is busy: another program has it open (fuser -v /dev/snd/*)"),
    (re.compile(r"Permission denied"),
     "permission denied on the sound device (is the user in group 'audio'?)"),
]


def explain(native: list[str], error: BaseException | str) -> str:
    """The cause of a failed PortAudio call, from what the native libraries
    printed, or failing that from the machine's audio setup; "" if unknown."""
    for pattern, text in _CAUSES:
        for line in native:
            m = pattern.search(line)
            if m:
                return text.format(*(g.strip() for g in m.groups()))
    msg = str(error)
    if "Error querying device -1" in msg or "Illegal combination" in msg or \
            "No such device" in msg or "Invalid device" in msg:
        report = system_report()
        return f"PortAudio finds no usable device ({report})" if report else ""
    return ""
