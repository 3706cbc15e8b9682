"""Differentiating through the solution: the implicit adjoint against central differences of re-solved problems.

One frame of the bundled BR2 example is solved in a trainable (cubic B-spline dictionary) basis; the solution,
the tip position and the solved cost are differentiated with respect to the basis weights, the base pose, one
camera parameter and one observed pixel, by ``jax.grad`` (reverse mode through the custom JVP) and compared with
central differences ``(F(theta + h d) - F(theta - h d)) / 2h`` (Richardson-extrapolated) where every ``F``
is a fresh solve to machine precision.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import softshape_jax as ss
from softshape_jax.geometry import se3_exp
from softshape_jax.model import (
    FrameData,
    default_weights,
    dictionary_weights,
    make_model,
    poses_single,
    trainable_basis,
)
from softshape_jax.reconstruction import objective_and_tip, strain_prior_factor
from softshape_jax.solve import ImplicitAdjoint, SolverOptions, Status, levenberg_marquardt

FRAME = 9
TIGHT = SolverOptions(ftol=0.0, xtol=1e-15, gtol=1e-15)
"""Solves to machine precision: no stop on a small cost reduction (``ftol`` leaves ``x`` ~ sqrt(ftol) from the
minimum, which the comparisons below would see)."""
pytestmark = pytest.mark.slow
STEP = 1e-2
"""Central-difference step along directions scaled to move the fit by about a pixel per unit, extrapolated
(Richardson, steps h and h/2) so that truncation is ~ h^4; a smaller step drowns in the re-solves' own noise
(their stopping tests end them ~1e-12 from the exact minimum)."""
STEPS = 12
"""Integration steps of the trainable basis: the test is of derivatives, not of the integrator's accuracy."""


@pytest.fixture(scope="module")
def setting():
    dataset = ss.load_dataset(ss.io.demo_folder())
    arm = dataset.arm
    weights = dictionary_weights(ss.basis("poly1", arm), 8)
    start = ss.reconstruct(dataset, trainable_basis(arm, weights), steps=STEPS).coefficients[FRAME]
    return dict(dataset=dataset, arm=arm, weights=weights, start=jnp.asarray(start))


def _solver(setting, adjoint="implicit"):
    """``theta = (weights, xi, camera centre shift, pixel shift) -> (x, tip position, cost)``, jitted."""
    dataset, arm = setting["dataset"], setting["arm"]
    query = np.append(dataset.markers_s_mm, arm.length_mm)
    sqrt_w = jnp.sqrt(default_weights(dataset.markers_s_mm, arm.length_mm))

    @jax.jit
    def solve(theta, pixels, observed):
        weights, xi, centre_shift, pixel_shift = theta
        basis = trainable_basis(arm, weights)
        camera = dataclasses.replace(dataset.camera, center=dataset.camera.center + jnp.array([centre_shift, 0.0]))
        model = make_model(arm, basis, camera, query, steps=STEPS)
        base = jnp.asarray(dataset.base_pose) @ se3_exp(xi)
        frame = FrameData(pixels.at[3, 0, 1].add(pixel_shift), observed, sqrt_w, base)
        solution = levenberg_marquardt(objective_and_tip, setting["start"], (model, strain_prior_factor(basis), frame),
                                       TIGHT, max_iterations=200, with_outputs=True, adjoint=adjoint)
        tip = poses_single(model, solution.x, base)[-1, :3, 3]
        return solution.x, tip, solution.cost, solution.status

    return solve


def _theta(setting):
    return (setting["weights"], jnp.zeros(6), jnp.zeros(()), jnp.zeros(()))


def _directions(setting):
    rng = np.random.default_rng(0)
    zero = jax.tree_util.tree_map(jnp.zeros_like, _theta(setting))
    weights = jnp.asarray(rng.normal(size=setting["weights"].shape)) / setting["arm"].length_mm
    return {
        "basis weights": (weights, *zero[1:]),
        "base pose": (zero[0], jnp.asarray(rng.normal(size=6)) * np.r_[1e-2, 1e-2, 1e-2, 1.0, 1.0, 1.0], *zero[2:]),
        "camera centre": (*zero[:2], jnp.ones(()), zero[3]),
        "observed pixel": (*zero[:3], jnp.ones(())),
    }


OUTPUTS = {"solution": lambda x, tip, cost: x @ jnp.array([1.0, -2.0, 0.5, 3.0]) * 287.0,
           "tip position": lambda x, tip, cost: tip @ jnp.array([0.3, -1.0, 0.7]),
           "solved cost": lambda x, tip, cost: cost}


@pytest.fixture(scope="module")
def solve(setting):
    return _solver(setting)


@pytest.fixture(scope="module")
def measured(setting, solve):
    dataset = setting["dataset"]
    pixels, observed = jnp.asarray(dataset.observations[FRAME]), jnp.asarray(dataset.observed[FRAME])
    theta = _theta(setting)
    def outputs(t):
        x, tip, cost, _ = solve(t, pixels, observed)
        return jnp.stack([scalar(x, tip, cost) for scalar in OUTPUTS.values()])

    gradients = jax.jit(jax.jacrev(outputs))(theta)  # one reverse pass per output, one compile
    rows = {}
    for direction_name, direction in _directions(setting).items():
        def moved(t, d=direction):
            return outputs(jax.tree_util.tree_map(lambda a, b: a + t * b, theta, d))

        def central(h):
            return (moved(h) - moved(-h)) / (2 * h)

        numeric = (4.0 * central(STEP / 2) - central(STEP)) / 3.0
        analytic = sum(jnp.tensordot(g, d, axes=d.ndim) for g, d in zip(gradients, direction, strict=True))
        for index, out_name in enumerate(OUTPUTS):
            rows[out_name, direction_name] = float(analytic[index]), float(numeric[index])
    return rows


@pytest.mark.parametrize("direction", ["basis weights", "base pose", "camera centre", "observed pixel"])
@pytest.mark.parametrize("output", list(OUTPUTS))
def test_gradient_through_the_solve_matches_central_differences_of_re_solves(measured, output, direction):
    analytic, numeric = measured[output, direction]
    assert np.isfinite(analytic) and abs(numeric) > 1e-8
    assert abs(analytic - numeric) <= 1e-5 * abs(numeric), (analytic, numeric)


def test_forward_mode_agrees_with_reverse_mode(setting, solve):
    dataset = setting["dataset"]
    pixels, observed = jnp.asarray(dataset.observations[FRAME]), jnp.asarray(dataset.observed[FRAME])
    theta = _theta(setting)
    direction = _directions(setting)["base pose"]
    _, tangent = jax.jvp(lambda t: solve(t, pixels, observed)[1], (theta,), (direction,))
    _, pullback = jax.vjp(lambda t: solve(t, pixels, observed)[1], theta)
    for axis in range(3):
        (cotangent,) = pullback(jnp.eye(3)[axis])
        reverse = sum(float(jnp.sum(g * d)) for g, d in zip(cotangent, direction, strict=True))
        np.testing.assert_allclose(float(tangent[axis]), reverse, rtol=1e-10, atol=1e-12)


def test_gradient_under_vmap_over_frames_equals_frame_by_frame(setting, solve):
    dataset = setting["dataset"]
    frames = [FRAME, FRAME + 1]
    pixels, observed = jnp.asarray(dataset.observations[frames]), jnp.asarray(dataset.observed[frames])
    theta = _theta(setting)

    def tip_x(t, p, o):
        return solve(t, p, o)[1][0]

    batched = jax.jit(jax.vmap(jax.grad(tip_x), in_axes=(None, 0, 0)))(theta, pixels, observed)
    for row in range(2):
        single = jax.jit(jax.grad(tip_x))(theta, pixels[row], observed[row])
        for b, s in zip(batched, single, strict=True):
            # Batched and single solves take different rounding paths and stop ~4e-11 apart (xtol: the cost is
            # flat to its rounding over ~1e-7 here), which moves the gradient by up to 6e-7 of its size (measured;
            # the Hessian's inverse amplifies it).
            scale = float(np.max(np.abs(np.asarray(s))))
            np.testing.assert_allclose(np.asarray(b[row]), np.asarray(s), rtol=1e-6, atol=2e-6 * scale)


def test_gauss_newton_adjoint_is_exact_for_noise_free_data(setting):
    """On pixels the model reproduces exactly (zero residual, no prior) the Gauss-Newton Hessian is the Hessian."""
    dataset, arm = setting["dataset"], setting["arm"]
    basis = trainable_basis(arm, setting["weights"])
    model = make_model(arm, basis, dataset.camera, np.append(dataset.markers_s_mm, arm.length_mm))
    truth = setting["start"]
    pixels = ss.forward(model, truth, dataset.base_pose).pixels[:-1]
    frame = FrameData(pixels, jnp.ones((dataset.num_markers, 2), bool),
                      jnp.sqrt(default_weights(dataset.markers_s_mm, arm.length_mm)), jnp.asarray(dataset.base_pose))

    def solution(pixel_values, adjoint):
        data = (model, jnp.zeros((4, 4)), frame._replace(pixels=pixel_values))
        return levenberg_marquardt(objective_and_tip, truth * 0.9, data, TIGHT, max_iterations=200,
                                   with_outputs=True, adjoint=adjoint).x

    exact = jax.jacrev(solution)(pixels, "implicit")
    gauss_newton = jax.jacrev(solution)(pixels, ImplicitAdjoint(hessian="gauss_newton"))
    np.testing.assert_allclose(np.asarray(gauss_newton), np.asarray(exact), rtol=1e-6, atol=1e-12)


def test_undetermined_twist_of_a_straight_arm_gives_a_finite_gradient(setting):
    """A straight arm without a strain prior: no pixel sees the twist, the Hessian is singular, and the
    pseudo-inverse gives that direction no sensitivity instead of a NaN."""
    dataset, arm = setting["dataset"], setting["arm"]
    basis = ss.basis("pwc2", arm)
    model = make_model(arm, basis, dataset.camera, np.append(dataset.markers_s_mm, arm.length_mm))
    pixels = ss.forward(model, jnp.zeros(4), dataset.base_pose).pixels[:-1]
    frame = FrameData(pixels, jnp.ones((dataset.num_markers, 2), bool),
                      jnp.sqrt(default_weights(dataset.markers_s_mm, arm.length_mm)), jnp.asarray(dataset.base_pose))

    def tip_height(pixel_values):
        data = (model, jnp.zeros((4, 4)), frame._replace(pixels=pixel_values))
        solution = levenberg_marquardt(objective_and_tip, jnp.full(4, 1e-4), data, max_iterations=100,
                                       with_outputs=True)
        return solution.outputs[2], solution.status

    gradient = jax.grad(lambda p: tip_height(p)[0])(pixels)
    assert Status(int(tip_height(pixels)[1])).converged
    assert np.all(np.isfinite(np.asarray(gradient))) and np.any(np.asarray(gradient) != 0.0)


def test_the_guide_example_differentiates_a_held_out_tip_error():
    """The guide's example runs as written and its gradient is finite and not zero."""
    section = (Path(__file__).parents[1] / "docs" / "guide" / "differentiate.md").read_text()
    code = section[section.index("```python") + len("```python"):section.index("```", section.index("```python") + 9)]
    namespace: dict = {}
    exec(compile(code, "docs/guide/differentiate.md", "exec"), namespace)
    gradient = np.asarray(namespace["gradient"])
    assert gradient.shape == (4, 2, 8) and np.all(np.isfinite(gradient)) and np.any(gradient != 0.0)
