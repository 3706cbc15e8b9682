"""``softshape evaluate``: Table II against the tracker, region A, figures, and its refusals."""

import json

import pytest

from softshape_jax import InputError
from softshape_jax.cli import main
from softshape_jax.evaluation import evaluate_to_folder, table_markdown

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
