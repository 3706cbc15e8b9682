"""SE(3): the exponential map with its hand-written derivative, the hat map and the Lie bracket.

A twist is a 6-vector ``xi = (omega, v)`` (rotation first; jaxlie orders ``(v, omega)``); its matrix is
``[[hat(omega), v], [0, 0]]``.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

_SMALL_ANGLE_SQ = 0.1
"""Below this squared angle the exponential's coefficients come from their Taylor series (``_TAYLOR_TERMS``
terms: the first omitted one is below 1e-19 here). The closed forms lose digits to cancellation as the angle
shrinks, worst in the slopes, whose absolute error grows like ``eps / t^4`` (2e-14 at the switch; 1e-8 at
``t^2 = 1e-4``, which the derivative test caught)."""
_TAYLOR_TERMS = 7


def _series(offset: int, derivative: bool) -> np.ndarray:
    """Ascending coefficients in ``x = t^2`` of ``sum_k (-x)^k / (2k + offset)!`` or of its ``d/dx``."""
    k = np.arange(_TAYLOR_TERMS + 1)
    coefficients = (-1.0) ** k / np.array([math.factorial(2 * i + offset) for i in k], dtype=np.float64)
    return (coefficients[1:] * k[1:]) if derivative else coefficients[:-1]


# A = sin t / t, B = (1 - cos t) / t^2, C = (t - sin t) / t^3, then dA/dx, dB/dx, dC/dx.
_TAYLOR = tuple(_series(offset, derivative) for derivative in (False, True) for offset in (1, 2, 3))


def hat(omega: jax.Array) -> jax.Array:
    """Skew-symmetric matrix ``[omega]_x`` with ``hat(a) @ b == cross(a, b)``; ``(..., 3) -> (..., 3, 3)``."""
    x, y, z = omega[..., 0], omega[..., 1], omega[..., 2]
    zero = jnp.zeros_like(x)
    return jnp.stack(
        [jnp.stack([zero, -z, y], -1), jnp.stack([z, zero, -x], -1), jnp.stack([-y, x, zero], -1)], -2
    )


def twist_matrix(xi: jax.Array) -> jax.Array:
    """The 4x4 Lie-algebra matrix ``[[hat(omega), v], [0, 0]]`` of twists ``(..., 6)``; ``-> (..., 4, 4)``."""
    top = jnp.concatenate([hat(xi[..., :3]), xi[..., 3:, None]], axis=-1)
    return jnp.concatenate([top, jnp.zeros(xi.shape[:-1] + (1, 4), xi.dtype)], axis=-2)


def lie_bracket(xi_a: jax.Array, xi_b: jax.Array) -> jax.Array:
    """Twist coordinates of ``[A, B] = AB - BA`` for twists ``(..., 6)``: ``(wa x wb, wa x vb - wb x va)``."""
    wa, va, wb, vb = xi_a[..., :3], xi_a[..., 3:], xi_b[..., :3], xi_b[..., 3:]
    return jnp.concatenate([_cross(wa, wb), _cross(wa, vb) - _cross(wb, va)], axis=-1)


def _exp_coefficients(theta_sq: jax.Array) -> tuple[jax.Array, ...]:
    """``A, B, C`` = ``sin(t)/t``, ``(1 - cos t)/t^2``, ``(t - sin t)/t^3`` and their derivatives with respect to
    ``t^2``, all as functions of ``t^2``; NaN-free at 0.

    ``dA/dt^2 = (cos t - A) / (2 t^2)``, ``dB/dt^2 = (A - 2 B) / (2 t^2)``, ``dC/dt^2 = (B - 3 C) / (2 t^2)``.
    Both branches of the ``where`` are evaluated, so the closed-form branch gets a harmless ``t^2 = 1`` where
    the angle is small.
    """
    small = theta_sq < _SMALL_ANGLE_SQ
    t2 = jnp.where(small, 1.0, theta_sq)
    t = jnp.sqrt(t2)
    s, c = jnp.sin(t), jnp.cos(t)
    a, b, cc = s / t, (1.0 - c) / t2, (t - s) / (t2 * t)
    closed = (a, b, cc, (c - a) / (2.0 * t2), (a - 2.0 * b) / (2.0 * t2), (b - 3.0 * cc) / (2.0 * t2))
    taylor = (_horner(coefficients, theta_sq) for coefficients in _TAYLOR)
    return tuple(jnp.where(small, ts, cs) for ts, cs in zip(taylor, closed, strict=True))


def _horner(coefficients: np.ndarray, x: jax.Array) -> jax.Array:
    value = jnp.full_like(x, coefficients[-1])
    for coefficient in coefficients[-2::-1]:
        value = value * x + float(coefficient)  # (a Python number takes ``x``'s dtype, a numpy one float64)
    return value


def _cross(a: jax.Array, b: jax.Array) -> jax.Array:
    """``a x b`` for ``(..., 3)`` vectors, written out (XLA fuses it better than ``jnp.cross``'s gathers)."""
    return jnp.stack(_cross_parts(tuple(a[..., i] for i in range(3)), tuple(b[..., i] for i in range(3))), -1)


# The exponential in components: each of its 12 outputs (rotation entries row by row, then translation) is an
# array of the twists' shape, so under ``vmap`` every entry is one contiguous vector over the steps and frames
# (and ``jacfwd``'s directions), where ``(..., 3)`` inputs would be read with a stride. Measured for the Jacobian
# of 54 steps: 0.12 -> 0.08 ms for one frame, 2.3 -> 2.1 ms for 100. The running product stays in ``(3, 3)``
# blocks: in components its scan body is slower (0.28 ms for one frame).
Vec3 = tuple[jax.Array, jax.Array, jax.Array]
Parts = tuple[jax.Array, ...]

_HAT = {(0, 1): (2, -1.0), (0, 2): (1, 1.0), (1, 0): (2, 1.0), (1, 2): (0, -1.0), (2, 0): (1, -1.0), (2, 1): (0, 1.0)}
"""Off-diagonal entries of ``hat(w)``: ``(i, j) -> (k, sign)`` with ``hat(w)[i, j] = sign * w[k]``."""


def _cross_parts(a: Vec3, b: Vec3) -> Vec3:
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _exp_rotation(a, b, w: Vec3, theta_sq) -> Parts:
    """Rodrigues' ``R = I + A W + B (w w^T - t^2 I)``, ``W = hat(w)``, as 9 entries row by row."""
    entries = []
    for i in range(3):
        for j in range(3):
            if i == j:
                entries.append(1.0 + b * (w[i] * w[i] - theta_sq))
            else:
                k, sign = _HAT[i, j]
                entries.append(sign * a * w[k] + b * w[i] * w[j])
    return tuple(entries)


@jax.custom_jvp
def _exp(w: Vec3, v: Vec3) -> Parts:
    """``exp`` of the twist ``(w, v)`` in components: ``R`` (Rodrigues) and ``p = v + B (w x v) + C w x (w x v)``,
    ``A = sin t / t``, ``B = (1 - cos t) / t^2``, ``C = (t - sin t) / t^3``, ``t = |w|``.

    Its derivative is written by hand from the same coefficients and their slopes in ``t^2`` (3.4x faster
    under ``jacfwd`` than differentiating the formulas, measured for 100 frames of 58 steps).
    """
    return _exp_value(w, v)[0]


def _exp_value(w: Vec3, v: Vec3):
    """``exp(w, v)``'s 12 entries and what its derivative reuses: ``t^2``, the six coefficients of
    ``_exp_coefficients``, ``w x v`` and ``w x (w x v)``."""
    theta_sq = w[0] * w[0] + w[1] * w[1] + w[2] * w[2]
    coefficients = _exp_coefficients(theta_sq)
    a, b, c = coefficients[:3]
    wv = _cross_parts(w, v)
    wwv = _cross_parts(w, wv)
    value = _exp_rotation(a, b, w, theta_sq) + tuple(v[i] + b * wv[i] + c * wwv[i] for i in range(3))
    return value, theta_sq, coefficients, wv, wwv


@_exp.defjvp
def _exp_jvp(primals, tangents):
    (w, v), (dw, dv) = primals, tangents
    value, theta_sq, (a, b, c, slope_a, slope_b, slope_c), wv, wwv = _exp_value(w, v)
    d_theta_sq = 2.0 * (w[0] * dw[0] + w[1] * dw[1] + w[2] * dw[2])
    da, db, dc = slope_a * d_theta_sq, slope_b * d_theta_sq, slope_c * d_theta_sq
    d_rot = []
    for i in range(3):
        for j in range(3):
            d_outer = db * w[i] * w[j] + b * (dw[i] * w[j] + w[i] * dw[j])
            if i == j:
                d_rot.append(d_outer - db * theta_sq - b * d_theta_sq)
            else:
                k, sign = _HAT[i, j]
                d_rot.append(d_outer + sign * (da * w[k] + a * dw[k]))
    d_wv = tuple(x + y for x, y in zip(_cross_parts(dw, v), _cross_parts(w, dv), strict=True))
    d_wwv = tuple(x + y for x, y in zip(_cross_parts(dw, wv), _cross_parts(w, d_wv), strict=True))
    dp = tuple(dv[i] + db * wv[i] + b * d_wv[i] + dc * wwv[i] + c * d_wwv[i] for i in range(3))
    return value, tuple(d_rot) + dp


def se3_exp_parts(xi: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Rotation ``(..., 3, 3)`` and translation ``(..., 3)`` of ``exp(xi)`` for twists ``(..., 6)``."""
    parts = _exp(tuple(xi[..., i] for i in range(3)), tuple(xi[..., i] for i in range(3, 6)))
    rot = jnp.stack([jnp.stack(parts[3 * i:3 * i + 3], axis=-1) for i in range(3)], axis=-2)
    return rot, jnp.stack(parts[9:], axis=-1)


def homogeneous(rot: jax.Array, p: jax.Array) -> jax.Array:
    """``[[R, p], [0, 1]]`` ``(..., 4, 4)`` from ``R (..., 3, 3)`` and ``p (..., 3)``."""
    top = jnp.concatenate([rot, p[..., None]], axis=-1)
    bottom = jnp.broadcast_to(jnp.array([0.0, 0.0, 0.0, 1.0], rot.dtype), rot.shape[:-2] + (1, 4))
    return jnp.concatenate([top, bottom], axis=-2)


def se3_exp(xi: jax.Array) -> jax.Array:
    """Closed-form exponential of twists ``(..., 6)`` -> homogeneous transforms ``(..., 4, 4)``.

    Value and all derivatives are finite at and near ``omega = 0`` (see ``_exp_coefficients``).
    """
    return homogeneous(*se3_exp_parts(xi))


def compose(first: tuple[jax.Array, jax.Array], second: tuple[jax.Array, jax.Array]):
    """``(R1, p1) (R2, p2) = (R1 R2, R1 p2 + p1)`` for batched rotations and translations.

    Written out entry by entry: under ``jacfwd`` in the integrator's scan this is 3x faster on CPU than
    broadcast-and-sum or ``matmul`` of the 3x3 blocks (measured, 100 frames of 58 steps, 4 directions).
    """
    r1, p1 = first
    r2, p2 = second
    rows = [[sum(r1[..., i, k] * r2[..., k, j] for k in range(3)) for j in range(3)] for i in range(3)]
    rot = jnp.stack([jnp.stack(row, axis=-1) for row in rows], axis=-2)
    p = jnp.stack([sum(r1[..., i, k] * p2[..., k] for k in range(3)) + p1[..., i] for i in range(3)], axis=-1)
    return rot, p

