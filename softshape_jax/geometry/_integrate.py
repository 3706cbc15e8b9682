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

from .._errors import InputError
from ._se3 import compose, homogeneous, lie_bracket, se3_exp_parts

INTEGRATORS = ("poe", "magnus2", "magnus4")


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
        raise InputError(f"query arc lengths must lie in [0, {length_mm}], got {query.min()}..{query.max()}")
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
            raise InputError(f"steps must be a positive integer, got {steps}")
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
        offset = math.sqrt(3.0) / 6.0  # (Python numbers: a numpy one would make float32 inputs float64)
        xi1 = _rod_twist(strain(left + (0.5 - offset) * h[:, 0]))
        xi2 = _rod_twist(strain(left + (0.5 + offset) * h[:, 0]))
        return 0.5 * h * (xi1 + xi2) + (math.sqrt(3.0) / 12.0) * h**2 * lie_bracket(xi1, xi2)
    raise InputError(f"unknown integrator {integrator!r}; choose one of {INTEGRATORS}")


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
        pose = compose(pose, step)
        return pose, pose

    _, (rot, p) = lax.scan(advance, base, se3_exp_parts(step_twists(strain, grid.nodes, integrator)))
    rot = jnp.concatenate([base[0][None], rot])[grid.query_index]
    p = jnp.concatenate([base[1][None], p])[grid.query_index]
    return homogeneous(rot, p)


def _integrate_pieces(strain: StrainFn, base: tuple[jax.Array, jax.Array], grid: PieceGrid) -> jax.Array:
    """``X(s_q) = X(k_j) exp((s_q - k_j) Omega_j)`` for query ``q`` in piece ``j``; ``X(k_j)`` by running product."""
    knots = grid.knots
    rate = _rod_twist(strain(0.5 * (knots[:-1] + knots[1:])))  # (J, 6) twist per mm of each piece
    rot, p = se3_exp_parts(jnp.diff(knots)[:, None] * rate)
    starts = [base]
    for j in range(rate.shape[0] - 1):
        starts.append(compose(starts[-1], (rot[j], p[j])))
    start_rot, start_p = (jnp.stack(parts)[grid.query_piece] for parts in zip(*starts, strict=True))
    offset = grid.query_s - knots[grid.query_piece]
    return homogeneous(*compose((start_rot, start_p), se3_exp_parts(offset[:, None] * rate[grid.query_piece])))
