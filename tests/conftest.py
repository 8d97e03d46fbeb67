"""Fixtures shared by the tests (the plain helpers behind them live in
tests/helpers.py), and every test's sequence-number state kept out of $HOME.

The checkout root and tests/ are on the test path through pyproject.toml
([tool.pytest.ini_options] pythonpath), so ``benchmarks`` and ``helpers``
import without sys.path edits."""
import atexit
import os
import shutil
import tempfile

import pytest

# Set before any test (and any subprocess it starts) creates a Transmitter,
# and before anything imports edge_runtime.
# A directory this session made is removed when it ends (every test run left one in /tmp).
if "ARTOO_STATE_DIR" not in os.environ:
    os.environ["ARTOO_STATE_DIR"] = tempfile.mkdtemp(prefix="artoo-test-state-")
    atexit.register(shutil.rmtree, os.environ["ARTOO_STATE_DIR"], True)

from helpers import PSBundle, air_lock, loopback_status  # noqa: E402


@pytest.fixture(scope="module")
def ps_bundle() -> PSBundle:
    """The PS stand-in ModelBundle (helpers.PSBundle), one per test module."""
    return PSBundle()


# ---------------------------------------------------------------------------- live audio
@pytest.fixture(autouse=True)
def _alone_on_the_air(request):
    """A live test has the loopback's air to itself (helpers.air_lock)."""
    if request.node.get_closest_marker("live") is None:
        yield
        return
    with air_lock():
        yield


@pytest.fixture
def loopback():
    """Call it to skip the test unless the headless PulseAudio loopback
    (tests/audio_loopback/setup.sh) is up."""
    def check() -> None:
        reason = loopback_status()
        if reason:
            pytest.skip(reason)
    return check
