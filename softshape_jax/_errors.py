"""One exception type for every refusal of bad user input.

A refusal names *where* the problem is (file, frame id, key) and *what* is wrong, in one line, so the CLI can
print it and exit non-zero without a traceback. Files are named by absolute paths (:func:`absolute_path`), so the
line still points at the file when read from a log or another folder.
"""

from __future__ import annotations

import os


def absolute_path(path: str | os.PathLike) -> str:
    """``path`` as an absolute, normalised path (symbolic links kept: the user's name for the file)."""
    return os.path.abspath(os.fspath(path))


class InputError(ValueError):
    """Malformed user input: a dataset, a camera file, a basis file or a command-line value.

    ``str(error)`` is the whole message, e.g.
    ``/data/rig/dataset.json: frame 'b03_t07': key 'left_px[2]': expected [u, v] or null, got [1.0]``.
    """

    def __init__(self, message: str, *, file: str | os.PathLike | None = None, frame: str | None = None,
                 key: str | None = None):
        file = None if file is None else absolute_path(file)
        self.file, self.frame, self.key, self.reason = file, frame, key, message
        parts = []
        if file is not None:
            parts.append(file)
        if frame is not None:
            parts.append(f"frame {frame!r}")
        if key is not None:
            parts.append(f"key {key!r}")
        parts.append(message)
        super().__init__(": ".join(parts))


def check_fields(settings, checks) -> None:
    """Refuse the first failed check of a settings object: ``checks`` are ``(field name, passed, expected)``."""
    for name, passed, expected in checks:
        if not passed:
            raise InputError(f"{name} must be {expected}, got {getattr(settings, name)!r}", key=name)
