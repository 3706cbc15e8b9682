"""Camera models: 3-D points in the camera frame <-> pixels.

Conventions (``shared/spec/dataset-format.md``): the camera frame has x right, y down, z forward (OpenCV);
a pixel is ``[u, v] = [column, row]``, 0-based, with the centre of the top-left pixel at ``[0, 0]``, and the
image covers ``[-0.5, width - 0.5] x [-0.5, height - 0.5]``.

Three models share one interface, every method pure and jit / vmap / grad / jacfwd-able over arbitrary leading
batch dimensions:

- ``project(points)``: ``(..., 3)`` points (mm) -> ``(..., 2)`` pixels ``[u, v]``;
- ``unproject(uv)``: ``(..., 2)`` pixels -> ``(..., 3)`` unit rays;
- ``in_image(uv)``: ``(..., 2)`` -> bool ``(...)``;
- ``in_field_of_view(points)``: bool ``(...)``, the point is where the model is valid (one-to-one);
- ``visible(points)``: bool ``(...)``, in the field of view and projecting inside the image.

Each camera is a frozen dataclass registered as a pytree: its parameter arrays are traced leaves (so
calibration can differentiate through them and one compiled function serves every camera of the same kind and
shapes), the image size and mode flags are static. The methods are jitted, so that eager calls, too, compile
once per kind and shapes.

Iterative inverses (OCamCalib's projection, the undistortion of the others) run a fixed number of Newton
steps with every input under ``stop_gradient`` and then take two more Newton steps with gradients flowing. At a
converged root they leave the value unchanged; one step's derivative is exactly the implicit-function theorem's
``-(dF/dinput) / (dF/dx)``, with respect to the point and the camera parameters alike, and the second makes the
second derivatives exact too (a Newton step squares the error as a function of the inputs), which the exact
Hessian of the solver's implicit adjoint needs (with one step, gradients through a solve were off by 4e-4).
OCamCalib's projection takes its derivatives from the implicit-function rule itself (a ``custom_jvp`` on its two
Newton steps, ``_ocamcalib._polished_scale``): the same values, without carrying every tangent through the steps.
"""

from __future__ import annotations

import numbers
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from .._cache import jit
from .._errors import InputError

NEWTON_STEPS = 10
"""Newton iterations of the OpenCV models' iterative inverses (they converge quadratically from a close start)."""


MONOTONE_SAMPLES = 32
"""Radii at which the distortion of the OpenCV models is checked to be increasing, out to a point's own."""



# ------------------------------------------------------------------------------------------------------------
# Small pure helpers.


def polyval(coefficients: jax.Array, x: jax.Array) -> jax.Array:
    """``sum_i coefficients[i] x^i``, ascending as OCamCalib stores them: ``(n,)``, ``(...)`` -> ``(...)``."""
    value = jnp.zeros_like(x)
    for i in reversed(range(coefficients.shape[0])):
        value = value * x + coefficients[i]
    return value


def polyder(coefficients: jax.Array) -> jax.Array:
    """Ascending coefficients ``(n - 1,)`` of the derivative of the polynomial with coefficients ``(n,)``."""
    return coefficients[1:] * jnp.arange(1, coefficients.shape[0])


def safe_hypot(a: jax.Array, b: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``sqrt(a^2 + b^2)`` and whether it is 0, ``(...)`` each.

    The double ``where`` keeps the derivative finite (zero) at the origin, where ``sqrt``'s is infinite.
    """
    squared = a * a + b * b
    at_origin = squared == 0
    return jnp.where(at_origin, 0.0, jnp.sqrt(jnp.where(at_origin, 1.0, squared))), at_origin


def polish(step: Callable, camera, start: jax.Array, *args: jax.Array) -> jax.Array:
    """Iterate ``x <- step(camera, x, *args)`` from ``start`` with gradients stopped, then twice with them.

    The steps at the converged ``x`` have the implicit-function derivatives (see the module docstring).
    """
    frozen_camera, frozen_start, frozen_args = jax.tree.map(lax.stop_gradient, (camera, start, args))
    x = lax.fori_loop(0, NEWTON_STEPS, lambda _, x: step(frozen_camera, x, *frozen_args), frozen_start)
    return step(camera, step(camera, x, *args), *args)


def increasing_up_to(slope: Callable[[jax.Array], jax.Array], extent: jax.Array) -> jax.Array:
    """Whether ``slope > 0`` at ``MONOTONE_SAMPLES`` evenly spaced values in ``(0, extent]``: bool ``(...)``.

    ``slope`` maps an array to an array of the same shape.
    """
    fractions = jnp.arange(1, MONOTONE_SAMPLES + 1) / MONOTONE_SAMPLES
    return jnp.all(slope(extent[..., None] * fractions) > 0, axis=-1)


def apply_K(K: jax.Array, xy: jax.Array) -> jax.Array:
    """Normalised ``(x, y)`` ``(..., 2)`` -> pixels ``(..., 2)`` by ``K`` ``(3, 3)``.

    ``u = fx x + skew y + cx``, ``v = fy y + cy``.
    """
    x, y = xy[..., 0], xy[..., 1]
    return jnp.stack([K[0, 0] * x + K[0, 1] * y + K[0, 2], K[1, 1] * y + K[1, 2]], axis=-1)


def invert_K(K: jax.Array, uv: jax.Array) -> jax.Array:
    """Pixels ``(..., 2)`` -> normalised image coordinates ``(..., 2)``, the inverse of ``apply_K``."""
    y = (uv[..., 1] - K[1, 2]) / K[1, 1]
    x = (uv[..., 0] - K[0, 2] - K[0, 1] * y) / K[0, 0]
    return jnp.stack([x, y], axis=-1)


class CameraBase:
    """What every camera model shares: the image rectangle and visibility (subclasses set width, height)."""

    @jit
    def in_image(self, uv: jax.Array) -> jax.Array:
        """Whether pixels ``(..., 2)`` are in ``[-0.5, width-0.5] x [-0.5, height-0.5]``: bool ``(...)``."""
        u, v = uv[..., 0], uv[..., 1]
        return (u >= -0.5) & (u <= self.width - 0.5) & (v >= -0.5) & (v <= self.height - 0.5)

    @jit
    def visible(self, points: jax.Array) -> jax.Array:
        """Whether points ``(..., 3)`` are in the field of view and project into the image: bool ``(...)``."""
        return self.in_field_of_view(points) & self.in_image(self.project(points))



# ------------------------------------------------------------------------------------------------------------
# Validation.


def checked_numbers(value, key: str, shape_ok: Callable[[tuple], bool], expected: str) -> np.ndarray:
    """``value`` as a finite float64 array whose shape passes ``shape_ok``; else ``InputError`` at ``key``."""
    try:
        array = np.asarray(value)
    except ValueError:  # ragged nesting
        array = np.asarray(None)
    if array.dtype.kind not in "iuf" or not shape_ok(array.shape):
        raise InputError(f"expected {expected}, got {value!r}", key=key)
    if not np.all(np.isfinite(array)):
        raise InputError(f"non-finite number in {value!r}", key=key)
    return array.astype(np.float64)


def camera_matrix(K) -> np.ndarray:
    """``K`` checked to be ``[[fx, skew, cx], [0, fy, cy], [0, 0, 1]]`` with ``fx, fy > 0``."""
    K = checked_numbers(K, "camera.K", lambda shape: shape == (3, 3), "a 3x3 matrix")
    if not (K[0, 0] > 0 and K[1, 1] > 0):
        raise InputError(f"the focal lengths K[0][0], K[1][1] must be positive, got {K[0, 0]}, {K[1, 1]}",
                         key="camera.K")
    if K[1, 0] != 0 or list(K[2]) != [0, 0, 1]:
        raise InputError(f"expected [[fx, skew, cx], [0, fy, cy], [0, 0, 1]], got {K.tolist()}",
                         key="camera.K")
    return K


def is_nonempty_list(shape: tuple) -> bool:
    """Whether ``shape`` is that of a non-empty vector."""
    return len(shape) == 1 and shape[0] >= 1


def positive_int(value, key: str) -> int:
    """``value`` checked to be a positive integer (not a bool, not a float)."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value <= 0:
        raise InputError(f"expected a positive integer, got {value!r}", key=key)
    return int(value)
