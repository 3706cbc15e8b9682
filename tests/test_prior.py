"""The actuation inputs' prior: the fit against closed forms, the residual's gradient, the Gaussian
posterior it makes, occluded frames it recovers, its refusals, compile counts and the command line's round trip."""

import json
import shutil
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import softshape_jax as ss
from softshape_jax import cli
from softshape_jax.model import CoefficientPrior, prior_residuals
from softshape_jax.prior import (
    InputPrior,
    check_prior,
    fit_input_prior,
    load_prior,
    predict,
    predict_frames,
    save_prior,
)
from softshape_jax.reconstruction import fit_prior, reconstruct, solve_batch, summarise_batch
from softshape_jax.simulation import truth_tip_poses

GRID = 4


def _subset(source: Path, out: Path, keep, occluded_above_mm=None, drop_input=None) -> Path:
    """A copy of ``source`` with the frames ``keep``, their markers beyond ``occluded_above_mm`` nulled (in every
    camera's view), and ``drop_input`` = (frame index, input name) removed."""
    doc = json.loads((source / "dataset.json").read_text())
    markers = np.asarray(doc["markers_s_mm"])
    doc["frames"] = [frame for frame, taken in zip(doc["frames"], keep, strict=True) if taken]
    for frame in doc["frames"]:
        for edges in frame.get("views", {"": frame}).values():
            for side in ("left_px", "right_px"):
                if occluded_above_mm is not None:
                    edges[side] = [None if s > occluded_above_mm else e
                                   for s, e in zip(markers, edges[side], strict=True)]
    if drop_input is not None:
        del doc["frames"][drop_input[0]]["inputs"][drop_input[1]]
    out.mkdir(parents=True)
    for calibration in source.glob("calib*.txt"):
        shutil.copy(calibration, out / calibration.name)
    (out / "dataset.json").write_text(json.dumps(doc))
    return out


@pytest.fixture(scope="module")
def split(simulated_rig, tmp_path_factory):
    """A 4 x 4 grid split like a chessboard: the fit half, the test half with its distal half of markers nulled,
    the fitted prior and the test frames' true tips."""
    source = simulated_rig(GRID, 11)
    i, j = np.divmod(np.arange(GRID * GRID), GRID)
    fit_frames = (i + j) % 2 == 0
    root = tmp_path_factory.mktemp("prior")
    fit_set = ss.load_dataset(_subset(source, root / "fit", fit_frames))
    test = ss.load_dataset(_subset(source, root / "test", ~fit_frames, 0.5 * 287.0))
    prior, frame_ids = fit_prior(fit_set, "pwc2")
    return {"source": source, "root": root, "fit": fit_set, "test": test, "prior": prior, "frame_ids": frame_ids,
            "keep": ~fit_frames, "tips": truth_tip_poses(source / "truth.json", test.frame_ids)[:, :3, 3]}


def _toy_prior(kernel="rbf", degree=2, count=30, seed=0, scale=1.0):
    rng = np.random.default_rng(seed)
    x = rng.uniform(0.0, 20.0, (count, 2))
    y = np.stack([1e-3 * x[:, 0] + 2e-5 * x[:, 0] * x[:, 1], 3e-4 * x[:, 1] ** 2 / 10, 1e-3 * np.sin(x[:, 0] / 6),
                  5e-4 * x[:, 1]], axis=1) * scale
    y = y + rng.normal(scale=1e-5, size=y.shape)
    return fit_input_prior(x, y, ["bend_psi", "twist_psi"], ss.basis("pwc2", ss.BR2), ss.BR2, kernel=kernel,
                           degree=degree), x, y


def test_poly_kernel_is_ridge_regression_in_closed_form():
    prior, x, y = _toy_prior("poly", degree=2)
    mean, scale = x.mean(axis=0), x.std(axis=0)
    features = lambda z: np.stack([np.ones(len(z)), *(((z - mean) / scale).T), *[  # noqa: E731
        ((z - mean) / scale)[:, a] * ((z - mean) / scale)[:, b] for a, b in ((0, 0), (0, 1), (1, 1))]], axis=1)
    ridge = 1.0 / float(np.exp(prior.log_signal))
    phi = features(x)
    weights = np.linalg.solve(phi.T @ phi + ridge * np.eye(phi.shape[1]), phi.T @ (y - y.mean(axis=0)))
    points = np.array([[3.0, 4.0], [10.0, 10.0], [17.0, 2.0]])
    predicted = predict_frames(prior, jnp.asarray(points))
    np.testing.assert_allclose(np.asarray(predicted.mean), y.mean(axis=0) + features(points) @ weights, rtol=1e-9,
                               atol=1e-14)
    # Bayesian ridge's predictive variance factor: 1 + phi^T (Phi^T Phi + lambda I)^-1 phi, times B.
    leverage = np.einsum("pi,ij,pj->p", features(points), np.linalg.inv(phi.T @ phi + ridge * np.eye(phi.shape[1])),
                         features(points))
    sigma = np.linalg.inv(np.einsum("pki,pkj->pij", predicted.factor, predicted.factor))
    np.testing.assert_allclose(sigma, (1.0 + leverage)[:, None, None] * np.asarray(prior.covariance)[None],
                               rtol=1e-8)


def test_rbf_kernel_recovers_a_smooth_map_with_calibrated_spread():
    prior, _, _ = _toy_prior("rbf", count=40)
    _, x_test, y_test = _toy_prior("rbf", count=40, seed=1)  # the same map, other inputs and noise
    inside = np.all((x_test > 1.0) & (x_test < 19.0), axis=1)
    predicted = predict_frames(prior, jnp.asarray(x_test[inside]))
    error = y_test[inside] - np.asarray(predicted.mean)
    assert np.sqrt(np.mean(error**2)) < 1e-4  # against coefficients of 1e-2 and noise of 1e-5
    whitened = np.einsum("fij,fj->fi", predicted.factor, error)
    assert 0.3 < np.mean(np.sum(whitened**2, axis=1)) / 4 < 3.0


def test_prior_residual_gradients_match_central_differences():
    prior, _, _ = _toy_prior("rbf")
    a = jnp.asarray([0.01, 0.002, -0.003, 0.004])

    def cost(a, inputs):
        return jnp.sum(prior_residuals(a, predict(prior, inputs)) ** 2)

    inputs = jnp.asarray([7.0, 12.0])
    gradient_a, gradient_inputs = jax.grad(cost, argnums=(0, 1))(a, inputs)
    for value, gradient, argnum in ((a, gradient_a, 0), (inputs, gradient_inputs, 1)):
        step = 1e-6 * jnp.maximum(jnp.abs(value), 1e-3)
        for k in range(value.size):
            shift = jnp.zeros_like(value).at[k].set(step[k])
            args = [a, inputs]
            args[argnum] = value + shift
            up = cost(*args)
            args[argnum] = value - shift
            difference = (up - cost(*args)) / (2 * step[k])
            np.testing.assert_allclose(gradient[k], difference, rtol=1e-5)


def test_mahalanobis_term_gives_the_gaussian_posterior_of_a_linear_model():
    rng = np.random.default_rng(3)
    design, observed = rng.normal(size=(3, 4)), rng.normal(size=3)  # 3 observations of 4 unknowns: underdetermined
    covariance = np.cov(rng.normal(size=(4, 12))) + 0.1 * np.eye(4)
    mean = rng.normal(size=4)
    factor = np.linalg.cholesky(np.linalg.inv(covariance)).T  # factor^T factor = Sigma^-1
    gaussian = CoefficientPrior(jnp.asarray(mean), jnp.asarray(factor))

    def residual(a, data):
        design, observed, gaussian = data
        return jnp.concatenate([design @ a - observed, prior_residuals(a, gaussian)])

    solution = ss.levenberg_marquardt(residual, jnp.zeros(4), (jnp.asarray(design), jnp.asarray(observed),
                                                                 gaussian))
    precision = np.linalg.inv(covariance)
    posterior = np.linalg.solve(design.T @ design + precision, design.T @ observed + precision @ mean)
    np.testing.assert_allclose(np.asarray(solution.x), posterior, rtol=1e-8, atol=1e-10)


def test_occluded_frames_are_reported_with_the_prior(split):
    test = split["test"]
    without = reconstruct(test, "pwc2")
    assert not without.converged.any()  # the distal segment is invisible: underdetermined
    assert set(without.status_names) == {"underdetermined"}
    result = reconstruct(test, "pwc2", prior=split["prior"])
    assert result.converged.all() and np.asarray(result.prior_determined).all()
    errors = np.linalg.norm(np.asarray(result.tip_pose)[:, :3, 3] - split["tips"], axis=1)
    # 8 training frames on a 4 x 4 grid (the benchmark's 9 x 9 grid: docs/guide/actuation-prior.md)
    assert errors.mean() < 10.0
    assert np.all(np.isfinite(np.asarray(result.tip_covariance)))


def test_two_cameras_with_a_prior_report_their_occluded_frames(simulated_rig, tmp_path):
    """The prior and the rig together: an arm bending every way, seen by two cameras, its distal half hidden from
    both; the inputs (bending pressure, direction, twist pressure) determine what neither camera sees."""
    source = simulated_rig(5, 5, cameras=2, pixel_noise=1.0)
    i, j = np.divmod(np.arange(25), 5)
    fit_frames = (i + j) % 2 == 0
    fit_set = ss.load_dataset(_subset(source, tmp_path / "fit", fit_frames))
    test = ss.load_dataset(_subset(source, tmp_path / "test", ~fit_frames, 0.5 * 287.0))
    assert test.camera_ids == ("cam0", "cam1") and set(test.inputs) == {"bend_psi", "bend_direction_deg",
                                                                        "twist_psi"}
    assert not reconstruct(test, "pwc2").converged.any()
    prior, _ = fit_prior(fit_set, "pwc2")
    result = reconstruct(test, "pwc2", prior=prior)
    assert result.converged.all() and np.asarray(result.prior_determined).all()
    tips = truth_tip_poses(source / "truth.json", test.frame_ids)[:, :3, 3]
    # Measured 4.6 mm from 13 training frames (3 bending directions).
    assert np.linalg.norm(np.asarray(result.tip_pose)[:, :3, 3] - tips, axis=1).mean() < 8.0


def test_frames_the_camera_determines_are_not_flagged(split):
    clean = ss.load_dataset(_subset(split["source"], split["root"] / "clean", split["keep"]))
    result = reconstruct(clean, "pwc2", prior=split["prior"])
    assert result.converged.all() and not np.asarray(result.prior_determined).any()


def test_second_prior_of_the_same_sizes_does_not_recompile(split):
    compiled = (predict_frames, solve_batch, summarise_batch)
    reconstruct(split["test"], "pwc2", prior=split["prior"])
    before = [fn._cache_size() for fn in compiled]
    other = type(split["prior"])(**{**split["prior"].__dict__, "covariance": 2.0 * split["prior"].covariance})
    reconstruct(split["test"], "pwc2", prior=other)
    assert [fn._cache_size() for fn in compiled] == before


def test_tracker_with_a_prior_tracks_occluded_frames(split):
    test = split["test"]
    tracker = ss.Tracker(test, "pwc2", prior=split["prior"])
    pixels = np.where(test.observed[..., None], test.observations, np.nan)
    for k in range(2):
        estimate = tracker.step(pixels[k], inputs={name: test.inputs[name][k] for name in test.inputs})
        assert estimate.converged and bool(estimate.prior_determined)
        assert np.linalg.norm(np.asarray(estimate.tip_pose)[:3, 3] - split["tips"][k]) < 15.0
    with pytest.raises(ss.InputError, match="inputs.twist_psi"):
        tracker.step(pixels[0], inputs={"bend_psi": 3.0})


def test_refuses_a_prior_for_another_basis_or_arm(split):
    prior = split["prior"]
    with pytest.raises(ss.InputError, match="basis pwc2 .* poly3"):
        check_prior(prior, ss.basis("poly3", ss.BR2), ss.BR2)
    other_arm = ss.Arm(300.0, 12.0, ("twist", "bend_y"))
    with pytest.raises(ss.InputError, match="another arm"):
        check_prior(prior, ss.basis("pwc2", other_arm), other_arm)
    with pytest.raises(ss.InputError, match="basis"):
        reconstruct(split["test"], "poly3", prior=prior)


def test_refuses_a_frame_without_an_input_the_prior_needs(split):
    folder = _subset(split["source"], split["root"] / "missing", split["keep"], drop_input=(2, "twist_psi"))
    dataset = ss.load_dataset(folder)
    with pytest.raises(ss.InputError) as refusal:
        reconstruct(dataset, "pwc2", prior=split["prior"])
    assert refusal.value.frame == dataset.frame_ids[2] and refusal.value.key == "inputs.twist_psi"


@pytest.mark.parametrize("change, key", [
    (lambda doc: doc.update(format="softshape-prior/0"), "format"),
    (lambda doc: doc.update(covariance=[[1.0, 0.0], [0.0, 1.0]]), "covariance"),
    (lambda doc: doc["training"].update(coefficients=[[0.0] * 3] * len(doc["training"]["inputs"])),
     "training.coefficients"),
    (lambda doc: doc["hyperparameters"].update(lengthscales=[1.0]), "hyperparameters.lengthscales"),
    (lambda doc: doc.pop("input_names"), "input_names"),
])
def test_refuses_a_malformed_prior_file(split, tmp_path, change, key):
    path = save_prior(tmp_path / "prior.json", split["prior"])
    doc = json.loads(path.read_text())
    change(doc)
    path.write_text(json.dumps(doc))
    with pytest.raises(ss.InputError) as refusal:
        load_prior(path)
    assert refusal.value.key == key and refusal.value.file == str(path)


def test_prior_file_round_trip(split, tmp_path):
    path = save_prior(tmp_path / "prior.json", split["prior"], frame_ids=split["frame_ids"])
    loaded = load_prior(path)
    assert isinstance(loaded, InputPrior) and loaded.input_names == split["prior"].input_names
    inputs = jnp.asarray([[5.0, 5.0], [20.0, 3.0]])
    for field in ("mean", "factor"):
        np.testing.assert_allclose(getattr(predict_frames(loaded, inputs), field),
                                   getattr(predict_frames(split["prior"], inputs), field), rtol=1e-12)


def _main(argv, capsys):
    code = cli.main([str(a) for a in argv])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def test_cli_fit_prior_then_reconstruct_with_it(split, tmp_path, capsys):
    fit_results, prior_file, results = tmp_path / "fit.json", tmp_path / "prior.json", tmp_path / "results.json"
    assert _main(["reconstruct", split["fit"].path, "--out", fit_results], capsys)[0] == 0
    code, out, err = _main(["fit-prior", split["fit"].path, "--results", fit_results, "--out", prior_file], capsys)
    assert code == 0, err
    assert "fitted a rbf prior from bend_psi, twist_psi" in out and load_prior(prior_file).basis_name == "pwc2"
    code, out, err = _main(["reconstruct", split["test"].path, "--prior", prior_file, "--out", results], capsys)
    assert code == 0, err
    doc = json.loads(results.read_text())
    assert doc["format"] == "softshape-results/1" and doc["prior"]["inputs"] == ["bend_psi", "twist_psi"]
    assert all(frame["prior_determined"] and frame["status"] == "converged" for frame in doc["frames"])
    # Refusals: one line, exit 2, nothing written.
    code, out, err = _main(["reconstruct", split["test"].path, "--prior", prior_file, "--basis", "poly3", "--out",
                            tmp_path / "no.json"], capsys)
    assert code == 2 and "key 'basis'" in err and len(err.strip().splitlines()) == 1
    code, out, err = _main(["fit-prior", split["fit"].path, "--results", fit_results, "--basis", "poly2", "--out",
                            tmp_path / "no_prior.json"], capsys)
    assert code == 2 and "results are in basis 'pwc2'" in err
    assert not (tmp_path / "no.json").exists() and not (tmp_path / "no_prior.json").exists()
