"""``softshape evaluate``: Table II against the tracker, region A, figures, and its refusals."""

import json

import numpy as np
import pytest

from softshape_jax import InputError, load_dataset
from softshape_jax.calibration import Calibration
from softshape_jax.cli import main
from softshape_jax.evaluation import _evaluate, evaluate, evaluate_to_folder, table_markdown
from softshape_jax.reconstruction import ReconstructConfig

KEYS = {"E1_mean", "E1_std", "E1_max", "E2_mean", "E2_std", "E2_max"}


@pytest.fixture(scope="module")
def folder(simulated_rig):
    """The shared 5 x 5 simulated rig (seed 11): read only, the refusal tests copy what they change."""
    return simulated_rig(5, 11)


@pytest.fixture(scope="module")
def evaluated(folder, tmp_path_factory):
    out = tmp_path_factory.mktemp("evaluation") / "out"
    evaluation, written = evaluate_to_folder(folder, ["pwc1", "pwc2", "poly2"], out,
                                             truth_path=folder / "truth.json")
    return folder, evaluation, written


@pytest.mark.slow  # ``evaluated`` calibrates and solves three bases: ~5 min on two busy cores
def test_table_json_has_every_basis_with_both_regions(evaluated):
    _, _, out = evaluated
    rows = json.loads((out / "table.json").read_text())["rows"]
    assert [row["basis"] for row in rows] == ["pwc1", "pwc2", "poly2"]
    assert [row["parameters"] for row in rows] == [2, 4, 6]
    for row in rows:
        assert set(row["all"]) == KEYS and set(row["region_a"]) == KEYS
        assert row["region_a"]["E1_max"] <= row["all"]["E1_max"]


@pytest.mark.slow
def test_tracker_errors_agree_with_truth_errors_within_tracker_noise(evaluated):
    _, evaluation, _ = evaluated
    for row in evaluation.rows:
        # The simulated tracker has 1 mm / 0.5 deg noise; calibration adds a little more.
        assert abs(row["all"]["E1_mean"] - row["truth_all"]["E1_mean"]) < 1.5
        assert abs(row["all"]["E2_mean"] - row["truth_all"]["E2_mean"]) < 1.5


@pytest.mark.slow
def test_region_a_is_the_more_bent_half(evaluated):
    _, evaluation, _ = evaluated
    assert evaluation.region_a.sum() == evaluation.region_a.size // 2


@pytest.mark.slow
def test_markdown_bolds_the_best_row(evaluated):
    _, evaluation, out = evaluated
    best = min(evaluation.rows, key=lambda row: row["all"]["E1_mean"])["basis"]
    text = (out / "table.md").read_text()
    assert text == table_markdown(evaluation.rows)
    bold_rows = [line for line in text.splitlines() if "**" in line]
    assert len(bold_rows) == 1 and bold_rows[0].startswith(f"| {best} |")


@pytest.mark.slow
def test_figures_are_written_as_png(evaluated):
    _, _, out = evaluated
    names = sorted(p.name for p in out.glob("*.png"))
    assert names == ["error_map_poly2.png", "error_map_pwc1.png", "error_map_pwc2.png", "shapes_3d.png"]
    for path in out.glob("*.png"):
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def _copy_with(folder, tmp_path, change):
    doc = json.loads((folder / "dataset.json").read_text())
    change(doc)
    target = tmp_path / "variant"
    target.mkdir()
    (target / "dataset.json").write_text(json.dumps(doc))
    (target / "calib_results.txt").write_text((folder / "calib_results.txt").read_text())
    return target


def test_refuses_a_dataset_without_tracker_data(folder, tmp_path, capsys):
    def drop_tracker(doc):
        for frame in doc["frames"]:
            frame.pop("tracker")

    variant = _copy_with(folder, tmp_path, drop_tracker)
    assert main(["evaluate", str(variant), "--out", str(tmp_path / "o")]) == 2
    assert "no frame has tracker data" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_refuses_an_unknown_basis_and_a_two_frame_dataset(folder, tmp_path):
    with pytest.raises(InputError, match="unknown basis 'spline9'"):
        evaluate_to_folder(folder, ["pwc2", "spline9"], tmp_path / "o1")

    def keep_two(doc):
        doc["frames"] = doc["frames"][:2]

    with pytest.raises(InputError, match="at least 3 frames"):
        evaluate_to_folder(_copy_with(folder, tmp_path, keep_two), ["pwc2"], tmp_path / "o2")
    assert not (tmp_path / "o1").exists() and not (tmp_path / "o2").exists()


def _stop(seen: dict, name: str):
    def recording(dataset, basis, config, **settings):
        seen[name] = config
        raise InputError("stopped by the test")
    return recording


def test_calibration_and_every_basis_reconstruct_with_the_given_config(folder, monkeypatch, tmp_path):
    config = ReconstructConfig(integrator="poe", steps=7, loss="huber", loss_scale=2.0, max_iterations=9)
    seen = {}
    monkeypatch.setattr(_evaluate, "calibrate", _stop(seen, "calibrate"))
    with pytest.raises(InputError, match="stopped"):
        evaluate_to_folder(folder, ["pwc1"], tmp_path / "o", config=config)
    truth = json.loads((folder / "truth.json").read_text())
    calibration = Calibration(*(np.asarray(truth[k]) for k in ("base_pose",)), 0.0,
                              np.asarray(truth["X_mag_cam"]), np.asarray(truth["X_tip_sen"]), 0.0)
    monkeypatch.setattr(_evaluate, "reconstruct", _stop(seen, "reconstruct"))
    with pytest.raises(InputError, match="stopped"):
        evaluate(load_dataset(folder), calibration, ["pwc1"], config=config)
    assert seen == {"calibrate": config, "reconstruct": config}
    assert not (tmp_path / "o").exists()


def test_a_contour_cost_without_images_is_refused_before_any_work(folder, tmp_path, monkeypatch):
    monkeypatch.setattr(_evaluate, "calibrate", _stop({}, "calibrate"))  # reaching it would be work
    with pytest.raises(InputError, match="cost contour fits the arm's outline, and no frame has an image"):
        evaluate_to_folder(folder, ["pwc1"], tmp_path / "o", config=ReconstructConfig(cost="contour"))
    assert not (tmp_path / "o").exists()


def test_markdown_says_how_many_frames_converged_per_basis():
    summary = dict.fromkeys(KEYS, 1.0)
    rows = [{"basis": name, "order": "0", "segments": "2", "parameters": 4, "frames": 9, "converged": converged,
             "all": summary, "region_a": summary} for name, converged in (("pwc2", 9), ("poly3", 6))]
    lines = table_markdown(rows).splitlines()
    columns = [cell.strip() for cell in lines[0].strip("|").split("|")]
    where = columns.index("converged / scored")
    assert [line.strip("|").split("|")[where].strip().strip("*") for line in lines[2:]] == ["9 / 9", "6 / 9"]
    assert all(line.count("|") == len(columns) + 1 for line in lines)
