"""Several cameras (dataset-format.md, "Several cameras"): reading and writing the form, the rig's residual, the
batched reconstruction over every view, the per-camera calibration and the simulated rig."""

from __future__ import annotations

import copy
import json
import shutil
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from softshape_jax import InputError
from softshape_jax.camera import Rig, rig_from_base_poses
from softshape_jax.io import DATASET_FORMAT, load_dataset, save_dataset
from softshape_jax.model import basis, edge_pixels, make_model, num_views, poses_single
from softshape_jax.reconstruction import ReconstructConfig, Tracker, make_problem, objective_residual, reconstruct

PINHOLE = {"model": "pinhole", "K": [[800.0, 0.0, 320.0], [0.0, 800.0, 240.0], [0.0, 0.0, 1.0]], "dist": [],
           "width": 640, "height": 480}
FRONT = [[0.0, 1.0, 0.0, 3.0], [0.0, 0.0, 1.0, 40.0], [1.0, 0.0, 0.0, 18.0], [0.0, 0.0, 0.0, 1.0]]
BACK = [[0.0, -1.0, 0.0, 3.0], [0.0, 0.0, -1.0, -40.0], [1.0, 0.0, 0.0, 18.0], [0.0, 0.0, 0.0, 1.0]]


def _document() -> dict:
    """Two pinhole cameras; frame "a" seen by both, "b" by the front camera only (with an image)."""
    edges = {"left_px": [[10.0, 20.0], [11.0, 21.0], None], "right_px": [[30.0, 40.0], [31.0, 41.0], [32.0, 42.0]]}
    return {
        "format": DATASET_FORMAT,
        "arm": {"length_mm": 200.0, "radius_mm": 10.0, "strains": ["twist", "bend_y", "bend_z"]},
        "cameras": [{"id": "front", **copy.deepcopy(PINHOLE), "base_pose": copy.deepcopy(FRONT)},
                    {"id": "back", **copy.deepcopy(PINHOLE), "base_pose": None}],
        "markers_s_mm": [0.0, 100.0, 200.0],
        "frames": [{"id": "a", "views": {"front": copy.deepcopy(edges), "back": copy.deepcopy(edges)},
                    "inputs": {"bend_psi": 1.0}},
                   {"id": "b", "views": {"front": {**copy.deepcopy(edges), "image": "images/b.png"}}}],
    }


def _write(folder: Path, doc: dict) -> Path:
    (folder / "images").mkdir(parents=True, exist_ok=True)
    (folder / "images" / "b.png").write_bytes(b"not read here")
    (folder / "dataset.json").write_text(json.dumps(doc))
    return folder


def test_the_several_camera_form_reads_every_view(tmp_path):
    dataset = load_dataset(_write(tmp_path, _document()))
    assert dataset.camera_ids == ("front", "back")
    np.testing.assert_array_equal(dataset.base_pose, FRONT)
    assert dataset.more_views[0].base_pose is None
    assert dataset.observed[0].tolist() == [[True, True], [True, True], [False, True]]
    assert not dataset.more_views[0].observed[1].any()  # frame "b": the back camera saw nothing
    assert dataset.images[1].name == "b.png" and dataset.more_views[0].images == (None, None)
    back = dataset.view("back")
    assert back.camera_id is None and back.base_pose is None and back.raw["camera"]["model"] == "pinhole"
    np.testing.assert_array_equal(back.observations, dataset.more_views[0].observations)


@pytest.mark.parametrize(("change", "key", "words"), [
    (lambda d: d["cameras"][1].update(id="front"), "cameras[1].id", "already the id"),
    (lambda d: d["cameras"][1].update(id=""), "cameras[1].id", "non-empty string"),
    (lambda d: d["frames"][0]["views"].update(side={}), "views.side", "no camera has the id 'side'"),
    (lambda d: d.update(camera=copy.deepcopy(PINHOLE)), "camera", "never both"),
    (lambda d: d.update(base_pose=FRONT), "base_pose", "never both"),
    (lambda d: d["frames"][0].update(left_px=[None] * 3), "left_px", "goes into its views"),
    (lambda d: d["cameras"][1].update(base_pose=[[1.0]]), "cameras[1].base_pose", "4x4"),
    (lambda d: d["cameras"][0].pop("K"), "cameras[0].K", "missing"),
    (lambda d: d["frames"][1]["views"]["front"].update(right_px=[None]), "views.front.right_px", "3 entries"),
    (lambda d: d["frames"][1].update(views={}), "views", "no view of this frame"),
    (lambda d: d["frames"][0]["views"]["back"]["left_px"].__setitem__(0, [1e6, 0.0]), "views.back.left_px[0]",
     "outside"),
    (lambda d: d.update(cameras=[]), "cameras", "non-empty list"),
])
def test_a_malformed_several_camera_dataset_is_refused_naming_the_key(tmp_path, change, key, words):
    doc = _document()
    change(doc)
    with pytest.raises(InputError) as refusal:
        load_dataset(_write(tmp_path, doc))
    assert refusal.value.key == key and words in str(refusal.value)


def test_views_in_a_one_camera_dataset_are_refused(tmp_path):
    doc = _document()
    doc["camera"], doc["base_pose"] = doc.pop("cameras")[0], FRONT
    with pytest.raises(InputError, match="several-camera form") as refusal:
        load_dataset(_write(tmp_path, doc))
    assert refusal.value.key == "views"


def test_save_dataset_writes_the_several_camera_form_back(tmp_path):
    dataset = load_dataset(_write(tmp_path / "source", _document())).with_base_pose(BACK, "back")
    again = load_dataset(save_dataset(dataset, tmp_path / "copy"))
    assert again.camera_ids == dataset.camera_ids
    np.testing.assert_array_equal(again.more_views[0].base_pose, BACK)
    for a, b in zip(dataset.views, again.views, strict=True):
        np.testing.assert_array_equal(a.observations, b.observations)
        np.testing.assert_array_equal(a.observed, b.observed)
    assert again.images[1].read_bytes() == b"not read here"
    assert "back" not in json.loads((tmp_path / "copy" / "dataset.json").read_text())["frames"][1]["views"]
    with pytest.raises(InputError, match="no camera has the id 'side'"):
        dataset.with_base_pose(BACK, "side")


def test_reconstruct_refuses_a_camera_without_base_pose(tmp_path):
    with pytest.raises(InputError, match="camera 'back' has no base_pose"):
        reconstruct(load_dataset(_write(tmp_path, _document())), "pwc1")


@pytest.fixture(scope="module")
def two_cameras(simulated_rig):
    return load_dataset(simulated_rig(3, 5, cameras=2, pixel_noise=0.0))


def test_the_rigs_residual_is_every_cameras_own(two_cameras):
    """The rig's objective: each camera's edge residuals (its own silhouette through its own model and base pose)
    in turn, then the strain prior once."""
    dataset, chosen = two_cameras, "poly2"
    problem, frames = make_problem(dataset, chosen, ReconstructConfig())
    assert num_views(problem.model) == 2 and frames.pixels.shape[1:] == (2 * dataset.num_markers, 2, 2)
    a = jnp.linspace(-0.004, 0.006, problem.model.basis.num_coefficients)
    frame = jax.tree_util.tree_map(lambda x: jnp.asarray(x[4]), frames)
    rig = objective_residual(a, (problem.model, problem.prior, frame))
    pieces = []
    for view in dataset.views:
        one = dataset.view(view.id)
        p1, f1 = make_problem(one, chosen, ReconstructConfig())
        pieces.append(objective_residual(a, (p1.model, p1.prior, jax.tree_util.tree_map(lambda x: x[4], f1))))
    markers = 4 * dataset.num_markers
    np.testing.assert_allclose(rig, np.concatenate([pieces[0][:markers], pieces[1][:markers], pieces[0][markers:]]),
                               atol=1e-9)


def test_edge_pixels_of_a_rig_move_with_its_transforms(two_cameras):
    """Differentiable in where a camera sits: the derivative of the pixels in the second camera's transform
    matches central differences (what the joint calibration relies on)."""
    dataset = two_cameras
    model = make_model(dataset.arm, basis("pwc2", dataset.arm),
                       rig_from_base_poses([v.camera for v in dataset.views], [v.base_pose for v in dataset.views]),
                       dataset.markers_s_mm)
    poses = poses_single(model, jnp.array([0.001, 0.004, -0.002, 0.0, 0.003, 0.001]), jnp.asarray(dataset.base_pose))

    def pixels(shift):
        moved = model.camera.from_first.at[1, :3, 3].add(shift)
        return edge_pixels(type(model)(model.arm, model.basis, Rig(model.camera.cameras, moved), model.grid,
                                       model.integrator), poses)

    jac = jax.jacfwd(pixels)(jnp.zeros(3))
    step = 1e-4
    numeric = np.stack([(pixels(jnp.eye(3)[i] * step) - pixels(-jnp.eye(3)[i] * step)) / (2 * step)
                        for i in range(3)], axis=-1)
    np.testing.assert_allclose(jac, numeric, rtol=1e-6, atol=1e-6)
    assert np.all(np.asarray(jac)[: dataset.num_markers] == 0.0)  # the first camera does not move


def test_a_camera_that_sees_nothing_costs_nothing(two_cameras, tmp_path):
    """Frames the second camera did not see reconstruct exactly as from the first camera alone."""
    doc = json.loads((two_cameras.path / "dataset.json").read_text())
    for frame in doc["frames"]:
        frame["views"].pop("cam1")
    folder = tmp_path / "front_only"
    shutil.copytree(two_cameras.path, folder)
    (folder / "dataset.json").write_text(json.dumps(doc))
    blind = reconstruct(load_dataset(folder), "pwc2")
    alone = reconstruct(two_cameras.view("cam0"), "pwc2")
    np.testing.assert_allclose(blind.cost, alone.cost, rtol=1e-9)
    np.testing.assert_allclose(blind.tip_pose, alone.tip_pose, atol=1e-7)


def test_two_views_reconstruct_noise_free_frames_exactly(two_cameras):
    """Noise-free edges from both cameras: the fit is exact where the truth lies in the basis' reach (small
    residual), and the results are in the first camera's frame."""
    truth = json.loads((two_cameras.path / "truth.json").read_text())
    result = reconstruct(two_cameras, "poly3")
    tips = np.array([frame["tip_pose"] for frame in truth["frames"]])[:, :3, 3]
    error = np.linalg.norm(np.asarray(result.tip_pose)[:, :3, 3] - tips, axis=1)
    assert np.all(np.asarray(result.converged))
    assert np.all(np.asarray(result.rms_px) < 1.0) and error.mean() < 2.0, (result.rms_px, error)


def test_the_simulated_rig_places_its_cameras_around_the_base(two_cameras):
    truth = json.loads((two_cameras.path / "truth.json").read_text())
    poses = {k: np.array(v) for k, v in truth["base_poses"].items()}
    np.testing.assert_allclose(poses["cam0"], two_cameras.base_pose)
    np.testing.assert_allclose(poses["cam1"], two_cameras.more_views[0].base_pose)
    centre = [np.linalg.inv(pose)[:3, 3] for pose in poses.values()]  # each camera's centre, base frame
    assert abs(centre[0][0] - centre[1][0]) < 1e-9  # same height along the tangent
    np.testing.assert_allclose(centre[0][1:], -centre[1][1:], atol=1e-9)  # opposite sides of the base
    assert two_cameras.arm.strains == ("twist", "bend_y", "bend_z")
    directions = {frame["inputs"]["bend_direction_deg"] for frame in two_cameras.raw["frames"]}
    assert directions == {0.0, 120.0, 240.0}


@pytest.mark.slow
def test_calibration_places_a_second_camera(simulated_rig):
    dataset = load_dataset(simulated_rig(3, 5, cameras=2, pixel_noise=0.5))
    truth = json.loads((dataset.path / "truth.json").read_text())
    from softshape_jax.calibration import calibrate

    found = calibrate(dataset.with_base_pose(None, "cam1"), "pwc2")
    assert found.base_pose_estimated
    true_back = np.array(truth["base_poses"]["cam1"])
    back = found.camera_poses["cam1"]
    angle = np.degrees(np.arccos(np.clip((np.trace(back[:3, :3].T @ true_back[:3, :3]) - 1) / 2, -1, 1)))
    assert np.linalg.norm(back[:3, 3] - true_back[:3, 3]) < 1.0 and angle < 1.0
    np.testing.assert_array_equal(found.camera_poses["cam0"], dataset.base_pose)
    assert set(found.to_json()["camera_poses"]) == {"cam0", "cam1"}


def test_views_with_images_alone_are_extracted_camera_by_camera(simulated_rig, tmp_path):
    """Every view of a frame that gives only an image gets its edges from it, the report under its view. (Bent
    at most halfway: an arm curled back over a camera hides its own base from it, which the simulator's edges
    do not model.)"""
    source = simulated_rig(2, 3, cameras=2, pixel_noise=0.0, images=True, bend_psi=(0.0, 12.0))
    folder = tmp_path / "images_only"
    shutil.copytree(source, folder)
    doc = json.loads((folder / "dataset.json").read_text())
    for frame in doc["frames"]:
        for view in frame["views"].values():
            view.pop("left_px"), view.pop("right_px")
    (folder / "dataset.json").write_text(json.dumps(doc))
    from softshape_jax.extraction import extract

    images_only = load_dataset(folder)
    extraction = extract(images_only)
    given = load_dataset(source)
    for found, true in zip(extraction.dataset.views, given.views, strict=True):
        alone = extract(images_only.view(found.id)).dataset  # the view as a one-camera dataset
        np.testing.assert_array_equal(found.observed, alone.observed)
        np.testing.assert_array_equal(found.observations, alone.observations)
        both = found.observed & true.observed
        assert both.sum() >= 0.6 * true.observed.sum() and not (found.observed & ~true.observed).any()
        error = np.linalg.norm(found.observations - true.observations, axis=-1)[both]
        assert np.median(error) < 1.0, error  # (the rig's quality is the extraction tests' business)
    report = extraction.dataset.raw["frames"][0]["views"]["cam1"]["extraction"]
    assert report["status"] == "ok" and report["markers_found"] > 0
    again = load_dataset(save_dataset(extraction.dataset, tmp_path / "extracted", files="reference"))
    np.testing.assert_allclose(again.more_views[0].observations, extraction.dataset.more_views[0].observations,
                               atol=1e-9)


def test_the_tracker_follows_every_camera(two_cameras):
    """A warm-started Tracker over both views lands where the batch reconstruction does; it takes (V, M, 2, 2)."""
    batch = reconstruct(two_cameras, "pwc2")
    tracker = Tracker(two_cameras, "pwc2")
    pixels = np.stack([np.where(view.observed[..., None], view.observations, np.nan) for view in two_cameras.views],
                      axis=1)  # (F, V, M, 2, 2)
    tips = np.stack([np.asarray(tracker.step(frame).tip_pose) for frame in pixels])
    np.testing.assert_allclose(tips[:, :3, 3], np.asarray(batch.tip_pose)[:, :3, 3], atol=1e-3)
    with pytest.raises(ValueError, match=r"\(2, 7, 2, 2\) \(\[camera, marker"):
        tracker.step(pixels[0, 0])


@pytest.mark.slow
def test_the_command_line_calibrates_and_reconstructs_a_two_camera_rig(tmp_path):
    """simulate --cameras 2, calibrate the second camera from scratch, reconstruct from the calibrated copy:
    the results are in the first camera's frame, and an unknown camera in a view is one line, status 2."""
    import contextlib
    import io as text_io

    from softshape_jax import cli

    def run(*argv):
        out, err = text_io.StringIO(), text_io.StringIO()
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            code = cli.main([str(a) for a in argv])
        return code, out.getvalue(), err.getvalue()

    assert run("simulate", tmp_path / "rig", "--grid", "3", "--cameras", "2", "--seed", "4")[0] == 0
    doc = json.loads((tmp_path / "rig" / "dataset.json").read_text())
    truth = json.loads((tmp_path / "rig" / "truth.json").read_text())
    doc["cameras"][1]["base_pose"] = None
    (tmp_path / "rig" / "dataset.json").write_text(json.dumps(doc))
    code, out, err = run("calibrate", tmp_path / "rig", "--out", tmp_path / "calibrated", "--basis", "pwc2")
    assert code == 0, err
    calibration = json.loads((tmp_path / "calibrated" / "calibration.json").read_text())
    placed = np.array(calibration["camera_poses"]["cam1"])
    assert np.linalg.norm(placed[:3, 3] - np.array(truth["base_poses"]["cam1"])[:3, 3]) < 1.0
    assert load_dataset(tmp_path / "calibrated").camera_ids == ("cam0", "cam1")
    code, out, err = run("reconstruct", tmp_path / "calibrated", "--basis", "poly2", "--out", tmp_path / "r.json")
    assert code == 0, err
    results = json.loads((tmp_path / "r.json").read_text())
    tips = np.array([frame["tip_pose"] for frame in results["frames"]])[:, :3, 3]
    true_tips = np.array([frame["tip_pose"] for frame in truth["frames"]])[:, :3, 3]
    assert np.mean(np.linalg.norm(tips - true_tips, axis=1)) < 3.0
    doc["frames"][0]["views"]["side"] = doc["frames"][0]["views"].pop("cam1")
    (tmp_path / "rig" / "dataset.json").write_text(json.dumps(doc))
    code, out, err = run("reconstruct", tmp_path / "rig", "--out", tmp_path / "bad.json")
    assert code == 2 and "no camera has the id 'side'" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "bad.json").exists()
