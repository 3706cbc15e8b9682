"""The later programs of a cold reconstruction compiled in worker threads while its first stage runs.

A cold reconstruction would compile its programs one after another, as each stage first runs: the grid search,
then the target-basis solver (the seeds' constant-strain solve is its first call), the candidates and the
summary. XLA compiles without holding Python's lock, so :func:`compile_ahead` traces and compiles the solver in
a worker thread while the grid is searched, and the summary in another once the solver's trace has given the
solution's shapes (measured on 2 cores, 100 ``pwc2`` frames, a cold process: see the README's Performance
section). Each is compiled for exactly the call the stage makes (the same shapes, dtypes, shardings and static
arguments), so that call finds it in JAX's cache; a stage first waits for its program (:meth:`Ahead.solver`,
:meth:`Ahead.summary`), so that nothing is compiled twice.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from concurrent.futures import Future
from typing import Any

import jax
import numpy as np

from ..model import FrameData
from ._batching import in_pool, placed, slot_of, solve_batch
from ._problem import Problem
from ._summary import summarise_batch

_compiled_ahead: set = set()
"""Signatures whose programs this process has compiled ahead already (a warm call submits nothing)."""
_lock = threading.Lock()


class Ahead:
    """The programs being compiled ahead: the target-basis solver for frames with and without outlines, and the
    summary. A stage waits for its program before its first call, so that it is not compiled twice."""

    def __init__(self, solvers: dict[bool, Future] | None = None, summary: Future | None = None):
        self._pending = {**(solvers or {}), "summary": summary}

    def solver(self, frames: FrameData) -> None:
        """Wait for the solver of frames like ``frames`` (with or without outlines)."""
        self._wait(frames.outline is not None)

    def summary(self) -> None:
        """Wait for the summary."""
        self._wait("summary")

    def _wait(self, key) -> None:
        # A failure in the worker is not raised here: the stage's own call then compiles its program, and raises
        # whatever error is really its own.
        future = self._pending.pop(key, None)
        if future is not None:
            future.exception()


def compile_ahead(problem: Problem, frames: FrameData, first: FrameData, *, max_iterations: int, slot: int,
                  loss: str, sharding: Any) -> Ahead:
    """Start compiling what :func:`~softshape_jax.reconstruction.solve_frames` calls for frames ``(B, ...)``
    (numpy): in the worker thread (:func:`in_worker`), the target-basis solver for slots of ``first`` (the frames
    as they are first solved: ``frames``, or without their outlines where those are fitted after the markers),
    then of ``frames`` where that differs; in a thread of its own, the summary. Nothing where this process has
    compiled them ahead before, nor in a group of processes (``jax.distributed``: there the worker's compile of a
    program spanning them hung the group)."""
    if jax.process_count() > 1:
        return Ahead()
    leaves, structure = jax.tree_util.tree_flatten((problem, frames, first))
    signature = (structure, tuple((np.shape(leaf), getattr(leaf, "dtype", type(leaf))) for leaf in leaves), slot,
                 loss, repr(sharding))
    with _lock:
        if solve_batch._cache_size() == 0:  # JAX's caches were cleared (``jax.clear_caches``): compile anew
            _compiled_ahead.clear()
        if signature in _compiled_ahead:
            return Ahead()
        _compiled_ahead.add(signature)
    count, n = frames.pixels.shape[0], problem.model.basis.num_coefficients

    def solver(solved: FrameData, traced: Future | None) -> None:
        part = slot_of((np.zeros((slot, n), problem.lift.dtype), solved), 0, slot, sharding)
        try:
            lowered = solve_batch.lower(problem.model, problem.prior, problem.options, *part, max_iterations,
                                        loss=loss)
        except BaseException as error:  # (the summary's thread waits for this trace)
            if traced is not None:
                traced.set_exception(error)
            raise
        if traced is not None:
            traced.set_result(lowered.out_info)
        lowered.compile()

    def summary(traced: Future) -> None:
        solution = jax.tree_util.tree_map(lambda info: np.zeros((count,) + info.shape[1:], info.dtype),
                                          traced.result())
        summarise_batch.lower(problem, *placed((solution, frames), sharding), loss=loss).compile()

    # The summary needs the solution's shapes, known once the solver (of the frames as they are last solved) is
    # traced: it is compiled beside that solver's compile, in a thread of its own.
    solution_traced: Future = Future()
    solvers = {first.outline is not None: in_worker(solver, first, solution_traced if first is frames else None)}
    if first is not frames:
        solvers[True] = in_worker(solver, frames, solution_traced)
    return Ahead(solvers, in_pool("softshape-summary", 1, summary, solution_traced))


def in_worker(function: Callable, *args: Any) -> Future:
    """``function(*args)`` in the worker thread (``in_pool``), in a copy of the caller's context, after the work
    submitted before it. One worker: on 2 cores a second one, compiling the summary beside the solver, made a cold
    start no faster."""
    return in_pool("softshape-compile", 1, function, *args)
