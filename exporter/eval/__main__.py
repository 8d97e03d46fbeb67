"""``python -m exporter.eval``: the same as ``artoo-eval``."""
import sys

from .cli import main

sys.exit(main())
