"""The peers the package is measured against, on its own problem (markers cost, linear loss, the strain prior),
each returning its time and every frame's final cost (the package's convention: the weighted sum of squares).

- ``scipy_fd``: scipy's ``least_squares(method="trf")`` with 2-point finite differences of the numpy forward model
  (``_numpy_model``), frame by frame: the seed paper's way.
- ``scipy_exact``: the same solver fed the package's jitted residual and ``jacfwd`` Jacobian.
- ``optimistix``: ``optimistix.LevenbergMarquardt`` under ``jit(vmap)`` (the optional extra ``[peers]``).
- ``plain_lm``: what a JAX user would write first: ``vmap`` of a fixed 20 Levenberg-Marquardt iterations from zero
  strain (Marquardt's ``diag(J^T J)`` damping, halved after a good step, doubled after a bad one).

The scipy and optimistix peers start where the package's final solve starts (its screened seeds) and get the
package's tolerances (``SolverOptions``: ``ftol``, ``xtol``, ``gtol``; optimistix's ``rtol``, ``atol``); compile
time is excluded (each jitted function is called once first).
"""

from __future__ import annotations

import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .._cache import jit
from ..model import FrameData
from ..reconstruction import Problem, objective_residual
from . import _numpy_model

PLAIN_ITERATIONS = 20
PEERS = ("scipy_fd", "scipy_exact", "optimistix", "plain_lm")
DESCRIPTIONS = {
    "scipy_fd": "scipy TRF, finite differences of a numpy model (the paper's way)",
    "scipy_exact": "scipy TRF, the package's jitted residual and Jacobian",
    "optimistix": "optimistix.LevenbergMarquardt under vmap",
    "plain_lm": f"plain vmapped JAX LM, {PLAIN_ITERATIONS} iterations from zero",
}


class PeerRun(NamedTuple):
    """One peer's run: wall time over ``costs.size`` frames (s) and each frame's final cost."""

    seconds: float
    costs: np.ndarray


def frame_list(frames: FrameData, count: int) -> list[FrameData]:
    """The first ``count`` frames of a batch, one numpy :class:`FrameData` each (markers only)."""
    return [FrameData(*(np.asarray(leaf[i]) for leaf in frames[:4])) for i in range(count)]


def _residual_fn(problem: Problem):
    return lambda a, frame: objective_residual(a, (problem.model, problem.prior, frame))


def _scipy(fun_of, starts: np.ndarray, frames: list[FrameData], jac_of, problem: Problem) -> PeerRun:
    from scipy.optimize import least_squares

    options = problem.options
    costs = np.empty(len(frames))
    began = time.perf_counter()
    for i, frame in enumerate(frames):
        result = least_squares(fun_of(frame), starts[i], jac=jac_of(frame), method="trf", x_scale="jac",
                               ftol=float(options.ftol), xtol=float(options.xtol), gtol=float(options.gtol))
        costs[i] = 2.0 * result.cost
    return PeerRun(time.perf_counter() - began, costs)


def scipy_fd(problem: Problem, frames: list[FrameData], starts: np.ndarray) -> PeerRun:
    """scipy TRF with 2-point finite differences of the numpy forward model, frame by frame."""
    model = _numpy_model.numpy_model(problem)
    return _scipy(lambda frame: (lambda a: _numpy_model.residual(model, a, frame)), starts, frames,
                  lambda frame: "2-point", problem)


def scipy_exact(problem: Problem, frames: list[FrameData], starts: np.ndarray) -> PeerRun:
    """scipy TRF fed the package's jitted residual and ``jacfwd`` Jacobian, frame by frame."""
    residual = jit(_residual_fn(problem))
    jacobian = jit(jax.jacfwd(_residual_fn(problem)))
    jax.block_until_ready((residual(starts[0], frames[0]), jacobian(starts[0], frames[0])))  # compile first
    return _scipy(lambda frame: (lambda a: np.asarray(residual(a, frame))), starts, frames,
                  lambda frame: (lambda a: np.asarray(jacobian(a, frame))), problem)


def _best_of(solve, repeats: int) -> float:
    jax.block_until_ready(solve())  # compile
    times = []
    for _ in range(repeats):
        began = time.perf_counter()
        jax.block_until_ready(solve())
        times.append(time.perf_counter() - began)
    return min(times)


def _costs(problem: Problem, x: jax.Array, frames: FrameData) -> np.ndarray:
    residuals = jax.vmap(_residual_fn(problem))(x, frames)
    return np.asarray(jnp.sum(residuals**2, axis=1))


def optimistix_lm(problem: Problem, frames: FrameData, starts: np.ndarray, repeats: int) -> PeerRun | None:
    """``optimistix.LevenbergMarquardt`` under ``jit(vmap)`` from ``starts``; None when optimistix is absent."""
    try:
        import optimistix
    except ImportError:
        return None
    options = problem.options
    solver = optimistix.LevenbergMarquardt(rtol=float(options.ftol), atol=float(options.xtol))
    residual = _residual_fn(problem)

    @jit
    def solve(starts, frames):
        def single(x0, frame):
            return optimistix.least_squares(residual, solver, x0, args=frame, max_steps=256, throw=False).value

        return jax.vmap(single)(starts, frames)

    frames = FrameData(*frames[:4])
    seconds = _best_of(lambda: solve(starts, frames), repeats)
    return PeerRun(seconds, _costs(problem, solve(starts, frames), frames))


def plain_lm(problem: Problem, frames: FrameData, repeats: int) -> PeerRun:
    """A fixed ``PLAIN_ITERATIONS`` Levenberg-Marquardt iterations from zero strain, ``jit(vmap)``."""
    residual = _residual_fn(problem)
    n = problem.model.basis.num_coefficients

    def single(frame):
        def iteration(_, state):
            x, damping = state
            r, jacobian = residual(x, frame), jax.jacfwd(residual)(x, frame)
            hessian = jacobian.T @ jacobian
            step = jnp.linalg.solve(hessian + damping * jnp.diag(jnp.diag(hessian)), -jacobian.T @ r)
            better = jnp.sum(residual(x + step, frame) ** 2) < jnp.sum(r**2)
            return jnp.where(better, x + step, x), jnp.where(better, damping / 2.0, damping * 2.0)

        return jax.lax.fori_loop(0, PLAIN_ITERATIONS, iteration, (jnp.zeros(n), jnp.asarray(1e-3)))[0]

    solve = jit(jax.vmap(single))
    frames = FrameData(*frames[:4])
    seconds = _best_of(lambda: solve(frames), repeats)
    return PeerRun(seconds, _costs(problem, solve(frames), frames))
