"""A stream tracked frame by frame: each frame's image (and mask) through extraction and one warm-started
:class:`~softshape_jax.reconstruction.Tracker` step (recovery from scratch where the warm start fails), then,
with ``smooth``, the temporal filter (``_filter``); one :class:`TrackedFrame` per frame, as it comes."""

from __future__ import annotations

import functools
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, NamedTuple

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from .._errors import InputError
from ..extraction import ExtractConfig, extract_frame, segment_arm
from ..io import Dataset, finite_list, load_rig
from ..model import make_model, poses_single, silhouette
from ..reconstruction import Tracker
from ..solve import Status
from ._filter import CoefficientFilter, SmoothConfig
from ._sources import FrameSource

ENVELOPE_SAMPLES = 41
"""Arc lengths (evenly over ``[0, L]``) of the fitted shape's drawn envelope and tip."""
STREAM_STATUSES = ("no_image", "wrong_size", "arm_not_found")
"""A frame's status where it was not solved: no image (unreadable, dropped), an image not of the camera's size,
no arm found in any view. A solved frame has the solver's status word (``converged``, ``high_residual``, ...)."""


class TrackedFrame(NamedTuple):
    """One frame of a tracked stream.

    Attributes:
        frame: the frame's index from 0.
        time_s: when it was taken (:class:`VideoFrame`).
        status: the solver's status word, or one of ``STREAM_STATUSES``.
        tip_pose: ``(4, 4)`` camera-from-tip of the first camera (smoothed with a filter), NaN where none.
        coefficients: ``(n,)`` the strain coefficients (smoothed with a filter), NaN where none.
        tip_covariance: ``(3, 3)`` the tip position's covariance (mm^2; the filter's with a filter), NaN where
            none: the line's ``tip_cov_mm2``.
        latency_ms: from the frame's capture (its read) to this estimate.
        markers_found: markers with both edges found, over every camera.
        recovered: the frame was solved from scratch after the warm start failed.
        smoothed: the estimate is the filter's (a converged frame filtered, or one predicted through a short gap).
        edges: ``(V, M, 2, 2)`` the marker edges found (NaN where not), per camera.
        outlines: per camera, the arm's detected outline ``(K, 2)`` or None (None for the costs that fit masks
            alone, whose tracker finds its own from each mask).
        envelope: ``(V, S, 2, 2)`` the estimate's left/right silhouette pixels along the arm, per camera, or None.
        images: per camera, the frame's decoded image (or None).
        note: what went wrong where it did (empty otherwise).
    """

    frame: int
    time_s: float
    status: str
    tip_pose: np.ndarray
    coefficients: np.ndarray
    tip_covariance: np.ndarray
    latency_ms: float
    markers_found: int
    recovered: bool
    smoothed: bool
    edges: np.ndarray
    outlines: list
    envelope: np.ndarray | None
    images: list
    note: str

    @property
    def tip_cov_mm2(self) -> np.ndarray:
        """:attr:`tip_covariance` under its former name (kept for one release)."""
        return self.tip_covariance

    @property
    def converged(self) -> bool:
        """A convergence test passed (the estimate is trustworthy)."""
        return self.status == "converged"

    def as_json(self) -> dict:
        """The frame as one JSON object (a line of ``softshape track``'s output): every attribute but the
        per-pixel ones (edges, outlines, envelope, images); None where a number is not finite."""
        return {"frame": self.frame, "time_s": round(self.time_s, 6), "status": self.status,
                "converged": self.converged, "tip_pose": finite_list(self.tip_pose),
                "coefficients": finite_list(self.coefficients), "tip_cov_mm2": finite_list(self.tip_covariance),
                "latency_ms": round(self.latency_ms, 3), "markers_found": self.markers_found,
                "recovered": self.recovered, "smoothed": self.smoothed, **({"note": self.note} if self.note else {})}


def track(sources: Any, rig: str | Path | Dataset, basis: Any = "pwc2", config: Any = None, *,
          masks: Any = None, smooth: bool | SmoothConfig = False, extract_config: ExtractConfig | None = None,
          fps: float | None = None, envelope: bool = False, **settings: Any) -> Iterator[TrackedFrame]:
    """Track a video, an image folder or a live camera, one :class:`TrackedFrame` per frame as it comes::

        for estimate in ss.track("run.mp4", "rig.json", "pwc3"):
            print(estimate.frame, estimate.status, estimate.tip_pose[:3, 3])

    Args:
        sources: what :class:`FrameSource` takes (a video file, a folder or glob of images, an ``int`` camera
            index), or a :class:`FrameSource`; for a rig of several cameras a sequence of them, one per camera in
            the rig's order, frames paired by index (the stream ends with the shortest).
        rig: a dataset (its frames are not used) or its file or folder, or the header-only form
            (:func:`~softshape_jax.io.load_rig`): arm, camera(s), markers, base pose(s).
        basis, config, settings: as :class:`~softshape_jax.reconstruction.Tracker` (``max_iterations``,
            ``recover``, ``prior`` and :func:`reconstruct`'s settings); the cost ``markers``,
            ``markers+contour`` (each frame's outline, from its mask or image, beside its markers), or one that
            fits masks alone: ``contour``, ``centreline`` (each camera's mask, else the arm segmented from its
            image, no markers looked for).
        masks: segmentation masks (non-zero = arm) paired with the frames by index: a source as ``sources`` (a
            mask video, folder or glob; one per camera), or a callable ``(image, camera) -> mask`` (e.g. a
            network), or None (the arm is segmented from the image).
        smooth: the temporal filter (``True`` for :class:`SmoothConfig`'s defaults), or False.
        extract_config: the extraction's settings (default :class:`ExtractConfig`'s).
        fps: the frame rate of image folders (default the source's, or 30).
        envelope: also give each estimate's silhouette pixels (``TrackedFrame.envelope``, for overlays).

    Raises:
        InputError: a source that cannot be opened, a rig that breaks the dataset contract, or sources that are
            not one per camera; a frame that is bad (dark, the wrong size, unreadable) is a frame's status, and
            the stream goes on.
    """
    dataset = rig if isinstance(rig, Dataset) else load_rig(rig)
    views = dataset.views
    if any(view.base_pose is None for view in views):
        raise InputError("the rig has no base pose to track from (`softshape calibrate` finds it from recorded "
                         "frames)", file=str(dataset.file), key="base_pose")
    sources = [sources] if isinstance(sources, (str, Path, int, FrameSource)) else list(sources)
    if len(sources) != len(views):
        raise InputError(f"{len(sources)} sources for a rig of {len(views)} camera{'s' * (len(views) > 1)}: "
                         f"one source per camera, in the rig's order", key="sources")
    mask_sources = masks if masks is None or callable(masks) else (
        [masks] if isinstance(masks, (str, Path, int, FrameSource)) else list(masks))
    if isinstance(mask_sources, list) and len(mask_sources) != len(views):
        raise InputError(f"{len(mask_sources)} mask sources for {len(views)} cameras", key="masks")
    opened = [s if isinstance(s, FrameSource) else FrameSource(s, fps=fps) for s in sources]
    if isinstance(mask_sources, list):
        opened += [s if isinstance(s, FrameSource) else FrameSource(s, fps=fps, grey=True) for s in mask_sources]
    try:  # (built before the first frame: a bad setting is refused before any output is written)
        tracker = Tracker(dataset, basis, config, **settings)
    except BaseException:
        _close(opened)
        raise
    return _Stream(opened, _tracked(dataset, tracker, opened[:len(views)], opened[len(views):] or mask_sources,
                                     smooth, extract_config or ExtractConfig(), envelope))


def _close(sources: list[FrameSource]) -> None:
    for source in sources:
        source.close()


class _Stream:
    """What :func:`track` returns: an iterator of its frames whose end, failure or :meth:`close` closes the
    sources, whether it was started or not."""

    def __init__(self, sources: list[FrameSource], frames: Iterator[TrackedFrame]):
        self._sources, self._frames = sources, frames

    def __iter__(self) -> _Stream:
        return self

    def __next__(self) -> TrackedFrame:
        try:
            return next(self._frames)
        except BaseException:
            self.close()
            raise

    def close(self) -> None:
        self._frames.close()
        _close(self._sources)


def _tracked(dataset: Dataset, tracker: Tracker, sources: list[FrameSource], masks: Any,
             smooth: bool | SmoothConfig, extract_config: ExtractConfig, with_envelope: bool
             ) -> Iterator[TrackedFrame]:
    with_outline = tracker.config.cost == "markers+contour"
    masks_alone = tracker.config.cost in ("contour", "centreline")
    views = dataset.views
    arm, markers = dataset.arm, dataset.markers_s_mm
    n = tracker.basis.num_coefficients
    shapes = [_ShapeOf(arm, tracker.basis, view.camera, view.base_pose) for view in views]
    for shape in shapes:  # (compiled before the first frame is read: its latency is the stream's)
        shape.tip(np.zeros(n), np.eye(n))
        if with_envelope:
            shape.envelope(np.zeros(n))
    base_px = [np.asarray(view.camera.project(np.asarray(view.base_pose)[:3, 3]), np.float64)
               for view in views]
    smoother = None if smooth is False else CoefficientFilter(n, SmoothConfig() if smooth is True else smooth)
    several = len(views) > 1
    streams = [iter(s) for s in sources] + ([iter(m) for m in masks] if isinstance(masks, list) else [])
    nothing = np.full((4, 4), np.nan), np.full(n, np.nan), np.full((3, 3), np.nan)
    while True:
        try:
            got = [next(stream) for stream in streams]
        except StopIteration:
            return
        frames, mask_frames = got[:len(views)], got[len(views):]
        index, time_s, captured = frames[0].index, frames[0].time_s, min(f.captured for f in frames)
        edges = np.full((len(views), len(markers), 2, 2), np.nan)
        notes, problems = [], []
        fitted = [None] * len(views)  # (each camera's outline and its border flags, as the outline's cost takes)
        arms = [None] * len(views)  # (each camera's mask of the arm, for the costs that fit masks alone)
        for v, (view, frame) in enumerate(zip(views, frames, strict=True)):
            label = f"{view.id}: " if several else ""
            size = (view.camera.width, view.camera.height)
            image, mask, problem = frame.image, None, None
            if image is None:
                problem = "no_image", frame.note or "no image"
            elif (wrong := _wrong_size(image, "image", size)) is not None:
                problem = "wrong_size", wrong
            else:
                mask = masks(image, v) if callable(masks) else (mask_frames[v].image if mask_frames else None)
                if (wrong := _wrong_size(mask, "mask", size)) is not None:
                    problem = "wrong_size", wrong
            if problem is None and masks_alone:
                arms[v] = _arm_mask(image, mask, base_px[v], extract_config)
                if arms[v] is None:
                    problem = "arm_not_found", "the mask is empty" if mask is not None else "arm not found"
            if problem is not None:
                problems.append(problem[0])
                notes.append(label + problem[1])
                continue
            if masks_alone:
                continue
            found = extract_frame(image, mask, markers, arm, base_px[v], extract_config)
            fitted[v] = None if found.outline is None else (found.outline, found.border)
            if found.status != "ok":
                problems.append("arm_not_found")
                notes.append(label + found.status)
                continue
            edges[v] = np.where(found.found[..., None], found.edges, np.nan)
            if found.note:
                notes.append(label + found.note)
        markers_found = int(np.all(np.isfinite(edges), axis=(-2, -1)).sum())
        recovered, smoothed = False, False
        if len(problems) == len(views):
            status = problems[0]
            tip_pose, coefficients, covariance = nothing
            if smoother is not None and (predicted := smoother.estimate(time_s)) is not None:
                coefficients, smoothed = predicted[0], True
                tip_pose, covariance = shapes[0].tip(coefficients, predicted[1])
        else:
            outline = (fitted if several else fitted[0]) if with_outline else None
            if masks_alone:
                estimate = tracker.step(masks=arms if several else arms[0])
            else:
                estimate = tracker.step(edges if several else edges[0], outline=outline)
            status, recovered = Status(int(estimate.status)).word, estimate.recovered
            coefficients = np.asarray(estimate.coefficients, np.float64)
            tip_pose, covariance = np.asarray(estimate.tip_pose), np.asarray(estimate.tip_covariance)
            if smoother is not None and estimate.converged:
                coefficients, filtered = smoother.update(time_s, coefficients,
                                                         np.asarray(estimate.coefficient_covariance, np.float64))
                tip_pose, covariance = shapes[0].tip(coefficients, filtered)
                smoothed = True
        drawn = None
        if with_envelope and np.all(np.isfinite(coefficients)):
            drawn = np.stack([shape.envelope(coefficients) for shape in shapes])
        yield TrackedFrame(index, float(time_s), status, np.asarray(tip_pose, np.float64), coefficients,
                           np.asarray(covariance, np.float64), (time.perf_counter() - captured) * 1e3,
                           markers_found, recovered, smoothed, edges, [None if f is None else f[0] for f in fitted],
                           drawn, [f.image for f in frames], "; ".join(notes))


def _arm_mask(image: np.ndarray, mask: np.ndarray | None, base_px: np.ndarray, config: ExtractConfig
              ) -> np.ndarray | None:
    """The arm's mask ``(H, W)`` in one camera: its given ``mask``, else the arm segmented from its ``image`` (as
    the extraction finds it); None where there is no arm."""
    if mask is not None:
        return mask if np.any(mask) else None
    grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    region = segment_arm(grey, base_px, config.min_arm_px)
    return None if region is None else region.full()


def _wrong_size(picture: np.ndarray | None, name: str, size: tuple[int, int]) -> str | None:
    """What is wrong with a camera's ``picture`` (its ``name``: image or mask) that is not the camera's ``size``
    ``(width, height)``; None where it fits (or there is none)."""
    if picture is None or (picture.shape[1], picture.shape[0]) == size:
        return None
    return f"a {picture.shape[1]} x {picture.shape[0]} {name}, the camera's is {size[0]} x {size[1]}"


class _ShapeOf:
    """One camera's view of a basis's shapes: the tip pose and covariance, and the envelope's pixels, of given
    coefficients (compiled once per camera)."""

    def __init__(self, arm, basis, camera, base_pose):
        s_mm = np.linspace(0.0, arm.length_mm, ENVELOPE_SAMPLES)
        self._model = make_model(arm, basis, camera, s_mm)
        self._radii = jnp.asarray(arm.section_radii(s_mm))
        self._base = jnp.asarray(base_pose)

    @functools.cached_property
    def _tip_and_jacobian(self) -> Callable:
        def tip(a):
            return poses_single(self._model, a, self._base)[-1]

        return jax.jit(lambda a: (tip(a), jax.jacfwd(lambda x: tip(x)[:3, 3])(a)))

    @functools.cached_property
    def _envelope(self) -> Callable:
        return jax.jit(lambda a: self._model.camera.project(
            silhouette(poses_single(self._model, a, self._base), self._radii)))

    def tip(self, coefficients: np.ndarray, covariance: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The tip pose ``(4, 4)`` and its position's covariance ``(3, 3)`` of coefficients ``(n,)`` known to
        ``covariance (n, n)``."""
        pose, jacobian = (np.asarray(x) for x in self._tip_and_jacobian(jnp.asarray(coefficients)))
        return pose, jacobian @ covariance @ jacobian.T

    def envelope(self, coefficients: np.ndarray) -> np.ndarray:
        """The left/right silhouette pixels ``(S, 2, 2)`` along the arm."""
        return np.asarray(self._envelope(jnp.asarray(coefficients)))

