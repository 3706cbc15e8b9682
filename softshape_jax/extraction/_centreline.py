"""The centre line of an arm's region: the region's skeleton (scikit-image), its longest path ordered from the base's
end to the tip's, as the centre-line cost fits it and the mask-based seeding triangulates it.

A segmentation network often draws a thin robot (concentric tubes, a catheter) as a band whose width is not the
robot's diameter; its skeleton still lies on the projected backbone. Branches of the skeleton (spurs at a ragged
edge, a distractor touching the arm) are left out by keeping the longest path between two of its end points.
"""

from __future__ import annotations

from typing import NamedTuple

import cv2
import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components, dijkstra
from skimage.morphology import skeletonize

from ._segment import Region

CENTRE_LINE_POINTS = 200
"""Points the ordered centre line is resampled to (evenly along its length)."""
SKELETON_WIDTH_PX = 10.0
"""A band wider than this (pixels, its mean width) is skeletonised at a reduced resolution that leaves it about
this wide: skeletonising costs in proportion to the pixels, and the skeleton of a band this wide is already
within a pixel of its middle."""
BORDER_PX = 2.0
"""A band that reaches within this many pixels of the image's border beyond an end of its centre line is cut by
the border there (that end is not the arm's)."""


class CentreLine(NamedTuple):
    """A region's centre line (numpy).

    Attributes:
        points: ``(K, 2)`` pixels ``(u, v)``, ordered from the end nearer the base's pixel (the first, where no
            base pixel is known: the end nearer the image's border) to the other.
        on_border: ``(2,)`` bool, whether the first and the last point lie on the image's border (the image cuts
            the arm there: that end is not the arm's).
        width_px: the region's mean width in pixels (twice its area over its outline's length).
        end_points: end points of the whole skeleton (2 for a simple band; more where it branches).
    """

    points: np.ndarray
    on_border: np.ndarray
    width_px: float
    end_points: int


def centre_line(region: Region, base_px: np.ndarray | None = None, points: int = CENTRE_LINE_POINTS
                ) -> CentreLine | None:
    """The ordered centre line of ``region`` (see the module docstring), or None where its skeleton has fewer
    than two pixels.

    Args:
        region: the arm's region (:func:`largest_or_nearest_region` of a mask, or of a segmented image).
        base_px: ``(2,)`` where the base projects, or None.
        points: how many points the centre line is resampled to.
    """
    mask = region.mask > 0
    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    perimeter = sum(cv2.arcLength(c, True) for c in contours)
    width = 2.0 * mask.sum() / max(perimeter, 1.0)
    factor = max(1, int(width // SKELETON_WIDTH_PX))
    if factor > 1:  # (padded to whole blocks, so that each reduced pixel is exactly factor x factor pixels)
        rows_pad, cols_pad = -mask.shape[0] % factor, -mask.shape[1] % factor
        blocks = np.pad(mask, ((0, rows_pad), (0, cols_pad)))
        small = blocks.reshape(blocks.shape[0] // factor, factor, -1, factor).mean(axis=(1, 3)) >= 0.5
    else:
        small = mask
    rows, cols = np.nonzero(skeletonize(small))
    if rows.size < 2:
        return None
    # Pixel (row i, column j) of the reduced image covers full-resolution pixels i f .. i f + f - 1: its centre.
    uv = np.stack([cols, rows], axis=1) * factor + (factor - 1) / 2.0 + region.corner
    graph = _pixel_graph(rows, cols)
    ends = np.flatnonzero(np.diff(graph.indptr) == 1)
    _, labels = connected_components(graph, directed=False)
    largest = np.argmax(np.bincount(labels))
    inside = np.flatnonzero(labels == largest)
    first = _farthest(graph, inside[0], inside)
    distance, previous = dijkstra(graph, directed=False, indices=first, return_predecessors=True)
    last = inside[np.argmax(distance[inside])]
    path = [last]
    while path[-1] != first:
        path.append(previous[path[-1]])
    line = _smoothed(uv[np.array(path[::-1])], max(1, int(round(width / (2 * factor)))))
    if len(line) < 2 or np.linalg.norm(line[-1] - line[0]) < 1.0:
        return None
    border = np.array([_cut_by_border(line, region, width), _cut_by_border(line[::-1], region, width)])
    if base_px is not None:
        flip = np.linalg.norm(line[-1] - base_px) < np.linalg.norm(line[0] - base_px)
    else:
        flip = border[1] and not border[0]
    if flip:
        line, border = line[::-1], border[::-1]
    return CentreLine(_resampled(line, points), border, float(width), int(np.sum(labels[ends] == largest)))


def _pixel_graph(rows: np.ndarray, cols: np.ndarray):
    """The skeleton's pixels as a sparse graph (CSR), 8-connected, edges weighted by their length."""
    index = {(r, c): k for k, (r, c) in enumerate(zip(rows.tolist(), cols.tolist(), strict=True))}
    source, target, weight = [], [], []
    for k, (r, c) in enumerate(zip(rows.tolist(), cols.tolist(), strict=True)):
        for dr, dc in ((0, 1), (1, -1), (1, 0), (1, 1)):
            other = index.get((r + dr, c + dc))
            if other is not None:
                source.append(k)
                target.append(other)
                weight.append(np.hypot(dr, dc))
    size = rows.size
    graph = coo_matrix((weight + weight, (source + target, target + source)), shape=(size, size)).tocsr()
    return graph


def _farthest(graph, start: int, inside: np.ndarray) -> int:
    """The node of ``inside`` farthest (along the graph) from ``start``: one end of the longest path."""
    distance = dijkstra(graph, directed=False, indices=start)
    return int(inside[np.argmax(distance[inside])])


def _smoothed(line: np.ndarray, half_window: int) -> np.ndarray:
    """``line (K, 2)`` averaged over up to ``2 half_window + 1`` neighbours (the skeleton's staircase out), the
    window narrowing towards the ends so that they stay where they are."""
    count = len(line)
    index = np.arange(count)
    half = np.minimum(half_window, np.minimum(index, count - 1 - index))
    total = np.concatenate([np.zeros((1, 2)), np.cumsum(line, axis=0)])
    return (total[index + half + 1] - total[index - half]) / (2 * half + 1)[:, None]


def _resampled(line: np.ndarray, count: int) -> np.ndarray:
    """``count`` points evenly along the polyline ``line (K, 2)``."""
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(line, axis=0), axis=1))])
    at = np.linspace(0.0, arc[-1], count)
    return np.stack([np.interp(at, arc, line[:, k]) for k in range(2)], axis=1)


def _cut_by_border(line: np.ndarray, region: Region, width: float) -> bool:
    """Whether the image's border cuts the band at ``line``'s first end: walking on from that end along its
    tangent, the band reaches the border (within ``BORDER_PX``) before it ends (its skeleton stops about half a
    width short of where the border cuts it)."""
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(line, axis=0), axis=1))])
    behind = line[min(np.searchsorted(arc, max(width, 2.0)), len(line) - 1)]
    direction = line[0] - behind
    direction /= max(np.linalg.norm(direction), 1e-12)
    height, image_width = region.shape
    (left, top), (rows, cols) = region.corner, region.mask.shape
    for step in np.arange(0.0, 1.5 * width + 2.0 * BORDER_PX, 0.5):
        u, v = line[0] + step * direction
        if min(u, v, image_width - 1 - u, height - 1 - v) <= BORDER_PX:
            return True
        row, col = int(round(v)) - top, int(round(u)) - left
        if not (0 <= row < rows and 0 <= col < cols) or region.mask[row, col] == 0:
            return False
    return False
