"""Warm timings of the suite's stages: the best (or another statistic) of repeated calls."""

from __future__ import annotations

import time

import jax

from ..reconstruction import reconstruct


def best_time(call, repeats: int, statistic=min):
    """``statistic`` (the best by default) of ``repeats`` timed calls, in seconds, and the last call's result."""
    times, out = [], None
    for _ in range(repeats):
        began = time.perf_counter()
        out = call()
        jax.block_until_ready(out)
        times.append(time.perf_counter() - began)
    return statistic(times), out


def batch_ms(dataset, basis: str, repeats: int, *, compiled: bool = False, statistic=min,
             **settings) -> tuple[float, object]:
    """Warm time (ms; ``statistic`` of the repeats, the best by default) of reconstructing ``dataset``, after a
    first call that compiles (unless ``compiled``: the programs of its shapes ran before), and the result."""
    if not compiled:
        reconstruct(dataset, basis, **settings)
    seconds, result = best_time(lambda: reconstruct(dataset, basis, **settings), repeats, statistic)
    return 1e3 * seconds, result
