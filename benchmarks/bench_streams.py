"""Stream benchmark: EM / wrong-valid / duplicates per channel condition, and
false valid messages on real noise alone. See benchmarks/streams.py.

    python benchmarks/bench_streams.py [--n 100] [--seed 0] [--models DIR] [--json out.json]
"""
from __future__ import annotations

import sys
from pathlib import Path

if not __package__:  # run as a script (python benchmarks/x.py)
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.streams import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main())
