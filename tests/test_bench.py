"""The benchmark suite: the paper's numpy forward model against the package, the peers against the package's
final costs, and ``softshape bench`` (its files, its metrics, the gate) in a small configuration."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from softshape_jax import cli
from softshape_jax import reconstruction as R
from softshape_jax.bench import BASELINE_FORMAT, COST_TOLERANCE, gate, numpy_model
from softshape_jax.bench import _peers as peers
from softshape_jax.bench._report import _number
from softshape_jax.io import load_dataset
from softshape_jax.model import FrameData, pixels_single


@pytest.fixture(scope="module")
def rig(simulated_rig):
    return load_dataset(simulated_rig(3, 0))


@pytest.mark.parametrize("basis, settings", [("pwc2", {}), ("poly2", dict(steps=20)),
                                             ("poly3", dict(steps=15, integrator="poe")),
                                             ("lin3", dict(steps=12, integrator="magnus2"))])
def test_numpy_forward_model_equals_the_package_to_1e_9_px(rig, basis, settings):
    problem, frames = R.make_problem(rig, basis, R.ReconstructConfig(**settings))
    model = numpy_model.numpy_model(problem)
    rng = np.random.default_rng(3)
    for _ in range(4):  # up to about 1.2 turns of bending and twist over the arm
        a = rng.normal(scale=0.006, size=problem.model.basis.num_coefficients)
        expected = np.asarray(pixels_single(problem.model, jnp.asarray(a), jnp.asarray(frames.base_pose[0])))
        np.testing.assert_allclose(numpy_model.pixels(model, a, frames.base_pose[0]), expected, rtol=0, atol=1e-9)
        frame = FrameData(*(np.asarray(leaf[0]) for leaf in frames[:4]))
        np.testing.assert_allclose(numpy_model.residual(model, a, frame),
                                   np.asarray(R.objective_residual(jnp.asarray(a), (problem.model, problem.prior,
                                                                                    frame))), rtol=0, atol=1e-9)


def test_se3_exponential_matches_scipy_expm_near_and_far_from_zero():
    from scipy.linalg import expm

    from softshape_jax.geometry import twist_matrix

    for xi in (np.array([1e-7, -2e-7, 3e-7, 1.0, 0.2, -0.1]), np.array([0.4, -1.3, 2.0, 3.0, -1.0, 0.5])):
        np.testing.assert_allclose(numpy_model.se3_exp(xi), expm(np.asarray(twist_matrix(jnp.asarray(xi)))),
                                   atol=1e-13)


@pytest.fixture(scope="module")
def solved(rig):
    """Three frames: the problem, the package's final-solve starts and its final costs."""
    config = R.ReconstructConfig()
    problem, frames = R.make_problem(rig, "pwc2", config)
    frames = jax.tree_util.tree_map(lambda leaf: np.asarray(leaf)[:3], frames)
    minima = R.grid_minima(problem, frames, lifts=2, loss="linear")
    candidates, distinct = R.seeds(problem, frames, minima, max_iterations=100, slot=3, loss="linear")
    start = R.screen(problem, frames, candidates, distinct, max_iterations=100, slot=3, loss="linear")
    ours = np.asarray(R.solve_frames(problem, frames, max_iterations=100, loss="linear", lifts=2,
                                     policy=config.batching).cost)
    return problem, frames, start, ours


@pytest.mark.parametrize("name", [pytest.param(name, marks=pytest.mark.slow) if name == "optimistix" else name
                                  for name in peers.PEERS])  # optimistix compiles for a minute on two cores
def test_every_peer_reaches_the_package_final_cost(solved, name):
    problem, frames, start, ours = solved
    if name == "optimistix":
        pytest.importorskip("optimistix")
    run = {"scipy_fd": lambda: peers.scipy_fd(problem, peers.frame_list(frames, 3), start),
           "scipy_exact": lambda: peers.scipy_exact(problem, peers.frame_list(frames, 3), start),
           "optimistix": lambda: peers.optimistix_lm(problem, frames, start, 1),
           "plain_lm": lambda: peers.plain_lm(problem, frames, 1)}[name]()
    assert run.seconds > 0 and run.costs.shape == (3,)
    assert np.all(ours <= run.costs * (1 + COST_TOLERANCE))  # the package never ends costlier
    if name != "plain_lm":  # the peers that start where the package's final solve starts reach its minimum
        np.testing.assert_allclose(run.costs, ours, rtol=1e-6)


NAMED = ["compile_cold_s", "compile_cached_s", "batch_ms", "frames_per_s", "per_frame_ms", "stage_constant_ms",
         "stage_screen_ms", "stage_final_ms", "stage_summary_ms", "track_median_ms", "track_p99_ms",
         "package_mean_cost", "size_4_ms_per_frame", "size_4_frames_per_s", "size_4_peak_mb_per_frame",
         "devices_4_batch_ms", "devices_4_single_ms", "devices_4_speedup", "size_4_device_ms_per_frame"]


@pytest.fixture(scope="module")
def bench_run(tmp_path_factory):
    """``softshape bench --quick`` on 2 x 2 pressures, three peers, gated against an impossible baseline (so it
    exits 1) and saving its own."""
    folder = tmp_path_factory.mktemp("bench")
    doctored = folder / "doctored.json"
    doctored.write_text(json.dumps({"format": BASELINE_FORMAT, "tolerance": 0.5, "metrics": {
        "peer_scipy_fd_speedup": 1e9, "peer_plain_lm_costlier_frames": -1, "peer_optimistix_speedup": 1e9}}))
    code = cli.main(["bench", "--out", str(folder / "out"), "--quick", "--grid", "2", "--sizes", "4", "--peers",
                     "scipy_fd,scipy_exact,plain_lm", "--gate", str(doctored), "--save-baseline",
                     str(folder / "own.json")])
    return folder, code


@pytest.mark.slow
def test_bench_writes_its_files_with_the_named_metrics(bench_run):
    folder, _ = bench_run
    out = folder / "out"
    assert {p.name for p in out.iterdir()} == {"bench.json", "bench.md", "bench.png"}
    document = json.loads((out / "bench.json").read_text())
    assert document["format"] == "softshape-bench/1"
    metrics = document["metrics"]
    missing = [name for name in NAMED if name not in metrics]
    assert not missing
    for peer in ("scipy_fd", "scipy_exact", "plain_lm"):
        for suffix in ("ms_per_frame", "speedup", "costlier_frames", "worse_frames", "mean_cost"):
            assert f"peer_{peer}_{suffix}" in metrics
        assert metrics[f"peer_{peer}_costlier_frames"] == 0
    assert document["skipped"] == {"optimistix": "not asked for"}
    markdown = (out / "bench.md").read_text()
    assert "softshape bench --out OUT --quick --grid 2 --sizes 4" in markdown and "| `batch_ms` |" in markdown
    verdict = "met" if metrics["batch_ms"] <= 15.0 else "missed"
    assert f"| `batch_ms` | {_number(metrics['batch_ms'])} | <= 15 ({verdict}) |" in markdown


@pytest.mark.slow
def test_gate_fails_on_a_doctored_baseline_and_passes_on_its_own(bench_run, capsys):
    folder, code = bench_run
    assert code == 1  # against the doctored baseline (optimistix, skipped, is not compared)
    metrics = json.loads((folder / "out" / "bench.json").read_text())["metrics"]
    own = json.loads((folder / "own.json").read_text())
    assert own["format"] == BASELINE_FORMAT and "peer_scipy_fd_speedup" in own["metrics"]
    assert gate(metrics, {"optimistix": "not asked for"}, own) == []
    raised = dict(own["metrics"], peer_scipy_exact_speedup=10 * metrics["peer_scipy_exact_speedup"])
    doctored = dict(own, metrics=raised)
    failures = gate(metrics, {}, doctored)
    assert len(failures) == 1 and failures[0].startswith("peer_scipy_exact_speedup: ")
    assert "tolerance 70%" in failures[0]


def test_bench_refuses_an_unreadable_baseline_before_any_work(tmp_path, capsys):
    bad = tmp_path / "baseline.json"
    bad.write_text("{}")
    assert cli.main(["bench", "--out", str(tmp_path / "out"), "--gate", str(bad)]) == 2
    assert "softshape-bench-baseline/1" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


@pytest.mark.slow
def test_the_mask_stages_measure_against_their_targets(tmp_path, monkeypatch):
    """The full suite's mask stages, on fewer frames: a two-view mask frame of the tube robot and markers+contour
    on rendered 1280 x 960 images, each with its target in ``bench.md``'s table."""
    from softshape_jax.bench import _report, _suite
    from softshape_jax.simulation import RigConfig, simulate

    monkeypatch.setattr(_suite, "MASK_FRAMES", 2)
    metrics = _suite._masks(tmp_path / "tubes", 1)
    simulate(tmp_path / "images", RigConfig(grid=2, images=True, seed=21))
    metrics.update(_suite._markers_contour(tmp_path / "images", "pwc2", 1))
    for cost in ("contour", "centreline"):
        assert metrics[f"masks_{cost}_converged"] >= 1 and metrics[f"masks_{cost}_backbone_mm"] < 1.0, metrics
        assert 0 < metrics[f"masks_{cost}_frame_s"] < 60
    assert metrics["markers_contour_ms_per_frame"] > metrics["markers_only_ms_per_frame"] > 0
    for name in ("masks_contour_frame_s", "masks_centreline_frame_s", "markers_contour_ms_per_frame"):
        assert _report._against_target(name, metrics[name]).endswith(("(met)", "(missed)"))
