"""A Levenberg-Marquardt solver for small dense least-squares problems, written to be ``vmap``ped.

Per problem it minimises ``C(x) = 1/2 sum_i rho(r_i(x)^2)`` with exact Jacobians from ``jax.jacfwd`` (parameters
are few and residuals a few dozen, so forward mode is the right mode). Each iteration solves
``(J^T J + mu D) h = -J^T r`` with Jacobi scaling ``D = diag(J^T J)`` kept as a running maximum (Moré), and
updates the damping ``mu`` by Nielsen's rule: after a step with gain ratio ``q > 0``,
``mu *= max(1/3, 1 - (2 q - 1)^3)``; after a rejected step ``mu *= nu, nu *= 2``.

Stopping rules follow scipy's ``least_squares``: ``gtol`` on the largest cosine between the residual and a
Jacobian column, ``ftol`` on the relative cost reduction of a good step, ``xtol`` on the step relative to ``x``,
and ``max_iterations`` steps. Every problem gets a status code (``STATUS_NAMES``).

Under ``vmap`` the ``while_loop`` runs until the last problem stops; a problem that has stopped is frozen by a
``jnp.where`` on its state (no ``lax.cond``, which ``vmap`` turns into a ``select`` of both branches anyway).

Static: the loss kind and the residual function. Traced: ``max_iterations`` (one compiled program serves
every cap), tolerances, initial damping, loss scale and the data.

Robust losses (``"huber"``, ``"cauchy"``) rescale residuals and Jacobian rows by ``sqrt(rho'(r^2))`` each
iteration (iteratively reweighted Gauss-Newton); step acceptance uses the robust cost itself.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

jax.config.update("jax_enable_x64", True)

RUNNING, GTOL, FTOL, XTOL, MAX_ITERATIONS, NON_FINITE = range(6)
STATUS_NAMES = ("running", "gtol", "ftol", "xtol", "max_iterations", "non_finite")
"""Status codes: why each problem stopped. Codes 1-3 are convergence tests."""

LOSSES = ("linear", "huber", "cauchy")


class SolverOptions(NamedTuple):
    """Traced solver settings (a pytree: change them without recompiling).

    Attributes:
        ftol: stop when a good step reduces the cost by less than ``ftol * cost``.
        xtol: stop when ``|h| < xtol * (xtol + |x|)``.
        gtol: stop when ``max_i |J_i . r| / (|J_i| |r|) < gtol``.
        initial_damping: ``mu_0``, relative to the Jacobi scaling (Marquardt's ``lambda_0``).
        loss_scale: residual size (in residual units) where a robust loss starts to bend.
    """

    ftol: float = 1e-10
    xtol: float = 1e-10
    gtol: float = 1e-10
    initial_damping: float = 1e-3
    loss_scale: float = 1.0


class Solution(NamedTuple):
    """Per-problem result (batched under ``vmap``).

    Attributes:
        x: ``(n,)`` solution.
        cost: ``C(x)``, half the (robust) sum of squares.
        residuals: ``(m,)`` residuals at ``x``.
        jacobian: ``(m, n)`` Jacobian at ``x``.
        iterations: Levenberg-Marquardt steps tried (each one Jacobian evaluation, after the first at ``x0``).
        status: a code of ``STATUS_NAMES``.
        outputs: ``(k,)`` the residual function's other outputs at ``x`` (``with_outputs``), else None.
        outputs_jacobian: ``(k, n)`` their Jacobian at ``x``, else None.
    """

    x: jax.Array
    cost: jax.Array
    residuals: jax.Array
    jacobian: jax.Array
    iterations: jax.Array
    status: jax.Array
    outputs: jax.Array | None = None
    outputs_jacobian: jax.Array | None = None


def _robust(loss: str, squared: jax.Array, scale: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``rho(r^2)`` and ``rho'(r^2)`` of the loss, for squared residuals ``(m,)``."""
    if loss == "linear":
        return squared, jnp.ones_like(squared)
    z = squared / scale**2
    if loss == "huber":
        root = jnp.sqrt(jnp.where(z > 1.0, z, 1.0))
        rho = jnp.where(z <= 1.0, z, 2.0 * root - 1.0)
        slope = jnp.where(z <= 1.0, 1.0, 1.0 / root)
    elif loss == "cauchy":
        rho, slope = jnp.log1p(z), 1.0 / (1.0 + z)
    else:
        raise ValueError(f"unknown loss {loss!r}; choose one of {LOSSES}")
    return scale**2 * rho, slope


class _State(NamedTuple):
    x: jax.Array
    r: jax.Array
    jac: jax.Array
    outputs: jax.Array
    outputs_jac: jax.Array
    cost: jax.Array
    mu: jax.Array
    nu: jax.Array
    scaling: jax.Array
    step: jax.Array
    predicted: jax.Array
    iterations: jax.Array
    status: jax.Array


def levenberg_marquardt(
    residual_fn: Callable[[jax.Array, Any], jax.Array],
    x0: jax.Array,
    data: Any,
    options: SolverOptions | None = None,
    *,
    max_iterations: int | jax.Array = 100,
    loss: str = "linear",
    with_outputs: bool = False,
) -> Solution:
    """Minimise ``1/2 sum rho(r(x, data)^2)`` from ``x0`` for ONE problem; ``vmap`` it for many.

    Args:
        residual_fn: ``(x (n,), data) -> (m,)``; masked-out residuals should be exactly 0.
        x0: ``(n,)`` starting point.
        data: any pytree passed through to ``residual_fn``.
        options: traced tolerances and damping (default ``SolverOptions()``).
        max_iterations: cap on steps tried; traced, so one compiled solver serves every cap.
        loss: ``"linear"``, ``"huber"`` or ``"cauchy"`` (static).
        with_outputs: ``residual_fn`` returns ``(residuals (m,), outputs (k,))``, and the solution carries the
            outputs and their Jacobian at ``x`` (static). Forward mode differentiates every output of the
            evaluation anyway, so e.g. the tip position's Jacobian comes at no extra cost.

    The loop body evaluates the residual and Jacobian once, at the trial point, and the first pass evaluates
    ``x0``: one copy of the (expensive to compile) Jacobian in the program.
    """
    x0 = jnp.asarray(x0, jnp.float64)
    options = SolverOptions() if options is None else options
    tiny = jnp.finfo(jnp.float64).tiny

    def robust_cost(r):
        rho, _ = _robust(loss, r * r, options.loss_scale)
        return 0.5 * jnp.sum(rho)

    def reweighted(r, jac):
        _, slope = _robust(loss, r * r, options.loss_scale)
        w = jnp.sqrt(slope)
        return w * r, w[:, None] * jac

    def gradient_converged(rw, jw, gradient):
        column_norms = jnp.sqrt(jnp.sum(jw * jw, axis=0))
        cosine = jnp.abs(gradient) / jnp.maximum(column_norms * jnp.linalg.norm(rw), tiny)
        return jnp.max(cosine) < options.gtol

    def residual_and_outputs(x):
        out = residual_fn(x, data)
        out = out if with_outputs else (out, jnp.zeros(0))
        return out, out

    def evaluate(x):
        """``((r, outputs), (J, outputs' Jacobian))`` at ``x``, from one forward-mode pass."""
        jacobians, values = jax.jacfwd(residual_and_outputs, has_aux=True)(x)
        return values, jacobians

    def body(s: _State) -> _State:
        first = s.iterations < 0
        x_trial = s.x + s.step
        (r_trial, outputs_trial), (jac_trial, outputs_jac_trial) = evaluate(x_trial)
        cost_trial = robust_cost(r_trial)
        trial_finite = jnp.isfinite(cost_trial) & jnp.all(jnp.isfinite(jac_trial))
        actual = s.cost - cost_trial
        gain = actual / jnp.where(s.predicted > 0.0, s.predicted, 1.0)
        accept = first | (trial_finite & (actual > 0.0) & (s.predicted > 0.0))

        mu = jnp.where(first, s.mu, jnp.where(accept, s.mu * jnp.maximum(1.0 / 3.0, 1.0 - (2.0 * gain - 1.0) ** 3),
                                               s.mu * s.nu))
        nu = jnp.where(accept, 2.0, 2.0 * s.nu)
        x = jnp.where(accept, x_trial, s.x)
        r = jnp.where(accept, r_trial, s.r)
        jac = jnp.where(accept, jac_trial, s.jac)
        outputs = jnp.where(accept, outputs_trial, s.outputs)
        outputs_jac = jnp.where(accept, outputs_jac_trial, s.outputs_jac)
        cost = jnp.where(accept, cost_trial, s.cost)
        iterations = s.iterations + 1

        rw, jw = reweighted(r, jac)
        hessian, gradient = jw.T @ jw, jw.T @ rw
        # Moré's running maximum; a column that is zero at the start (e.g. twist of a straight arm) still gets
        # a little damping.
        diagonal = jnp.diag(hessian)
        scaling = jnp.where(first, jnp.maximum(diagonal, jnp.finfo(jnp.float64).eps * jnp.max(diagonal)),
                            jnp.maximum(s.scaling, diagonal))

        small_step = jnp.linalg.norm(s.step) < options.xtol * (options.xtol + jnp.linalg.norm(s.x))
        small_gain = accept & (actual < options.ftol * s.cost) & (gain > 0.25)
        status = jnp.select(
            [first & ~trial_finite, accept & gradient_converged(rw, jw, gradient), ~first & small_gain,
             ~first & small_step, iterations >= max_iterations, ~jnp.isfinite(mu)],
            [NON_FINITE, GTOL, FTOL, XTOL, MAX_ITERATIONS, NON_FINITE],
            RUNNING,
        )
        step = jnp.linalg.solve(hessian + mu * jnp.diag(scaling), -gradient)
        predicted = 0.5 * jnp.dot(step, mu * scaling * step - gradient)
        new = _State(x, r, jac, outputs, outputs_jac, cost, mu, nu, scaling, step, predicted, iterations, status)
        # Freeze a problem once it has stopped, so a batch can run on for the others.
        return jax.tree_util.tree_map(lambda old, upd: jnp.where(s.status == RUNNING, upd, old), s, new)

    r_shape, outputs_shape = jax.eval_shape(residual_and_outputs, x0)[0]
    m, k, n = r_shape.shape[0], outputs_shape.shape[0], x0.shape[0]
    zero = jnp.zeros((), jnp.float64)
    state = _State(x0, jnp.zeros(m), jnp.zeros((m, n)), jnp.zeros(k), jnp.zeros((k, n)), jnp.asarray(jnp.inf),
                   jnp.asarray(options.initial_damping, jnp.float64), jnp.asarray(2.0), jnp.ones(n), jnp.zeros(n),
                   zero, jnp.asarray(-1), jnp.asarray(RUNNING))
    final = lax.while_loop(lambda s: s.status == RUNNING, body, state)
    outputs = (final.outputs, final.outputs_jac) if with_outputs else (None, None)
    return Solution(final.x, final.cost, final.r, final.jac, final.iterations, final.status, *outputs)
