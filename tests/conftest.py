"""Make the checkout importable as a whole (benchmarks/ is not an installed
package), and keep every test's sequence-number state out of $HOME."""
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

_REPO = str(Path(__file__).resolve().parents[1])
if _REPO not in sys.path:
    sys.path.insert(0, _REPO)

# Set before any test (and any subprocess it starts) creates a Transmitter.
os.environ.setdefault("ARTOO_STATE_DIR", tempfile.mkdtemp(prefix="artoo-test-state-"))


# ---------------------------------------------------------------------------- live audio
def _loopback_status() -> str | None:
    """None when the loopback is usable, else the reason to skip."""
    from edge_runtime import audio_io

    if not shutil.which("pactl"):
        return "pactl not installed (run tests/audio_loopback/setup.sh as root)"
    try:
        r = subprocess.run(["pactl", "info"], capture_output=True, text=True, timeout=5)
    except (OSError, subprocess.TimeoutExpired) as e:
        return f"pactl info failed: {e}"
    if r.returncode != 0 or "Default Sink: loop" not in r.stdout:
        return "PulseAudio loopback not running (run tests/audio_loopback/setup.sh as root)"
    try:
        names = [d["name"] for d in audio_io.list_devices(None)]
    except audio_io.AudioIOError as e:
        return str(e)
    if "loop_sink" not in names or "loop_monitor" not in names:
        return f"ALSA PCMs loop_sink/loop_monitor not listed by PortAudio: {names}"
    return None




@pytest.fixture
def loopback():
    """Call it to skip the test unless the headless PulseAudio loopback
    (tests/audio_loopback/setup.sh) is up."""
    def check() -> None:
        reason = _loopback_status()
        if reason:
            pytest.skip(reason)
    return check
