"""Edge-runtime speed and memory on one core, against the deployment targets.

    python benchmarks/bench_runtime.py [--models DIR] [--runs 30] [--cli-runs 5] [--json out.json]

One core: OMP_NUM_THREADS=1 (and the BLAS equivalents) are set before numpy and
onnxruntime are imported, and the ONNX sessions get 1 intra-op thread. Figures:

* TX: ``Transmitter.synthesize`` of a 20-character message (one Frame v2
  segment at the default FEC level: SOS, 3 header digits, 20 payload tokens,
  13 parity symbols, EOS = 38 tokens): tokenise + framing + TTS + Griffin-Lim
  (AUDIO.gl_iters iterations) + preamble; median of --runs after 3 warm-ups; target <= 25 ms.
  Broken down into TTS (ONNX) and Griffin-Lim.
* RX decode of one 20-character message window (first token .. end + tail):
  log-mel + ASR (ONNX) + greedy CTC + Reed-Solomon decode and frame parse
  (framing.parse_segment); median; target <= 5 ms. Beside it the whole
  Receiver on that transmission, and, for models that decode the fast
  profile, on the same message spoken fast.
* ``artoo-rx --input stream.wav --json`` on a 60 s stream (14 messages, real
  noise at 10 dB) as a subprocess: wall time including start-up (Python,
  imports, model load, WAV load) / 60 s = real-time factor, median of
  --cli-runs; target <= 0.03.
* peak RSS of that artoo-rx process (ru_maxrss, taken by a small launcher
  process, see run_measured); target <= 150 MB.

Figures are printed, not asserted (PASS / MISS against the target). On a
shared machine the absolute figures move by up to 2x between runs at the
same load (docs/profiles.md, 2026-12-25); to compare two bundles, take the
ratio in one interleaved run: ``benchmarks/bench_time_stride.py --a BASE --b DIR``.
"""
from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ[_v] = "1"
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse  # noqa: E402
import json  # noqa: E402
import shutil  # noqa: E402
import statistics  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
if not __package__ and str(REPO) not in sys.path:  # run as a script (python benchmarks/x.py)
    sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402

from edge_runtime import framing, vocab  # noqa: E402
from edge_runtime.config import AUDIO  # noqa: E402
from edge_runtime.griffinlim import vocode  # noqa: E402
from edge_runtime.mel import logmel, normalize_rms  # noqa: E402
from edge_runtime.preamble import assemble, message_offset  # noqa: E402

SR = AUDIO.sample_rate
TEXT20 = "battery low, go home"          # 20 characters, 20 tokens
assert len(TEXT20) == 20 and len(vocab.encode(TEXT20)) == 20
TARGETS = dict(tx_ms=25.0, rx_ms=5.0, rtf=0.03, rss_mb=150.0)


def timed(fn, runs: int, warmup: int = 3) -> list[float]:
    for _ in range(warmup):
        fn()
    out = []
    for _ in range(runs):
        t0 = time.perf_counter()
        fn()
        out.append((time.perf_counter() - t0) * 1e3)
    return out


def _stats(ms: list[float]) -> dict:
    return dict(median_ms=statistics.median(ms), min_ms=min(ms),
                p90_ms=float(np.percentile(ms, 90)), runs=len(ms))


def bench_tx(bundle, runs: int) -> dict:
    from edge_runtime import Transmitter

    tx = Transmitter(bundle=bundle)
    ids = tx.encode(TEXT20)
    seg = tx.segments(ids, seq=7)[0]
    mel = bundle.tts_mel(seg)
    audio = vocode(mel, n_iter=tx.gl_iters)
    res = dict(text=TEXT20, tokens=len(ids), segment_tokens=len(seg), mel_frames=int(mel.shape[0]),
               gl_iters=tx.gl_iters,
               audio_s=len(tx.synthesize(TEXT20)) / SR)
    res["total"] = _stats(timed(lambda: tx.synthesize(TEXT20), runs))
    res["tokenise"] = _stats(timed(lambda: tx.segments(tx.encode(TEXT20), seq=7), runs))
    res["tts"] = _stats(timed(lambda: bundle.tts_mel(seg), runs))
    res["griffin_lim"] = _stats(timed(lambda: vocode(mel, n_iter=tx.gl_iters), runs))
    res["assemble"] = _stats(timed(lambda: assemble(audio / np.float32(np.abs(audio).max())), runs))
    return res


def bench_rx(bundle, runs: int) -> dict:
    from edge_runtime import Receiver, Transmitter

    tx = Transmitter(bundle=bundle)
    wav = tx.synthesize(TEXT20)
    window = wav[message_offset(tx.air_frame):]     # first token .. end of the tail
    tail = int(round(tx.air_frame.tail_s * SR))
    assert len(window) > tail

    def decode():
        lp = bundle.asr_logits(logmel(normalize_rms(window)))
        toks = vocab.ctc_greedy(lp.argmax(axis=1))
        return toks, framing.parse_segment(toks)

    toks, seg = decode()
    ok = seg is not None and vocab.decode(seg.payload) == TEXT20
    res = dict(window_s=len(window) / SR, decoded_ok=bool(ok), decoded=vocab.decode(toks))
    res["decode"] = _stats(timed(decode, runs))
    w = window
    res["mel"] = _stats(timed(lambda: logmel(normalize_rms(w)), runs))
    m = logmel(normalize_rms(w))
    res["asr"] = _stats(timed(lambda: bundle.asr_logits(m), runs))

    # The whole Receiver on that one transmission (chirp search + early decode).
    def receiver():
        rx = Receiver(bundle=bundle)
        out = []
        for i in range(0, len(wav), 1600):
            out += rx.feed(wav[i: i + 1600])
        return out + rx.flush()

    got = receiver()
    res["receiver_ok"] = any(mm.valid and mm.text == TEXT20 for mm in got)
    res["receiver_one_message"] = _stats(timed(receiver, max(5, runs // 3), warmup=1))
    if "fast" in getattr(bundle, "profiles", ()):
        # the same message at the fast profile: a stride-4 receiver with
        # stretched reads (artoo.json asr_stretch) reads its window twice
        fast = Transmitter(bundle=bundle, profile="fast").synthesize(TEXT20)

        def receiver_fast():
            rx = Receiver(bundle=bundle)
            out = []
            for i in range(0, len(fast), 1600):
                out += rx.feed(fast[i: i + 1600])
            return out + rx.flush(), rx.stats

        got, st = receiver_fast()
        res["receiver_fast_ok"] = any(mm.valid and mm.text == TEXT20 for mm in got)
        res["receiver_fast_decodes"] = int(st["decodes"])
        res["receiver_fast_stretched"] = int(st.get("stretched", 0))
        res["receiver_one_fast_message"] = _stats(timed(receiver_fast, max(5, runs // 3), warmup=1))
    return res


def make_stream(bundle, seconds: float = 60.0, seed: int = 0) -> tuple[np.ndarray, int]:
    """``seconds`` of transmissions with 0.3-2 s gaps in real noise at 10 dB."""
    from benchmarks import streams as S
    from edge_runtime import Transmitter

    synth = S.Synth(Transmitter(bundle=bundle))
    cond = S.Condition("bench_runtime", snr_db=10.0, noise="real")
    texts = S.test_messages(40, seed)
    n = 1
    while True:   # the most messages whose stream fits in `seconds`
        st = S.build_stream(synth, texts[: n + 1], cond, seed)
        if st.seconds > seconds:
            break
        n += 1
    st = S.build_stream(synth, texts[:n], cond, seed)
    x = np.zeros(int(round(seconds * SR)), np.float32)
    x[: min(len(x), len(st.wav))] = st.wav[: len(x)]
    if len(st.wav) < len(x):   # pad with the same noise level
        loop = S.NoiseLoop(np.random.default_rng(seed))
        x[len(st.wav):] = loop.read(len(x) - len(st.wav)) * np.float32(np.std(st.wav[: SR // 2]))
    return x, n


RX_CMD: list[str] | None = None      # --rx-cmd: e.g. an installed `artoo-rx`


def rx_command() -> tuple[list[str], str]:
    """artoo-rx of this checkout (`python -m edge_runtime.cli_rx`, what the
    artoo-rx entry point runs), unless --rx-cmd names another."""
    if RX_CMD:
        exe = shutil.which(RX_CMD[0]) or RX_CMD[0]
        return [exe, *RX_CMD[1:]], " ".join(RX_CMD)
    return [sys.executable, "-m", "edge_runtime.cli_rx"], "python -m edge_runtime.cli_rx"


# A small launcher process runs the command and reports its wall time and peak
# RSS. Measuring from this (large) process instead would be wrong: Linux carries
# a forked child's pre-exec high-water mark (a copy of this process) into
# ru_maxrss, so every child would look as big as the benchmark itself.
_LAUNCHER = r"""
import os, resource, subprocess, sys, time
t0 = time.perf_counter()
p = subprocess.run(sys.argv[1:], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
wall = time.perf_counter() - t0
sys.stdout.buffer.write(p.stdout)
sys.stderr.buffer.write(p.stderr)
sys.stderr.write("\nARTOO_MEASURED %.6f %d %d\n" % (wall, resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss, p.returncode))
"""


def run_measured(args: list[str], env: dict) -> tuple[float, int, int, str, str]:
    """(wall s incl. start-up, peak RSS KiB, exit code, stdout, stderr) of one run."""
    p = subprocess.run([sys.executable, "-S", "-c", _LAUNCHER, *args], cwd=REPO, env=env,
                       capture_output=True, text=True)
    head, _, tail = p.stderr.rpartition("ARTOO_MEASURED ")
    wall, kb, rc = tail.split()
    return float(wall), int(kb), int(rc), p.stdout, head


def bench_cli(bundle, models_dir: str | None, runs: int, seconds: float = 60.0) -> dict:
    from edge_runtime.audio_io import write_wav

    wav, n_msgs = make_stream(bundle, seconds)
    cmd, shown = rx_command()
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(REPO))
    walls, rss, counts = [], [], []
    with tempfile.TemporaryDirectory() as d:
        path = os.path.join(d, "stream60.wav")
        write_wav(path, wav, SR)
        args = cmd + ["--input", path, "--json", "--threads", "1", "--models", str(models_dir)]
        for _ in range(runs):
            wall, kb, rc, out, err = run_measured(args, env)
            if rc != 0:
                raise RuntimeError(f"{shown} exited {rc}: {err.strip()}")
            lines = [json.loads(s) for s in out.splitlines() if s.strip()]
            walls.append(wall)
            rss.append(kb * 1024 / 1e6)          # KiB -> MB (10^6 bytes)
            counts.append(sum(1 for m in lines if m.get("valid")))
    med = statistics.median(walls)
    return dict(command=" ".join(shown.split() + ["--input", "stream60.wav", "--json", "--threads", "1",
                                                  "--models", str(models_dir)]),
                stream_s=seconds, messages_in_stream=n_msgs, valid_decoded=counts,
                wall_s=walls, wall_median_s=med, rtf=med / seconds, rtf_all=[w / seconds for w in walls],
                peak_rss_mb=rss, peak_rss_max_mb=max(rss))


def startup_only(models_dir: str | None, runs: int = 3) -> float:
    """Wall time of artoo-rx on a 0.5 s file (start-up + model load), median."""
    from edge_runtime.audio_io import write_wav

    cmd, _ = rx_command()
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(REPO))
    ts = []
    with tempfile.TemporaryDirectory() as d:
        path = os.path.join(d, "short.wav")
        write_wav(path, np.zeros(SR // 2, np.float32), SR)
        args = cmd + ["--input", path, "--threads", "1", "--models", str(models_dir)]
        for _ in range(runs):
            wall, _, rc, _, err = run_measured(args, env)
            if rc != 0:
                raise RuntimeError(f"artoo-rx exited {rc}: {err.strip()}")
            ts.append(wall)
    return statistics.median(ts)


def _pf(ok: bool) -> str:
    return "PASS" if ok else "MISS"


def format_report(r: dict) -> str:
    tx, rx, cli = r["tx"], r["rx"], r["cli"]
    L = [f"Artoo edge runtime, 1 core (OMP_NUM_THREADS=1, ORT intra-op threads 1), "
         f"models {r['models']} ({r.get('step', '?')}), {r['machine']}",
         f"  {'figure':<52} {'target':>9} {'measured':>12}"]
    L.append(f"  {'TX 20-char message (tokenise+TTS+GL+preamble), median':<52} {'<= 25 ms':>9} "
             f"{tx['total']['median_ms']:>9.1f} ms  {_pf(tx['total']['median_ms'] <= TARGETS['tx_ms'])}")
    L.append(f"  {'RX decode, one 20-char window (mel+ASR+CTC+CRC)':<52} {'<= 5 ms':>9} "
             f"{rx['decode']['median_ms']:>9.2f} ms  {_pf(rx['decode']['median_ms'] <= TARGETS['rx_ms'])}")
    L.append(f"  {'artoo-rx --input 60 s stream: real-time factor':<52} {'<= 0.03':>9} "
             f"{cli['rtf']:>12.4f}  {_pf(cli['rtf'] <= TARGETS['rtf'])}")
    L.append(f"  {'artoo-rx peak RSS':<52} {'<= 150 MB':>9} "
             f"{cli['peak_rss_max_mb']:>10.1f} MB  {_pf(cli['peak_rss_max_mb'] <= TARGETS['rss_mb'])}")
    L.append("")
    L.append(f"  TX breakdown ({tx['segment_tokens']}-token segment, {tx['mel_frames']} mel frames, "
             f"{tx['audio_s']:.2f} s of audio), medians: tokenise+framing {tx['tokenise']['median_ms']:.2f} ms, "
             f"TTS {tx['tts']['median_ms']:.2f} ms, Griffin-Lim {tx['griffin_lim']['median_ms']:.2f} ms "
             f"({tx['griffin_lim']['median_ms'] / tx['gl_iters']:.2f} ms x {tx['gl_iters']} iterations), "
             f"preamble {tx['assemble']['median_ms']:.2f} ms (total min {tx['total']['min_ms']:.1f}, "
             f"p90 {tx['total']['p90_ms']:.1f} ms, {tx['total']['runs']} runs)")
    L.append(f"  RX breakdown ({rx['window_s']:.2f} s window, decoded {'OK' if rx['decoded_ok'] else 'WRONG: ' + repr(rx['decoded'])}): "
             f"mel {rx['mel']['median_ms']:.2f} ms, ASR {rx['asr']['median_ms']:.2f} ms "
             f"(decode min {rx['decode']['min_ms']:.2f}, p90 {rx['decode']['p90_ms']:.2f} ms); "
             f"whole Receiver on that transmission {rx['receiver_one_message']['median_ms']:.1f} ms "
             f"({'valid' if rx['receiver_ok'] else 'NOT decoded'})"
             + (f"; at the fast profile {rx['receiver_one_fast_message']['median_ms']:.1f} ms "
                f"({'valid' if rx['receiver_fast_ok'] else 'NOT decoded'}, {rx['receiver_fast_decodes']} ASR reads, "
                f"{rx['receiver_fast_stretched']} stretched)" if "receiver_one_fast_message" in rx else ""))
    L.append(f"  artoo-rx: `{cli['command']}`: wall {', '.join(f'{w:.2f}' for w in cli['wall_s'])} s "
             f"(median {cli['wall_median_s']:.2f} s; start-up alone ~{r['startup_s']:.2f} s); "
             f"valid messages {cli['valid_decoded']} of {cli['messages_in_stream']} sent; "
             f"peak RSS {', '.join(f'{v:.0f}' for v in cli['peak_rss_mb'])} MB")
    return "\n".join(L)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="bench_runtime", description=__doc__.split("\n\n")[0])
    ap.add_argument("--models", default=None)
    ap.add_argument("--runs", type=int, default=30, help="timed runs per figure (>= 20)")
    ap.add_argument("--cli-runs", type=int, default=5)
    ap.add_argument("--rx-cmd", default=None,
                    help="receiver command to time instead of this checkout's (e.g. 'artoo-rx')")
    ap.add_argument("--json", metavar="FILE")
    a = ap.parse_args(argv)
    from edge_runtime.inference import ModelBundle

    global RX_CMD
    RX_CMD = a.rx_cmd.split() if a.rx_cmd else None
    bundle = ModelBundle.load(a.models, threads=1)
    a.models = str(bundle.models_dir)
    r = dict(models=str(bundle.models_dir), step=bundle.provenance,
             machine=f"{os.cpu_count()} CPUs, load avg {os.getloadavg()[0]:.2f}")
    r["tx"] = bench_tx(bundle, a.runs)
    r["rx"] = bench_rx(bundle, a.runs)
    r["cli"] = bench_cli(bundle, a.models, a.cli_runs)
    r["startup_s"] = startup_only(a.models)
    r["load_after"] = os.getloadavg()[0]
    print(format_report(r))
    if a.json:
        Path(a.json).write_text(json.dumps(r, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
