"""The 128-token Artoo vocabulary (ids of the paper's public reference code).

Layout: 0 blank, 1 pad, 2 sos, 3 eos, 4 space, 5 unk, 6-31 a-z, 32-41 0-9,
42-57 punctuation, 58-83 reserved <R0>..<R25>, 84-127 robot commands.

Out-of-vocabulary rule (documented in README): text is NFKD-normalised and
combining marks are stripped (é -> e, ß -> ss via casefold); anything still
unknown raises :class:`VocabError` naming the offending characters. Nothing is
dropped silently.
"""
from __future__ import annotations

import difflib
import re
import unicodedata
from typing import Iterable, Sequence

import numpy as np

BLANK, PAD, SOS, EOS, SPACE, UNK = 0, 1, 2, 3, 4, 5
VOCAB_SIZE = 128

PUNCTUATION = ".,!?-:;'\"()/@#_+"
COMMANDS = (
    "STOP GO FWD BWD LEFT RIGHT UP DOWN FAST SLOW HOME GOTO GRAB DROP LIFT LOWER "
    "PUSH PULL OPEN CLOSE ROTATE SCAN POINT REACH ACK NACK READY WAIT ALERT EMERG "
    "STATUS REPORT YES NO OK FAIL SYNC LEAD FOLLOW FORM IDLE BUSY CHARGE ERROR"
).split()
FIRST_LETTER, FIRST_DIGIT, FIRST_PUNCT, FIRST_RESERVED, FIRST_COMMAND = 6, 32, 42, 58, 84
N_RESERVED = 26

assert len(PUNCTUATION) == 16 and len(COMMANDS) == 44

TOKENS: list[str] = ["<blank>", "<pad>", "<sos>", "<eos>", " ", "<unk>"]
TOKENS += [chr(ord("a") + i) for i in range(26)]
TOKENS += [str(i) for i in range(10)]
TOKENS += list(PUNCTUATION)
TOKENS += [f"<R{i}>" for i in range(N_RESERVED)]
TOKENS += [f"<{c}>" for c in COMMANDS]
assert len(TOKENS) == VOCAB_SIZE

TOKEN_TO_ID: dict[str, int] = {t: i for i, t in enumerate(TOKENS)}
# Bracketed tokens that may appear in user text (commands and reserved slots).
_BRACKETED = {t.upper(): i for i, t in enumerate(TOKENS) if t.startswith("<") and i >= FIRST_RESERVED}
_MAX_BRACKET = max(len(t) for t in _BRACKETED)
SPECIAL_IDS = frozenset({BLANK, PAD, SOS, EOS, UNK})
# What a message may carry: space and every printable token (unk excepted),
# in id order (edge_runtime.framing's payload alphabet, packing's digits).
PAYLOAD_ALPHABET: tuple[int, ...] = tuple(i for i in range(SPACE, VOCAB_SIZE) if i != UNK)


class VocabError(ValueError):
    """Text that cannot be expressed in the vocabulary."""


# `<WORD>` that looks like a command but is none: reported as an unknown
# command (with the nearest ones), not as the characters '<' and '>'.
_COMMAND_LIKE = re.compile(r"<([A-Za-z][A-Za-z0-9_]{0,15})>")


def nearest_commands(name: str, n: int = 3) -> list[str]:
    """The commands whose names are closest to ``name`` (``FOO`` -> ``<FWD>`` ...)."""
    close = difflib.get_close_matches(name.upper(), COMMANDS, n=n, cutoff=0.0)
    return [f"<{c}>" for c in close]


def _fold(ch: str) -> str:
    """Case-fold and strip accents from one character (may return '' or >1 chars)."""
    out = []
    for c in unicodedata.normalize("NFKD", ch.casefold()):
        if unicodedata.combining(c):
            continue
        out.append(c)
    return "".join(out)


def encode(text: str, *, strict: bool = True) -> list[int]:
    """Tokenise text: `<CMD>` tokens are matched greedily (case-insensitive),
    letters are case-folded, accents stripped, whitespace runs become one space.

    With strict=False unknown characters become <unk> instead of raising.
    """
    ids: list[int] = []
    bad: list[str] = []
    unknown: list[str] = []
    i, n = 0, len(text)
    while i < n:
        ch = text[i]
        if ch == "<":
            close = text.find(">", i + 1, i + _MAX_BRACKET + 1)
            if close != -1:
                tid = _BRACKETED.get(text[i : close + 1].upper())
                if tid is not None:
                    ids.append(tid)
                    i = close + 1
                    continue
            if strict:
                m = _COMMAND_LIKE.match(text, i)
                if m:
                    unknown.append(m.group(1))
                    i = m.end()
                    continue
        if ch.isspace():
            if ids and ids[-1] != SPACE:
                ids.append(SPACE)
            i += 1
            continue
        folded = _fold(ch)
        if folded and not folded.strip():
            # A spacing diacritic ('´', '¨', '¯') NFKD-folds to a space plus a
            # combining mark: it is not text we can say, so it is refused.
            bad.append(ch)
            if not strict:
                ids.append(UNK)
            i += 1
            continue
        for c in folded:
            tid = TOKEN_TO_ID.get(c)
            if tid is None or tid < SPACE or tid == UNK or tid >= FIRST_RESERVED:
                bad.append(ch)
                if not strict:
                    ids.append(UNK)
            else:
                ids.append(tid)
        i += 1
    while ids and ids[-1] == SPACE:
        ids.pop()
    if unknown and strict:
        parts = [f"<{u.upper()}> (nearest: {', '.join(nearest_commands(u))})"
                 for u in dict.fromkeys(unknown)]
        msg = f"unknown command{'s' if len(parts) > 1 else ''}: {'; '.join(parts)}"
        if bad:
            msg += "; and " + _bad_chars(bad)
        raise VocabError(msg)
    if bad and strict:
        raise VocabError(_bad_chars(bad))
    return ids


def _bad_chars(bad: list[str]) -> str:
    shown = ", ".join(repr(c) for c in dict.fromkeys(bad))
    return f"characters outside the Artoo vocabulary: {shown}"


def decode(ids: Iterable[int]) -> str:
    """Token ids back to text; blank/pad/sos/eos are skipped."""
    return "".join(TOKENS[i] for i in ids if 0 <= i < VOCAB_SIZE and i not in (BLANK, PAD, SOS, EOS))


def is_command(tid: int) -> bool:
    return tid >= FIRST_COMMAND


def ctc_greedy(best_path: Sequence[int]) -> list[int]:
    """Collapse a CTC best path: merge repeats, then drop blanks (vectorised)."""
    a = np.asarray(best_path, dtype=np.int64).ravel()
    if a.size == 0:
        return []
    keep = np.concatenate(([True], a[1:] != a[:-1])) & (a != BLANK)
    return a[keep].tolist()


def tokens_txt() -> str:
    """sherpa-onnx style tokens.txt: `<token> <id>` per line (space shown as <space>)."""
    return "".join(f"{'<space>' if t == ' ' else t} {i}\n" for i, t in enumerate(TOKENS))
