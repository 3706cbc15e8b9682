"""Marker bands in an image of the arm: found, ordered from base to tip, and measured where their centre lines
cross the arm's outline (the contract's left/right edge points).

A marker is a bright band around the arm centred on its arc length ``s_m``, ``band_mm`` wide (clipped to the arm
at its ends). Within the arm's region the bands are the pixels brighter than the tube by a share of the bands'
contrast (Otsu's split of the arm's pixels gives the two levels); the bands and the tube segments between them
form a chain, walked from the end nearest the base. Along the (sub-pixel) outline, each band touches each side of
the arm in one run whose ends are the band's boundaries ``s_m -+ band_mm / 2``, and the edge point at ``s_m`` is
interpolated between them. A band cut by an end of the arm has one boundary on each side: its edge points are the
end's corners (see :func:`_end_corners`). A band that is not found, a side whose run is missing, goes round an
occluder or touches the border of the image, or a chain that branches (the arm crossing itself) gives ``null``:
nothing is guessed.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import cv2
import numpy as np

from ._segment import Region, on_border

_ZONE = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (3, 3))
_RUN_GAP = 3  # outline pixels a run may skip (a speckle on the edge) and stay one run
_BAND_LEVEL = 0.3  # where between the tube's and the bands' levels a pixel counts as a band
_MIN_CONTRAST = 40.0  # grey levels between bands and tube for bands to exist at all
_CORNER_SLACK = 2.0  # pixels an end corner may lie beyond the band's reach (blur, the rim's fit)
_EDGE_ON = 0.3  # a rim ellipse thinner than this (minor / major axis) is a face seen edge-on: a line


class Markers(NamedTuple):
    """Marker edges found in one image.

    Attributes:
        edges: ``(M, 2, 2)`` edge pixels ``[marker, side, (u, v)]``, side 0 left and 1 right; 0 where not found.
        found: ``(M, 2)`` bool.
        bands: the number of bands seen in the image (found markers or not).
        note: why markers are missing where the image explains it (empty when none is).
    """

    edges: np.ndarray
    found: np.ndarray
    bands: int
    note: str


def no_markers(num: int) -> tuple[np.ndarray, np.ndarray]:
    """All-null edges ``(M, 2, 2)`` and their ``(M, 2)`` found flags for ``num`` markers."""
    return np.zeros((num, 2, 2)), np.zeros((num, 2), dtype=bool)


def find_markers(grey: np.ndarray, region: Region, pixels: np.ndarray, loop: np.ndarray,
                 markers_s_mm: np.ndarray, length_mm: float, radius_at: Callable[[float], float], band_mm: float,
                 base_px: np.ndarray | None, min_band_px: int) -> Markers:
    """The left/right edge points of the markers in ``grey`` ``(H, W)`` within the arm's :class:`Region`, whose outline
    is ``pixels`` ``(K, 2)`` (its boundary pixels, in order) and ``loop`` (the same, sub-pixel); ``radius_at`` gives
    the arm's radius at an arc length (``Arm.radius_at``: a profile's varies along the arm)."""
    num = len(markers_s_mm)
    nothing = no_markers(num)
    # Everything below works within the arm's bounding box; ``corner`` is its top-left pixel.
    height, width = region.mask.shape
    corner = region.corner.astype(np.float64)
    crop = region.window
    arm = region.mask > 0
    inside = grey[crop][arm]
    level, _ = cv2.threshold(inside.reshape(-1, 1), 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
    counts = np.bincount(inside, minlength=256)
    dark, bright = _median(counts[: int(level) + 1]), _median(counts[int(level) + 1:])
    if dark is None or bright is None or bright + int(level) + 1 - dark < _MIN_CONTRAST:
        return Markers(*nothing, 0, "no marker bands in the image")
    # Below Otsu's split, so that bands thinner than the blur (far from the camera) still pass.
    bright += int(level) + 1
    level = dark + _BAND_LEVEL * (bright - dark)
    band_binary = _without_specks(((grey[crop] > level) & arm).astype(np.uint8), min_band_px, connectivity=8)
    # A band's zone (the band grown by one pixel) joins the pieces a thin far band breaks into; grown further, it
    # would swallow the short tube segment between a far band and the tip's face and merge the two.
    zone_binary = cv2.dilate(band_binary, _ZONE) & arm
    count, zone, zone_stats, zone_centres = cv2.connectedComponentsWithStats(zone_binary, connectivity=8)
    tube_labels, tube_stats, tube_centres = _pieces((arm & (zone == 0)).astype(np.uint8), 4 * min_band_px,
                                                    connectivity=4)
    nodes = np.where(tube_labels > 0, tube_labels + count, zone)  # (the zones and the tube are apart)
    chain = _walk(nodes, count, np.concatenate([zone_stats, tube_stats]),
                  None if base_px is None else base_px - corner)
    if not chain:
        return Markers(*nothing, count - 1, "the arm's bands do not form a chain")
    bands = [(k, node) for k, node in enumerate(chain) if node < count]
    first = 0 if chain[0] < count else int(np.sum(markers_s_mm - band_mm / 2 <= 0))
    if first + len(bands) > num:
        return Markers(*nothing, len(bands), f"{len(bands)} bands for {num} markers")
    # Along the outline, each band also takes in the partly covered pixels at its rim (the outline's pixels next
    # to it, the zone grown by ``_ZONE``), so that its runs do not stop short of where its edge blurs into the
    # tube's (the larger label wins where two bands' rims meet).
    cols, rows = (pixels - corner).astype(int).T
    rim = np.max([zone[np.clip(rows + dr, 0, height - 1), np.clip(cols + dc, 0, width - 1)]
                  for dr, dc in np.argwhere(_ZONE) - 1], axis=0)
    own = zone[rows, cols]
    loop_zone = np.where(on_border(pixels, grey.shape), -1, np.where(own > 0, own, rim))
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(loop, axis=0, append=loop[:1]), axis=1))])
    centres = np.concatenate([zone_centres, tube_centres]) + corner
    centroid = {node: centres[node] for node in chain}
    edges, found = nothing
    closed = np.vstack([loop, loop[:1]])
    for marker, (k, node) in enumerate(bands, start=first):
        before = centroid[chain[k - 1]] if k > 0 else centroid[node]
        after = centroid[chain[k + 1]] if k + 1 < len(chain) else centroid[node]
        s_m = markers_s_mm[marker]
        at_base, at_tip = s_m - band_mm / 2 < 0, s_m + band_mm / 2 > length_mm
        ends = _band_knots(loop, loop_zone, arc, node, centroid[node], after - before, max(s_m - band_mm / 2, 0.0),
                           min(s_m + band_mm / 2, length_mm), at_base=at_base, at_tip=at_tip)
        if at_base or at_tip:
            beyond = (length_mm - s_m if at_tip else s_m) + band_mm / 2  # mm of band beyond its inner boundary
            inner = max(s_m - band_mm / 2, 0.0) if at_tip else min(s_m + band_mm / 2, length_mm)
            radius = float(radius_at(inner))  # where the side lines' width is measured
            sides = _end_corners(closed, arc, ends, face=at_tip, reach=beyond / (2 * radius))
        else:
            sides = [_on_outline(closed, arc, _between(s_m, ends[side], arc[-1])) for side in range(2)]
        for side, located in enumerate(sides):
            if located is not None and not on_border(located[0][None], grey.shape)[0]:
                edges[marker, side], found[marker, side] = located[0], True
    note = "" if found.all() else _missing_note(chain, nodes, region.shape, corner, first, len(bands), num)
    return Markers(edges, found, len(bands), note)


def _without_specks(binary: np.ndarray, min_area: int, connectivity: int) -> np.ndarray:
    """``binary`` without its connected pieces of fewer than ``min_area`` pixels."""
    labels, keep, _, _ = _large_pieces(binary, min_area, connectivity)
    return binary if keep[1:].all() else keep.astype(np.uint8)[labels]


def _pieces(binary: np.ndarray, min_area: int, connectivity: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The connected pieces of ``binary`` of at least ``min_area`` pixels: labels ``(H, W)`` (1, 2, ...; 0
    elsewhere), their OpenCV stats ``(1 + pieces, 5)`` and centroids ``(1 + pieces, 2)`` (row 0 unused)."""
    labels, keep, stats, centres = _large_pieces(binary, min_area, connectivity)
    if not keep[1:].all():  # (relabelling is the costliest step here; most images need none)
        labels = np.where(keep, np.cumsum(keep), 0).astype(np.int32)[labels]
    return labels, np.concatenate([stats[:1], stats[keep]]), np.concatenate([centres[:1], centres[keep]])


def _large_pieces(binary: np.ndarray, min_area: int, connectivity: int):
    """OpenCV's labels of ``binary``, which of them have ``min_area`` pixels or more (the background never), and
    their stats and centroids."""
    _, labels, stats, centres = cv2.connectedComponentsWithStats(binary, connectivity=connectivity)
    keep = stats[:, cv2.CC_STAT_AREA] >= min_area
    keep[0] = False
    return labels, keep, stats, centres


def _median(counts: np.ndarray) -> float | None:
    """The median of the values ``0 .. len(counts) - 1`` counted ``counts`` times; None where there are none."""
    total = counts.sum()
    return None if total == 0 else float(np.searchsorted(np.cumsum(counts), total / 2))


def _walk(nodes: np.ndarray, count: int, stats: np.ndarray, base_px: np.ndarray | None) -> list[int]:
    """The chain of bands and tube segments from the end nearest the base; empty if it branches.

    ``nodes`` labels the bands ``1 .. count - 1`` and the tube segments ``count + 1 ...``; ``stats`` holds each
    label's OpenCV stats row (row ``count`` unused)."""
    height, width = nodes.shape
    scale = len(stats)
    codes = []
    for rows, cols in ((0, 1), (1, 0), (1, 1), (1, -1)):  # each pair of 8-neighbours once
        a = nodes[rows:, max(cols, 0): width + min(cols, 0)]
        b = nodes[: height - rows, max(-cols, 0): width - max(cols, 0)]
        touching = (a != b) & (a > 0) & (b > 0)
        codes.append(a[touching].astype(np.int64) * scale + b[touching])
    neighbours: dict[int, set[int]] = {node: set() for node in range(1, scale) if node != count}
    for code in np.unique(np.concatenate(codes)).tolist():
        a, b = divmod(code, scale)
        if (a < count) != (b < count):  # a band meets tube segments only
            neighbours[a].add(b)
            neighbours[b].add(a)
    if not neighbours or any(len(n) > 2 for n in neighbours.values()):
        return []
    ends = [node for node in neighbours if len(neighbours[node]) <= 1]
    if not ends:
        return []
    if base_px is None:
        start = max(ends, key=lambda node: stats[node, cv2.CC_STAT_AREA])
    else:
        def distance(node: int) -> float:
            left, top, box_width, box_height = stats[node, :4]
            rows, cols = np.nonzero(nodes[top: top + box_height, left: left + box_width] == node)
            return float(np.min(np.hypot(cols + left - base_px[0], rows + top - base_px[1])))

        start = min(ends, key=distance)
    chain, previous = [start], None
    while True:
        onward = neighbours[chain[-1]] - {previous}
        if len(onward) != 1:
            return chain
        previous = chain[-1]
        chain.append(onward.pop())
        if chain[-1] in chain[:-1]:
            return []


def _runs(indices: np.ndarray, length: int) -> list[np.ndarray]:
    """Runs of consecutive outline indices (cyclic over ``length``; gaps up to ``_RUN_GAP`` bridged)."""
    if indices.size == 0:
        return []
    breaks = np.nonzero(np.diff(indices) > _RUN_GAP)[0]
    runs = np.split(indices, breaks + 1)
    if len(runs) > 1 and runs[0][0] + length - runs[-1][-1] <= _RUN_GAP:
        runs = [np.concatenate([runs[-1], runs[0] + length])] + runs[1:-1]
    return [run % length for run in runs]


def _band_knots(loop, loop_zone, arc, node, centre, direction, s_lo, s_hi, *, at_base, at_tip):
    """Per side, the band's boundaries on the outline ``[(s, position), ...]``: both for a band within the arm,
    the inner one for a band cut by an end of the arm; a run touching the image border gives none."""
    ends: list[list[tuple[float, float]]] = [[], []]
    indices = np.nonzero(loop_zone == node)[0]
    for run in _runs(indices, len(loop)):
        span = (run[0] + np.arange(-1, (run[-1] - run[0]) % len(loop) + 2)) % len(loop)  # and one point beyond
        if np.any(loop_zone[span] < 0):
            continue
        first, last = run[0], run[-1]
        along = [float(np.dot(loop[i] - centre, direction)) for i in (first, last)]
        proximal, distal = (first, last) if along[0] <= along[1] else (last, first)
        if at_base or at_tip:
            # Cut by an end of the arm: one run may wrap round the end; each of its ends is an inner boundary.
            inner_s = s_hi if at_base else s_lo
            candidates = (first, last) if _sides(loop, (first, last), centre, direction) == {0, 1} else \
                ((distal,) if at_base else (proximal,))
            for i in candidates:
                ends[_side(loop[i], centre, direction)].append((inner_s, float(arc[i])))
        elif _sides(loop, (first, run[len(run) // 2], last), centre, direction) in ({0}, {1}):
            # (A run from one side to the other goes round something that cuts the band: an occluder.)
            side = _side(loop[run[len(run) // 2]], centre, direction)
            ends[side] += [(s_lo, float(arc[proximal])), (s_hi, float(arc[distal]))]
    return [side_ends if len(side_ends) in ((1,) if at_base or at_tip else (2,)) else [] for side_ends in ends]


def _side(point, centre, direction) -> int:
    """0 (left) or 1 (right) of ``direction`` (base to tip) at ``centre``: the right side is on the walker's right
    in the image (x right, y down)."""
    offset = point - centre
    return int(direction[0] * offset[1] - direction[1] * offset[0] > 0)


def _sides(loop, indices, centre, direction) -> set[int]:
    return {_side(loop[i], centre, direction) for i in indices}


def _between(s, own, total) -> float | None:
    """The outline position of arc length ``s`` on one side, between the band's two boundaries there."""
    if len(own) != 2:
        return None
    (s0, a0), (s1, a1) = own
    return a0 + (s - s0) / (s1 - s0) * _wrapped(a1 - a0, total)


def _on_outline(closed, arc, position) -> tuple[np.ndarray, np.ndarray] | None:
    """The outline's point and unit tangent at arc-length ``position`` (the tangent over +-2 px)."""
    if position is None:
        return None
    before, at, after = _along(closed, arc, (position + np.array([-2.0, 0.0, 2.0])) % arc[-1])
    norm = np.linalg.norm(after - before)
    return None if norm == 0 else (at, (after - before) / norm)


def _end_corners(closed, arc, ends, *, face: bool, reach: float) -> list[tuple[np.ndarray, np.ndarray] | None]:
    """Per side, the point where a band cut by an end of the arm meets that end, and the side's direction.

    Beyond the band's inner boundary the outline follows each side's straight line, then the end (the outline
    between the two lines: points more than 1 px from both). The tip's end is its face's rim (``face``), an
    ellipse in the image to which both side lines are tangent at the silhouette points: the rim is fitted and each
    corner is the rim's point whose tangent is parallel to that side's line. The base's end is cut straight (it
    sits on its mount; so is a face seen edge-on): each corner is where the side's line meets the end's line.
    """
    if any(len(own) != 1 for own in ends):
        return [None, None]
    total = arc[-1]
    knots = [own[0][1] for own in ends]
    # Walk from each inner boundary away from the other one's side of the loop: into the tube.
    span = _wrapped(knots[1] - knots[0], total)
    sign = [-np.sign(span), np.sign(span)]
    lines = []
    for side in range(2):
        behind = _along(closed, arc, (knots[side] + sign[side] * np.arange(0.0, 12.01, 1.0)) % total)
        centre = behind.mean(axis=0)
        lines.append((centre, np.linalg.svd(behind - centre)[2][0]))
    rim = _along(closed, arc, (knots[0] + np.arange(0.0, abs(span), 0.5) * np.sign(span)) % total)
    far = np.ones(len(rim), dtype=bool)
    for centre, direction in lines:
        far &= _distance(rim, centre, direction) > 1.0
    if far.sum() < 6:
        return [None, None]
    end = rim[far]
    middle = end[len(end) // 4: len(end) - len(end) // 4]  # the end's line, away from its rounded corners
    end_centre = middle.mean(axis=0)
    axes = np.linalg.svd(middle - end_centre, full_matrices=False)[2]
    fitted = cv2.fitEllipse(end.astype(np.float32)) if face else None
    if fitted is not None and min(fitted[1]) < _EDGE_ON * max(fitted[1]):
        fitted = None
    corners = []
    for centre, direction in lines:
        if fitted is None:
            denominator = _cross(direction, axes[0])
            if abs(denominator) < 0.2:
                corners.append(None)
                continue
            along = _cross(end_centre - centre, axes[0]) / denominator
            corners.append((centre + along * direction, direction))
            continue
        (cx, cy), (width, height), angle = fitted
        theta = np.radians(angle)
        axes = np.array([[np.cos(theta), np.sin(theta)], [-np.sin(theta), np.cos(theta)]])
        half = np.array([width, height]) / 2
        # The rim's tangent -a sin(t) e1 + b cos(t) e2 parallel to the side's line.
        t0 = np.arctan2(half[1] * _cross(axes[1], direction), half[0] * _cross(axes[0], direction))
        candidates = [np.array([cx, cy]) + half[0] * np.cos(t) * axes[0] + half[1] * np.sin(t) * axes[1]
                      for t in (t0, t0 + np.pi)]
        distance = [abs(_cross(direction, c - centre)) for c in candidates]
        corners.append((candidates[int(np.argmin(distance))], direction))
    # The band's part beyond its inner boundary is ``reach`` arm diameters long, so in the image at most ``reach``
    # widths of the arm (seen along the arm it only shortens). The fitted rim's tangent point strays by up to about
    # as much again on oblique faces (measured on rendered arms: the corner's error is then 3-5 px); a corner
    # beyond twice that, or nearer the other side's boundary than its own, is a misfit, not a measurement.
    inner = [_along(closed, arc, knot % total) for knot in knots]
    width = np.linalg.norm(inner[0] - inner[1])
    return [corner if corner is not None
            and np.linalg.norm(corner[0] - inner[side]) <= 2 * reach * width + _CORNER_SLACK
            and np.linalg.norm(corner[0] - inner[side]) < np.linalg.norm(corner[0] - inner[1 - side]) else None
            for side, corner in enumerate(corners)]


def _distance(points, centre, direction) -> np.ndarray:
    """Distances of points ``(N, 2)`` from the line through ``centre`` along unit ``direction``."""
    offset = points - centre
    return np.abs(direction[0] * offset[:, 1] - direction[1] * offset[:, 0])


def _cross(a, b) -> float:
    return float(a[0] * b[1] - a[1] * b[0])


def _wrapped(delta: float, total: float) -> float:
    """An outline distance taken the short way round the loop."""
    return (delta + total / 2) % total - total / 2


def _along(closed: np.ndarray, arc: np.ndarray, position) -> np.ndarray:
    """The points ``(..., 2)`` at arc-lengths ``position`` ``(...)`` along the closed outline ``(K + 1, 2)``."""
    return np.stack([np.interp(position, arc, closed[:, 0]), np.interp(position, arc, closed[:, 1])], axis=-1)


def _missing_note(chain, nodes, shape, corner, first, bands, num) -> str:
    rows, cols = np.nonzero(nodes == chain[-1])
    if on_border(np.stack([cols, rows], axis=1) + corner, shape).any():
        return "the arm leaves the image"
    if first + bands < num:
        return f"{num - first - bands} markers beyond the last band seen"
    return ""
