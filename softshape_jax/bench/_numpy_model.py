"""The forward model and residual in numpy, the way the seed paper computes them: a product of SE(3)
exponentials (closed-form Rodrigues), the tangent-ray silhouette of ``shared/spec/dataset-format.md`` and the
OCamCalib projection, evaluated point by point with no derivatives, for scipy's finite differences.

The basis functions are sampled once where the integration needs them (its pieces' midpoints, or each step's
sample points), so a residual evaluation is numpy arithmetic on ``kappa = Phi a`` alone. It reproduces the
package's pixels (``pixels_single``) to 1e-9 px (tested).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from .._errors import InputError
from ..geometry import PieceGrid
from ..model import FrameData
from ..reconstruction import Problem

_SERIES_BELOW = 1e-4
"""Rotation angle (rad) below which the exponential's coefficients are taken from their Taylor series (the
closed forms lose digits there)."""
_NEWTON_STEPS = 6
"""Newton steps of the sensor radius from the lookup table's interpolation (1e-3 px): quadratic convergence
reaches float64 in three; the rest is margin."""


@dataclasses.dataclass(frozen=True)
class NumpyModel:
    """A :class:`~softshape_jax.model.ShapeModel` with an OCamCalib camera, as numpy arrays.

    Attributes:
        rule: ``"pieces"`` (exact piecewise-constant integration), ``"poe"``, ``"magnus2"`` or ``"magnus4"``.
        knots: ``(K + 1,)`` piece boundaries or integration nodes (mm).
        phi: ``(K, R, 3, n)`` the basis at each piece's or step's ``R`` sample points (``R = 2`` for
            ``magnus4``, else 1).
        query_s: ``(Q,)`` reported arc lengths; ``query_piece`` ``(Q,)`` their piece (``"pieces"``) or node index.
        radius_mm: the tube's radius: a number, or ``(Q,)`` one per query point for a radius profile.
        ss, center, affine, lut_theta, lut_r: the OCamCalib camera's parameters and radius table.
        prior: ``(n, n)`` the strain prior's residual factor.
    """

    rule: str
    knots: np.ndarray
    phi: np.ndarray
    query_s: np.ndarray
    query_piece: np.ndarray
    radius_mm: float | np.ndarray
    ss: np.ndarray
    center: np.ndarray
    affine: np.ndarray
    lut_theta: np.ndarray
    lut_r: np.ndarray
    prior: np.ndarray


def numpy_model(problem: Problem) -> NumpyModel:
    """The numpy counterpart of ``problem.model`` (OCamCalib cameras only) and its strain prior."""
    model = problem.model
    camera = model.camera
    if getattr(camera, "model", None) != "ocamcalib" or camera.use_invpol:
        raise InputError("the numpy forward model implements the exact OCamCalib projection only")
    grid = model.grid
    if isinstance(grid, PieceGrid):
        knots = np.asarray(grid.knots)
        samples, rule, query = (0.5 * (knots[:-1] + knots[1:]))[:, None], "pieces", np.asarray(grid.query_piece)
    else:
        knots, rule, query = np.asarray(grid.nodes), model.integrator, np.asarray(grid.query_index)
        left, h = knots[:-1], np.diff(knots)
        offsets = {"poe": [0.0], "magnus2": [0.5], "magnus4": [0.5 - np.sqrt(3) / 6, 0.5 + np.sqrt(3) / 6]}[rule]
        samples = left[:, None] + np.asarray(offsets)[None] * h[:, None]
    phi = np.asarray(model.basis.matrix(samples))
    query_s = np.asarray(grid.query_s)
    return NumpyModel(rule, knots, phi, query_s, query, model.arm.section_radii(query_s),
                      *(np.asarray(x) for x in (camera.ss, camera.center, camera.affine, camera.lut_theta,
                                                camera.lut_r, problem.prior)))


def _hat(w: np.ndarray) -> np.ndarray:
    zero = np.zeros_like(w[..., 0])
    return np.stack([np.stack([zero, -w[..., 2], w[..., 1]], -1), np.stack([w[..., 2], zero, -w[..., 0]], -1),
                     np.stack([-w[..., 1], w[..., 0], zero], -1)], -2)


def se3_exp(xi: np.ndarray) -> np.ndarray:
    """``exp`` of twists ``(..., 6)`` = ``(omega, v)`` -> ``(..., 4, 4)``, Rodrigues' closed form:
    ``R = I + A W + B W^2``, ``p = (I + B W + C W^2) v`` with ``A = sin t / t``, ``B = (1 - cos t) / t^2``,
    ``C = (t - sin t) / t^3``, ``t = |omega|``."""
    w, v = xi[..., :3], xi[..., 3:]
    t_sq = np.sum(w * w, axis=-1)
    t = np.sqrt(t_sq)
    small = t < _SERIES_BELOW
    safe = np.where(small, 1.0, t)
    a = np.where(small, 1.0 - t_sq / 6.0, np.sin(safe) / safe)[..., None, None]
    b = np.where(small, 0.5 - t_sq / 24.0, (1.0 - np.cos(safe)) / safe**2)[..., None, None]
    c = np.where(small, 1.0 / 6.0 - t_sq / 120.0, (safe - np.sin(safe)) / safe**3)[..., None, None]
    hat_w = _hat(w)
    hat_sq = hat_w @ hat_w
    eye = np.eye(3)
    out = np.zeros(xi.shape[:-1] + (4, 4))
    out[..., :3, :3] = eye + a * hat_w + b * hat_sq
    out[..., :3, 3] = ((eye + b * hat_w + c * hat_sq) @ v[..., None])[..., 0]
    out[..., 3, 3] = 1.0
    return out


def _rod_twists(kappa: np.ndarray) -> np.ndarray:
    """``(kappa, e1)`` per mm; ``(..., 3) -> (..., 6)``."""
    return np.concatenate([kappa, np.broadcast_to([1.0, 0.0, 0.0], kappa.shape)], axis=-1)


def poses(model: NumpyModel, coefficients: np.ndarray, base_pose: np.ndarray) -> np.ndarray:
    """Camera-from-body poses ``(Q, 4, 4)`` at the query arc lengths."""
    rates = _rod_twists(model.phi @ coefficients)  # (K, R, 6)
    h = np.diff(model.knots)[:, None]
    if model.rule == "magnus4":
        first, second = rates[:, 0], rates[:, 1]
        bracket = np.concatenate([np.cross(first[:, :3], second[:, :3]),
                                  np.cross(first[:, :3], second[:, 3:]) - np.cross(second[:, :3], first[:, 3:])], -1)
        steps = 0.5 * h * (first + second) + (np.sqrt(3.0) / 12.0) * h**2 * bracket
    else:
        steps = h * rates[:, 0]
    running = [np.asarray(base_pose, np.float64)]
    for step in se3_exp(steps):
        running.append(running[-1] @ step)
    running = np.stack(running)
    if model.rule != "pieces":
        return running[model.query_piece]
    piece = model.query_piece
    offset = (model.query_s - model.knots[piece])[:, None]
    return running[piece] @ se3_exp(offset * rates[piece, 0])


def silhouette(section_poses: np.ndarray, radius_mm: float | np.ndarray) -> np.ndarray:
    """Left and right edge points ``(Q, 2, 3)`` of cross-sections ``(Q, 4, 4)`` of radius ``radius_mm`` (a number or
    ``(Q,)``): the tangent-ray formula (from inside the tube, where there is no silhouette, the two sides meet, as
    the package's do)."""
    radius_mm = np.asarray(radius_mm, np.float64)[..., None]  # (Q, 1) or (1,)
    t, p = section_poses[:, :3, 0], section_poses[:, :3, 3]
    p_perp = p - np.sum(p * t, axis=-1, keepdims=True) * t
    d = np.maximum(np.linalg.norm(p_perp, axis=-1, keepdims=True), np.finfo(np.float64).tiny)
    u = p_perp / d
    centre = p - radius_mm * (radius_mm / d) * u
    side = radius_mm * np.sqrt(np.maximum(1.0 - (radius_mm / d) ** 2, 0.0)) * np.cross(u, t)
    return np.stack([centre - side, centre + side], axis=-2)


def project(model: NumpyModel, points: np.ndarray) -> np.ndarray:
    """OCamCalib pixels ``(..., 2)`` ``[u, v] = [col, row]`` of camera-frame points ``(..., 3)`` in view, off the
    axis: the sensor radius ``r`` solves ``r z + f(r) rho = 0`` by Newton's method from the radius table."""
    x, y, z = points[..., 0], points[..., 1], points[..., 2]
    rho = np.hypot(x, y)
    r = np.interp(np.arctan2(rho, z), model.lut_theta, model.lut_r)
    derivative = np.polynomial.polynomial.polyder(model.ss)
    for _ in range(_NEWTON_STEPS):
        residual = r * z + np.polynomial.polynomial.polyval(r, model.ss) * rho
        r = r - residual / (z + np.polynomial.polynomial.polyval(r, derivative) * rho)
    scale = r / rho
    c, d, e = model.affine
    x_sensor, y_sensor = scale * y, scale * x  # OCam's x runs down the rows (our y)
    return np.stack([e * x_sensor + y_sensor + model.center[1], c * x_sensor + d * y_sensor + model.center[0]],
                    axis=-1)


def pixels(model: NumpyModel, coefficients: np.ndarray, base_pose: np.ndarray) -> np.ndarray:
    """Left/right edge pixels ``(Q, 2, 2)`` of one frame."""
    return project(model, silhouette(poses(model, coefficients, base_pose), model.radius_mm))


def residual(model: NumpyModel, coefficients: np.ndarray, frame: FrameData) -> np.ndarray:
    """The reconstruction's residual ``(4 M + n,)`` (marker edges, then the strain prior) for one numpy frame,
    as :func:`~softshape_jax.reconstruction.objective_residual` with the markers cost."""
    markers = frame.pixels.shape[0]
    predicted = pixels(model, coefficients, frame.base_pose)[:markers]
    difference = np.where(frame.observed[..., None], predicted - frame.pixels, 0.0)
    return np.concatenate([(frame.sqrt_weights[:, None, None] * difference).reshape(-1), model.prior @ coefficients])
