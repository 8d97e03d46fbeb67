"""Artoo exporter: training, ONNX export and evaluation (torch)."""
import os

# Passive OpenMP waits: on a shared 2-core machine spinning torch threads
# thrash (measured here: 5-10x slower steps under load). Must be set before
# torch is first imported, which every exporter module does after this.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
