"""Calibration of what the experiment leaves unknown: the base pose and an external tracker's frames.

Base pose ``X0`` (seed Sec. IV-B). The paper fits ``X0`` to the base edges alone (its eq. for ``X0-hat``), but
two edge points of one circle cannot fix six degrees of freedom: they leave the roll about the tangent and the
tangent's tilt nearly free. So the package

1. starts from the geometry of the edges (the rays' centre and angular width give each cross-section's
   position; the base's position and the straightest frames' tip positions give the tangent);
2. refines the base position with the paper's base-only fit over all frames;
3. picks the roll about the tangent by reconstructing every frame at a few rolls and keeping the cheapest,
   then resolves the half-turn that no image can tell apart by making the mean bending strain positive;
4. refines ``X0`` jointly with every frame's coefficients on the whole image set, the problem that does
   determine all six degrees of freedom.

Tracker (seed Sec. IV-C): the tracker reports ``X_sen^mag`` (sensor in its source frame); the tip is
``X_tip = X_mag^cam X_sen^mag X_tip^sen``. ``X_mag^cam`` has 6 degrees of freedom, ``X_tip^sen`` 3 (translations
along body x and z, rotation about body x) as in the paper. They start from a closed-form rotation average and
a linear solve against the reconstructed tips, then minimise the reprojection of the transformed readings'
tip edges over all frames (the seed's eq. for the magnetic transforms), with the package's solver. The edges
cannot see the sensor's roll about the tip's axis (a tube looks the same rolled), so that one angle comes from
the reconstructed tip orientations instead (:func:`sensor_roll`).

Every fit is one least-squares problem solved by :func:`levenberg_marquardt`; X0 updates are right
perturbations ``X0 exp(xi)``.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from .._cache import jit
from .._errors import InputError
from ..camera import Rig, rig_from_base_poses
from ..geometry import se3_exp
from ..model import Basis, poses_single, silhouette
from ..model import basis as make_basis
from ..reconstruction import (
    ReconstructConfig,
    Result,
    check_contour_cost,
    lift_matrix,
    make_problem,
    objective_residual,
    reconstruct,
    with_extraction,
)
from ..solve import levenberg_marquardt

ROLL_CANDIDATES = 12
ROLL_BASIS = "pwc6"
ROLL_STRAIN_PRIOR = 0.1
"""Shape model of :func:`sensor_roll`. The tip roll is the integrated twist, and the distal twist is seen only
weakly, so the default prior (1 px^2 per rad^2) shrinks it: the sensor roll came out 6-13 deg low on simulated
BR2 sets, with poly3 another 2-6 deg from the basis. pwc6 with a tenth of the prior: within 0.8 deg."""
TRACKER_POSITION_MM = 1.0
TRACKER_DIRECTION_RAD = float(np.radians(0.5))
"""Tracker noise the roll fit assumes (the seed's Polhemus: about 1 mm; orientation about half a degree)."""


@dataclasses.dataclass(frozen=True)
class Calibration:
    """What :func:`calibrate` found.

    Attributes:
        base_pose: ``(4, 4)`` camera-from-base ``X0``.
        base_rms_px: reprojection RMS (px) of every frame reconstructed with the calibration's shape model at
            ``base_pose`` (the RMS over frames of each frame's ``rms_px``).
        X_mag_cam: ``(4, 4)`` camera-from-tracker-source, or None without tracker data.
        X_tip_sen: ``(4, 4)`` sensor-from-tip, or None.
        tracker_rms_px: reprojection RMS of the transformed readings' tip edges, or None.
        base_pose_estimated: True when ``base_pose`` was estimated from the frames, False when the dataset's own
            was kept (it had one, and :func:`calibrate` does not re-estimate a known pose); for several cameras,
            True when any camera's was estimated.
        camera_poses: for a several-camera dataset, camera id -> that camera's ``(4, 4)`` base pose (the first
            is ``base_pose``); None for one camera.
    """

    base_pose: np.ndarray
    base_rms_px: float
    X_mag_cam: np.ndarray | None = None
    X_tip_sen: np.ndarray | None = None
    tracker_rms_px: float | None = None
    base_pose_estimated: bool = False
    camera_poses: dict[str, np.ndarray] | None = None

    def to_json(self) -> dict:
        doc = {"base_pose": self.base_pose.tolist(), "base_pose_estimated": self.base_pose_estimated,
               "base_rms_px": self.base_rms_px}
        if self.camera_poses is not None:
            doc["camera_poses"] = {camera_id: pose.tolist() for camera_id, pose in self.camera_poses.items()}
        if self.X_mag_cam is not None:
            doc.update(X_mag_cam=self.X_mag_cam.tolist(), X_tip_sen=self.X_tip_sen.tolist(),
                       tracker_rms_px=self.tracker_rms_px)
        return doc


def _ray_centres(camera, pixels: np.ndarray, radius_mm: float | np.ndarray) -> np.ndarray:
    """Approximate cross-section centres ``(..., 3)`` from left/right edge pixels ``(..., 2, 2)`` of cross-sections
    of radius ``radius_mm`` (a number or one per cross-section, broadcast against ``(...,)``).

    The two grazing rays of a circle of radius ``r`` at distance ``d`` meet at an angle ``~ 2 asin(r / d)``.
    """
    rays = np.asarray(camera.unproject(jnp.asarray(pixels)))
    half_angle = 0.5 * np.arccos(np.clip(np.sum(rays[..., 0, :] * rays[..., 1, :], axis=-1), -1.0, 1.0))
    direction = rays[..., 0, :] + rays[..., 1, :]
    direction /= np.linalg.norm(direction, axis=-1, keepdims=True)
    return direction * (radius_mm / np.maximum(np.sin(half_angle), 1e-9))[..., None]


def _frame_from_tangent(tangent: np.ndarray) -> np.ndarray:
    """A rotation whose first column is ``tangent``, the others chosen deterministically."""
    t = tangent / np.linalg.norm(tangent)
    helper = np.array([0.0, 1.0, 0.0]) if abs(t[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    z = np.cross(t, helper)
    z /= np.linalg.norm(z)
    return np.stack([t, np.cross(z, t), z], axis=1)


def initial_base_pose(dataset: Any) -> np.ndarray:
    """Geometric first guess of ``X0`` ``(4, 4)``: the base centre from the base marker's edges, the tangent
    from the straightest frames (those whose tip lies farthest from the base: only a straight arm reaches
    ``L``), the roll about the tangent arbitrary."""
    observed = np.asarray(dataset.observed).all(axis=-1)  # (F, M) both edges seen
    if dataset.markers_s_mm[0] != 0.0:
        raise InputError("calibrating the base pose needs a marker at s = 0 (the base)", file=str(dataset.file),
                         key="markers_s_mm")
    if not observed[:, 0].any() or not observed[:, -1].any():
        raise InputError("calibrating the base pose needs frames where both edges of the base marker and of the "
                         "last marker are seen", file=str(dataset.file), key="left_px")
    centres = _ray_centres(dataset.camera, dataset.observations,
                           dataset.arm.section_radii(dataset.markers_s_mm))  # (F, M, 3), each marker's radius
    base = np.median(centres[observed[:, 0], 0], axis=0)
    reach = np.where(observed[:, -1], np.linalg.norm(centres[:, -1] - base, axis=1), -np.inf)
    straightest = reach >= np.quantile(reach[observed[:, -1]], 0.9)
    # Least-squares line through the base, c_m ~ base + s_m t, over the straightest frames' seen markers.
    offsets = (centres[straightest] - base) * observed[straightest][..., None]  # (K, M, 3)
    s = np.asarray(dataset.markers_s_mm) * observed[straightest]  # (K, M)
    tangent = np.einsum("km,kmi->i", s, offsets)
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = _frame_from_tangent(tangent), base
    return pose


def _perturbed(pose: jax.Array, xi: jax.Array) -> jax.Array:
    return pose @ se3_exp(xi)


def _base_only_fit(dataset: Any, start: np.ndarray) -> np.ndarray:
    """The seed's base-only fit over all frames, restricted to the base position: two edge points per frame
    pin the position well but leave the tangent's tilt nearly free (it drifted 7 -> 15 degrees in a test)."""
    observed = jnp.asarray(dataset.observed[:, 0])  # (F, 2)
    target = jnp.asarray(dataset.observations[:, 0])  # (F, 2, 2)
    camera, radius = dataset.camera, dataset.arm.section_radii(dataset.markers_s_mm[0])  # the base marker's

    def moved(shift):
        return jnp.asarray(start).at[:3, 3].add(shift)

    def residual(shift, _):
        predicted = camera.project(silhouette(moved(shift), radius))  # (2, 2)
        return jnp.where(observed[..., None], predicted - target, 0.0).reshape(-1)

    solution = jit(lambda x0: levenberg_marquardt(residual, x0, None))(jnp.zeros(3))
    return np.asarray(moved(solution.x))


def _roll(pose: np.ndarray, angle: float) -> np.ndarray:
    return pose @ np.asarray(se3_exp(jnp.asarray([angle, 0.0, 0.0, 0.0, 0.0, 0.0])))


def _moved_poses(base_poses: jax.Array, xi: jax.Array, free: tuple[int, ...]) -> jax.Array:
    """Base poses ``(V, 4, 4)`` with those of the cameras ``free`` moved to ``X0_v exp(xi_k)``."""
    for k, view in enumerate(free):
        base_poses = base_poses.at[view].set(_perturbed(base_poses[view], xi[6 * k:6 * k + 6]))
    return base_poses


def _moved_cameras(model, frame, base_poses: jax.Array, xi: jax.Array, free: tuple[int, ...]):
    """``model`` and ``frame`` with the base poses ``(V, 4, 4)`` of the cameras ``free`` (view indices, static)
    moved to ``X0_v exp(xi_k)``, ``xi`` ``(6 K,)``: the frame's base pose is the first camera's, a rig's
    transforms follow from all of them."""
    base_poses = _moved_poses(base_poses, xi, free)
    if isinstance(model.camera, Rig):
        model = dataclasses.replace(model, camera=rig_from_base_poses(model.camera.cameras, base_poses))
    return model, frame._replace(base_pose=base_poses[0])


def _moved_frame_residual(a: jax.Array, data, free: tuple[int, ...]) -> jax.Array:
    """One frame's objective residuals with the cameras ``free`` moved (:func:`_moved_cameras`); ``data = (xi,
    model, prior, frame, base_poses)``."""
    xi, model, prior, frame, base_poses = data
    model, frame = _moved_cameras(model, frame, base_poses, xi, free)
    return objective_residual(a, (model, prior, frame))


def _reduced_residual(xi: jax.Array, data, loss: str, free: tuple[int, ...]) -> jax.Array:
    """Variable projection: every frame's residuals ``(F * m,)`` at its coefficients re-solved for the base
    poses of the cameras ``free`` moved by ``xi`` ``(6 K,)``; ``data = (model, prior, options, frames, starts,
    base_poses)``, each frame solved with ``loss``.

    Its Jacobian in ``xi`` comes from the inner solves' implicit adjoint with the Gauss-Newton Hessian:
    ``dr/dxi = J_xi + J_a da*/dxi`` with ``da*/dxi = -(J_a^T J_a)^+ d(J_a^T r)/dxi``, Kaufman's projected Jacobian
    ``(I - J_a J_a^+) J_xi`` plus the second-order term of the residuals left at the optimum.
    """
    model, prior, options, frames, starts, base_poses = data
    residual = functools.partial(_moved_frame_residual, free=free)

    def solved(a, frame):
        return levenberg_marquardt(residual, a, (xi, model, prior, frame, base_poses), options, max_iterations=30,
                                   loss=loss, adjoint="gauss_newton").residuals

    return jax.vmap(solved)(starts, frames).reshape(-1)


@functools.partial(jit, static_argnames=("max_iterations", "loss", "free"))
def _joint_solution(data, *, max_iterations: int, loss: str, free: tuple[int, ...]):
    return levenberg_marquardt(functools.partial(_reduced_residual, loss=loss, free=free), jnp.zeros(6 * len(free)),
                               data, data[2], max_iterations=max_iterations, loss=loss)


def _joint_fit(dataset: Any, basis_: Basis, start: np.ndarray, coefficients: np.ndarray, config: ReconstructConfig,
               outlines: list | None, max_iterations: int = 40, free: tuple[int, ...] = (0,)) -> np.ndarray:
    """The base poses of the cameras ``free`` (view indices; the one camera of a one-camera dataset) and every
    frame's coefficients together, by variable projection, with ``config``'s objective (cost, loss,
    integrator); ``start`` ``(4, 4)`` for one camera, ``(V, 4, 4)`` every camera's base pose for several.
    Returns the base poses, as ``start``.

    The joint problem is block-structured (six shared unknowns, ``n`` per frame), so it is solved on the base
    pose alone: the package's Levenberg-Marquardt minimises the reduced residual (:func:`_reduced_residual`),
    whose every evaluation re-solves all frames (batched) and whose Jacobian the inner solves' implicit adjoint
    gives. The minimum is the joint minimum.

    What the images cannot separate is the roll about the base tangent from a twist concentrated at the base
    (a tube rolled at its base looks the same): only the shape model's regularity and the bending plane near
    the base tell them apart, so the roll carries the shape model's bias (up to 2 deg on simulated BR2 sets).
    """
    # Equal marker weights, not the tip-heavy default: the base's roll shows in the bending plane near the base
    # (measured on three simulated 10x10 sets: 1.46 / 2.45 / 2.02 deg -> 0.06 / 1.90 / 0.85 deg).
    poses = jnp.asarray(start).reshape(-1, 4, 4)
    camera = rig_from_base_poses([view.camera for view in dataset.views], poses) if poses.shape[0] > 1 else None
    problem, frames = make_problem(dataset, basis_, config, camera=camera, base_pose=poses[0],
                                   weights=np.ones(dataset.num_markers), outlines=outlines)
    frames = jax.tree_util.tree_map(jnp.asarray, frames)
    data = (problem.model, problem.prior, problem.options, frames, jnp.asarray(coefficients), poses)
    solution = _joint_solution(data, max_iterations=max_iterations, loss=config.loss, free=free)
    return np.asarray(_moved_poses(poses, solution.x, free)).reshape(np.shape(start))


def calibrate_base_pose(dataset: Any, basis: str | Basis = "poly3", config: ReconstructConfig | None = None, *,
                        outlines: list | None = None) -> np.ndarray:
    """Estimate ``X0`` ``(4, 4)`` from the frames (see the module docstring), every reconstruction with
    ``config`` (default ``ReconstructConfig()``); ``outlines`` as :func:`~softshape_jax.reconstruction.reconstruct`
    takes them, for a contour cost."""
    config = ReconstructConfig() if config is None else config
    basis_ = basis if isinstance(basis, Basis) else make_basis(basis, dataset.arm)
    if dataset.num_frames < 3:
        raise InputError(f"calibration needs at least 3 frames, the dataset has {dataset.num_frames}",
                         file=str(dataset.file), key="frames")
    pose = _base_only_fit(dataset, initial_base_pose(dataset))
    constant = make_basis("pwc1", dataset.arm)
    candidates = [_roll(pose, angle) for angle in np.linspace(0.0, 2 * np.pi, ROLL_CANDIDATES, endpoint=False)]
    costs = [float(np.nansum(np.asarray(reconstruct(dataset, constant, config, base_pose=c, outlines=outlines).cost)))
             for c in candidates]
    pose = candidates[int(np.argmin(costs))]
    pose, coefficients = _bend_positive(dataset, basis_, pose, config, outlines)
    return _joint_fit(dataset, basis_, pose, coefficients, config, outlines)


def calibrate_camera_poses(dataset: Any, basis: str | Basis = "poly3", config: ReconstructConfig | None = None
                           ) -> np.ndarray:
    """Every camera's base pose ``(V, 4, 4)`` of a several-camera dataset: the poses it gives are kept, the
    others (``null``) estimated, so that the cameras' relative poses come out too.

    1. The first camera's pose, when unknown, as for one camera (:func:`calibrate_base_pose` on its view).
    2. Its reconstructions, in the base frame, place each other unknown camera: the base position and tangent
       from that camera's own edges (as step 1 starts), the roll about the tangent as the cheapest of
       ``ROLL_CANDIDATES`` reprojections of the fixed shapes (the shapes, unlike the edges alone, fix it), then
       all six degrees of freedom by least squares over every frame.
    3. Every unknown pose jointly with every frame's coefficients over all views (variable projection, as
       :func:`calibrate_base_pose` ends).
    """
    config = ReconstructConfig() if config is None else config
    basis_ = basis if isinstance(basis, Basis) else make_basis(basis, dataset.arm)
    views = dataset.views
    free = tuple(v for v, view in enumerate(views) if view.base_pose is None)
    first = dataset.view(dataset.camera_ids[0])
    pose = calibrate_base_pose(first, basis_, config) if 0 in free else views[0].base_pose
    poses = [pose] + [view.base_pose for view in views[1:]]
    if free and free != (0,):
        result = reconstruct(first, basis_, config, base_pose=pose)
        usable = np.asarray(result.converged)
        shapes = np.linalg.inv(pose) @ np.asarray(result.poses(dataset.markers_s_mm))[usable]  # base frame
        for v in (v for v in free if v > 0):
            poses[v] = _place_camera(dataset.view(views[v].id), shapes, usable)
    if not free:
        return np.stack(poses)
    joint = dataset.with_base_poses(poses)
    coefficients = np.nan_to_num(np.asarray(reconstruct(joint, basis_, config).coefficients))
    return _joint_fit(joint, basis_, np.stack(poses), coefficients, config, None, free=free)


def _place_camera(view: Any, shapes: np.ndarray, usable: np.ndarray) -> np.ndarray:
    """Camera-from-base ``(4, 4)`` of the one-camera dataset ``view`` that best reprojects known shapes: the
    markers' base-frame poses ``(U, M, 4, 4)`` of its frames ``usable`` ``(F,)``."""
    start = _base_only_fit(view, initial_base_pose(view))
    observed = jnp.asarray(view.observed[usable])  # (U, M, 2)
    target = jnp.asarray(view.observations[usable])  # (U, M, 2, 2)
    camera, radius, markers = view.camera, view.arm.section_radii(view.markers_s_mm), jnp.asarray(shapes)

    def residual(xi, pose):
        predicted = camera.project(silhouette(_perturbed(pose, xi) @ markers, radius))  # (U, M, 2, 2)
        return jnp.where(observed[..., None] & jnp.isfinite(predicted), predicted - target, 0.0).reshape(-1)

    candidates = [_roll(start, angle) for angle in np.linspace(0.0, 2 * np.pi, ROLL_CANDIDATES, endpoint=False)]
    costs = [float(jnp.sum(residual(jnp.zeros(6), jnp.asarray(c)) ** 2)) for c in candidates]
    best = jnp.asarray(candidates[int(np.argmin(costs))])
    solution = jit(lambda pose: levenberg_marquardt(residual, jnp.zeros(6), pose, max_iterations=100))(best)
    return np.asarray(_perturbed(best, solution.x))


def _bend_positive(dataset: Any, basis_: Basis, pose: np.ndarray, config: ReconstructConfig,
                   outlines: list | None) -> tuple[np.ndarray, np.ndarray]:
    """Resolve the half-turn ambiguity of the roll: a roll by pi maps ``(twist, bend_y, bend_z)`` to
    ``(twist, -bend_y, -bend_z)`` and leaves every shape unchanged, so the base frame is chosen where the arm's
    mean bending strain is positive (for a one-way bending arm like the BR2: it bends towards body -z)."""
    def mean_bend(result):
        s = jnp.linspace(0.0, dataset.arm.length_mm, 33)
        kappa = jax.vmap(lambda a: basis_.strain(s, a))(jnp.nan_to_num(result.coefficients))
        return float(np.nanmedian(np.asarray(jnp.mean(kappa[..., 1] + kappa[..., 2], axis=1))))

    result = reconstruct(dataset, basis_, config, base_pose=pose, outlines=outlines)
    if mean_bend(result) < 0:
        pose = _roll(pose, np.pi)
        result = reconstruct(dataset, basis_, config, base_pose=pose, outlines=outlines)
    return pose, np.nan_to_num(np.asarray(result.coefficients))


# --- tracker -------------------------------------------------------------------------------------------------

def _quaternion_to_rotation(q: np.ndarray) -> np.ndarray:
    """Rotations ``(..., 3, 3)`` of unit quaternions ``(..., 4)`` ``[w, x, y, z]``."""
    w, x, y, z = np.moveaxis(np.asarray(q, np.float64), -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def tracker_poses(dataset: Any) -> np.ndarray:
    """``X_sen^mag`` ``(F, 4, 4)`` of every frame (identity rotation, zero position where absent)."""
    poses = np.tile(np.eye(4), (dataset.num_frames, 1, 1))
    has = np.asarray(dataset.has_tracker)
    poses[has, :3, :3] = _quaternion_to_rotation(dataset.tracker_quaternion_wxyz[has])
    poses[has, :3, 3] = dataset.tracker_position_mm[has]
    return poses


def _tip_from_sensor(params: jax.Array) -> jax.Array:
    """``X_tip^sen`` from ``(tx, tz, roll)``: translation along body x and z, rotation about body x."""
    c, s = jnp.cos(params[2]), jnp.sin(params[2])
    return jnp.array([[1.0, 0.0, 0.0, params[0]], [0.0, c, -s, 0.0], [0.0, s, c, params[1]],
                      [0.0, 0.0, 0.0, 1.0]])


def _project_rotation(matrix: np.ndarray) -> np.ndarray:
    u, _, vt = np.linalg.svd(matrix)
    return u @ np.diag([1.0, 1.0, np.linalg.det(u @ vt)]) @ vt


def _initial_tracker_transforms(readings: np.ndarray, tips: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Closed-form start: ``R_mag`` by rotation averaging (``X_tip^sen`` rotation ~ I), then translations.

    With ``T_i = A S_i B`` and ``B = [I, b]``: ``R_A = avg(R_Ti R_Si^T)``, and ``p_Ti = R_A (R_Si b + p_Si) + a``
    is linear in ``(a, b)``.
    """
    rot_a = _project_rotation(np.sum(tips[:, :3, :3] @ np.swapaxes(readings[:, :3, :3], 1, 2), axis=0))
    rows = np.concatenate([np.tile(np.eye(3), (len(tips), 1, 1)), rot_a @ readings[:, :3, :3]], axis=2)
    rhs = tips[:, :3, 3] - readings[:, :3, 3] @ rot_a.T
    solution = np.linalg.lstsq(rows.reshape(-1, 6), rhs.reshape(-1), rcond=None)[0]
    a = np.eye(4)
    a[:3, :3], a[:3, 3] = rot_a, solution[:3]
    return a, np.array([solution[3], solution[5], 0.0])


def calibrate_tracker(dataset: Any, base_pose: np.ndarray, basis: str | Basis = "poly3",
                      config: ReconstructConfig | None = None, *, outlines: list | None = None
                      ) -> tuple[np.ndarray, np.ndarray, float]:
    """``X_mag^cam``, ``X_tip^sen`` and the tip-edge reprojection RMS (px) from frames with tracker data, their
    shapes reconstructed with ``config`` (default ``ReconstructConfig()``)."""
    _check_tracker_data(dataset)
    config = ReconstructConfig() if config is None else config
    result = reconstruct(dataset, basis, config, base_pose=base_pose, outlines=outlines)
    return _tracker_transforms(dataset, base_pose, result, config)


def _check_tracker_data(dataset: Any) -> None:
    if not np.asarray(dataset.has_tracker).any():
        raise InputError("no frame has tracker data", file=str(dataset.file), key="tracker")
    if dataset.markers_s_mm[-1] != dataset.arm.length_mm:
        raise InputError("calibrating the tracker needs a marker at the tip (s = length_mm)", file=str(dataset.file),
                         key="markers_s_mm")


def _tracker_transforms(dataset: Any, base_pose: np.ndarray, result: Result, config: ReconstructConfig
                        ) -> tuple[np.ndarray, np.ndarray, float]:
    """:func:`calibrate_tracker` given the frames' reconstruction ``result`` at ``base_pose``."""
    has = np.asarray(dataset.has_tracker)
    usable = has & result.converged
    if usable.sum() < 3:
        raise InputError(f"calibrating the tracker needs 3 or more frames with tracker data that reconstruct; "
                         f"found {int(usable.sum())}", file=str(dataset.file), key="tracker")
    readings = tracker_poses(dataset)[usable]
    mag_start, sen_start = _initial_tracker_transforms(readings, np.asarray(result.tip_pose)[usable])

    camera, radius = dataset.camera, dataset.arm.section_radii(dataset.markers_s_mm[-1])  # the tip marker's
    observed = jnp.asarray(dataset.observed[usable, -1])  # (U, 2)
    target = jnp.asarray(dataset.observations[usable, -1])  # (U, 2, 2)
    readings_j = jnp.asarray(readings)

    def tips(params):
        mag = jnp.asarray(mag_start) @ se3_exp(params[:6])
        return mag @ readings_j @ _tip_from_sensor(params[6:])

    def residual(params, _):
        predicted = camera.project(silhouette(tips(params), radius))  # (U, 2, 2)
        return jnp.where(observed[..., None], predicted - target, 0.0).reshape(-1)

    x0 = jnp.concatenate([jnp.zeros(6), jnp.asarray(sen_start)])
    solution = jit(functools.partial(levenberg_marquardt, residual, data=None, max_iterations=200))(x0)
    mag = np.asarray(jnp.asarray(mag_start) @ se3_exp(solution.x[:6]))
    sensed = mag @ readings @ np.asarray(_tip_from_sensor(solution.x[6:]))  # (U, 4, 4) right but for the roll
    lift = lift_matrix(result.model.basis, make_basis(ROLL_BASIS, dataset.arm))
    start = np.asarray(result.coefficients)[usable] @ lift.T
    roll = sensor_roll(dataset, base_pose, sensed, start, usable, config)
    sen = np.asarray(_tip_from_sensor(solution.x[6:].at[2].add(roll)))
    distance_sq = np.sum(np.asarray(solution.residuals).reshape(-1, 2, 2) ** 2, axis=-1)[np.asarray(observed)]
    return mag, sen, float(np.sqrt(np.mean(distance_sq)))


def sensor_roll(dataset: Any, base_pose: np.ndarray, sensed: np.ndarray, start: np.ndarray,
                frames_used: np.ndarray, config: ReconstructConfig | None = None) -> float:
    """The tip-from-sensor roll (rad) still missing from ``sensed``, the tips the tracker reports ``(U, 4, 4)``.

    A tube's silhouette does not change when it rolls about its own axis, so the roll comes from the shapes: the
    tip roll is the integrated twist, seen through the bending plane turning along the arm. Each frame is
    reconstructed in ``ROLL_BASIS`` from ``start`` ``(U, n)`` with the tracker's tip position and tangent as
    extra data (neither depends on the roll; they pin the distal shape, the part the edges see worst), and the
    per-frame roll offsets are averaged with weights ``1 / var``: the Gauss-Newton posterior variance of the
    frame's tip roll plus the tracker's. A straight or weakly bent frame says nothing about its twist and gets
    almost no weight (measured on a simulated 10x10 BR2 set: the uniform mean is 2-7 deg off, the weighted one
    within 0.8 deg).

    Args:
        dataset: the frames; ``frames_used`` ``(F,)`` bool selects the ``U`` frames ``sensed`` belongs to.
        base_pose: ``(4, 4)`` camera-from-base.
        config: the integrator, loss and tolerances (default ``ReconstructConfig()``); the roll fit keeps its own
            prior, ``ROLL_STRAIN_PRIOR``, and fits the marker edges (the tracker pins the distal shape, which is
            what an outline would add).
    """
    config = dataclasses.replace(ReconstructConfig() if config is None else config, strain_prior=ROLL_STRAIN_PRIOR,
                                 cost="markers")
    problem, frames = make_problem(dataset, ROLL_BASIS, config, base_pose=base_pose)
    frames = jax.tree_util.tree_map(lambda x: jnp.asarray(x[frames_used]), frames)
    model = problem.model

    def tip_rotation(a, frame):
        return poses_single(model, a, frame.base_pose)[-1, :3, :3]

    def residual(a, data):
        frame, tracked = data
        tip = poses_single(model, a, frame.base_pose)[-1]
        return jnp.concatenate([objective_residual(a, (model, problem.prior, frame)),
                                (tip[:3, 0] - tracked[:3, 0]) / TRACKER_DIRECTION_RAD,
                                (tip[:3, 3] - tracked[:3, 3]) / TRACKER_POSITION_MM])

    @jit
    @jax.vmap
    def per_frame(a, frame, tracked):
        solution = levenberg_marquardt(residual, a, (frame, tracked), problem.options, max_iterations=50,
                                       loss=config.loss)
        jac = solution.jacobian
        rotation_jacobian, rotation = jax.jacfwd(lambda x: (tip_rotation(x, frame),) * 2, has_aux=True)(solution.x)
        # Body-frame roll per coefficient: the (z, y) entry of R^T dR/da.
        gradient = jnp.einsum("ji,jkn->ikn", rotation, rotation_jacobian)[2, 1]
        variance = gradient @ jnp.linalg.solve(jac.T @ jac, gradient) + TRACKER_DIRECTION_RAD**2
        offset = rotation.T @ tracked[:3, :3]
        return jnp.arctan2(offset[2, 1] - offset[1, 2], offset[1, 1] + offset[2, 2]), variance

    rolls, variances = per_frame(jnp.asarray(start), frames, jnp.asarray(sensed))
    weights = 1.0 / np.asarray(variances)
    rolls = np.asarray(rolls)
    # Weighted mean on the circle: the sign of the frame offsets is -roll (sensed = tip rolled back by it).
    return float(-np.arctan2(np.sum(weights * np.sin(rolls)), np.sum(weights * np.cos(rolls))))


def calibrate(dataset: Any, basis: str | Basis = "poly3", config: ReconstructConfig | None = None, *,
              outlines: list | None = None, progress: bool = False) -> Calibration:
    """Base pose (when the dataset has none) and, with tracker data, the tracker transforms.

    ``basis`` is the shape model used while calibrating, independent of the one later used to reconstruct:
    a rich one keeps its shape errors out of the transforms (simulated BR2, 1 px noise: base pose error
    4.1 deg with ``pwc2``, 0.6 deg with ``poly3``). Every reconstruction uses ``config`` (default
    ``ReconstructConfig()``: integrator, steps, loss, cost, ...). A contour cost fits the outlines of the frames'
    images or masks: found here once, unless ``outlines`` (as
    :func:`~softshape_jax.reconstruction.with_extraction` gives them) are passed; a dataset without any image or
    mask is refused. ``progress`` draws a bar over the two stages on stderr.
    """
    config = ReconstructConfig() if config is None else config
    if outlines is None:
        check_contour_cost(dataset, config.cost)
        dataset, outlines = with_extraction(dataset, contour=config.cost != "markers", progress=progress)
    estimated = any(view.base_pose is None for view in dataset.views)
    tracked = bool(np.asarray(dataset.has_tracker).any())
    camera_poses = None
    with tqdm(total=1 + tracked, desc="calibrate", unit="stage", disable=not progress) as bar:
        bar.set_postfix_str("base pose")
        if dataset.camera_id is not None:
            poses = calibrate_camera_poses(dataset, basis, config)
            camera_poses = dict(zip(dataset.camera_ids, poses, strict=True))
            dataset = dataset.with_base_poses(poses)
        elif estimated:
            dataset = dataset.with_base_pose(calibrate_base_pose(dataset, basis, config, outlines=outlines))
        base_pose = np.asarray(dataset.base_pose)
        result = reconstruct(dataset, basis, config, outlines=outlines)
        base_rms = float(np.sqrt(np.nanmean(np.asarray(result.rms_px) ** 2)))
        bar.update()
        found = Calibration(base_pose, base_rms, base_pose_estimated=estimated, camera_poses=camera_poses)
        if not tracked:
            return found
        bar.set_postfix_str("tracker")
        _check_tracker_data(dataset)
        mag, sen, tracker_rms = _tracker_transforms(dataset, base_pose, result, config)
        bar.update()
    return dataclasses.replace(found, X_mag_cam=mag, X_tip_sen=sen, tracker_rms_px=tracker_rms)
