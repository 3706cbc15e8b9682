"""The BR2 video simulator (``simulate_video``, ``softshape simulate --video``): the video as OpenCV reads it back,
its dataset and truth, and its pixels against the truth's marker poses through the contract's silhouette formula."""

import contextlib
import io
import json

import cv2
import numpy as np
import pytest

from softshape_jax import InputError, cli, load_dataset
from softshape_jax.simulation import VideoConfig, simulate_video

FRAMES, DARK, OFF_VIEW = 40, (10, 13), (25, 29)
NORMAL = [0, 5, 15, 39]  # frames neither dark nor panned (the pan turns over the 8 frames either side of OFF_VIEW)


@pytest.fixture(scope="module")
def video(tmp_path_factory):
    folder = simulate_video(tmp_path_factory.mktemp("video") / "sim",
                            VideoConfig(frames=FRAMES, dark=(DARK,), off_view=(OFF_VIEW,)))
    capture = cv2.VideoCapture(str(folder / "video.mp4"))
    assert capture.isOpened()
    properties = {name: capture.get(getattr(cv2, f"CAP_PROP_{name}")) for name in ("FRAME_COUNT", "FPS",
                                                                                   "FRAME_WIDTH", "FRAME_HEIGHT")}
    grey = []
    while True:
        ok, image = capture.read()
        if not ok:
            break
        grey.append(cv2.cvtColor(image, cv2.COLOR_BGR2GRAY))
    capture.release()
    return {"folder": folder, "properties": properties, "grey": np.stack(grey),
            "dataset": json.loads((folder / "dataset.json").read_text()),
            "truth": json.loads((folder / "truth.json").read_text())}


def _edges(frame: dict) -> np.ndarray:
    """A dataset frame's edges ``(M, 2, 2)`` ``[marker, side (left, right), (u, v)]``, NaN where null."""
    return np.array([[edge if edge is not None else [np.nan, np.nan] for edge in frame[side]]
                     for side in ("left_px", "right_px")], np.float64).transpose(1, 0, 2)


def test_the_video_has_the_frames_size_and_rate_asked(video):
    assert video["properties"] == {"FRAME_COUNT": FRAMES, "FPS": 30.0, "FRAME_WIDTH": 1280, "FRAME_HEIGHT": 960}
    assert video["grey"].shape == (FRAMES, 960, 1280)


def test_the_dataset_and_truth_follow_the_contract(video):
    dataset = load_dataset(video["folder"])
    truth = video["truth"]
    assert dataset.frame_ids == tuple(str(i) for i in range(FRAMES)) and dataset.num_frames == FRAMES
    assert all(path is None for path in dataset.images) and dataset.camera_spec["file"] == "calib_results.txt"
    assert dataset.markers_s_mm.size == 7 and dataset.arm.length_mm == 287.0
    for name, high in (("bend_psi", 25.0), ("twist_psi", 20.0)):  # RigConfig's ranges
        assert np.all((dataset.inputs[name] >= 0.0) & (dataset.inputs[name] <= high)), name
    np.testing.assert_array_equal(dataset.base_pose, truth["base_pose"])
    assert truth["fps"] == 30.0 and [frame["id"] for frame in truth["frames"]] == list(dataset.frame_ids)
    assert truth["dark_frames"] == list(range(*DARK)) and truth["off_view_frames"] == list(range(*OFF_VIEW))
    frame = truth["frames"][NORMAL[0]]
    assert len(frame["backbone_mm"]) == 41 and len(frame["marker_poses"]) == 7
    assert frame["pan_deg"] == 0.0 and frame["base_pose"] == truth["base_pose"]


def test_dark_frames_are_black_and_see_nothing(video):
    means = video["grey"].reshape(FRAMES, -1).mean(axis=1)
    for index in range(*DARK):
        assert means[index] < 5.0, (index, means[index])
        assert not np.isfinite(_edges(video["dataset"]["frames"][index])).any()
    assert means[NORMAL].min() > 30.0  # the background, where the images are not dark


def test_off_view_frames_lose_the_arm(video):
    for index in range(*OFF_VIEW):
        seen = np.isfinite(_edges(video["dataset"]["frames"][index])[..., 0])
        assert seen.sum() <= 4, (index, seen.sum())  # of 14 edges
        assert video["truth"]["frames"][index]["pan_deg"] == 150.0
    for index in NORMAL:
        assert np.isfinite(_edges(video["dataset"]["frames"][index])).all()


def test_the_tip_moves_smoothly(video):
    tips = np.array([frame["tip_pose"] for frame in video["truth"]["frames"]])[:, :3, 3]
    steps = np.linalg.norm(np.diff(tips, axis=0), axis=1)
    assert steps.max() < 10.0 and steps.sum() > 5.0, (steps.max(), steps.sum())


def _silhouette(pose: np.ndarray, radius: float) -> np.ndarray:
    """Left and right edge points ``(2, 3)`` of the cross-section at ``pose``, by the dataset format's formula."""
    t, p = pose[:3, 0], pose[:3, 3]
    perpendicular = p - (p @ t) * t
    d = np.linalg.norm(perpendicular)
    u = perpendicular / d
    along, across = -(radius / d) * u, np.sqrt(1.0 - radius**2 / d**2) * np.cross(u, t)
    return np.stack([p + radius * (along - across), p + radius * (along + across)])


def _step_offset(grey: np.ndarray, point: np.ndarray, outward: np.ndarray) -> float | None:
    """Where the grey level, sampled along ``outward`` through ``point``, crosses half-way from the bright inside
    (3-5 px in) to the dark outside (3-5 px out), in px from ``point``; None without a clear step there."""
    offsets = np.arange(-5.0, 5.01, 0.25)
    samples = point + offsets[:, None] * outward
    profile = cv2.remap(grey.astype(np.float32), samples[:, 0:1].astype(np.float32),
                        samples[:, 1:2].astype(np.float32), cv2.INTER_LINEAR)[:, 0]
    inside, outside = profile[offsets <= -3].mean(), profile[offsets >= 3].mean()
    if inside - outside < 100.0:
        return None
    below = np.flatnonzero((profile[:-1] >= (inside + outside) / 2) & (profile[1:] < (inside + outside) / 2))
    if below.size == 0:
        return None
    k = below[np.argmin(np.abs(offsets[below]))]
    level = (inside + outside) / 2
    return float(offsets[k] + 0.25 * (profile[k] - level) / (profile[k] - profile[k + 1]))


def test_the_pixels_lie_where_the_truth_projects(video):
    """The truth's marker poses, through the format's silhouette formula and the camera's projection, land on the
    bright bands' outlines in the decoded video (within 0.5 px), and the dataset's edges scatter about them with
    the edge noise (1 px)."""
    dataset = load_dataset(video["folder"])
    offsets, scatter, noisy_offsets = [], [], []
    for index in NORMAL:
        poses = np.array(video["truth"]["frames"][index]["marker_poses"])
        points = np.stack([_silhouette(pose, dataset.arm.radius_mm) for pose in poses])  # (M, 2, 3)
        reference = np.asarray(dataset.camera.project(points))
        written = _edges(video["dataset"]["frames"][index])
        scatter.append(written - reference)
        for m in range(1, poses.shape[0] - 1):  # the base and tip markers' bands are cut by the tube's ends
            for side in range(2):
                outward = reference[m, side] - reference[m, 1 - side]
                outward /= np.linalg.norm(outward)
                offset = _step_offset(video["grey"][index], reference[m, side], outward)
                noisy = _step_offset(video["grey"][index], written[m, side], outward)
                if offset is not None and noisy is not None:
                    offsets.append(offset)
                    noisy_offsets.append(noisy)
    offsets, noisy_offsets, scatter = np.abs(offsets), np.abs(noisy_offsets), np.concatenate(scatter).ravel()
    assert offsets.size >= 30, offsets.size  # of 40 interior edges
    assert np.max(offsets) <= 0.5, np.sort(offsets)[-5:]
    assert np.percentile(noisy_offsets, 90) <= 2.0 and np.max(noisy_offsets) <= 4.0, np.sort(noisy_offsets)[-5:]
    assert 0.7 <= np.sqrt(np.mean(scatter**2)) <= 1.3 and np.abs(scatter).max() < 5.0


def test_config_refuses_a_stretch_outside_the_video():
    with pytest.raises(InputError, match="dark"):
        VideoConfig(frames=20, dark=((18, 25),))
    with pytest.raises(InputError, match="off_view"):
        VideoConfig(off_view=((5, 5),))
    assert VideoConfig().dark_stretches() == ((150, 155),) and VideoConfig().off_view_stretches() == ((220, 226),)


def _main(argv: list) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = cli.main([str(a) for a in argv])
    return code, out.getvalue(), err.getvalue()


def test_the_command_writes_a_video_and_refuses_options_it_has_not(tmp_path):
    code, out, err = _main(["simulate", tmp_path / "short", "--video", "--frames", "3", "--seed", "2"])
    assert code == 0, err
    folder = tmp_path / "short"
    assert out == (f"wrote 3 video frames to {folder / 'video.mp4'} (rig in {folder / 'dataset.json'}, truth in "
                   f"{folder / 'truth.json'})\n")
    assert load_dataset(folder).num_frames == 3
    for argv, message in ((["--robot", "tubes"], "--video is an option of --robot br2"),
                          (["--grid", "3"], "--grid is not an option of --video")):
        code, out, err = _main(["simulate", tmp_path / "refused", "--video", *argv])
        assert code == 2 and err.count("\n") == 1 and message in err, err
        assert not (tmp_path / "refused").exists()
