"""OpenCV's pinhole camera with its whole distortion model (``cv2.projectPoints``): radial-tangential, rational,
thin-prism and tilt terms."""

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
    """OpenCV's pinhole camera with its distortion model, as ``cv2.projectPoints``.

    With ``x', y'`` the point over its depth, ``r^2 = x'^2 + y'^2``::

        radial = (1 + k1 r^2 + k2 r^4 + k3 r^6) / (1 + k4 r^2 + k5 r^4 + k6 r^6)
        x'' = x' radial + 2 p1 x' y' + p2 (r^2 + 2 x'^2) + s1 r^2 + s2 r^4
        y'' = y' radial + p1 (r^2 + 2 y'^2) + 2 p2 x' y' + s3 r^2 + s4 r^4

    then the sensor's tilt ``tau_x, tau_y`` (OpenCV's ``computeTiltProjectionMatrix``) and ``K``.

    Build one with ``pinhole_from_opencv``, which validates and pads ``dist``.

    Attributes:
        K: ``(3, 3)`` ``[[fx, skew, cx], [0, fy, cy], [0, 0, 1]]`` (OpenCV ignores the skew; here
            ``u = fx x'' + skew y'' + cx``).
        dist: ``(14,)`` ``k1, k2, p1, p2, k3, k4, k5, k6, s1, s2, s3, s4, tau_x, tau_y`` (0 beyond what was given).
        width, height: image size in pixels (static).
    """

    model: ClassVar[str] = "pinhole"

    K: jax.Array
    dist: jax.Array
    width: int = static_field()
    height: int = static_field()

    def _radial(self, r2: jax.Array) -> jax.Array:
        k1, k2, _, _, k3, k4, k5, k6 = self.dist[:8]
        return (1 + r2 * (k1 + r2 * (k2 + r2 * k3))) / (1 + r2 * (k4 + r2 * (k5 + r2 * k6)))

    def _distort(self, xy: jax.Array) -> jax.Array:
        """Undistorted ``(x', y')`` ``(..., 2)`` -> distorted ``(x'', y'')`` ``(..., 2)``."""
        _, _, p1, p2 = self.dist[:4]
        s1, s2, s3, s4, tau_x, tau_y = self.dist[8:]
        x, y = xy[..., 0], xy[..., 1]
        r2 = x * x + y * y
        radial = self._radial(r2)
        xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x) + r2 * (s1 + s2 * r2)
        yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y + r2 * (s3 + s4 * r2)
        tilted = jnp.stack([xd, yd, jnp.ones_like(xd)], axis=-1) @ _tilt(tau_x, tau_y).T
        scale = jnp.where(tilted[..., 2] != 0, tilted[..., 2], 1.0)
        return tilted[..., :2] / scale[..., None]

    @jit
    def in_field_of_view(self, points: jax.Array) -> jax.Array:
        """Whether points ``(..., 3)`` are in front (``z > 0``) where the radial distortion increases."""
        z = points[..., 2]
        front = z > 0
        r2 = jnp.sum(points[..., :2] ** 2, axis=-1) / jnp.where(front, z, 1.0) ** 2

        def slope(s):  # d/dr [r radial(r^2)] = radial(s) + 2 s radial'(s), as a function of s = r^2
            value, derivative = jax.jvp(self._radial, (s,), (jnp.ones_like(s),))
            return value + 2 * s * derivative

        return front & increasing_up_to(slope, r2)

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


def _tilt(tau_x: jax.Array, tau_y: jax.Array) -> jax.Array:
    """OpenCV's tilted-sensor matrix ``(3, 3)``: the rotation ``R = R_y(tau_y) R_x(tau_x)`` then the projection
    back onto the sensor, ``[[R22, 0, -R02], [0, R22, -R12], [0, 0, 1]] R`` (the identity for no tilt)."""
    cx, sx, cy, sy = jnp.cos(tau_x), jnp.sin(tau_x), jnp.cos(tau_y), jnp.sin(tau_y)
    zero, one = jnp.zeros_like(cx), jnp.ones_like(cx)
    rot_x = jnp.array([[one, zero, zero], [zero, cx, sx], [zero, -sx, cx]])
    rot_y = jnp.array([[cy, zero, -sy], [zero, one, zero], [sy, zero, cy]])
    rot = rot_y @ rot_x
    onto = jnp.array([[rot[2, 2], zero, -rot[0, 2]], [zero, rot[2, 2], -rot[1, 2]], [zero, zero, one]])
    return onto @ rot


DIST_LENGTHS = (0, 4, 5, 8, 12, 14)
"""The lengths of OpenCV's distortion vector: none, ``k1 k2 p1 p2``, ``+ k3``, ``+ k4 k5 k6`` (rational),
``+ s1 s2 s3 s4`` (thin prism), ``+ tau_x tau_y`` (tilt)."""
DIST_NAMES = "k1 k2 p1 p2 [k3 [k4 k5 k6 [s1 s2 s3 s4 [tau_x tau_y]]]]"


def pinhole_from_opencv(K, dist, width: int, height: int) -> Pinhole:
    """A ``Pinhole`` camera from OpenCV's ``K`` and ``dist`` (``DIST_LENGTHS`` numbers, possibly none), checked.

    Raises ``InputError`` (keys ``camera.K``, ``camera.dist``, ``camera.width``, ``camera.height``).
    """
    dist = checked_numbers(dist, "camera.dist", lambda shape: len(shape) == 1 and shape[0] in DIST_LENGTHS,
                           f"{DIST_NAMES}, or []")
    return Pinhole(K=jnp.asarray(camera_matrix(K)), dist=jnp.asarray(np.pad(dist, (0, 14 - len(dist)))),
                   width=positive_int(width, "camera.width"), height=positive_int(height, "camera.height"))




def opencv_dist(camera: Pinhole) -> list[float]:
    """``camera.dist`` as OpenCV's vector: the shortest of ``DIST_LENGTHS`` (at least 5) that holds every non-zero
    coefficient."""
    dist = np.asarray(camera.dist, np.float64)
    length = next(n for n in DIST_LENGTHS if n >= 5 and not np.any(dist[n:]))
    return dist[:length].tolist()
