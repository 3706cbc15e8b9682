"""Marker-free reconstruction from masks, in one view or several: ``cost="centreline"``, and ``cost="contour"``
in several views; one view's ``cost="contour"``, fitted on the outline objective (``_problem``), is judged here by
whether it covers the mask's outline, and refitted both ways where not (:func:`covered_or_refitted`).

Per frame and camera the mask (or, without one, the arm segmented from the image) gives an ordered centre line
(:func:`~softshape_jax.extraction.centre_line`) and, for the contour, its outline; the solver fits the projected
backbone to every view's centre line, or the projected outline (both silhouette edges, the tip's cap) to every
view's outline, both ways (:mod:`softshape_jax.model` ``curve_residuals``). The centre line seeds both.

Seeds (solved to convergence, the cheapest kept):

- *triangulated* (two views or more): the first two views' centre lines are matched point to point by a monotonic
  dynamic programme on the distance between their viewing rays, the pairs triangulated (the midpoint of the rays'
  closest approach), the 3-D curve's strains read off by parallel transport (the rotation between successive
  tangents over their spacing, in the body frame), projected onto the basis, and fitted to the 3-D points
  (measured on the independent tube renderer's 30 frames: adding the constant-strain seeds to it changed no
  frame's outcome and took 6x as long);
- *constant strains* (one view, or a frame that fewer than two views see): the best ``GRID_SEEDS`` constant
  strains of the reconstruction's search grid (``constant_strain_grid``) by the same two-sided cost, lifted into
  the basis (coarse to fine);
- *mirror images* (one camera): the cheapest solution with its part beyond the base, and beyond each knot of the
  basis, reflected in depth (:func:`_mirrored_seeds`), solved too, as rivals only: one that fits nearly as well
  widens the tip's covariance (:func:`_ambiguity`), and the frame keeps its cheapest solution of the seeds above
  (measured on the independent tube renderer's 120 one-camera frames: choosing among the mirrors as well by cost
  reported 4 frames more, but 3 more of them beyond 10 mm and one fewer within 5 mm).

A frame is judged by both directions' unweighted distances: where more than ``UNEXPLAINED_SHARE`` of a view's
detected points lie farther than ``UNEXPLAINED_PX`` from the fitted shape, or as large a share of the shape's
visible points from the detected curve (for a centre line, ``UNEXPLAINED_WIDTH`` of the band's width where that
is more; for an outline, ``UNEXPLAINED_PX`` beyond the view's median distance, up to twice it), the frame is
``OUTLINE_UNEXPLAINED``, never converged.
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import cv2
import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from .._cache import persistent_jit
from .._errors import InputError
from ..camera import Rig
from ..extraction import centre_line, largest_or_nearest_region, read_image, region_outline, segment_arm
from ..model import (
    CURVE_WEIGHT,
    Basis,
    Curve,
    basis,
    centre_line_pixels,
    curve_from_points,
    curve_misfit,
    curve_residuals,
    make_model,
    outline_curve,
    outline_pixels,
    poses_single,
)
from ..solve import SolverOptions, Status, converged, levenberg_marquardt_batch
from ._config import ReconstructConfig
from ._problem import constant_strain_grid, dataset_rig, lift_matrix, strain_prior_factor
from ._result import Result
from ._summary import FrameSummary
from .execution._batching import with_rows

MASK_SAMPLES = 48
"""Arc lengths (evenly over ``[0, L]``) at which the backbone is projected and compared with the centre lines."""
CURVE_POINTS = 100
"""Points of each view's centre line."""
OUTLINE_POINTS = 400
"""Points of each view's outline (both sides of the arm: twice the centre line's)."""
GRID_SEEDS = 3
"""Constant-strain seeds per frame (the grid's cheapest by the two-sided cost)."""
MIRROR_SAMPLES = 191
"""Arc lengths at which a one-view solution's mirror images are projected onto the basis (every millimetre of the
190 mm tube robot)."""
GRID_CURVE_POINTS = 40
"""Centre-line points the grid search's cost uses (resampled from ``CURVE_POINTS``)."""
GRID_SAMPLES = 16
"""Backbone points the grid search's cost projects."""
UNEXPLAINED_PX = 3.0
"""A detected point (or a visible model point) farther than this from the other curve, and farther than
``UNEXPLAINED_WIDTH`` of the mask's width, is unexplained; for an outline, farther than this beyond the view's
median distance (up to as much again: a mask grown or shrunk by a pixel or two, as a segmentation network's bias,
is explained)."""
UNEXPLAINED_WIDTH = 0.25
"""The share of the mask's mean width within which a point is explained: where the projected backbone turns more
tightly than the band's half-width, the band's skeleton cuts the corner (measured on 40 px strokes of the
independent tube renderer: by 4-5 px on 4 frames of 30 whose fits were within 0.3 mm of the truth)."""
UNEXPLAINED_SHARE = 0.05
"""A view with more than this share of unexplained points (either way) leaves its frame unexplained."""
AMBIGUOUS_COST_RATIO = 1.25
"""A seed's solution costing at most this times the chosen one's is a rival explanation of the masks, whose tip
widens the reported covariance (:func:`_ambiguity`). Measured on the independent tube renderer's one-camera frames
(strokes and silhouettes, each camera alone, ``pwc:75,130``; seed 0: 105 converged of 120, seed 1: 113), the share
of tip errors within 3 sigma of the largest axis and the median sigma: 1.25, 98 % / 8.5 mm and 96 % / 9.2 mm; 2,
98 % / 21 mm and 98 % / 16 mm; without the mirror-image rivals, 94 % / 7.4 mm and 89 % / 7.8 mm."""
SKELETON_SIGMA = 0.125
"""How well a band's skeleton places its centre line, as a share of the band's width (one standard deviation):
half the unexplained tolerance ``UNEXPLAINED_WIDTH``."""
OUTLINE_SIGMA_PX = 0.5
"""How well a mask's outline places the arm's edge (one standard deviation, pixels): a segmentation's bias of a
pixel or two is the unexplained tolerance's half."""
MIN_REGION_PX = 200
"""The smallest region (pixels) taken for the arm."""


class ViewCurve(NamedTuple):
    """What one view of one frame gave (numpy): its centre line or None, and a note where it says something;
    asked for, its outline ``(K, 2)`` and which of its points lie on the image's border ``(K,)``."""

    points: np.ndarray | None
    tip_on_border: bool
    note: str
    width_px: float = 0.0
    outline: tuple[np.ndarray, np.ndarray] | None = None


def _projected(model, poses: jax.Array, closed: bool) -> tuple[jax.Array, jax.Array]:
    """Every view's projected outline (``closed``) or centre line: pixels ``(V, P, 2)``, visible ``(V, P)``."""
    return outline_pixels(model, poses) if closed else centre_line_pixels(model.camera, poses)


def _view_residuals(model, poses: jax.Array, curves: Curve, closed: bool = False) -> jax.Array:
    """Every view's two-sided residuals ``(V R,)`` of the backbone ``poses (Q, 4, 4)`` against ``curves``
    (leaves ``(V, ...)``): centre lines, or (``closed``) outlines."""
    pixels, visible = _projected(model, poses, closed)
    return jax.vmap(lambda p, v, c: curve_residuals(p, v, c, closed))(pixels, visible, curves).reshape(-1)


def _residual(a: jax.Array, data, closed: bool = False) -> tuple[jax.Array, jax.Array]:
    """Every view's two-sided residuals and the strain prior's ``(V R + n,)``, and the tip position ``(3,)``."""
    model, prior, curves, base_pose = data
    poses = poses_single(model, a, base_pose)
    return jnp.concatenate([_view_residuals(model, poses, curves, closed), prior @ a]), poses[-1, :3, 3]


def _points_residual(a: jax.Array, data) -> jax.Array:
    """The backbone's offsets from 3-D points at the model's arc lengths ``(3 Q,)`` (0 where there is none), and
    the strain prior's rows."""
    model, prior, points, known, base_pose = data
    poses = poses_single(model, a, base_pose)
    return jnp.concatenate([jnp.where(known[:, None], poses[:, :3, 3] - points, 0.0).reshape(-1), prior @ a])


@persistent_jit(static_argnames=("closed",))
def _solve(model, prior, curves: Curve, base_pose, x0, options, max_iterations, closed: bool):
    return levenberg_marquardt_batch(functools.partial(_residual, closed=closed), x0,
                                     (model, prior, curves, base_pose), options,
                                     data_axes=(None, None, 0, 0), max_iterations=max_iterations,
                                     with_outputs=True)


@persistent_jit
def _solve_points(model, prior, points, known, base_pose, x0, options, max_iterations):
    return levenberg_marquardt_batch(_points_residual, x0, (model, prior, points, known, base_pose), options,
                                     data_axes=(None, None, 0, 0, 0), max_iterations=max_iterations)


@persistent_jit
def _grid_costs(model, grid, curves: Curve, base_pose) -> jax.Array:
    """Two-sided costs ``(F, G)`` of the constant strains ``grid (G, C)`` (``model`` constant-strain), for every
    frame's coarse curves ``(F, V, ...)``."""
    def cost(a, frame_curves, pose):
        return jnp.sum(_view_residuals(model, poses_single(model, a, pose), frame_curves) ** 2)

    return jax.vmap(lambda c, p: jax.vmap(lambda a: cost(a, c, p))(grid))(curves, base_pose)


@persistent_jit(static_argnames=("closed",))
def _misfits(model, curves: Curve, base_pose, coefficients, closed: bool):
    """Per frame: the unexplained shares of both directions ``(F, V)`` twice, the RMS distance ``(F,)`` over
    both, how many distances count ``(F,)``, and the tip pose ``(F, 4, 4)``."""
    def one(a, frame_curves, pose):
        poses = poses_single(model, a, pose)
        pixels, visible = _projected(model, poses, closed)
        misfit = jax.vmap(lambda p, v, c: curve_misfit(p, v, c, closed))(pixels, visible, frame_curves)
        to_data = jnp.linalg.norm(misfit.model_to_data, axis=-1)
        to_model = jnp.linalg.norm(misfit.data_to_model, axis=-1)

        if closed:  # (an outline does not cut the corners a skeleton does; it may be grown or shrunk alike)
            both = jnp.concatenate([jnp.where(misfit.model_counted, to_data, jnp.nan),
                                    jnp.where(misfit.data_counted, to_model, jnp.nan)], axis=-1)
            bias = jnp.nan_to_num(jnp.nanmedian(both, axis=-1))
            tolerance = (UNEXPLAINED_PX + jnp.minimum(bias, UNEXPLAINED_PX))[:, None]
        else:
            tolerance = jnp.maximum(UNEXPLAINED_PX, UNEXPLAINED_WIDTH * frame_curves.width_px)[:, None]

        def share(distance, counted):
            return jnp.sum(counted & (distance > tolerance), axis=-1) / jnp.maximum(jnp.sum(counted, -1), 1)

        # A view whose curve no visible part of the shape reaches is wholly unexplained.
        lost = jnp.any(frame_curves.segments, axis=-1) & ~jnp.any(misfit.data_counted, axis=-1)
        squares = jnp.sum(jnp.where(misfit.model_counted, to_data**2, 0.0)) + jnp.sum(
            jnp.where(misfit.data_counted, to_model**2, 0.0))
        count = jnp.sum(misfit.model_counted) + jnp.sum(misfit.data_counted)
        return (share(to_data, misfit.model_counted), jnp.where(lost, 1.0, share(to_model, misfit.data_counted)),
                jnp.sqrt(squares / jnp.maximum(count, 1)), count, poses[-1])

    return jax.vmap(one)(coefficients, curves, base_pose)


def view_curves(dataset: Any, *, outlines: bool = False, progress: bool = False) -> list[list[ViewCurve]]:
    """Per frame, per camera, the centre line of its mask (else of the arm segmented from its image), and with
    ``outlines`` its outline.

    A mask or image whose size is not its camera's is refused (``InputError`` naming the file, the frame and the
    key) before anything is solved; an unreadable file, an empty mask or an arm not found leaves that view
    without a curve, with a note, and the other views and frames go on.
    """
    found = []
    for frame in tqdm(range(dataset.num_frames), desc="centre lines", unit="frame", disable=not progress):
        found.append([_view_curve(dataset, view, frame, outlines) for view in dataset.views])
    return found


def curve_reports(dataset: Any, curves: list[list[ViewCurve]]) -> list[dict | None]:
    """Per frame, what its views' masks said (the results file's ``extraction``): ``{"note": "cam0: ...; ..."}``
    where some view has a note, else None."""
    reports = []
    for row in curves:
        notes = [f"{view.id}: {curve.note}" for view, curve in zip(dataset.views, row, strict=True) if curve.note]
        reports.append({"note": "; ".join(notes)} if notes else None)
    return reports


def _view_curve(dataset: Any, view, frame: int, outlines: bool) -> ViewCurve:
    """One view's :class:`ViewCurve` in one frame."""
    mask_path, image_path = view.masks[frame], view.images[frame]
    path = mask_path if mask_path is not None else image_path
    if path is None:
        return ViewCurve(None, False, "")
    picture = read_image(path, grey=True)
    if picture is None:
        return ViewCurve(None, False, f"cannot read {path}")
    if picture.shape != (view.camera.height, view.camera.width):
        raise InputError(f"{path.name} is {picture.shape[1]} x {picture.shape[0]}, the camera "
                         f"{view.id!r} is {view.camera.width} x {view.camera.height}", file=str(path),
                         frame=dataset.frame_ids[frame], key="mask" if path == mask_path else "image")
    return picture_curve(picture, mask_path is not None, view.camera, view.base_pose, outlines)


def picture_curve(picture: np.ndarray, is_mask: bool, camera: Any, base_pose: Any, outlines: bool = False
                  ) -> ViewCurve:
    """One view's :class:`ViewCurve` from its ``picture`` ``(H, W)`` uint8: a mask (``is_mask``: non-zero = arm)
    or a grey image (the arm segmented from it), seen by ``camera`` (one camera) from the base at ``base_pose``
    ``(4, 4)`` (or None); with ``outlines``, the region's outline too."""
    base_px = None
    if base_pose is not None:
        base_px = np.asarray(camera.project(np.asarray(base_pose)[:3, 3]), np.float64)
    others = 0
    if is_mask:
        binary = (picture > 0).astype(np.uint8)
        region = largest_or_nearest_region(binary, base_px, MIN_REGION_PX)
        contours, _ = cv2.findContours(binary, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        others = sum(cv2.contourArea(c) >= MIN_REGION_PX for c in contours) - 1
    else:
        region = segment_arm(picture, base_px, MIN_REGION_PX)
    if region is None:
        return ViewCurve(None, False, "the mask is empty" if is_mask else "arm not found")
    line = centre_line(region, base_px, CURVE_POINTS)
    if line is None:
        return ViewCurve(None, False, "no centre line", outline=region_outline(region) if outlines else None)
    notes = []
    if others > 0:
        chosen = "nearest the base" if base_px is not None else "largest"
        notes.append(f"{others + 1} regions in the mask: the one {chosen} is fitted")
    if line.on_border[1]:
        notes.append("the arm leaves the image: the part in view is fitted")
    if line.end_points > 2:
        notes.append(f"the centre line branches ({line.end_points} ends): its longest path is fitted")
    return ViewCurve(line.points, bool(line.on_border[1]), "; ".join(notes), line.width_px,
                     region_outline(region) if outlines else None)


def _view_rays(camera, view: int, pixels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Camera ``view`` of ``camera`` (a Rig, or one camera for view 0): pixels ``(K, 2)`` -> the rays' origin
    ``(3,)`` and unit directions ``(K, 3)`` in the first camera's frame."""
    if isinstance(camera, Rig):
        one, transform = camera.cameras[view], np.asarray(camera.from_first[view])
    else:
        one, transform = camera, np.eye(4)
    rotation = transform[:3, :3]
    return -rotation.T @ transform[:3, 3], np.asarray(one.unproject(jnp.asarray(pixels))) @ rotation


def triangulated(camera: Rig, first: np.ndarray, second: np.ndarray, views: tuple[int, int] = (0, 1)
                 ) -> np.ndarray:
    """A 3-D curve ``(P, 3)`` (first camera's frame), base end first, from two views' ordered centre lines
    ``(K1, 2)`` and ``(K2, 2)``: matched by a monotonic path through their rays' distances (dynamic
    programming), each pair triangulated at the midpoint of the rays' closest approach."""
    o1, d1 = _view_rays(camera, views[0], first)
    o2, d2 = _view_rays(camera, views[1], second)
    normal = np.cross(d1[:, None], d2[None])  # (K1, K2, 3)
    gap = np.abs(normal @ (o2 - o1)) / np.maximum(np.linalg.norm(normal, axis=-1), 1e-12)
    path = _monotonic_path(np.nan_to_num(gap, nan=1e9, posinf=1e9))
    d1, d2 = d1[path[:, 0]], d2[path[:, 1]]
    # Closest points o1 + t1 d1 and o2 + t2 d2 (unit directions): t1 - c t2 = d1.w, c t1 - t2 = d2.w.
    w, c = o2 - o1, np.einsum("kc,kc->k", d1, d2)
    det = np.where(np.abs(c**2 - 1.0) > 1e-12, c**2 - 1.0, -1e-12)
    t1 = (c * (d2 @ w) - d1 @ w) / det
    t2 = ((d2 @ w) - c * (d1 @ w)) / det
    ahead = (t1 > 0.0) & (t2 > 0.0) & np.isfinite(t1) & np.isfinite(t2)  # (in front of both cameras)
    return 0.5 * ((o1 + t1[ahead, None] * d1[ahead]) + (o2 + t2[ahead, None] * d2[ahead]))


def _monotonic_path(cost: np.ndarray) -> np.ndarray:
    """The cheapest path ``(P, 2)`` of index pairs from ``(0, 0)`` to ``(K1 - 1, K2 - 1)`` through ``cost
    (K1, K2)``, each step advancing one index or both; a step advancing both counts its cell twice (symmetric
    dynamic time warping), so that every path weighs ``K1 + K2`` cells and a shortcut is not cheaper for being
    short."""
    rows, cols = cost.shape
    total = np.full((rows + 1, cols + 1), np.inf)
    total[0, 0] = 0.0
    move = np.zeros((rows, cols), dtype=np.int8)  # 0: both, 1: the first index, 2: the second
    for r in range(rows):
        up, here = total[r], total[r + 1]
        diagonal = up[:-1] + 2.0 * cost[r] if r else np.r_[2.0 * cost[0, 0], np.full(cols - 1, np.inf)]
        vertical = up[1:] + cost[r]
        best = np.minimum(diagonal, vertical)
        choice = np.where(diagonal <= vertical, 0, 1)
        for c in range(cols):  # (the second index's moves run along the row)
            left = here[c] + cost[r, c] if c else np.inf
            if left < best[c]:
                best[c], choice[c] = left, 2
            here[c + 1] = best[c]
        move[r] = choice
    path, r, c = [], rows - 1, cols - 1
    while True:
        path.append((r, c))
        if r == 0 and c == 0:
            break
        step = move[r, c]
        r, c = (r - 1, c - 1) if step == 0 else (r - 1, c) if step == 1 else (r, c - 1)
    return np.array(path[::-1])


def transported_strains(points: np.ndarray, base_pose: np.ndarray, length_mm: float, samples: int
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The strains of a 3-D curve ``points (P, 3)`` (first camera's frame, base end first) by parallel transport from
    the base's frame: the curve (in the base's frame, the base's origin put first) resampled at ``samples`` arc
    lengths ``h`` apart, and at each joint the rotation between successive tangents over ``h``, in the body frame
    carried along (no twist). Returns the arc lengths ``(S,)``, strains ``(S, 3)`` (1/mm) and the resampled points
    ``(S, 3)`` (NaN beyond the curve's length)."""
    rotation, origin = base_pose[:3, :3], base_pose[:3, 3]
    local = (points - origin) @ rotation
    if np.linalg.norm(local[0]) > 1e-9:
        local = np.vstack([np.zeros(3), local])
    steps = np.linalg.norm(np.diff(local, axis=0), axis=1)
    local = local[np.concatenate([[True], steps > 1e-9])]
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(local, axis=0), axis=1))])
    s = np.linspace(0.0, length_mm, samples)
    reached = s <= arc[-1]
    resampled = np.stack([np.interp(s, arc, local[:, k]) for k in range(3)], axis=1)
    spacing = s[1] - s[0]
    strains = np.zeros((samples, 3))
    frame, tangent = np.eye(3), np.array([1.0, 0.0, 0.0])
    for k in range(1, samples):
        if not reached[k]:
            break
        step = resampled[k] - resampled[k - 1]
        if np.linalg.norm(step) < 1e-12:
            continue
        following = step / np.linalg.norm(step)
        axis = np.cross(tangent, following)
        angle = np.arctan2(np.linalg.norm(axis), np.dot(tangent, following))
        if np.linalg.norm(axis) > 1e-12:
            world = axis / np.linalg.norm(axis) * angle
            # (the first chord's direction is the tangent half a spacing in, not one spacing)
            strains[k - 1] = frame.T @ world / (spacing if k > 1 else 0.5 * spacing)
            frame = _rotation(world) @ frame
        tangent = following
    points_out = np.where(reached[:, None], resampled @ rotation.T + origin, np.nan)
    return s, strains, points_out


def _rotation(vector: np.ndarray) -> np.ndarray:
    """The rotation matrix of a rotation vector (Rodrigues)."""
    angle = np.linalg.norm(vector)
    if angle < 1e-15:
        return np.eye(3)
    k = vector / angle
    hat = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * hat + (1.0 - np.cos(angle)) * hat @ hat


def projected_coefficients(target: Basis, s: np.ndarray, strains: np.ndarray, known: np.ndarray) -> np.ndarray:
    """Least-squares coefficients ``(..., n)`` of ``target`` for strains ``(..., S, 3)`` at arc lengths ``s (S,)``
    over the piece each sample starts (a strain of ``transported_strains`` holds from its joint to the next), on
    the pieces whose both ends the curve reaches (``known (S,)`` the samples it reaches); one design matrix for
    every leading index."""
    pieces = known & np.roll(known, -1)
    pieces[-1] = False
    if not pieces.any():
        return np.zeros(strains.shape[:-2] + (target.num_coefficients,))
    middle = np.minimum(s + 0.5 * (s[1] - s[0]), target.length_mm)[pieces]
    phi = np.asarray(target.matrix(jnp.asarray(middle)))  # (S', 3, n)
    design = phi.reshape(-1, phi.shape[-1])
    values = strains[..., pieces, :].reshape(strains.shape[:-2] + (-1,))
    ridge = 1e-9 * np.trace(design.T @ design) / design.shape[1]
    return np.linalg.solve(design.T @ design + ridge * np.eye(design.shape[1]), design.T @ values[..., None])[..., 0]


def checked_for_masks(dataset: Any, config: ReconstructConfig, *, settings: bool = True) -> Any:
    """The camera (a :class:`Rig` for several) that :func:`reconstruct_from_masks` fits ``dataset`` through,
    after refusing (``InputError``) what it cannot use, before any mask is read: an unknown base pose, and (with
    ``settings``) settings it does not solve with (a robust loss, float32)."""
    for name, default in (("loss", "linear"), ("dtype", "float64")):
        if settings and getattr(config, name) != default:
            raise InputError(f"cost {config.cost!r} from masks is solved with {name} {default!r}, not "
                             f"{getattr(config, name)!r}", key=name)
    if dataset.base_pose is None:
        raise InputError(f"cost {config.cost!r} from masks needs the base pose (calibrate it first: softshape "
                         f"calibrate)",
                         file=str(dataset.file), key="base_pose")
    return dataset_rig(dataset) if dataset.camera_id is not None else dataset.camera


class CurveFit(NamedTuple):
    """What fits a rig's masks (numpy and static parts, fixed per rig and basis): the ``model`` (its backbone at
    ``MASK_SAMPLES`` arc lengths, every camera), the strain prior's rows ``(n, n)``, the ``camera`` (a
    :class:`Rig` for several) and whether outlines (``closed``, ``cost="contour"``) or centre lines are fitted."""

    model: Any
    prior: np.ndarray
    camera: Any
    closed: bool


def curve_fit(dataset: Any, basis_: str | Basis, config: ReconstructConfig, *, checked: bool = True) -> CurveFit:
    """The :class:`CurveFit` of ``dataset``'s rig (arm, camera(s), base pose; its frames are not read) for
    ``basis_`` (a name or :class:`Basis`), after :func:`checked_for_masks` refuses what it cannot use (without
    ``checked``, the settings it does not solve with are let pass: for judging fits only)."""
    camera = checked_for_masks(dataset, config, settings=checked)
    arm = dataset.arm
    target = basis_ if isinstance(basis_, Basis) else basis(basis_, arm)
    s = np.linspace(0.0, arm.length_mm, MASK_SAMPLES)
    model = make_model(arm, target, camera, s, integrator=config.integrator, steps=config.steps)
    prior = np.sqrt(config.strain_prior) * np.asarray(strain_prior_factor(target))
    return CurveFit(model, prior, camera, config.cost == "contour")


def curve_frames(fit: CurveFit, curves: list[list[ViewCurve]]) -> Curve:
    """Every frame's views' curves ``curves`` as one :class:`Curve` ``(F, V, ...)``: the outlines resampled to
    ``OUTLINE_POINTS`` (``fit.closed``), else the centre lines to ``CURVE_POINTS``."""
    if fit.closed:
        return _stacked([[outline_curve(*(c.outline or (None, None)), OUTLINE_POINTS, c.width_px) for c in row]
                         for row in curves])
    return _stacked([[curve_from_points(c.points, c.tip_on_border, CURVE_POINTS, c.width_px) for c in row]
                     for row in curves])


def reconstruct_from_masks(dataset: Any, basis_: str | Basis, config: ReconstructConfig,
                           curves: list[list[ViewCurve]] | None = None) -> Result:
    """Reconstruct every frame of ``dataset`` from its masks' centre lines, or (``config.cost == "contour"``)
    their outlines (see the module docstring).

    Args:
        dataset: a :class:`~softshape_jax.io.Dataset` with masks (or images) in one camera or several.
        basis_: a basis name or :class:`Basis`.
        config: the settings (``cost``, ``strain_prior``, ``max_iterations``, solver tolerances).
        curves: every frame's :func:`view_curves` (default: found here; with outlines for the contour).
    """
    fit = curve_fit(dataset, basis_, config)
    if curves is None:
        curves = view_curves(dataset, outlines=fit.closed, progress=config.progress)
    base_poses = np.broadcast_to(np.asarray(dataset.base_pose, np.float64), (dataset.num_frames, 4, 4))
    return Result.from_summary(fit_curves(fit, curves, base_poses, config)[0], base_poses, fit.model)


def fit_curves(fit: CurveFit, curves: list[list[ViewCurve]], base_poses: np.ndarray, config: ReconstructConfig,
               also: np.ndarray | None = None) -> tuple[FrameSummary, np.ndarray]:
    """Every frame's views' ``curves`` fitted from the seeds of the module docstring (triangulated, constant
    strains, mirror images as rivals), and from ``also (F, n)`` where given (a tracker's previous solution, the
    last seed), from the base at ``base_poses (F, 4, 4)`` (the first camera's frame); returns the frames'
    summaries ``(F, ...)`` (numpy), the mirror rivals' spread in the tip's covariance, and whether each frame's
    chosen solution came from ``also`` ``(F,)``."""
    model, camera, closed = fit.model, fit.camera, fit.closed
    count = len(curves)
    frames = curve_frames(fit, curves)
    options = config.solver_options()
    pairs = np.array([sum(c.points is not None for c in row) >= 2 for row in curves])
    if pairs.all():
        x0 = _triangulated_seeds(camera, curves, model, fit.prior, base_poses, options)[:, None]
    else:
        x0 = _grid_seeds(model.arm, model.basis, camera, curves, base_poses)
        if pairs.any():  # (frames that two views see: their triangulated seed first, the grid's beside it)
            x0[pairs, 0] = _triangulated_seeds(camera, curves, model, fit.prior, base_poses, options)[pairs]
    if also is not None:
        x0 = np.concatenate([x0, np.asarray(also, x0.dtype)[:, None]], axis=1)

    solution = _solved_from(fit, frames, base_poses, x0, config, config.max_iterations)
    cost, chosen = _cheapest(solution)
    best_solution = jax.tree_util.tree_map(lambda x: x[np.arange(count), chosen], solution)
    if not isinstance(camera, Rig):  # (one view: the chosen solution's mirror images in depth are rivals too)
        solution = _with_mirrors(fit, frames, base_poses, solution, best_solution.x, config)
        cost, _ = _cheapest(solution)
    summary = _summary(model, best_solution, frames, base_poses, config, closed)
    spread = _ambiguity(solution.outputs, cost, chosen)
    from_also = np.full(count, False) if also is None else chosen == x0.shape[1] - 1
    return summary._replace(tip_covariance=summary.tip_covariance + spread), from_also


def refit_curves(fit: CurveFit, frames: Curve, base_poses: np.ndarray, x0: np.ndarray, config: ReconstructConfig,
                 max_iterations: int) -> FrameSummary:
    """Every frame's curves ``frames`` (:func:`curve_frames`) solved from one start each, ``x0 (F, n)`` (a tracker's
    warm start), at most ``max_iterations``; their summaries ``(F, ...)`` as :func:`fit_curves` judges them,
    without rivals (for several cameras, which leave no mirror image in depth)."""
    solution = _solved_from(fit, frames, base_poses, np.asarray(x0)[:, None], config, max_iterations)
    best = jax.tree_util.tree_map(lambda x: x[:, 0], solution)
    return _summary(fit.model, best, frames, base_poses, config, fit.closed)


def covered_or_refitted(fit: CurveFit, curves: list[list[ViewCurve]], base_poses: np.ndarray,
                        summary: FrameSummary, config: ReconstructConfig, refit: bool = True
                        ) -> tuple[FrameSummary, np.ndarray]:
    """One camera's ``cost="contour"`` fitted on the outline objective (``summary (F, ...)``, numpy), judged by its
    masks' outlines ``curves`` (``fit.closed``).

    That objective matches the model's outline points to the mask's outline, one way only: a shape that explains
    part of the mask and runs off in depth is a minimum of it. So a converged frame whose fit leaves more than
    ``UNEXPLAINED_SHARE`` of the mask's outline farther than the unexplained tolerance from its projected outline
    (the data-to-model direction) has status ``OUTLINE_UNEXPLAINED``; such a frame, and any other that objective
    leaves unconverged, is fitted both ways from the masks' seeds (:func:`fit_curves`) and takes that fit where it
    is converged; a frame it keeps has its mirror images' spread in the tip's covariance (:func:`mirror_spread`).
    The other direction is not judged: the arm's part behind its mount, which that objective trims,
    has no outline to meet (measured on the real frame: 8 % of the model's outline, 3 % of the mask's). Refitting
    (``refit``) needs the linear loss in float64 (:func:`refits_masks`); with other settings the frame is only
    flagged. Returns the judged summaries and which frames took the refit ``(F,)``.
    """
    status = np.asarray(summary.status)
    frames = curve_frames(fit, curves)
    _, to_model, *_ = _misfits(fit.model, frames, jnp.asarray(base_poses),
                               jnp.asarray(np.nan_to_num(np.asarray(summary.coefficients, np.float64))), closed=True)
    uncovered = converged(status) & np.any(np.asarray(to_model) > UNEXPLAINED_SHARE, axis=1)
    summary = summary._replace(status=np.where(uncovered, Status.OUTLINE_UNEXPLAINED, status))
    pictured = np.array([any(c.outline is not None for c in row) for row in curves])
    again = np.flatnonzero(pictured & ~converged(np.asarray(summary.status)))
    took = np.zeros(len(curves), dtype=bool)
    if not (refit and refits_masks(config)):
        return summary, took
    kept = np.flatnonzero(pictured & converged(np.asarray(summary.status)))
    if kept.size:  # (a kept fit's mirror images in depth, fitted both ways, are its rivals, as fit_curves weighs)
        spread = mirror_spread(fit, jax.tree_util.tree_map(lambda x: np.asarray(x)[kept], frames), base_poses[kept],
                               np.asarray(summary.coefficients, np.float64)[kept],
                               np.asarray(summary.tip_pose, np.float64)[kept, :3, 3], config)
        covariance = np.array(summary.tip_covariance)
        covariance[kept] += spread
        summary = summary._replace(tip_covariance=covariance)
    if again.size == 0:
        return summary, took
    refitted, _ = fit_curves(fit, [curves[k] for k in again], base_poses[again], config)
    good = converged(np.asarray(refitted.status))
    took[again[good]] = True
    chosen = jax.tree_util.tree_map(lambda x: np.asarray(x)[good], refitted)
    return with_rows(summary, again[good], chosen), took


def mirror_spread(fit: CurveFit, frames: Curve, base_poses: np.ndarray, coefficients: np.ndarray, tips: np.ndarray,
                  config: ReconstructConfig) -> np.ndarray:
    """The tip's spread ``(F, 3, 3)`` over one camera's rivals of fits found on another objective: each fit
    ``coefficients (F, n)`` (its tip ``tips (F, 3)``) solved both ways from itself (a cost to compare) and from its
    mirror images in depth (:func:`_mirrored_seeds`), the rivals those within ``AMBIGUOUS_COST_RATIO`` of its
    cost (:func:`_ambiguity`)."""
    own = _solved_from(fit, frames, base_poses, coefficients[:, None], config, config.max_iterations)
    solution = _with_mirrors(fit, frames, base_poses, own, coefficients, config)
    outputs = np.array(solution.outputs)
    outputs[:, 0] = tips  # (the fit's own tip, not its two-sided refinement's)
    return _ambiguity(outputs, _cheapest(solution)[0], np.zeros(len(tips), int))


def _with_mirrors(fit: CurveFit, frames: Curve, base_poses: np.ndarray, solution: Any, coefficients: np.ndarray,
                  config: ReconstructConfig) -> Any:
    """``solution`` ``(F, S, ...)`` with the solutions from ``coefficients (F, n)``'s mirror images in depth
    (:func:`_mirrored_seeds`) after its own: ``(F, S + 1 + K, ...)``."""
    mirrors = _solved_from(fit, frames, base_poses, _mirrored_seeds(fit.model, coefficients, base_poses), config,
                           config.max_iterations)
    return jax.tree_util.tree_map(lambda a, b: np.concatenate([a, b], axis=1), solution, mirrors)


def refits_masks(config: ReconstructConfig) -> bool:
    """Whether ``config`` solves the masks' two-sided fit (:func:`checked_for_masks`: the linear loss, float64)."""
    return (config.loss, config.dtype) == ("linear", "float64")


def _solved_from(fit: CurveFit, frames: Curve, base_poses: np.ndarray, x0: np.ndarray, config: ReconstructConfig,
                 max_iterations: int) -> Any:
    """Every frame's curves ``frames`` ``(F, ...)`` solved from each of its starts ``x0 (F, S, n)``: the solutions'
    leaves ``(F, S, ...)`` (numpy)."""
    count, starts = x0.shape[:2]

    def repeat(tree):
        return jax.tree_util.tree_map(lambda x: np.repeat(np.asarray(x), starts, axis=0), tree)

    solution = _solve(fit.model, jnp.asarray(fit.prior), repeat(frames), repeat(base_poses),
                      jnp.asarray(x0.reshape(-1, x0.shape[-1])), config.solver_options(), jnp.asarray(max_iterations),
                      closed=fit.closed)
    return jax.tree_util.tree_map(lambda x: np.asarray(x).reshape(count, starts, *np.shape(x)[1:]), solution)


def _cheapest(solution: Any) -> tuple[np.ndarray, np.ndarray]:
    """The solutions' costs ``(F, S)`` (inf where not finite) and each frame's cheapest ``(F,)``."""
    cost = np.where(np.isfinite(solution.cost), solution.cost, np.inf)
    return cost, np.argmin(cost, axis=1)


def _ambiguity(tips: np.ndarray, cost: np.ndarray, chosen: np.ndarray) -> np.ndarray:
    """The tip's spread ``(F, 3, 3)`` over the other seeds' solutions ``tips (F, S, 3)`` that fit nearly as well
    (cost within ``AMBIGUOUS_COST_RATIO`` of the chosen one's): the mean of ``d d^T`` over those solutions' tip
    offsets ``d`` from the chosen tip, the chosen one (``d = 0``) included. One view leaves discrete ambiguities
    (a shape and its mirror in depth) that no local covariance sees; a frame whose seeds all agree gains nothing."""
    best_cost = np.take_along_axis(cost, chosen[:, None], axis=1)
    rival = (cost <= AMBIGUOUS_COST_RATIO * best_cost) & np.isfinite(cost)
    offsets = np.where(rival[..., None], tips - np.take_along_axis(tips, chosen[:, None, None], axis=1), 0.0)
    return np.einsum("fsa,fsb->fab", offsets, offsets) / np.maximum(rival.sum(axis=1), 1)[:, None, None]


def _stacked(rows: list[list[Curve]]) -> Curve:
    """Per frame per view curves -> one :class:`Curve` with ``(F, V, ...)`` leaves."""
    per_frame = [jax.tree_util.tree_map(lambda *leaves: np.stack(leaves), *row) for row in rows]
    return jax.tree_util.tree_map(lambda *leaves: np.stack(leaves), *per_frame)


def _mirrored_seeds(model, coefficients: np.ndarray, base_poses: np.ndarray) -> np.ndarray:
    """Per frame, its shape ``coefficients (F, n)`` mirrored in depth from the base and from each of the basis's
    knots on: ``(F, 1 + K, n)``.

    One camera barely sees depth: a shape and the same shape with its part beyond ``s_k`` reflected through the
    plane that holds the arm's tangent there and is square to the viewing ray project nearly alike. Reflecting
    through the plane of unit normal ``m`` (body frame at ``s_k``, square to the tangent) turns the strains beyond
    it into ``kappa' = -(I - 2 m m^T) kappa``, which is projected onto the basis (:func:`projected_coefficients`).
    """
    basis_, arm = model.basis, model.arm
    s = np.linspace(0.0, arm.length_mm, MIRROR_SAMPLES)
    starts = np.array([0.0, *basis_.knots_mm])
    strains = np.asarray(jax.vmap(lambda a: basis_.strain(jnp.asarray(s), a))(jnp.asarray(coefficients)))
    poses = np.asarray(jax.vmap(lambda a, pose: poses_single(model, a, pose))(jnp.asarray(coefficients),
                                                                              jnp.asarray(base_poses)))
    at = np.abs(np.asarray(model.s_mm)[None, :] - starts[:, None]).argmin(axis=1)  # the query nearest each start
    at_starts = poses[:, at]  # (F, K, 4, 4)
    rotations, positions = at_starts[..., :3, :3], at_starts[..., :3, 3]
    rays = positions / np.maximum(np.linalg.norm(positions, axis=-1, keepdims=True), 1e-12)
    normals = np.einsum("fkji,fkj->fki", rotations, rays)  # the viewing ray in the body frame at each start
    normals[..., 0] = 0.0  # (square to the tangent)
    normals /= np.maximum(np.linalg.norm(normals, axis=-1, keepdims=True), 1e-12)
    along = np.einsum("fsa,fka->fks", strains, normals)[..., None] * normals[:, :, None, :]  # (F, K, S, 3)
    beyond = (s[None, :] >= starts[:, None])[None, :, :, None]
    mirrored = np.where(beyond, -(strains[:, None] - 2.0 * along), strains[:, None])
    return projected_coefficients(basis_, s, mirrored, np.ones(s.shape, dtype=bool))


def _grid_seeds(arm, target: Basis, camera, curves: list[list[ViewCurve]], base_poses: np.ndarray) -> np.ndarray:
    """Per frame, the ``GRID_SEEDS`` constant strains of the search grid (``constant_strain_grid``) cheapest by
    the two-sided cost on coarse curves, lifted into ``target``: ``(F, GRID_SEEDS, n)``."""
    coarse = _stacked([[curve_from_points(c.points,
                                          c.tip_on_border, GRID_CURVE_POINTS) for c in row] for row in curves])
    constant = basis("pwc1", arm)
    model = make_model(arm, constant, camera, np.linspace(0.0, arm.length_mm, GRID_SAMPLES))
    grid = constant_strain_grid(arm)
    costs = np.asarray(_grid_costs(model, jnp.asarray(grid), coarse, jnp.asarray(base_poses)))
    best = np.argsort(costs, axis=1)[:, :GRID_SEEDS]
    return grid[best] @ np.asarray(lift_matrix(constant, target)).T


def _triangulated_seeds(camera: Rig, curves: list[list[ViewCurve]], model, prior: np.ndarray,
                        base_poses: np.ndarray, options: SolverOptions) -> np.ndarray:
    """Per frame, coefficients ``(F, n)`` fitted to the triangulated centre line of the first two views that have
    one (zeros where fewer do)."""
    count, n = len(curves), model.basis.num_coefficients
    points = np.zeros((count, MASK_SAMPLES, 3))
    known = np.zeros((count, MASK_SAMPLES), dtype=bool)
    start = np.zeros((count, n))
    for frame, row in enumerate(curves):
        seen = [v for v, c in enumerate(row) if c.points is not None][:2]
        if len(seen) < 2:
            continue
        curve = triangulated(camera, row[seen[0]].points, row[seen[1]].points, tuple(seen))
        if len(curve) < 3:
            continue
        s, strains, resampled = transported_strains(curve, base_poses[frame], model.arm.length_mm, MASK_SAMPLES)
        known[frame] = np.isfinite(resampled[:, 0])
        start[frame] = projected_coefficients(model.basis, s, strains, known[frame])
        points[frame] = np.nan_to_num(resampled)
    fitted = _solve_points(model, jnp.asarray(prior), points, known, base_poses, jnp.asarray(start), options,
                           jnp.asarray(50))
    return np.where(known.any(axis=1)[:, None], np.asarray(fitted.x), 0.0)


def _curve_covariance(gauss_newton: np.ndarray, tip_jacobian: np.ndarray, frames: Curve, rms: np.ndarray,
                      closed: bool) -> tuple[np.ndarray, np.ndarray]:
    """The coefficients' covariance ``(F, n, n)`` and the tip's ``(F, 3, 3)`` (mm^2) for a centre line (or
    ``closed`` outline) known to ``sigma`` per independent stretch.

    A detected curve's points are not independent: a band's skeleton (or a mask's edge) errs alike over about the
    band's width, so each view counts ``length / width`` independent points (its polyline's length over the
    band's width), and each knows its place to ``sigma = max(RMS, SKELETON_SIGMA x width)`` for a centre line (the
    skeleton's bias where the band turns, which the residuals of a good fit do not show), ``max(RMS,
    OUTLINE_SIGMA_PX)`` for an outline. The Gauss-Newton matrix ``A`` of the weighted residuals carries
    ``2 CURVE_WEIGHT`` per view, so ``Sigma_a = sigma^2 (2 V CURVE_WEIGHT / N_eff) A^+``.
    """
    points = np.asarray(frames.points)
    segments = np.asarray(frames.segments)
    steps = np.linalg.norm(np.roll(points, -1, axis=2) - points, axis=-1) * segments
    width = np.maximum(np.asarray(frames.width_px), 1.0)
    seen = segments.any(axis=-1)
    independent = np.maximum(np.sum(np.where(seen, steps.sum(axis=-1) / width, 0.0), axis=1), 1.0)
    weight = 2.0 * CURVE_WEIGHT * np.maximum(seen.sum(axis=1), 1)
    mean_width = np.sum(np.where(seen, width, 0.0), axis=1) / np.maximum(seen.sum(axis=1), 1)
    floor = np.full_like(mean_width, OUTLINE_SIGMA_PX) if closed else SKELETON_SIGMA * mean_width
    sigma_sq = np.maximum(np.nan_to_num(rms) ** 2, floor**2)
    scale = sigma_sq * weight / independent
    coefficient_cov = scale[:, None, None] * np.linalg.pinv(gauss_newton)
    return coefficient_cov, np.einsum("fai,fij,fbj->fab", tip_jacobian, coefficient_cov, tip_jacobian)


def _summary(model, solution, frames: Curve, base_poses: np.ndarray, config: ReconstructConfig, closed: bool
             ) -> FrameSummary:
    """Per frame: tip pose, RMS over both directions, the Gauss-Newton tip covariance, and the status (with the
    unexplained-curve rule)."""
    a = np.asarray(solution.x)
    to_data, to_model, rms, count, tip_poses = map(np.asarray, _misfits(model, frames, jnp.asarray(base_poses),
                                                                        jnp.asarray(a), closed=closed))
    jac, tip_jac = np.asarray(solution.jacobian), np.asarray(solution.outputs_jacobian)
    n = a.shape[1]
    gauss_newton = np.einsum("fmi,fmj->fij", jac, jac)
    coefficient_cov, tip_cov = _curve_covariance(gauss_newton, tip_jac, frames, rms, closed)
    status = np.asarray(solution.status).copy()
    unexplained = np.any((to_data > UNEXPLAINED_SHARE) | (to_model > UNEXPLAINED_SHARE), axis=1)
    none_seen = count < n
    status = np.where(none_seen, Status.UNDERDETERMINED, status)
    status = np.where(converged(status) & unexplained, Status.OUTLINE_UNEXPLAINED, status)
    status = np.where(converged(status) & (rms > config.max_rms_px), Status.HIGH_RESIDUAL, status)
    nan = lambda x: np.where(none_seen.reshape((-1,) + (1,) * (x.ndim - 1)), np.nan, x)  # noqa: E731
    return FrameSummary(coefficients=nan(a), tip_pose=nan(tip_poses), cost=2.0 * np.asarray(solution.cost),
                        rms_px=nan(rms), iterations=np.asarray(solution.iterations), status=status,
                        tip_covariance=nan(tip_cov), coefficient_covariance=nan(coefficient_cov),
                        prior_determined=np.zeros(a.shape[0], dtype=bool))

