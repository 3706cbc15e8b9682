"""The simulated BR2 rig: a valid dataset, truth kept apart, a consistent tracker, rendered images."""

import json

import cv2
import numpy as np
import pytest

from softshape_jax import InputError, load_dataset
from softshape_jax.calibration import tracker_poses
from softshape_jax.simulation import RigConfig


@pytest.fixture(scope="module")
def rig(simulated_rig):
    folder = simulated_rig(3, 5, images=True, pixel_noise=0.5)
    return folder, load_dataset(folder), json.loads((folder / "truth.json").read_text())


def test_dataset_is_valid_and_the_truth_is_a_separate_file(rig):
    folder, dataset, truth = rig
    assert dataset.num_frames == 9 and dataset.num_markers == 7
    assert "truth" not in (folder / "dataset.json").read_text()
    assert [f["id"] for f in truth["frames"]] == list(dataset.frame_ids)
    np.testing.assert_allclose(dataset.inputs["bend_psi"], np.repeat([0.0, 12.5, 25.0], 3))
    np.testing.assert_allclose(dataset.inputs["twist_psi"], np.tile([0.0, 10.0, 20.0], 3))


def test_edge_noise_has_the_configured_size(rig):
    from softshape_jax.model import silhouette

    _, dataset, truth = rig
    poses = np.asarray([f["marker_poses"] for f in truth["frames"]])
    clean = np.asarray(dataset.camera.project(silhouette(poses, dataset.arm.radius_mm)))
    residual = (dataset.observations - clean)[dataset.observed]
    assert 0.35 < residual.std() < 0.65


def test_tracker_readings_map_to_the_true_tip(rig):
    _, dataset, truth = rig
    tips = np.asarray(truth["X_mag_cam"]) @ tracker_poses(dataset) @ np.asarray(truth["X_tip_sen"])
    true_tips = np.asarray([f["tip_pose"] for f in truth["frames"]])
    assert np.linalg.norm(tips[:, :3, 3] - true_tips[:, :3, 3], axis=1).max() < 4.0  # ~1 mm noise


def test_images_show_white_bands_at_the_marker_edges(rig):
    _, dataset, _ = rig
    assert all(path is not None and path.suffix == ".jpg" for path in dataset.images)
    band_levels = []
    for k in range(dataset.num_frames):
        image = cv2.imread(str(dataset.images[k]), cv2.IMREAD_GRAYSCALE)
        assert image.shape == (960, 1280)
        for m in range(1, dataset.num_markers - 1):
            if dataset.observed[k, m].all():
                centre = dataset.observations[k, m].mean(axis=0)  # middle of the band's centre line
                u, v = np.round(centre).astype(int)
                band_levels.append(int(image[v, u]))
        assert np.median(image) < 70  # dark background
    # White bands (235) over a grey tube (~110): foreshortened far bands blur towards the tube's grey.
    assert np.median(band_levels) > 200 and min(band_levels) > 125, band_levels


def test_images_do_not_change_the_edges_or_the_readings(rig, simulated_rig):
    """The images' noise is drawn from a stream of its own: a seed gives the same data with or without them."""
    folder, dataset, _ = rig
    plain = load_dataset(simulated_rig(3, 5, images=False, pixel_noise=0.5))
    np.testing.assert_array_equal(plain.observations, dataset.observations)
    np.testing.assert_array_equal(plain.observed, dataset.observed)
    np.testing.assert_array_equal(plain.tracker_position_mm, dataset.tracker_position_mm)
    np.testing.assert_array_equal(plain.tracker_quaternion_wxyz, dataset.tracker_quaternion_wxyz)


@pytest.mark.parametrize("field, value", [("pixel_noise", -1.0), ("dropout", 1.0), ("grid", 0), ("markers", 1)])
def test_rig_config_refuses_values_out_of_range(field, value):
    with pytest.raises(InputError, match=field):
        RigConfig(**{field: value})
