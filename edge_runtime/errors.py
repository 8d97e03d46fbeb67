"""The one-line message format every user-facing error uses (CLI usage
errors, audio errors, model errors): any whitespace run, newlines included,
becomes one space, so a message is always one log or terminal line."""
from __future__ import annotations


def one_line(msg: object) -> str:
    return " ".join(str(msg).split())
