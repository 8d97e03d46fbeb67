"""Artoo exporter: training, ONNX export and evaluation (torch)."""
