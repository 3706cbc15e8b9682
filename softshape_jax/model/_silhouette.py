"""The arm's silhouette: left and right edge points of a circular cross-section seen from the camera.

Exactly the tangent-ray formula of ``shared/spec/dataset-format.md`` (the seed's ``P_l``, ``P_r``, whose
explicit form the paper leaves open): with ``t = R e1``, ``p_perp = p - (p . t) t``, ``d = |p_perp|``,
``u = p_perp / d``,

    right = p + r (-(r / d) u + sqrt(1 - r^2 / d^2) (u x t))
    left  = p + r (-(r / d) u - sqrt(1 - r^2 / d^2) (u x t))

These are the points of the cross-section circle whose rays from the camera centre graze the tube.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def silhouette(poses: jax.Array, radius_mm: float | jax.Array) -> jax.Array:
    """Left and right silhouette points of cross-sections at ``poses``.

    Args:
        poses: ``(..., 4, 4)`` camera-from-body transforms of the cross-sections.
        radius_mm: tube radius ``r``.

    Returns:
        ``(..., 2, 3)`` camera-frame points, ``[..., 0]`` left and ``[..., 1]`` right.

    Degenerate views stay finite: a camera on the backbone's tangent line (``d = 0``) or inside the tube
    (``d <= r``) has no silhouette; there the square root is clamped to 0 and ``d`` kept away from 0.
    """
    rot, p = poses[..., :3, :3], poses[..., :3, 3]
    t = rot[..., :, 0]
    p_perp = p - jnp.sum(p * t, axis=-1, keepdims=True) * t
    d_sq = jnp.sum(p_perp * p_perp, axis=-1, keepdims=True)
    d = jnp.sqrt(jnp.where(d_sq > 0.0, d_sq, 1.0))
    u = p_perp / d
    ratio = radius_mm / d
    grazing_sq = 1.0 - ratio**2
    grazing = jnp.where(grazing_sq > 0.0, jnp.sqrt(jnp.where(grazing_sq > 0.0, grazing_sq, 1.0)), 0.0)
    centre = p - radius_mm * ratio * u
    side = radius_mm * grazing * jnp.cross(u, t)
    return jnp.stack([centre - side, centre + side], axis=-2)
