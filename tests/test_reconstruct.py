"""Reconstruction end to end on simulated BR2 data: optimality against scipy, recovery, missing edges, robust
losses, covariance, tracking, ``Result.poses`` and the ``high_residual`` flag.

Compiled programs are keyed on the basis, the loss and the batch shape, so the tests share them: everything
solved with ``pwc2`` and the linear loss goes through batches of exactly 100 frames (the simulated grid), and
the single-frame solves share the compile that ``reconstruct_sequence`` makes for its first frame.
"""

import dataclasses
import json
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import least_squares

from softshape_jax import Arm, forward, make_model, reconstruction
from softshape_jax import basis as make_basis
from softshape_jax.camera import pinhole_from_opencv
from softshape_jax.io import load_dataset
from softshape_jax.model import FrameData, default_weights, edge_residuals
from softshape_jax.reconstruction import (
    ReconstructConfig,
    Result,
    Tracker,
    reconstruct,
    reconstruct_sequence,
    strain_prior_factor,
)
from softshape_jax.solve import Status

GRID = 10
FRAMES = GRID * GRID
BACKEND_COMPILE = "/jax/core/compile/backend_compile_duration"


# --- shared data ----------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def rig(rig_10x10):
    """A 100-frame simulated dataset (1 px noise, seed 0: the shared ``rig_10x10``) with its truth and the pieces
    plain-array calls need."""
    folder = rig_10x10
    dataset = load_dataset(folder)
    truth = json.loads((folder / "truth.json").read_text())
    assert [f["id"] for f in truth["frames"]] == list(dataset.frame_ids)
    assert dataset.observed.all()
    return dict(
        folder=folder,
        dataset=dataset,
        tips=np.array([f["tip_pose"] for f in truth["frames"]])[:, :3, 3],
        pixels=np.where(dataset.observed[..., None], dataset.observations, np.nan),
        bend_psi=np.asarray(dataset.inputs["bend_psi"]),
        settings=dict(arm=dataset.arm, camera=dataset.camera, markers_s_mm=dataset.markers_s_mm,
                      base_pose=dataset.base_pose),
    )


@pytest.fixture(scope="module")
def batch(rig):
    """``reconstruct(dataset, "pwc2")`` with every default: the reference solution."""
    return reconstruct(rig["dataset"], "pwc2")


def _tips(result: Result) -> np.ndarray:
    return np.asarray(result.tip_pose)[:, :3, 3]


def _tip_errors(result: Result, rig) -> np.ndarray:
    return np.linalg.norm(_tips(result) - rig["tips"], axis=-1)


def _frame_data(rig, k: int, weights=None) -> FrameData:
    dataset = rig["dataset"]
    markers = dataset.markers_s_mm
    weights = default_weights(markers, dataset.arm.length_mm) if weights is None else weights
    return FrameData(jnp.asarray(dataset.observations[k]), jnp.asarray(dataset.observed[k]),
                     jnp.asarray(np.sqrt(weights)), jnp.asarray(dataset.base_pose))


def _objective(rig, basis_name: str):
    """The package's objective, rebuilt from its public pieces: the weighted edge residuals at the markers
    (the model also reports the tip, as ``reconstruct``'s does) and the strain prior's residuals."""
    dataset = rig["dataset"]
    arm = dataset.arm
    basis = make_basis(basis_name, arm)
    model = make_model(arm, basis, dataset.camera, np.append(dataset.markers_s_mm, arm.length_mm))
    prior = jnp.asarray(np.sqrt(reconstruction.DEFAULT_STRAIN_PRIOR) * strain_prior_factor(basis))

    def residual(a, frame):
        return jnp.concatenate([edge_residuals(model, a, frame), prior @ a])

    return basis, jax.jit(residual), jax.jit(jax.jacfwd(residual))


def _in_span_pixels(rig, basis_name: str, coefficients, arm=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Noise-free edge pixels ``(M, 2, 2)`` of a shape inside the basis span, their visibility and its tip."""
    dataset = rig["dataset"]
    arm = arm or dataset.arm
    model = make_model(arm, make_basis(basis_name, arm), dataset.camera,
                       np.append(dataset.markers_s_mm, arm.length_mm))
    projection = forward(model, jnp.asarray(coefficients, jnp.float64), jnp.asarray(dataset.base_pose))
    markers = dataset.num_markers
    return (np.asarray(projection.pixels)[:markers], np.asarray(projection.visible)[:markers],
            np.asarray(projection.poses)[-1, :3, 3])


class _CompileCounter:
    """Counts XLA backend compilations while registered."""

    def __init__(self):
        self.count = 0

    def __call__(self, event, duration, **kwargs):
        if event == BACKEND_COMPILE:
            self.count += 1

    def __enter__(self):
        jax.monitoring.register_event_duration_secs_listener(self)
        return self

    def __exit__(self, *exc):
        jax.monitoring.unregister_event_duration_listener(self)


def test_frame_status_names_include_reconstruction_codes():
    assert Status.UNDERDETERMINED.word == "underdetermined" and Status.HIGH_RESIDUAL.word == "high_residual"


# --- 1. optimality against scipy.optimize.least_squares(method="trf") on the same objective -------------------


@pytest.fixture(scope="module")
def scipy_fits(rig):
    """Per frame: scipy's ``2 * cost`` (the plain sum of squares) and status from two starts, ``(F, 2)`` each.

    Start 0 lifts scipy's own best constant-strain (``pwc1``) fit from nine constant starts (0 or a quarter turn
    either way per strain; independent of the package's grid search) into ``pwc2``; start 1 is zero (the paper's
    start).
    """
    pwc2, residual, jacobian = _objective(rig, "pwc2")
    pwc1, residual1, jacobian1 = _objective(rig, "pwc1")
    length = rig["dataset"].arm.length_mm
    quarter = 0.5 * np.pi / length
    constant_starts = np.array([[x, y] for x in (0.0, quarter, -quarter) for y in (0.0, quarter, -quarter)])
    s = jnp.linspace(0.0, length, 257)
    lift = np.linalg.lstsq(np.asarray(pwc2.matrix(s)).reshape(-1, pwc2.num_coefficients),
                           np.asarray(pwc1.matrix(s)).reshape(-1, pwc1.num_coefficients), rcond=None)[0]
    tolerances = dict(method="trf", xtol=1e-12, ftol=1e-12, gtol=1e-12)
    costs, statuses = np.zeros((FRAMES, 2)), np.zeros((FRAMES, 2), dtype=int)
    for k in range(FRAMES):
        frame = _frame_data(rig, k)

        def fun(a, r=residual, f=frame):
            return np.asarray(r(jnp.asarray(a), f))

        def jac(a, j=jacobian, f=frame):
            return np.asarray(j(jnp.asarray(a), f))

        constant = min((least_squares(lambda a, f=frame: np.asarray(residual1(jnp.asarray(a), f)), x0,
                                      jac=lambda a, f=frame: np.asarray(jacobian1(jnp.asarray(a), f)),
                                      **tolerances) for x0 in constant_starts), key=lambda fit: fit.cost)
        for i, x0 in enumerate((lift @ constant.x, np.zeros(pwc2.num_coefficients))):
            fit = least_squares(fun, x0, jac=jac, **tolerances)
            costs[k, i], statuses[k, i] = 2.0 * fit.cost, fit.status
    return dict(costs=costs, statuses=statuses, residual=residual)


@pytest.mark.slow  # ``scipy_fits``: eleven scipy fits per frame, 100 frames
def test_result_cost_is_the_sum_of_squares_of_the_objective(rig, batch, scipy_fits):
    """``Result.cost`` is twice the solver's ``0.5 sum r^2``: the plain sum of squares of the residuals that
    the comparison with scipy rebuilds (so the two are compared like with like)."""
    residual = scipy_fits["residual"]
    coefficients = np.asarray(batch.coefficients)
    assert np.all(np.isfinite(coefficients))
    own = np.array([np.sum(np.asarray(residual(jnp.asarray(coefficients[k]), _frame_data(rig, k))) ** 2)
                    for k in range(FRAMES)])
    np.testing.assert_allclose(np.asarray(batch.cost), own, rtol=1e-9)


def _check_against_scipy(batch, scipy_fits, frames):
    ours = np.asarray(batch.cost)[frames]
    theirs, converged = scipy_fits["costs"][frames], scipy_fits["statuses"][frames] > 0
    assert converged.mean() > 0.9
    worse = converged & (ours[:, None] > theirs * (1 + 1e-6))
    assert not worse.any(), (f"package cost above a converged scipy fit on frames {np.flatnonzero(worse.any(1))}: "
                             f"ratio up to {np.max(ours[:, None] / theirs):.6f}")
    best = np.minimum(ours, theirs.min(axis=1))
    assert np.all(ours <= 1.01 * best), f"worst cost / best {np.max(ours / best):.4f}"


@pytest.mark.slow
def test_costs_match_or_beat_scipy_on_every_bent_frame(rig, batch, scipy_fits):
    _check_against_scipy(batch, scipy_fits, rig["bend_psi"] > 0)


@pytest.mark.slow
def test_costs_match_or_beat_scipy_on_every_frame(rig, batch, scipy_fits):
    _check_against_scipy(batch, scipy_fits, np.ones(FRAMES, dtype=bool))


# --- 2. exact recovery inside a basis span ----------------------------------------------------------------------


@pytest.mark.slow  # one compilation per basis and arm (single-frame batches)
@pytest.mark.parametrize(("basis_name", "coefficients"), [
    ("pwc2", [0.004, 0.006, 0.007, 0.012]),
    ("poly2", [0.004, 0.008, -0.001, 0.003, 0.0005, 0.001]),
    ("lin3", [0.006, 0.004, 0.004, 0.008, 0.002, 0.014]),
])
def test_recovers_shapes_inside_the_basis_span(rig, basis_name, coefficients):
    pixels, visible, tip = _in_span_pixels(rig, basis_name, coefficients)
    assert visible.all()
    result = reconstruct(pixels[None], basis_name, strain_prior=0.0, **rig["settings"])
    assert result.status_names == ["converged"]
    assert np.linalg.norm(_tips(result)[0] - tip) < 1e-3
    np.testing.assert_allclose(np.asarray(result.coefficients[0]), coefficients, rtol=1e-6, atol=1e-9)
    assert float(result.rms_px[0]) < 1e-6


@pytest.mark.slow
@pytest.mark.parametrize(("strains", "coefficients"), [
    (("bend_y",), [0.004, 0.009]),
    (("twist", "bend_y", "bend_z"), [0.004, 0.006, 0.0015, 0.007, 0.012, -0.002]),
])
def test_recovers_shapes_of_arms_with_one_or_three_strains(rig, strains, coefficients):
    """The constant-strain grid search and the seeds work for any number of active strains (1-D and 3-D grids)."""
    arm = Arm(length_mm=rig["dataset"].arm.length_mm, radius_mm=rig["dataset"].arm.radius_mm, strains=strains)
    pixels, visible, tip = _in_span_pixels(rig, "pwc2", coefficients, arm)
    assert visible.all()
    result = reconstruct(pixels[None], "pwc2", strain_prior=0.0, **dict(rig["settings"], arm=arm))
    assert result.status_names == ["converged"]
    assert np.linalg.norm(_tips(result)[0] - tip) < 1e-3


# --- 3. missing edges ---------------------------------------------------------------------------------------------

FEW_DROPPED = {3: [(1, 0), (4, 1), (5, 0)], 25: [(2, 1), (3, 0), (5, 1)], 47: [(1, 1), (2, 0), (4, 0)],
               68: [(3, 1), (4, 0), (5, 1)]}
"""Frame -> (marker, side) edges removed."""
MARKER_OUT_OF_VIEW = {7: 3, 55: 2, 81: 4}
"""Frame -> a marker whose two edges are not observed."""
ONLY_BASE, NOTHING = 11, 15


def _with_missing_edges(pixels: np.ndarray) -> np.ndarray:
    pixels = pixels.copy()
    for k, edges in FEW_DROPPED.items():
        for marker, side in edges:
            pixels[k, marker, side] = np.nan
    for k, marker in MARKER_OUT_OF_VIEW.items():
        pixels[k, marker] = np.nan
    pixels[ONLY_BASE, 1:] = np.nan
    pixels[NOTHING] = np.nan
    return pixels


@pytest.fixture(scope="module")
def missing(rig):
    return reconstruct(_with_missing_edges(rig["pixels"]), "pwc2", **rig["settings"])


def test_dropped_edges_and_an_unseen_marker_stay_accurate(rig, batch, missing):
    for k in [*FEW_DROPPED, *MARKER_OUT_OF_VIEW]:
        assert missing.status_names[k] == "converged", k
        for leaf in (missing.coefficients, missing.tip_pose, missing.tip_covariance, missing.rms_px):
            assert np.all(np.isfinite(np.asarray(leaf[k]))), k
        shift = np.linalg.norm(_tips(missing)[k] - _tips(batch)[k])
        assert shift < 2.0, (k, shift)
        assert _tip_errors(missing, rig)[k] < _tip_errors(batch, rig)[k] + 2.0


@pytest.mark.parametrize("frame", [ONLY_BASE, NOTHING])
def test_frames_with_too_few_edges_are_underdetermined(missing, frame):
    assert missing.status_names[frame] == "underdetermined"
    assert not missing.converged[frame]
    assert np.all(np.isnan(np.asarray(missing.coefficients[frame])))
    assert np.all(np.isnan(np.asarray(missing.tip_pose[frame])))
    assert np.all(np.isnan(np.asarray(missing.poses([100.0])[frame])))


def test_other_frames_in_the_batch_are_unaffected(batch, missing):
    touched = [*FEW_DROPPED, *MARKER_OUT_OF_VIEW, ONLY_BASE, NOTHING]
    others = np.setdiff1d(np.arange(FRAMES), touched)
    np.testing.assert_array_equal(np.asarray(missing.status)[others], np.asarray(batch.status)[others])
    for name in ("coefficients", "tip_pose", "cost", "rms_px", "tip_covariance"):
        np.testing.assert_allclose(np.asarray(getattr(missing, name))[others],
                                   np.asarray(getattr(batch, name))[others], rtol=1e-9, atol=1e-12)


def test_null_edges_in_a_dataset_match_nan_pixels(rig, missing, tmp_path):
    """The same edges written as ``null`` in dataset.json give the same reconstruction as NaN pixels."""
    folder = tmp_path / "with_nulls"
    shutil.copytree(rig["folder"], folder)
    document = json.loads((folder / "dataset.json").read_text())
    holes = np.isnan(_with_missing_edges(rig["pixels"])).any(-1)
    for k, frame in enumerate(document["frames"]):
        for side, key in enumerate(("left_px", "right_px")):
            frame[key] = [None if holes[k, m, side] else uv for m, uv in enumerate(frame[key])]
    (folder / "dataset.json").write_text(json.dumps(document))
    dataset = load_dataset(folder)
    np.testing.assert_array_equal(dataset.observed, ~holes)
    result = reconstruct(dataset, "pwc2")
    assert result.status_names == missing.status_names
    for name in ("coefficients", "tip_pose", "cost"):
        np.testing.assert_allclose(np.asarray(getattr(result, name)), np.asarray(getattr(missing, name)),
                                   rtol=1e-9, atol=1e-12)


# --- 4. robust losses -------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def outliers(rig):
    """Every frame with two gross outliers (+40 px in u) on edges of markers 2-6."""
    rng = np.random.default_rng(11)
    pixels = rig["pixels"].copy()
    for k in range(FRAMES):
        markers = rng.choice(np.arange(2, rig["dataset"].num_markers), size=2, replace=False)
        pixels[k, markers, rng.integers(0, 2, size=2), 0] += 40.0
    return dict(pixels=pixels, linear=reconstruct(pixels, "pwc2", loss_scale=2.0, **rig["settings"]))


@pytest.mark.slow  # one compilation per loss
@pytest.mark.parametrize("loss", ["huber", "cauchy"])
def test_robust_loss_resists_outliers(rig, batch, outliers, loss):
    robust = reconstruct(outliers["pixels"], "pwc2", loss=loss, loss_scale=2.0, **rig["settings"])
    assert np.all(np.isfinite(np.asarray(robust.coefficients)))
    linear_error, robust_error = _tip_errors(outliers["linear"], rig), _tip_errors(robust, rig)
    clean_error = _tip_errors(batch, rig)
    assert np.mean(robust_error) < 0.4 * np.mean(linear_error)
    assert np.mean(robust_error < linear_error) > 0.9
    assert np.mean(robust_error) < 2.0 * np.mean(clean_error)


# --- 5. covariance ------------------------------------------------------------------------------------------------


def test_tip_covariance_is_symmetric_positive_semidefinite(batch):
    covariance = np.asarray(batch.tip_covariance)[batch.converged]
    assert covariance.shape[0] > 90 and np.all(np.isfinite(covariance))
    np.testing.assert_allclose(covariance, np.swapaxes(covariance, 1, 2), rtol=0, atol=1e-12)
    eigenvalues = np.linalg.eigvalsh(covariance)
    assert np.all(eigenvalues >= -1e-9 * eigenvalues[:, -1:])
    assert np.all(eigenvalues[:, -1] > 0)


COVARIANCE_FRAME = 55
"""``b05_t05``: a mid-range bend and twist."""


def _noise_draws(rig, batch, sigma: float, seed: int, weights=None) -> tuple[np.ndarray, ...]:
    """100 noisy copies of one in-span frame: empirical tip covariance and the mean predicted one, then the same
    of the coefficients."""
    clean, _, _ = _in_span_pixels(rig, "pwc2", np.asarray(batch.coefficients[COVARIANCE_FRAME]))
    noisy = clean + sigma * np.random.default_rng(seed).normal(size=(FRAMES, *clean.shape))
    result = reconstruct(noisy, "pwc2", weights=weights, **rig["settings"])
    assert result.converged.all()
    return (np.cov(_tips(result).T), np.mean(np.asarray(result.tip_covariance), axis=0),
            np.cov(np.asarray(result.coefficients).T), np.mean(np.asarray(result.coefficient_covariance), axis=0))


def _relative_eigenvalues(covariance: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """Eigenvalues of ``reference^-1/2 covariance reference^-1/2``: the variance ratio in every direction."""
    return np.sort(np.linalg.eigvals(np.linalg.solve(reference, covariance)).real)


@pytest.fixture(scope="module")
def unit_weight_draws(rig, batch):
    ones = np.ones(rig["dataset"].num_markers)
    return {sigma: _noise_draws(rig, batch, sigma, seed, weights=ones)
            for sigma, seed in ((0.5, 1), (2.0, 2))}


def test_tip_covariance_matches_the_spread_over_noise_draws(unit_weight_draws):
    """With equal marker weights (so i.i.d. pixel noise is what the Gauss-Newton covariance assumes), the
    predicted tip covariance matches the spread of 100 re-solves in every direction, within a factor 2."""
    for sigma, (empirical, predicted, *_) in unit_weight_draws.items():
        ratios = _relative_eigenvalues(empirical, predicted)
        assert ratios[0] > 0.5 and ratios[-1] < 2.0, (sigma, ratios)


def test_coefficient_covariance_matches_the_spread_over_noise_draws(unit_weight_draws):
    """The coefficients' Gauss-Newton covariance (what a temporal filter takes as measurement noise) matches the
    spread of the same 100 re-solves in every direction of the coefficients, within a factor 2."""
    for sigma, (*_, empirical, predicted) in unit_weight_draws.items():
        ratios = _relative_eigenvalues(empirical, predicted)
        assert ratios[0] > 0.5 and ratios[-1] < 2.0, (sigma, ratios)


def test_tip_covariance_scales_with_the_noise_variance(unit_weight_draws):
    ratio = np.trace(unit_weight_draws[2.0][1]) / np.trace(unit_weight_draws[0.5][1])
    assert 8.0 < ratio < 32.0  # (2 / 0.5)^2 = 16


def test_tip_covariance_with_default_weights_matches_the_linearised_covariance(rig, batch):
    sigma = 1.0
    empirical, predicted, *_ = _noise_draws(rig, batch, sigma, seed=3)
    # The exact linearised covariance of the tip under i.i.d. pixel noise of variance sigma^2.
    dataset = rig["dataset"]
    arm = dataset.arm
    model = make_model(arm, make_basis("pwc2", arm), dataset.camera,
                       np.append(dataset.markers_s_mm, arm.length_mm))
    base = jnp.asarray(dataset.base_pose)
    a = jnp.asarray(batch.coefficients[COVARIANCE_FRAME])
    markers = dataset.num_markers
    pixel_jacobian = np.asarray(jax.jacfwd(lambda x: forward(model, x, base).pixels[:markers].reshape(-1))(a))
    tip_jacobian = np.asarray(jax.jacfwd(lambda x: forward(model, x, base).poses[-1, :3, 3])(a))
    w = np.repeat(default_weights(dataset.markers_s_mm, arm.length_mm), 4)
    normal_inverse = np.linalg.inv(pixel_jacobian.T @ (w[:, None] * pixel_jacobian))
    gain = tip_jacobian @ normal_inverse @ pixel_jacobian.T * w
    linearised = sigma**2 * gain @ gain.T
    assert _relative_eigenvalues(empirical, linearised)[-1] < 1.5  # the re-solves agree with the linearisation
    ratios = _relative_eigenvalues(linearised, predicted)
    assert ratios[0] > 1 / 1.5 and ratios[-1] < 1.5, ratios


# --- 6. tracking and compilation ---------------------------------------------------------------------------------


def _snake(descending: bool) -> np.ndarray:
    """Frame order of a video sweeping the pressure grid row by row (boustrophedon)."""
    order = np.concatenate([np.arange(GRID * i, GRID * (i + 1))[:: 1 if i % 2 == 0 else -1] for i in range(GRID)])
    return order[::-1] if descending else order


def _check_sequence(rig, batch, order, frames):
    sequence = reconstruct_sequence(rig["pixels"][order], "pwc2", **rig["settings"])
    assert isinstance(sequence, Result) and sequence.cost.shape == (FRAMES,)
    ours, reference = np.asarray(sequence.cost), np.asarray(batch.cost)[order]
    selected = frames[order]
    worse = selected & (ours > reference * (1 + 1e-6))
    assert not worse.any(), (f"{worse.sum()} frames worse than reconstruct, "
                             f"e.g. {[rig['dataset'].frame_ids[k] for k in order[worse][:5]]}, "
                             f"cost ratio up to {np.max(ours[selected] / reference[selected]):.3g}")
    assert sequence.converged[selected].all()


def test_sequence_from_a_bent_arm_matches_reconstruct(rig, batch):
    """Sweeping from the most bent frame down to the straight arm: every bent frame as good as ``reconstruct``
    (on the straight row the twist is invisible and either may end in a slightly different minimum)."""
    _check_sequence(rig, batch, _snake(descending=True), rig["bend_psi"] > 0)


def test_sequence_from_a_straight_arm_matches_reconstruct(rig, batch):
    """Starting on the straight arm (twist invisible) must not carry a wrong twist into the bent frames."""
    _check_sequence(rig, batch, _snake(descending=False), np.ones(FRAMES, dtype=bool))


def test_tracker_steps_give_finite_converged_output(rig, batch):
    tracker = Tracker(rig["dataset"], "pwc2")
    for k in _snake(descending=True)[:5]:
        out = tracker.step(rig["pixels"][k])
        assert out.converged and Status(int(out.status)).word == "converged"
        for value in out._asdict().values():
            assert np.all(np.isfinite(np.asarray(value)))
        assert float(out.cost) <= float(batch.cost[k]) * (1 + 1e-6)
        np.testing.assert_allclose(np.asarray(out.tip_pose)[:3, 3], _tips(batch)[k], atol=1e-3)
        np.testing.assert_allclose(np.asarray(tracker.coefficients), np.asarray(out.coefficients))


def test_a_tracker_refuses_an_infinite_pixel(rig):
    """NaN marks an unseen edge; an infinite pixel is a mistake, named, not taken for unseen."""
    pixels = np.array(rig["pixels"][0])
    pixels[2, 0, 1] = np.inf
    with pytest.raises(ValueError, match=r"infinite pixel at \(2, 0, 1\)"):
        Tracker(rig["dataset"], "pwc2", recover=False).step(pixels)


def test_a_built_tracker_s_steps_compile_nothing(rig):
    """The step's program is compiled while the tracker is built (a cap no other test uses: a new program), for
    the start it is built with and for every later step's (the previous step's output)."""
    import logging

    compiled = []

    class Recorder(logging.Handler):
        def emit(self, record):
            if "XLA compilation" in record.getMessage():
                compiled.append(record.getMessage())

    tracker = Tracker(rig["dataset"], "pwc2", max_iterations=17)
    recorder, logger = Recorder(), logging.getLogger("jax")
    logger.addHandler(recorder)
    try:
        with jax.log_compiles():
            assert tracker.step(rig["pixels"][0]).converged
            assert tracker.step(rig["pixels"][1]).converged
    finally:
        logger.removeHandler(recorder)
    assert compiled == []
    with jax.log_compiles():  # (the recorder does see a compile)
        logger.addHandler(recorder)
        try:
            jax.jit(lambda x: x * 3.0 + 1.0)(jnp.ones(7)).block_until_ready()
        finally:
            logger.removeHandler(recorder)
    assert compiled


def test_tracker_recovers_from_a_jump_between_frames(rig, batch):
    """Frame 39 (bend 8 psi, twist 20 psi) to 40 (bend 11 psi, twist 0): too far for the warm start, so the step
    is solved from scratch and matches the batch."""
    frames = rig["pixels"][39], rig["pixels"][40]
    plain = Tracker(rig["dataset"], "pwc2", recover=False)
    outputs = [plain.step(pixels) for pixels in frames]
    assert Status(int(outputs[1].status)) == Status.MAX_ITERATIONS and not outputs[1].recovered
    tracker = Tracker(rig["dataset"], "pwc2")
    first, jump = (tracker.step(pixels) for pixels in frames)
    assert not first.recovered and jump.recovered
    assert Status(int(jump.status)).converged
    assert float(jump.cost) <= float(batch.cost[40]) * (1 + 1e-6)
    np.testing.assert_allclose(np.asarray(tracker.coefficients), np.asarray(batch.coefficients[40]), atol=1e-8)


@pytest.mark.parametrize("twist_rad, bend_rad", [(0.6, 2.5), (-1.2, 3.9), (0.0, -1.0)])
def test_grid_search_brackets_a_constant_strain_shape(rig, twist_rad, bend_rad):
    """Noise-free pixels of a constant-strain arm: the cheapest grid minimum is the grid point next to the truth
    (within half a spacing in each strain), and the zero-strain cost is the objective at zero."""
    dataset = rig["dataset"]
    problem, frames = reconstruction.make_problem(dataset, "pwc2", ReconstructConfig())
    length = dataset.arm.length_mm
    truth = np.array([twist_rad, bend_rad]) / length
    pixels = forward(problem.constant_model, truth, dataset.base_pose).pixels[:-1]
    frames = frames._replace(pixels=np.broadcast_to(pixels, frames.pixels.shape))
    predicted = reconstruction.rig_grid_pixels(problem, dataset.base_pose, frames.pixels.shape[1])
    starts, _, zero_cost = reconstruction.grid_search(problem, dataset.base_pose, frames, predicted, count=2,
                                                      loss="linear")
    grid = np.asarray(problem.constant_grid)
    spacing = np.max(np.diff(np.unique(grid[:, 0])))
    assert np.all(np.abs(np.asarray(starts)[:, 0] - truth) <= 0.5 * spacing + 1e-12)
    first = jax.tree_util.tree_map(lambda x: x[0], frames)
    zero_residual = reconstruction.objective_residual(jnp.zeros(2), (problem.constant_model, problem.constant_prior,
                                                                     first))
    np.testing.assert_allclose(zero_cost, 0.5 * np.sum(np.asarray(zero_residual) ** 2), rtol=1e-10)


def test_the_grid_pixels_are_computed_once_per_rig_and_never_stale(rig):
    """The search grid's pixels are kept per rig: a second batch of the rig reuses them; another base pose or
    camera gets its own, equal to a fresh forward pass."""
    import dataclasses

    dataset = rig["dataset"]
    problem, frames = reconstruction.make_problem(dataset, "pwc2", ReconstructConfig())
    markers = frames.pixels.shape[1]

    def fresh(problem, pose):
        return np.asarray(reconstruction.grid_pixels(problem.constant_model, problem.constant_grid, pose,
                                                     markers=markers))

    kept = reconstruction.rig_grid_pixels(problem, dataset.base_pose, markers)
    np.testing.assert_array_equal(kept, fresh(problem, dataset.base_pose))
    assert reconstruction.rig_grid_pixels(problem, np.array(dataset.base_pose), markers) is kept
    moved = np.array(dataset.base_pose)
    moved[0, 3] += 1.0
    np.testing.assert_array_equal(reconstruction.rig_grid_pixels(problem, moved, markers), fresh(problem, moved))
    camera = problem.constant_model.camera
    shifted = problem._replace(constant_model=dataclasses.replace(
        problem.constant_model, camera=dataclasses.replace(camera, center=np.asarray(camera.center) + 2.0)))
    other = reconstruction.rig_grid_pixels(shifted, dataset.base_pose, markers)
    assert not np.allclose(other, kept)
    np.testing.assert_array_equal(other, fresh(shifted, dataset.base_pose))


@pytest.mark.parametrize("name", ["pwc2", "poly2"])
def test_the_target_solver_in_span_solves_constant_strain(rig, name):
    """Stage 1 solves constant strains in the target basis (``Problem.in_span``): its penalised prior is the
    strain prior plus ``SPAN_PENALTY L |(I - T T^+) a|`` (checked against its formula), and solved to convergence
    from the lifted grid minima it ends where ``pwc1``'s own solver does, lifted: within 1 mrad over the arm of the
    span, the same strain to 10 mrad (the objective is flat along near-straight bends), at most 0.1 % cheaper."""
    from softshape_jax.reconstruction._problem import SPAN_PENALTY

    dataset = rig["dataset"]
    problem, frames = reconstruction.make_problem(dataset, name, ReconstructConfig())
    lift, length = np.asarray(problem.lift), dataset.arm.length_mm
    coefficients = np.random.default_rng(4).normal(size=(5, lift.shape[0])) / length
    outside = coefficients - coefficients @ np.linalg.pinv(lift).T @ lift.T
    np.testing.assert_allclose(np.sum((coefficients @ np.asarray(problem.span_prior).T) ** 2, axis=1),
                               np.sum((coefficients @ np.asarray(problem.prior).T) ** 2, axis=1)
                               + (SPAN_PENALTY * length) ** 2 * np.sum(outside**2, axis=1), rtol=1e-9)

    part = jax.tree_util.tree_map(lambda x: np.asarray(x)[:12], frames)
    predicted = reconstruction.rig_grid_pixels(problem, dataset.base_pose, frames.pixels.shape[1])
    starts = np.asarray(reconstruction.grid_search(problem, dataset.base_pose, part, predicted, count=1,
                                                   loss="linear")[0][:, 0])
    constant = reconstruction.solve_batch(problem.constant_model, problem.constant_prior, problem.options, starts,
                                          part, 100, loss="linear")
    in_span = problem.in_span()
    target = reconstruction.solve_batch(problem.model, in_span.prior, in_span.options, starts @ lift.T, part, 100,
                                        loss="linear")
    assert np.all(np.asarray(constant.status) != Status.MAX_ITERATIONS)
    assert np.all(np.asarray(target.status) != Status.MAX_ITERATIONS)
    # The penalty leaves a little slack off the span, so the penalised minimum is as cheap or a little cheaper.
    ratio = np.asarray(target.cost) / np.asarray(constant.cost)
    assert np.all(ratio <= 1 + 1e-9) and np.all(ratio >= 1 - 1e-3)
    reached = np.asarray(target.x)
    np.testing.assert_allclose(reached * length, np.asarray(constant.x) @ lift.T * length, atol=1e-2)
    assert np.max(np.abs(reached - reached @ np.linalg.pinv(lift).T @ lift.T)) * length < 1e-3


def test_seeding_in_span_ends_where_seeding_in_pwc1_does(rig, batch, monkeypatch):
    """A ``pwcN`` basis solves its seeds' constant strains in its own solver (``solves_in_span``); with
    ``pwc1``'s own solver instead (the path of every other basis) the 100 frames end at the same costs."""
    from softshape_jax.reconstruction import _seeding

    assert reconstruction.solves_in_span(reconstruction.make_problem(rig["dataset"], "pwc2", ReconstructConfig())[0])
    assert not reconstruction.solves_in_span(reconstruction.make_problem(rig["dataset"], "poly2",
                                                                         ReconstructConfig())[0])
    monkeypatch.setattr(_seeding, "solves_in_span", lambda problem: False)
    in_pwc1 = reconstruct(rig["dataset"], "pwc2")
    np.testing.assert_allclose(np.asarray(batch.cost), np.asarray(in_pwc1.cost), rtol=1e-9)
    np.testing.assert_array_equal(np.asarray(batch.converged), np.asarray(in_pwc1.converged))


def test_the_grid_minima_left_unsolved_would_have_seeded_nothing(rig):
    """Stage 1 solves a further grid minimum only within ``GRID_COST_RATIO`` of the frame's cheapest. On the
    10 x 10 set most second minima are left out; solved anyway, every one of them ends costlier than
    ``SEED_COST_RATIO`` times the frame's cheapest (so it would have been dropped, seeding nothing)."""
    from softshape_jax.reconstruction._seeding import SEED_COST_RATIO, STAGE1_ITERATIONS

    dataset = rig["dataset"]
    problem, frames = reconstruction.make_problem(dataset, "pwc2", ReconstructConfig())
    predicted = reconstruction.rig_grid_pixels(problem, dataset.base_pose, frames.pixels.shape[1])
    starts, minimum_cost, _ = reconstruction.grid_search(problem, dataset.base_pose, frames, predicted, count=2,
                                                          loss="linear")
    starts, minimum_cost = np.asarray(starts), np.asarray(minimum_cost)
    solved = reconstruction.solved_minima(minimum_cost)
    left_out = np.flatnonzero(~solved[:, 1] & np.isfinite(minimum_cost[:, 1]))
    assert solved[:, 0].all() and left_out.size > FRAMES // 2
    part = jax.tree_util.tree_map(lambda x: np.asarray(x)[left_out], frames)

    in_span = problem.in_span()

    def stage1_cost(which):
        return np.asarray(reconstruction.solve_batch(problem.model, in_span.prior, in_span.options,
                                                     starts[left_out, which] @ np.asarray(problem.lift).T, part,
                                                     STAGE1_ITERATIONS, loss="linear").cost)

    assert np.all(stage1_cost(1) > SEED_COST_RATIO * stage1_cost(0))


def test_second_dataset_of_the_same_shape_does_not_recompile(batch, simulated_rig):
    other = load_dataset(simulated_rig(GRID, 1, pixel_noise=0.5))
    compiled = (reconstruction.grid_search, reconstruction.solve_batch, reconstruction.summarise_batch)
    before = [fn._cache_size() for fn in compiled]
    with _CompileCounter() as counter:
        result = reconstruct(other, "pwc2")
        result.cost.block_until_ready()
    assert counter.count == 0
    assert [fn._cache_size() for fn in compiled] == before
    assert result.converged.mean() > 0.9


# --- 7. poses at any arc length -----------------------------------------------------------------------------------


def test_poses_at_arbitrary_arc_lengths(rig, batch):
    length = rig["dataset"].arm.length_mm
    s = np.array([0.0, 13.7, length / 3, 200.1, length - 1.0, length])
    poses = np.asarray(batch.poses(s))
    assert poses.shape == (FRAMES, s.size, 4, 4) and np.all(np.isfinite(poses))
    np.testing.assert_allclose(poses[:, -1], np.asarray(batch.tip_pose), atol=1e-9)
    np.testing.assert_allclose(poses[:, 0], np.broadcast_to(rig["dataset"].base_pose, (FRAMES, 4, 4)), atol=1e-12)
    rotations = poses[..., :3, :3]
    np.testing.assert_allclose(rotations @ np.swapaxes(rotations, -1, -2), np.broadcast_to(np.eye(3), rotations.shape),
                               atol=1e-9)
    np.testing.assert_allclose(poses[..., 3, :], np.broadcast_to([0.0, 0.0, 0.0, 1.0], poses[..., 3, :].shape))
    # An inextensible backbone: chords no longer than the arc, and nearly equal to it over 1 mm.
    chords = np.linalg.norm(np.diff(poses[..., :3, 3], axis=1), axis=-1)
    assert np.all(chords <= np.diff(s) * (1 + 1e-9))
    np.testing.assert_allclose(chords[:, -1], 1.0, rtol=1e-3)
    # The order of the query points does not matter, and the tip agrees with any other sampling.
    reversed_poses = np.asarray(batch.poses(s[::-1]))
    np.testing.assert_allclose(reversed_poses[:, ::-1], poses, atol=1e-9)
    np.testing.assert_allclose(np.asarray(batch.poses(np.linspace(0.0, length, 41)))[:, -1], poses[:, -1],
                               atol=1e-9)


# --- 8. high residuals --------------------------------------------------------------------------------------------


def test_inconsistent_observations_are_flagged_high_residual(rig, batch):
    pixels = rig["pixels"].copy()
    shuffled, swapped = 20, 30
    pixels[shuffled] = pixels[shuffled][np.random.default_rng(4).permutation(rig["dataset"].num_markers)]
    pixels[swapped] = pixels[swapped][::-1, ::-1]  # markers in reverse order, left and right exchanged
    result = reconstruct(pixels, "pwc2", **rig["settings"])
    for k in (shuffled, swapped):
        assert float(result.rms_px[k]) > reconstruction.DEFAULT_MAX_RMS_PX
        assert not result.converged[k]
        assert result.status_names[k] in ("high_residual", "max_iterations")
    others = np.setdiff1d(np.arange(FRAMES), [shuffled, swapped])
    np.testing.assert_array_equal(np.asarray(result.status)[others], np.asarray(batch.status)[others])


def test_max_rms_px_threshold_flags_converged_frames(rig, batch):
    strict = reconstruct(rig["dataset"], "pwc2", max_rms_px=0.5)
    was_converged = batch.converged & (np.asarray(batch.rms_px) > 0.5)
    assert was_converged.sum() > 90
    assert all(strict.status_names[k] == "high_residual" for k in np.flatnonzero(was_converged))
    assert not strict.converged.any()
    np.testing.assert_allclose(np.asarray(strict.cost), np.asarray(batch.cost), rtol=1e-12)


# --- memory and step bounds -------------------------------------------------------------------------------------


def test_more_steps_than_buy_anything_are_refused():
    from softshape_jax import InputError
    from softshape_jax.reconstruction import MAX_STEPS

    ReconstructConfig(steps=MAX_STEPS)
    with pytest.raises(InputError, match=f"from 1 to {MAX_STEPS}"):
        ReconstructConfig(steps=MAX_STEPS + 1)


@pytest.mark.parametrize("setting, value", [("max_iterations", 0), ("max_iterations", 2.5), ("lifts", 0),
                                            ("loss_scale", 0.0), ("max_rms_px", -1.0), ("strain_prior", -0.5),
                                            ("contour_weight", float("nan")), ("loss_scale", "1"),
                                            ("max_iterations", None)])
def test_settings_the_command_line_refuses_are_refused_from_python_too(setting, value):
    from softshape_jax import InputError

    with pytest.raises(InputError, match=f"key '{setting}': must be a") as error:
        ReconstructConfig(**{setting: value})
    assert error.value.key == setting
    assert ReconstructConfig(max_rms_px=float("inf")).max_rms_px == float("inf")  # (flag no frame's residual)


def test_an_uncalibrated_dataset_is_refused_with_what_to_do(rig):
    from softshape_jax import InputError

    uncalibrated = dataclasses.replace(rig["dataset"], base_pose=None)
    for attempt in (lambda: reconstruct(uncalibrated), lambda: Tracker(uncalibrated, "pwc2")):
        with pytest.raises(InputError, match="base_pose.*softshape calibrate DATASET --out CALIBRATED") as error:
            attempt()
        assert error.value.key == "base_pose"


def test_magnus4_reaches_float64s_floor_within_the_step_bound():
    """What ``MAX_STEPS`` stands on: a quarter of it already puts the tip at float64's floor."""
    from softshape_jax.geometry import integrate, make_grid
    from softshape_jax.reconstruction import MAX_STEPS

    length, turn = 287.0, 2 * np.pi * 0.75 / 287.0

    def strain(s):
        x = 2 * s / length - 1
        return turn * jnp.stack([0.5 + 0.25 * x, 1 + 0.8 * x + 0.9 * x**2 - 0.3, 0.3 * x], axis=-1)

    def tip(steps):
        return np.asarray(integrate(strain, jnp.eye(4), make_grid(length, [length], steps=steps)))[-1, :3, 3]

    reference, quarter = tip(4 * MAX_STEPS), tip(MAX_STEPS // 4)
    assert np.linalg.norm(quarter - reference) < 1e-10
    assert np.linalg.norm(tip(48) - reference) > 1e3 * np.linalg.norm(quarter - reference)


def test_memory_estimate_bounds_what_xla_allocates(rig):
    """The estimate against XLA's own account of the compiled solve's and summary's working memory."""
    from softshape_jax.reconstruction import make_problem, memory_estimate, solve_batch, summarise_batch

    problem, frames = make_problem(rig["dataset"], "poly2", ReconstructConfig(steps=2000))
    slot, chunk = 4, 8
    part = jax.tree_util.tree_map(lambda x: x[:slot], frames)
    starts = np.zeros((slot, problem.lift.shape[0]))
    solve = solve_batch.lower(problem.model, problem.prior, problem.options, starts, part, 5, loss="linear")
    solutions = jax.eval_shape(lambda: solve_batch(problem.model, problem.prior, problem.options, starts, part, 5,
                                                   loss="linear"))
    chunked = jax.tree_util.tree_map(lambda s: jax.ShapeDtypeStruct((chunk, *s.shape[1:]), s.dtype), solutions)
    summary = summarise_batch.lower(problem, chunked, jax.tree_util.tree_map(lambda x: x[:chunk], frames),
                                    loss="linear")
    used = max(program.compile().memory_analysis().temp_size_in_bytes for program in (solve, summary))
    estimate = memory_estimate(problem, chunk, slot)
    assert used <= estimate <= 1.3 * used, (used, estimate)


def test_a_run_above_the_memory_limit_is_refused_before_compiling(rig, monkeypatch):
    from softshape_jax import InputError
    from softshape_jax.reconstruction import _reconstruct

    def compiled(*args, **kwargs):
        raise AssertionError("solve_frames was reached")

    monkeypatch.setattr(_reconstruct, "solve_frames", compiled)
    with pytest.raises(InputError, match=r"needs about 0\.\d+ GB .* limit of 0\.001 GB .*memory_limit_gb"):
        reconstruct(rig["dataset"], "poly2", steps=10_000, memory_limit_gb=0.001)


def test_a_radius_profile_is_reconstructed_from_its_marker_edges():
    """An arm of three tubes (radius steps at 75 and 130 mm): edges projected through the profile are fitted back
    to the coefficients that made them, with the knots basis of the same transitions."""
    arm = Arm(190.0, [[0, 1.5], [75, 1.5], [75, 1.0], [130, 1.0], [130, 0.6], [190, 0.6]],
                       ("bend_y", "bend_z"))
    camera = pinhole_from_opencv(np.array([[2600.0, 0, 1250], [0, 2600, 1250], [0, 0, 1]]),
                                           [-0.05, 0.01, 0, 0, 0], 2500, 2500)
    base = np.array([[0, 0, 1, -60.0], [1, 0, 0, -20], [0, 1, 0, 280], [0, 0, 0, 1]])
    markers = np.linspace(20.0, 190.0, 10)
    knots = make_basis("pwc:75,130", arm)
    truth = np.array([0.004, -0.002, -0.01, 0.006, 0.02, 0.012])
    pixels = forward(make_model(arm, knots, camera, markers), truth, base).pixels
    result = reconstruction.reconstruct(np.asarray(pixels)[None], knots, arm=arm, camera=camera, markers_s_mm=markers,
                                          base_pose=base, strain_prior=0.0)  # (noise-free: the prior only biases)
    assert result.converged.all()
    assert np.allclose(np.asarray(result.coefficients[0]), truth, atol=1e-6)
