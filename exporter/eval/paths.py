"""Where the checkout is, and how results name paths inside it."""
from __future__ import annotations

from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


def shown_path(p: object) -> str:
    """A path as the results record it: relative to the repository when inside
    it, so docs/results.* do not depend on where the checkout lives."""
    s = str(p)
    try:
        return str(Path(s).resolve().relative_to(REPO))
    except (ValueError, OSError):
        return s
