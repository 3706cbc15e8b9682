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
        radius_mm: tube radius ``r``: a number, or an array broadcast against ``poses``' leading shape ``(...,)``,
            one radius per cross-section (an arm with a radius profile: ``Arm.radius_at`` of their arc lengths).

    Returns:
        ``(..., 2, 3)`` camera-frame points, ``[..., 0]`` left and ``[..., 1]`` right.

    Degenerate views stay finite: a camera on the backbone's tangent line (``d = 0``) or inside the tube
    (``d <= r``) has no silhouette; there the square root is clamped to 0 and ``d`` kept away from 0.
    """
    # In components: every quantity is one array over the batch (and jacfwd's directions), not a strided
    # (..., 3) one (measured for the reconstruction's Jacobian, 7 cross-sections, 4 directions: 2.6 -> 1.6 us a
    # frame, against the same formula with jnp.cross and sums over the last axis).
    t = [poses[..., i, 0] for i in range(3)]
    p = [poses[..., i, 3] for i in range(3)]
    along = p[0] * t[0] + p[1] * t[1] + p[2] * t[2]
    p_perp = [p[i] - along * t[i] for i in range(3)]
    d_sq = p_perp[0] ** 2 + p_perp[1] ** 2 + p_perp[2] ** 2
    d = jnp.sqrt(jnp.where(d_sq > 0.0, d_sq, 1.0))
    u = [component / d for component in p_perp]
    ratio = radius_mm / d
    grazing_sq = 1.0 - ratio**2
    grazing = jnp.where(grazing_sq > 0.0, jnp.sqrt(jnp.where(grazing_sq > 0.0, grazing_sq, 1.0)), 0.0)
    centre = [p[i] - radius_mm * ratio * u[i] for i in range(3)]
    u_cross_t = (u[1] * t[2] - u[2] * t[1], u[2] * t[0] - u[0] * t[2], u[0] * t[1] - u[1] * t[0])
    side = [radius_mm * grazing * component for component in u_cross_t]
    left = jnp.stack([centre[i] - side[i] for i in range(3)], axis=-1)
    right = jnp.stack([centre[i] + side[i] for i in range(3)], axis=-1)
    return jnp.stack([left, right], axis=-2)
