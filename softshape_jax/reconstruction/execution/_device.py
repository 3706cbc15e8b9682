"""The whole reconstruction of a batch as one compiled program: grid search, constant-strain seeds, screening,
final solve with its stragglers, summary, with no return to the host in between.

The slotted path (``_batching``) reads every stage's results on the host to choose what runs next (which frames
are contested, which problems are still running) and solves in small slots, which suits a CPU: a vmapped while
loop costs its slowest lane's steps times its width. Here every choice is a ``jnp.where`` on the device, every
distinct seed of every frame is screened (a frame with one distinct seed keeps its first, as on the host path), and
the stragglers of the final solve's first round are gathered by sorting, ``straggler_slot`` at a time, in a
``lax.while_loop`` until none is left: the same problems, started from the same points, so the same solutions.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ..._cache import persistent_jit
from ...model import FrameData, num_views
from ...solve import Solution, Status
from .._config import BatchPolicy
from .._problem import Problem
from .._seeding import (
    SCREEN_ITERATIONS,
    STAGE1_ITERATIONS,
    candidates,
    grid_pixels,
    grid_search,
    solves_in_span,
    stage1_frames,
)
from .._summary import FrameSummary, summarise_batch
from ._batching import solve_batch


def runs_on_device(policy: BatchPolicy, frames: FrameData) -> bool:
    """Whether ``frames`` are reconstructed by :func:`reconstruct_on_device`: where ``policy`` says so
    (:meth:`BatchPolicy.on_device`) and the cost is the markers' (a contour keeps the slotted path)."""
    return frames.outline is None and policy.on_device()


def screened_problems(chunk: int, lifts: int) -> int:
    """Problems the device program solves at once, at most: every seed of every frame of a chunk (``lifts``
    constant-strain minima, zero strain and the prior's mean); what its working memory scales with."""
    return chunk * (lifts + 2)


@persistent_jit(static_argnames=("loss", "lifts", "first_round", "straggler_slot"))
def reconstruct_on_device(problem: Problem, base_pose: jax.Array, frames: FrameData, max_iterations: jax.Array, *,
                          loss: str, lifts: int, first_round: int, straggler_slot: int) -> FrameSummary:
    """Reconstruct frames ``(B, ...)`` that share ``base_pose (4, 4)``: their summaries ``(B, ...)``.

    Args:
        max_iterations: ``()`` the final solve's step cap (traced).
        loss: the robust loss's name.
        lifts: constant-strain minima per frame that seed the target basis.
        first_round: steps of the final solve before the problems still running are gathered.
        straggler_slot: problems per call of the stragglers' rounds (at most ``B``).
    """
    count = frames.pixels.shape[0]
    markers = frames.pixels.shape[1] // num_views(problem.constant_model)
    predicted = grid_pixels(problem.constant_model, problem.constant_grid, base_pose, markers=markers)
    starts, minimum_cost, zero_cost = grid_search(problem, base_pose, frames, predicted, count=lifts, loss=loss)
    steps, starts = jnp.minimum(max_iterations, STAGE1_ITERATIONS), starts.reshape(count * lifts, -1)
    repeated = jax.tree_util.tree_map(lambda x: jnp.repeat(x, lifts, axis=0), stage1_frames(problem, frames))
    if solves_in_span(problem):
        in_span = problem.in_span()
        stage1 = solve_batch(problem.model, in_span.prior, in_span.options, starts @ problem.lift.T, repeated,
                             steps, loss=loss)
    else:
        stage1 = solve_batch(problem.constant_model, problem.constant_prior, problem.options, starts, repeated,
                             steps, loss=loss)
        stage1 = stage1._replace(x=stage1.x @ problem.lift.T)
    seeds, distinct = candidates(problem, stage1.cost.reshape(count, lifts), stage1.x.reshape(count, lifts, -1),
                                 zero_cost, minimum_cost, frames.coefficient_prior)
    start = _screened(problem, frames, seeds, distinct, max_iterations, loss=loss)
    first = jnp.minimum(max_iterations, first_round)
    solution = solve_batch(problem.model, problem.prior, problem.options, start, frames, first, loss=loss)
    solution = _stragglers_solved(problem, frames, solution, max_iterations, first, loss=loss,
                                  slot=min(straggler_slot, count))
    return summarise_batch(problem, solution, frames, loss=loss)


def _screened(problem: Problem, frames: FrameData, seeds: jax.Array, distinct: jax.Array, max_iterations, *,
              loss: str) -> jax.Array:
    """Stage 2's start ``(B, n)`` (as ``_seeding.screen``): every seed ``(B, K, n)`` takes a few steps; a frame
    with more than one distinct seed goes on from its cheapest distinct one's point (from the seed itself where
    every one went non-finite), the others from their first seed."""
    count, kinds = distinct.shape
    tiled = jax.tree_util.tree_map(lambda x: jnp.repeat(x, kinds, axis=0), frames)
    screened = solve_batch(problem.model, problem.prior, problem.options, seeds.reshape(count * kinds, -1), tiled,
                           jnp.minimum(max_iterations, SCREEN_ITERATIONS), loss=loss)
    cost = screened.cost.reshape(count, kinds)
    cost = jnp.where(distinct & jnp.isfinite(cost), cost, jnp.inf)
    pick = jnp.argmin(cost, axis=1)
    frame = jnp.arange(count)
    usable = jnp.isfinite(cost[frame, pick])[:, None]
    chosen = jnp.where(usable, screened.x.reshape(count, kinds, -1)[frame, pick], seeds[frame, pick])
    contested = (jnp.sum(distinct, axis=1) > 1)[:, None]
    return jnp.where(contested, chosen, seeds[:, 0])


def _stragglers_solved(problem: Problem, frames: FrameData, solution: Solution, max_iterations, first, *,
                       loss: str, slot: int) -> Solution:
    """``solution`` with every problem its first round left running (``MAX_ITERATIONS`` after ``first`` steps,
    where ``max_iterations`` allows more) solved on from there, ``slot`` problems per round, the rounds in a
    device loop until none is left."""
    pending = (solution.status == Status.MAX_ITERATIONS) & (max_iterations > first)

    def rounds_left(state) -> jax.Array:
        return jnp.any(state[1])

    def one_round(state):
        whole, waiting = state
        index = jnp.argsort(~waiting, stable=True)[:slot]  # the waiting problems first
        taken = waiting[index]
        part = solve_batch(problem.model, problem.prior, problem.options, whole.x[index],
                           jax.tree_util.tree_map(lambda x: x[index], frames), max_iterations - first, loss=loss)
        part = part._replace(iterations=part.iterations + first)

        def merged(all_rows, new_rows):
            keep = taken.reshape(taken.shape + (1,) * (new_rows.ndim - 1))
            return all_rows.at[index].set(jnp.where(keep, new_rows, all_rows[index]))

        return jax.tree_util.tree_map(merged, whole, part), waiting.at[index].set(False)

    return jax.lax.while_loop(rounds_left, one_round, (solution, pending))[0]
