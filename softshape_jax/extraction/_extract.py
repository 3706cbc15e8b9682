"""Edges from images: one frame (:func:`extract_frame`) and a whole dataset (:func:`extract`)."""

from __future__ import annotations

import copy
import dataclasses
from pathlib import Path
from typing import Any, NamedTuple

import cv2
import numpy as np
from tqdm.auto import tqdm

from .._errors import check_fields
from ._markers import find_markers, no_markers
from ._segment import (
    Region,
    grey_image,
    largest_or_nearest_region,
    on_border,
    outline,
    segment_arm,
    subpixel_outline,
)

FRAME_STATUSES = ("ok", "no image", "unreadable image", "unreadable mask", "arm not found")
"""A frame's extraction status: ``ok`` (the arm was found; its markers may still be partly missing), or why not."""


@dataclasses.dataclass(frozen=True)
class ExtractConfig:
    """How markers are found in images (all static).

    Attributes:
        band_mm: width of the marker bands along the arm (mm).
        min_arm_px: the smallest region (pixels) taken for the arm.
        min_band_px: the smallest bright region (pixels) taken for a band.
    """

    band_mm: float = 6.0
    min_arm_px: int = 200
    min_band_px: int = 3

    def __post_init__(self):
        check_fields(self, [("band_mm", self.band_mm > 0, "a positive width in mm"),
                            ("min_arm_px", self.min_arm_px >= 1, "a positive number of pixels"),
                            ("min_band_px", self.min_band_px >= 1, "a positive number of pixels")])


class FrameExtraction(NamedTuple):
    """What one frame's image (and mask) gave.

    Attributes:
        edges: ``(M, 2, 2)`` marker edge pixels, side 0 left and 1 right; 0 where not found.
        found: ``(M, 2)`` bool.
        outline: ``(K, 2)`` the arm's outline (a closed loop, sub-pixel, border points included), or None.
        border: ``(K,)`` bool, outline points on the image's border (not the arm's edge).
        status: one of ``FRAME_STATUSES``.
        note: what the image showed where markers are missing (empty when nothing needs saying).
    """

    edges: np.ndarray
    found: np.ndarray
    outline: np.ndarray | None
    border: np.ndarray | None
    status: str
    note: str

    @property
    def markers_found(self) -> int:
        """Markers with both edges found."""
        return int(self.found.all(axis=1).sum())


def read_image(path: str | Path | None, *, grey: bool = False) -> np.ndarray | None:
    """An image file as a BGR (or, with ``grey``, single-channel) uint8 array; None when unreadable."""
    if path is None:
        return None
    return cv2.imread(str(path), cv2.IMREAD_GRAYSCALE if grey else cv2.IMREAD_COLOR)


def extract_frame(image: np.ndarray | None, mask: np.ndarray | None, markers_s_mm: np.ndarray, arm: Any,
                  base_px: np.ndarray | None = None, config: ExtractConfig = ExtractConfig(), *,
                  markers: bool = True) -> FrameExtraction:
    """Find the arm and its marker edges in one frame.

    Args:
        image: ``(H, W, 3)`` BGR or ``(H, W)`` grey uint8, or None (then only the mask's outline is found).
        mask: ``(H, W)`` segmentation (non-zero = arm), or None (then the arm is segmented from the image).
        markers_s_mm: ``(M,)`` the markers' arc lengths.
        arm: the :class:`~softshape_jax.model.Arm` (its length and radius).
        base_px: ``(2,)`` where the base projects (picks the arm among bright regions), or None.
        config: :class:`ExtractConfig`.
        markers: look for the markers (False: the outline alone, for a frame whose edges are known).
    """
    num = len(markers_s_mm)
    none = no_markers(num)
    grey = None if image is None else grey_image(image)
    if mask is not None:
        region = largest_or_nearest_region(mask, base_px, config.min_arm_px)
    elif grey is not None:
        region = segment_arm(grey, base_px, config.min_arm_px)
    else:
        return FrameExtraction(*none, None, None, "no image", "")
    if region is None:
        return FrameExtraction(*none, None, None, "arm not found", "")
    pixels = outline(region)
    # Sub-pixel: where the intensity crosses half-way across the edge; a given mask is the authority on where the
    # arm ends (the image's own edge there may be a shadow or the background's), so its boundary is taken.
    loop, border = region_outline(region, None if mask is not None else grey, pixels)
    if grey is None:
        return FrameExtraction(*none, loop, border, "ok", "a mask alone shows no markers")
    if not markers:
        return FrameExtraction(*none, loop, border, "ok", "")
    found = find_markers(grey, region, pixels, loop, np.asarray(markers_s_mm, np.float64), arm.length_mm,
                         arm.radius_at, config.band_mm, base_px, config.min_band_px)
    return FrameExtraction(found.edges, found.found, loop, border, "ok", found.note)


def region_outline(region: Region, grey: np.ndarray | None = None, pixels: np.ndarray | None = None
                   ) -> tuple[np.ndarray, np.ndarray]:
    """The arm's outline: a closed sub-pixel loop ``(K, 2)`` around ``region`` (where the intensity of ``grey``,
    default the region itself, crosses half-way across the edge) and which of its points lie on the image's border
    ``(K,)`` (where the image cuts the arm, not its edge). ``pixels``: the region's boundary pixels, if known."""
    pixels = outline(region) if pixels is None else pixels
    return subpixel_outline(region.full() if grey is None else grey, pixels), on_border(pixels, region.shape)


class Extraction(NamedTuple):
    """A dataset with its frames' edges filled in from their images, and what each frame's image gave.

    Attributes:
        dataset: the dataset, frames that had no edge lists now holding the extracted ones (``has_edges`` True
            for every frame that was extracted, even where nothing was found: its edges are all null); each
            such frame's ``raw`` entry gains an ``extraction`` report (``status``, ``markers_found``, ``note``),
            which :func:`~softshape_jax.io.save_dataset` writes with it.
        frames: one :class:`FrameExtraction` per frame, None for frames not looked at (they came with edge lists
            and no outline was asked for, or have neither image nor mask).
        filled_views: ``(F,)`` bool per camera in turn (one for a one-camera dataset), the frames whose edges
            now come from that camera's image.
        view_frames: with several cameras, each camera's ``frames`` in turn (``frames`` is the first's); empty
            for one camera.
    """

    dataset: Any
    frames: list[FrameExtraction | None]
    filled_views: tuple[np.ndarray, ...]
    view_frames: tuple[list[FrameExtraction | None], ...] = ()

    @property
    def filled(self) -> np.ndarray:
        """``(F,)`` bool, the frames whose edges now come from their (first camera's) image."""
        return self.filled_views[0]

    @property
    def outlines(self) -> list:
        """Per frame, its outline ``(K, 2)`` and border flags ``(K,)``, or None: what the contour cost fits; with
        several cameras, per frame a list of them, one per camera."""
        def of(frames):
            return [None if f is None or f.outline is None else (f.outline, f.border) for f in frames]

        if not self.view_frames:
            return of(self.frames)
        return [list(row) for row in zip(*(of(frames) for frames in self.view_frames), strict=True)]


def extract(dataset: Any, config: ExtractConfig = ExtractConfig(), *, camera: Any = None, replace: bool = False,
            outlines: bool = False, progress: bool = False) -> Extraction:
    """Extract the edges of every frame of ``dataset`` that has no edge lists (with ``replace``, of every frame
    with an image or mask), from its image or mask.

    The base's pixel (where ``base_pose``'s origin projects through the camera, when the base pose is known)
    picks the arm among bright regions and the end its chain of bands starts from. A frame whose image or mask
    cannot be read, or in which no arm is found, gets that status and all-null edges; the other frames go on.

    Args:
        dataset: a :class:`~softshape_jax.io.Dataset`.
        config: :class:`ExtractConfig`.
        camera: the camera model to project the base with (default the dataset's).
        replace: also extract frames that came with edge lists (theirs are replaced).
        outlines: also find the outline of frames that keep their edge lists (their ``frames`` entry is then a
            :class:`FrameExtraction`, its edges unused).
        progress: show a progress bar.

    Each camera of a several-camera dataset is extracted on its own (:meth:`~softshape_jax.io.Dataset.view`),
    its reports going into the frame's ``views.<id>.extraction``; ``frames`` and ``filled`` are then the first
    camera's.
    """
    if dataset.camera_id is not None:
        return _extract_views(dataset, config, replace=replace, outlines=outlines, progress=progress)
    camera = dataset.camera if camera is None else camera
    base_px = None
    if dataset.base_pose is not None:
        base_px = np.asarray(camera.project(np.asarray(dataset.base_pose)[:3, 3]), np.float64)
    observations, observed = dataset.observations.copy(), dataset.observed.copy()
    raw = copy.deepcopy(dataset.raw)
    frames: list[FrameExtraction | None] = []
    filled = np.zeros(dataset.num_frames, dtype=bool)
    pictured = dataset.pictured
    for index in tqdm(range(dataset.num_frames), desc="extract", unit="frame", disable=not progress):
        keep = dataset.has_edges[index] and not (replace and pictured[index])
        if (keep and not outlines) or not pictured[index]:  # (a view without image, mask or edges saw nothing)
            frames.append(None)
            continue
        frame = _extract_file(dataset.images[index], dataset.masks[index], dataset, base_px, config, markers=not keep)
        frames.append(frame)
        if keep:
            continue
        observations[index], observed[index], filled[index] = frame.edges, frame.found, True
        raw["frames"][index]["extraction"] = {"status": frame.status, "markers_found": frame.markers_found,
                                              **({"note": frame.note} if frame.note else {})}
    with_edges = dataclasses.replace(dataset, observations=observations, observed=observed,
                                     has_edges=np.ones(dataset.num_frames, dtype=bool), raw=raw)
    return Extraction(with_edges, frames, (filled,))


def _extract_views(dataset: Any, config: ExtractConfig, **options: bool) -> Extraction:
    """:func:`extract` of a several-camera dataset, camera by camera."""
    raw = copy.deepcopy(dataset.raw)
    views = dataset.views
    found = [extract(dataset.view(view.id), config, **options) for view in views]
    for view, extraction in zip(views, found, strict=True):
        dataset = dataset.with_edges(extraction.dataset.observations, extraction.dataset.observed, view.id)
        for frame, done in zip(raw["frames"], extraction.dataset.raw["frames"], strict=True):
            if "extraction" in done:
                frame.setdefault("views", {}).setdefault(view.id, {})["extraction"] = done["extraction"]
    return Extraction(dataclasses.replace(dataset, raw=raw), found[0].frames,
                      tuple(extraction.filled for extraction in found), tuple(e.frames for e in found))


def _extract_file(image_path, mask_path, dataset, base_px, config, *, markers: bool = True) -> FrameExtraction:
    """One frame's extraction from its files. An image that cannot be read (or is not the camera's size) beside a
    good mask leaves the mask's outline (the contour cost fits it) and no markers; a bad mask fails the frame."""
    size = (dataset.camera.height, dataset.camera.width)
    image, image_problem = _picture(image_path, "image", size)
    mask, mask_problem = _picture(mask_path, "mask", size)
    if mask_problem or (image_problem and mask is None):
        return FrameExtraction(*no_markers(dataset.num_markers), None, None, *(mask_problem or image_problem))
    frame = extract_frame(image, mask, dataset.markers_s_mm, dataset.arm, base_px, config, markers=markers)
    if image_problem:
        frame = frame._replace(note="; ".join(filter(None, (f"{image_problem[1]}: the mask's outline alone",
                                                             frame.note))))
    return frame


def _picture(path, name: str, size: tuple[int, int]) -> tuple[np.ndarray | None, tuple[str, str] | None]:
    """The grey image at ``path`` (None for no path), or None and why it cannot be used (status, note): it
    cannot be read, or it is not ``size`` (height, width)."""
    if path is None:
        return None, None
    array = read_image(path, grey=True)  # (grey decodes faster)
    if array is None:
        return None, (f"unreadable {name}", f"cannot read {path}")
    if array.shape[:2] != size:
        return None, (f"unreadable {name}", f"{array.shape[1]} x {array.shape[0]} {name}, the camera's is "
                                            f"{size[1]} x {size[0]}")
    return array, None
