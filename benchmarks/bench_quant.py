"""Compare int8 quantisation schemes for the Artoo ONNX graphs.

    python benchmarks/bench_quant.py [--checkpoint models/artoo.pt] [--messages 50] [--runs 20]

For each scheme (see exporter.export.QUANT_METHODS) it reports:

* graph sizes (bytes on disk, both graphs and the total);
* latency: onnxruntime CPU, 1 intra-op thread, median of --runs after 3
  warm-ups (the schemes take turns, run by run), TTS on a 48-token segment
  (the longest: 40 payload + 8 framing), ASR on a 300-frame window (the
  model window);
* TTS fidelity vs fp32 on --messages random framed messages: fraction with
  identical predicted durations, mean |duration - fp32| in frames per token,
  max / mean |mel - mel_fp32| compared token by token (each token's first
  min(d, d_fp32) frames, so one duration rounding the other way does not
  misalign the rest);
* ASR fidelity vs fp32 on the synthesizer's (PS) mel of the same messages:
  greedy-CTC token agreement (1 - edits / fp32 tokens) and exact-sequence
  agreement, plus the CER against the sent tokens (PS input), and the CER of
  the whole quantised link in the mel domain (TTS -> ASR) and through Griffin-Lim
  (TTS -> GL -> logmel -> ASR, no channel). The CERs only mean something for a
  trained checkpoint.

The schemes (exporter.export.QUANT_METHODS): (a) dyn-matmul: dynamic, int8
MatMul/Gemm weights only; (a') dyn-matmul-pc: the same per channel; (a'')
dyn-matmul-u8: uint8 weights; (a+) dyn-matmul-u8-wconv: (a'') with the Conv
kernels and the embedding also *stored* int8 (DequantizeLinear -> float op);
(b0) dyn-all-s8: quantize_dynamic's defaults (Conv -> ConvInteger(u8, s8));
(b) dyn-all-u8: uint8 weights incl. Conv (ConvInteger(u8, u8)); (c)
static-qdq: static QDQ, per-channel int8 weights, uint8 activations, MinMax
calibration on synthesizer data (PS mels + fp32 TTS mels for the ASR, framed
random messages for the TTS).

Results (runs/main best.pt, step 1500; x86-64 AVX2 without VNNI, 2 cores
shared with a training run, onnxruntime 1.32, 1 thread; latencies are for
size, not speed: int8 buys no time on this CPU at these matrix sizes):

    | method              | TTS bytes | ASR bytes | total MB | TTS ms | ASR ms | mel max|d| | mel mean|d| | max|d| same-dur | dur == | |d dur| | ASR tok agree | ASR seq == | PS CER | TTS>ASR CER | TTS>GL>ASR CER |
    |---------------------|-----------|-----------|----------|--------|--------|------------|-------------|-----------------|--------|---------|---------------|------------|--------|-------------|----------------|
    | fp32                | 4,789,596 | 3,822,983 |     8.61 |   28.2 |   10.2 |      0.000 |      0.0000 |           0.000 |   1.00 |   0.000 |         1.000 |       1.00 |  0.034 |       0.051 |          0.056 |
    | dyn-matmul          | 1,650,317 | 1,117,176 |     2.77 |   27.7 |    9.9 |      1.425 |      0.0198 |           1.425 |   0.72 |   0.010 |         0.999 |       0.96 |  0.034 |       0.049 |          0.058 |
    | dyn-matmul-pc       | 1,686,522 | 1,149,346 |     2.84 |   28.4 |   10.3 |      1.943 |      0.0531 |           1.943 |   0.68 |   0.013 |         0.993 |       0.80 |  0.035 |       0.048 |          0.063 |
    | dyn-matmul-u8       | 1,650,327 | 1,117,192 |     2.77 |   26.9 |   10.1 |      0.123 |      0.0087 |           0.110 |   0.72 |   0.010 |         0.999 |       0.98 |  0.035 |       0.052 |          0.057 |
    | dyn-matmul-u8-wconv | 1,308,960 | 1,070,541 |     2.38 |   26.6 |   10.4 |      0.292 |      0.0096 |           0.176 |   0.70 |   0.013 |         1.000 |       1.00 |  0.034 |       0.050 |          0.054 |
    | dyn-all-s8          | 1,308,376 | 1,071,219 |     2.38 |   28.2 |   12.9 |      1.423 |      0.0214 |           1.287 |   0.54 |   0.024 |         0.999 |       0.98 |  0.035 |       0.048 |          0.051 |
    | dyn-all-u8          | 1,308,387 | 1,071,238 |     2.38 |   30.6 |   10.7 |      0.187 |      0.0105 |           0.163 |   0.46 |   0.024 |         0.999 |       0.96 |  0.036 |       0.050 |          0.060 |
    | static-qdq          | 1,407,452 | 1,108,326 |     2.52 |   36.2 |   10.9 |      1.912 |      0.0627 |           1.897 |   0.38 |   0.035 |         0.995 |       0.86 |  0.036 |       0.058 |          0.061 |

* (a) and (a') are 10x worse on the mel than (a''), which differs only in
  uint8 weights: the signature of onnxruntime's u8 x s8 kernel saturating
  on AVX2 without VNNI (max |d| same-dur 1.4 vs 0.11).
* (a) / (a'') miss the 2.5 MB budget (2.77 MB): the duration predictor's
  Conv kernels and the embedding stay fp32. (a+) stores those int8 per
  channel (the ops still run in float): 2.38 MB, ASR agreement 1.000, and
  the end-to-end CERs match fp32. It is the default.
* (b0), quantize_dynamic's defaults, makes ConvInteger(u8, s8): 1.32 runs it,
  but onnxruntime 1.16.3 (still allowed by pyproject) refuses the graph with
  NOT_IMPLEMENTED. (b) (uint8 ConvInteger) runs everywhere but quantises the
  duration predictor's activations: twice the duration changes of (a+).
* (c) static QDQ: per-tensor MinMax activation ranges calibrated on PS data
  are the least faithful (duration changes in 62% of messages, ASR sequence
  agreement 0.86) and the largest int8 file.
* "dur ==" < 1 everywhere: a predicted log-duration near a rounding boundary
  flips by one frame (|d dur| ~0.01 frame per token); CTC does not mind.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
if not __package__:  # run as a script (python benchmarks/x.py)
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from edge_runtime.griffinlim import vocode  # noqa: E402
from edge_runtime.mel import logmel, normalize_rms  # noqa: E402
from exporter import export as ex  # noqa: E402
from exporter.metrics import edit_distance  # noqa: E402


def time_interleaved(rows: list[dict], msgs: list[list[int]], runs: int, warmup: int = 3) -> None:
    """Median latency per scheme; the schemes take turns run by run, so a
    change in background load hits them all alike."""
    long_msg = (msgs[int(np.argmax([len(m) for m in msgs]))] * 2)[:48]
    window = ex.ps_mel(long_msg)[:300]
    live = [r for r in rows if "_sessions" in r and "error" not in r]
    times: dict[int, tuple[list[float], list[float]]] = {id(r): ([], []) for r in live}
    for i in range(warmup + runs):
        for r in live:
            s_tts, s_asr = r["_sessions"]
            t0 = time.perf_counter()
            ex.run_tts(s_tts, long_msg)
            t1 = time.perf_counter()
            ex.run_asr(s_asr, window)
            t2 = time.perf_counter()
            if i >= warmup:
                times[id(r)][0].append((t1 - t0) * 1e3)
                times[id(r)][1].append((t2 - t1) * 1e3)
    for r in live:
        r["tts_ms"], r["asr_ms"] = (statistics.median(x) for x in times[id(r)])


def agreement(refs: list[list[int]], hyps: list[list[int]]) -> tuple[float, float]:
    edits = sum(edit_distance(r, h) for r, h in zip(refs, hyps))
    n = max(1, sum(len(r) for r in refs))
    return 1.0 - edits / n, float(np.mean([r == h for r, h in zip(refs, hyps)]))


def cer(refs: list[list[int]], hyps: list[list[int]]) -> float:
    return sum(edit_distance(r, h) for r, h in zip(refs, hyps)) / max(1, sum(len(r) for r in refs))


def aligned_diff(mel: np.ndarray, dur: np.ndarray, rmel: np.ndarray, rdur: np.ndarray) -> np.ndarray:
    """|mel - ref| token by token: each token's first min(d, d_ref) frames, so
    a duration that rounds the other way does not shift the rest."""
    s, rs = np.cumsum(dur) - dur, np.cumsum(rdur) - rdur
    parts = [np.abs(mel[a : a + n] - rmel[b : b + n]).ravel() for a, b, n in zip(s, rs, np.minimum(dur, rdur)) if n > 0]
    return np.concatenate(parts) if parts else np.zeros(1, np.float32)


def evaluate(tts_path: Path, asr_path: Path, msgs: list[list[int]], ps: list[np.ndarray], runs: int, ref: dict | None) -> dict:
    s_tts, s_asr = ex.session(tts_path, 1), ex.session(asr_path, 1)
    res = {"tts_bytes": tts_path.stat().st_size, "asr_bytes": asr_path.stat().st_size, "_sessions": (s_tts, s_asr)}
    tts_out = [ex.run_tts(s_tts, m) for m in msgs]
    asr_ps = [ex.greedy(ex.run_asr(s_asr, m)) for m in ps]
    asr_tts = [ex.greedy(ex.run_asr(s_asr, mel)) for mel, _ in tts_out]
    asr_gl = [ex.greedy(ex.run_asr(s_asr, logmel(normalize_rms(vocode(mel))))) for mel, _ in tts_out]
    res.update(ps_cer=cer(msgs, asr_ps), e2e_mel_cer=cer(msgs, asr_tts), e2e_gl_cer=cer(msgs, asr_gl))
    res["_tts"], res["_asr_ps"] = tts_out, asr_ps
    if ref is None:
        res.update(mel_max=0.0, mel_mean=0.0, mel_max_same=0.0, dur_match=1.0, dur_diff=0.0, asr_agree=1.0, asr_exact=1.0)
        return res
    diffs, same, ddur = [], 0, []
    for (mel, dur), (rmel, rdur) in zip(tts_out, ref["_tts"]):
        same += int(np.array_equal(dur, rdur))
        ddur.append(float(np.mean(np.abs(dur - rdur))))
        diffs.append(aligned_diff(mel, dur, rmel, rdur))
    d = np.concatenate(diffs)
    same_d = [x for x, (_, a), (_, b) in zip(diffs, tts_out, ref["_tts"]) if np.array_equal(a, b)]
    res["mel_max_same"] = float(np.concatenate(same_d).max()) if same_d else float("nan")
    agree, exact = agreement(ref["_asr_ps"], asr_ps)
    res.update(mel_max=float(d.max()), mel_mean=float(d.mean()), dur_match=same / len(msgs), dur_diff=float(np.mean(ddur)),
               asr_agree=agree, asr_exact=exact)
    return res


COLS = [
    ("method", "{}", "method"), ("tts_bytes", "{:,}", "TTS bytes"), ("asr_bytes", "{:,}", "ASR bytes"),
    ("total_mb", "{:.2f}", "total MB"), ("tts_ms", "{:.1f}", "TTS ms"), ("asr_ms", "{:.1f}", "ASR ms"),
    ("mel_max", "{:.3f}", "mel max|d|"), ("mel_mean", "{:.4f}", "mel mean|d|"), ("mel_max_same", "{:.3f}", "max|d| same-dur"), ("dur_match", "{:.2f}", "dur =="), ("dur_diff", "{:.3f}", "|d dur|"),
    ("asr_agree", "{:.3f}", "ASR tok agree"), ("asr_exact", "{:.2f}", "ASR seq =="),
    ("ps_cer", "{:.3f}", "PS CER"), ("e2e_mel_cer", "{:.3f}", "TTS>ASR CER"), ("e2e_gl_cer", "{:.3f}", "TTS>GL>ASR CER"),
]


def table(rows: list[dict]) -> str:
    cells = [[h for _, _, h in COLS]]
    for r in rows:
        if "error" in r:
            cells.append([r["method"], "FAILED: " + r["error"]] + [""] * (len(COLS) - 2))
        else:
            cells.append([fmt.format(r[k]) for k, fmt, _ in COLS])
    widths = [max(len(c[i]) for c in cells if not (c[1].startswith("FAILED") and i == 1)) for i in range(len(COLS))]
    lines = []
    for j, c in enumerate(cells):
        if c[1].startswith("FAILED"):
            lines.append(f"| {c[0].ljust(widths[0])} | {c[1]}")
        else:
            lines.append("| " + " | ".join(x.rjust(w) if i else x.ljust(w) for i, (x, w) in enumerate(zip(c, widths))) + " |")
        if j == 0:
            lines.append("|" + "|".join("-" * (w + 2) for w in widths) + "|")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", type=Path, default=Path("models/artoo.pt"))
    p.add_argument("--messages", type=int, default=50)
    p.add_argument("--runs", type=int, default=20)
    p.add_argument("--methods", nargs="+", default=list(ex.QUANT_METHODS), choices=list(ex.QUANT_METHODS))
    p.add_argument("--json", type=Path, default=None, help="also write the rows as JSON here")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    try:
        ck = ex.load_checkpoint(args.checkpoint)
    except ex.ExportError as e:
        print(f"bench_quant: {e}", file=sys.stderr)
        return 1
    tts, asr = ex.build_models(ck)
    msgs = ex.random_messages(args.messages, seed=2024)  # eval set; calibration uses another seed
    ps = [ex.ps_mel(m) for m in msgs]
    rows: list[dict] = []
    with tempfile.TemporaryDirectory(prefix="artoo-bench-") as td:
        tmp = Path(td)
        fp32 = {"tts": ex.export_tts(tts, tmp / "tts.onnx"), "asr": ex.export_asr(asr, tmp / "asr.onnx")}
        ver = ex.verify_fp32(tts, asr, fp32["tts"], fp32["asr"])
        calib = ex.calibration_feeds(tts_path=fp32["tts"])
        ref = None
        for method in ["fp32"] + [m for m in args.methods if m != "fp32"]:
            row: dict = {"method": method}
            try:
                t0 = time.time()
                q = {r: (fp32[r] if method == "fp32" else ex.quantize(method, fp32[r], tmp / f"{r}.{method}.onnx", calib[r])) for r in ("tts", "asr")}
                row["quantize_s"] = time.time() - t0
                row.update(evaluate(q["tts"], q["asr"], msgs, ps, args.runs, ref))
                row["total_mb"] = (row["tts_bytes"] + row["asr_bytes"]) / 1e6
            except Exception as e:  # noqa: BLE001 - a scheme that does not run is a result
                row["error"] = (str(e).strip().splitlines() or [type(e).__name__])[-1][:160]
            if method == "fp32":
                ref = row
            rows.append(row)
            print(f"  {method}: done", file=sys.stderr, flush=True)
        time_interleaved(rows, msgs, args.runs)
    print(f"checkpoint {args.checkpoint} (step {ck.get('step')}), {args.messages} messages, onnxruntime 1 thread, median of {args.runs}")
    print(f"fp32 ONNX vs torch: TTS max |d| {ver['tts_max_abs']:.2e}, ASR max |d| {ver['asr_max_abs']:.2e}")
    print(table(rows))
    for m in args.methods:
        print(f"  {m}: {ex.QUANT_METHODS[m]}")
    print(f"default for --quantize int8: {ex.DEFAULT_INT8}")
    if args.json:
        args.json.write_text(json.dumps([{k: v for k, v in r.items() if not k.startswith("_")} for r in rows], indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
