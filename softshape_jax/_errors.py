"""One exception type for every refusal of bad user input.

A refusal names *where* the problem is (file, frame id, key) and *what* is wrong, in one line, so the CLI can
print it and exit non-zero without a traceback.
"""

from __future__ import annotations


class InputError(ValueError):
    """Malformed user input: a dataset, a camera file, a basis file or a command-line value.

    ``str(error)`` is the whole message, e.g.
    ``dataset.json: frame 'b03_t07': key 'left_px[2]': expected [u, v] or null, got [1.0]``.
    """

    def __init__(self, message: str, *, file: str | None = None, frame: str | None = None,
                 key: str | None = None):
        self.file, self.frame, self.key, self.reason = file, frame, key, message
        parts = []
        if file is not None:
            parts.append(str(file))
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
