"""Seeded synthetic corpus of 15,000 messages (3-40 tokens), split 80/10/10.

60% robot-command templates, 20% general English, 10% pure command
sequences, 10% random character sequences that include the reserved tokens.
"""
from __future__ import annotations

import numpy as np

from edge_runtime import framing, vocab

_C = [f"<{c}>" for c in vocab.COMMANDS]
_MOVE = ["<FWD>", "<BWD>", "<LEFT>", "<RIGHT>", "<UP>", "<DOWN>", "<ROTATE>"]
_OBJ = ["box", "cup", "door", "tool", "crate", "valve", "bin", "panel", "cable", "shelf", "arm", "bolt", "ball"]
_PLACE = ["dock", "bay 3", "zone a", "room 12", "lab", "hall", "gate 7", "station b", "base", "corner"]
_NAME = ["r2", "unit 4", "bot-7", "alpha", "beta", "rover", "scout", "mule 2", "arm 1", "drone 9"]
_UNIT = ["m", "cm", "mm", "deg", "s", "kg"]
_TEMPLATES = [
    "<STOP> {name}", "<GO> {name}", "{move} {num} {unit}", "<GOTO> {place}", "<GRAB> {obj}", "<DROP> {obj} at {place}",
    "<LIFT> {obj} {num} {unit}", "<ACK> {num}", "<NACK> {num}", "<STATUS> {name}: <OK>", "<REPORT> {obj} at {place}",
    "<ALERT> {obj} in {place}!", "<EMERG> <STOP> all", "<SCAN> {place}", "<POINT> {obj}", "<REACH> {obj}", "<READY>?",
    "<WAIT> {num} s", "<FOLLOW> {name}", "<LEAD> to {place}", "<FORM> line", "<CHARGE> at {place}", "<ERROR> {num}: {obj}",
    "<ROTATE> {num} deg", "<FAST> {move} {num} {unit}", "<SLOW> {move}", "<OPEN> {obj}", "<CLOSE> {obj}", "<PUSH> {obj}",
    "<PULL> {obj} {num} {unit}", "<HOME>", "<SYNC> t+{num}", "<BUSY> ({num} s)", "<IDLE> @ {place}", "<YES>", "<NO>",
    "{name}: {move} {num}{unit}, then <STOP>", "<FAIL> {obj} #{num}", "<LOWER> {obj} to {num} {unit}", "<GO> {place}; <ACK>",
]
_ENGLISH = (
    "the quick brown fox jumps over the lazy dog. hello world! how are you today? meet me at the north door. "
    "battery is low, please return soon. all clear, moving on. the package has arrived. can you hear me? "
    "left wheel is stuck again. good morning team. we need more light here. watch out for the stairs. "
    "send the map to base. it is 4 pm and raining. keep a safe distance. the door is open. i see a red light. "
    "temperature is 21 degrees. path blocked by a chair. waiting for the next order. job done, thank you."
).split(". ")
_CHARS = list("abcdefghijklmnopqrstuvwxyz0123456789 .,!?-:;'\"()/@#_+") + [f"<R{i}>" for i in range(vocab.N_RESERVED)]


def _num(rng: np.random.Generator) -> str:
    r = rng.random()
    if r < 0.5:
        return str(int(rng.integers(0, 100)))
    if r < 0.8:
        return f"{rng.uniform(0, 10):.1f}"
    return str(int(rng.integers(100, 10000)))


def _template(rng: np.random.Generator) -> str:
    t = _TEMPLATES[int(rng.integers(len(_TEMPLATES)))]
    return t.format(
        name=rng.choice(_NAME), move=rng.choice(_MOVE), num=_num(rng), unit=rng.choice(_UNIT), place=rng.choice(_PLACE), obj=rng.choice(_OBJ)
    )


def _english(rng: np.random.Generator) -> str:
    s = _ENGLISH[int(rng.integers(len(_ENGLISH)))].strip()
    if rng.random() < 0.3:
        s += ". " + _ENGLISH[int(rng.integers(len(_ENGLISH)))].strip()
    return s


def _commands(rng: np.random.Generator) -> str:
    return " ".join(rng.choice(_C, size=int(rng.integers(2, 9)))) if rng.random() < 0.5 else "".join(rng.choice(_C, size=int(rng.integers(3, 20))))


def _random_chars(rng: np.random.Generator) -> str:
    return "".join(rng.choice(_CHARS, size=int(rng.integers(3, 41))))


def make_message(rng: np.random.Generator) -> list[int]:
    """One message as token ids, 3-40 tokens."""
    while True:
        r = rng.random()
        text = _template(rng) if r < 0.6 else _english(rng) if r < 0.8 else _commands(rng) if r < 0.9 else _random_chars(rng)
        ids = vocab.encode(text)
        if 3 <= len(ids) <= 40:
            return ids


def random_payload(rng: np.random.Generator) -> list[int]:
    """A uniformly random payload over every payload id (UNK excluded), 5-40
    tokens: every token and token pair, not just what the corpus favours."""
    ids = sorted(framing.PAYLOAD_IDS)
    return [int(x) for x in rng.choice(ids, size=int(rng.integers(5, 41)))]


def build_corpus(n: int = 15_000, seed: int = 1234) -> dict[str, list[list[int]]]:
    rng = np.random.default_rng(seed)
    msgs = [make_message(rng) for _ in range(n)]
    a, b = int(0.8 * n), int(0.9 * n)
    return {"train": msgs[:a], "val": msgs[a:b], "test": msgs[b:]}
