"""Batches of problems through the compiled solver: fixed-size slots, the stragglers gathered into slots of their
own (:class:`BatchPolicy` says how big), spread over the devices of one process or of several
(:func:`join_processes`), dispatched from several host threads at once where the policy says so."""

from __future__ import annotations

import contextvars
import threading
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any

import jax
import numpy as np
from jax.experimental import multihost_utils

from ..._cache import persistent_jit
from ...model import FrameData, ShapeModel
from ...solve import Solution, SolverOptions, Status, levenberg_marquardt_batch
from .._config import BatchPolicy
from .._problem import Problem, objective_and_tip


@persistent_jit(static_argnames=("loss",))
def solve_batch(model: ShapeModel, prior: jax.Array, options: SolverOptions, starts: jax.Array,
                frames: FrameData, max_iterations: jax.Array, *, loss: str) -> Solution:
    """Levenberg-Marquardt on every frame of a batch ``(B, ...)`` from ``starts (B, n)``; the residual sees
    ``(model, prior, frame)`` as data.

    The iteration cap is traced, so the short screening solves and the final solve are one compiled program.
    """
    return levenberg_marquardt_batch(objective_and_tip, starts, (model, prior, frames), options,
                                     data_axes=(None, None, 0), max_iterations=max_iterations, loss=loss,
                                     with_outputs=True)


def padded(x: np.ndarray, size: int) -> np.ndarray:
    """Pad the leading axis to ``size`` by repeating the last row (so the compiled shape never changes)."""
    x = np.asarray(x)
    if x.shape[0] == size:
        return x
    return np.concatenate([x, np.repeat(x[-1:], size - x.shape[0], axis=0)])


def placed(tree: Any, sharding: Any) -> Any:
    """``tree`` (numpy) spread over ``sharding``'s devices along the leading axis, where its length divides among
    them; else as it is (one device)."""
    if sharding is None:
        return tree
    devices = sharding.mesh.size
    leaves = jax.tree_util.tree_leaves(tree)
    if any(np.ndim(leaf) == 0 or np.shape(leaf)[0] % devices for leaf in leaves):
        return tree
    return jax.device_put(tree, sharding)


def fetched(tree: Any) -> Any:
    """Every leaf of ``tree`` as numpy on this process; an array spread over several processes' devices is
    gathered from all of them first (every process calls this at the same point, as it calls the compiled
    programs)."""
    def one(leaf: Any) -> np.ndarray:
        if isinstance(leaf, jax.Array) and not leaf.is_fully_addressable:
            leaf = multihost_utils.process_allgather(leaf, tiled=True)
        return np.asarray(leaf)

    return jax.tree_util.tree_map(one, tree)


def join_processes(coordinator: str, num_processes: int, process_id: int) -> None:
    """Join ``num_processes`` processes (hosts) into one JAX runtime through ``coordinator`` (``HOST:PORT``, the
    process 0's address), before any computation: afterwards ``jax.devices()`` lists every process's devices, so
    :meth:`BatchPolicy.sharding`'s mesh spans them all. Every process runs the same program on the same inputs
    (each places and computes its own devices' frames); on the CPU their collectives go through gloo."""
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(coordinator_address=coordinator, num_processes=num_processes, process_id=process_id)


def rows(tree: Any, index: np.ndarray) -> Any:
    """The rows ``index`` of every leaf of ``tree`` (numpy)."""
    return jax.tree_util.tree_map(lambda x: np.asarray(x)[index], tree)


def with_rows(whole: Any, index: np.ndarray, part: Any) -> Any:
    """``whole`` (a pytree of arrays) with the rows ``index`` of every leaf replaced by ``part``'s (numpy)."""

    def replaced(leaf, values):
        out = np.array(leaf)
        out[index] = values
        return out

    return jax.tree_util.tree_map(replaced, whole, part)


def slot_of(tree: Any, begin: int, slot: int, sharding: Any = None) -> Any:
    """The rows ``begin, ..., begin + slot - 1`` of every leaf of ``tree`` (numpy; padded by repeating the last
    row), placed on ``sharding``'s devices: the arguments of one call of :func:`solve_in_slots`."""
    return placed(jax.tree_util.tree_map(lambda x: padded(np.asarray(x)[begin:begin + slot], slot), tree), sharding)


_pool_lock = threading.Lock()
_pools: dict[tuple[str, int], ThreadPoolExecutor] = {}


def in_pool(name: str, workers: int, function: Callable, *args: Any) -> Future:
    """``function(*args)`` in the process's pool ``name`` of ``workers`` threads (made on first use; its threads
    are named ``name_0``, ...), in a copy of the caller's context (its ``programs_kept``, say)."""
    with _pool_lock:
        if (name, workers) not in _pools:
            _pools[name, workers] = ThreadPoolExecutor(max_workers=workers, thread_name_prefix=name)
    return _pools[name, workers].submit(contextvars.copy_context().run, function, *args)


def in_threads(function: Callable[[Any], Any], items: Sequence[Any], threads: int) -> list:
    """``[function(item) for item in items]`` with the calls dispatched from ``threads`` threads at once: the first
    from this one (where its program is new, it is compiled once, here, before the others call it), the others
    from worker threads (:func:`in_pool`) that wait for their results.

    XLA:CPU runs the programs dispatched from one thread one after another on one core, and those of different
    threads side by side (measured on 2 cores: five slots of the final solve, 7.9-9.4 ms from one thread,
    4.8-6.0 ms from two).
    """
    if threads <= 1 or len(items) <= 1:
        return [function(item) for item in items]
    first = function(items[0])

    def waited(item):
        return jax.block_until_ready(function(item))

    futures = [in_pool("softshape-slots", threads, waited, item) for item in items[1:]]
    return [first] + [future.result() for future in futures]


def solve_in_slots(problem: Problem, starts: np.ndarray, frames: FrameData, max_iterations: int, *,
                   slot: int, loss: str, sharding: Any = None, threads: int = 1, constant: bool = False) -> Solution:
    """The target-basis solve (with ``constant``, the constant-strain basis's) of ``P`` problems
    ``starts (P, n)``, ``frames (P, ...)``, ``slot`` at a time (each slot spread over ``sharding``'s devices, when
    given), dispatched from ``threads`` host threads at once (:func:`in_threads`).

    Every call has the same shape, so one compiled program serves the screening, the final solve and its
    stragglers, and for a ``pwcN`` basis the seeds' constant-strain solve (``problem.in_span()``). All slots are
    dispatched before any result is read, so Python overlaps the computation. Returns numpy arrays.
    """
    count = starts.shape[0]
    model, prior = (problem.constant_model, problem.constant_prior) if constant else (problem.model, problem.prior)
    parts = [slot_of((starts, frames), begin, slot, sharding) for begin in range(0, count, slot)]
    pending = in_threads(lambda part: solve_batch(model, prior, problem.options, *part, max_iterations, loss=loss),
                         parts, threads)
    return jax.tree_util.tree_map(lambda *parts: np.concatenate(parts)[:count], *fetched(pending))


def final_solve(problem: Problem, frames: FrameData, start: np.ndarray, *, max_iterations: int, slot: int,
                policy: BatchPolicy, loss: str, sharding: Any = None, threads: int = 1) -> Solution:
    """Solve every frame from ``start (B, n)`` to convergence: a first round for all, then the stragglers."""
    first = min(max_iterations, policy.first_round_iterations)
    slots = dict(slot=slot, loss=loss, sharding=sharding, threads=threads)
    solution = solve_in_slots(problem, start, frames, first, **slots)
    late = np.flatnonzero(solution.status == Status.MAX_ITERATIONS) if max_iterations > first else np.zeros(0, int)
    if late.size == 0:
        return solution
    rest = solve_in_slots(problem, solution.x[late], rows(frames, late), max_iterations - first, **slots)
    rest = rest._replace(iterations=rest.iterations + first)
    return with_rows(solution, late, rest)
