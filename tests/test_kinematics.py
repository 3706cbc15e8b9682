"""SE(3) exponential and the integrators against scipy, closed forms and measured orders of accuracy."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.linalg import expm

from softshape_jax import Arm, basis
from softshape_jax.geometry import integrate, lie_bracket, make_grid, piece_grid, se3_exp, twist_matrix


def test_se3_exp_matches_scipy_expm_across_angle_scales():
    rng = np.random.default_rng(0)
    xis = []
    for scale in [0.0, 1e-12, 1e-8, 1e-5, 3e-3, 1e-2, 0.1, 1.0, 3.0]:
        direction = rng.normal(size=(20, 3))
        direction /= np.linalg.norm(direction, axis=1, keepdims=True)
        xis.append(np.concatenate([scale * direction, rng.normal(size=(20, 3)) * 50.0], axis=1))
    xis = np.concatenate(xis)
    ours = np.asarray(se3_exp(jnp.asarray(xis)))
    for xi, mine in zip(xis, ours, strict=True):
        reference = expm(np.asarray(twist_matrix(jnp.asarray(xi))))
        np.testing.assert_allclose(mine, reference, rtol=0, atol=1e-12 * max(1.0, np.abs(xi[3:]).max()))


@pytest.mark.parametrize("angle", [0.0, 1e-6, 3e-3, 9.9e-3, 1.01e-2, 0.3, 2.5])
def test_se3_exp_hand_written_derivative_matches_central_differences(angle):
    # Both sides of the small-angle switch (|omega|^2 = 1e-4) and large angles.
    rng = np.random.default_rng(1)
    direction = rng.normal(size=3)
    xi = jnp.asarray(np.concatenate([angle * direction / np.linalg.norm(direction), [20.0, -3.0, 7.0]]))
    jac = np.asarray(jax.jacfwd(se3_exp)(xi))
    step = 1e-6
    for i in range(6):
        e = np.zeros(6)
        e[i] = step
        central = (np.asarray(se3_exp(xi + e)) - np.asarray(se3_exp(xi - e))) / (2 * step)
        np.testing.assert_allclose(jac[..., i], central, rtol=0, atol=2e-8)


def test_se3_exp_jacobian_is_finite_and_exact_at_zero_rotation():
    # d exp(xi) / d xi at xi = 0 is the generator matrix of each coordinate.
    jac = np.asarray(jax.jacfwd(se3_exp)(jnp.zeros(6)))
    assert np.all(np.isfinite(jac))
    for k in range(6):
        np.testing.assert_allclose(jac[..., k], np.asarray(twist_matrix(jnp.eye(6)[k])), atol=1e-15)
    # Jacobian of a pure translation with a tiny rotation: compare with central differences.
    xi0 = jnp.array([1e-9, -2e-9, 3e-10, 10.0, 5.0, -3.0])
    jac = np.asarray(jax.jacfwd(se3_exp)(xi0))
    step = 1e-6
    for k in range(6):
        e = jnp.zeros(6).at[k].set(step)
        fd = (np.asarray(se3_exp(xi0 + e)) - np.asarray(se3_exp(xi0 - e))) / (2 * step)
        np.testing.assert_allclose(jac[..., k], fd, atol=1e-8)


def test_lie_bracket_matches_matrix_commutator():
    rng = np.random.default_rng(1)
    a, b = rng.normal(size=6), rng.normal(size=6)
    ma, mb = (np.asarray(twist_matrix(jnp.asarray(x))) for x in (a, b))
    np.testing.assert_allclose(np.asarray(twist_matrix(lie_bracket(jnp.asarray(a), jnp.asarray(b)))),
                               ma @ mb - mb @ ma, atol=1e-12)


ARM = Arm(length_mm=287.0, radius_mm=12.0, strains=("twist", "bend_y"))


def _constant_strain(kappa):
    return lambda s: jnp.broadcast_to(jnp.asarray(kappa, jnp.float64), s.shape + (3,))


@pytest.mark.parametrize("integrator", ["poe", "magnus2", "magnus4"])
def test_constant_curvature_arc_matches_closed_form(integrator):
    k = 1.0 / 120.0
    s = np.linspace(0.0, ARM.length_mm, 9)
    poses = np.asarray(integrate(_constant_strain([0.0, k, 0.0]), jnp.eye(4), make_grid(ARM.length_mm, s),
                                 integrator))
    # Bending about body y: R(s) = Ry(k s), p(s) = (sin(ks)/k, 0, (cos(ks) - 1)/k).
    expected_p = np.stack([np.sin(k * s) / k, np.zeros_like(s), (np.cos(k * s) - 1.0) / k], axis=1)
    np.testing.assert_allclose(poses[:, :3, 3], expected_p, atol=1e-10)
    c, sn = np.cos(k * s), np.sin(k * s)
    expected_r = np.stack([np.stack([c, 0 * c, sn], -1), np.stack([0 * c, 1 + 0 * c, 0 * c], -1),
                           np.stack([-sn, 0 * c, c], -1)], -2)
    np.testing.assert_allclose(poses[:, :3, :3], expected_r, atol=1e-12)


def test_constant_twist_and_bend_is_the_closed_form_helix():
    tau, k = 1.0 / 40.0, 1.0 / 90.0
    w = np.hypot(tau, k)
    axis = np.array([tau, k, 0.0]) / w
    e1 = np.array([1.0, 0.0, 0.0])
    along = tau / w * axis
    perp = e1 - along
    s = np.linspace(0.0, ARM.length_mm, 13)
    expected = (np.outer(s, along) + np.outer(np.sin(w * s) / w, perp)
                + np.outer((1.0 - np.cos(w * s)) / w, np.cross(axis, perp)))
    poses = np.asarray(integrate(_constant_strain([tau, k, 0.0]), jnp.eye(4), make_grid(ARM.length_mm, s)))
    np.testing.assert_allclose(poses[:, :3, 3], expected, atol=1e-10)
    # On a cylinder of radius k / (k^2 + tau^2) about the helix axis through the axis point.
    centre_offset = np.cross(axis, perp) / w
    radial = poses[:, :3, 3] - centre_offset - np.outer(poses[:, :3, 3] @ axis, axis)
    np.testing.assert_allclose(np.linalg.norm(radial, axis=1), k / w**2, rtol=1e-10)


def _smooth_strain(s):
    """A smooth strain profile that no polynomial or piecewise-constant basis spans."""
    x = s / ARM.length_mm
    return jnp.stack([0.012 * jnp.sin(3.0 * x + 0.4), 0.02 * jnp.exp(-2.0 * x) * jnp.cos(5.0 * x),
                      0.006 * jnp.tanh(4.0 * x - 2.0)], axis=-1)


def _reference_tip():
    def rhs(s, y):
        rot = y[:9].reshape(3, 3)
        kappa = np.asarray(_smooth_strain(jnp.asarray(s)))
        return np.concatenate([(rot @ _hat(kappa)).ravel(), rot[:, 0]])

    y0 = np.concatenate([np.eye(3).ravel(), np.zeros(3)])
    sol = solve_ivp(rhs, (0.0, ARM.length_mm), y0, method="DOP853", rtol=1e-13, atol=1e-13)
    return sol.y[9:, -1], sol.y[:9, -1].reshape(3, 3)


def _hat(w):
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


@pytest.mark.parametrize(("integrator", "order"), [("poe", 1), ("magnus2", 2), ("magnus4", 4)])
def test_measured_order_of_accuracy(integrator, order):
    tip_ref, rot_ref = _reference_tip()
    steps = [8, 16, 32, 64] if order < 4 else [4, 8, 16, 32]
    errors = []
    for n in steps:
        grid = make_grid(ARM.length_mm, [ARM.length_mm], steps=n)
        tip = np.asarray(integrate(_smooth_strain, jnp.eye(4), grid, integrator))[0]
        position_error = np.linalg.norm(tip[:3, 3] - tip_ref)
        errors.append(position_error + ARM.length_mm * np.linalg.norm(tip[:3, :3] - rot_ref))
    slopes = -np.diff(np.log(errors)) / np.diff(np.log(steps))
    assert abs(np.mean(slopes) - order) < 0.3, (errors, slopes)


def test_piecewise_constant_is_exact_with_one_exponential_per_piece():
    pwc = basis("pwc3", ARM)
    a = jnp.array([0.01, 0.004, -0.008, 0.006, 0.002, -0.003])
    markers = [0.0, 50.0, 143.5, 200.0, 287.0]
    coarse = make_grid(ARM.length_mm, markers, pwc.knots_mm)
    assert coarse.nodes.shape[0] == 7  # 0, 50, 95.67, 143.5, 191.33, 200, 287
    exact = integrate(lambda s: pwc.strain(s, a), jnp.eye(4), coarse, "poe")
    # The same with the pieces' closed-form exponentials chained by hand.
    knots, out = [0.0, *pwc.knots_mm, ARM.length_mm], []
    for s_m in markers:
        pose, s0 = np.eye(4), 0.0
        for j in range(3):
            s1 = min(knots[j + 1], s_m)
            if s1 > s0:
                kappa = [a[2 * j], a[2 * j + 1], 0.0]
                pose = pose @ expm(np.asarray(twist_matrix(jnp.asarray([*kappa, 1.0, 0.0, 0.0]))) * (s1 - s0))
            s0 = max(s0, s1)
        out.append(pose)
    np.testing.assert_allclose(np.asarray(exact), np.stack(out), atol=1e-10)
    # The piece grid: one exponential per piece and one per query point, markers on a knot included.
    pieces = piece_grid(ARM.length_mm, markers, pwc.knots_mm)
    np.testing.assert_allclose(np.asarray(integrate(lambda s: pwc.strain(s, a), jnp.eye(4), pieces)), np.stack(out),
                               atol=1e-10)


def test_make_grid_contains_queries_and_knots_and_respects_steps():
    grid = make_grid(287.0, [0.0, 41.0, 287.0, 100.0], knots_mm=(143.5,), steps=50)
    nodes = np.asarray(grid.nodes)
    assert np.all(np.diff(nodes) > 0) and nodes[0] == 0.0 and nodes[-1] == 287.0
    np.testing.assert_array_equal(nodes[np.asarray(grid.query_index)], [0.0, 41.0, 287.0, 100.0])
    assert 143.5 in nodes
    assert np.diff(nodes).max() <= 287.0 / 50 + 1e-12
    assert 50 <= nodes.size - 1 <= 54


def test_integrate_does_not_recompile_for_new_values():
    traces = []
    grid = make_grid(287.0, [0.0, 143.5, 287.0], steps=20)
    pwc = basis("poly2", ARM)

    @jax.jit
    def tip(a, x0, nodes):
        traces.append(1)
        return integrate(lambda s: pwc.strain(s, a), x0, grid._replace(nodes=nodes))

    tip(jnp.zeros(6), jnp.eye(4), grid.nodes)
    tip(jnp.asarray(np.full(6, 0.003)), jnp.eye(4).at[0, 3].set(5.0), grid.nodes * 1.0)
    assert len(traces) == 1
