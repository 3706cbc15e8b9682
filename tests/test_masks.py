"""Marker-free reconstruction from masks (``cost="centreline"``, and ``"contour"`` in two views), checked against
an independent renderer (``tests/tube_rig.py``: closed-form arcs, OpenCV's projection, its own rasterisers),
closed forms and OpenCV."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys

import cv2
import jax.numpy as jnp
import numpy as np
import pytest
import tube_rig

import softshape_jax as ss
from softshape_jax.camera import pinhole_from_opencv, rig_from_base_poses
from softshape_jax.extraction import centre_line, largest_or_nearest_region
from softshape_jax.io import InputError
from softshape_jax.reconstruction import Tracker, transported_strains, triangulated
from softshape_jax.solve import Status

KNOTS = "pwc:75,130"


@pytest.fixture(scope="module")
def line_set(tmp_path_factory):
    """Six two-view frames of the independent renderer's thin tube, drawn as 40 px strokes."""
    return tube_rig.write_tube_dataset(tmp_path_factory.mktemp("line"), 6, kind="centreline", seed=3)


@pytest.fixture(scope="module")
def silhouette_set(tmp_path_factory):
    """Four two-view frames of the same tube as ray-cast silhouettes (flat tip)."""
    return tube_rig.write_tube_dataset(tmp_path_factory.mktemp("silhouette"), 4, kind="silhouette", seed=5,
                                       cap="flat")


def backbone_errors(result, folder) -> np.ndarray:
    """Per frame, the backbone's distance from the truth at the truth's arc lengths ``(F, S)`` (mm)."""
    frames = json.loads((folder / "truth.json").read_text())["frames"]
    s = np.asarray(frames[0]["backbone_s_mm"])
    fitted = np.asarray(result.poses(s))[..., :3, 3]
    return np.linalg.norm(fitted - np.asarray([f["backbone_mm"] for f in frames]), axis=-1)


def test_centre_line_of_a_stroke_lies_on_it_from_the_base():
    """A 40 px stroke along a circle's arc: the centre line stays within 2 px of the circle (mean under 1 px),
    runs from the end nearer the base's pixel, and reaches both ends to within a few pixels."""
    angle = np.linspace(0.0, 1.5 * np.pi, 400)
    arc = np.stack([1250 + 800 * np.cos(angle), 1250 + 800 * np.sin(angle)], axis=1)
    mask = np.zeros((2500, 2500), np.uint8)
    cv2.polylines(mask, [np.round(arc * 16).astype(np.int32)], False, 255, 40, cv2.LINE_8, 4)
    for base, tip in ((arc[0], arc[-1]), (arc[-1], arc[0])):
        line = centre_line(largest_or_nearest_region(mask, base, 200), base)
        off = np.abs(np.linalg.norm(line.points - 1250, axis=1) - 800)
        assert off.mean() < 1.0 and off.max() < 2.0
        assert np.linalg.norm(line.points[0] - base) < 5.0
        assert np.linalg.norm(line.points[-1] - tip) < 5.0
        assert line.end_points == 2 and not line.on_border.any()
        assert 37.0 < line.width_px < 42.0


def test_triangulation_recovers_points_seen_by_two_opencv_cameras():
    """Pixels from ``cv2.projectPoints`` in two distorted pinhole cameras triangulate back to the 3-D points."""
    cameras = tube_rig.two_cameras()
    points = tube_rig.backbone(np.array([[0, 0.01, 0], [0, -0.02, 0.005], [0, 0.03, 0.01]]),
                               np.linspace(0.0, 190.0, 60))[:, :3, 3]
    pixels, models = [], []
    for camera in cameras:
        in_camera = points @ camera.base_pose[:3, :3].T + camera.base_pose[:3, 3]
        pixels.append(tube_rig.project(in_camera, camera.K, camera.dist))
        models.append(pinhole_from_opencv(camera.K, camera.dist, *camera.size))
    rig = rig_from_base_poses(models, [c.base_pose for c in cameras])
    found = triangulated(rig, pixels[0], pixels[1])
    first = points @ cameras[0].base_pose[:3, :3].T + cameras[0].base_pose[:3, 3]
    assert np.abs(found - first).max() < 1e-6


def test_transported_strains_of_an_arc_are_its_curvature():
    """A constant-curvature arc (closed form) read back by parallel transport: its curvature, in the body frame."""
    kappa = np.array([0.0, 0.012, -0.007])
    base = np.eye(4)
    base[:3, 3] = [5.0, -3.0, 200.0]
    points = tube_rig.backbone(np.tile(kappa, (3, 1)), np.linspace(0.0, 190.0, 400), base)[:, :3, 3]
    _, strains, resampled = transported_strains(points, base, 190.0, 96)
    assert np.allclose(strains[:-2], kappa, rtol=1.5e-2, atol=1e-6)  # (the chords fall short of L)
    assert np.isfinite(resampled[:-1]).all()


def test_two_views_of_independent_strokes_within_half_a_millimetre(line_set):
    """Thick strokes (the mask's width is not the tube's): every frame reported converged is within 0.5 mm mean
    and 1 mm max of the truth along the whole backbone, and most frames are reported."""
    result = ss.reconstruct(ss.load_dataset(line_set), KNOTS, cost="centreline")
    errors = backbone_errors(result, line_set)
    good = result.converged
    assert good.sum() >= 5
    assert errors[good].mean() <= 0.5 and errors[good].max() <= 1.0


def test_two_views_of_independent_silhouettes_within_half_a_millimetre(silhouette_set):
    """Ray-cast silhouettes with the radius profile and a flat tip, fitted by their centre lines."""
    result = ss.reconstruct(ss.load_dataset(silhouette_set), KNOTS, cost="centreline")
    errors = backbone_errors(result, silhouette_set)
    assert result.converged.sum() >= 3
    assert errors[result.converged].mean() <= 0.5 and errors[result.converged].max() <= 1.0


def test_two_views_of_silhouettes_by_their_outlines_within_a_few_tenths(silhouette_set, tmp_path):
    """``contour`` in two cameras fits the projected outline (both edges, the tip's cap) to each mask's outline,
    both ways: on the independent silhouettes, and on the same masks grown by 2 px (a segmentation's bias), every
    frame is reported converged within 0.3 mm mean and 0.6 mm max of the truth."""
    grown = tmp_path / "grown"
    shutil.copytree(silhouette_set, grown)
    for path in (grown / "masks").glob("*.png"):
        mask = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        cv2.imwrite(str(path), cv2.dilate(mask, np.ones((3, 3), np.uint8), iterations=2))
    for folder in (silhouette_set, grown):
        result = ss.reconstruct(ss.load_dataset(folder), KNOTS, cost="contour")
        errors = backbone_errors(result, folder)
        assert result.converged.all(), result.status_names
        assert errors.mean() <= 0.3 and errors.max() <= 0.6


def test_an_outline_is_matched_both_ways():
    """A model outline that covers half of a detected outline leaves the other half's points unexplained (the
    data-to-model direction), and segments beside the image's border are not the arm's edge."""
    square = np.array([[0.0, 0.0], [100.0, 0.0], [100.0, 10.0], [0.0, 10.0]])
    corners = zip(square, np.roll(square, -1, 0), strict=True)
    loop = np.concatenate([np.linspace(a, b, 50, endpoint=False) for a, b in corners])
    border = loop[:, 0] >= 100.0  # (the image's right edge cuts the arm)
    curve = ss.model.outline_curve(loop, border, 300)
    points, segments = np.asarray(curve.points)[:200], np.asarray(curve.segments)[:200]
    assert curve.valid.sum() == 200 and not curve.valid[200:].any() and not curve.segments[200:].any()
    assert not (segments & (points[:, 0] >= 99.0)).any() and segments[points[:, 0] < 96.0].all()
    assert np.allclose(np.asarray(curve.points)[200:], loop[0])  # (segment 199 closes the loop)
    half = loop[loop[:, 0] <= 50.0]
    half = half[np.argsort(np.arctan2(half[:, 1] - 5.0, 50.0 - half[:, 0]))]  # (one polyline round the left)
    misfit = ss.model.curve_misfit(jnp.asarray(half), jnp.ones(len(half), bool), curve, closed=True)
    to_model = np.linalg.norm(np.asarray(misfit.data_to_model), axis=1)[np.asarray(misfit.data_counted)]
    assert np.abs(np.asarray(misfit.model_to_data)[np.asarray(misfit.model_counted)]).max() < 0.2  # (corners)
    assert np.mean(to_model > 3.0) > 0.4 and to_model.max() == pytest.approx(50.0, abs=3.0)


def test_views_of_different_frames_are_unexplained(line_set, tmp_path):
    """The second camera's masks of two frames swapped: no shape explains both views, and neither frame says
    converged."""
    folder = tmp_path / "swapped"
    shutil.copytree(line_set, folder)
    doc = json.loads((folder / "dataset.json").read_text())
    first, second = doc["frames"][0]["views"]["cam1"], doc["frames"][1]["views"]["cam1"]
    doc["frames"][0]["views"]["cam1"], doc["frames"][1]["views"]["cam1"] = second, first
    (folder / "dataset.json").write_text(json.dumps(doc))
    result = ss.reconstruct(ss.load_dataset(folder), KNOTS, cost="centreline")
    assert [Status(int(code)) for code in np.asarray(result.status)[:2]] == [Status.OUTLINE_UNEXPLAINED] * 2
    assert not result.converged[:2].any()


def test_an_empty_mask_is_its_frame_alone(line_set, tmp_path):
    """A frame whose masks are empty is not solved (underdetermined); the others converge."""
    folder = tmp_path / "empty"
    shutil.copytree(line_set, folder)
    for camera in ("cam0", "cam1"):
        cv2.imwrite(str(folder / "masks" / f"f002_{camera}.png"), np.zeros((2500, 2500), np.uint8))
    result = ss.reconstruct(ss.load_dataset(folder), KNOTS, cost="centreline")
    assert Status(int(result.status[2])) == Status.UNDERDETERMINED
    assert np.isnan(np.asarray(result.tip_pose[2])).all()
    assert result.converged[[0, 1, 3]].all()


def test_a_mask_of_the_wrong_size_is_refused_before_solving(line_set, tmp_path):
    folder = tmp_path / "small"
    shutil.copytree(line_set, folder)
    cv2.imwrite(str(folder / "masks" / "f001_cam1.png"), np.zeros((360, 640), np.uint8))
    with pytest.raises(ss.InputError, match=r"640 x 360.*'cam1' is 2500 x 2500") as refused:
        ss.reconstruct(ss.load_dataset(folder), KNOTS, cost="centreline")
    assert "f001" in str(refused.value)


def test_the_command_line_writes_every_frame(line_set, tmp_path):
    out = tmp_path / "results.json"
    run = subprocess.run([sys.executable, "-m", "softshape_jax.cli", "reconstruct", str(line_set), "--basis", KNOTS,
                          "--cost", "centreline", "--out", str(out)], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    doc = json.loads(out.read_text())
    assert doc["basis"] == KNOTS and len(doc["frames"]) == 6
    assert sum(frame["status"] == "converged" for frame in doc["frames"]) >= 5
    tip = np.asarray(doc["frames"][0]["tip_pose"])[:3, 3]
    truth = json.loads((line_set / "truth.json").read_text())["frames"][0]["tip_mm"]
    assert np.linalg.norm(tip - truth) < 1.0


def test_centreline_needs_a_dataset():
    with pytest.raises(ss.InputError, match="centreline"):
        ss.reconstruct(np.zeros((1, 1, 2, 2)), "pwc1", cost="centreline", arm=ss.model.BR2,
                       camera=None, markers_s_mm=[287.0], base_pose=jnp.eye(4))


def test_one_view_covariance_carries_the_depth_ambiguity(line_set):
    """From one camera the depth of a thin tube is barely seen: on the converged frames the tip's error is within
    three standard deviations of the covariance's largest axis (measured on 105 and 113 such frames: 98 and 96 %),
    and that axis is far longer than with both cameras."""
    dataset = ss.load_dataset(line_set)
    one = ss.reconstruct(dataset.view("cam0"), KNOTS, cost="centreline")
    two = ss.reconstruct(dataset, KNOTS, cost="centreline")
    frames = json.loads((line_set / "truth.json").read_text())["frames"]
    error = np.linalg.norm(np.asarray(one.tip_pose)[:, :3, 3] - [f["tip_mm"] for f in frames], axis=1)
    largest = np.sqrt(np.linalg.eigvalsh(np.asarray(one.tip_covariance))[:, -1])
    good = one.converged
    assert good.sum() >= 4 and np.mean(error[good] <= 3.0 * largest[good]) >= 0.75
    both = np.sqrt(np.linalg.eigvalsh(np.asarray(two.tip_covariance))[:, -1])
    assert np.median(largest) > 5.0 * np.median(both)


def test_a_distractor_is_left_out_and_said(line_set, tmp_path):
    """A disc and a cable-like stroke beside the arm in one view: the region nearest the base is fitted, the frame
    is as accurate as without them, and the results file's report says so."""
    folder = tmp_path / "distractor"
    shutil.copytree(line_set, folder)
    path = folder / "masks" / "f002_cam1.png"
    mask = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    cv2.circle(mask, (150, 150), 80, 255, -1)
    cv2.line(mask, (100, 2400), (600, 2400), 255, 30)
    cv2.imwrite(str(path), mask)
    out = tmp_path / "results.json"
    run = subprocess.run([sys.executable, "-m", "softshape_jax.cli", "reconstruct", str(folder), "--basis", KNOTS,
                          "--cost", "centreline", "--out", str(out)], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    assert "f002: cam1: 3 regions in the mask: the one nearest the base is fitted" in run.stdout
    frame = json.loads(out.read_text())["frames"][2]
    assert frame["status"] == "converged" and "3 regions" in frame["extraction"]["note"]
    truth = json.loads((line_set / "truth.json").read_text())["frames"][2]["tip_mm"]
    assert np.linalg.norm(np.asarray(frame["tip_pose"])[:3, 3] - truth) < 1.0


def test_a_frame_seen_by_one_camera_is_seeded_and_says_how_unsure(line_set, tmp_path):
    """One frame's second mask is empty: that frame is seeded from the constant-strain grid, solved from its one
    view, and its covariance grows to carry the error; the frames both cameras see keep their accuracy."""
    folder = tmp_path / "one_view"
    shutil.copytree(line_set, folder)
    cv2.imwrite(str(folder / "masks" / "f004_cam1.png"), np.zeros((2500, 2500), np.uint8))
    result = ss.reconstruct(ss.load_dataset(folder), KNOTS, cost="centreline")
    truth = json.loads((folder / "truth.json").read_text())["frames"][4]["tip_mm"]
    error = np.linalg.norm(np.asarray(result.tip_pose[4])[:3, 3] - truth)
    largest = np.sqrt(np.linalg.eigvalsh(np.asarray(result.tip_covariance))[:, -1])
    assert np.isfinite(error) and error <= 3.0 * largest[4]
    assert largest[4] > 5.0 * np.median(np.delete(largest, 4))
    errors = backbone_errors(result, folder)
    both = np.delete(np.arange(6), 4)
    assert errors[both][result.converged[both]].max() <= 1.0


@pytest.mark.parametrize("width", [6, 24, 40])
def test_a_band_cut_by_the_border_says_so_at_that_end(width):
    """A band running off the image's left edge: its centre line starts there, that end flagged as cut (the
    skeleton stops about half a width short of the border), the other end not."""
    mask = np.zeros((600, 800), np.uint8)
    cv2.line(mask, (0, 300), (500, 320), 255, width)
    line = centre_line(largest_or_nearest_region(mask, None, 50), np.array([0.0, 300.0]))
    assert line.on_border.tolist() == [True, False]
    assert np.linalg.norm(line.points[-1] - [500, 320]) < width


def test_settings_it_does_not_solve_with_are_refused(line_set):
    dataset = ss.load_dataset(line_set)
    for setting in ({"loss": "huber"}, {"dtype": "float32"}):
        with pytest.raises(ss.InputError, match="centreline"):
            ss.reconstruct(dataset, KNOTS, cost="centreline", **setting)


def test_a_mirror_image_in_depth_is_the_reflected_curve():
    """The one-view rivals: the shape with its part beyond ``s_k`` reflected through the plane that holds the
    tangent there and is square to the viewing ray is, for a piecewise-constant basis whose knots include
    ``s_k``, exactly that reflection of the 3-D curve (closed form: ``p'(s) = p_k + S (p(s) - p_k)``)."""
    from softshape_jax.reconstruction._masks import _mirrored_seeds

    arm = ss.Arm(length_mm=190.0, radius_mm=1.0, strains=("bend_y", "bend_z"))
    camera = pinhole_from_opencv([[2000.0, 0, 1249.5], [0, 2000.0, 1249.5], [0, 0, 1]], [], 2500, 2500)
    s = np.linspace(0.0, 190.0, 96)
    model = ss.make_model(arm, ss.basis(KNOTS, arm), camera, s)
    base = tube_rig.look_at(np.array([80.0, 230.0, 60.0]), np.array([85.0, 0.0, 0.0]), np.array([0.0, 0.0, 1.0]))
    a = np.array([0.004, -0.006, 0.011, 0.002, -0.008, 0.013])
    mirrors = _mirrored_seeds(model, a[None], base[None])[0]
    poses = lambda x: np.asarray(ss.model.poses_single(model, jnp.asarray(x), jnp.asarray(base)))  # noqa: E731
    original = poses(a)
    for start, mirrored in zip((0.0, 75.0, 130.0), mirrors, strict=True):
        k = int(np.argmin(np.abs(s - start)))
        assert abs(s[k] - start) < 1.1  # (the reflection's plane is at the query nearest the knot)
        rotation, point = original[k, :3, :3], original[k, :3, 3]
        normal = point / np.linalg.norm(point)
        normal -= (normal @ rotation[:, 0]) * rotation[:, 0]
        normal /= np.linalg.norm(normal)
        reflect = np.eye(3) - 2.0 * np.outer(normal, normal)
        expected = np.where((s >= s[k])[:, None], point + (original[:, :3, 3] - point) @ reflect.T,
                            original[:, :3, 3])
        ours = poses(mirrored)[:, :3, 3]
        if start == 0.0:
            np.testing.assert_allclose(ours, expected, atol=1e-6)
        else:  # (the knot lies between queries: the plane is the nearest query's, the strain steps at the knot)
            np.testing.assert_allclose(ours[s <= start], original[s <= start, :3, 3], atol=1e-6)
            assert np.abs(ours - expected).max() < 2.0


@pytest.fixture(scope="module")
def moving_line(tmp_path_factory):
    """Sixteen two-view frames of one smooth motion of the independent renderer's tube, drawn as 40 px strokes."""
    return tube_rig.write_tube_dataset(tmp_path_factory.mktemp("moving"), 16, kind="centreline", seed=11, motion=True)


@pytest.mark.slow
def test_a_tracked_motion_is_the_batch_reconstruction_of_its_masks(moving_line):
    """``track`` with ``cost="centreline"`` on each camera's mask stream (the strokes as images and as masks): every
    frame has the batch's status, and the frames both report converged the batch's tip to 0.05 mm, within 0.5 mm
    of the truth on average; each of those after the first is solved from the previous frame's solution, without
    a recovery from scratch."""
    dataset = ss.load_dataset(moving_line)
    truth = np.array([frame["tip_mm"] for frame in json.loads((moving_line / "truth.json").read_text())["frames"]])
    batch = ss.reconstruct(dataset, KNOTS, cost="centreline")
    streams = [str(moving_line / "masks" / f"*_{view.id}.png") for view in dataset.views]
    tracked = list(ss.track(streams, dataset, KNOTS, cost="centreline", masks=streams))
    assert [f.status for f in tracked] == batch.status_names
    good = np.asarray(batch.converged)
    assert good.sum() >= 10
    tips = np.array([f.tip_pose[:3, 3] for f in tracked])
    np.testing.assert_allclose(tips[good], np.asarray(batch.tip_pose)[good, :3, 3], atol=0.05)
    assert np.linalg.norm(tips[good] - truth[good], axis=1).mean() <= 0.5
    assert not any(f.recovered for f, ok in zip(tracked[1:], good[1:], strict=True) if ok)
    assert all(f.markers_found == 0 and f.coefficients.shape == (6,) for f in tracked)


@pytest.mark.slow
def test_a_mask_tracker_takes_masks_and_refuses_what_it_cannot_use(moving_line):
    """A centre-line tracker's step takes one mask per camera (None where a camera has none; none at all is an
    underdetermined frame, solved from nothing, the last shape kept) and refuses marker pixels, a mask of another
    size and a wrong number of masks; a prior is refused when it is built."""
    dataset = ss.load_dataset(moving_line)
    masks = [cv2.imread(str(moving_line / "masks" / f"f000_{view.id}.png"), cv2.IMREAD_GRAYSCALE)
             for view in dataset.views]
    with pytest.raises(InputError, match="tracks a rig's masks as they are"):
        Tracker(dataset, KNOTS, cost="centreline", prior="prior.json")
    tracker = Tracker(dataset, KNOTS, cost="centreline", recover=False)
    with pytest.raises(InputError, match="fits masks alone"):
        tracker.step(np.zeros((2, 1, 2, 2)))
    with pytest.raises(InputError, match="one per camera"):
        tracker.step(masks=masks[:1])
    with pytest.raises(InputError, match="the camera 'cam1' is 2500 x 2500"):
        tracker.step(masks=[masks[0], masks[1][:100]])
    one_view = tracker.step(masks=[masks[0], None])
    both = tracker.step(masks=masks)
    assert both.converged and np.all(np.isfinite(one_view.tip_pose))
    assert np.trace(np.asarray(both.tip_covariance)) < np.trace(np.asarray(one_view.tip_covariance))
    unseen = tracker.step(masks=[None, None])
    assert Status(int(unseen.status)) == Status.UNDERDETERMINED and not unseen.recovered
    np.testing.assert_array_equal(tracker.coefficients, both.coefficients)
