"""Reconstruction benchmark: batched JAX solve vs scipy TRF, on a simulated 10x10-pressure dataset.

Run ``python3 benchmarks/reconstruct_benchmark.py`` (``--quick`` for a 3x3 smoke run). Prints, for ``pwc2``
with the default exact grid (``steps=None``) and with ``steps=50``: compile time (first call minus a warm
call), warm batch time, frames/s, single-frame tracking latency (``Tracker.step``), and scipy's
``least_squares(method="trf")`` frame by frame with 2-point finite differences and with the package's jitted
residual and ``jacfwd`` Jacobian, as time ratios. scipy starts each frame from the package's own stage-2 seed
(the best constant-strain solution lifted into ``pwc2``), so it is timed on the final solve only.
"""

from __future__ import annotations

import argparse
import functools
import os
import statistics
import tempfile
import time

import jax
import jax.numpy as jnp
import numpy as np
from scipy.optimize import least_squares

from softshape_jax import _reconstruct as R
from softshape_jax._dataset import load_dataset
from softshape_jax._simulate import RigConfig, simulate
from softshape_jax._solver import levenberg_marquardt


def _timed(fn, repeats):
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        out = fn()
        jax.block_until_ready(out)
        times.append(time.perf_counter() - start)
    return min(times), out


def _seeds(problem, frames):
    """The package's stage-2 starts ``(F, n)``: best constant-strain solution over the starts, lifted."""
    constant = functools.partial(R.objective_residual, problem.constant_model, problem.constant_prior)

    @jax.jit
    def run(frames):
        solve = jax.vmap(lambda x0, f: levenberg_marquardt(constant, x0, f, problem.options,
                                                           max_iterations=R.STAGE1_ITERATIONS), (0, None))
        out = jax.vmap(lambda f: solve(problem.starts, f))(frames)
        best = jnp.take_along_axis(out.x, jnp.argmin(out.cost, axis=1)[:, None, None], axis=1)[:, 0]
        return best @ problem.lift.T

    return np.asarray(run(jax.tree_util.tree_map(jnp.asarray, frames)))


def _scipy(problem, frames, seeds, use_jacobian):
    residual = jax.jit(functools.partial(R._target_residual, problem))
    jacobian = jax.jit(jax.jacfwd(functools.partial(R._target_residual, problem)))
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

    for steps in (None, 50):
        label = "steps=None (exact)" if steps is None else f"steps={steps}"
        start = time.perf_counter()
        jax.block_until_ready(R.reconstruct(dataset, "pwc2", steps=steps).cost)
        first = time.perf_counter() - start
        warm, result = _timed(lambda s=steps: R.reconstruct(dataset, "pwc2", steps=s).cost, repeats)
        iterations = np.asarray(R.reconstruct(dataset, "pwc2", steps=steps).iterations)
        print(f"\n[{label}]")
        print(f"  compile (first call - warm): {first - warm:8.2f} s")
        print(f"  warm {count}-frame batch:      {warm * 1e3:8.1f} ms   ({count / warm:8.1f} frames/s)")
        print(f"  stage-2 iterations: mean {iterations.mean():.1f}, max {iterations.max()}")

        tracker = R.Tracker(dataset, "pwc2", steps=steps)
        pixels = np.where(np.asarray(dataset.observed)[..., None], np.asarray(dataset.observations), np.nan)
        start = time.perf_counter()
        jax.block_until_ready(tracker.step(pixels[0])["cost"])
        track_compile = time.perf_counter() - start
        latencies = []
        for frame_pixels in pixels:
            start = time.perf_counter()
            jax.block_until_ready(tracker.step(frame_pixels)["cost"])
            latencies.append(time.perf_counter() - start)
        print(f"  Tracker.step latency: median {statistics.median(latencies) * 1e3:.2f} ms, "
              f"max {max(latencies) * 1e3:.2f} ms (compile {track_compile:.2f} s)")

        problem, frames = R._setup(dataset, "pwc2", steps=steps)
        seeds = _seeds(problem, frames)
        ours = np.asarray(result)
        for name, use_jacobian in (("scipy TRF, 2-point finite differences", False),
                                   ("scipy TRF, jitted residual + jacfwd", True)):
            seconds, costs = _scipy(problem, frames, seeds, use_jacobian)
            worse = np.max((ours - costs) / costs)
            print(f"  {name}: {seconds * 1e3:9.1f} ms = {seconds / warm:6.1f} x the batch"
                  f" (package cost - scipy cost, worst relative: {worse:+.1e})")


if __name__ == "__main__":
    main()
