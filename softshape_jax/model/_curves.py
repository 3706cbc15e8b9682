"""Two-sided observation models of a detected curve, view by view: the arm's projected centre line against a
mask's centre line (``centreline``: a mask whose width is not the arm's diameter, a thin robot drawn as a band),
or the arm's projected outline (both silhouette edges, the tip's cap and the base's section) against the mask's
outline (``contour`` in several views: a silhouette mask).

A one-sided fit (each model point to its nearest detected point) has a minimum wherever the model explains part
of the mask: the model may cover the straight half of a J and leave its hook unexplained. So both directions are
measured, as iterative-closest-point fits re-find correspondences each step:

- *model to data*: each visible model point ``m_q`` (the backbone, or the outline, projected at ``Q`` arc
  lengths) against the nearest valid segment of the detected polyline;
- *data to model*: each detected point ``d_k`` against the nearest segment of the projected model polyline
  (coverage: a part of the mask no model segment reaches costs its distance);
- *the tip*: the projected tip against the centre line's far end, where that end is the arm's (not cut by the
  image's border); an outline has its tip's cap instead.

Each direction's squared distances are summed with weight ``CURVE_WEIGHT / count``, so that a direction counts
the same however densely either curve is sampled, and a view counts the same however long its curve is in the
image. The nearest-segment choice is piecewise constant; between switches the residual is differentiable and its
Jacobian is the point-to-line projection (ICP's point-to-plane form).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..camera import Rig
from ._contour import CAP_SAMPLES, cap_points, resampled_loop
from ._silhouette import silhouette

CURVE_WEIGHT = 200.0
"""Total weight of each direction of each view (pixels^2 per squared pixel): the centre line's resampled points,
so that a pixel of mean misfit weighs as much as it would point by point, against the strain prior's px^2 per
rad^2."""
TIP_WEIGHT = 10.0
"""Weight of the tip's offset from the centre line's end (as ten detected points: the skeleton's end lies within
a few pixels of the band's end, so it guides rather than dictates)."""


class Curve(NamedTuple):
    """One view's detected centre line, as the residual sees it (traced; padded to ``K`` points).

    Attributes:
        points: ``(K, 2)`` pixels: a centre line ordered from the base's end, or a closed outline.
        valid: ``(K,)`` bool, real points (not padding).
        segments: ``(K,)`` bool, which segments (point ``k`` to ``k + 1``, cyclically) are the detected curve's:
            a centre line's between real points; an outline's where it is the arm's edge (not the image's border).
        end: ``(2,)`` the tip's end of the centre line.
        end_seen: ``()`` bool, whether that end is the arm's tip (not where the image's border cuts the arm;
            False for an outline, whose tip is its cap).
        width_px: ``()`` the mask's mean width (pixels): where the projected curve turns more tightly than the
            band's half-width, the band's skeleton cuts the corner by up to a fraction of it.
    """

    points: jax.Array
    valid: jax.Array
    segments: jax.Array
    end: jax.Array
    end_seen: jax.Array
    width_px: jax.Array


def curve_from_points(points: np.ndarray | None, tip_on_border: bool, size: int, width_px: float = 0.0) -> Curve:
    """A :class:`Curve` of ``size`` points (numpy) from an ordered centre line ``(K, 2)`` (resampled evenly to at
    most ``size`` points) of a band ``width_px`` wide; None gives a view with no curve."""
    out, valid = np.zeros((size, 2)), np.zeros(size, dtype=bool)
    if points is None or len(points) < 2:
        return Curve(out, valid, valid.copy(), np.zeros(2), np.asarray(False), np.float64(width_px))
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
    count = min(size, len(points))
    at = np.linspace(0.0, arc[-1], count)
    out[:count] = np.stack([np.interp(at, arc, points[:, k]) for k in range(2)], axis=1)
    out[count:] = out[count - 1]
    valid[:count] = True
    segments = valid & np.roll(valid, -1)
    segments[-1] = False
    return Curve(out, valid, segments, out[count - 1].copy(), np.asarray(not tip_on_border), np.float64(width_px))


def outline_curve(points: np.ndarray | None, on_border: np.ndarray | None, size: int, width_px: float = 0.0
                  ) -> Curve:
    """A :class:`Curve` of ``size`` points (numpy) from a closed outline ``(K, 2)`` (resampled evenly to at most
    ``size`` points) and which of its points lie on the image's border ``(K,)``: the segments beside a border
    point are not the arm's edge. None gives a view with no curve."""
    out, segments = resampled_loop(points, on_border, size)
    valid = np.zeros(size, dtype=bool)
    valid[:min(size, 0 if points is None or len(points) < 3 else len(points))] = True
    return Curve(out, valid, segments, np.zeros(2), np.asarray(False), np.float64(width_px))


def nearest_offsets(points: jax.Array, polyline: jax.Array, segment_valid: jax.Array) -> jax.Array:
    """Offsets ``(P, 2)`` of ``points (P, 2)`` from their nearest point on the valid segments of ``polyline``
    ``(K, 2)`` (segment ``k`` runs from point ``k`` to ``k + 1``; ``segment_valid (K,)``, the last one False for
    an open polyline); 0 where no segment is valid.

    The nearest segment is chosen on squared distances (:func:`_segment_distances_sq`), and only the chosen
    segment's closest point is formed: the ``(P, K)`` search then moves scalars, not points (measured under
    ``vmap`` on XLA:CPU: 6x faster than forming every closest point)."""
    a, edge = polyline, jnp.roll(polyline, -1, axis=0) - polyline
    safe = jnp.where(jnp.sum(edge * edge, axis=1) > 0.0, jnp.sum(edge * edge, axis=1), 1.0)
    distance_sq = _segment_distances_sq(jax.lax.stop_gradient(points), jax.lax.stop_gradient(polyline))
    distance_sq = jnp.where(segment_valid[None], distance_sq, jnp.inf)
    # The first nearest segment by a min and a compare: XLA:CPU runs argmin's variadic reduction 2-3x slower.
    ties = distance_sq <= jnp.min(distance_sq, axis=1, keepdims=True)
    nearest = jnp.min(jnp.where(ties, jnp.arange(a.shape[0]), a.shape[0] - 1), axis=1)
    start, direction = a[nearest], edge[nearest]
    t = jnp.clip(jnp.sum((points - start) * direction, axis=1) / safe[nearest], 0.0, 1.0)
    offset = points - (start + t[:, None] * direction)
    return jnp.where(jnp.any(segment_valid), offset, 0.0)


def _segment_distances_sq(points: jax.Array, polyline: jax.Array) -> jax.Array:
    """Squared distances ``(P, K)`` of ``points (P, 2)`` from the segments of ``polyline (K, 2)`` (segment ``k``
    from point ``k`` to ``k + 1``, cyclically), as ``|p - a|^2 - t (2 (p - a).e - t |e|^2)`` with ``t`` the clipped
    position along the segment: matrix products of scalars, no ``(P, K, 2)`` closest points."""
    a, edge = polyline, jnp.roll(polyline, -1, axis=0) - polyline
    length_sq = jnp.sum(edge * edge, axis=1)
    relative_sq = jnp.sum(points**2, axis=1)[:, None] - 2.0 * points @ a.T + jnp.sum(a * a, axis=1)[None]
    dot = points @ edge.T - jnp.sum(a * edge, axis=1)[None]  # (p - a).e
    along = jnp.clip(dot / jnp.where(length_sq > 0.0, length_sq, 1.0), 0.0, 1.0)
    return relative_sq - along * (2.0 * dot - along * length_sq)


def open_segments(valid: jax.Array) -> jax.Array:
    """``(K,)`` which segments of an open polyline with valid points ``valid (K,)`` join two valid points."""
    return valid & jnp.roll(valid, -1) & (jnp.arange(valid.shape[0]) < valid.shape[0] - 1)


def _in_each_camera(camera, poses: jax.Array) -> list[tuple[Any, jax.Array]]:
    """Each camera with ``poses (Q, 4, 4)`` (the first camera's frame) in its own frame."""
    if not isinstance(camera, Rig):
        return [(camera, poses)]
    return [(view, transform @ poses) for view, transform in zip(camera.cameras, camera.from_first, strict=True)]


def centre_line_pixels(camera, poses: jax.Array) -> tuple[jax.Array, jax.Array]:
    """The backbone ``poses (Q, 4, 4)`` (first camera's frame) projected into every camera: pixels ``(V, Q, 2)``
    and whether each is visible ``(V, Q)``."""
    views = [(view, moved[:, :3, 3]) for view, moved in _in_each_camera(camera, poses)]
    return (jnp.stack([view.project(points) for view, points in views]),
            jnp.stack([view.visible(points) for view, points in views]))


def outline_pixels(model, poses: jax.Array) -> tuple[jax.Array, jax.Array]:
    """The arm's outline in every camera, from its cross-sections ``poses (Q, 4, 4)`` (first camera's frame) at
    ``model.s_mm`` (base first, tip last): the left silhouette points from the base to the tip, the tip's cap
    (``CAP_SAMPLES``), the right ones back to the base, a closed loop (the base's section joins them): pixels
    ``(V, 2 Q + C, 2)`` and whether each is visible ``(V, 2 Q + C)``."""
    s_mm = jnp.asarray(model.s_mm, poses.dtype)
    radii = jnp.broadcast_to(model.arm.section_radii(s_mm), poses.shape[:1])
    along = jnp.concatenate([s_mm, jnp.full(CAP_SAMPLES, s_mm[-1]), s_mm[::-1]])  # each point's arc length
    pixels, visible = [], []
    for view, moved in _in_each_camera(model.camera, poses):
        sides = silhouette(moved, radii)  # (Q, 2, 3)
        points = jnp.concatenate([sides[:, 0], cap_points(moved[-1], radii[-1], view), sides[::-1, 1]])
        projected = view.project(points)
        left, right = projected[: len(radii)], projected[::-1][: len(radii)]
        hidden = _inside_own_band(projected, along, 0.5 * (left + right), 0.5 * jnp.linalg.norm(left - right, axis=-1),
                                  s_mm, 4.0 * model.arm.max_radius_mm)
        pixels.append(projected)
        visible.append(view.visible(points) & ~hidden)
    return jnp.stack(pixels), jnp.stack(visible)


def _inside_own_band(points: jax.Array, points_s: jax.Array, centre: jax.Array, half_width: jax.Array,
                     centre_s: jax.Array, apart_mm: float) -> jax.Array:
    """``(P,)`` bool: which outline points ``(P, 2)`` (at arc lengths ``points_s (P,)``) lie more than a pixel
    inside the projected band of a part of the arm at least ``apart_mm`` away along it: the band's middle ``(Q, 2)``
    at ``centre_s (Q,)`` with its half-widths ``(Q,)``. Where the arm crosses itself in the image, such
    points are inside the mask, not on its outline, and are not compared with it."""
    points, centre, half_width = jax.lax.stop_gradient((points, centre, half_width))  # (a choice, like nearest's)
    distance_sq = _segment_distances_sq(points, centre)[:, :-1]  # (P, Q - 1)
    reach = jnp.minimum(half_width[:-1], half_width[1:]) - 1.0
    apart = jnp.abs(points_s[:, None] - 0.5 * (centre_s[:-1] + centre_s[1:])[None]) > apart_mm
    return jnp.any(apart & (distance_sq < jnp.where(reach > 0.0, reach, 0.0)[None] ** 2), axis=1)


class CurveMisfit(NamedTuple):
    """Both directions' offsets of one view (pixels, unweighted).

    Attributes:
        model_to_data: ``(Q, 2)`` each model point's offset from the detected curve.
        model_counted: ``(Q,)`` bool, which of them count (visible, and the view has a curve).
        data_to_model: ``(K, 2)`` each detected point's offset from the model's polyline.
        data_counted: ``(K,)`` bool.
    """

    model_to_data: jax.Array
    model_counted: jax.Array
    data_to_model: jax.Array
    data_counted: jax.Array


def curve_misfit(pixels: jax.Array, visible: jax.Array, curve: Curve, closed: bool = False) -> CurveMisfit:
    """One view's :class:`CurveMisfit` from the model's projected polyline ``(Q, 2)``, visible ``(Q,)``: its centre
    line, or (``closed``, static) its closed outline (:func:`outline_pixels`)."""
    model_segments = visible & jnp.roll(visible, -1) if closed else open_segments(visible)
    on_curve = curve.valid & (curve.segments | jnp.roll(curve.segments, 1))  # (a point of a detected segment)
    return CurveMisfit(nearest_offsets(pixels, curve.points, curve.segments),
                       visible & jnp.any(curve.segments),
                       nearest_offsets(curve.points, pixels, model_segments),
                       on_curve & jnp.any(model_segments))


def curve_residuals(pixels: jax.Array, visible: jax.Array, curve: Curve, closed: bool = False) -> jax.Array:
    """One view's weighted two-sided residuals ``(2 Q + 2 K + 2,)`` (see the module docstring) from the model's
    projected polyline ``(Q, 2)`` (a centre line base first, tip last; or, ``closed``, an outline) and its
    visibility ``(Q,)``."""
    misfit = curve_misfit(pixels, visible, curve, closed)

    def scaled(offsets, counted):
        weight = jnp.sqrt(CURVE_WEIGHT / jnp.maximum(jnp.sum(counted), 1))
        return (weight * jnp.where(counted[:, None], offsets, 0.0)).reshape(-1)

    tip_seen = curve.end_seen & visible[-1] & jnp.any(curve.segments)
    tip = jnp.sqrt(TIP_WEIGHT) * jnp.where(tip_seen, pixels[-1] - curve.end, 0.0)
    return jnp.concatenate([scaled(misfit.model_to_data, misfit.model_counted),
                            scaled(misfit.data_to_model, misfit.data_counted), tip])
