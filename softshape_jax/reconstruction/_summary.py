"""After the solve: what each frame's solution says (a :class:`FrameSummary`).

The Gauss-Newton covariance of the coefficients for equal pixel noise (the sandwich
``sigma^2 A^+ J^T W^2 J A^+``, ``A = J^T W J``, ``sigma^2 = sum r^2 / (m - n)``) is propagated to the tip
position; frames whose reprojection RMS stays above ``max_rms_px`` (over the inlier edges, with a robust loss)
are flagged ``HIGH_RESIDUAL`` and not reported as converged; frames with too few observed edges (or a
Jacobian whose null directions move the tip) are ``UNDERDETERMINED`` and are not reported. A null
direction that leaves the tip in place, like the twist of a straight arm, is harmless: the shape is determined.
A frame with a coefficient prior (the actuation inputs') is judged with the prior's rows: the sandwich has them,
and a frame the image alone leaves underdetermined but the prior determines is reported, ``prior_determined``.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp

from .._cache import exportable, persistent_jit
from ..model import FrameData, observation_counts, observation_residuals, poses_single
from ..solve import Solution, Status, converged
from ._problem import Problem


@exportable
class FrameSummary(NamedTuple):
    """One frame's reconstruction (a pytree; batched ``(F, ...)`` leaves for many frames).

    Attributes:
        coefficients: ``(n,)`` strain coefficients (NaN where underdetermined).
        tip_pose: ``(4, 4)`` camera-from-tip ``X(L)``.
        cost: the minimised objective (weighted squared pixel residuals, robust with a robust loss, plus the
            strain prior's share).
        rms_px: unweighted RMS of the pixel distances over the observations (observed edges, and visible
            contour points where the frame has an outline).
        iterations: Jacobian evaluations in the final solve.
        status: a :class:`~softshape_jax.solve.Status` code.
        tip_covariance: ``(3, 3)`` Gauss-Newton covariance of the tip position (mm^2).
        coefficient_covariance: ``(n, n)`` Gauss-Newton covariance of the coefficients (over the directions the
            data determine; 0 along the others).
        prior_determined: ``()`` bool: the image alone would leave the frame underdetermined, and its
            coefficient prior (from the actuation inputs) determines it.
    """

    coefficients: jax.Array
    tip_pose: jax.Array
    cost: jax.Array
    rms_px: jax.Array
    iterations: jax.Array
    status: jax.Array
    tip_covariance: jax.Array
    coefficient_covariance: jax.Array
    prior_determined: jax.Array


@persistent_jit(static_argnames=("loss",))
def summarise_batch(problem: Problem, solutions: Solution, frames: FrameData, *, loss: str) -> FrameSummary:
    """:func:`summarise` of every frame of a batch ``(B, ...)``."""
    return jax.vmap(functools.partial(summarise, problem, loss=loss))(solutions, frames)


def summarise(problem: Problem, solution: Solution, frame: FrameData, *, loss: str) -> FrameSummary:
    """Per-frame outputs: tip pose, weighted cost, RMS, tip covariance, final status.

    The fit-quality flag uses the RMS over all observed edges, or with a robust loss over its inliers (edges
    within three loss scales), so that outliers the loss rejected do not condemn a good fit.
    """
    model = problem.model
    a = solution.x
    n = a.shape[0]

    poses = poses_single(model, a, frame.base_pose)
    tip_pose, tip_jacobian = poses[-1], solution.outputs_jacobian  # the solver's Jacobian of the tip position
    row_weights, counted = observation_counts(model, poses, frame)
    data_rows = row_weights.shape[0]
    # Unweighted squared pixel distances of the observations: edges and contour points, (u, v) rows in pairs.
    safe_weights = jnp.where(row_weights > 0, row_weights, 1.0)
    unweighted = (observation_residuals(model, poses, frame) ** 2 / safe_weights).reshape(-1, 2).sum(axis=1)
    counted_points = counted[::2]
    points = jnp.sum(counted_points)
    rms = jnp.sqrt(jnp.sum(jnp.where(counted_points, unweighted, 0.0)) / jnp.maximum(points, 1))
    if loss == "linear":
        quality = rms
    else:
        inlier = counted_points & (unweighted <= (3.0 * problem.options.loss_scale) ** 2)
        quality = jnp.sqrt(jnp.sum(jnp.where(inlier, unweighted, 0.0)) / jnp.maximum(jnp.sum(inlier), 1))

    # Gauss-Newton covariance for equal, independent pixel noise: the weights shape the estimator, not the
    # noise, so it is the sandwich sigma^2 A^+ (J_w^T W J_w) A^+ with A = J_w^T J_w, and sigma^2 comes from the
    # unweighted residuals. A^+ inverts only the directions the data determine.
    # In float64 whatever the solve's precision: a float32 Jacobian's singular values stand out of its rounding
    # down to about eps_32^2 = 1.4e-14 of the largest squared, the rank test's threshold, but a float32 Gram
    # matrix's eigenvalues only down to 1e-7 (the twist of a straight arm, 1e-7 to 5e-7, would be lost).
    jac, tip_jacobian = solution.jacobian[:data_rows].astype(jnp.float64), tip_jacobian.astype(jnp.float64)
    row_weights, safe_weights = row_weights.astype(jnp.float64), safe_weights.astype(jnp.float64)
    dof = 2 * points - n
    sigma_sq = jnp.sum(solution.residuals[:data_rows].astype(jnp.float64) ** 2 / safe_weights) / jnp.where(
        dof > 0, dof, 1)
    gauss_newton = jac.T @ jac
    pseudo_inverse, camera_deficient = _pseudo_inverse(gauss_newton, tip_jacobian)
    camera_underdetermined = camera_deficient | (2 * points < n)
    weighted_gram = jac.T @ (row_weights[:, None] * jac)
    if frame.coefficient_prior is None:
        meat = sigma_sq * weighted_gram
        underdetermined, prior_determined = camera_underdetermined, jnp.asarray(False)
        covariance_known = dof > 0
    else:
        # The prior's rows a ~ N(mean, Sigma) join the sandwich: H = A + Sigma^-1 and the meat gains
        # Sigma^-1 Sigma Sigma^-1. Without pixel degrees of freedom sigma^2 is 1 px^2, the unit the prior is
        # weighted in.
        factor = frame.coefficient_prior.factor.astype(jnp.float64)
        precision = factor.T @ factor
        has_prior = jnp.any(frame.coefficient_prior.factor != 0)
        pseudo_inverse, deficient = _pseudo_inverse(gauss_newton + precision, tip_jacobian)
        meat = jnp.where(dof > 0, sigma_sq, 1.0) * weighted_gram + precision
        underdetermined = jnp.where(has_prior, deficient, camera_underdetermined)
        prior_determined = camera_underdetermined & ~underdetermined
        covariance_known = (dof > 0) | has_prior
    coefficient_cov = pseudo_inverse @ meat @ pseudo_inverse
    coefficient_cov = jnp.where(covariance_known, coefficient_cov, jnp.nan)
    tip_cov = (tip_jacobian @ coefficient_cov @ tip_jacobian.T).astype(a.dtype)

    status = jnp.where(underdetermined, Status.UNDERDETERMINED, solution.status)
    status = jnp.where(converged(status) & (quality > problem.max_rms_px), Status.HIGH_RESIDUAL, status)
    unsolved = status == Status.UNDERDETERMINED
    status = jnp.where(~unsolved & ~jnp.all(jnp.isfinite(a)), Status.NON_FINITE, status)
    nan_if_unsolved = functools.partial(jnp.where, unsolved, jnp.nan)
    return FrameSummary(
        coefficients=nan_if_unsolved(a), tip_pose=nan_if_unsolved(tip_pose), cost=2.0 * solution.cost,
        rms_px=nan_if_unsolved(rms), iterations=solution.iterations, status=status,
        tip_covariance=nan_if_unsolved(tip_cov),
        coefficient_covariance=nan_if_unsolved(coefficient_cov.astype(a.dtype)),
        prior_determined=prior_determined & ~unsolved,
    )


def _pseudo_inverse(matrix: jax.Array, tip_jacobian: jax.Array) -> tuple[jax.Array, jax.Array]:
    """The pseudo-inverse of a Gauss-Newton matrix ``(n, n)`` over the directions it determines, and whether an
    undetermined direction moves the tip ``()`` (the twist of a straight arm does not: harmless)."""
    eigenvalues, eigenvectors = jnp.linalg.eigh(matrix)
    determined = eigenvalues > 1e-14 * jnp.maximum(eigenvalues[-1], jnp.finfo(jnp.float64).tiny)
    inverse = jnp.where(determined, 1.0 / jnp.where(determined, eigenvalues, 1.0), 0.0)
    tip_motion = jnp.linalg.norm(tip_jacobian @ eigenvectors, axis=0)
    deficient = jnp.any(~determined & (tip_motion > 1e-6 * jnp.max(tip_motion)))
    return (eigenvectors * inverse) @ eigenvectors.T, deficient
