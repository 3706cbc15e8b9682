"""Shape reconstruction: the strain coefficients that best explain the observed edge pixels.

Per frame (seed eq. for ``f(A; I, X0)``, Sec. III-B) the solver minimises

    sum_m sum_{k in {l, r}} w_m || y_k(s_m) - P_k(X(s_m; a, X0)) ||^2

over the observed edges, with the base pose ``X0`` fixed, plus a tiny strain prior
``lambda L int_0^L |kappa(s)|^2 ds`` (``lambda = 1`` px^2 per rad^2 by default) that only matters in
directions the image cannot see. Weights default to ``w_m = 0.1 + s_m / L`` (the paper
weights the tip more). Missing edges are masked residuals (exactly zero), never NaNs.

Initialisation avoids the wrong minima the paper's zero start can fall into (mirrored or over-twisted shapes):
the constant-strain (``pwc1``) objective is searched on a dense grid of constant strains (one forward pass per
grid point, shared by all frames), the best local minima of the grid are solved in ``pwc1`` and lifted into the
requested basis (the least-squares map between the two spans, exact when ``pwc1``'s span is inside the
target's); where a second minimum or zero strain comes close in cost, the richer basis takes a few steps from
each, and the cheapest is solved to convergence.

After the solve: the Gauss-Newton covariance of the coefficients for equal pixel noise (the sandwich
``sigma^2 A^+ J^T W^2 J A^+``, ``A = J^T W J``, ``sigma^2 = sum r^2 / (m - n)``) is propagated to the tip
position; frames whose reprojection RMS stays above ``max_rms_px`` (over the inlier edges, with a robust loss)
are flagged ``high_residual`` and not reported as converged; frames with too few observed edges (or a
Jacobian whose null directions move the tip) are ``underdetermined`` and are not reported. A null
direction that leaves the tip in place, like the twist of a straight arm, is harmless: the shape is determined.
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import sys
import time
from collections.abc import Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ._arm import Arm
from ._bases import Basis
from ._bases import basis as make_basis
from ._forward import ShapeModel, edge_points, make_model, pixels_single, poses_single
from ._solver import (
    GTOL,
    LOSSES,
    MAX_ITERATIONS,
    NON_FINITE,
    STATUS_NAMES,
    XTOL,
    Solution,
    SolverOptions,
    _robust,
    levenberg_marquardt,
)

jax.config.update("jax_enable_x64", True)

UNDERDETERMINED, HIGH_RESIDUAL = len(STATUS_NAMES), len(STATUS_NAMES) + 1
FRAME_STATUS_NAMES = (*STATUS_NAMES, "underdetermined", "high_residual")
"""Frame status codes: the solver's (``gtol``, ``ftol``, ``xtol`` mean converged) and two of reconstruction's."""

DEFAULT_MAX_RMS_PX = 5.0
DEFAULT_STRAIN_PRIOR = 1.0
"""px^2 per rad^2: small against the pixel cost (tens of px^2 per frame at 1 px noise; it moves a simulated BR2
tip by hundredths of a millimetre), but it pins directions the image cannot see (the twist of a straight arm),
which otherwise drift and take the solver a hundred iterations (measured: max 100 -> 25 iterations, warm
100-frame batch 625 -> 385 ms, against 0.01)."""
STAGE1_ITERATIONS = 3
"""Constant-strain steps from each grid minimum: stage 1 only seeds stage 2 (measured on three simulated
100-frame sets: final costs with 3 steps equal those with 5 to 2e-11 relative)."""
SCREEN_ITERATIONS = 3
"""Steps every stage-2 seed takes before only the cheapest goes on (measured on three simulated 100-frame sets:
the pick ends within 2e-11 relative cost of the best of all seeds run to convergence; 1 step missed by 4 %)."""
SEED_TOLERANCE = 1e-3
"""Radians over the arm: constant-strain seeds of a frame closer than this are the same seed."""
SEED_COST_RATIO = 4.0
"""A constant-strain minimum costlier than this times the frame's cheapest seeds nothing (measured on three
simulated 100-frame sets: a second minimum never ended cheaper than the first; where it survives this test it is a
near tie, like a mirrored shape)."""
CHUNK_FRAMES = 256
"""Frames per chunk of the constant-strain stage and the summary; longer batches go chunk by chunk behind a
progress bar."""
SLOT_PROBLEMS = 20
"""Problems per call of the target-basis solver. A vmapped while loop runs until its slowest problem stops, and
its cost grows with the batch, so small slots keep a slow frame from holding up many fast ones (measured, final
solve of 100 frames at steps=50: 40 ms in slots of 12 or 20, 54 ms in slots of 25, 75 ms in one call)."""
FIRST_ROUND_ITERATIONS = 6
"""Steps of the final solve before the problems still running are gathered into slots of their own (most
frames converge in 4-7 steps; a straight arm, whose twist only the prior sees, takes up to 30; 6 and 8 steps
measured 40 and 42 ms on the set above)."""


class FrameData(NamedTuple):
    """One frame's observations, as the residual sees them.

    Attributes:
        pixels: ``(M, 2, 2)`` observed ``[marker, side, uv]``, 0 where unobserved.
        observed: ``(M, 2)`` bool mask.
        sqrt_weights: ``(M,)`` square roots of the marker weights.
        base_pose: ``(4, 4)`` camera-from-base ``X0``.
    """

    pixels: jax.Array
    observed: jax.Array
    sqrt_weights: jax.Array
    base_pose: jax.Array


def edge_residuals(model: ShapeModel, coefficients: jax.Array, frame: FrameData) -> jax.Array:
    """Weighted pixel residuals ``(M * 2 * 2,)``: ``sqrt(w_m) (P_k(X(s_m)) - y_k(s_m))``, 0 where unobserved.

    ``model`` reports poses at the markers first (it may report more points after them, e.g. the tip).
    """
    return _edge_residuals(model, poses_single(model, coefficients, frame.base_pose), frame)


def _edge_residuals(model: ShapeModel, poses: jax.Array, frame: FrameData) -> jax.Array:
    """``edge_residuals`` from the model's poses ``(Q, 4, 4)``, markers first."""
    predicted = model.camera.project(edge_points(model, poses[:frame.pixels.shape[0]]))
    difference = jnp.where(frame.observed[..., None], predicted - frame.pixels, 0.0)
    return (frame.sqrt_weights[:, None, None] * difference).reshape(-1)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Result:
    """Reconstruction of ``F`` frames. A pytree.

    Attributes:
        coefficients: ``(F, n)`` strain coefficients (NaN for frames not solved).
        tip_poses: ``(F, 4, 4)`` camera-from-tip ``X(L)``.
        cost: ``(F,)`` the minimised objective: weighted sum of squared pixel residuals (robust when a robust
            loss was used) plus the strain prior's tiny share.
        rms_px: ``(F,)`` unweighted RMS of the pixel distances over observed edges.
        iterations: ``(F,)`` Jacobian evaluations in the final solve.
        status: ``(F,)`` codes of ``FRAME_STATUS_NAMES``.
        tip_covariance: ``(F, 3, 3)`` Gauss-Newton covariance of the tip position (mm^2).
        base_poses: ``(F, 4, 4)`` the base pose each frame was solved with.
        model: the forward model at the markers (and the tip).
    """

    coefficients: jax.Array
    tip_poses: jax.Array
    cost: jax.Array
    rms_px: jax.Array
    iterations: jax.Array
    status: jax.Array
    tip_covariance: jax.Array
    base_poses: jax.Array
    model: ShapeModel

    @property
    def converged(self) -> np.ndarray:
        """``(F,)`` True where the solution is trustworthy (a convergence test passed, RMS acceptable)."""
        return _converged(np.asarray(self.status))

    @property
    def status_names(self) -> list[str]:
        """Status of each frame as a word (``converged`` for any convergence test)."""
        return ["converged" if ok else FRAME_STATUS_NAMES[code]
                for ok, code in zip(self.converged, np.asarray(self.status), strict=True)]

    def poses(self, s_mm: Sequence[float], *, steps: int | None = None) -> jax.Array:
        """Poses ``(F, Q, 4, 4)`` at any arc lengths ``s_mm``, integrated as in the solve."""
        m = self.model
        model = make_model(m.arm, m.basis, m.camera, s_mm, integrator=m.integrator, steps=steps)
        coefficients = jnp.nan_to_num(self.coefficients)
        poses = jax.vmap(poses_single, in_axes=(None, 0, 0))(model, coefficients, self.base_poses)
        solved = jnp.all(jnp.isfinite(self.coefficients), axis=1)
        return jnp.where(solved[:, None, None, None], poses, jnp.nan)


def default_weights(markers_s_mm: np.ndarray, length_mm: float) -> np.ndarray:
    """The paper's linearly growing marker weights: ``0.1 + s / L``; ``(M,) -> (M,)``."""
    return 0.1 + np.asarray(markers_s_mm, np.float64) / length_mm


def lift_matrix(source: Basis, target: Basis, samples: int = 513) -> np.ndarray:
    """``T (n_target, n_source)`` with ``Phi_target T ~= Phi_source`` in least squares over ``[0, L]``.

    Exact when the source span lies inside the target span (``pwc1`` into any basis with constants).
    """
    s = jnp.asarray(np.union1d(np.linspace(0.0, source.length_mm, samples),
                               np.concatenate([source.knots_mm, target.knots_mm])))
    phi_source = np.asarray(source.matrix(s)).reshape(-1, source.num_coefficients)
    phi_target = np.asarray(target.matrix(s)).reshape(-1, target.num_coefficients)
    return np.linalg.lstsq(phi_target, phi_source, rcond=None)[0]


CONSTANT_GRID_POINTS = {1: 61, 2: 31, 3: 11}
"""Points per active strain of the constant-strain search grid, by the number of active strains (the grid has
``points^C`` entries; 31 x 31 spaces a two-strain grid 0.3 rad apart)."""
CONSTANT_GRID_TURNS = 0.75
"""Half-width of the constant-strain search grid, in turns over the arm (a simulated BR2 bends 3.4 rad at 25
psi; 0.75 turns is 4.7 rad)."""


def constant_strain_grid(arm: Arm) -> np.ndarray:
    """The constant strains ``(G, C)`` searched before any solve: every active strain evenly from
    ``-CONSTANT_GRID_TURNS`` to ``+CONSTANT_GRID_TURNS`` turns over the arm, zero included (1/mm)."""
    points = CONSTANT_GRID_POINTS[len(arm.strains)]
    values = np.linspace(-1.0, 1.0, points) * (2.0 * np.pi * CONSTANT_GRID_TURNS / arm.length_mm)
    return np.array(list(itertools.product(values, repeat=len(arm.strains))), dtype=np.float64)


def strain_prior_factor(basis_: Basis, samples: int = 513) -> np.ndarray:
    """Upper-triangular ``R (n, n)`` with ``|R a|^2 = L int_0^L |kappa(s; a)|^2 ds`` (radians squared).

    The strain prior's residuals are ``sqrt(strain_prior) R a``: a bend or twist of one radian over the arm
    costs ``strain_prior`` px^2.
    """
    s = np.union1d(np.linspace(0.0, basis_.length_mm, samples), basis_.knots_mm)
    phi = np.asarray(basis_.matrix(jnp.asarray(s)))  # (S, 3, n)
    integrand = np.einsum("sri,srj->sij", phi, phi)
    gram = basis_.length_mm * np.trapezoid(integrand, s, axis=0)
    eigenvalues, vectors = np.linalg.eigh(gram)
    return (vectors * np.sqrt(np.maximum(eigenvalues, 0.0))).T


class _Problem(NamedTuple):
    """What one compiled reconstruction call needs besides the frames (all traced)."""

    model: ShapeModel
    prior: jax.Array
    constant_model: ShapeModel
    constant_prior: jax.Array
    lift: jax.Array
    constant_grid: jax.Array
    options: SolverOptions
    max_rms_px: jax.Array


@functools.partial(jax.jit, static_argnames=("loss",))
def _solve_batch(model: ShapeModel, prior: jax.Array, options: SolverOptions, starts: jax.Array,
                 frames: FrameData, max_iterations: jax.Array, *, loss: str):
    """Levenberg-Marquardt on every frame of a batch ``(B, ...)`` from ``starts (B, n)``.

    The iteration cap is traced, so the short screening solves and the final solve are one compiled program.
    """
    residual = functools.partial(_objective_and_tip, model, prior)

    def single(x0, frame):
        return levenberg_marquardt(residual, x0, frame, options, max_iterations=max_iterations, loss=loss,
                                   with_outputs=True)

    return jax.vmap(single)(starts, frames)


@functools.partial(jax.jit, static_argnames=("loss",))
def _summarise_batch(problem: _Problem, solutions, frames: FrameData, *, loss: str) -> dict:
    return jax.vmap(functools.partial(_summarise, problem, loss=loss))(solutions, frames)


@functools.partial(jax.jit, static_argnames=("count", "loss"))
def _grid_search(problem: _Problem, base_pose: jax.Array, frames: FrameData, *, count: int,
                 loss: str) -> tuple[jax.Array, jax.Array]:
    """Each frame's ``count`` cheapest local minima of the constant-strain objective on the search grid
    (``constant_strain_grid``; no neighbour, diagonals included, is cheaper), cheapest first, as strains
    ``(B, count, C)`` (a frame with fewer minima repeats its cheapest), and the objective at zero strain ``(B,)``.

    The frames ``(B, ...)`` share ``base_pose (4, 4)``, so the grid costs one forward pass per point, none per frame.
    """
    model, grid = problem.constant_model, problem.constant_grid
    frame_count, markers = frames.pixels.shape[:2]
    predicted = jax.vmap(pixels_single, in_axes=(None, 0, None))(model, grid, base_pose)[:, :markers]
    row_weights = jnp.where(frames.observed[..., None], frames.sqrt_weights[:, :, None, None], 0.0)
    row_weights = jnp.broadcast_to(row_weights, frames.pixels.shape).reshape(frame_count, 1, -1)
    prior, _ = _robust(loss, (grid @ problem.constant_prior.T) ** 2, problem.options.loss_scale)
    if loss == "linear":  # |w (p - y)|^2 expanded: two matrix products instead of a (B, G, 4M) array
        weights_sq, observed = row_weights[:, 0] ** 2, frames.pixels.reshape(frame_count, -1)
        flat = predicted.reshape(grid.shape[0], -1)
        edges = (jnp.sum(weights_sq * observed**2, axis=1)[:, None] - 2.0 * (weights_sq * observed) @ flat.T
                 + weights_sq @ (flat**2).T)
    else:
        difference = predicted.reshape(1, grid.shape[0], -1) - frames.pixels.reshape(frame_count, 1, -1)
        edges = jnp.sum(_robust(loss, (row_weights * difference) ** 2, problem.options.loss_scale)[0], axis=2)
    costs = 0.5 * (edges + jnp.sum(prior, axis=1)[None])  # (B, G)

    points, dims = CONSTANT_GRID_POINTS[grid.shape[1]], grid.shape[1]
    cube = jnp.where(jnp.isfinite(costs), costs, jnp.inf).reshape((frame_count,) + (points,) * dims)
    padded = jnp.pad(cube, [(0, 0)] + [(1, 1)] * dims, constant_values=jnp.inf)
    minimum = jnp.ones(cube.shape, dtype=bool)
    for offset in itertools.product((-1, 0, 1), repeat=dims):
        if any(offset):
            minimum &= cube <= padded[(slice(None),) + tuple(slice(1 + o, 1 + o + points) for o in offset)]
    ranked = jnp.where(minimum, cube, jnp.inf).reshape(frame_count, -1)
    picks = []
    for _ in range(count):  # count is small: repeated argmin beats a sort (lax.top_k is slow on CPU)
        picks.append(jnp.argmin(ranked, axis=1))
        ranked = ranked.at[jnp.arange(frame_count), picks[-1]].set(jnp.inf)
    index = jnp.stack(picks, axis=1)
    found = jnp.isfinite(jnp.take_along_axis(jnp.where(minimum.reshape(frame_count, -1), costs, jnp.inf), index, 1))
    return grid[jnp.where(found, index, index[:, :1])], costs[:, grid.shape[0] // 2]


def _seeds(problem: _Problem, frames: FrameData, *, max_iterations: int, loss: str,
           lifts: int) -> tuple[np.ndarray, np.ndarray]:
    """Stage 1: target-basis seeds ``(B, lifts + 1, n)`` of a batch of frames ``(B, ...)`` and which of them
    are distinct ``(B, lifts + 1)`` bool.

    The constant-strain objective is evaluated on a grid (``constant_strain_grid``: a forward pass per grid
    point, shared by the frames with the same base pose); each frame's ``lifts`` cheapest local minima of the grid
    are solved in constant strain (``B * lifts`` problems; they only seed stage 2, so they stop early) and lifted
    into the target basis, and zero strain (the prior's minimum, which wins on some near-straight frames) is
    added. A seed within ``SEED_TOLERANCE`` of an earlier one of its frame is not distinct.
    """
    count, grid = frames.pixels.shape[0], np.asarray(problem.constant_grid)
    starts, zero_cost = np.empty((count, lifts, grid.shape[1])), np.empty(count)
    poses, group = np.unique(np.asarray(frames.base_pose).reshape(count, 16), axis=0, return_inverse=True)
    for index, pose in enumerate(poses):
        members = np.flatnonzero(group.reshape(-1) == index)
        starts[members], zero_cost[members] = _grid_search(problem, pose.reshape(4, 4), _rows(frames, members),
                                                           count=lifts, loss=loss)
    repeated = jax.tree_util.tree_map(lambda x: np.repeat(x, lifts, axis=0), frames)
    stage1 = _solve_batch(problem.constant_model, problem.constant_prior, problem.options,
                          starts.reshape(count * lifts, -1), repeated, min(max_iterations, STAGE1_ITERATIONS),
                          loss=loss)
    cost = np.asarray(stage1.cost).reshape(count, lifts)
    order = np.argsort(np.where(np.isfinite(cost), cost, np.inf), axis=1)
    best = np.take_along_axis(np.asarray(stage1.x).reshape(count, lifts, -1), order[..., None], axis=1)
    constant = np.concatenate([best, np.zeros_like(best[:, :1])], axis=1)  # (B, K, C), zero strain last
    gap = np.max(np.abs(constant[:, :, None] - constant[:, None, :]), axis=-1) * problem.model.arm.length_mm
    earlier = np.tril(np.ones(gap.shape[1:], dtype=bool), k=-1)
    distinct = ~np.any((gap <= SEED_TOLERANCE) & earlier, axis=2)
    # Seeds whose constant-strain cost (zero strain's is on the grid) is far above the best are dropped.
    seed_cost = np.concatenate([np.take_along_axis(cost, order, axis=1), zero_cost[:, None]], axis=1)
    distinct[:, 1:] &= seed_cost[:, 1:] <= SEED_COST_RATIO * seed_cost[:, :1]
    return constant @ np.asarray(problem.lift).T, distinct


def _solve_in_slots(problem: _Problem, starts: np.ndarray, frames: FrameData, max_iterations: int, *,
                    slot: int, loss: str) -> Solution:
    """The target-basis solve of ``P`` problems ``starts (P, n)``, ``frames (P, ...)``, ``slot`` at a time.

    Every call has the same shape, so one compiled program serves the screening, the final solve and its
    stragglers. All slots are dispatched before any result is read, so Python overlaps the computation.
    Returns numpy arrays.
    """
    count = starts.shape[0]
    pending = []
    for begin in range(0, count, slot):
        part = jax.tree_util.tree_map(lambda x, b=begin: _padded(x[b:b + slot], slot), (starts, frames))
        pending.append(_solve_batch(problem.model, problem.prior, problem.options, *part, max_iterations,
                                    loss=loss))
    return jax.tree_util.tree_map(lambda *parts: np.concatenate([np.asarray(x) for x in parts])[:count], *pending)


def _screen(problem: _Problem, frames: FrameData, seeds: np.ndarray, distinct: np.ndarray, *,
            max_iterations: int, slot: int, loss: str) -> np.ndarray:
    """Stage 2's start ``(B, n)``: the distinct seeds ``(B, K, n)`` of each frame take a few steps and the
    cheapest goes on (a frame with one distinct seed starts from it).

    A seed that loses early rarely wins late, and one that wanders (the zero seed takes up to 100 steps) would
    hold up the whole batch's while loop.
    """
    start = seeds[:, 0].copy()
    contested = np.flatnonzero(distinct.sum(axis=1) > 1)
    frame_of, seed_of = np.nonzero(distinct[contested])
    if frame_of.size == 0:
        return start
    frame_of = contested[frame_of]
    screened = _solve_in_slots(problem, seeds[frame_of, seed_of], _rows(frames, frame_of),
                               min(max_iterations, SCREEN_ITERATIONS), slot=slot, loss=loss)
    cost = np.full(distinct.shape, np.inf)
    cost[frame_of, seed_of] = np.where(np.isfinite(screened.cost), screened.cost, np.inf)
    reached = np.zeros(seeds.shape)
    reached[frame_of, seed_of] = screened.x
    pick = np.argmin(cost[contested], axis=1)
    # Where every seed of a frame went non-finite, the final solve starts from (and reports on) a seed itself.
    usable = np.isfinite(cost[contested, pick])[:, None]
    start[contested] = np.where(usable, reached[contested, pick], seeds[contested, pick])
    return start


def _final_solve(problem: _Problem, frames: FrameData, start: np.ndarray, *, max_iterations: int, slot: int,
                 loss: str) -> Solution:
    """Solve every frame from ``start (B, n)`` to convergence: a first round for all, then the stragglers."""
    first = min(max_iterations, FIRST_ROUND_ITERATIONS)
    solution = _solve_in_slots(problem, start, frames, first, slot=slot, loss=loss)
    late = np.flatnonzero(solution.status == MAX_ITERATIONS) if max_iterations > first else np.zeros(0, int)
    if late.size == 0:
        return solution
    rest = _solve_in_slots(problem, solution.x[late], _rows(frames, late), max_iterations - first, slot=slot,
                           loss=loss)
    rest = rest._replace(iterations=rest.iterations + first)
    return jax.tree_util.tree_map(lambda whole, part: _with_rows(whole, late, part), solution, rest)


def _rows(tree: Any, index: np.ndarray) -> Any:
    """The rows ``index`` of every leaf of ``tree`` (numpy)."""
    return jax.tree_util.tree_map(lambda x: np.asarray(x)[index], tree)


def _with_rows(whole: np.ndarray, rows: np.ndarray, values: np.ndarray) -> np.ndarray:
    out = np.array(whole)
    out[rows] = values
    return out


def _solve_frames(problem: _Problem, frames: FrameData, *, max_iterations: int, loss: str, lifts: int) -> dict:
    """Reconstruct a batch of frames ``(B, ...)`` (numpy); returns per-frame arrays.

    Four compiled programs, each compiled once per problem shape: the constant-strain grid search, the
    constant-strain solve, the target-basis solve (screening, final solve and stragglers alike) and the
    summary.
    """
    settings = dict(max_iterations=max_iterations, slot=min(frames.pixels.shape[0], SLOT_PROBLEMS), loss=loss)
    seeds, distinct = _seeds(problem, frames, max_iterations=max_iterations, loss=loss, lifts=lifts)
    start = _screen(problem, frames, seeds, distinct, **settings)
    best = _final_solve(problem, frames, start, **settings)
    return _summarise_batch(problem, best, frames, loss=loss)


def _summarise(problem: _Problem, solution, frame: FrameData, *, loss: str):
    """Per-frame outputs: tip pose, weighted cost, RMS, tip covariance, final status.

    The fit-quality flag uses the RMS over all observed edges, or with a robust loss over its inliers (edges
    within three loss scales), so that outliers the loss rejected do not condemn a good fit.
    """
    model = problem.model
    markers = frame.pixels.shape[0]
    a = solution.x

    poses = poses_single(model, a, frame.base_pose)
    tip_pose, tip_jacobian = poses[-1], solution.outputs_jacobian  # the solver's Jacobian of the tip position
    predicted = model.camera.project(edge_points(model, poses[:markers]))
    distance_sq = jnp.sum((predicted - frame.pixels) ** 2, axis=-1)
    edges = jnp.sum(frame.observed)
    rms = jnp.sqrt(jnp.sum(jnp.where(frame.observed, distance_sq, 0.0)) / jnp.maximum(edges, 1))
    if loss == "linear":
        quality = rms
    else:
        inlier = frame.observed & (distance_sq <= (3.0 * problem.options.loss_scale) ** 2)
        quality = jnp.sqrt(jnp.sum(jnp.where(inlier, distance_sq, 0.0)) / jnp.maximum(jnp.sum(inlier), 1))

    # Gauss-Newton covariance for equal, independent pixel noise: the weights shape the estimator, not the
    # noise, so it is the sandwich sigma^2 A^+ (J_w^T W J_w) A^+ with A = J_w^T J_w, and sigma^2 comes from the
    # unweighted residuals. A^+ inverts only the directions the data determine.
    n = a.shape[0]
    data_rows = 4 * markers
    jac = solution.jacobian[:data_rows]
    row_weights = jnp.repeat(frame.sqrt_weights**2, 4)
    dof = 2 * edges - n
    sigma_sq = jnp.sum(solution.residuals[:data_rows] ** 2 / row_weights) / jnp.where(dof > 0, dof, 1)
    eigenvalues, eigenvectors = jnp.linalg.eigh(jac.T @ jac)
    determined = eigenvalues > 1e-14 * jnp.maximum(eigenvalues[-1], jnp.finfo(jnp.float64).tiny)
    inverse = jnp.where(determined, 1.0 / jnp.where(determined, eigenvalues, 1.0), 0.0)
    pseudo_inverse = (eigenvectors * inverse) @ eigenvectors.T
    coefficient_cov = sigma_sq * pseudo_inverse @ (jac.T @ (row_weights[:, None] * jac)) @ pseudo_inverse
    tip_cov = jnp.where(dof > 0, tip_jacobian @ coefficient_cov @ tip_jacobian.T, jnp.nan)
    # An undetermined direction matters only if it moves the tip (twist of a straight arm does not).
    tip_motion = jnp.linalg.norm(tip_jacobian @ eigenvectors, axis=0)
    rank_deficient = jnp.any(~determined & (tip_motion > 1e-6 * jnp.max(tip_motion)))

    status = jnp.where(rank_deficient | (2 * edges < n), UNDERDETERMINED, solution.status)
    status = jnp.where(_converged(status) & (quality > problem.max_rms_px), HIGH_RESIDUAL, status)
    unsolved = status == UNDERDETERMINED
    status = jnp.where(~unsolved & ~jnp.all(jnp.isfinite(a)), NON_FINITE, status)
    nan_if_unsolved = functools.partial(jnp.where, unsolved, jnp.nan)
    return dict(
        coefficients=nan_if_unsolved(a), tip_poses=nan_if_unsolved(tip_pose),
        cost=2.0 * solution.cost, rms_px=nan_if_unsolved(rms), iterations=solution.iterations, status=status,
        tip_covariance=nan_if_unsolved(tip_cov),
    )


def _converged(status):
    """Whether frame status codes (any shape, numpy, JAX or int) say a convergence test passed."""
    return (status >= GTOL) & (status <= XTOL)


def _masked(pixels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """NaN-marked pixels ``(..., M, 2, 2)`` -> pixels with 0 where unobserved, and the mask ``(..., M, 2)``."""
    observed = np.all(np.isfinite(pixels), axis=-1)
    return np.where(observed[..., None], pixels, 0.0), observed


def _frames_from(dataset: Any, arm, camera, markers_s_mm, base_pose):
    """Normalise a Dataset or plain arrays into (arm, camera, markers, pixels, observed, base pose)."""
    if hasattr(dataset, "observations"):
        arm, camera = arm or dataset.arm, camera or dataset.camera
        markers_s_mm = dataset.markers_s_mm if markers_s_mm is None else markers_s_mm
        base_pose = dataset.base_pose if base_pose is None else base_pose
        pixels, observed = np.asarray(dataset.observations), np.asarray(dataset.observed)
    else:
        pixels, observed = _masked(np.asarray(dataset, np.float64))
    missing = [name for name, value in (("arm", arm), ("camera", camera), ("markers_s_mm", markers_s_mm),
                                        ("base_pose", base_pose)) if value is None]
    if missing:
        raise ValueError(f"reconstruct needs {', '.join(missing)}: pass them, or a dataset that has them")
    if pixels.ndim != 4 or pixels.shape[1:] != (len(markers_s_mm), 2, 2):
        raise ValueError(f"observations must be (F, {len(markers_s_mm)}, 2, 2), got {pixels.shape}")
    return arm, camera, np.asarray(markers_s_mm, np.float64), pixels, observed, np.asarray(base_pose, np.float64)


def _setup(
    dataset: Any,
    basis: str | Basis,
    *,
    arm: Arm | None = None,
    camera: Any = None,
    markers_s_mm: Sequence[float] | None = None,
    base_pose: Any = None,
    weights: Sequence[float] | None = None,
    integrator: str = "magnus4",
    steps: int | None = None,
    loss_scale: float = 1.0,
    options: SolverOptions | None = None,
    max_rms_px: float = DEFAULT_MAX_RMS_PX,
    strain_prior: float = DEFAULT_STRAIN_PRIOR,
) -> tuple[_Problem, FrameData]:
    """The compiled calls' inputs: the problem (models, priors, starts, options) and the frames (numpy)."""
    arm, camera, markers, pixels, observed, base_pose = _frames_from(dataset, arm, camera, markers_s_mm,
                                                                     base_pose)
    target = basis if isinstance(basis, Basis) else make_basis(basis, arm)
    constant = make_basis("pwc1", arm)
    query = np.concatenate([markers, [arm.length_mm]])
    model = make_model(arm, target, camera, query, integrator=integrator, steps=steps)
    constant_model = make_model(arm, constant, camera, query, integrator=integrator)
    weights = default_weights(markers, arm.length_mm) if weights is None else np.asarray(weights, np.float64)
    if weights.shape != markers.shape or np.any(~(weights > 0)):
        raise ValueError(f"weights must be {markers.shape[0]} positive numbers, got {weights}")
    options = (options or SolverOptions())._replace(loss_scale=loss_scale)
    prior_scale = np.sqrt(strain_prior)
    problem = _Problem(model, jnp.asarray(prior_scale * strain_prior_factor(target)), constant_model,
                       jnp.asarray(prior_scale * strain_prior_factor(constant)),
                       jnp.asarray(lift_matrix(constant, target)), jnp.asarray(constant_strain_grid(arm)),
                       options, jnp.asarray(max_rms_px, jnp.float64))
    count = pixels.shape[0]
    frames = FrameData(pixels, observed, np.broadcast_to(np.sqrt(weights), (count, markers.size)),
                       np.broadcast_to(base_pose, (count, 4, 4)))
    return problem, frames


def _result(problem: _Problem, frames: FrameData, outputs: dict) -> Result:
    return Result(base_poses=jnp.asarray(frames.base_pose), model=problem.model,
                  **{key: jnp.asarray(value) for key, value in outputs.items()})


def reconstruct(
    dataset: Any,
    basis: str | Basis = "pwc2",
    *,
    loss: str = "linear",
    max_iterations: int = 100,
    lifts: int = 2,
    progress: bool = False,
    **settings: Any,
) -> Result:
    """Reconstruct every frame of ``dataset`` independently (batched).

    Args:
        dataset: what :func:`load_dataset` returns, or plain observations ``(F, M, 2, 2)`` with NaN where an
            edge was not seen (then ``arm``, ``camera``, ``markers_s_mm`` and ``base_pose`` are required).
        basis: a basis name (``"pwc2"``, ``"poly3"``, ...), a basis JSON path, or a :class:`Basis`.
        loss: ``"linear"``, ``"huber"`` or ``"cauchy"`` on pixel residuals, bending at ``loss_scale`` px.
        max_iterations: cap per solve (static).
        lifts: how many of each frame's best constant-strain grid minima are solved and seed the final basis.
        progress: draw a progress bar on stderr.
        **settings: any of
            ``arm``, ``camera``, ``markers_s_mm``: override (or, for plain arrays, supply) the dataset's;
            ``base_pose``: ``(4, 4)`` or per-frame ``(F, 4, 4)`` camera-from-base, default the dataset's;
            ``weights``: ``(M,)`` marker weights, default ``0.1 + s_m / L``;
            ``integrator``, ``steps``: see :func:`make_model`;
            ``loss_scale``: pixels where a robust loss bends (default 1);
            ``options``: solver tolerances (:class:`SolverOptions`; its ``loss_scale`` is replaced);
            ``max_rms_px``: a converged frame with a larger reprojection RMS is flagged ``high_residual``;
            ``strain_prior``: weight (px^2 per rad^2) of the prior ``L int |kappa|^2 ds``; 0 turns it off.
    """
    if loss not in LOSSES:
        raise ValueError(f"unknown loss {loss!r}; choose one of {LOSSES}")
    problem, frames = _setup(dataset, basis, **settings)
    count = frames.pixels.shape[0]
    chunk = min(count, CHUNK_FRAMES)
    pieces = []
    bar = _ProgressBar(count, enabled=progress)
    for start in range(0, count, chunk):
        part = jax.tree_util.tree_map(lambda x, s=start: _padded(x[s:s + chunk], chunk), frames)
        out = _solve_frames(problem, part, max_iterations=max_iterations, loss=loss, lifts=lifts)
        pieces.append(jax.tree_util.tree_map(lambda x, s=start: np.asarray(x)[: min(chunk, count - s)], out))
        bar.update(min(chunk, count - start))
    bar.close()
    return _result(problem, frames, {key: np.concatenate([p[key] for p in pieces]) for key in pieces[0]})


def objective_residual(model: ShapeModel, prior: jax.Array, a: jax.Array, frame: FrameData) -> jax.Array:
    """The solver's residual vector: weighted edge residuals, then the strain prior's ``sqrt(lambda) R a``."""
    return _objective_and_tip(model, prior, a, frame)[0]


def _objective_and_tip(model: ShapeModel, prior: jax.Array, a: jax.Array,
                       frame: FrameData) -> tuple[jax.Array, jax.Array]:
    """``objective_residual`` and the tip position ``(3,)`` (the model's last query point), from one integration:
    the solver's residual function, so that it returns the tip's Jacobian with the solution."""
    poses = poses_single(model, a, frame.base_pose)
    return jnp.concatenate([_edge_residuals(model, poses, frame), prior @ a]), poses[-1, :3, 3]


def _target_residual(problem: _Problem, a: jax.Array, frame: FrameData) -> jax.Array:
    return objective_residual(problem.model, problem.prior, a, frame)


@functools.partial(jax.jit, static_argnames=("max_iterations", "loss"))
def _track_step(problem: _Problem, previous: jax.Array, frame: FrameData, *, max_iterations: int, loss: str):
    """One tracking step: solve ``frame`` from ``previous`` coefficients; returns (next start, outputs)."""
    solution = levenberg_marquardt(functools.partial(_objective_and_tip, problem.model, problem.prior), previous,
                                   frame, problem.options, max_iterations=max_iterations, loss=loss, with_outputs=True)
    outputs = _summarise(problem, solution, frame, loss=loss)
    return jnp.where(_converged(outputs["status"]), solution.x, previous), outputs


@functools.partial(jax.jit, static_argnames=("max_iterations", "loss"))
def _track_frames(problem: _Problem, initial: jax.Array, frames: FrameData, *, max_iterations: int, loss: str):
    def step(previous, frame):
        return _track_step(problem, previous, frame, max_iterations=max_iterations, loss=loss)

    return jax.lax.scan(step, initial, frames)[1]


def reconstruct_sequence(
    dataset: Any,
    basis: str | Basis = "pwc2",
    *,
    initial: Any = None,
    loss: str = "linear",
    max_iterations: int = 30,
    **settings: Any,
) -> Result:
    """Reconstruct frames of a video in order, each warm-started from the previous frame's solution.

    The first frame (unless ``initial`` coefficients ``(n,)`` are given) is solved as :func:`reconstruct`
    does, with restarts; a frame that fails to converge hands on the last good solution. ``settings`` as
    for :func:`reconstruct`. The whole sequence is one compiled ``lax.scan``.
    """
    problem, frames = _setup(dataset, basis, **settings)
    if initial is None:
        first = jax.tree_util.tree_map(lambda x: x[:1], frames)
        initial = _solve_frames(problem, first, max_iterations=100, loss=loss, lifts=2)["coefficients"][0]
        initial = jnp.nan_to_num(initial)
    outputs = _track_frames(problem, jnp.asarray(initial, jnp.float64), frames, max_iterations=max_iterations,
                            loss=loss)
    return _result(problem, frames, outputs)


class Tracker:
    """Online reconstruction for a control loop: ``step`` solves one frame from the previous solution.

    ``Tracker(dataset, "pwc2")`` takes the same ``settings`` as :func:`reconstruct` (a dataset supplies the
    arm, camera, markers and base pose; its frames are not used). Each ``step`` is one compiled call that takes
    the raw pixels: the fixed problem (models, camera, priors) is baked into it as constants, so nothing is
    flattened or masked eagerly per frame (measured on 2 cores: 1.09 -> about 0.7 ms per frame).

    With ``recover=True`` a frame the warm start does not solve (the arm moved too far since the last frame, so
    the step stops at its iteration cap, goes non-finite or ends at a poor fit) is solved again from scratch as
    :func:`reconstruct` does (grid search and seeds), and its output has ``recovered=True``. The programs for
    that are compiled when the tracker is built, so a jump costs one batch solve of one frame, not a compile.
    """

    def __init__(self, dataset: Any, basis: str | Basis = "pwc2", *, initial: Any = None,
                 loss: str = "linear", max_iterations: int = 30, recover: bool = True, **settings: Any):
        if not hasattr(dataset, "observations"):
            markers = settings["markers_s_mm"]
            dataset = np.full((1, len(markers), 2, 2), np.nan)
        self.problem, frames = _setup(dataset, basis, **settings)
        problem = self.problem
        self._frame = _rows(frames, np.zeros(1, dtype=int))  # a one-frame batch: the recovery's template
        template = jax.tree_util.tree_map(lambda x: jnp.asarray(x[0]), frames)
        n = problem.model.basis.num_coefficients
        self.coefficients = jnp.zeros(n) if initial is None else jnp.asarray(initial, jnp.float64)
        self._loss, self._recover = loss, recover

        def step(previous, pixels):
            observed = jnp.all(jnp.isfinite(pixels), axis=-1)
            frame = template._replace(pixels=jnp.where(observed[..., None], pixels, 0.0), observed=observed)
            return _track_step(problem, previous, frame, max_iterations=max_iterations, loss=loss)

        self._step = jax.jit(step)
        if recover:
            self._solve_from_scratch(np.full(self._frame.pixels.shape[1:], np.nan))  # compile it now

    def step(self, pixels: Any) -> dict:
        """Solve one frame: ``pixels (M, 2, 2)`` with NaN for unseen edges.

        Returns that frame's outputs, as :class:`Result` has them for a batch: ``coefficients (n,)``,
        ``tip_poses (4, 4)``, ``cost``, ``rms_px``, ``iterations``, ``status`` (a code of
        ``FRAME_STATUS_NAMES``), ``tip_covariance (3, 3)``, and ``converged`` (status gtol, ftol or xtol) and
        ``recovered`` (solved from scratch after a jump).
        """
        pixels = np.asarray(pixels, np.float64)
        self.coefficients, outputs = self._step(self.coefficients, pixels)
        status = int(outputs["status"])
        recovered = self._recover and not (_converged(status) or status == UNDERDETERMINED)
        if recovered:
            outputs = self._solve_from_scratch(pixels)
            status = int(outputs["status"])
            if _converged(status):
                self.coefficients = outputs["coefficients"]
        return dict(outputs, converged=_converged(status), recovered=recovered)

    def _solve_from_scratch(self, pixels: np.ndarray) -> dict:
        pixels, observed = _masked(pixels[None])
        frame = self._frame._replace(pixels=pixels, observed=observed)
        outputs = _solve_frames(self.problem, frame, max_iterations=100, loss=self._loss, lifts=2)
        return {key: jnp.asarray(value[0]) for key, value in outputs.items()}


def _padded(x: np.ndarray, size: int) -> np.ndarray:
    """Pad the leading axis to ``size`` by repeating the last row (so the compiled shape never changes)."""
    x = np.asarray(x)
    if x.shape[0] == size:
        return x
    return np.concatenate([x, np.repeat(x[-1:], size - x.shape[0], axis=0)])


class _ProgressBar:
    """A minimal text progress bar on stderr (frames done, rate, elapsed)."""

    def __init__(self, total: int, enabled: bool):
        self.total, self.done, self.enabled, self.start = total, 0, enabled, time.perf_counter()

    def update(self, n: int) -> None:
        self.done += n
        if not self.enabled:
            return
        width = 30
        filled = int(width * self.done / max(self.total, 1))
        elapsed = time.perf_counter() - self.start
        sys.stderr.write(f"\r[{'#' * filled}{'.' * (width - filled)}] {self.done}/{self.total} frames "
                         f"{elapsed:.1f} s")
        sys.stderr.flush()

    def close(self) -> None:
        if self.enabled:
            sys.stderr.write("\n")


