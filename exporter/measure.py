"""The codec table of issue #2 / paper Table VII, through the deployment path:

    TTS -> numpy Griffin-Lim (AUDIO.gl_iters) -> peak 0.9 -> preamble framing -> channel
        -> window at the first token -> numpy mel -> ASR -> greedy CTC

on the validation split, N messages per row, seeded. The receiver window
starts where the sender put the first token (scaled by the channel's drift):
this isolates the codec from the preamble detector, which the link-level
benchmarks (benchmarks/bench_streams.py) measure separately. CER is on the
payload tokens (framing digits excluded); a robot command counts as one symbol.

    python -m exporter.measure --checkpoint models/artoo.pt --n 200 --out docs/codec_table.json
"""
from __future__ import annotations

import argparse
import json
import zlib
import sys
import time
from pathlib import Path
from typing import Callable

import numpy as np

from edge_runtime import framing, vocab
from edge_runtime.config import AUDIO, FRAME
from edge_runtime.mel import logmel, normalize_rms
from edge_runtime.preamble import assemble, message_offset
from edge_runtime.synth import synthesize

from . import channel as ch
from .corpus import build_corpus
from .metrics import corpus_cer

PAPER_TTS_WAV = {"clean": 0.6, "noise_5dB": 3.1, "noise_0dB": 8.3, "reverb": 1.4, "reverb_rt60_0.4s": 1.4, "clip_0.5": 2.1, "drift_1pct": 1.8, "combined": 12.6}
PAPER_PS_WAV = {"clean": None, "noise_5dB": 8.7, "noise_0dB": 22.4, "reverb": 18.6, "reverb_rt60_0.4s": 18.6, "clip_0.5": 31.2, "drift_1pct": 14.9, "combined": 54.3}

Channel = Callable[[np.ndarray, np.random.Generator, int], tuple[np.ndarray, float]]


def _noise(snr: float) -> Channel:
    return lambda x, rng, i: (ch.add_noise(x, snr, "mixed", rng), 0.0)


def _reverb(x, rng, i):
    """The paper's reverb read as an echo train: x40% every 20 ms."""
    return ch.convolve(x, ch.echo_rir(0.4, 0.02)), 0.0


def _reverb_rt60(x, rng, i):
    """A harsher reading: exponentially decaying diffuse tail, RT60 0.4 s,
    20 ms pre-delay, as much reflected energy as direct."""
    return ch.convolve(x, ch.exp_rir(0.4, delay_s=0.02, rng=rng)), 0.0


def _clip(x, rng, i):
    return ch.hard_clip(x, 0.5), 0.0


def _drift(x, rng, i):
    r = 0.01 if i % 2 == 0 else -0.01
    return ch.drift(x, r), r


def _combined(x, rng, i):
    """All effects at once, randomised: EQ, clipping, reverb, drift, noise."""
    y = ch.peaking_eq(x, float(np.exp(rng.uniform(np.log(200), np.log(4000)))), float(rng.uniform(-6, 6)), 1.0)
    y = ch.hard_clip(y, float(rng.uniform(0.4, 0.7)))
    y = ch.convolve(y, ch.exp_rir(float(rng.uniform(0.2, 0.6)), rng=rng))
    r = float(rng.choice([-1, 1]) * rng.uniform(0.005, 0.015))
    y = ch.drift(y, r)
    y = ch.add_noise(y, float(rng.uniform(0, 10)), "mixed", rng)
    return y, r


ROWS: dict[str, Channel] = {
    "clean": lambda x, rng, i: (x, 0.0),
    "noise_5dB": _noise(5.0),
    "noise_0dB": _noise(0.0),
    "reverb": _reverb,
    "reverb_rt60_0.4s": _reverb_rt60,
    "clip_0.5": _clip,
    "drift_1pct": _drift,
    "combined": _combined,
}


def payload_of(tokens: list[int]) -> list[int]:
    """Payload of a decoded segment: the checked one if it parses, else the
    receiver's best guess (framing.guess_payload, what an invalid report shows)."""
    seg = framing.parse_segment(tokens)
    if seg is not None:
        return list(seg.payload)
    return framing.guess_payload(tokens)


def decode_window(bundle, wav: np.ndarray, drift: float, n_tokens: int) -> tuple[list[int], bool]:
    r = 1.0 + drift
    start = int(round(message_offset() * r))
    length = int((n_tokens * AUDIO.chip_samples + FRAME.tail_s * AUDIO.sample_rate) * r)
    m = logmel(normalize_rms(wav[start : start + length]))
    toks = vocab.ctc_greedy(bundle.asr_logits(m).argmax(-1))
    return toks, framing.parse_segment(toks) is not None


def token_audio(bundle, seq: list[int], path: str) -> np.ndarray:
    """One segment's token audio: the procedural synthesizer (``ps_wav``) or
    the deployment path (Transmitter.token_audio: TTS, Griffin-Lim, peak)."""
    if path == "ps_wav":
        return synthesize(seq)
    from edge_runtime.seqstate import SeqStore
    from edge_runtime.transmitter import Transmitter

    return Transmitter(bundle=bundle, seq_store=SeqStore(persist=False)).token_audio(seq)


def measure(bundle, payloads: list[list[int]], paths: list[str], rows: list[str], seed: int = 0, progress: bool = True) -> dict:
    out: dict = {}
    total = len(paths) * len(rows) * len(payloads)
    done, t0 = 0, time.time()
    for path in paths:
        # One Frame v2 segment per message (seq = index); a payload longer than
        # a segment holds (28 tokens at the default level) is scored on the
        # part its first segment carries.
        segs = [framing.encode_message(p, i)[0] for i, p in enumerate(payloads)]
        refs = [list(framing.parse_segment(s).payload) for s in segs]
        audio = [assemble(token_audio(bundle, s, path)) for s in segs]
        out[path] = {}
        for row in rows:
            rng = np.random.default_rng([seed, zlib.crc32(row.encode())])
            hyps, valid = [], 0
            for i, (s, a) in enumerate(zip(segs, audio)):
                y, r = ROWS[row](a, rng, i)
                toks, ok = decode_window(bundle, y, r, len(s))
                hyps.append(payload_of(toks))
                valid += ok
                done += 1
                if progress and done % 50 == 0:
                    print(f"\r[measure] {done}/{total} ({time.time() - t0:.0f}s)", end="", file=sys.stderr, flush=True)
            em = float(np.mean([h == p for h, p in zip(hyps, refs)]))
            out[path][row] = {"cer": round(100 * corpus_cer(refs, hyps), 2), "em": round(100 * em, 1), "crc_valid": round(100 * valid / len(segs), 1)}
    if progress:
        print(file=sys.stderr)
    return out


def to_markdown(results: dict, n: int) -> str:
    paths = list(results)
    head = "| row | paper TTS_WAV | " + " | ".join(f"{p} CER / EM" for p in paths) + " |"
    lines = [head, "|" + "---|" * (2 + len(paths))]
    for row in ROWS:
        if row not in results[paths[0]]:
            continue
        cells = [f"{results[p][row]['cer']:.2f} / {results[p][row]['em']:.0f}%" for p in paths]
        lines.append(f"| {row} | {PAPER_TTS_WAV[row]} | " + " | ".join(cells) + " |")
    return f"CER % (payload tokens) / exact match, {n} validation messages per row\n\n" + "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m exporter.measure", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", type=Path, default=Path("models/artoo.pt"))
    ap.add_argument("--onnx", type=Path, default=None, help="measure the exported ONNX graphs in this models dir instead")
    ap.add_argument("--n", type=int, default=200)
    ap.add_argument("--paths", default="tts_wav,ps_wav")
    ap.add_argument("--rows", default=",".join(ROWS))
    ap.add_argument("--untrained", action="store_true", help="also measure random weights (the ablation)")
    ap.add_argument("--out", type=Path, default=None, help="write JSON here (and .md beside it)")
    a = ap.parse_args(argv)
    from .bundles import TorchBundle

    if a.onnx:
        from edge_runtime.inference import ModelBundle

        bundle = ModelBundle.load(a.onnx)
    else:
        bundle = TorchBundle.from_checkpoint(a.checkpoint)
    payloads = build_corpus()["val"][: a.n]
    rows = a.rows.split(",")
    res = {"n": a.n, "source": str(a.onnx or a.checkpoint), "results": measure(bundle, payloads, a.paths.split(","), rows)}
    if a.untrained:
        res["untrained"] = measure(TorchBundle.untrained(), payloads, ["tts_wav"], rows)
    md = to_markdown(res["results"], a.n)
    if a.untrained:
        md += "\nUntrained (random weights), TTS_WAV:\n\n" + to_markdown(res["untrained"], a.n)
    print(md)
    if a.out:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(json.dumps(res, indent=1))
        a.out.with_suffix(".md").write_text(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
