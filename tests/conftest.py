"""Make the checkout importable as a whole (benchmarks/ is not an installed
package), and keep every test's sequence-number state out of $HOME."""
import os
import sys
import tempfile
from pathlib import Path

_REPO = str(Path(__file__).resolve().parents[1])
if _REPO not in sys.path:
    sys.path.insert(0, _REPO)

# Set before any test (and any subprocess it starts) creates a Transmitter.
os.environ.setdefault("ARTOO_STATE_DIR", tempfile.mkdtemp(prefix="artoo-test-state-"))
