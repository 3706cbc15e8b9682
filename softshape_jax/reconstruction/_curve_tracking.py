"""A tracker's steps for the costs fitted to masks alone through their centre lines or outlines (``_masks``):
``cost="centreline"`` in any number of cameras, ``"contour"`` in several. Each frame's masks give its views'
curves; the frame is solved from the previous frame's solution, and from scratch (``_masks``' seeds) where that
start does not explain the masks."""

from __future__ import annotations

from typing import Any

import numpy as np

from .._errors import InputError
from ..model import centre_line_pixels, outline_pixels, poses_single
from ..solve import Status, converged
from ._config import ReconstructConfig
from ._masks import (
    ViewCurve,
    curve_fit,
    curve_frames,
    fit_curves,
    mirror_spread,
    picture_curve,
    refit_curves,
    refits_masks,
)
from ._summary import FrameSummary

WARM_UP_WIDTH_PX = 10.0
"""The band width given to the straight arm's projected curves that compile the step and its recovery when a
tracker is built (any width serves: only the programs' shapes matter)."""


class CurveSteps:
    """One rig's frames, one at a time, from their masks, as :func:`reconstruct` fits them.

    With several cameras, :meth:`step` solves a frame's views' curves from the previous solution (``max_iterations``
    at most) and, with ``recover``, a frame that start leaves unconverged (a poor or unexplained fit, the cap
    reached) from scratch, from the masks' seeds. One camera barely sees depth: a shape and its mirror images in
    depth fit its masks alike, and a warm start that takes one of them keeps it (measured on a 24-frame motion of
    the independent renderer's strokes: mean tip error 39 mm, against 8.4 mm frame by frame), so there every frame
    is fitted from the masks' seeds with the previous solution as one more seed, the cheapest kept (``recover`` and
    ``max_iterations`` do not apply there: every frame is searched, to ``config.max_iterations``).

    With ``judge_only`` it holds the fit that judges another objective's solutions by the masks (:meth:`curves`,
    :func:`~softshape_jax.reconstruction._masks.covered_or_refitted`), its recovery compiled as well.
    """

    def __init__(self, dataset: Any, basis_: Any, config: ReconstructConfig, *, initial: Any = None,
                 max_iterations: int = 100, recover: bool = True, judge_only: bool = False):
        self.fit = curve_fit(dataset, basis_, config, checked=not judge_only)
        self.config, self.max_iterations, self.recover = config, max_iterations, recover
        self.views = dataset.views
        self.several = len(self.views) > 1
        self.base_pose = np.asarray(dataset.base_pose, np.float64)[None]
        n = self.fit.model.basis.num_coefficients
        self.coefficients = np.zeros(n) if initial is None else np.asarray(initial, np.float64).reshape(n)
        # Compiled now (the step, and the recovery with every view and with the first alone), so that no frame
        # of the stream waits for a compile: the straight arm's own projection stands in for a frame's curves.
        if judge_only:
            if recover and refits_masks(config):
                straight = self._straight_curves()
                fit_curves(self.fit, [straight], self.base_pose, config)
                mirror_spread(self.fit, curve_frames(self.fit, [straight]), self.base_pose, self.coefficients[None],
                              np.zeros((1, 3)), config)
            return
        straight = self._straight_curves()
        if self.several:
            self._refit(straight)
            if recover:
                for row in (straight, [straight[0]] + [ViewCurve(None, False, "")] * (len(straight) - 1)):
                    fit_curves(self.fit, [row], self.base_pose, config)
        else:
            fit_curves(self.fit, [straight], self.base_pose, config, also=self.coefficients[None])

    def _straight_curves(self) -> list[ViewCurve]:
        """Every view's curve of the straight arm (zero coefficients) as a mask of it would give."""
        model = self.fit.model
        poses = poses_single(model, np.zeros(model.basis.num_coefficients), self.base_pose[0])
        pixels, visible = (np.asarray(x) for x in centre_line_pixels(model.camera, poses))
        loops, seen = (np.asarray(x) for x in outline_pixels(model, poses)) if self.fit.closed else (None, None)
        curves = []
        for v in range(pixels.shape[0]):  # (a view that sees too little of it has no curve, as a mask would give)
            points = pixels[v][visible[v]] if visible[v].sum() >= 2 else None
            outline = None if loops is None or seen[v].sum() < 3 else (loops[v][seen[v]],
                                                                       np.zeros(int(seen[v].sum()), bool))
            curves.append(ViewCurve(points, False, "", WARM_UP_WIDTH_PX, outline))
        return curves

    def curves(self, masks: Any) -> list[ViewCurve]:
        """Every view's :class:`ViewCurve` from ``masks``: one ``(H, W)`` mask per camera (non-zero = arm; a single
        array for one camera), None where a camera has none."""
        masks = [masks] if not self.several and (masks is None or isinstance(masks, np.ndarray)) else list(masks)
        if len(masks) != len(self.views):
            raise InputError(f"with {len(self.views)} cameras a step's masks are {len(self.views)} masks, one per "
                             f"camera (or None)", key="masks")
        row = []
        for view, mask in zip(self.views, masks, strict=True):
            if mask is None:
                row.append(ViewCurve(None, False, ""))
                continue
            mask = np.asarray(mask)
            if mask.shape != (view.camera.height, view.camera.width):
                raise InputError(f"a {' x '.join(map(str, mask.shape[::-1]))} mask, the camera {view.id!r} is "
                                 f"{view.camera.width} x {view.camera.height}", key="masks")
            row.append(picture_curve(mask, True, view.camera, view.base_pose, self.fit.closed))
        return row

    def _unseen(self) -> FrameSummary:
        """The summary of a frame no camera sees the arm in: ``UNDERDETERMINED``, NaN values."""
        n = self.fit.model.basis.num_coefficients
        return FrameSummary(coefficients=np.full(n, np.nan), tip_pose=np.full((4, 4), np.nan), cost=np.array(0.0),
                            rms_px=np.array(np.nan), iterations=np.array(0), status=np.array(Status.UNDERDETERMINED),
                            tip_covariance=np.full((3, 3), np.nan), coefficient_covariance=np.full((n, n), np.nan),
                            prior_determined=np.array(False))

    def _refit(self, row: list[ViewCurve]) -> FrameSummary:
        return refit_curves(self.fit, curve_frames(self.fit, [row]), self.base_pose, self.coefficients[None],
                            self.config, self.max_iterations)

    def step(self, masks: Any) -> tuple[FrameSummary, bool]:
        """One frame from its ``masks`` (:meth:`curves`): its summary (leaves without the frame axis) and whether
        it was solved from scratch (one camera: whether a seed of the masks, not the previous solution, won)."""
        row = self.curves(masks)
        if all(c.points is None and c.outline is None for c in row):  # (nothing to fit: nothing solved)
            return self._unseen(), False
        if self.several:
            summary = self._refit(row)
            status = int(summary.status[0])
            recovered = self.recover and not (converged(status) or status == Status.UNDERDETERMINED)
            if recovered:
                summary, _ = fit_curves(self.fit, [row], self.base_pose, self.config)
        else:
            summary, from_previous = fit_curves(self.fit, [row], self.base_pose, self.config,
                                                also=self.coefficients[None])
            recovered = not from_previous[0]
        if converged(int(summary.status[0])):
            self.coefficients = np.asarray(summary.coefficients[0], np.float64)
        return FrameSummary(*(np.asarray(x)[0] for x in summary)), recovered
