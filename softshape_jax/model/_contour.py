"""The observation model of the whole outline: the arm's projected silhouette, densely sampled, against the
outline detected in the image (the seed's "entire projected curve rather than only the markers", Sec. V).

The model's side points are the left/right silhouette points (the spec's tangent-ray formula) at
``CONTOUR_SAMPLES`` arc lengths, and the tip's end cap adds ``CAP_SAMPLES`` points of the rim arc between the
two tip silhouette points that bounds the image (the arc whose middle projects farther from the arm's body).
Each point's residual is its offset from the nearest point of the detected outline, a closed polyline whose
segments on the image border (where the image cuts the arm, not its edge) are left out, and so are the model
points an :class:`Outline` marks as not ``kept`` (occluded: see the reconstruction's trimming). The nearest segment is a
piecewise-constant choice, so the residual is differentiable wherever that choice does not switch, and its
Jacobian is the projection onto the outline's normal: Gauss-Newton sees point-to-line distances (ICP's
point-to-plane form). A model point out of the camera's view or image costs nothing.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ._forward import ShapeModel, edge_points

CONTOUR_SAMPLES = 32
"""Arc lengths per side at which the silhouette is compared with the outline (evenly over ``(0, L]``)."""
CAP_SAMPLES = 7
"""Points of the tip's end-cap arc compared with the outline."""
CONTOUR_POINTS = 2 * CONTOUR_SAMPLES + CAP_SAMPLES
"""The model's contour points: both sides' at the ``CONTOUR_SAMPLES`` arc lengths, then the tip's cap."""
MAX_OUTLINE_POINTS = 400
"""Detected outlines are resampled to at most this many points (evenly along their length)."""


class Outline(NamedTuple):
    """A frame's detected outline, as the residual sees it (all traced; padded to a common ``K``).

    Attributes:
        points: ``(K, 2)`` a closed polyline of outline pixels.
        valid: ``(K,)`` bool, whether the segment from point ``k`` to ``k + 1`` (cyclic) is the arm's edge.
        sqrt_weight: ``()`` square root of each contour point's weight against a marker edge's.
        kept: ``(P,)`` bool, which of the model's ``CONTOUR_POINTS`` contour points are compared with the
            outline (all, until a fit finds some of them hidden: the arm behind its mount, an occluder).
    """

    points: jax.Array
    valid: jax.Array
    sqrt_weight: jax.Array
    kept: jax.Array


def contour_s(length_mm: float) -> np.ndarray:
    """The ``CONTOUR_SAMPLES`` arc lengths ``(N,)`` of the side points (the base's own are fixed, left out)."""
    return np.linspace(length_mm / CONTOUR_SAMPLES, length_mm, CONTOUR_SAMPLES)


def outline_from_points(points: np.ndarray | None, on_border: np.ndarray | None, size: int,
                        sqrt_weight: float) -> Outline:
    """An :class:`Outline` of ``size`` points (numpy) from a detected closed outline ``(K, 2)`` and which of its
    points lie on the image border ``(K,)``; None gives an outline with no valid segment."""
    if points is None or len(points) < 3:
        return Outline(np.zeros((size, 2)), np.zeros(size, dtype=bool), np.float64(sqrt_weight),
                       np.ones(CONTOUR_POINTS, dtype=bool))
    closed = np.vstack([points, points[:1]])
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(closed, axis=0), axis=1))])
    count = min(size, len(points))
    at = np.linspace(0.0, arc[-1], count, endpoint=False)
    resampled = np.stack([np.interp(at, arc, closed[:, k]) for k in range(2)], axis=1)
    border = np.concatenate([on_border, on_border[:1]]).astype(float)
    cut = np.interp(at, arc, border) > 0  # a resampled point beside a border point
    valid = ~cut & ~np.roll(cut, -1)
    out_points, out_valid = np.zeros((size, 2)), np.zeros(size, dtype=bool)
    out_points[:count], out_valid[:count] = resampled, valid
    out_points[count:] = resampled[-1]
    if count < size:
        out_valid[count - 1] = False  # the padding does not close the loop: its last real segment goes nowhere
    return Outline(out_points, out_valid, np.float64(sqrt_weight), np.ones(CONTOUR_POINTS, dtype=bool))


def contour_pixels(model: ShapeModel, poses: jax.Array, markers: int) -> tuple[jax.Array, jax.Array]:
    """The model's contour points ``(2 N + CAP_SAMPLES, 2)`` and whether each is visible, from the model's poses
    ``(Q, 4, 4)`` at its query points ``model.s_mm``: markers first (``markers`` of them), then the ``N`` contour
    arc lengths, the tip last. Each cross-section has the radius at its own arc length, the cap the tip's."""
    s_mm = model.s_mm
    sides = edge_points(model, poses[markers:-1], s_mm[markers:-1]).reshape(-1, 3)  # (2N, 3)
    tip_radius = model.arm.section_radii(jnp.asarray(s_mm[-1], poses.dtype))
    points = jnp.concatenate([sides, _cap_points(poses[-1], tip_radius, model.camera)])
    return model.camera.project(points), model.camera.visible(points)


def _cap_points(tip: jax.Array, radius_mm, camera) -> jax.Array:
    """``CAP_SAMPLES`` points ``(C, 3)`` of the tip's rim, on the arc from one silhouette point to the other that
    bounds the image: with the spec's ``t``, ``u``, ``d``, the rim is ``p + r (cos f (-u) + sin f (u x t))``,
    the silhouette points at ``f = +-acos(r / d)``; of the two arcs between them, the one whose middle projects
    farther from the body just behind the tip."""
    rot, p = tip[:3, :3], tip[:3, 3]
    t = rot[:, 0]
    p_perp = p - jnp.dot(p, t) * t
    d_sq = jnp.dot(p_perp, p_perp)
    d = jnp.sqrt(jnp.where(d_sq > 0.0, d_sq, 1.0))
    u, side = p_perp / d, jnp.cross(p_perp / d, t)
    half = jnp.arccos(jnp.clip(radius_mm / d, 0.0, 1.0 - 1e-9))  # d <= r: no silhouette, a closed rim
    body = camera.project(p - 2.0 * radius_mm * t)
    near_middle, far_middle = camera.project(p - radius_mm * u), camera.project(p + radius_mm * u)
    near = jnp.sum((near_middle - body) ** 2) >= jnp.sum((far_middle - body) ** 2)
    fraction = jnp.linspace(-1.0, 1.0, CAP_SAMPLES, dtype=tip.dtype)
    angle = jnp.where(near, half * fraction, jnp.pi + (jnp.pi - half) * fraction)
    return p + radius_mm * (jnp.cos(angle)[:, None] * (-u) + jnp.sin(angle)[:, None] * side)


def compared(visible: jax.Array, outline: Outline) -> jax.Array:
    """``(P,)`` bool: which contour points meet ``outline``: visible, kept, and the outline has a valid segment."""
    return visible & jnp.any(outline.valid) & outline.kept


def contour_residuals(pixels: jax.Array, visible: jax.Array, outline: Outline) -> jax.Array:
    """Weighted offsets ``(2 P,)`` of the model's contour points ``(P, 2)`` from the nearest valid outline
    segment; 0 for points not visible or where the outline has no valid segment."""
    a = outline.points
    b = jnp.roll(outline.points, -1, axis=0)
    edge = b - a
    length_sq = jnp.sum(edge * edge, axis=1)
    safe = jnp.where(length_sq > 0.0, length_sq, 1.0)
    along = jnp.clip(jnp.einsum("pkc,kc->pk", pixels[:, None, :] - a[None], edge) / safe, 0.0, 1.0)
    closest = a[None] + along[..., None] * edge[None]  # (P, K, 2)
    distance_sq = jnp.where(outline.valid[None], jnp.sum((pixels[:, None, :] - closest) ** 2, axis=-1), jnp.inf)
    nearest = jnp.argmin(distance_sq, axis=1)
    offset = pixels - jnp.take_along_axis(closest, nearest[:, None, None], axis=1)[:, 0]
    return (outline.sqrt_weight * jnp.where(compared(visible, outline)[:, None], offset, 0.0)).reshape(-1)
