"""Learning a strain basis: the parametrisation against independent quadrature, the outer gradients against
central differences of re-solved losses, PCA against a truth of known rank, and ``softshape learn-basis`` end
to end on the bundled example."""

from __future__ import annotations

import contextlib
import io
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import softshape_jax as ss
from softshape_jax import cli
from softshape_jax.learning import (
    BasisLayout,
    Chunk,
    LearnConfig,
    Truth,
    dictionary_gram,
    initial_raw,
    learn_basis,
    learned_basis,
    orthonormal_weights,
    pca_raw,
    projection_residuals,
    solved_loss,
    solved_loss_and_gradient,
)
from softshape_jax.model import dictionary_functions
from softshape_jax.reconstruction import ReconstructConfig, make_problem
from softshape_jax.solve import ImplicitAdjoint, SolverOptions

ARM = ss.BR2
FINE = np.linspace(0.0, ARM.length_mm, 40001)


def _fine_inner(f: np.ndarray, g: np.ndarray) -> np.ndarray:
    """``(1/L) int f g ds`` by the trapezoid rule on a fine grid, for samples ``(S, ...)`` on ``FINE``."""
    return np.trapezoid(f * g, FINE, axis=0) / ARM.length_mm


@pytest.mark.parametrize("kind, size", [("bspline3", 12), ("hat", 7)])
def test_dictionary_gram_matches_fine_quadrature(kind, size):
    atoms = np.asarray(dictionary_functions(kind, size, ARM.length_mm, jnp.asarray(FINE)))
    reference = _fine_inner(atoms[:, :, None], atoms[:, None, :])
    np.testing.assert_allclose(dictionary_gram(kind, size, ARM.length_mm), reference, atol=1e-8)


@pytest.mark.parametrize("coupling", ["per-strain", "shared"])
def test_learned_functions_are_orthonormal_and_depend_only_on_the_span(coupling):
    layout = BasisLayout(3, 2, coupling)
    gram = jnp.asarray(dictionary_gram(layout.dictionary, layout.size, ARM.length_mm))
    raw = np.random.default_rng(0).normal(size=layout.raw_shape)
    basis_ = learned_basis(ARM, jnp.asarray(raw), layout, gram)
    phi = np.asarray(basis_.matrix(jnp.asarray(FINE)))[:, list(ARM.strain_indices), :]  # (S, C, n)
    overlap = _fine_inner(phi[:, :, :, None], phi[:, :, None, :]).sum(axis=0)
    np.testing.assert_allclose(overlap, np.eye(layout.num_coefficients), atol=1e-7)
    if coupling == "per-strain":  # coefficient i C + c drives strain c only
        for j in range(layout.num_coefficients):
            assert np.max(np.abs(phi[:, 1 - j % 2, j])) == 0.0
    # A mix of the raw functions (within each strain when per strain) spans the same space: the same projector.
    mix = np.random.default_rng(1).normal(size=(layout.raw_shape[0],) * 2) + 3 * np.eye(layout.raw_shape[0])
    mixed = learned_basis(ARM, jnp.asarray(np.einsum("ij,jcd->icd", mix, raw)), layout, gram)
    flat = [np.asarray(b.matrix(jnp.asarray(FINE[::50])))[:, list(ARM.strain_indices)].reshape(-1, 6)
            for b in (basis_, mixed)]
    projectors = [f @ np.linalg.pinv(f) for f in flat]
    np.testing.assert_allclose(projectors[0], projectors[1], atol=1e-8)


def _low_rank_truth(frames: int = 30) -> Truth:
    """Strains in the span of two smooth profiles per strain (which the dictionary holds only approximately)."""
    s = np.linspace(0.0, ARM.length_mm, 57)
    x = s / ARM.length_mm
    profiles = np.stack([np.cos(1.3 * x), x**2 - 0.4 * x], axis=0)  # (2, S)
    amounts = np.random.default_rng(2).normal(size=(frames, 2, 2)) / ARM.length_mm  # (F, profile, strain)
    return Truth(jnp.asarray(s), jnp.asarray(np.einsum("fpc,ps->fsc", amounts, profiles)), jnp.ones(frames))


def test_pca_recovers_a_low_rank_truth_and_supervised_descent_reaches_it():
    truth = _low_rank_truth()
    layout = BasisLayout(2, 2)
    gram = jnp.asarray(dictionary_gram(layout.dictionary, layout.size, ARM.length_mm))
    pca = learned_basis(ARM, jnp.asarray(pca_raw(ARM, layout, [truth], 0.0)), layout, gram)
    energy = float(jnp.mean(jnp.sum(truth.strains**2, axis=(1, 2)))) * ARM.length_mm**2 / 57
    pca_loss = float(jnp.mean(projection_residuals(pca, truth)))
    assert pca_loss < 1e-6 * energy
    start = learned_basis(ARM, jnp.asarray(initial_raw(ARM, layout, "poly1")), layout, gram)
    assert float(jnp.mean(projection_residuals(start, truth))) > 1e3 * pca_loss
    # One dimension fewer than the truth's rank leaves a residual; PCA's is the smallest of any basis.
    one = BasisLayout(1, 2)
    pca1 = learned_basis(ARM, jnp.asarray(pca_raw(ARM, one, [truth], 0.0)), one, gram)
    poly0 = ss.basis("poly0", ARM)
    assert float(jnp.mean(projection_residuals(pca1, truth))) < float(jnp.mean(projection_residuals(poly0, truth)))


def test_supervised_descent_approaches_the_closed_form(tmp_path):
    """Adam on the projection residual, from ``poly1``, ends near the penalised PCA (its closed-form minimum)."""
    dataset = ss.load_dataset(ss.io.demo_folder())
    truth = ss.io.demo_folder() / "truth.json"
    settings = dict(dim=2, max_steps=300, validation_fraction=0.0, progress=False, learning_rate=0.05)
    pca = learn_basis([dataset], LearnConfig(method="pca", **settings), truths=[truth])
    supervised = learn_basis([dataset], LearnConfig(method="supervised", **settings), truths=[truth])
    first, best = supervised.history[0]["train"], supervised.about["final"]["train"]
    closed = pca.about["final"]["train"]
    assert closed <= best * (1 + 1e-9)
    assert best - closed < 0.05 * (first - closed)
    assert supervised.about["integration"]["max_tip_difference_mm"] < 1e-3


TIGHT = SolverOptions(ftol=0.0, xtol=1e-15, gtol=1e-15)


@pytest.fixture(scope="module")
def chunk_setting():
    """Four frames of the bundled example, seeded in the learned ``poly1`` start, solved to machine precision."""
    dataset = ss.load_dataset(ss.io.demo_folder())
    arm, frames_used = dataset.arm, [1, 6, 9, 14]
    layout = BasisLayout(2, len(arm.strains))
    gram = jnp.asarray(dictionary_gram(layout.dictionary, layout.size, arm.length_mm))
    raw = jnp.asarray(initial_raw(arm, layout))
    config = ReconstructConfig(steps=12, progress=False)
    start_basis = learned_basis(arm, raw, layout, gram)
    problem, frames = make_problem(dataset, start_basis, config)
    starts = np.asarray(ss.reconstruct(dataset, start_basis, config).coefficients)[frames_used]
    tips = ss.evaluation.tracked_tips(dataset, ss.Calibration(np.eye(4), 0.0, *[
        np.asarray(json.loads((ss.io.demo_folder() / "truth.json").read_text())[k]) for k in ("X_mag_cam",
                                                                                                "X_tip_sen")]))
    chunk = Chunk(problem.model, TIGHT, jnp.asarray(1.0),
                  jax.tree_util.tree_map(lambda x: jnp.asarray(np.asarray(x)[frames_used]), frames),
                  jnp.ones(len(frames_used)), jnp.asarray(tips[frames_used]))
    direction = jnp.asarray(np.random.default_rng(3).normal(size=layout.raw_shape))
    return dict(layout=layout, gram=gram, raw=raw, chunk=chunk, starts=jnp.asarray(starts), direction=direction)


def _central_difference(setting, target: str, step: float = 1e-4) -> float:
    """``d loss / d raw`` along the setting's direction, every loss a fresh solve (Richardson-extrapolated)."""
    def loss(h):
        raw = setting["raw"] + h * setting["direction"]
        return float(solved_loss(raw, setting["raw"], setting["starts"], setting["chunk"], setting["gram"], 200,
                                 layout=setting["layout"], loss="linear", target=target,
                                 adjoint=None if target == "cost" else ImplicitAdjoint())[0])

    coarse = (loss(step) - loss(-step)) / (2 * step)
    fine = (loss(step / 2) - loss(-step / 2)) / step
    return (4 * fine - coarse) / 3


@pytest.mark.slow
@pytest.mark.parametrize("target, adjoints, step", [
    ("cost", [None, ImplicitAdjoint(hessian="gauss_newton")], 1e-4),
    # The tip moves with the solution itself: below ~1e-3 the re-solves' own noise (~1e-12 in x) shows.
    ("tracker", [ImplicitAdjoint()], 1e-3),
])
def test_outer_gradient_matches_central_differences_of_resolved_losses(chunk_setting, target, adjoints, step):
    """The envelope gradient and the implicit adjoint's (the solved cost), and the exact-Hessian adjoint's (the
    tracker loss, which depends on the solutions' sensitivity), against differences of re-solved losses."""
    expected = _central_difference(chunk_setting, target, step)
    for adjoint in adjoints:
        (_, (x, _, status)), grad = solved_loss_and_gradient(
            chunk_setting["raw"], chunk_setting["raw"], chunk_setting["starts"], chunk_setting["chunk"],
            chunk_setting["gram"], 200, layout=chunk_setting["layout"], loss="linear", target=target,
            adjoint=adjoint)
        assert np.all(np.asarray(status) != ss.Status.MAX_ITERATIONS)
        got = float(jnp.sum(grad * chunk_setting["direction"]))
        np.testing.assert_allclose(got, expected, rtol=2e-5, err_msg=f"{target} with {adjoint}")


def _main(argv) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = cli.main([str(a) for a in argv])
        except SystemExit as exit_:  # argparse's refusals
            code = exit_.code
    return code, out.getvalue(), err.getvalue()


@pytest.mark.slow
def test_learn_basis_command_writes_a_basis_that_reconstruct_reads(tmp_path):
    out = tmp_path / "learned.json"
    code, stdout, stderr = _main(["learn-basis", ss.io.demo_folder(), "--out", out, "--max-steps", "6"])
    assert code == 0, stderr
    assert stdout.startswith("learned 4 coefficients (2 per strain, bilevel)")
    document = json.loads(out.read_text())
    learning = document["learning"]
    assert learning["method"] == "bilevel" and learning["dim"] == 2 and learning["steps"] >= 1
    assert learning["train_frames"] + learning["validation_frames"] == 16
    assert learning["integration"]["max_tip_difference_mm"] < 1e-3
    assert set(learning["seconds"]) >= {"seeding", "solves_and_adjoint", "validation", "optimizer", "total"}
    for figure in ("learning_curve.png", "functions.png"):
        assert (tmp_path / "learned_figures" / figure).stat().st_size > 10_000
    basis_ = ss.load_basis(out, ss.BR2)
    assert basis_.family == "dictionary" and basis_.num_coefficients == 4
    result = ss.reconstruct(ss.load_dataset(ss.io.demo_folder()), basis_, progress=False)
    assert np.all(result.converged)
    # Learning again with the same shapes compiles nothing new.
    before = solved_loss_and_gradient._cache_size()
    learn_basis([ss.io.demo_folder()], LearnConfig(max_steps=1, progress=False))
    assert solved_loss_and_gradient._cache_size() == before


@pytest.mark.parametrize("argv, fragment", [
    (["--method", "tracker"], "calibration.json"),
    (["--method", "pca", "--truth", "missing.json"], "missing.json"),
    (["--dim", "0"], "--dim"),
    (["--validation", "no_such_dataset"], "no_such_dataset"),
])
def test_learn_basis_refuses_in_one_line(tmp_path, argv, fragment):
    demo = tmp_path / "demo"
    ss.save_dataset(ss.load_dataset(ss.io.demo_folder()), demo)
    code, stdout, stderr = _main(["learn-basis", demo, "--out", tmp_path / "b.json", *argv])
    assert code == 2
    assert stderr.count("\n") == 1 and fragment in stderr, stderr
    assert not (tmp_path / "b.json").exists()


def test_orthonormal_weights_are_differentiable():
    layout = BasisLayout(2, 2)
    gram = jnp.asarray(dictionary_gram(layout.dictionary, layout.size, ARM.length_mm))
    raw = jnp.asarray(initial_raw(ARM, layout))
    direction = jnp.asarray(np.random.default_rng(4).normal(size=layout.raw_shape))

    def first_weight(r):
        return orthonormal_weights(r, layout, gram)[1, 0, 3]

    grad = float(jnp.sum(jax.grad(first_weight)(raw) * direction))
    h = 1e-6
    expected = (float(first_weight(raw + h * direction)) - float(first_weight(raw - h * direction))) / (2 * h)
    np.testing.assert_allclose(grad, expected, rtol=1e-6)


def test_the_second_arm_bends_most_near_its_base(tmp_path):
    """``simulate --profile falling``: the second arm's bending decreases along it, the default's increases."""
    strains = {}
    for profile in ("rising", "falling"):
        code, _, stderr = _main(["simulate", tmp_path / profile, "--grid", "2", "--profile", profile])
        assert code == 0, stderr
        ids = ss.load_dataset(tmp_path / profile).frame_ids
        strains[profile] = ss.simulation.truth_strains(tmp_path / profile / "truth.json", ids)[1][-1, :, 1]
    assert strains["rising"][-1] > 1.5 * strains["rising"][0]
    assert strains["falling"][0] > 1.5 * strains["falling"][-1]


def test_pca_command_validates_on_a_second_dataset(tmp_path):
    """``--validation``: every frame of the first dataset trains, every frame of the second validates."""
    code, _, stderr = _main(["simulate", tmp_path / "second", "--grid", "3", "--seed", "7"])
    assert code == 0, stderr
    code, stdout, stderr = _main(["learn-basis", ss.io.demo_folder(), "--validation", tmp_path / "second",
                                  "--method", "pca", "--out", tmp_path / "pca.json"])
    assert code == 0, stderr
    learning = json.loads((tmp_path / "pca.json").read_text())["learning"]
    assert learning["train_frames"] == 16 and learning["validation_frames"] == 9
    assert learning["validation_datasets"] == [str((tmp_path / "second").resolve())]
    assert learning["final"]["validation"] > 0
