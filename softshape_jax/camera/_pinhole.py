"""OpenCV's pinhole camera with radial-tangential distortion (``cv2.projectPoints``)."""

from __future__ import annotations

import dataclasses
from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np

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
)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True, eq=False)
class Pinhole(CameraBase):
    """OpenCV's pinhole camera with radial-tangential distortion, as ``cv2.projectPoints``.

    Build one with ``pinhole_from_opencv``, which validates and pads ``dist``.

    Attributes:
        K: ``(3, 3)`` ``[[fx, skew, cx], [0, fy, cy], [0, 0, 1]]`` (OpenCV ignores the skew; here
            ``u = fx x'' + skew y'' + cx``).
        dist: ``(5,)`` ``k1, k2, p1, p2, k3``.
        width, height: image size in pixels (static).
    """

    model: ClassVar[str] = "pinhole"

    K: jax.Array
    dist: jax.Array
    width: int = static_field()
    height: int = static_field()

    def _distort(self, xy: jax.Array) -> jax.Array:
        """Undistorted ``(x', y')`` ``(..., 2)`` -> distorted ``(x'', y'')`` ``(..., 2)``."""
        k1, k2, p1, p2, k3 = self.dist
        x, y = xy[..., 0], xy[..., 1]
        r2 = x * x + y * y
        radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        return jnp.stack([x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x),
                          y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y], axis=-1)

    @jit
    def in_field_of_view(self, points: jax.Array) -> jax.Array:
        """Whether points ``(..., 3)`` are in front (``z > 0``) where the radial distortion increases."""
        z = points[..., 2]
        front = z > 0
        r2 = jnp.sum(points[..., :2] ** 2, axis=-1) / jnp.where(front, z, 1.0) ** 2
        k1, k2, _, _, k3 = self.dist
        # d/dr [r (1 + k1 r^2 + k2 r^4 + k3 r^6)] as a function of s = r^2
        return front & increasing_up_to(lambda s: 1 + s * (3 * k1 + s * (5 * k2 + s * 7 * k3)), r2)

    @jit
    def project(self, points: jax.Array) -> jax.Array:
        """Points ``(..., 3)`` -> pixels ``(..., 2)``, exactly ``cv2.projectPoints`` (with the skew added)."""
        z = points[..., 2:]
        z = jnp.where(z == 0, 1.0, z)  # as OpenCV: a point in the focal plane is divided by 1
        return apply_K(self.K, self._distort(points[..., :2] / z))

    @jit
    def unproject(self, uv: jax.Array) -> jax.Array:
        """Pixels ``(..., 2)`` -> unit rays ``(..., 3)``, undistorting by Newton's method on the 2x2 map."""
        distorted = invert_K(self.K, uv)
        xy = polish(Pinhole._undistort_step, self, distorted, distorted)
        ray = jnp.concatenate([xy, jnp.ones_like(xy[..., :1])], axis=-1)
        return ray / jnp.linalg.norm(ray, axis=-1, keepdims=True)

    def _undistort_step(self, xy: jax.Array, target: jax.Array) -> jax.Array:
        """One Newton step ``(..., 2)`` towards ``distort(xy) = target``."""
        residual = self._distort(xy) - target
        d_dx = jax.jvp(self._distort, (xy,), (jnp.broadcast_to(jnp.array([1.0, 0.0]), xy.shape),))[1]
        d_dy = jax.jvp(self._distort, (xy,), (jnp.broadcast_to(jnp.array([0.0, 1.0]), xy.shape),))[1]
        det = d_dx[..., 0] * d_dy[..., 1] - d_dy[..., 0] * d_dx[..., 1]
        det = jnp.where(det != 0, det, 1.0)
        step_x = (d_dy[..., 1] * residual[..., 0] - d_dy[..., 0] * residual[..., 1]) / det
        step_y = (d_dx[..., 0] * residual[..., 1] - d_dx[..., 1] * residual[..., 0]) / det
        return xy - jnp.stack([step_x, step_y], axis=-1)


def pinhole_from_opencv(K, dist, width: int, height: int) -> Pinhole:
    """A ``Pinhole`` camera from OpenCV's ``K`` and ``dist`` (``k1 k2 p1 p2 [k3]``, possibly empty), checked.

    Raises ``InputError`` (keys ``camera.K``, ``camera.dist``, ``camera.width``, ``camera.height``).
    """
    dist = checked_numbers(dist, "camera.dist", lambda shape: shape in {(0,), (4,), (5,)}, "k1 k2 p1 p2 [k3], or []")
    return Pinhole(K=jnp.asarray(camera_matrix(K)), dist=jnp.asarray(np.pad(dist, (0, 5 - len(dist)))),
                   width=positive_int(width, "camera.width"), height=positive_int(height, "camera.height"))


