"""artoo-rx --input streams the file: bounded memory for any length, the same
samples as a whole-file read, and headers that lie are refused before
anything is allocated for them."""
from __future__ import annotations

import json
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import soundfile as sf

from edge_runtime.audio_io import AudioIOError, StreamResampler, iter_audio, load_wav, resample

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("sr", [8000, 16000, 22050, 44100, 48000])
def test_stream_resampler_matches_whole_file(sr):
    rng = np.random.default_rng(sr)
    x = (0.3 * rng.standard_normal(sr * 5 + 77)).astype(np.float32)
    if sr == 16000:
        return
    rs, parts, i = StreamResampler(sr, 16000), [], 0
    while i < len(x):
        n = int(rng.integers(1, 20000))
        parts.append(rs.process(x[i:i + n]))
        i += n
    parts.append(rs.flush())
    y = np.concatenate(parts)
    ref = resample(x, sr, 16000)
    assert y.shape == ref.shape
    assert float(np.max(np.abs(y - ref))) < 1e-5


@pytest.mark.parametrize("sr, ch, fmt", [(48000, 2, "WAV"), (44100, 1, "FLAC"), (16000, 1, "WAV")])
def test_iter_audio_equals_load_wav(tmp_path, sr, ch, fmt):
    rng = np.random.default_rng(1)
    x = (0.2 * rng.standard_normal((sr * 3 + 5, ch))).astype(np.float32)
    p = tmp_path / f"a.{fmt.lower()}"
    sf.write(p, x, sr, subtype="PCM_16", format=fmt)
    whole = load_wav(p)
    streamed = np.concatenate(list(iter_audio(p, block_frames=10_000)))
    assert streamed.shape == whole.shape
    assert float(np.max(np.abs(streamed - whole))) < 1e-5


def _flac_claiming(path: Path, frames: int) -> None:
    """A small valid FLAC whose STREAMINFO says ``frames`` samples."""
    noise = 0.1 * np.random.default_rng(0).standard_normal(8000)
    sf.write(path, noise.astype(np.float32), 16000, format="FLAC")
    b = bytearray(path.read_bytes())
    assert b[:4] == b"fLaC" and b[4] & 0x7F == 0           # STREAMINFO first
    # STREAMINFO body at 8: ... bytes 10..17 hold rate(20) ch(3) bits(5) total(36)
    word = struct.unpack(">Q", bytes(b[18:26]))[0]
    word = (word & ~((1 << 36) - 1)) | (frames & ((1 << 36) - 1))
    b[18:26] = struct.pack(">Q", word)
    path.write_bytes(bytes(b))


def test_a_lying_header_is_refused_without_allocating(tmp_path):
    p = tmp_path / "liar.flac"
    _flac_claiming(p, 1 << 36)
    assert p.stat().st_size < 20_000
    for read in (load_wav, iter_audio):
        t0 = time.monotonic()
        with pytest.raises(AudioIOError, match="impossible for a"):
            read(p)
        assert time.monotonic() - t0 < 1.0
    r = subprocess.run([sys.executable, "-m", "edge_runtime.cli_rx", "--input", str(p)],
                       capture_output=True, text=True, timeout=60, cwd=REPO)
    assert r.returncode == 2 and "Traceback" not in r.stderr and "MemoryError" not in r.stderr
    assert "the header claims" in r.stderr and "impossible for a" in r.stderr


def test_an_honest_long_silent_flac_is_not_refused(tmp_path):
    p = tmp_path / "quiet.flac"
    sf.write(p, np.zeros(16000 * 600, np.float32), 16000, format="FLAC")   # 10 min of silence
    n = sum(len(b) for b in iter_audio(p))
    assert n == 16000 * 600


@pytest.mark.skipif(not (REPO / "models" / "artoo.json").exists(), reason="no shipped models")
@pytest.mark.skipif(not Path("/proc/self/status").exists(), reason="VmHWM is Linux's")
def test_input_memory_is_bounded(tmp_path):
    """10 minutes of 48 kHz stereo (110 MB as PCM16, 460 MB as float32): a
    message near each end decodes and the peak RSS stays under 150 MB."""
    sr, n = 48000, 48000 * 600
    msgs = tmp_path / "m.wav"
    assert subprocess.run([sys.executable, "-m", "edge_runtime.cli_tx", "--out", str(msgs),
                           "<STOP> first"], cwd=REPO, capture_output=True, timeout=120).returncode == 0
    m = resample(load_wav(msgs), 16000, sr)
    p = tmp_path / "long.wav"
    rng = np.random.default_rng(0)
    with sf.SoundFile(p, "w", sr, 2, "PCM_16") as f:
        blk = sr * 30
        for i in range(0, n, blk):
            x = (0.003 * rng.standard_normal((min(blk, n - i), 2))).astype(np.float32)
            if i == 0 or i + blk >= n:
                at = sr if i == 0 else len(x) - len(m) - sr
                x[at:at + len(m)] += m[:, None]
            f.write(x)
    # The child reports its own high-water mark (VmHWM, which starts afresh at
    # exec): rusage would include the forked copy of this test process.
    code = ("import sys\n"
            "from edge_runtime import cli_rx\n"
            "rc = cli_rx.main(sys.argv[1:])\n"
            "hwm = [ln for ln in open('/proc/self/status') if ln.startswith('VmHWM')]\n"
            "sys.stderr.write('VmHWM ' + hwm[0].split()[1] + '\\n')\n"
            "sys.exit(rc)\n")
    r = subprocess.run([sys.executable, "-c", code, "--input", str(p), "--json"],
                       capture_output=True, text=True, timeout=600, cwd=REPO)
    assert r.returncode == 0, r.stderr
    peak_kb = int(r.stderr.rsplit("VmHWM ", 1)[1].split()[0])
    out_lines = r.stdout.splitlines()
    got = [json.loads(x) for x in out_lines]
    assert [g["text"] for g in got] == ["<STOP> first"] * 2
    assert got[0]["start_s"] == pytest.approx(1.0, abs=0.3)
    assert got[1]["start_s"] == pytest.approx(600 - 1 - len(m) / sr, abs=0.3)
    assert peak_kb / 1024 < 150, f"peak RSS {peak_kb / 1024:.0f} MB"
