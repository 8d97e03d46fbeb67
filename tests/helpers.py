"""Helpers shared by the tests (imported as ``helpers``: tests/ is on the
test path, see [tool.pytest.ini_options] pythonpath in pyproject.toml;
tests/conftest.py offers them as fixtures too). No test module imports
another test module.

`PSBundle` is a ModelBundle stand-in: its TTS is the procedural synthesizer
(PS) mel, its "ASR" matches every 6-frame token slot of the window against the
PS chip templates (cosine similarity of mel magnitudes, level independent)
and emits one frame per slot plus a blank. That decodes clean PS audio after
Griffin-Lim, which is all that is needed to test framing, windowing, early
decoding, drift handling, reassembly, dedupe and bounded state.
"""
from __future__ import annotations

import contextlib
import fcntl
import json
import os
import shutil
import subprocess
import time
from pathlib import Path

import numpy as np

from edge_runtime import synth, vocab
from edge_runtime.config import AUDIO
from edge_runtime.mel import logmel, normalize_rms
from edge_runtime.receiver import Message, Receiver

SR = AUDIO.sample_rate
FPT = AUDIO.frames_per_token


class PSBundle:
    """ModelBundle-compatible stand-in (tts_mel / asr_logits)."""

    def __init__(self) -> None:
        table = synth._chip_table()
        temps = np.zeros((vocab.VOCAB_SIZE, AUDIO.n_mels))
        for tid in range(vocab.VOCAB_SIZE):
            if not table[tid].any():
                continue
            m = logmel(normalize_rms(table[tid]))
            v = np.sqrt(np.expm1(m[2:4]).mean(0))
            temps[tid] = v / np.linalg.norm(v)
        self.templates = temps
        self.asr_calls = 0

    def tts_mel(self, ids, length_scale: float = 1.0) -> np.ndarray:
        if length_scale != 1.0:
            raise ValueError("the procedural synthesizer speaks one chip length (length_scale 1)")
        return logmel(normalize_rms(synth.synthesize(list(ids))))

    def asr_logits(self, mel: np.ndarray) -> np.ndarray:
        self.asr_calls += 1
        mel = np.asarray(mel, np.float32)
        n = mel.shape[0] // FPT
        out = np.full((2 * max(n, 1), vocab.VOCAB_SIZE), -30.0, np.float32)
        out[:, vocab.BLANK] = 0.0
        if n == 0:
            return out
        p = np.expm1(np.clip(mel[: n * FPT], 0, 30)).reshape(n, FPT, -1)[:, 2:4].mean(1)
        v = np.sqrt(p)
        e = v.sum(1)
        nv = v / np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 1e-12)
        sims = nv @ self.templates.T
        loud = e > 0.05 * e.max() if e.max() > 0 else np.zeros(n, bool)
        for j in range(n):
            if not loud[j] or sims[j].max() < 0.7:
                continue
            z = sims[j] * 40.0
            z[vocab.BLANK] = 0.8 * 40.0
            z = z - z.max()
            out[2 * j] = z - np.log(np.exp(z).sum())
        return out


MODELS = Path(__file__).resolve().parents[1] / "models"


def models_copy(tmp: Path, **keys) -> Path:
    """The shipped models/ copied into ``tmp``/m with ``keys`` set in its
    manifest (the graphs and their checksums untouched): a bundle that
    declares other settings than the shipped one, e.g. ``asr_stretch=1``."""
    out = Path(tmp) / "m"
    out.mkdir()
    for f in MODELS.iterdir():
        if f.is_file():
            shutil.copy(f, out / f.name)
    m = json.loads((out / "artoo.json").read_text())
    m.update(keys)
    (out / "artoo.json").write_text(json.dumps(m))
    return out


def silence(s: float) -> np.ndarray:
    return np.zeros(int(round(s * SR)), np.float32)


def feed_all(rx: Receiver, wav: np.ndarray, chunk: int = 1600) -> list[Message]:
    out: list[Message] = []
    for i in range(0, len(wav), chunk):
        out += rx.feed(wav[i : i + chunk])
    return out + rx.flush()


# ---------------------------------------------------------------------------- live audio
def loopback_status() -> str | None:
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


@contextlib.contextmanager
def air_lock(timeout_s: float = 1200.0):
    """Hold the loopback's air alone: every live test plays into the one null
    sink, so two test runs on a machine (a developer's beside CI) would hear
    each other's robots, and a robot 2 of one run acknowledges a robot 3 of
    the other. An flock in the loopback's run dir, released on exit."""
    run_dir = os.environ.get("ARTOO_LOOPBACK_DIR", "/tmp/artoo-audio-loopback")
    os.makedirs(run_dir, exist_ok=True)
    with open(os.path.join(run_dir, "air.lock"), "w") as f:
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if time.monotonic() > deadline:
                    raise TimeoutError(f"the loopback air is still in use after {timeout_s:g} s") from None
                time.sleep(0.5)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def wait_for(pred, timeout: float = 10.0) -> bool:
    """Poll ``pred`` every 20 ms until it is true or ``timeout`` s pass."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.02)
    return False
