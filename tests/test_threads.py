"""A stage's calls dispatched from several host threads at once (``BatchPolicy.threads``, ``in_threads``): the
results of one thread, in order, nothing compiled outside the caller's thread, nothing compiled twice."""

import contextvars
import os
import threading

import numpy as np
import pytest

from softshape_jax import load_dataset, reconstruct
from softshape_jax.reconstruction import BatchPolicy, solve_batch
from softshape_jax.reconstruction.execution._batching import in_threads

_marker = contextvars.ContextVar("marker", default="unset")


def test_in_threads_returns_in_order_and_dispatches_the_first_call_from_the_caller():
    _marker.set("caller's")
    seen = []

    def record(item):
        seen.append((item, threading.current_thread().name, _marker.get()))
        return item * item

    assert in_threads(record, list(range(7)), 2) == [k * k for k in range(7)]
    threads = {item: name for item, name, _ in seen}
    assert threads[0] == threading.current_thread().name  # (a new program compiles here, once)
    assert all(name.startswith("softshape-slots") for item, name in threads.items() if item)
    assert {marker for _, _, marker in seen} == {"caller's"}  # the caller's context travels with each call
    seen.clear()
    assert in_threads(record, [3, 4], 1) == [9, 16]
    assert {name for _, name, _ in seen} == {threading.current_thread().name}


def test_threads_are_validated_and_chosen_by_the_machine():
    for wrong in (0, -1, 1.5, True):
        with pytest.raises(ValueError, match="BatchPolicy.threads"):
            BatchPolicy(threads=wrong)
    assert BatchPolicy(threads=3).host_threads() == 3
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    assert BatchPolicy().host_threads() == cores  # a CPU with one device: every core this process may use


def test_reconstructions_in_several_threads_equal_one_thread_and_compile_once(rig_10x10):
    dataset = load_dataset(rig_10x10)
    one = reconstruct(dataset, "pwc2", batching=BatchPolicy(threads=1))
    several = reconstruct(dataset, "pwc2", batching=BatchPolicy(threads=3))
    # The constant-strain stage runs in three narrower calls, so its last digits may differ; nothing else does.
    np.testing.assert_allclose(several.cost, one.cost, rtol=1e-10)
    np.testing.assert_allclose(several.coefficients, one.coefficients, atol=1e-7)
    np.testing.assert_array_equal(several.status, one.status)
    programs = solve_batch._cache_size()
    again = reconstruct(dataset, "pwc2", batching=BatchPolicy(threads=3))
    assert solve_batch._cache_size() == programs
    np.testing.assert_array_equal(again.cost, several.cost)


def test_the_memory_check_counts_the_solves_that_run_at_once(rig_10x10):
    """Solves dispatched side by side each hold their working memory: a limit that one thread's fits and four
    threads' exceed refuses the four before anything is compiled."""
    from softshape_jax import InputError
    from softshape_jax.reconstruction import ReconstructConfig, check_memory, make_problem, memory_estimate

    config = ReconstructConfig(steps=4000)
    problem, frames = make_problem(load_dataset(rig_10x10), "poly2", config)
    chunk, slot = config.batching.sizes(frames.pixels.shape[0])
    one, four = (memory_estimate(problem, chunk, slot, threads=threads) for threads in (1, 4))
    assert four > 3 * one  # (the solve is the largest term at this many steps)
    limit_gb = 2 * one / 1e9
    check_memory(problem, frames, ReconstructConfig(steps=4000, memory_limit_gb=limit_gb,
                                                    batching=BatchPolicy(threads=1)))
    with pytest.raises(InputError, match=r"4 solves at once"):
        check_memory(problem, frames, ReconstructConfig(steps=4000, memory_limit_gb=limit_gb,
                                                        batching=BatchPolicy(threads=4)))
