"""The package's public names: the exceptions a caller catches are exported
from ``edge_runtime`` itself, lazily, so ``import edge_runtime`` (and any of
them) still costs no onnxruntime import."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
EXCEPTIONS = {"AudioIOError": "audio_io", "VocabError": "vocab", "DeliveryError": "link",
              "KeyError_": "auth", "ModelError": "manifest"}


@pytest.mark.parametrize("name, module", sorted(EXCEPTIONS.items()))
def test_exceptions_are_exported(name, module):
    import importlib

    import edge_runtime

    cls = getattr(edge_runtime, name)
    assert cls is getattr(importlib.import_module(f"edge_runtime.{module}"), name)
    assert issubclass(cls, Exception)
    assert name in edge_runtime.__all__ and name in dir(edge_runtime)


def test_import_and_the_light_exceptions_do_not_load_onnxruntime():
    code = ("import sys, edge_runtime\n"
            "assert 'onnxruntime' not in sys.modules, 'import edge_runtime'\n"
            "from edge_runtime import AudioIOError, VocabError, DeliveryError, KeyError_\n"
            "assert 'onnxruntime' not in sys.modules, 'the exceptions'\n"
            "from edge_runtime import ModelError\n"
            "assert 'onnxruntime' not in sys.modules, 'ModelError'\n"
            "import edge_runtime.inference as inf\n"
            "assert inf.ModelError is ModelError\n"
            "print(ModelError.__module__)\n")
    r = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True,
                       env={**os.environ, "PYTHONPATH": str(REPO)}, timeout=60)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "edge_runtime.manifest"
