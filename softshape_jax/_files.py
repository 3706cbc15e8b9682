"""Files written whole or not at all: a temporary file beside the target, renamed over it at the end (any stage
may use these; they import no stage)."""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path


def written_atomically(path: str | os.PathLike, write) -> Path:
    """``write(stream)`` (a text stream) into ``path`` via a temporary file and a rename: never a half-written
    file, whatever interrupts it. Returns ``path`` as a ``Path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    handle, temporary = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(handle, "w", newline="") as stream:
            write(stream)
        os.chmod(temporary, 0o644)  # mkstemp's 0600 would hide the file from other users
        os.replace(temporary, path)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise
    return path


def write_json_atomically(document: dict, path: str | os.PathLike, *, indent: int | None = 1) -> Path:
    """Write ``document`` as JSON to ``path`` via a temporary file and a rename: never a half-written file."""
    return written_atomically(path, lambda stream: json.dump(document, stream, indent=indent))
