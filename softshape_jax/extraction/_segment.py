"""The arm's region and outline in one image (OpenCV; numpy arrays in, numpy arrays out).

Pixel convention: pixel ``(row i, column j)`` has its centre at ``(u, v) = (j, i)``, as everywhere in the
package and in OpenCV.
"""

from __future__ import annotations

from typing import NamedTuple

import cv2
import numpy as np

_KERNEL = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (3, 3))
_REMAP_WIDTH = 512
MIN_CONTRAST = 20.0
"""Grey levels by which the arm must stand out from the background."""


def grey_image(image: np.ndarray) -> np.ndarray:
    """``(H, W)`` uint8 intensity of an ``(H, W)`` or ``(H, W, 3)`` BGR image."""
    return image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)


class Region(NamedTuple):
    """The arm's region in an image, held over its bounding box only.

    Attributes:
        mask: ``(h, w)`` uint8, 255 on the arm (holes filled).
        corner: ``(2,)`` int ``(u, v)``, the box's top-left pixel in the image.
        shape: ``(H, W)``, the image's.
    """

    mask: np.ndarray
    corner: np.ndarray
    shape: tuple[int, int]

    @property
    def window(self) -> tuple[slice, slice]:
        """The box's rows and columns in the image: ``image[region.window]`` is the box's part of it."""
        (left, top), (height, width) = self.corner, self.mask.shape
        return slice(top, top + height), slice(left, left + width)

    def full(self) -> np.ndarray:
        """The region as an ``(H, W)`` uint8 image."""
        image = np.zeros(self.shape, np.uint8)
        image[self.window] = self.mask
        return image


def segment_arm(grey: np.ndarray, base_px: np.ndarray | None, min_area_px: int) -> Region | None:
    """The arm's region, or None where no region of ``min_area_px`` is found.

    The arm is brighter than the background: Otsu's threshold splits the intensities, an opening removes the
    speckle that passes it and a closing fills pinholes; of the connected regions, the arm is the one nearest the
    base's pixel ``base_px`` (``(2,)``; where the known base pose projects), else the largest. The region is
    found at half resolution first; at full resolution only its bounding box (padded) is thresholded again, and
    the arm is chosen among the pieces there by the same rule.
    """
    small = cv2.resize(grey, (grey.shape[1] // 2, grey.shape[0] // 2), interpolation=cv2.INTER_AREA)
    level, binary = cv2.threshold(small, 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
    counts = cv2.calcHist([small], [0], None, [256], [0, 256]).ravel().astype(np.float64)
    below, above = counts[: int(level) + 1], counts[int(level) + 1:]
    if below.sum() == 0 or above.sum() == 0 or (
            np.dot(above, np.arange(int(level) + 1, 256)) / above.sum()
            - np.dot(below, np.arange(int(level) + 1)) / below.sum() < MIN_CONTRAST):
        return None  # one shade throughout: nothing stands out from the background
    coarse = largest_or_nearest_region(_cleaned(binary), None if base_px is None else base_px / 2,
                                       max(1, min_area_px // 4))
    if coarse is None:
        return None
    (left, top), (height, width) = coarse.corner, coarse.mask.shape
    pad = 8
    rows = slice(max(2 * top - pad, 0), min(2 * (top + height) + pad, grey.shape[0]))
    cols = slice(max(2 * left - pad, 0), min(2 * (left + width) + pad, grey.shape[1]))
    _, window = cv2.threshold(grey[rows, cols], level, 255, cv2.THRESH_BINARY)
    offset = None if base_px is None else base_px - np.array([cols.start, rows.start])
    found = largest_or_nearest_region(_cleaned(window), offset, min_area_px)
    if found is None:
        return None
    return Region(found.mask, found.corner + [cols.start, rows.start], grey.shape[:2])


def _cleaned(binary: np.ndarray) -> np.ndarray:
    """``binary`` opened (speckle out) and closed (pinholes filled) by a 3 x 3 disc."""
    return cv2.morphologyEx(cv2.morphologyEx(binary, cv2.MORPH_OPEN, _KERNEL), cv2.MORPH_CLOSE, _KERNEL)


def largest_or_nearest_region(binary: np.ndarray, base_px: np.ndarray | None, min_area_px: int) -> Region | None:
    """The connected region of ``binary`` (non-zero) nearest ``base_px`` (else the largest) among those of about
    ``min_area_px`` pixels or more; None when there is none. Holes in it are filled.

    Regions are told apart by their outer borders (OpenCV's border following, many times faster than labelling
    every pixel): a region's size is its border's area plus half its perimeter, its distance from ``base_px``
    the point's distance outside its border.
    """
    binary = binary if binary.dtype == np.uint8 else (binary > 0).astype(np.uint8)
    contours, _ = cv2.findContours(binary, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    candidates = [c for c in contours if cv2.contourArea(c) + len(c) / 2 >= min_area_px]
    if not candidates:
        return None
    if base_px is None:
        chosen = max(candidates, key=cv2.contourArea)
    else:
        point = (float(base_px[0]), float(base_px[1]))
        chosen = max(candidates, key=lambda c: cv2.pointPolygonTest(c, point, True))
    left, top, width, height = cv2.boundingRect(chosen)
    filled = np.zeros((height, width), np.uint8)
    cv2.drawContours(filled, [chosen], -1, 255, thickness=cv2.FILLED, offset=(-left, -top))
    return Region(filled, np.array([left, top]), binary.shape[:2])


def outline(region: Region) -> np.ndarray:
    """The region's outer boundary as an ordered closed loop of pixel centres ``(K, 2)`` float64 ``(u, v)``
    (OpenCV's border following, every boundary pixel; the longest loop where the region has several)."""
    contours, _ = cv2.findContours(region.mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE,
                                   offset=(int(region.corner[0]), int(region.corner[1])))
    return max(contours, key=len)[:, 0, :].astype(np.float64)


def subpixel_outline(grey: np.ndarray, loop: np.ndarray, reach: float = 3.0) -> np.ndarray:
    """The outline ``loop`` ``(K, 2)`` moved to sub-pixel accuracy: each point along its normal to where the
    intensity profile across the edge crosses half-way between its inside and outside levels (the centre of an
    anti-aliased, blurred edge, whatever the arm's brightness there); points whose profile does not cross stay.
    """
    tangent = np.roll(loop, -2, axis=0) - np.roll(loop, 2, axis=0)
    norm = np.linalg.norm(tangent, axis=1, keepdims=True)
    normal = np.stack([tangent[:, 1], -tangent[:, 0]], axis=1) / np.where(norm > 0, norm, 1.0)
    if np.sum(normal * (loop - loop.mean(axis=0))) < 0:
        normal = -normal  # outwards
    steps = np.arange(-reach, reach + 1e-9, 0.25)
    # Sampled within the loop's bounding box (grown by the reach), not the whole image.
    low = np.maximum(np.floor(loop.min(axis=0) - reach) - 1, 0).astype(int)
    high = np.ceil(loop.max(axis=0) + reach).astype(int) + 2
    window = grey[low[1]: high[1], low[0]: high[0]]
    across = [((loop[:, axis] - low[axis])[:, None] + normal[:, axis, None] * steps).astype(np.float32)
              for axis in range(2)]
    profile = bilinear(window, *across)  # (K, T)
    half = 0.5 * (profile.max(axis=1, keepdims=True) + profile.min(axis=1, keepdims=True))
    above = profile >= half
    falling = above[:, :-1] & ~above[:, 1:]
    # The crossing nearest the pixel itself.
    rank = np.where(falling, np.abs(steps[:-1])[None, :], np.inf)
    i = np.argmin(rank, axis=1)
    rows = np.arange(len(loop))
    p0, p1, h = profile[rows, i], profile[rows, i + 1], half[:, 0]
    fraction = np.where(p0 != p1, (p0 - h) / np.where(p0 != p1, p0 - p1, 1.0), 0.5)
    offset = steps[i] + fraction * (steps[1] - steps[0])
    moved = np.isfinite(rank[rows, i]) & (norm[:, 0] > 0)
    return loop + np.where(moved, offset, 0.0)[:, None] * normal


def on_border(points: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """``(K,)`` bool: which outline points ``(K, 2)`` lie on the image's border rows or columns (where the
    region is cut by the frame of the image, not bounded by the arm's edge)."""
    height, width = shape
    u, v = points[:, 0], points[:, 1]
    return (u <= 0) | (v <= 0) | (u >= width - 1) | (v >= height - 1)


def bilinear(grey: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """float32 intensities of ``grey`` at the sub-pixel points ``(u, v)`` (two arrays of one shape; bilinear, edge
    pixels repeat).

    OpenCV's ``remap`` on the float32 image (ten times faster than gathering in numpy): it places each point to
    1/32 pixel, which moves a half-way crossing on an edge by at most 1/64 pixel.
    """
    size = u.size
    rows = max(-(-size // _REMAP_WIDTH), 1)  # (a map's side must stay under 2^15)
    maps = []
    for coordinate in (u, v):
        padded = np.zeros(rows * _REMAP_WIDTH, np.float32)
        padded[:size] = coordinate.ravel()
        maps.append(padded.reshape(rows, _REMAP_WIDTH))
    sampled = cv2.remap(grey.astype(np.float32), *maps, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return sampled.reshape(-1)[:size].reshape(u.shape)
