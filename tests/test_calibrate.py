"""Calibration of the base pose and the tracker transforms on a simulated BR2 rig with known truth."""

import json

import numpy as np
import pytest

from softshape_jax import InputError, load_dataset
from softshape_jax.calibration import _calibrate, calibrate, calibrate_base_pose, calibrate_tracker
from softshape_jax.cli import main
from softshape_jax.reconstruction import ReconstructConfig


def _errors(estimate, truth):
    """Rotation error (degrees) and translation error (mm) between two poses."""
    relative = np.asarray(estimate)[:3, :3].T @ np.asarray(truth)[:3, :3]
    angle = np.degrees(np.arccos(np.clip((np.trace(relative) - 1.0) / 2.0, -1.0, 1.0)))
    return angle, np.linalg.norm(np.asarray(estimate)[:3, 3] - np.asarray(truth)[:3, 3])


@pytest.fixture(scope="module")
def data(simulated_rig):
    """The shared 6 x 6 simulated rig (seed 3), its dataset without a base pose and its truth."""
    folder = simulated_rig(6, 3)
    truth = json.loads((folder / "truth.json").read_text())
    dataset = load_dataset(folder).with_base_pose(None)
    return folder, dataset, truth


@pytest.fixture(scope="module")
def rig(data):
    _, dataset, _ = data
    return (*data, calibrate(dataset))


@pytest.mark.slow  # the first user of ``rig``: ``calibrate`` on 36 frames
def test_base_pose_is_recovered_from_the_frames(rig):
    _, _, truth, found = rig
    angle, distance = _errors(found.base_pose, truth["base_pose"])
    assert angle < 1.5 and distance < 2.0, (angle, distance)
    assert found.base_rms_px < 2.0  # 1 px noise per coordinate
    assert found.base_pose_estimated is True and found.to_json()["base_pose_estimated"] is True


@pytest.mark.slow
def test_tracker_transforms_are_recovered(rig):
    _, _, truth, found = rig
    angle, distance = _errors(found.X_mag_cam, truth["X_mag_cam"])
    assert angle < 1.0 and distance < 2.0, (angle, distance)
    sensor = np.asarray(found.X_tip_sen)
    # The translation is seen in the tip edges; the roll about the tip axis only through the twist estimate,
    # which only the strongly bent frames pin: 3.1 deg on these 36 frames, within 0.7 deg on 10x10 sets.
    roll, distance = _errors(sensor, truth["X_tip_sen"])
    assert roll < 4.5 and distance < 2.0, (roll, distance)
    np.testing.assert_allclose(sensor[0, :3], [1.0, 0.0, 0.0], atol=1e-12)  # rotation about body x only


@pytest.mark.slow
def test_seed_experiment_calibration_on_a_10x10_set(rig_10x10):
    """The acceptance set: 100 frames, 1 px noise. Measured on seeds 0 / 1 / 2: X_mag_cam 0.12 / 0.21 /
    0.17 deg and 0.6-1.1 mm, X_tip_sen 0.49 / 0.38 / 0.19 deg and 0.2-0.5 mm, base pose 0.06 / 1.90 / 0.85 deg
    (roll about the base tangent, see ``_joint_fit``) and 0.05 mm. The set is the shared ``rig_10x10``
    (``RigConfig(grid=10, seed=0)``, also solved by the reconstruction tests)."""
    folder = rig_10x10
    truth = json.loads((folder / "truth.json").read_text())
    found = calibrate(load_dataset(folder).with_base_pose(None))
    for name in ("X_mag_cam", "X_tip_sen", "base_pose"):
        angle, distance = _errors(getattr(found, name), truth[name])
        assert angle < 1.0 and distance < 2.0, (name, angle, distance)


def test_base_pose_fit_refuses_too_few_frames(data):
    _, dataset, _ = data
    two = type(dataset)(**{**dataset.__dict__, "frame_ids": dataset.frame_ids[:2],
                           "observations": dataset.observations[:2], "observed": dataset.observed[:2]})
    with pytest.raises(InputError, match="at least 3 frames") as refusal:
        calibrate_base_pose(two)
    assert refusal.value.file == str(dataset.path / "dataset.json")  # the refusal names the file


def test_tracker_fit_refuses_a_dataset_without_tracker_data(data):
    _, dataset, truth = data
    silent = type(dataset)(**{**dataset.__dict__, "has_tracker": np.zeros_like(dataset.has_tracker)})
    with pytest.raises(InputError, match="no frame has tracker data"):
        calibrate_tracker(silent, np.asarray(truth["base_pose"]))


@pytest.mark.slow
def test_cli_writes_the_calibrated_copy_and_calibration_json(data, tmp_path, capsys):
    folder, _, _ = data
    doc = json.loads((folder / "dataset.json").read_text())
    doc["base_pose"] = None
    source = tmp_path / "uncalibrated"
    source.mkdir()
    (source / "dataset.json").write_text(json.dumps(doc))
    (source / "calib_results.txt").write_text((folder / "calib_results.txt").read_text())
    out = tmp_path / "calibrated"
    assert main(["calibrate", str(source), "--out", str(out), "--basis", "pwc3"]) == 0
    written = json.loads((out / "calibration.json").read_text())
    assert set(written) >= {"base_pose", "X_mag_cam", "X_tip_sen", "base_rms_px", "tracker_rms_px"}
    assert written["base_pose_estimated"] is True
    assert load_dataset(out).base_pose is not None
    assert "calibrated 36 frames" in capsys.readouterr().out


def test_a_known_base_pose_is_kept_and_calibration_json_says_so(data):
    folder, _, _ = data
    dataset = load_dataset(folder)
    silent = type(dataset)(**{**dataset.__dict__, "has_tracker": np.zeros_like(dataset.has_tracker)})
    found = calibrate(silent, "pwc1")
    np.testing.assert_array_equal(found.base_pose, dataset.base_pose)
    assert found.base_pose_estimated is False and found.to_json()["base_pose_estimated"] is False
    assert found.X_mag_cam is None and 0.0 < found.base_rms_px < float("inf")


@pytest.mark.parametrize("known_base_pose", [True, False])
def test_calibration_reconstructs_with_the_given_config(data, monkeypatch, known_base_pose):
    folder, uncalibrated, _ = data
    seen = []

    def recording(dataset, basis, config, **settings):
        seen.append(config)
        raise InputError("stopped by the test")

    monkeypatch.setattr(_calibrate, "reconstruct", recording)
    config = ReconstructConfig(integrator="poe", steps=7, loss="huber", loss_scale=2.0, max_iterations=9)
    with pytest.raises(InputError, match="stopped"):
        calibrate(load_dataset(folder) if known_base_pose else uncalibrated, "pwc1", config)
    assert seen == [config]


def test_a_contour_cost_without_images_is_refused(data):
    _, dataset, _ = data
    with pytest.raises(InputError, match="cost markers[+]contour fits the arm's outline, and no frame has an image"):
        calibrate(dataset, "pwc1", ReconstructConfig(cost="markers+contour"))
