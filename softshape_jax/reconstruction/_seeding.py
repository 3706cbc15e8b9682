"""Initialisation: seeds that avoid the wrong minima the paper's zero start can fall into (mirrored or
over-twisted shapes).

The constant-strain (``pwc1``) objective is searched on a dense grid of constant strains (one forward pass per
grid point, shared by all frames), the best local minima of the grid are lifted into the requested basis (the
least-squares map between the two spans, exact when ``pwc1``'s span is inside the target's) and solved in
constant strain (for a ``pwcN`` target in the target basis's solver, held to the lifted span by a stiff
penalty: :meth:`Problem.in_span`; else in ``pwc1``'s); where a second minimum or zero strain comes close in
cost, the richer basis takes a few steps from each (screening), and the cheapest is solved to convergence. A
frame with a coefficient prior (the actuation inputs') adds the prior's mean to its seeds.
"""

from __future__ import annotations

import collections
import hashlib
import itertools
import threading
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from .._cache import persistent_jit
from ..model import FrameData, ShapeModel, compared, contour_pixels, edge_pixels, num_views, poses_single
from ..solve import robust_loss
from ._problem import CONSTANT_GRID_POINTS, Problem
from .execution._batching import fetched, placed, rows, solve_in_slots

STAGE1_ITERATIONS = 3
"""Constant-strain steps from each grid minimum: stage 1 only seeds stage 2 (measured on three simulated
100-frame sets: final costs with 3 steps equal those with 5 to 2e-11 relative)."""
SCREEN_ITERATIONS = 3
"""Steps every stage-2 seed takes before only the cheapest goes on (measured on three simulated 100-frame sets:
the pick ends within 2e-11 relative cost of the best of all seeds run to convergence; 1 step missed by 4 %)."""
COARSE_OUTLINE_STRIDE = 4
"""Outline points (of up to ``MAX_OUTLINE_POINTS``) skipped between those the grid search's contour term uses."""
SEED_TOLERANCE = 1e-3
"""Radians over the arm: constant-strain seeds of a frame closer than this are the same seed."""
SEED_COST_RATIO = 4.0
"""A constant-strain minimum costlier than this times the frame's cheapest seeds nothing (measured on three
simulated 100-frame sets: a second minimum never ended cheaper than the first; where it survives this test it is a
near tie, like a mirrored shape)."""
GRID_COST_RATIO = 30.0
"""A further minimum of the grid costlier than this times the frame's cheapest is not solved in constant strain
(it seeds nothing). Measured on five simulated 100-frame sets x ``pwc2``, ``poly2``, ``pwc3``: not solving those
above 10x or 30x left every final cost as it was; 52-65 frames of 100 have their second grid minimum above 30x,
27-40 have none, 6-11 have one to solve."""
STAGE1_SPARE = 0.25
"""Lanes of ``pwc1``'s own constant-strain solve (:func:`solves_in_span` False) for the further minima, as a
share of ``frames x (lifts - 1)``: the solve is one compiled width per chunk (frames plus these), and more minima
than fit take another call."""


GRID_PIXELS_KEPT = 16
"""Rigs (camera, arm, markers, base pose) whose search-grid pixels (:func:`grid_pixels`) a process keeps."""
_grid_pixels_kept: collections.OrderedDict = collections.OrderedDict()
_grid_pixels_lock = threading.Lock()


@persistent_jit(static_argnames=("markers",))
def grid_pixels(model: ShapeModel, grid: jax.Array, base_pose: jax.Array, *, markers: int) -> jax.Array:
    """The edge pixels ``(G, V M, 2, 2)`` of the constant strains ``grid (G, C)`` (``Problem.constant_grid``)
    through the constant-strain ``model`` at its first ``markers`` query points (every camera's, in turn), seen
    from ``base_pose (4, 4)``: one forward pass per grid point."""
    return jax.vmap(lambda a: edge_pixels(model, poses_single(model, a, base_pose)[:markers],
                                          model.s_mm[:markers]))(grid)


def rig_grid_pixels(problem: Problem, base_pose: np.ndarray, markers: int) -> np.ndarray:
    """:func:`grid_pixels` (numpy), computed once per rig: they depend on the camera, the arm, the markers and
    the base pose only, not on the frames (measured, a warm 100-frame ``pwc2`` grid search, best of 40 in turns:
    3.0-3.2 ms with them computed, 1.9-2.2 ms with them kept). The last ``GRID_PIXELS_KEPT`` rigs are kept, by
    a digest of everything the pixels depend on."""
    leaves, structure = jax.tree_util.tree_flatten((problem.constant_model, problem.constant_grid, base_pose))
    digest = hashlib.blake2b(f"{structure}|{markers}".encode(), digest_size=20)
    for leaf in map(np.asarray, leaves):
        digest.update(f"{leaf.dtype}{leaf.shape}".encode())
        digest.update(np.ascontiguousarray(leaf).tobytes())
    key = digest.digest()
    with _grid_pixels_lock:
        if key in _grid_pixels_kept:
            _grid_pixels_kept.move_to_end(key)
            return _grid_pixels_kept[key]
    pixels = np.asarray(grid_pixels(problem.constant_model, problem.constant_grid, base_pose, markers=markers))
    with _grid_pixels_lock:
        _grid_pixels_kept[key] = pixels
        while len(_grid_pixels_kept) > GRID_PIXELS_KEPT:
            _grid_pixels_kept.popitem(last=False)
    return pixels


@persistent_jit(static_argnames=("count", "loss"))
def grid_search(problem: Problem, base_pose: jax.Array, frames: FrameData, predicted: jax.Array, *, count: int,
                loss: str) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Each frame's ``count`` cheapest local minima of the constant-strain objective on the search grid
    (``constant_strain_grid``; no neighbour, diagonals included, is cheaper), cheapest first: their strains
    ``(B, count, C)`` and objective ``(B, count)`` (a frame with fewer minima repeats its cheapest, at an infinite
    cost), and the objective at zero strain ``(B,)``.

    The frames ``(B, ...)`` share ``base_pose (4, 4)`` and the grid's pixels ``predicted`` (:func:`grid_pixels`),
    so the grid costs no forward pass per frame.
    """
    model, grid = problem.constant_model, problem.constant_grid
    frame_count = frames.pixels.shape[0]
    row_weights = jnp.where(frames.observed[..., None], frames.sqrt_weights[:, :, None, None], 0.0)
    row_weights = jnp.broadcast_to(row_weights, frames.pixels.shape).reshape(frame_count, 1, -1)
    prior, _ = robust_loss(loss, (grid @ problem.constant_prior.T) ** 2, problem.options.loss_scale)
    if loss == "linear":  # |w (p - y)|^2 expanded: two matrix products instead of a (B, G, 4M) array
        weights_sq, observed = row_weights[:, 0] ** 2, frames.pixels.reshape(frame_count, -1)
        flat = predicted.reshape(grid.shape[0], -1)
        edges = (jnp.sum(weights_sq * observed**2, axis=1)[:, None] - 2.0 * (weights_sq * observed) @ flat.T
                 + weights_sq @ (flat**2).T)
    else:
        difference = predicted.reshape(1, grid.shape[0], -1) - frames.pixels.reshape(frame_count, 1, -1)
        edges = jnp.sum(robust_loss(loss, (row_weights * difference) ** 2, problem.options.loss_scale)[0], axis=2)
    if frames.outline is not None:
        # Only frames without marker edges search by their outline: the coarse contour term ranks the grid worse
        # than the markers do (measured: seeds from it end in costlier minima on strongly bent arms).
        marked = jnp.any(frames.observed, axis=(1, 2))[:, None]
        contour = jax.lax.cond(jnp.all(marked), lambda: jnp.zeros_like(edges),  # (skipped where every frame has)
                               lambda: _coarse_contour_cost(model, grid, base_pose, frames))
        edges = edges + jnp.where(marked, 0.0, contour)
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
    minimum_cost = jnp.take_along_axis(jnp.where(minimum.reshape(frame_count, -1), costs, jnp.inf), index, 1)
    found = jnp.isfinite(minimum_cost)
    return (grid[jnp.where(found, index, index[:, :1])], jnp.where(found, minimum_cost, jnp.inf),
            costs[:, grid.shape[0] // 2])


def solved_minima(minimum_cost: Any) -> Any:
    """Which grid minima ``(B, lifts)`` (their costs, from :func:`grid_search`) the constant-strain stage solves:
    each frame's cheapest, and the others within ``GRID_COST_RATIO`` of it (numpy or jax)."""
    return (minimum_cost <= GRID_COST_RATIO * minimum_cost[:, :1]) | (np.arange(minimum_cost.shape[1]) == 0)


def stage1_lanes(frames: int, lifts: int, devices: int = 1, threads: int = 1) -> int:
    """Problems per call of ``pwc1``'s own constant-strain solve of ``frames`` frames: one lane per frame and
    ``STAGE1_SPARE`` of the further minima, a whole number per device, split into ``threads`` calls."""
    spare = -(-int(np.ceil(STAGE1_SPARE * (lifts - 1) * frames)) // devices) * devices
    return -(-(frames + spare) // (threads * devices)) * devices


def solves_in_span(problem: Problem) -> bool:
    """Whether stage 1 solves its constant strains in the target basis's own solver (:meth:`Problem.in_span`),
    not in ``pwc1``'s: where the target basis is piecewise constant (``pwcN``, integrated exactly, a few
    exponentials a step), so that a cold start compiles one solver, not two (measured on 2 cores, 100 ``pwc2``
    frames: 4.1-4.5 s against 5.8-6.4 s cold, 21-22 ms against 19.5 ms warm). A basis integrated in steps costs
    several times ``pwc1``'s per step, and there ``pwc1``'s own solver pays for its compile (measured, ``poly2``:
    the seeds took 18.5 ms in the target basis against 6.6 ms in ``pwc1``, the warm batch 59.5 ms against 48)."""
    return problem.model.basis.piecewise_constant


def _coarse_contour_cost(model, grid: jax.Array, base_pose: jax.Array, frames: FrameData) -> jax.Array:
    """``(B, G)`` the contour term on the search grid, coarsely: the model's contour points against every
    ``COARSE_OUTLINE_STRIDE``-th outline point (nearest point, not segment), frame by frame to bound memory."""
    markers = frames.pixels.shape[1]
    pixels, visible = jax.vmap(lambda a: contour_pixels(model, poses_single(model, a, base_pose), markers))(grid)

    outline = frames.outline

    def one(frame_outline):
        points, valid = frame_outline.points[::COARSE_OUTLINE_STRIDE], frame_outline.valid[::COARSE_OUTLINE_STRIDE]
        distance_sq = jnp.sum((pixels[:, :, None, :] - points[None, None]) ** 2, axis=-1)
        nearest = jnp.min(jnp.where(valid[None, None], distance_sq, jnp.inf), axis=-1)
        counted = compared(visible, frame_outline._replace(valid=valid))  # (valid as strided)
        return frame_outline.sqrt_weight**2 * jnp.sum(jnp.where(counted, nearest, 0.0), axis=1)

    return jax.lax.map(one, outline)


def base_pose_groups(frames: FrameData) -> list[tuple[np.ndarray, np.ndarray]]:
    """The distinct base poses ``(4, 4)`` of frames ``(B, ...)`` (numpy), each with the indices of its frames:
    the grid search shares one forward pass per point among the frames of a pose."""
    count = frames.pixels.shape[0]
    poses, group = np.unique(np.asarray(frames.base_pose).reshape(count, 16), axis=0, return_inverse=True)
    return [(pose.reshape(4, 4), np.flatnonzero(group.reshape(-1) == index)) for index, pose in enumerate(poses)]


def grid_minima(problem: Problem, frames: FrameData, *, lifts: int, loss: str,
                sharding: Any = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`grid_search` of a batch of frames ``(B, ...)`` (numpy), one call per base pose the frames share
    (:func:`base_pose_groups`) on the rig's kept grid pixels (:func:`rig_grid_pixels`): each frame's ``lifts``
    cheapest grid minima ``(B, lifts, C)``, their objective ``(B, lifts)`` and the objective at zero strain
    ``(B,)``. The calls spread their frames over ``sharding``'s devices where the frames divide among them."""
    count, grid = frames.pixels.shape[0], np.asarray(problem.constant_grid)
    starts, minimum_cost = np.empty((count, lifts, grid.shape[1]), grid.dtype), np.empty((count, lifts), grid.dtype)
    zero_cost = np.empty(count, grid.dtype)
    markers = frames.pixels.shape[1] // num_views(problem.constant_model)
    for pose, members in base_pose_groups(frames):
        predicted = rig_grid_pixels(problem, pose, markers)
        starts[members], minimum_cost[members], zero_cost[members] = fetched(
            grid_search(problem, pose, placed(rows(frames, members), sharding), predicted, count=lifts, loss=loss))
    return starts, minimum_cost, zero_cost


def seeds(problem: Problem, frames: FrameData, minima: tuple[np.ndarray, np.ndarray, np.ndarray], *,
          max_iterations: int, slot: int, loss: str, sharding: Any = None,
          threads: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Stage 1: target-basis seeds ``(B, K, n)`` of a batch of frames ``(B, ...)`` from their grid ``minima``
    (:func:`grid_minima`), and which of them are distinct ``(B, K)`` bool; ``K = lifts + 1``, or ``lifts + 2``
    when the frames have a coefficient prior.

    The minima that :func:`solved_minima` keeps are solved in constant strain, lifted into the target basis:
    in the target basis's own solver (:meth:`Problem.in_span`, ``slot`` problems per call) or in ``pwc1``'s
    (``stage1_lanes`` per call), as :func:`solves_in_span` says, ``threads`` calls at once; they only seed stage
    2, so they stop early. Then :func:`candidates`: zero strain (the prior's minimum,
    which wins on some near-straight frames) is added, a seed within ``SEED_TOLERANCE`` of an earlier one of its
    frame is not distinct, and a frame with a coefficient prior adds its mean last (distinct where the prior is
    not zero).
    """
    starts, minimum_cost, zero_cost = minima
    frame_of, minimum_of = np.nonzero(solved_minima(minimum_cost))
    lift, steps = np.asarray(problem.lift), min(max_iterations, STAGE1_ITERATIONS)
    constant_frames = rows(stage1_frames(problem, frames), frame_of)
    if solves_in_span(problem):
        stage1 = solve_in_slots(problem.in_span(), starts[frame_of, minimum_of] @ lift.T, constant_frames, steps,
                                slot=slot, loss=loss, sharding=sharding, threads=threads)
    else:
        lanes = stage1_lanes(frames.pixels.shape[0], minimum_cost.shape[1],
                             1 if sharding is None else sharding.mesh.size, threads)
        stage1 = solve_in_slots(problem, starts[frame_of, minimum_of], constant_frames, steps, slot=lanes,
                                loss=loss, sharding=sharding, threads=threads, constant=True)
        stage1 = stage1._replace(x=stage1.x @ lift.T)
    cost = np.full(minimum_cost.shape, np.inf, problem.dtype)
    reached = np.zeros(minimum_cost.shape + (stage1.x.shape[1],), problem.dtype)
    cost[frame_of, minimum_of], reached[frame_of, minimum_of] = stage1.cost, stage1.x
    return fetched(candidates(problem, cost, reached, zero_cost, minimum_cost, frames.coefficient_prior))


def stage1_frames(problem: Problem, frames: FrameData) -> FrameData:
    """``frames`` as stage 1 solves them: without their coefficient prior (it is on the target basis's full
    coefficients). In the target basis's solver (:func:`solves_in_span`) a zero prior keeps the frames' structure,
    so that one program serves both; ``pwc1``'s solver takes none."""
    prior = frames.coefficient_prior
    if prior is None or not solves_in_span(problem):
        return frames._replace(coefficient_prior=None)
    return frames._replace(coefficient_prior=prior._replace(factor=np.zeros(np.shape(prior.factor),
                                                                            prior.factor.dtype)))


@persistent_jit
def candidates(problem: Problem, cost: jax.Array, reached: jax.Array, zero_cost: jax.Array, minimum_cost: jax.Array,
               coefficient_prior: Any) -> tuple[jax.Array, jax.Array]:
    """The target-basis seeds ``(B, K, n)`` and which are distinct ``(B, K)`` from the constant-strain solves'
    costs ``(B, lifts)`` and target coefficients ``(B, lifts, n)`` (in ``lift``'s span, but for the penalty's
    slack), the objective at zero strain ``(B,)``, the grid minima's costs ``(B, lifts)`` (a minimum
    :func:`solved_minima` leaves out seeds nothing) and the frames' coefficient prior (or None): cheapest first,
    zero strain, then the prior's mean (see :func:`seeds`), each the lift of its constant strain."""
    solved = solved_minima(minimum_cost)
    cost = jnp.where(solved, cost, jnp.inf)
    order = jnp.argsort(jnp.where(jnp.isfinite(cost), cost, jnp.inf), axis=1)
    best = jnp.take_along_axis(reached, order[..., None], axis=1) @ jnp.linalg.pinv(problem.lift).T
    constant = jnp.concatenate([best, jnp.zeros_like(best[:, :1])], axis=1)  # (B, K, C), zero strain last
    gap = jnp.max(jnp.abs(constant[:, :, None] - constant[:, None, :]), axis=-1) * problem.model.arm.length_mm
    earlier = jnp.tril(jnp.ones(gap.shape[1:], dtype=bool), k=-1)
    seeded = jnp.concatenate([jnp.take_along_axis(solved, order, axis=1), jnp.ones_like(solved[:, :1])], axis=1)
    distinct = ~jnp.any((gap <= SEED_TOLERANCE) & earlier & seeded[:, None, :], axis=2) & seeded
    # Seeds whose constant-strain cost (zero strain's is on the grid) is far above the best are dropped.
    seed_cost = jnp.concatenate([jnp.take_along_axis(cost, order, axis=1), zero_cost[:, None]], axis=1)
    distinct = distinct.at[:, 1:].set(distinct[:, 1:] & (seed_cost[:, 1:] <= SEED_COST_RATIO * seed_cost[:, :1]))
    lifted = constant @ problem.lift.T
    if coefficient_prior is None:
        return lifted, distinct
    # The actuation inputs' prediction is one more seed (screened like the others), where a frame has a prior.
    with_prior = jnp.any(coefficient_prior.factor != 0, axis=(1, 2))
    return (jnp.concatenate([lifted, coefficient_prior.mean[:, None]], axis=1),
            jnp.concatenate([distinct, with_prior[:, None]], axis=1))


def screen(problem: Problem, frames: FrameData, seeds: np.ndarray, distinct: np.ndarray, *,
           max_iterations: int, slot: int, loss: str, sharding: Any = None, threads: int = 1) -> np.ndarray:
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
    screened = solve_in_slots(problem, seeds[frame_of, seed_of], rows(frames, frame_of),
                               min(max_iterations, SCREEN_ITERATIONS), slot=slot, loss=loss, sharding=sharding,
                               threads=threads)
    cost = np.full(distinct.shape, np.inf)
    cost[frame_of, seed_of] = np.where(np.isfinite(screened.cost), screened.cost, np.inf)
    reached = np.zeros(seeds.shape, seeds.dtype)
    reached[frame_of, seed_of] = screened.x
    pick = np.argmin(cost[contested], axis=1)
    # Where every seed of a frame went non-finite, the final solve starts from (and reports on) a seed itself.
    usable = np.isfinite(cost[contested, pick])[:, None]
    start[contested] = np.where(usable, reached[contested, pick], seeds[contested, pick])
    return start

