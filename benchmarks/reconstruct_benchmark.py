"""Reconstruction benchmark: batched JAX solve vs scipy TRF, on a simulated 10x10-pressure dataset.

Run ``python3 benchmarks/reconstruct_benchmark.py`` (``--quick`` for a 3x3 smoke run). Prints, for ``pwc2``
with ``steps=50`` (first, so its compile time includes the constant-strain stage) and with the default exact
grid (``steps=None``): compile time (first call minus a warm call, in a process whose persistent compilation
cache is off), warm batch time, frames/s, where the warm time goes (constant-strain stage, screening of the
seeds, final solve, summary), single-frame tracking latency (``Tracker.step``, over the frames in raster order,
so the first frame of each row is a jump the tracker solves from scratch), and scipy's
``least_squares(method="trf")`` frame by frame with 2-point finite differences and with the package's jitted
residual and ``jacfwd`` Jacobian, as time ratios. scipy starts each frame from the package's own final-solve
start (the screened seed), so both are timed on the same final solve.
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time

import jax
import jax.numpy as jnp
import numpy as np
from scipy.optimize import least_squares

from softshape_jax import reconstruction as R
from softshape_jax.io import load_dataset
from softshape_jax.simulation import RigConfig, simulate


def _timed(fn, repeats):
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        out = fn()
        jax.block_until_ready(out)
        times.append(time.perf_counter() - start)
    return min(times), out


def _scipy(problem, frames, seeds, use_jacobian):
    def target(a, frame):
        return R.objective_residual(a, (problem.model, problem.prior, frame))

    residual = jax.jit(target)
    jacobian = jax.jit(jax.jacfwd(target))
    costs = []
    count = frames.pixels.shape[0]
    frame_list = [jax.tree_util.tree_map(lambda x, i=i: jnp.asarray(x[i]), frames) for i in range(count)]
    # Warm the jitted functions first (compile time is not what this compares).
    residual(jnp.asarray(seeds[0]), frame_list[0]).block_until_ready()
    jacobian(jnp.asarray(seeds[0]), frame_list[0]).block_until_ready()
    start = time.perf_counter()
    for i, frame in enumerate(frame_list):
        fun = lambda a, f=frame: np.asarray(residual(jnp.asarray(a), f))  # noqa: E731
        jac = (lambda a, f=frame: np.asarray(jacobian(jnp.asarray(a), f))) if use_jacobian else "2-point"
        result = least_squares(fun, seeds[i], jac=jac, method="trf", x_scale="jac")
        costs.append(2.0 * result.cost)
    return time.perf_counter() - start, np.asarray(costs)


def _benchmark(dataset, steps, repeats):
    """Print one configuration's timings (see the module docstring)."""
    count = dataset.observations.shape[0]
    label = "steps=None (exact)" if steps is None else f"steps={steps}"
    start = time.perf_counter()
    jax.block_until_ready(R.reconstruct(dataset, "pwc2", steps=steps).cost)
    first = time.perf_counter() - start
    warm, result = _timed(lambda: R.reconstruct(dataset, "pwc2", steps=steps).cost, repeats)
    iterations = np.asarray(R.reconstruct(dataset, "pwc2", steps=steps).iterations)
    print(f"\n[{label}]")
    print(f"  compile (first call - warm): {first - warm:8.2f} s")
    print(f"  warm {count}-frame batch:      {warm * 1e3:8.1f} ms   ({count / warm:8.1f} frames/s)")
    print(f"  final-solve iterations: mean {iterations.mean():.1f}, max {iterations.max()}")

    start = time.perf_counter()
    tracker = R.Tracker(dataset, "pwc2", steps=steps)
    pixels = np.where(np.asarray(dataset.observed)[..., None], np.asarray(dataset.observations), np.nan)
    jax.block_until_ready(tracker.step(pixels[0]).cost)
    track_compile = time.perf_counter() - start
    latencies, recovered = [], 0
    for frame_pixels in pixels:
        start = time.perf_counter()
        outputs = tracker.step(frame_pixels)
        jax.block_until_ready(outputs.cost)
        latencies.append(time.perf_counter() - start)
        recovered += outputs.recovered
    print(f"  Tracker.step latency: median {statistics.median(latencies) * 1e3:.2f} ms, "
          f"max {max(latencies) * 1e3:.2f} ms, {recovered} frames solved from scratch after a jump "
          f"(construction and first step, with their compiles: {track_compile:.2f} s)")

    config = R.ReconstructConfig(steps=steps)
    problem, frames = R.make_problem(dataset, "pwc2", config)
    settings = dict(max_iterations=100, loss="linear")
    slotted = dict(settings, slot=min(count, config.batching.slot_problems))
    stages = {}
    stages["constant-strain stage"], (seeds, distinct) = _timed(
        lambda: R.seeds(problem, frames, lifts=2, **settings), repeats)
    stages["screening"], start = _timed(lambda: R.screen(problem, frames, seeds, distinct, **slotted), repeats)
    print(f"  distinct seeds per frame: mean {distinct.sum(axis=1).mean():.2f}")
    stages["final solve"], final = _timed(
        lambda: R.final_solve(problem, frames, start, policy=config.batching, **slotted), repeats)
    stages["summary"], _ = _timed(lambda: R.summarise_batch(problem, final, frames, loss="linear"), repeats)
    print("  where the warm time goes: " + ", ".join(f"{k} {v * 1e3:.1f} ms" for k, v in stages.items()))
    ours = np.asarray(result)
    for name, use_jacobian in (("scipy TRF, 2-point finite differences", False),
                               ("scipy TRF, jitted residual + jacfwd", True)):
        seconds, costs = _scipy(problem, frames, start, use_jacobian)
        worse = np.max((ours - costs) / costs)
        print(f"  {name}: {seconds * 1e3:9.1f} ms = {seconds / warm:6.1f} x the batch"
              f" (package cost - scipy cost, worst relative: {worse:+.1e})")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="3x3 pressures, fewer repeats (smoke run)")
    args = parser.parse_args()
    grid, repeats = (3, 2) if args.quick else (10, 5)
    print(f"jax {jax.__version__} on {jax.devices()[0].platform}, {os.cpu_count()} CPUs")
    with tempfile.TemporaryDirectory() as tmp:
        simulate(tmp, RigConfig(grid=grid))
        dataset = load_dataset(os.path.join(tmp, "dataset.json"))
    count = dataset.observations.shape[0]
    print(f"dataset: {count} frames ({grid}x{grid} pressures), basis pwc2")

    for steps in (50, None):
        _benchmark(dataset, steps, repeats)


if __name__ == "__main__":
    main()
