"""The later programs of a cold reconstruction compiled in worker threads while its first stage runs.

A cold reconstruction would compile its programs one after another, as each stage first runs: the grid search, then the
target-basis solver (for a ``pwcN`` basis the seeds' constant-strain solve is its first call), the candidates and the
summary. XLA compiles without holding Python's lock, so :func:`compile_ahead` traces and compiles the solver in a worker
thread, the stages' own tracing waiting for its trace (the longest chain), and the candidates and then the summary in
another, the summary once the solver's trace has given the solution's shapes (measured on 2 cores, 100 ``pwc2`` frames,
a cold process: see docs/performance.md). Each is compiled for exactly the call the stage makes (the same
shapes, dtypes, shardings and static arguments), so that call finds it in JAX's cache; a stage first waits for its
program (:meth:`Ahead.solver`, :meth:`Ahead.candidates`, :meth:`Ahead.summary`), so that nothing is compiled
twice.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from concurrent.futures import Future
from typing import Any

import jax
import numpy as np

from ...model import FrameData
from .._problem import Problem
from .._seeding import candidates
from .._summary import summarise_batch
from ._batching import in_pool, placed, slot_of, solve_batch

_compiled_ahead: set = set()
"""Signatures whose programs this process has compiled ahead already (a warm call submits nothing)."""
_lock = threading.Lock()


class Ahead:
    """The programs being compiled ahead: the target-basis solver for frames with and without outlines, the
    seeds' candidates and the summary. A stage waits for its program before its first call, so that it is not
    compiled twice."""

    def __init__(self, solvers: dict[bool, Future] | None = None, summary: Future | None = None,
                 traced: Future | None = None, candidates: Future | None = None):
        self._pending = {**(solvers or {}), "summary": summary, "traced": traced, "candidates": candidates}

    def solver_traced(self) -> None:
        """Wait until the first solver is traced: tracing holds Python's lock, and that solver is the cold
        start's longest chain, so the stages' own tracing waits for it (measured: see docs/performance.md)."""
        self._wait("traced")

    def solver(self, frames: FrameData) -> None:
        """Wait for the solver of frames like ``frames`` (with or without outlines)."""
        self._wait(frames.outline is not None)

    def candidates(self) -> None:
        """Wait for the seeds' candidates (compiled right after the solver's trace)."""
        self._wait("candidates")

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
                  loss: str, lifts: int, sharding: Any) -> Ahead:
    """Start compiling what :func:`~softshape_jax.reconstruction.solve_frames` calls for frames ``(B, ...)``
    (numpy): in the worker thread (:func:`in_worker`), the target-basis solver for slots of ``first`` (the frames
    as they are first solved: ``frames``, or without their outlines where those are fitted after the markers),
    then of ``frames`` where that differs; in a thread of its own, the seeds' candidates (of ``lifts`` grid minima
    a frame) and the summary. Nothing where this process has compiled them ahead before, nor in a group of
    processes (``jax.distributed``: there the worker's compile of a program spanning them hung the group)."""
    if jax.process_count() > 1:
        return Ahead()
    leaves, structure = jax.tree_util.tree_flatten((problem, frames, first))
    signature = (structure, tuple((np.shape(leaf), getattr(leaf, "dtype", type(leaf))) for leaf in leaves), slot,
                 loss, lifts, repr(sharding))
    with _lock:
        if solve_batch._cache_size() == 0:  # JAX's caches were cleared (``jax.clear_caches``): compile anew
            _compiled_ahead.clear()
        if signature in _compiled_ahead:
            return Ahead()
        _compiled_ahead.add(signature)
    count, n = frames.pixels.shape[0], problem.model.basis.num_coefficients

    def solver(solved: FrameData, traced: list[Future]) -> None:
        part = slot_of((np.zeros((slot, n), problem.lift.dtype), solved), 0, slot, sharding)
        try:
            lowered = solve_batch.lower(problem.model, problem.prior, problem.options, *part, max_iterations,
                                        loss=loss)
        except BaseException as error:  # (the caller and the summary's thread wait for this trace)
            for future in traced:
                future.set_exception(error)
            raise
        for future in traced:
            future.set_result(lowered.out_info)
        lowered.compile()

    def summary(traced: Future) -> None:
        solution = jax.tree_util.tree_map(lambda info: np.zeros((count,) + info.shape[1:], info.dtype),
                                          traced.result())
        summarise_batch.lower(problem, *placed((solution, frames), sharding), loss=loss).compile()

    def seed_candidates(solver_traced: Future) -> None:  # (arguments as ``seeds`` makes them: numpy, its dtype)
        solver_traced.exception()  # (after the solver's trace, like every trace but the solver's)
        costs, dtype = np.zeros((count, lifts), problem.dtype), problem.dtype
        candidates.lower(problem, costs, np.zeros((count, lifts, n), dtype), np.zeros(count, dtype), costs,
                         first.coefficient_prior).compile()

    # The candidates (small) and then the summary, in a thread of their own: the summary needs the solution's
    # shapes, known once the solver (of the frames as they are last solved) is traced, and compiles beside it.
    first_traced, solution_traced = Future(), Future()
    solvers = {first.outline is not None: in_worker(solver, first,
                                                    [first_traced] + ([solution_traced] if first is frames else []))}
    if first is not frames:
        solvers[True] = in_worker(solver, frames, [solution_traced])
    seeding = in_pool("softshape-summary", 1, seed_candidates, first_traced)
    return Ahead(solvers, in_pool("softshape-summary", 1, summary, solution_traced), first_traced, seeding)


def in_worker(function: Callable, *args: Any) -> Future:
    """``function(*args)`` in the worker thread (``in_pool``), in a copy of the caller's context, after the work
    submitted before it."""
    return in_pool("softshape-compile", 1, function, *args)
