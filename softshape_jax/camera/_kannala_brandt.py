"""OpenCV's fisheye camera, Kannala-Brandt (``cv2.fisheye.projectPoints``), extended beyond 90 degrees."""

from __future__ import annotations

import dataclasses
from typing import ClassVar

import jax
import jax.numpy as jnp

from .._cache import jit
from .._pytree import static_field
from ._common import (
    CameraBase,
    apply_K,
    camera_matrix,
    checked_numbers,
    increasing_up_to,
    invert_K,
    polish,
    positive_int,
    safe_hypot,
)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True, eq=False)
class KannalaBrandt(CameraBase):
    """OpenCV's fisheye camera (Kannala-Brandt), as ``cv2.fisheye.projectPoints``, extended beyond 90 degrees.

    ``theta = atan2(rho, z)`` is the angle from the axis (any, up to 180 degrees),
    ``theta_d = theta (1 + k1 theta^2 + k2 theta^4 + k3 theta^6 + k4 theta^8)``, and the pixel is ``K``
    applied to ``(theta_d / rho) (x, y)``, with skew ``alpha = K[0, 1] / fx``: ``u = fx (x + alpha y) + cx``.
    Build one with ``kannala_brandt_from_opencv``.

    Attributes:
        K: ``(3, 3)`` camera matrix.
        D: ``(4,)`` ``k1, k2, k3, k4``.
        width, height: image size in pixels (static).
    """

    model: ClassVar[str] = "kannala_brandt"

    K: jax.Array
    D: jax.Array
    width: int = static_field()
    height: int = static_field()

    def _distortion_factor(self, theta: jax.Array) -> jax.Array:
        """``theta_d / theta`` ``(...)``."""
        k1, k2, k3, k4 = self.D
        t2 = theta * theta
        return 1 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4)))

    def _distortion_slope(self, theta: jax.Array) -> jax.Array:
        """``d theta_d / d theta`` ``(...)``."""
        k1, k2, k3, k4 = self.D
        t2 = theta * theta
        return 1 + t2 * (3 * k1 + t2 * (5 * k2 + t2 * (7 * k3 + t2 * 9 * k4)))

    @jit
    def in_field_of_view(self, points: jax.Array) -> jax.Array:
        """Whether points ``(..., 3)`` are off the backward axis where ``theta_d(theta)`` still increases."""
        theta = jnp.arctan2(jnp.hypot(points[..., 0], points[..., 1]), points[..., 2])
        nonzero = jnp.any(points != 0, axis=-1)
        return nonzero & (theta < jnp.pi) & increasing_up_to(self._distortion_slope, theta)

    @jit
    def project(self, points: jax.Array) -> jax.Array:
        """Points ``(..., 3)`` -> pixels ``(..., 2)``, as ``cv2.fisheye.projectPoints`` for ``z > 0``."""
        x, y, z = points[..., 0], points[..., 1], points[..., 2]
        rho, on_axis = safe_hypot(x, y)
        theta = jnp.arctan2(rho, z)
        # On the axis theta / rho -> 1 / z in front; behind, the direction is undefined: the centre.
        axis_limit = 1.0 / jnp.where(z > 0, z, 1.0)
        theta_per_rho = jnp.where(on_axis, axis_limit, theta / jnp.where(on_axis, 1.0, rho))
        scale = theta_per_rho * self._distortion_factor(theta)
        return apply_K(self.K, scale[..., None] * points[..., :2])

    @jit
    def unproject(self, uv: jax.Array) -> jax.Array:
        """Pixels ``(..., 2)`` -> unit rays ``(..., 3)``, inverting ``theta_d(theta)`` by Newton's method."""
        xy = invert_K(self.K, uv)  # theta_d times the unit direction
        theta_d, at_centre = safe_hypot(xy[..., 0], xy[..., 1])
        theta = polish(KannalaBrandt._undistort_step, self, theta_d, theta_d)
        sin_per_theta_d = jnp.where(at_centre, 1.0, jnp.sin(theta) / jnp.where(at_centre, 1.0, theta_d))
        return jnp.concatenate([sin_per_theta_d[..., None] * xy, jnp.cos(theta)[..., None]], axis=-1)

    def _undistort_step(self, theta: jax.Array, theta_d: jax.Array) -> jax.Array:
        """One Newton step ``(...)`` towards ``theta_d(theta) = theta_d``, kept in ``[0, pi]``."""
        residual = theta * self._distortion_factor(theta) - theta_d
        slope = self._distortion_slope(theta)
        return jnp.clip(theta - residual / jnp.where(slope > 0, slope, 1.0), 0.0, jnp.pi)


def kannala_brandt_from_opencv(K, D, width: int, height: int) -> KannalaBrandt:
    """A ``KannalaBrandt`` camera from ``cv2.fisheye``'s ``K`` and ``D`` (``k1 k2 k3 k4``), checked.

    Raises ``InputError`` (keys ``camera.K``, ``camera.D``, ``camera.width``, ``camera.height``).
    """
    D = checked_numbers(D, "camera.D", lambda shape: shape == (4,), "k1 k2 k3 k4")
    return KannalaBrandt(K=jnp.asarray(camera_matrix(K)), D=jnp.asarray(D),
                         width=positive_int(width, "camera.width"),
                         height=positive_int(height, "camera.height"))

