"""The observation model of marker edges: one frame's observed left/right edge pixels at the markers, and the
weighted pixel residuals of a predicted shape against them (seed eq. for ``f(A; I, X0)``, Sec. III-B)."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ._contour import Outline, compared, contour_pixels, contour_residuals
from ._forward import ShapeModel, edge_pixels, num_views, poses_single


class FrameData(NamedTuple):
    """One frame's observations, as the residual sees them (all traced).

    Attributes:
        pixels: ``(V M, 2, 2)`` observed ``[marker, side, uv]``, 0 where unobserved: each of the model's ``V``
            cameras' ``M`` markers in turn (``V = 1`` for one camera).
        observed: ``(V M, 2)`` bool mask.
        sqrt_weights: ``(V M,)`` square roots of the marker weights.
        base_pose: ``(4, 4)`` camera-from-base ``X0`` (the first camera's, for a rig).
        outline: the detected outline the contour is fitted to (:class:`Outline`), or None (markers only; a
            static choice: frames with and without one are different programs).
        coefficient_prior: a Gaussian on the coefficients from other sensors (:class:`CoefficientPrior`, e.g. the
            actuation inputs' prediction), or None (a static choice, like ``outline``).
    """

    pixels: jax.Array
    observed: jax.Array
    sqrt_weights: jax.Array
    base_pose: jax.Array
    outline: Outline | None = None
    coefficient_prior: CoefficientPrior | None = None


class CoefficientPrior(NamedTuple):
    """A Gaussian ``N(mean, Sigma)`` on one frame's coefficients, as the residual ``factor (a - mean)`` with
    ``factor^T factor = Sigma^-1`` (so its squared norm is the Mahalanobis distance). A zero ``factor`` is no
    prior: a batch whose frames mix both keeps one program.

    Attributes:
        mean: ``(n,)`` coefficients.
        factor: ``(n, n)``.
    """

    mean: jax.Array
    factor: jax.Array


def prior_residuals(coefficients: jax.Array, prior: CoefficientPrior) -> jax.Array:
    """The prior's residuals ``(n,)``: ``factor (a - mean)``."""
    return prior.factor @ (coefficients - prior.mean)


def default_weights(markers_s_mm: np.ndarray, length_mm: float) -> np.ndarray:
    """The paper's linearly growing marker weights: ``0.1 + s / L``; ``(M,) -> (M,)``."""
    return 0.1 + np.asarray(markers_s_mm, np.float64) / length_mm


def edge_residuals(model: ShapeModel, coefficients: jax.Array, frame: FrameData) -> jax.Array:
    """Weighted pixel residuals ``(V M * 2 * 2,)``: ``sqrt(w_m) (P_k(X(s_m)) - y_k(s_m))``, 0 where unobserved.

    ``model`` reports poses at the markers first (it may report more points after them, e.g. the tip).
    """
    return edge_residuals_from_poses(model, poses_single(model, coefficients, frame.base_pose), frame)


def observation_residuals(model: ShapeModel, poses: jax.Array, frame: FrameData) -> jax.Array:
    """Every weighted residual of the image observations from the model's poses ``(Q, 4, 4)``: the marker edges
    ``(4 V M,)``, then, where the frame has an outline, the contour points ``(2 V P,)``, camera-major (``model``
    then reports markers, contour arc lengths and the tip, in that order)."""
    markers = edge_residuals_from_poses(model, poses, frame)
    if frame.outline is None:
        return markers
    pixels, visible = contour_pixels(model, poses, frame.pixels.shape[0] // num_views(model))
    return jnp.concatenate([markers, contour_residuals(pixels, visible, frame.outline)])


def observation_counts(model: ShapeModel, poses: jax.Array, frame: FrameData) -> tuple[jax.Array, jax.Array]:
    """Per residual row ``(R,)`` of :func:`observation_residuals`, its weight (square of its ``sqrt`` weight) and
    whether it is an observation (an observed edge or a visible contour point with an outline to meet)."""
    weights = jnp.repeat(frame.sqrt_weights**2, 4)
    counted = jnp.repeat(frame.observed.reshape(-1), 2)
    if frame.outline is None:
        return weights, counted
    _, visible = contour_pixels(model, poses, frame.pixels.shape[0] // num_views(model))
    seen = compared(visible, frame.outline)
    point_weights = jnp.broadcast_to(jnp.asarray(frame.outline.sqrt_weight)[..., None] ** 2, seen.shape)
    return (jnp.concatenate([weights, jnp.repeat(point_weights.reshape(-1), 2)]),
            jnp.concatenate([counted, jnp.repeat(seen.reshape(-1), 2)]))


def edge_residuals_from_poses(model: ShapeModel, poses: jax.Array, frame: FrameData) -> jax.Array:
    """:func:`edge_residuals` from the model's poses ``(Q, 4, 4)``, markers first: ``(4 V M,)``."""
    markers = frame.pixels.shape[0] // num_views(model)
    predicted = edge_pixels(model, poses[:markers], model.s_mm[:markers])
    difference = jnp.where(frame.observed[..., None], predicted - frame.pixels, 0.0)
    return (frame.sqrt_weights[:, None, None] * difference).reshape(-1)
