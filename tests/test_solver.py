"""The Levenberg-Marquardt solver on its own, against scipy.optimize.least_squares."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import least_squares

from softshape_jax.solve import SolverOptions, Status, levenberg_marquardt, levenberg_marquardt_batch

GTOL, FTOL, XTOL, MAX_ITERATIONS, NON_FINITE = (Status.GTOL, Status.FTOL, Status.XTOL, Status.MAX_ITERATIONS,
                                                Status.NON_FINITE)

T = np.linspace(0.0, 4.0, 40)


def _exp_model(x, data):
    t, y = data
    return x[0] * jnp.exp(-x[1] * t) * jnp.cos(x[2] * t + x[3]) - y


def _data(seed):
    rng = np.random.default_rng(seed)
    truth = np.array([2.0, 0.7, 2.5, 0.3]) * (1.0 + 0.2 * rng.normal(size=4))
    y = np.asarray(_exp_model(jnp.asarray(truth), (T, 0.0))) + 0.01 * rng.normal(size=T.size)
    return truth, (jnp.asarray(T), jnp.asarray(y))


def test_batched_solutions_match_scipy_trf_costs():
    truths, datas = zip(*(_data(seed) for seed in range(30)), strict=True)
    data = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *datas)
    x0 = jnp.asarray(np.stack(truths) * 0.8)
    solve = jax.jit(jax.vmap(lambda x, d: levenberg_marquardt(_exp_model, x, d)))
    ours = solve(x0, data)
    assert np.all(np.isin(np.asarray(ours.status), [GTOL, FTOL, XTOL]))
    for k, d in enumerate(datas):
        ref = least_squares(lambda x, d=d: np.asarray(_exp_model(jnp.asarray(x), d)), np.asarray(x0[k]),
                            method="trf", xtol=1e-12, ftol=1e-12, gtol=1e-12)
        assert float(ours.cost[k]) <= ref.cost * (1 + 1e-6)
        np.testing.assert_allclose(np.asarray(ours.x[k]), ref.x, rtol=1e-5)


@pytest.mark.parametrize("dtype", [jnp.float64, jnp.float32])
def test_the_batch_solver_returns_what_vmap_of_the_single_one_does(dtype):
    # Problems that stop at different steps (one capped), a shared part of the data (the times) and a robust loss.
    truths, datas = zip(*(_data(seed) for seed in range(6)), strict=True)
    times, values = jnp.asarray(T, dtype), jnp.stack([d[1] for d in datas]).astype(dtype)
    x0 = jnp.asarray(np.stack(truths) * np.linspace(0.5, 0.9, 6)[:, None], dtype)
    options = SolverOptions(ftol=1e-6, xtol=1e-6, gtol=1e-6) if dtype == jnp.float32 else SolverOptions()

    def residual(x, data):
        t, y = data
        return _exp_model(x, (t, y)), x[:2] ** 2

    settings = dict(max_iterations=12, loss="huber", with_outputs=True)
    single = jax.jit(jax.vmap(lambda x, y: levenberg_marquardt(residual, x, (times, y), options, **settings)))
    batch = jax.jit(lambda x, y: levenberg_marquardt_batch(residual, x, (times, y), options, data_axes=(None, 0),
                                                           **settings))
    expected, found = single(x0, values), batch(x0, values)
    assert len(set(np.asarray(expected.iterations).tolist())) > 1  # (the problems do stop at different steps)
    assert found.x.dtype == dtype and found.x.shape == (6, 4) and found.outputs_jacobian.shape == (6, 2, 4)
    for name, want, got in zip(expected._fields, expected, found, strict=True):
        np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-12 if dtype == jnp.float64 else 1e-5,
                                   atol=0, err_msg=name)


def test_rosenbrock_converges_from_the_classic_start():
    def rosenbrock(x, _):
        return jnp.array([10.0 * (x[1] - x[0] ** 2), 1.0 - x[0]])

    sol = levenberg_marquardt(rosenbrock, jnp.array([-1.2, 1.0]), None)
    np.testing.assert_allclose(np.asarray(sol.x), [1.0, 1.0], atol=1e-8)
    assert int(sol.status) in (GTOL, FTOL, XTOL)


def test_iteration_cap_and_non_finite_start_are_reported():
    truth, data = _data(0)
    capped = levenberg_marquardt(_exp_model, jnp.asarray(truth * 0.5), data, max_iterations=2)
    assert int(capped.status) == MAX_ITERATIONS and int(capped.iterations) == 2
    bad = levenberg_marquardt(lambda x, d: jnp.log(x) - 1.0, jnp.array([-1.0]), None)
    assert int(bad.status) == NON_FINITE


def test_converged_problems_stay_frozen_while_others_iterate():
    # Problem 0 starts at its exact solution; problem 1 needs iterations. Under vmap the first must not move.
    _, data = _data(3)
    exact_y = _exp_model(jnp.array([2.0, 0.7, 2.5, 0.3]), (data[0], 0.0))
    datas = jax.tree_util.tree_map(lambda a, b: jnp.stack([a, b]), (data[0], exact_y), data)
    x0 = jnp.array([[2.0, 0.7, 2.5, 0.3], [1.5, 0.5, 2.2, 0.0]])
    out = jax.vmap(lambda x, d: levenberg_marquardt(_exp_model, x, d))(x0, datas)
    # At its solution the residuals are rounding noise, so the first step may be tried (and fail the xtol test).
    assert int(out.iterations[0]) <= 1 and int(out.status[0]) in (GTOL, XTOL)
    np.testing.assert_allclose(np.asarray(out.x[0]), np.asarray(x0[0]), rtol=0, atol=1e-14)
    assert int(out.iterations[1]) > 3


@pytest.mark.parametrize("loss", ["huber", "cauchy"])
def test_robust_loss_rejects_outliers(loss):
    truth, (t, y) = _data(5)
    y = y.at[::7].add(5.0)  # gross outliers
    options = SolverOptions(loss_scale=0.05)
    robust = levenberg_marquardt(_exp_model, jnp.asarray(truth * 0.9), (t, y), options, loss=loss)
    plain = levenberg_marquardt(_exp_model, jnp.asarray(truth * 0.9), (t, y))
    assert np.linalg.norm(np.asarray(robust.x) - truth) < 0.3 * np.linalg.norm(np.asarray(plain.x) - truth)


def test_second_call_with_new_values_does_not_recompile():
    traces = []

    def residual(x, data):
        traces.append(1)
        return _exp_model(x, data)

    solve = jax.jit(lambda x, d, o: levenberg_marquardt(residual, x, d, o))
    truth, data = _data(1)
    solve(jnp.asarray(truth), data, SolverOptions())
    count = len(traces)
    _, data2 = _data(2)
    solve(jnp.asarray(truth * 1.1), data2, SolverOptions(ftol=1e-8, xtol=1e-9, gtol=1e-9, initial_damping=1e-2))
    assert len(traces) == count


def test_outputs_and_their_jacobian_come_with_the_solution():
    truth, data = _data(3)

    def with_peak(x, d):  # residuals, plus two quantities of interest derived from the parameters
        return _exp_model(x, d), jnp.array([x[0] * jnp.cos(x[3]), x[1] * x[2]])

    solution = levenberg_marquardt(with_peak, jnp.asarray(truth * 0.8), data, with_outputs=True)
    plain = levenberg_marquardt(_exp_model, jnp.asarray(truth * 0.8), data)
    np.testing.assert_array_equal(np.asarray(solution.x), np.asarray(plain.x))
    assert plain.outputs is None and plain.outputs_jacobian is None
    expected = with_peak(solution.x, data)[1]
    expected_jacobian = jax.jacfwd(lambda x: with_peak(x, data)[1])(solution.x)
    np.testing.assert_allclose(np.asarray(solution.outputs), np.asarray(expected), rtol=1e-14)
    np.testing.assert_allclose(np.asarray(solution.outputs_jacobian), np.asarray(expected_jacobian), rtol=1e-14)


def _large_residual(x, curvature):
    """Dennis and Schnabel's example 10.2.4: ``r = (x + 1, c x^2 + x - 1)``; for ``c < 7/16`` the minimum is at
    ``x = 0`` with ``|r|^2 = 2``, where Gauss-Newton converges only linearly (at a rate of about ``c``)."""
    return jnp.stack([x[0] + 1.0, curvature * x[0] ** 2 + x[0] - 1.0])


@pytest.mark.parametrize("curvature", [0.1, 0.3])
def test_the_secant_model_converges_faster_than_gauss_newton_on_a_large_residual(curvature):
    secant = levenberg_marquardt(_large_residual, jnp.asarray([1.0]), curvature)
    # A Huber loss whose bend lies far beyond these residuals has the same cost, and Gauss-Newton steps only.
    gauss_newton = levenberg_marquardt(_large_residual, jnp.asarray([1.0]), curvature,
                                       SolverOptions(loss_scale=1e6), loss="huber")
    assert int(secant.status) in (Status.GTOL, Status.FTOL, Status.XTOL)
    assert abs(float(secant.x[0])) < 1e-8 and float(secant.cost) == pytest.approx(1.0, abs=1e-14)
    assert int(secant.iterations) < int(gauss_newton.iterations)
    assert abs(float(secant.x[0])) < abs(float(gauss_newton.x[0]))  # (linear convergence stops farther off)
