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

from ..camera import Rig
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
        offset_free: ``()`` bool, whether the outline's uniform offset is left out of the residual (where markers
            set the arm's depth: :func:`contour_residuals`; the tip's cap is then not ``kept`` either, since the
            arm may end flat or round), or its width is fitted as the arm's (the outline alone).
    """

    points: jax.Array
    valid: jax.Array
    sqrt_weight: jax.Array
    kept: jax.Array
    offset_free: jax.Array


def contour_s(length_mm: float) -> np.ndarray:
    """The ``CONTOUR_SAMPLES`` arc lengths ``(N,)`` of the side points (the base's own are fixed, left out)."""
    return np.linspace(length_mm / CONTOUR_SAMPLES, length_mm, CONTOUR_SAMPLES)


def outline_from_points(points: np.ndarray | None, on_border: np.ndarray | None, size: int,
                        sqrt_weight: float, offset_free: bool = False) -> Outline:
    """An :class:`Outline` of ``size`` points (numpy) from a detected closed outline ``(K, 2)`` and which of its
    points lie on the image border ``(K,)``; None gives an outline with no valid segment."""
    resampled, valid = resampled_loop(points, on_border, size)
    kept = np.ones(CONTOUR_POINTS, dtype=bool)
    if offset_free:  # (the tip may end flat or round, which the model does not know; markers place it)
        kept[-CAP_SAMPLES:] = False
    return Outline(resampled, valid, np.float64(sqrt_weight), kept, np.asarray(offset_free))


def resampled_loop(points: np.ndarray | None, on_border: np.ndarray | None, size: int
                   ) -> tuple[np.ndarray, np.ndarray]:
    """A closed outline ``(K, 2)`` resampled evenly along its length to ``min(K, size)`` points, padded to
    ``size`` (numpy): the points ``(size, 2)`` and which segments (point ``k`` to ``k + 1``, cyclically) are the
    arm's edge ``(size,)``: not beside a point on the image's border (``on_border (K,)``), nor padding. None (or
    fewer than 3 points) gives no valid segment."""
    out, valid = np.zeros((size, 2)), np.zeros(size, dtype=bool)
    if points is None or len(points) < 3:
        return out, valid
    closed = np.vstack([points, points[:1]])
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(closed, axis=0), axis=1))])
    count = min(size, len(points))
    at = np.linspace(0.0, arc[-1], count, endpoint=False)
    out[:count] = np.stack([np.interp(at, arc, closed[:, k]) for k in range(2)], axis=1)
    out[count:] = out[0]  # (the padding repeats the first point: the last real segment closes the loop)
    cut = np.interp(at, arc, np.concatenate([on_border, on_border[:1]]).astype(float)) > 0  # beside a border point
    valid[:count] = ~cut & ~np.roll(cut, -1)
    return out, valid


def contour_pixels(model: ShapeModel, poses: jax.Array, markers: int) -> tuple[jax.Array, jax.Array]:
    """The model's contour points ``(2 N + CAP_SAMPLES, 2)`` and whether each is visible, from the model's poses
    ``(Q, 4, 4)`` at its query points ``model.s_mm``: markers first (``markers`` of them), then the ``N`` contour
    arc lengths, the tip last. Each cross-section has the radius at its own arc length, the cap the tip's. Through
    a :class:`~softshape_jax.camera.Rig`, every camera's ``(V, P, 2)`` and ``(V, P)``, each camera's silhouette
    from its own centre."""
    if not isinstance(model.camera, Rig):
        return _view_contour(model, model.camera, poses, markers)
    views = [_view_contour(model, camera, transform @ poses, markers)
             for camera, transform in zip(model.camera.cameras, model.camera.from_first, strict=True)]
    return jnp.stack([pixels for pixels, _ in views]), jnp.stack([visible for _, visible in views])


def _view_contour(model: ShapeModel, camera, poses: jax.Array, markers: int) -> tuple[jax.Array, jax.Array]:
    s_mm = model.s_mm
    sides = edge_points(model, poses[markers:-1], s_mm[markers:-1]).reshape(-1, 3)  # (2N, 3)
    tip_radius = model.arm.section_radii(jnp.asarray(s_mm[-1], poses.dtype))
    points = jnp.concatenate([sides, cap_points(poses[-1], tip_radius, camera)])
    return camera.project(points), camera.visible(points)


def cap_points(tip: jax.Array, radius_mm, camera) -> jax.Array:
    """``CAP_SAMPLES`` points ``(C, 3)`` of the rim of the tip ``(4, 4)`` (camera frame), from the left silhouette
    point to the right one along the arc that bounds the image: with the spec's ``t``, ``u``, ``d``, the rim is
    ``p + r (cos f (-u) + sin f (u x t))``, the silhouette points at ``f = +-acos(r / d)``; of the two arcs
    between them, the one whose middle projects farther from the body just behind the tip."""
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
    # From the left silhouette point (f = -half) to the right one (f = +half), either way round.
    angle = jnp.where(near, half * fraction, jnp.pi - (jnp.pi - half) * fraction)
    return p + radius_mm * (jnp.cos(angle)[:, None] * (-u) + jnp.sin(angle)[:, None] * side)


def compared(visible: jax.Array, outline: Outline) -> jax.Array:
    """``(P,)`` bool: which contour points meet ``outline``: visible, kept, and the outline has a valid segment.
    Every camera's ``(V, P)`` for ``visible (V, P)`` and an outline per camera (an :class:`Outline` whose leaves
    have a leading camera axis)."""
    return visible & jnp.any(outline.valid, axis=-1, keepdims=True) & outline.kept


def contour_residuals(pixels: jax.Array, visible: jax.Array, outline: Outline) -> jax.Array:
    """:func:`camera_contour_residuals` of one camera, or of every camera (``pixels (V, P, 2)``, ``visible (V, P)``,
    an outline per camera), camera-major ``(2 V P,)``."""
    if pixels.ndim == 2:
        return camera_contour_residuals(pixels, visible, outline)
    return jax.vmap(camera_contour_residuals)(pixels, visible, outline).reshape(-1)


def _nearest_segments(pixels: jax.Array, a: jax.Array, edge: jax.Array, safe: jax.Array, valid: jax.Array
                      ) -> jax.Array:
    """The index ``(P,)`` of each point's nearest valid segment ``a_k + t edge_k``, ``t`` in ``[0, 1]``."""
    along = jnp.clip(jnp.einsum("pkc,kc->pk", pixels[:, None, :] - a[None], edge) / safe, 0.0, 1.0)
    closest = a[None] + along[..., None] * edge[None]  # (P, K, 2)
    distance_sq = jnp.where(valid[None], jnp.sum((pixels[:, None, :] - closest) ** 2, axis=-1), jnp.inf)
    return jnp.argmin(distance_sq, axis=1)


def camera_contour_residuals(pixels: jax.Array, visible: jax.Array, outline: Outline) -> jax.Array:
    """One camera's weighted offsets ``(2 P,)`` of the model's contour points ``(P, 2)`` from the nearest valid outline
    segment, less the outline's uniform offset where it is ``offset_free``; 0 for points not visible or where the
    outline has no valid segment.

    The uniform offset is the median, over the compared points, of their signed distances along the outline's
    outward normal (differentiable: the median point's own distance). A mask grown or shrunk by a pixel or two (a
    segmentation's bias) moves every outline point alike, and read as the arm's width it moves the arm in depth:
    by 3 % of its distance for 2 px of a 60 px wide arm. Beside markers, which set the depth, the outline then
    sets where the arm lies in the image and how it turns, not how far it is (measured on the independent
    renderer's thick arm, one view, five markers, masks grown by 2 px: ``pwc8``'s mean tip error 2.29 mm on the
    markers, 8.14 mm with the outline's width fitted, 2.36 mm with its offset left free). Alone, the outline's
    width is the only depth cue in one view, and is fitted."""
    a = outline.points
    b = jnp.roll(outline.points, -1, axis=0)
    edge = b - a
    length_sq = jnp.sum(edge * edge, axis=1)
    safe = jnp.where(length_sq > 0.0, length_sq, 1.0)
    nearest = _nearest_segments(jax.lax.stop_gradient(pixels), a, edge, safe, outline.valid)
    # (The search over every segment carries no derivative: only the nearest one's offset is differentiated,
    # so a Jacobian costs P n, not P K n.)
    along = jnp.clip(jnp.sum((pixels - a[nearest]) * edge[nearest], axis=1) / safe[nearest], 0.0, 1.0)
    offset = pixels - (a[nearest] + along[:, None] * edge[nearest])
    # The outward normal of the nearest segment: the loop's turning sense from its signed area (shoelace).
    area = jnp.sum(jnp.where(outline.valid, a[:, 0] * b[:, 1] - b[:, 0] * a[:, 1], 0.0))
    direction = edge[nearest] / jnp.sqrt(safe[nearest])[:, None]
    normal = jnp.sign(jnp.where(area != 0.0, area, 1.0)) * jnp.stack([direction[:, 1], -direction[:, 0]], axis=1)
    counted = compared(visible, outline)
    signed = jnp.where(counted, jnp.sum(offset * normal, axis=1), jnp.nan)
    uniform = jnp.where(outline.offset_free, jnp.nan_to_num(jnp.nanmedian(signed)), 0.0)
    offset = offset - uniform * normal
    return (outline.sqrt_weight * jnp.where(counted[:, None], offset, 0.0)).reshape(-1)

