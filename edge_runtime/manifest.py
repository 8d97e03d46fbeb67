"""models/artoo.json: the format, the graphs' I/O contract, and the settings
a graph is tied to. Torch-free: the exporter writes with these definitions
and the runtime reads with them (piper's voice.onnx.json, in spirit).

A graph depends on some settings and not on others. The TTS graph emits mels
of one front end, with durations of one chip length (``chip_samples``), for
at most ``max_tts_frames`` frames and ``max_segment_tokens`` tokens; the ASR
graph was trained on that front end, at one input level (``target_rms``) and
on windows cut after one preamble and guard. Those keys must agree with the
runtime (:data:`GRAPH_KEYS`). The others (Griffin-Lim iterations and
momentum, lead and tail silence, the detector's drift search) are the
export's to choose: ``ModelBundle.audio`` / ``.frame`` carry them, and the
Transmitter and Receiver run on them.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from .config import AUDIO, FRAME
from .errors import one_line
from .profiles import PROFILES
from .vocab import TOKENS, VOCAB_SIZE

MANIFEST = "artoo.json"
FORMAT = "artoo-models"
# 2: the TTS graph takes the speaking-rate profile's length_scale
# (edge_runtime.profiles) and the ASR's time stride is the checkpoint's.
SUPPORTED_FORMAT_VERSION = 2
MIN_FORMAT_VERSION = 2

# (dtype, shape) of every graph input and output; symbolic dims are strings.
GRAPH_IO: dict[str, dict[str, Any]] = {
    "tts": {"inputs": {"tokens": ["int64", [1, "L"]], "length_scale": ["float32", [1]]},
            "outputs": {"mel": ["float32", [1, "T", AUDIO.n_mels]],
                        "durations": ["int64", [1, "L"]]}},
    "asr": {"inputs": {"mel": ["float32", [1, "T", AUDIO.n_mels]]},
            "outputs": {"logits": ["float32", [1, "T_out", VOCAB_SIZE]]}},
}


def asr_stretch(manifest: dict[str, Any], where: object = MANIFEST) -> int:
    """``asr_stretch`` of artoo.json: the receiver may also read a window from
    its log-mel with every frame repeated this many times, which makes a chip
    that many times shorter than a trained one look trained (the default
    stride-4 receiver reads 30 ms chips so: docs/profiles.md). 1 (or absent):
    plain reads only. Raises ModelError for a value that is not 1..4."""
    got = manifest.get("asr_stretch", 1)
    if isinstance(got, bool) or not isinstance(got, int) or not 1 <= got <= 4:
        raise ModelError(f"{where}: asr_stretch must be an integer 1..4, not {got!r}")
    return got


def decodable_profiles(manifest: dict[str, Any]) -> tuple[str, ...]:
    """The speaking-rate profiles (edge_runtime.profiles) the manifest's
    receiver reads: those it lists, any profile at the chip of one it lists
    (an ASR reads chips, not names: robust's copies are normal chips), and
    with ``asr_stretch`` k any profile whose chip is 1/k of a listed one's.
    A manifest without the key predates the profiles: normal only."""
    got = manifest.get("profiles")
    names = set(got) if isinstance(got, list) and got else {"normal"}
    chips = {p.frames_per_token for n, p in PROFILES.items() if n in names}
    k = asr_stretch(manifest)
    return tuple(n for n, p in PROFILES.items()
                 if n in names or p.frames_per_token in chips or p.frames_per_token * k in chips)


def asr_out_frames(time_stride: int, ctc_upsample: int = 1) -> str:
    """T_out of the ASR graph as a formula of its input frames T."""
    frames = f"(T - 1) // {int(time_stride)} + 1"
    return frames if int(ctc_upsample) == 1 else f"{int(ctc_upsample)} * ({frames})"

GRAPH_KEYS: dict[str, tuple[str, ...]] = {
    "audio": ("sample_rate", "n_fft", "hop", "n_mels", "f_min", "f_max", "target_rms", "chip_samples"),
    "frame": ("preamble_s", "preamble_f0", "preamble_f1", "guard_s", "max_tts_frames",
              "max_segment_tokens"),
}
_RUNTIME = {"audio": AUDIO.to_dict(), "frame": FRAME.to_dict()}


class ModelError(Exception):
    """The models cannot be found, verified or loaded (artoo.json missing,
    unreadable, or disagreeing with this runtime). The message is one line."""

    def __init__(self, message: object):
        super().__init__(one_line(message))


def io_names(role: str) -> tuple[list[str], list[str]]:
    """(input names, output names) of a graph, in order."""
    io = GRAPH_IO[role]
    return list(io["inputs"]), list(io["outputs"])


def read(path: str | Path) -> dict[str, Any]:
    """Load and check artoo.json (format, version, vocabulary, the settings
    the graphs depend on). Raises ModelError."""
    path = Path(path)
    if not path.is_file():
        raise ModelError(f"manifest not found: {path} (run artoo-export)")
    try:
        manifest = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError) as e:
        first = (str(e).strip().splitlines() or [type(e).__name__])[0]
        raise ModelError(f"{path}: unreadable manifest: {first}") from e
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        raise ModelError(f"{path}: not an Artoo model manifest (format {FORMAT!r} expected)")
    version = manifest.get("format_version")
    if not isinstance(version, int) or not MIN_FORMAT_VERSION <= version <= SUPPORTED_FORMAT_VERSION:
        raise ModelError(f"{path}: manifest format_version {version!r}; this runtime reads "
                            f"{MIN_FORMAT_VERSION}..{SUPPORTED_FORMAT_VERSION} (re-export with artoo-export)")
    if manifest.get("vocabulary") != TOKENS:
        raise ModelError(f"{path}: the manifest's vocabulary differs from edge_runtime.vocab "
                            f"({VOCAB_SIZE} tokens)")
    check_settings(manifest, path)
    asr_stretch(manifest, path)
    return manifest


def check_settings(manifest: dict[str, Any], where: object = MANIFEST) -> None:
    """Refuse a manifest whose graph-bound settings differ from the runtime's."""
    for section, keys in GRAPH_KEYS.items():
        got = manifest.get(section)
        if not isinstance(got, dict):
            raise ModelError(f"{where}: manifest has no {section} settings")
        ours = _RUNTIME[section]
        diff = [k for k in keys if got.get(k) != ours[k]]
        if diff:
            shown = ", ".join(f"{section}.{k} {got.get(k)!r} != {ours[k]!r}" for k in diff)
            raise ModelError(f"{where}: the graphs were exported for other settings than "
                                f"this runtime's ({shown}); re-export, or use the matching runtime")
