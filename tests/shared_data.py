"""Where the project's shared data lies (the spec's conformance example, the real-data samples): the folder
``shared`` beside the checkout, or ``$SOFTSHAPE_SHARED``. Tests that need it are skipped, saying why, without it."""

from __future__ import annotations

import os
from pathlib import Path

SHARED = Path(os.environ.get("SOFTSHAPE_SHARED") or Path(__file__).resolve().parents[2] / "shared")


def absent(path: Path) -> str:
    """The reason a test needing ``path`` (under :data:`SHARED`) is skipped."""
    return f"{path} is absent (set SOFTSHAPE_SHARED to the project's shared data folder)"
