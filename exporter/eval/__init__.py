"""artoo-eval: the paper's experiments (Sec. V-VI) for Artoo and its peers.

One module per concern; ``cli`` is the entry point (``artoo-eval``,
``python -m exporter.eval``) and the only module that imports them all:

* ``registry``   the systems (key -> label, role, count group) and --systems groups
* ``paper``      the paper's own numbers, shown beside ours
* ``conditions`` the channel conditions of each experiment
* ``realdata``   real noise recordings and measured RIRs (evaluation only)
* ``channels``   a condition applied to a waveform or to a TTS mel
* ``adapters``   each system behind one transmit / receive interface
* ``loading``    checkpoints and ONNX bundles -> the adapters a run asks for
* ``messages``   the seeded evaluation messages
* ``plan``       messages per cell and the jobs of a run
* ``runner``     runs the jobs, keeps per-message records, aggregates cells
* ``footprint``  experiment 7: parameters, sizes on disk, latency
* ``table``      one table: rows, the bolding rule, markdown / JSON
* ``tables``     the ordered registry of table builders
* ``report``     results.md
* ``plots``      plots/*.png
* ``paths``      the checkout's root, and paths as the results show them
"""
from __future__ import annotations

import os

# Set before any submodule imports numpy / faster-whisper: Whisper runs from the
# local model folder only, and idle OpenMP threads must not spin on 2 shared cores.
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
