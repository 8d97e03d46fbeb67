"""Shared plumbing of artoo-tx and artoo-rx: argument parsing that fails with
one line, logging, model loading with user-facing errors, the error wrapper."""
from __future__ import annotations

import argparse
import logging
import sys
from typing import Any, Callable, Sequence

from .errors import one_line
from .audio_io import AudioIOError
from .vocab import VocabError

__all__ = ["CliError", "ArgumentParser", "setup_logging", "load_bundle", "run_main", "one_line",
           "add_common_args", "robot_id", "load_key"]

EXIT_USAGE = 2


class CliError(Exception):
    """Bad usage or bad input: printed as one line, exit status 2."""


class ArgumentParser(argparse.ArgumentParser):
    """argparse, but a usage error is one line (`prog: error: ...`) and exit 2."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(EXIT_USAGE, f"{self.prog}: error: {one_line(message)} (see --help)\n")


def add_common_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--models", metavar="DIR", default=None,
                   help="model directory (tts.int8.onnx, asr.int8.onnx, artoo.json); "
                        "default: $ARTOO_MODELS, else the installed models/")
    p.add_argument("--threads", type=int, default=1, metavar="N",
                   help="onnxruntime threads (default 1)")
    p.add_argument("--list-devices", action="store_true", help="list audio devices and exit")
    p.add_argument("-v", "--verbose", action="count", default=0,
                   help="log diagnostics to stderr (-vv: debug)")


def setup_logging(prog: str, verbosity: int) -> None:
    level = logging.WARNING if verbosity <= 0 else logging.INFO if verbosity == 1 else logging.DEBUG
    root = logging.getLogger()
    for h in list(root.handlers):
        if getattr(h, "_artoo", False):
            root.removeHandler(h)
    h = logging.StreamHandler(sys.stderr)
    h.setFormatter(logging.Formatter(f"{prog}: %(levelname)s: %(message)s"))
    h._artoo = True  # type: ignore[attr-defined]
    root.addHandler(h)
    root.setLevel(level)


def load_bundle(models_dir: str | None, threads: int = 1,
                roles: Sequence[str] = ("tts", "asr")) -> Any:
    """ModelBundle.load (only the graphs in ``roles``) with every failure
    turned into a one-line CliError."""
    try:
        from . import inference
    except ImportError as e:
        raise CliError(f"the model runtime is not available ({one_line(e)})") from e
    model_error = getattr(inference, "ModelError", RuntimeError)
    try:
        return inference.ModelBundle.load(models_dir, threads=threads, roles=roles)
    except model_error as e:
        raise CliError(one_line(e)) from e
    except (OSError, ValueError) as e:
        raise CliError(f"cannot load the models: {one_line(e)}") from e


def run_main(prog: str, fn: Callable[[list[str] | None], int],
             argv: Sequence[str] | None) -> int:
    """Run a CLI body; user-facing errors become `prog: error: ...` and exit 2,
    Ctrl-C exits 130, anything else is an internal error (exit 1; the
    traceback only with -v)."""
    try:
        return int(fn(None if argv is None else list(argv)) or 0)
    except (CliError, VocabError, AudioIOError) as e:
        print(f"{prog}: error: {one_line(e)}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:
        return 0
    except SystemExit:
        raise
    except Exception as e:  # a bug: say so in one line
        logging.getLogger(prog).debug("internal error", exc_info=True)
        print(f"{prog}: error: internal error: {type(e).__name__}: {one_line(e)}", file=sys.stderr)
        return 1


def positive_float(name: str, lo: float | None = None, hi: float | None = None) -> Callable[[str], float]:
    def conv(s: str) -> float:
        try:
            v = float(s)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be a number, got {s!r}") from None
        if v != v or (lo is not None and v < lo) or (hi is not None and v > hi):
            rng = f"{lo if lo is not None else '-inf'}..{hi if hi is not None else 'inf'}"
            raise argparse.ArgumentTypeError(f"{name} must be in {rng}, got {s!r}")
        return v
    return conv


def robot_id(name: str, hi: int = 62) -> Callable[[str], int]:
    """argparse type for a robot id 0..hi (63 is broadcast on the air)."""
    def conv(s: str) -> int:
        try:
            v = int(s)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be a robot id 0..{hi}, got {s!r}") from None
        if not 0 <= v <= hi:
            raise argparse.ArgumentTypeError(f"{name} must be a robot id 0..{hi}, got {s!r}")
        return v
    return conv


def id_list(name: str) -> Callable[[str], frozenset[int]]:
    """argparse type: comma-separated robot ids (``--accept-from 1,2,5``)."""
    one = robot_id(name, 63)

    def conv(s: str) -> frozenset[int]:
        parts = [x for x in str(s).replace(" ", "").split(",") if x]
        if not parts:
            raise argparse.ArgumentTypeError(f"{name} needs at least one robot id")
        return frozenset(one(x) for x in parts)
    return conv


def load_key(path: str | None) -> Any:
    """--key FILE -> edge_runtime.auth.Key (None without --key); one-line errors."""
    if path is None:
        return None
    from .auth import Key, KeyError_

    try:
        return Key.from_file(path)
    except KeyError_ as e:
        raise CliError(str(e)) from e


def add_link_args(p: argparse.ArgumentParser) -> None:
    """The link-layer options artoo-tx and artoo-rx share."""
    p.add_argument("--id", type=robot_id("--id", 63), default=None, metavar="N",
                   help="this robot's id, 0..63 (artoo-tx: the sender id, default 0; "
                        "artoo-rx: ignore messages addressed to other robots)")
    p.add_argument("--key", metavar="FILE", default=None,
                   help="pre-shared key file (>= 16 bytes): artoo-tx signs every message, "
                        "artoo-rx refuses unsigned, forged and replayed ones")
