"""Artoo edge runtime: numpy + onnxruntime only (never torch).

``Transmitter`` (text -> audio), ``Receiver`` (audio stream -> ``Message``)
are imported lazily, so ``import edge_runtime`` stays cheap.

The exceptions a caller may want to catch, also imported on first use (none
of them imports onnxruntime):

    AudioIOError   an audio file or device problem (edge_runtime.audio_io)
    VocabError     text that cannot be expressed in the vocabulary (a ValueError)
    DeliveryError  a reliable send that no acknowledgement confirmed (edge_runtime.link)
    KeyError_      a key file that cannot be used (edge_runtime.auth; a ValueError)
    ModelError     the models cannot be found, verified or loaded (edge_runtime.manifest; also edge_runtime.inference.ModelError)
"""
from __future__ import annotations

from typing import Any

__all__ = ["Transmitter", "Receiver", "Message",
           "AudioIOError", "VocabError", "DeliveryError", "KeyError_", "ModelError"]

_LAZY = {"Transmitter": "transmitter", "Receiver": "receiver", "Message": "receiver",
         "AudioIOError": "audio_io", "VocabError": "vocab", "DeliveryError": "link",
         "KeyError_": "auth", "ModelError": "manifest"}


def __getattr__(name: str) -> Any:
    mod = _LAZY.get(name)
    if mod is None:
        raise AttributeError(f"module 'edge_runtime' has no attribute {name!r}")
    from importlib import import_module

    value = getattr(import_module(f".{mod}", __name__), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(list(globals()) + __all__)
