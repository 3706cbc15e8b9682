"""A Levenberg-Marquardt solver for small dense least-squares problems, written to be ``vmap``ped and
differentiated.

Per problem it minimises ``C(x, data) = 1/2 sum_i rho(r_i(x, data)^2)`` with exact Jacobians from ``jax.jacfwd``
(parameters are few and residuals a few dozen, so forward mode is the right mode). Each iteration solves
``(J^T J + mu D) h = -J^T r`` with Jacobi scaling ``D = diag(J^T J)`` kept as a running maximum (More), and
updates the damping ``mu`` by Nielsen's rule: after a step with gain ratio ``q > 0``,
``mu *= max(1/3, 1 - (2 q - 1)^3)``; after a rejected step ``mu *= nu, nu *= 2``.

Gauss-Newton's ``J^T J`` leaves out the residuals' own curvature, ``S = sum_i r_i Hess(r_i)``; where the fit
leaves residuals (noise) and a direction is nearly flat (the twist of a near-straight arm, which only the strain
prior sees) that term is as large as ``J^T J``'s and Gauss-Newton converges only linearly (measured: 14 to 32
steps, ratios 0.55-0.7 a step). So, as NL2SOL does (Dennis, Gay and Welsch 1981), a secant estimate of ``S`` is
kept from the Jacobians at both ends of each accepted step, and the next step solves with ``J^T J + S`` where that
model predicted the last step's reduction better than Gauss-Newton's (and its step predicts a reduction).
Measured on five simulated 100-frame sets x three bases: 10-20 % fewer steps on average, the longest 22-52 ->
12-27, the same minima on 1499 of the 1500 frames. With a robust loss the iteration is Gauss-Newton's.

The pieces, as optimistix names them: :func:`init` (the state before ``x0`` is evaluated), :func:`step` (evaluate
the pending trial point, accept or reject it, test convergence, propose the next step) and :func:`terminate`;
:func:`levenberg_marquardt` runs them in a ``while_loop``. Stopping rules follow scipy's ``least_squares``:
``gtol`` on the largest cosine between the residual and a Jacobian column, ``ftol`` on the relative cost
reduction of a good step, ``xtol`` on the step relative to ``x``, and ``max_iterations`` steps; each problem
ends with a :class:`Status`. Under ``vmap`` the loop runs until the last problem stops; a problem that has
stopped is frozen by a ``jnp.where`` on its state (no ``lax.cond``, which ``vmap`` turns into a ``select`` of
both branches anyway).

Static: the residual function, the loss kind, ``with_outputs`` and the adjoint policy. Traced: ``max_iterations``
(one compiled program serves every cap), the tolerances, the initial damping, the loss scale and ``data``.

Differentiation (``adjoint``): the solution is differentiated by the implicit function theorem at the optimum
(:class:`ImplicitAdjoint`), so ``jax.grad``, ``jax.vjp``, ``jax.jvp`` and ``jax.jacfwd`` of any function of the
:class:`Solution` (``x``, ``cost``, ``residuals``, ``jacobian``, ``outputs``, ...) reach every floating-point leaf
of ``data`` and the loss scale, under ``jit`` and ``vmap``. For that, everything the residual depends on must
travel in ``data``: a residual function that closes over a traced value is refused by JAX.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from .._cache import exportable
from .._float64 import floating
from ._adjoint import ImplicitAdjoint, adjoint_policy
from ._losses import check_loss, robust_loss
from ._status import Status

_MEASURABLE = 1e4
"""A step's cost reduction, in machine epsilons of the cost, below which it judges neither model (and the secant
estimate is not updated from it): rounding, not curvature."""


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


@exportable
class Solution(NamedTuple):
    """Per-problem result (batched under ``vmap``), differentiable with respect to ``data`` (see the module).

    Attributes:
        x: ``(n,)`` solution.
        cost: ``C(x)``, half the (robust) sum of squares.
        residuals: ``(m,)`` residuals at ``x``.
        jacobian: ``(m, n)`` Jacobian at ``x``.
        iterations: Levenberg-Marquardt steps tried (each one Jacobian evaluation, after the first at ``x0``).
        status: a :class:`Status` code.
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


class LeastSquaresProblem(NamedTuple):
    """The static part of a least-squares solve: what :func:`init` and :func:`step` need besides the traced
    values (the reconstruction's :class:`~softshape_jax.reconstruction.Problem` is the objective's inputs).

    Attributes:
        residual_fn: ``(x (n,), data) -> (m,)``, or ``-> ((m,), (k,))`` with ``with_outputs``.
        loss: ``"linear"``, ``"huber"`` or ``"cauchy"``.
        with_outputs: whether ``residual_fn`` returns other outputs beside the residuals.
    """

    residual_fn: Callable[[jax.Array, Any], Any]
    loss: str = "linear"
    with_outputs: bool = False

    def evaluate(self, x: jax.Array, data: Any):
        """``((r, outputs), (J, outputs' Jacobian))`` at ``x``, from one forward-mode pass."""
        jacobians, values = jax.jacfwd(self._residual_and_outputs, has_aux=True)(x, data)
        return values, jacobians

    def _residual_and_outputs(self, x, data):
        out = self.residual_fn(x, data)
        out = out if self.with_outputs else (out, jnp.zeros(0, x.dtype))
        return out, out

    def cost(self, residuals: jax.Array, options: SolverOptions) -> jax.Array:
        """``C = 1/2 sum rho(r^2)``."""
        return 0.5 * jnp.sum(robust_loss(self.loss, residuals * residuals, options.loss_scale)[0])

    def reweighted(self, residuals: jax.Array, jacobian: jax.Array, options: SolverOptions):
        """Residuals and Jacobian rows scaled by ``sqrt(rho'(r^2))`` (iteratively reweighted Gauss-Newton)."""
        _, slope = robust_loss(self.loss, residuals * residuals, options.loss_scale)
        w = jnp.sqrt(slope)
        return w * residuals, w[:, None] * jacobian


class LMState(NamedTuple):
    """The iteration's state. ``step`` is the pending trial step from ``x``; ``iterations`` is -1 before ``x0``
    is evaluated. ``secant`` is the estimate of ``S`` (see the module), ``predicted_by`` the undamped reductions
    that Gauss-Newton's and the augmented model predict for ``step``, ``augmented`` whether the augmented model is
    the one preferred (the step uses it where it also predicts a reduction)."""

    x: jax.Array
    residuals: jax.Array
    jacobian: jax.Array
    outputs: jax.Array
    outputs_jacobian: jax.Array
    cost: jax.Array
    damping: jax.Array
    damping_growth: jax.Array
    scaling: jax.Array
    step: jax.Array
    predicted: jax.Array
    secant: jax.Array
    predicted_by: jax.Array
    augmented: jax.Array
    iterations: jax.Array
    status: jax.Array


def init(problem: LeastSquaresProblem, x0: jax.Array, data: Any, options: SolverOptions) -> LMState:
    """The state whose first :func:`step` evaluates ``x0`` (trial step 0): one copy of the Jacobian in the program.

    Sizes come from a shape-only evaluation of the residual function (no traced Jacobian before the loop).
    """
    r_shape, outputs_shape = jax.eval_shape(problem._residual_and_outputs, x0, data)[0]
    m, k, n = r_shape.shape[0], outputs_shape.shape[0], x0.shape[0]
    dtype = x0.dtype  # (float64, or float32 in the float32 mode: every float of the state follows ``x0``)
    return LMState(x0, jnp.zeros(m, dtype), jnp.zeros((m, n), dtype), jnp.zeros(k, dtype), jnp.zeros((k, n), dtype),
                   jnp.asarray(jnp.inf, dtype), jnp.asarray(options.initial_damping, dtype), jnp.asarray(2.0, dtype),
                   jnp.ones(n, dtype), jnp.zeros(n, dtype), jnp.zeros((), dtype), jnp.zeros((n, n), dtype),
                   jnp.zeros(2, dtype), jnp.asarray(False), jnp.asarray(-1), jnp.asarray(int(Status.RUNNING)))


def step(problem: LeastSquaresProblem, state: LMState, data: Any, options: SolverOptions,
         max_iterations: jax.Array) -> LMState:
    """One iteration: evaluate ``x + step``, accept it if it lowers the cost, update the damping, test convergence,
    and solve for the next step. A problem that has stopped comes back unchanged."""
    s = state
    tiny = jnp.finfo(s.x.dtype).tiny
    first = s.iterations < 0
    x_trial = s.x + s.step
    (r_trial, outputs_trial), (jac_trial, outputs_jac_trial) = problem.evaluate(x_trial, data)
    cost_trial = problem.cost(r_trial, options)
    trial_finite = jnp.isfinite(cost_trial) & jnp.all(jnp.isfinite(jac_trial))
    actual = s.cost - cost_trial
    gain = actual / jnp.where(s.predicted > 0.0, s.predicted, 1.0)
    accept = first | (trial_finite & (actual > 0.0) & (s.predicted > 0.0))

    mu = jnp.where(first, s.damping,
                   jnp.where(accept, s.damping * jnp.maximum(1.0 / 3.0, 1.0 - (2.0 * gain - 1.0) ** 3),
                             s.damping * s.damping_growth))
    nu = jnp.where(accept, 2.0, 2.0 * s.damping_growth)
    x = jnp.where(accept, x_trial, s.x)
    r = jnp.where(accept, r_trial, s.residuals)
    jac = jnp.where(accept, jac_trial, s.jacobian)
    outputs = jnp.where(accept, outputs_trial, s.outputs)
    outputs_jac = jnp.where(accept, outputs_jac_trial, s.outputs_jacobian)
    cost = jnp.where(accept, cost_trial, s.cost)
    iterations = s.iterations + 1

    rw, jw = problem.reweighted(r, jac, options)
    hessian, gradient = jw.T @ jw, jw.T @ rw
    secant, augmented = _secant_update(problem, s, accept & ~first, x_trial - s.x, r_trial, jac_trial, actual)
    # More's running maximum; a column that is zero at the start (e.g. twist of a straight arm) still gets
    # a little damping.
    diagonal = jnp.diag(hessian)
    scaling = jnp.where(first, jnp.maximum(diagonal, jnp.finfo(s.x.dtype).eps * jnp.max(diagonal)),
                        jnp.maximum(s.scaling, diagonal))

    column_norms = jnp.sqrt(jnp.sum(jw * jw, axis=0))
    cosine = jnp.abs(gradient) / jnp.maximum(column_norms * jnp.linalg.norm(rw), tiny)
    small_gradient = jnp.max(cosine) < options.gtol
    small_step = jnp.linalg.norm(s.step) < options.xtol * (options.xtol + jnp.linalg.norm(s.x))
    # MINPACK's relative-reduction test: an accepted step that gained little and as predicted, or any step when
    # both the actual and the predicted reductions are below ``ftol`` (where the cost's own rounding hides any
    # gain: a float32 solve's last steps are rejected on noise, not on the model).
    small_gain = (accept & (actual < options.ftol * s.cost) & (gain > 0.25)) | (
        (jnp.abs(actual) <= options.ftol * s.cost) & (s.predicted <= options.ftol * s.cost))
    status = jnp.select(
        [first & ~trial_finite, accept & small_gradient, ~first & small_gain, ~first & small_step,
         iterations >= max_iterations, ~jnp.isfinite(mu)],
        [int(Status.NON_FINITE), int(Status.GTOL), int(Status.FTOL), int(Status.XTOL), int(Status.MAX_ITERATIONS),
         int(Status.NON_FINITE)],
        int(Status.RUNNING),
    )
    damping = mu * jnp.diag(scaling)
    gauss_newton = jnp.linalg.solve(hessian + damping, -gradient)
    with_secant = jnp.linalg.solve(hessian + secant + damping, -gradient)
    reduction = [0.5 * jnp.dot(h, mu * scaling * h - gradient) for h in (gauss_newton, with_secant)]
    use_secant = augmented & (reduction[1] > 0.0) & jnp.all(jnp.isfinite(with_secant))
    next_step = jnp.where(use_secant, with_secant, gauss_newton)
    predicted = jnp.where(use_secant, reduction[1], reduction[0])
    # The undamped models' predictions of the next step, to judge them by its actual reduction.
    model_gn = -jnp.dot(gradient, next_step) - 0.5 * next_step @ hessian @ next_step
    predicted_by = jnp.stack([model_gn, model_gn - 0.5 * next_step @ secant @ next_step])
    new = LMState(x, r, jac, outputs, outputs_jac, cost, mu, nu, scaling, next_step, predicted, secant, predicted_by,
                  augmented, iterations, status)
    # Freeze a problem once it has stopped, so a batch can run on for the others.
    return jax.tree_util.tree_map(lambda old, upd: jnp.where(s.status == Status.RUNNING, upd, old), s, new)


def _secant_update(problem: LeastSquaresProblem, s: LMState, accepted: jax.Array, step: jax.Array, r_new: jax.Array,
                   jac_new: jax.Array, actual: jax.Array) -> tuple[jax.Array, jax.Array]:
    """The structured secant estimate ``S ~ sum_i r_i Hess(r_i)`` after a step (Dennis, Gay and Welsch's NL2SOL
    update, sized by ``min(1, |s' y#| / |s' S s|)``), and whether the next step uses ``J'J + S`` (the model
    whose prediction of this step's reduction was the closer). Gauss-Newton alone where the loss is robust."""
    if problem.loss != "linear":
        return s.secant, jnp.asarray(False)
    y = jac_new.T @ r_new - s.jacobian.T @ s.residuals
    y_sharp = (jac_new - s.jacobian).T @ r_new
    curvature = jnp.abs(step @ s.secant @ step)
    size = jnp.minimum(1.0, jnp.abs(step @ y_sharp) / jnp.where(curvature > 0.0, curvature, 1.0))
    sized = jnp.where(curvature > 0.0, size, 1.0) * s.secant
    w = y_sharp - sized @ step
    ys = jnp.dot(y, step)
    safe = jnp.where(ys > 0.0, ys, 1.0)
    updated = sized + (jnp.outer(w, y) + jnp.outer(y, w)) / safe - jnp.dot(w, step) * jnp.outer(y, y) / safe**2
    # Reductions at the cost's rounding level say nothing of either model: the last steps are Gauss-Newton's.
    measured = accepted & (actual > _MEASURABLE * jnp.finfo(actual.dtype).eps * s.cost)
    secant = jnp.where(measured & (ys > 0.0) & jnp.all(jnp.isfinite(updated)), updated, s.secant)
    closer = jnp.abs(actual - s.predicted_by[1]) < jnp.abs(actual - s.predicted_by[0])
    return secant, jnp.where(accepted, measured & closer, s.augmented)


def terminate(state: LMState) -> jax.Array:
    """Whether the problem has stopped (any status but ``RUNNING``)."""
    return state.status != Status.RUNNING


def levenberg_marquardt(
    residual_fn: Callable[[jax.Array, Any], Any],
    x0: jax.Array,
    data: Any,
    options: SolverOptions | None = None,
    *,
    max_iterations: int | jax.Array = 100,
    loss: str = "linear",
    with_outputs: bool = False,
    adjoint: str | ImplicitAdjoint = "implicit",
) -> Solution:
    """Minimise ``1/2 sum rho(r(x, data)^2)`` from ``x0`` for ONE problem; ``vmap`` it for many.

    Args:
        residual_fn: ``(x (n,), data) -> (m,)``; masked-out residuals should be exactly 0. It must reach every
            traced value through ``data`` (a closure over a tracer is an error).
        x0: ``(n,)`` starting point (the solution's derivative with respect to it is zero); a float32 ``x0``
            makes a float32 solve (its state and tolerances in float32; anything else is solved in float64).
        data: any pytree passed through to ``residual_fn``; its floating-point leaves are what the solution is
            differentiated with respect to.
        options: traced tolerances and damping (default ``SolverOptions()``).
        max_iterations: cap on steps tried; traced, so one compiled solver serves every cap.
        loss: ``"linear"``, ``"huber"`` or ``"cauchy"`` (static).
        with_outputs: ``residual_fn`` returns ``(residuals (m,), outputs (k,))``, and the solution carries the
            outputs and their Jacobian at ``x`` (static). Forward mode differentiates every output of the
            evaluation anyway, so e.g. the tip position's Jacobian comes at no extra cost.
        adjoint: how derivatives of the solution are taken (static): ``"implicit"`` (the exact Hessian),
            ``"gauss_newton"`` or an :class:`ImplicitAdjoint`. It costs nothing unless something is differentiated.
    """
    problem = LeastSquaresProblem(residual_fn, check_loss(loss), with_outputs)
    options = SolverOptions() if options is None else options
    x0 = floating(x0)  # float64, or float32 where ``x0`` is (the float32 mode)
    options = SolverOptions(*(jnp.asarray(value, x0.dtype) for value in options))
    return _solve(problem, adjoint_policy(adjoint), x0, data, options, jnp.asarray(max_iterations))


def levenberg_marquardt_batch(
    residual_fn: Callable[[jax.Array, Any], Any],
    x0: jax.Array,
    data: Any,
    options: SolverOptions | None = None,
    *,
    data_axes: Any = 0,
    max_iterations: int | jax.Array = 100,
    loss: str = "linear",
    with_outputs: bool = False,
) -> Solution:
    """:func:`levenberg_marquardt` of ``B`` problems at once, ``x0 (B, n)``: the same iterates and
    :class:`Solution` ``(B, ...)`` as ``vmap``-ping it, in one ``while_loop`` over the batch whose body is the
    ``vmap`` of :func:`step`, which freezes each problem once it stops.

    ``vmap`` of the per-problem loop traces its body twice (the second time with every state entry batched) and
    selects each state entry again per problem; this traces it once (measured for the ``pwc2`` reconstruction's
    solver, 20 problems: 0.9 -> 0.45 s to trace, the same run time and bitwise equal results). Not
    differentiable: differentiate a ``vmap`` of :func:`levenberg_marquardt`.

    Args:
        data_axes: ``data``'s batch axes, as ``jax.vmap``'s ``in_axes`` (0: every leaf; None for a shared part).
        residual_fn, options, max_iterations, loss, with_outputs: as :func:`levenberg_marquardt`.
    """
    problem = LeastSquaresProblem(residual_fn, check_loss(loss), with_outputs)
    x0 = floating(x0)
    options = SolverOptions(*(jnp.asarray(value, x0.dtype) for value in (options or SolverOptions())))
    max_iterations = jnp.asarray(max_iterations)
    state = jax.vmap(lambda x, d: init(problem, x, d, options), in_axes=(0, data_axes))(x0, data)
    advance = jax.vmap(lambda s, d: step(problem, s, d, options, max_iterations), in_axes=(0, data_axes))
    final = lax.while_loop(lambda s: jnp.any(~terminate(s)), lambda s: advance(s, data), state)
    return _solution(problem, final)


def _solution(problem: LeastSquaresProblem, final: LMState) -> Solution:
    outputs = (final.outputs, final.outputs_jacobian) if problem.with_outputs else (None, None)
    return Solution(final.x, final.cost, final.residuals, final.jacobian, final.iterations, final.status, *outputs)


def _iterate(problem: LeastSquaresProblem, x0, data, options: SolverOptions, max_iterations) -> Solution:
    final = lax.while_loop(lambda s: ~terminate(s), lambda s: step(problem, s, data, options, max_iterations),
                           init(problem, x0, data, options))
    return _solution(problem, final)


def _solve_primal(problem: LeastSquaresProblem, adjoint: ImplicitAdjoint, x0, data, options,
                  max_iterations) -> Solution:
    del adjoint
    return _iterate(problem, x0, data, options, max_iterations)


_solve = jax.custom_jvp(_solve_primal, nondiff_argnums=(0, 1))


@_solve.defjvp
def _solve_jvp(problem: LeastSquaresProblem, adjoint: ImplicitAdjoint, primals, tangents):
    """The implicit function theorem (see ``_adjoint``): ``dx = -H^+ (dg/dtheta) dtheta`` with
    ``theta = (data, loss scale)``, then every output's tangent from one JVP of its evaluation at ``x*``."""
    x0, data, options, max_iterations = primals
    _, d_data, d_options, _ = tangents
    solution = _iterate(problem, x0, data, options, max_iterations)
    # Where the solve went non-finite, the derivatives are taken at a finite stand-in and then zeroed, so that
    # no NaN reaches a cotangent through a discarded branch.
    finite = jnp.all(jnp.isfinite(solution.x)) & jnp.isfinite(solution.cost)
    x = jnp.where(finite, solution.x, jnp.nan_to_num(x0))
    d_options = SolverOptions(*(jnp.zeros_like(value) for value in d_options[:4]), d_options.loss_scale)

    def gradient(x, data, options):
        (r, _), (jac, _) = problem.evaluate(x, data)
        rw, jw = problem.reweighted(r, jac, options)
        return jw.T @ rw

    if adjoint.hessian == "exact":
        hessian = jax.jacfwd(gradient)(x, data, options)
    else:
        (r, _), (jac, _) = problem.evaluate(x, data)
        jw = problem.reweighted(r, jac, options)[1]
        hessian = jw.T @ jw
    hessian = 0.5 * (hessian + hessian.T)
    pseudo_inverse = _pseudo_inverse(jnp.where(finite, hessian, 0.0), adjoint.rcond)
    _, d_gradient = jax.jvp(lambda d, o: gradient(x, d, o), (data, options), (d_data, d_options))
    dx = jnp.where(finite, -pseudo_inverse @ d_gradient, 0.0)

    def everything(x, data, options):
        (r, outputs), (jac, outputs_jac) = problem.evaluate(x, data)
        return problem.cost(r, options), r, jac, outputs, outputs_jac

    _, tangent = jax.jvp(everything, (x, data, options), (dx, d_data, d_options))
    d_cost, d_r, d_jac, d_outputs, d_outputs_jac = (jnp.where(finite, t, 0.0) for t in tangent)
    integer_zero = jax.tree_util.tree_map(_float0_zeros, (solution.iterations, solution.status))
    outputs = (d_outputs, d_outputs_jac) if problem.with_outputs else (None, None)
    return solution, Solution(dx, d_cost, d_r, d_jac, *integer_zero, *outputs)


def _pseudo_inverse(matrix: jax.Array, rcond: float) -> jax.Array:
    """``(n, n)`` symmetric pseudo-inverse: eigenvalues with ``|lambda| <= rcond * max |lambda|`` count as zero."""
    eigenvalues, vectors = jnp.linalg.eigh(matrix)
    magnitude = jnp.abs(eigenvalues)
    kept = magnitude > rcond * jnp.max(magnitude)
    inverse = jnp.where(kept, 1.0 / jnp.where(kept, eigenvalues, 1.0), 0.0)
    return (vectors * inverse) @ vectors.T


def _float0_zeros(value: jax.Array) -> np.ndarray:
    """The tangent of an integer output."""
    return np.zeros(np.shape(value), dtype=jax.dtypes.float0)
