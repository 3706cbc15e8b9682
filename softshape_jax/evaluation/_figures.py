"""Figures as PNG, drawn with OpenCV (no plotting dependency): the seed's Figs. 3, 4 and 5.

- :func:`overlay`: the estimated silhouette edges (green) and the observed edge points (red) over a frame's
  image, the tracker's tip (blue) when known (Fig. 3);
- :func:`shapes_figure`: backbones of several bases for a few frames, seen from the side and from above, with
  the tracker's tip (Fig. 4);
- :func:`error_map`: tracked tip positions over the workspace coloured by E1 and by E2 (Fig. 5).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import jax.numpy as jnp
import numpy as np

from ..model import silhouette

BASIS_COLOURS = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189), (140, 86, 75)]
"""RGB colours, one per basis."""
TRACKER_BGR = (255, 170, 60)
"""The tracker's tip in image overlays: a light blue that reads on a dark background."""


def _bgr(rgb):
    return tuple(int(c) for c in rgb[::-1])


def _write_png(path: Path, image: np.ndarray) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), image):
        raise OSError(f"could not write {path}")
    return path


def overlay(image_path: Path, camera, poses: np.ndarray, radius_mm: float, observed_px: np.ndarray,
            observed: np.ndarray, tracker_tip: np.ndarray | None, out: Path, title: str = "") -> Path:
    """Draw estimated edges (poses ``(S, 4, 4)`` densely along the arm) and observed edges ``(M, 2, 2)``, with a
    legend under ``title``."""
    image = cv2.imread(str(image_path), cv2.IMREAD_COLOR)
    if image is None:
        raise OSError(f"could not read image {image_path}")
    edges = np.asarray(camera.project(silhouette(jnp.asarray(poses), radius_mm)))  # (S, 2, 2)
    for side in range(2):
        cv2.polylines(image, [np.round(edges[:, side]).astype(np.int32)], False, (0, 200, 0), 2, cv2.LINE_AA)
    for point in observed_px[observed]:
        cv2.circle(image, tuple(int(v) for v in np.round(point)), 6, (0, 0, 255), 2, cv2.LINE_AA)
    if tracker_tip is not None and np.all(np.isfinite(tracker_tip)):
        tip = np.asarray(camera.project(jnp.asarray(tracker_tip)))
        cv2.circle(image, tuple(int(v) for v in np.round(tip)), 7, TRACKER_BGR, -1, cv2.LINE_AA)
    legend = [(title, (255, 255, 255))] + [(text, colour) for text, colour in (
        ("estimated edges", (0, 200, 0)), ("observed edges", (0, 0, 255)), ("tracker tip", TRACKER_BGR))]
    for row, (text, colour) in enumerate(legend):
        _text(image, text, (16, 30 + 24 * row), 0.6, colour)
    return _write_png(out, image)


class _Panel:
    """Maps two world coordinates (mm) into a rectangle of a canvas, equal scale on both axes."""

    def __init__(self, points: np.ndarray, origin: tuple[int, int], size: tuple[int, int], margin: int = 40):
        finite = points[np.all(np.isfinite(points), axis=1)]
        self.low, high = finite.min(axis=0), finite.max(axis=0)
        span = np.maximum(high - self.low, 1e-9)
        self.scale = min((size[0] - 2 * margin) / span[0], (size[1] - 2 * margin) / span[1])
        self.origin, self.size, self.margin = np.asarray(origin), size, margin

    def __call__(self, xy: np.ndarray) -> np.ndarray:
        pixel = (xy - self.low) * self.scale
        pixel[..., 1] = self.size[1] - 2 * self.margin - pixel[..., 1]  # world "up" is up on screen
        return np.round(self.origin + self.margin + pixel).astype(np.int32)

    def frame(self, canvas: np.ndarray, title: str, x_label: str, y_label: str) -> None:
        """The panel's box, title, axis names and tick marks with their values (mm) on the bottom and left."""
        x0, y0 = self.origin
        cv2.rectangle(canvas, (int(x0) + 5, int(y0) + 5), (int(x0) + self.size[0] - 5, int(y0) + self.size[1] - 5),
                      (200, 200, 200), 1)
        _text(canvas, title, (int(x0) + 12, int(y0) + 24), 0.6)
        x_name = f"{x_label} (mm)"
        width = cv2.getTextSize(x_name, cv2.FONT_HERSHEY_SIMPLEX, 0.45, 1)[0][0]
        _text(canvas, x_name, (int(x0) + self.size[0] - 14 - width, int(y0) + self.size[1] - 12), 0.45)
        _text(canvas, f"{y_label} (mm)", (int(x0) + 12, int(y0) + 44), 0.45)
        # Light grid lines at round values, labelled along the bottom and the left.
        extent = (np.asarray(self.size) - 2 * self.margin) / self.scale  # world span shown on each axis
        top_left = self(self.low + np.array([0.0, extent[1]]))
        bottom_right = self(self.low + np.array([extent[0], 0.0]))
        for axis in range(2):
            for value in _ticks(self.low[axis], self.low[axis] + extent[axis]):
                world = self.low.copy()
                world[axis] = value
                at = self(world)
                if axis == 0:
                    cv2.line(canvas, (int(at[0]), int(top_left[1])), (int(at[0]), int(bottom_right[1])),
                             (232, 232, 232), 1)
                    _text(canvas, f"{value:g}", (int(at[0]) - 10, int(bottom_right[1]) + 18), 0.4, (90, 90, 90))
                else:
                    cv2.line(canvas, (int(top_left[0]), int(at[1])), (int(bottom_right[0]), int(at[1])),
                             (232, 232, 232), 1)
                    _text(canvas, f"{value:g}", (int(top_left[0]) - 30, int(at[1]) + 4), 0.4, (90, 90, 90))


def _ticks(low: float, high: float, count: int = 5) -> np.ndarray:
    """Round values (1, 2 or 5 times a power of ten apart) inside ``[low, high]``, about ``count`` of them."""
    raw = max((high - low) / count, 1e-12)
    power = 10.0 ** np.floor(np.log10(raw))
    step = power * min((m for m in (1.0, 2.0, 5.0, 10.0) if m * power >= raw), default=10.0)
    return np.arange(np.ceil(low / step), np.floor(high / step) + 1) * step + 0.0  # + 0.0: no "-0" label


def _text(canvas, text, at, scale=0.5, colour=(0, 0, 0)):
    cv2.putText(canvas, text, at, cv2.FONT_HERSHEY_SIMPLEX, scale, colour, 1, cv2.LINE_AA)


def shapes_figure(backbones: dict[str, np.ndarray], tracker_tips: np.ndarray, out: Path,
                  size: tuple[int, int] = (1200, 600)) -> Path:
    """Backbones ``{basis: (K, S, 3)}`` of ``K`` frames, in the camera frame, from the side (z, -y) and from
    above (z, x); tracker tips ``(K, 3)`` as black crosses."""
    canvas = np.full((size[1], size[0], 3), 255, np.uint8)
    everything = np.concatenate([b.reshape(-1, 3) for b in backbones.values()] + [tracker_tips])
    views = [("side view", (2, 1), -1.0, "z", "-y"), ("top view", (2, 0), 1.0, "z", "x")]
    for k, (title, axes, sign, x_label, y_label) in enumerate(views):
        def pick(p, axes=axes, sign=sign):
            return np.stack([p[..., axes[0]], sign * p[..., axes[1]]], axis=-1)

        panel = _Panel(pick(everything), (k * size[0] // 2, 0), (size[0] // 2, size[1]))
        panel.frame(canvas, title, x_label, y_label)
        for colour, (name, curves) in zip(BASIS_COLOURS, backbones.items(), strict=False):
            for curve in curves:
                if np.all(np.isfinite(curve)):
                    cv2.polylines(canvas, [panel(pick(curve))], False, _bgr(colour), 2, cv2.LINE_AA)
            if k == 0:
                row = 70 + 22 * list(backbones).index(name)
                cv2.line(canvas, (20, row - 5), (50, row - 5), _bgr(colour), 3)
                _text(canvas, name, (58, row))
        for tip in panel(pick(tracker_tips)):
            cv2.drawMarker(canvas, tuple(int(v) for v in tip), (0, 0, 0), cv2.MARKER_CROSS, 14, 2)
    row = 70 + 22 * len(backbones)
    cv2.drawMarker(canvas, (35, row - 5), (0, 0, 0), cv2.MARKER_CROSS, 14, 2)
    _text(canvas, f"tracker tip ({len(tracker_tips)} frames)", (58, row))
    return _write_png(out, canvas)


def error_map(positions: np.ndarray, e1: np.ndarray, e2: np.ndarray, title: str, out: Path,
              size: tuple[int, int] = (1200, 560)) -> Path:
    """Tip positions ``(F, 3)`` projected on their two principal directions, coloured by E1 (left) and E2."""
    finite = np.all(np.isfinite(positions), axis=1)
    centred = positions - positions[finite].mean(axis=0)
    _, _, axes = np.linalg.svd(centred[finite], full_matrices=False)
    plane = centred @ axes[:2].T
    canvas = np.full((size[1], size[0], 3), 255, np.uint8)
    _text(canvas, title, (20, 24), 0.65)
    for k, (values, label) in enumerate(((e1, "E1 tip position error (mm)"), (e2, "E2 tip direction error (deg)"))):
        panel = _Panel(plane, (k * size[0] // 2, 30), (size[0] // 2, size[1] - 90))
        panel.frame(canvas, label, "principal axis 1", "principal axis 2")
        ok = finite & np.isfinite(values)
        top = float(np.max(values[ok])) if ok.any() else 1.0
        levels = np.clip(np.nan_to_num(values) / max(top, 1e-9) * 255, 0, 255).astype(np.uint8)
        colours = cv2.applyColorMap(levels.reshape(-1, 1), cv2.COLORMAP_VIRIDIS).reshape(-1, 3)
        for point, colour, good in zip(panel(plane), colours, ok, strict=True):
            if good:
                cv2.circle(canvas, tuple(int(v) for v in point), 9, tuple(int(c) for c in colour), -1, cv2.LINE_AA)
                cv2.circle(canvas, tuple(int(v) for v in point), 9, (60, 60, 60), 1, cv2.LINE_AA)
        # Colour bar with its range.
        bar = cv2.applyColorMap(np.linspace(0, 255, 200).astype(np.uint8).reshape(1, -1), cv2.COLORMAP_VIRIDIS)
        x0 = k * size[0] // 2 + 60
        canvas[size[1] - 45:size[1] - 30, x0:x0 + 200] = np.repeat(bar, 15, axis=0)
        for value in _ticks(0.0, top, 4):
            at = x0 + int(round(200 * value / max(top, 1e-9)))
            cv2.line(canvas, (at, size[1] - 30), (at, size[1] - 26), (60, 60, 60), 1)
            _text(canvas, f"{value:g}", (at - 8, size[1] - 12), 0.4)
        _text(canvas, f"max {top:.1f}", (x0 + 208, size[1] - 33), 0.45)
    return _write_png(out, canvas)
