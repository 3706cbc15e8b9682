"""Overlays a person can check at a glance: the detected outline, the markers found and a fitted envelope,
drawn over the frame's image (PNG)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

OUTLINE_BGR = (80, 220, 80)
LEFT_BGR = (60, 60, 255)
RIGHT_BGR = (255, 140, 40)
ENVELOPE_BGR = (0, 215, 255)
_SHIFT = 4  # OpenCV's fixed-point drawing: sub-pixel coordinates in 1/16 px


def _fixed(points: np.ndarray) -> np.ndarray:
    return np.round(np.asarray(points) * (1 << _SHIFT)).astype(np.int32)


def draw_overlay(image: np.ndarray | None, size: tuple[int, int], *, outline: np.ndarray | None = None,
                 edges: np.ndarray | None = None, found: np.ndarray | None = None,
                 envelope: np.ndarray | None = None, caption: str = "") -> np.ndarray:
    """A BGR picture ``(H, W, 3)`` of one frame.

    Args:
        image: the frame's BGR or grey image, or None (a dark canvas of ``size``).
        size: ``(width, height)`` of the camera image.
        outline: ``(K, 2)`` the arm's detected outline (closed loop), green.
        edges, found: ``(M, 2, 2)`` marker edge pixels and ``(M, 2)`` which exist: left red, right blue, numbered.
        envelope: ``(S, 2, 2)`` a fitted shape's left/right silhouette pixels along the arm, yellow.
        caption: one line written at the top left.
    """
    width, height = size
    if image is None:
        canvas = np.full((height, width, 3), 30, np.uint8)
    else:
        canvas = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR) if image.ndim == 2 else image.copy()
    if outline is not None and len(outline):
        cv2.polylines(canvas, [_fixed(outline)], True, OUTLINE_BGR, 1, cv2.LINE_AA, _SHIFT)
    if envelope is not None:
        for side in range(2):
            line = envelope[:, side]
            line = line[np.all(np.isfinite(line), axis=1)]
            if len(line) > 1:
                cv2.polylines(canvas, [_fixed(line)], False, ENVELOPE_BGR, 1, cv2.LINE_AA, _SHIFT)
    if edges is not None and found is not None:
        for marker in range(edges.shape[0]):
            for side, colour in enumerate((LEFT_BGR, RIGHT_BGR)):
                if found[marker, side]:
                    centre = _fixed(edges[marker, side])
                    cv2.circle(canvas, tuple(centre), 3 << _SHIFT, colour, 1, cv2.LINE_AA, _SHIFT)
            if found[marker].any():
                anchor = edges[marker, int(np.argmax(found[marker]))]
                cv2.putText(canvas, str(marker), (int(anchor[0]) + 6, int(anchor[1]) - 6),
                            cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1, cv2.LINE_AA)
    if caption:
        cv2.putText(canvas, caption, (10, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 1, cv2.LINE_AA)
    return canvas


def write_png(picture: np.ndarray, path: str | Path) -> None:
    """Write a picture as PNG (the folder must exist)."""
    if not cv2.imwrite(str(path), picture):
        raise OSError(f"could not write {path}")
