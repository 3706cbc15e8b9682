"""SE(3) kinematics of an inextensible rod: the exponential map and integrators of ``dX/ds = X Omega(s)``.

A twist is a 6-vector ``xi = (omega, v)``; its matrix is ``[[hat(omega), v], [0, 0]]``. For the rod,
``Omega(s) = (kappa(s), q)`` with ``q = e1`` (inextensible, unshearable: seed Sec. III).

Integrators (seed Sec. II-A, eq. ``X(s_{k+1}) = X(s_k) exp((s_{k+1} - s_k) Omega(s_k))`` and the Magnus
methods it cites), on a grid ``s_0 < ... < s_K`` with steps ``h_k``:

- ``"poe"``: the paper's first-order product of exponentials, ``Omega`` at the left end of each step;
- ``"magnus2"``: the midpoint (second-order Magnus) rule, ``Omega`` at the centre of each step;
- ``"magnus4"``: the fourth-order Magnus rule with two Gauss points ``c_{1,2} = s_k + h (1/2 -+ sqrt(3)/6)``:
  ``exp(h/2 (Omega_1 + Omega_2) + sqrt(3)/12 h^2 [Omega_1, Omega_2])`` — the bracket is ``[Omega_1, Omega_2]``
  (not ``[Omega_2, Omega_1]``) because the group element multiplies from the right.

For piecewise-constant strains the solution is exact: on a :class:`PieceGrid` (``piece_grid``) every piece
is one exponential, the pose at the start of each piece is their running product, and each query point is one
more exponential from the start of its piece, all query points at once. (A :class:`Grid` whose nodes contain
the breakpoints is exact too, whatever the rule, but walks every node in turn.)

The running product ``X_0 E_0 E_1 ... E_{K-1}`` is a ``lax.scan`` over the steps (no Python loop over grid
points). On CPU it beats ``lax.associative_scan`` (measured 0.7 vs 1.7 ms for 100 frames of 56 steps, and
6.4 vs 8.0 ms with a 4-column ``jacfwd``): the work per step is tiny and the tree costs extra passes.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

jax.config.update("jax_enable_x64", True)

INTEGRATORS = ("poe", "magnus2", "magnus4")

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
        value = value * x + coefficient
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


def _se3_exp_parts(xi: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Rotation ``(..., 3, 3)`` and translation ``(..., 3)`` of ``exp(xi)`` for twists ``(..., 6)``."""
    parts = _exp(tuple(xi[..., i] for i in range(3)), tuple(xi[..., i] for i in range(3, 6)))
    rot = jnp.stack([jnp.stack(parts[3 * i:3 * i + 3], axis=-1) for i in range(3)], axis=-2)
    return rot, jnp.stack(parts[9:], axis=-1)


def _homogeneous(rot: jax.Array, p: jax.Array) -> jax.Array:
    """``[[R, p], [0, 1]]`` ``(..., 4, 4)`` from ``R (..., 3, 3)`` and ``p (..., 3)``."""
    top = jnp.concatenate([rot, p[..., None]], axis=-1)
    bottom = jnp.broadcast_to(jnp.array([0.0, 0.0, 0.0, 1.0], rot.dtype), rot.shape[:-2] + (1, 4))
    return jnp.concatenate([top, bottom], axis=-2)


def se3_exp(xi: jax.Array) -> jax.Array:
    """Closed-form exponential of twists ``(..., 6)`` -> homogeneous transforms ``(..., 4, 4)``.

    Value and all derivatives are finite at and near ``omega = 0`` (see ``_exp_coefficients``).
    """
    return _homogeneous(*_se3_exp_parts(xi))


def _compose(first: tuple[jax.Array, jax.Array], second: tuple[jax.Array, jax.Array]):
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


class Grid(NamedTuple):
    """Integration grid over the arm.

    Attributes:
        nodes: ``(K + 1,)`` increasing arc lengths (mm) from 0 to ``L``; they contain every query arc
            length and every knot of the strain basis.
        query_index: ``(Q,)`` int indices into ``nodes`` of the query arc lengths, in the caller's order.
    """

    nodes: jax.Array
    query_index: jax.Array

    @property
    def query_s(self) -> jax.Array:
        """``(Q,)`` the query arc lengths."""
        return self.nodes[self.query_index]


class PieceGrid(NamedTuple):
    """Exact integration of a piecewise-constant strain (see the module docstring).

    Attributes:
        knots: ``(J + 1,)`` piece boundaries from 0 to ``L`` (mm).
        query_s: ``(Q,)`` query arc lengths, in the caller's order.
        query_piece: ``(Q,)`` int index of the piece each query point lies in.
    """

    knots: jax.Array
    query_s: jax.Array
    query_piece: jax.Array


def piece_grid(length_mm: float, query_s_mm: Sequence[float], knots_mm: Sequence[float] = ()) -> PieceGrid:
    """The :class:`PieceGrid` of pieces ``[0, knots..., L]`` for query points ``query_s_mm`` (host-side)."""
    query = _checked_query(length_mm, query_s_mm)
    knots = np.unique(np.concatenate([[0.0, length_mm], np.asarray(knots_mm, np.float64)]))
    piece = np.clip(np.searchsorted(knots, query, side="right") - 1, 0, knots.size - 2)
    return PieceGrid(jnp.asarray(knots), jnp.asarray(query), jnp.asarray(piece, dtype=jnp.int32))


def _checked_query(length_mm: float, query_s_mm: Sequence[float]) -> np.ndarray:
    query = np.asarray(query_s_mm, dtype=np.float64).reshape(-1)
    if query.size and (query.min() < 0.0 or query.max() > length_mm):
        raise ValueError(f"query arc lengths must lie in [0, {length_mm}], got {query.min()}..{query.max()}")
    return query


def make_grid(
    length_mm: float, query_s_mm: Sequence[float], knots_mm: Sequence[float] = (), steps: int | None = None
) -> Grid:
    """Build a grid containing ``0``, ``L``, the query points and the knots (host-side, numpy).

    With ``steps=None`` the nodes are exactly those points (the exact choice for piecewise-constant strains).
    Otherwise every interval between consecutive points is split evenly so that no step exceeds ``L / steps``:
    about ``steps`` steps in all, plus at most one per point.
    """
    query = _checked_query(length_mm, query_s_mm)
    points = np.unique(np.concatenate([[0.0, length_mm], query, np.asarray(knots_mm, np.float64)]))
    if steps is not None:
        if steps < 1:
            raise ValueError(f"steps must be a positive integer, got {steps}")
        h_max = length_mm / steps
        pieces = [points[:1]]
        for a, b in zip(points[:-1], points[1:], strict=True):
            n = max(1, int(np.ceil((b - a) / h_max - 1e-9)))
            pieces.append(np.linspace(a, b, n + 1)[1:])
        points = np.concatenate(pieces)
    index = np.searchsorted(points, query)
    return Grid(nodes=jnp.asarray(points), query_index=jnp.asarray(index, dtype=jnp.int32))


StrainFn = Callable[[jax.Array], jax.Array]
"""``kappa(s)``: arc lengths ``(K,)`` -> strains ``(K, 3)``."""


def _rod_twist(kappa: jax.Array) -> jax.Array:
    """``Omega = (kappa, e1)`` as twists; ``(..., 3) -> (..., 6)``."""
    e1 = jnp.broadcast_to(jnp.array([1.0, 0.0, 0.0], kappa.dtype), kappa.shape)
    return jnp.concatenate([kappa, e1], axis=-1)


def step_twists(strain: StrainFn, nodes: jax.Array, integrator: str) -> jax.Array:
    """Twist of each step's exponential, ``(K, 6)``, for the rule ``integrator`` (see module docstring)."""
    left, h = nodes[:-1], jnp.diff(nodes)[:, None]
    if integrator == "poe":
        return h * _rod_twist(strain(left))
    if integrator == "magnus2":
        return h * _rod_twist(strain(left + 0.5 * h[:, 0]))
    if integrator == "magnus4":
        offset = np.sqrt(3.0) / 6.0
        xi1 = _rod_twist(strain(left + (0.5 - offset) * h[:, 0]))
        xi2 = _rod_twist(strain(left + (0.5 + offset) * h[:, 0]))
        return 0.5 * h * (xi1 + xi2) + (np.sqrt(3.0) / 12.0) * h**2 * lie_bracket(xi1, xi2)
    raise ValueError(f"unknown integrator {integrator!r}; choose one of {INTEGRATORS}")


def integrate(strain: StrainFn, base_pose: jax.Array, grid: Grid | PieceGrid, integrator: str = "magnus4"
              ) -> jax.Array:
    """Poses ``X(s)`` at the grid's query points, ``(Q, 4, 4)``, camera-from-body.

    Args:
        strain: ``kappa(s)``, ``(K,) -> (K, 3)``.
        base_pose: ``(4, 4)`` camera-from-base ``X(0)``.
        grid: the integration grid (static size); a :class:`PieceGrid` integrates a strain that is constant
            on each of its pieces exactly, and ignores ``integrator``.
        integrator: ``"poe"``, ``"magnus2"`` or ``"magnus4"`` (static).
    """
    base = (base_pose[:3, :3], base_pose[:3, 3])
    if isinstance(grid, PieceGrid):
        return _integrate_pieces(strain, base, grid)

    def advance(pose, step):
        pose = _compose(pose, step)
        return pose, pose

    _, (rot, p) = lax.scan(advance, base, _se3_exp_parts(step_twists(strain, grid.nodes, integrator)))
    rot = jnp.concatenate([base[0][None], rot])[grid.query_index]
    p = jnp.concatenate([base[1][None], p])[grid.query_index]
    return _homogeneous(rot, p)


def _integrate_pieces(strain: StrainFn, base: tuple[jax.Array, jax.Array], grid: PieceGrid) -> jax.Array:
    """``X(s_q) = X(k_j) exp((s_q - k_j) Omega_j)`` for query ``q`` in piece ``j``; ``X(k_j)`` by running product."""
    knots = grid.knots
    rate = _rod_twist(strain(0.5 * (knots[:-1] + knots[1:])))  # (J, 6) twist per mm of each piece
    rot, p = _se3_exp_parts(jnp.diff(knots)[:, None] * rate)
    starts = [base]
    for j in range(rate.shape[0] - 1):
        starts.append(_compose(starts[-1], (rot[j], p[j])))
    start_rot, start_p = (jnp.stack(parts)[grid.query_piece] for parts in zip(*starts, strict=True))
    offset = grid.query_s - knots[grid.query_piece]
    return _homogeneous(*_compose((start_rot, start_p), _se3_exp_parts(offset[:, None] * rate[grid.query_piece])))
