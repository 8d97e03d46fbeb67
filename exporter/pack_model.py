"""Build the frozen text model of :mod:`edge_runtime.packing`.

    python -m exporter.pack_model [TEXT ...] [--out edge_runtime/pack_model.npy]

Counts which payload token follows which in plain English prose (default:
the licence texts Debian ships in /usr/share/common-licenses: 230k
characters of ordinary English, none of it robot traffic or Artoo's corpus),
mixes the pair statistics with the single-token ones and a uniform floor,
gives the robot commands a share after a space, at the start and after
another command, and writes every row as integer frequencies summing to
``packing.TOTAL``. The table is part of the link protocol: a transmitter and
a receiver with different tables cannot talk, so ``edge_runtime.packing``
checks its hash (PACK_MODEL_SHA256) and a new table means a new constant.
"""
from __future__ import annotations

import argparse
import glob
import hashlib
import sys
from pathlib import Path

import numpy as np

from edge_runtime import packing, vocab

DEFAULT_TEXTS = "/usr/share/common-licenses/*"
# Weights of the mix: pairs, single tokens, uniform floor (every token
# stays encodable in every context).
W_PAIR, W_SINGLE, W_FLOOR = 0.80, 0.15, 0.05
P_END = 1 / 32            # the message ends here
P_END_SENTENCE = 1 / 4    # ... after '.', '!' or '?'
P_COMMAND = 0.04          # a robot command, after a space or another command
P_COMMAND_START = 0.30    # ... as the first token
COMMAND_IDS = range(vocab.FIRST_COMMAND, vocab.VOCAB_SIZE)


def token_ids(text: str) -> list[int]:
    """Lower-cased prose as payload token ids: runs of white space become one
    space, characters outside the vocabulary are dropped."""
    text = " ".join(text.lower().split())
    out = []
    for ch in text:
        i = vocab.TOKEN_TO_ID.get(ch)
        if i is not None and i in packing.INDEX:
            out.append(i)
    return out


def build(ids: list[int]) -> np.ndarray:
    n = packing.N_SYMBOLS                  # payload ids + END
    end = packing.END
    idx = np.array([packing.INDEX[i] for i in ids])
    pairs = np.zeros((n, n))
    np.add.at(pairs, (idx[:-1], idx[1:]), 1.0)
    single = np.bincount(idx, minlength=n).astype(float)
    single /= single.sum()
    floor = np.full(n, 1.0 / (n - 1))
    floor[end] = 0.0
    commands = np.zeros(n)
    commands[[packing.INDEX[i] for i in COMMAND_IDS]] = 1.0
    commands /= commands.sum()
    sentence_ends = {packing.INDEX[vocab.TOKEN_TO_ID[c]] for c in ".!?"}
    command_ctx = {packing.INDEX[i] for i in COMMAND_IDS} | {packing.INDEX[vocab.SPACE]}

    probs = np.zeros((packing.N_CONTEXTS, n))
    for ctx in range(packing.N_CONTEXTS):
        prev = ctx - 1                      # context 0: the start of the message
        if prev >= 0 and pairs[prev].sum() > 0:
            body = W_PAIR * pairs[prev] / pairs[prev].sum() + W_SINGLE * single + W_FLOOR * floor
        else:
            body = (W_PAIR + W_SINGLE) * single + W_FLOOR * floor
        body[end] = 0.0
        body /= body.sum()
        share = P_COMMAND_START if prev < 0 else P_COMMAND if prev in command_ctx else 0.0
        body = (1 - share) * body + share * commands
        p_end = 0.0 if prev < 0 else P_END_SENTENCE if prev in sentence_ends else P_END
        probs[ctx] = (1 - p_end) * body
        probs[ctx, end] = p_end
    return quantize(probs)


def quantize(probs: np.ndarray) -> np.ndarray:
    """Rows of probabilities -> uint16 frequencies, each >= 1 (END at the
    start excepted: a message has at least one token), summing to TOTAL."""
    out = np.maximum(1, np.round(probs * packing.TOTAL)).astype(np.int64)
    out[0, packing.END] = 0
    for row in out:
        row[int(np.argmax(row))] += packing.TOTAL - int(row.sum())
    assert (out.sum(axis=1) == packing.TOTAL).all() and out.max() < 2**16
    return out.astype(np.uint16)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="pack_model", description=__doc__.split("\n\n")[0])
    ap.add_argument("texts", nargs="*", help=f"plain-text files (default: {DEFAULT_TEXTS})")
    ap.add_argument("--out", type=Path, default=Path(packing.__file__).with_name(packing.MODEL_FILE))
    a = ap.parse_args(argv)
    files = sorted(a.texts or glob.glob(DEFAULT_TEXTS))
    files = [f for f in files if Path(f).is_file() and not Path(f).is_symlink()]
    if not files:
        print("pack_model: no text files", file=sys.stderr)
        return 2
    ids: list[int] = []
    for f in files:
        ids += token_ids(Path(f).read_text(errors="ignore")) + [vocab.SPACE]
    table = build(ids)
    np.save(a.out, table)
    print(f"pack_model: {len(ids)} tokens from {len(files)} files -> {a.out} "
          f"(sha256 {hashlib.sha256(a.out.read_bytes()).hexdigest()})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
