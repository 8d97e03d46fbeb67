"""Artoo edge runtime: numpy + onnxruntime only (never torch).

``Transmitter`` (text -> audio), ``Receiver`` (audio stream -> ``Message``)
are imported lazily, so ``import edge_runtime`` stays cheap.
"""
from __future__ import annotations

from typing import Any

__all__ = ["Transmitter", "Receiver", "Message"]

_LAZY = {"Transmitter": "transmitter", "Receiver": "receiver", "Message": "receiver"}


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
