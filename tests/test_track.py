"""Tracking a stream: a folder of a simulated rig's images, with a dark frame, a frame of the wrong size and an
unreadable file among them, through :func:`softshape_jax.video.track` and ``softshape track``; against the batch
reconstruction of the same images, and stopped by a signal mid-stream."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time

import cv2
import numpy as np
import pytest
from test_cli import _main

from softshape_jax.extraction import extract
from softshape_jax.io import InputError, load_dataset, load_rig
from softshape_jax.reconstruction import Tracker, reconstruct, reconstruct_sequence
from softshape_jax.simulation import truth_tip_poses
from softshape_jax.solve import Status
from softshape_jax.video import FrameSource, track

BAD = {3: "dark", 6: "small", 8: "garbage"}
"""Where the bad files go among the rig's nine images (stream index -> kind)."""


@pytest.fixture(scope="module")
def stream(simulated_rig, tmp_path_factory):
    """The rig's nine images as a folder ``frames/`` with the bad files of ``BAD`` among them (12 files), a
    header-only rig file, and which stream index holds which dataset frame."""
    source = simulated_rig(3, 14, images=True)
    dataset = load_dataset(source)
    root = tmp_path_factory.mktemp("stream")
    frames = root / "frames"
    frames.mkdir()
    images = iter(dataset.images)
    order = []
    for index in range(len(dataset.images) + len(BAD)):
        name = frames / f"frame{index}.png"
        kind = BAD.get(index)
        if kind == "dark":
            cv2.imwrite(str(name), np.zeros((dataset.camera.height, dataset.camera.width, 3), np.uint8))
        elif kind == "small":
            cv2.imwrite(str(name), np.zeros((240, 320, 3), np.uint8))
        elif kind == "garbage":
            name.write_bytes(b"not an image")
        else:
            cv2.imwrite(str(name), cv2.imread(str(next(images))))
            order.append(index)
    header = json.loads((source / "dataset.json").read_text())
    del header["frames"]
    shutil.copy(source / "calib_results.txt", root)
    (root / "rig.json").write_text(json.dumps(header))
    return dict(source=source, dataset=dataset, frames=frames, rig=root / "rig.json", order=order)


@pytest.fixture(scope="module")
def tracked(stream):
    return list(track(stream["frames"], stream["rig"], "pwc2"))


def test_every_file_is_a_frame_and_bad_ones_do_not_stop_the_stream(stream, tracked):
    assert [f.frame for f in tracked] == list(range(12))
    statuses = {f.frame: f.status for f in tracked}
    assert statuses[3] == "arm_not_found" and statuses[6] == "wrong_size" and statuses[8] == "no_image"
    assert "320 x 240 image" in tracked[6].note and "cannot read" in tracked[8].note
    assert all(statuses[k] == "converged" for k in stream["order"]), statuses
    for bad in BAD:
        assert not tracked[bad].converged and tracked[bad].tip_pose.shape == (4, 4)
        assert np.all(np.isnan(tracked[bad].tip_pose)) and np.all(np.isnan(tracked[bad].coefficients))
    assert all(f.latency_ms > 0 for f in tracked)


def test_tracked_tips_match_the_batch_reconstruction_of_the_same_images(stream, tracked):
    """Each good frame's tip, tracked (warm-started, recovering where the pose jumps between grid frames), is the
    batch reconstruction's of the same images to 0.05 mm, and as near the simulator's truth."""
    dataset = stream["dataset"]
    batch = reconstruct(extract(dataset, replace=True).dataset, "pwc2")
    truth = truth_tip_poses(stream["source"] / "truth.json", dataset.frame_ids)[:, :3, 3]
    tracked_tips = np.array([tracked[k].tip_pose[:3, 3] for k in stream["order"]])
    batch_tips = np.asarray(batch.tip_pose)[:, :3, 3]
    assert batch.converged.all()
    np.testing.assert_allclose(tracked_tips, batch_tips, atol=0.05)
    errors = [np.linalg.norm(tips - truth, axis=1) for tips in (tracked_tips, batch_tips)]
    assert errors[0].mean() <= errors[1].mean() + 0.01


def test_masks_from_a_segmentation_function_or_a_mask_folder(stream, tmp_path):
    """A user's segmentation (here a threshold of the grey image) given as a function, and the same masks as a
    folder paired with the frames by index: the good frames track as from the images alone."""
    def segment(image, camera):
        assert camera == 0
        return np.where(cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) > 70, 255, 0).astype(np.uint8)

    masks = tmp_path / "masks"
    masks.mkdir()
    for index, path in enumerate(sorted(stream["frames"].glob("*.png"), key=lambda p: int(p.stem[5:]))):
        image = cv2.imread(str(path))
        good = image is not None and image.shape[0] > 240 and index != 3  # (the dark frame's mask: too small)
        cv2.imwrite(str(masks / f"mask{index}.png"), segment(image, 0) if good else np.zeros((8, 8), np.uint8))
    for given in (segment, masks):
        frames = list(track(stream["frames"], stream["rig"], "pwc2", masks=given))
        assert all(frames[k].converged for k in stream["order"]), [f.status for f in frames]
    assert frames[3].status == "wrong_size" and "8 x 8 mask" in frames[3].note


def test_two_cameras_track_from_one_source_each(simulated_rig, tmp_path):
    """A rig of two cameras around the base: each camera's images as a folder of its own, frames paired by index;
    the tips are those of the batch reconstruction of the same images (both views' edges extracted), with the
    markers and with every camera's outline beside them."""
    source = simulated_rig(2, 3, cameras=2, pixel_noise=0.0, images=True, bend_psi=(0.0, 12.0))
    dataset = load_dataset(source)
    folders = []
    for view in dataset.views:
        folder = tmp_path / view.id
        folder.mkdir()
        for index, image in enumerate(view.images):
            shutil.copy(image, folder / f"{index}.jpg")
        folders.append(folder)
    found = extract(dataset, replace=True).dataset
    for cost, atol in (("markers", 0.05), ("markers+contour", 0.1)):  # (each camera's outline beside its markers)
        tracked = list(track(folders, source, "pwc2", cost=cost))
        batch = reconstruct(found, "pwc2", cost=cost)
        assert [f.converged for f in tracked] == list(batch.converged) and batch.converged.all(), cost
        np.testing.assert_allclose([f.tip_pose[:3, 3] for f in tracked], np.asarray(batch.tip_pose)[:, :3, 3],
                                   atol=atol)
    assert tracked[0].edges.shape == (2, dataset.num_markers, 2, 2)
    steps = Tracker(dataset, "pwc2", cost="markers+contour")  # (no camera's outline: the markers alone)
    edges = [np.where(np.asarray(v.observed[0])[..., None], np.asarray(v.observations[0]), np.nan) for v in found.views]
    assert steps.step(np.stack(edges), outline=None).converged


@pytest.fixture(scope="module")
def with_outlines(stream):
    """The stream tracked with ``cost="markers+contour"``, and the batch reconstruction of the same images."""
    tracked = list(track(stream["frames"], stream["rig"], "pwc2", cost="markers+contour"))
    batch = reconstruct(extract(stream["dataset"], replace=True).dataset, "pwc2", cost="markers+contour")
    return tracked, batch


def test_markers_and_outlines_track_as_the_batch_reconstructs_them(stream, with_outlines):
    """Each good frame's outline fitted beside its markers, tracked, gives the batch's tip to 0.1 mm; the bad
    frames keep their statuses."""
    tracked, batch = with_outlines
    assert batch.converged.all()
    assert all(tracked[k].converged for k in stream["order"]), [f.status for f in tracked]
    assert {tracked[k].status for k in BAD} == {"arm_not_found", "wrong_size", "no_image"}
    np.testing.assert_allclose([tracked[k].tip_pose[:3, 3] for k in stream["order"]],
                               np.asarray(batch.tip_pose)[:, :3, 3], atol=0.1)


def test_a_tracked_outline_cannot_override_the_markers(stream):
    """Warm steps (no recovery) given each frame's markers beside another frame's outline: the combined fit would
    pull the shape off its markers, so the step keeps the markers' own fit (the tip of a markers-only tracker,
    from the same start) and, the outline being far from it, reports high_residual; with the frame's own outline
    it is converged."""
    dataset = stream["dataset"]
    found = extract(dataset, replace=True, outlines=True)
    edges, outlines = np.asarray(found.dataset.observations), found.outlines
    markers = Tracker(dataset, "pwc2", recover=False)
    combined = Tracker(dataset, "pwc2", cost="markers+contour", recover=False)
    start = markers.step(edges[0]).coefficients
    combined.coefficients = markers.coefficients = start
    own = combined.step(edges[1], outline=outlines[1])
    assert own.converged
    combined.coefficients = start
    alone, other = markers.step(edges[1]), combined.step(edges[1], outline=outlines[7])
    assert Status(int(other.status)) == Status.HIGH_RESIDUAL
    np.testing.assert_allclose(other.tip_pose, alone.tip_pose, atol=1e-6)


def test_tracker_refusals_name_what_is_wrong(stream):
    with pytest.raises(InputError, match="reconstruct_sequence fits the markers' edges"):
        reconstruct_sequence(stream["dataset"], "pwc2", cost="markers+contour")
    tracker = Tracker(stream["dataset"], "pwc2", recover=False)
    with pytest.raises(InputError, match="needs cost='markers\\+contour'"):
        tracker.step(np.asarray(stream["dataset"].observations)[0], outline=(np.zeros((5, 2)), np.zeros(5, bool)))
    with pytest.raises(InputError, match="fits marker edges: a step takes pixels"):
        tracker.step(masks=np.zeros((10, 10), np.uint8))


def test_the_header_only_rig_is_the_dataset_without_frames(stream):
    rig, dataset = load_rig(stream["rig"]), stream["dataset"]
    assert rig.frame_ids == ("rig",) and not rig.observed.any()
    np.testing.assert_array_equal(rig.base_pose, dataset.base_pose)
    np.testing.assert_array_equal(rig.markers_s_mm, dataset.markers_s_mm)


def test_a_folder_is_read_in_the_natural_order_of_its_names(tmp_path):
    for index in (10, 2, 1):
        cv2.imwrite(str(tmp_path / f"f{index}.png"), np.full((4, 4), index, np.uint8))
    (tmp_path / "notes.txt").write_text("not a frame")
    with FrameSource(tmp_path, fps=10.0) as source:
        frames = list(source)
    assert [int(f.image[0, 0, 0]) for f in frames] == [1, 2, 10]
    assert [f.time_s for f in frames] == [0.0, 0.1, 0.2]
    with FrameSource(str(tmp_path / "f1*.png")) as source:
        assert source.total == 2


def test_a_video_file_is_read_frame_by_frame(tmp_path):
    path = tmp_path / "clip.mp4"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 25.0, (64, 48))
    for index in range(7):
        writer.write(np.full((48, 64, 3), 30 * index, np.uint8))
    writer.release()
    with FrameSource(path) as source:
        assert (source.total, source.fps, source.size) == (7, 25.0, (64, 48))
        frames = list(source)
    assert len(frames) == 7 and frames[-1].time_s == pytest.approx(6 / 25.0)
    assert [round(float(f.image.mean()) / 30) for f in frames] == list(range(7))


@pytest.mark.parametrize("source, message", [("missing.mp4", "no such video file"),
                                             ("empty/*.png", "no images")])
def test_a_source_that_is_not_there_is_refused(tmp_path, source, message):
    with pytest.raises(InputError, match=message):
        FrameSource(str(tmp_path / source))


def test_refusals_name_what_is_wrong(stream, tmp_path):
    with pytest.raises(InputError, match="2 sources for a rig of 1 camera"):
        next(track([stream["frames"], stream["frames"]], stream["rig"], "pwc2"))
    code, out, err = _main(["track", "--rig", stream["rig"]])
    assert code == 2 and "nothing to track" in err and err.count("\n") == 1
    code, out, err = _main(["track", stream["frames"], "--camera", "0", "--rig", stream["rig"]])
    assert code == 2 and "not both" in err


def test_the_command_writes_json_lines_csv_and_an_overlay_video(stream, tmp_path):
    lines, table, video = tmp_path / "t.jsonl", tmp_path / "t.csv", tmp_path / "t.mp4"
    code, out, err = _main(["track", stream["frames"], "--rig", stream["rig"], "--out", lines,
                            "--overlay-video", video, "--smooth"])
    assert code == 0, err
    records = [json.loads(line) for line in lines.read_text().splitlines()]
    assert [r["frame"] for r in records] == list(range(12))
    assert {"frame", "time_s", "status", "tip_pose", "coefficients", "tip_cov_mm2", "latency_ms"} <= set(records[0])
    assert all(records[k]["smoothed"] for k in stream["order"] if records[k]["converged"])
    assert "tracked 12 frames" in err and "latency p50" in err
    capture = cv2.VideoCapture(str(video))
    assert int(capture.get(cv2.CAP_PROP_FRAME_COUNT)) == 12 and capture.get(cv2.CAP_PROP_FPS) == 30.0
    capture.release()
    code, out, err = _main(["track", stream["frames"], "--rig", stream["rig"], "--out", table, "--format", "csv"])
    assert code == 0, err
    rows = table.read_text().splitlines()
    assert rows[0].startswith("frame,time_s,status,converged,latency_ms") and len(rows) == 13


@pytest.mark.slow
@pytest.mark.parametrize("sent", [signal.SIGINT, signal.SIGTERM])
def test_a_stopped_track_leaves_whole_lines_and_a_playable_video(stream, tmp_path, sent):
    """``softshape track`` in a process of its own, stopped by Ctrl-C (SIGINT) or ``kill`` (SIGTERM) once it has
    written three lines: exit 130, every line written parses, and the overlay video plays."""
    frames = tmp_path / "long"
    frames.mkdir()
    for repeat in range(8):  # (a stream long enough to be stopped in the middle)
        for k, path in enumerate(sorted(stream["frames"].glob("*.png"))):
            shutil.copy(path, frames / f"{repeat:02d}_{k:02d}.png")
    lines, video = tmp_path / "t.jsonl", tmp_path / "t.mp4"
    # The command as a terminal runs it: Python's Ctrl-C handler on (a test run started in the background has SIGINT
    # ignored, and its children inherit that).
    command = ("import signal, sys; signal.signal(signal.SIGINT, signal.default_int_handler); "
               "from softshape_jax.cli import main; sys.exit(main(sys.argv[1:]))")
    process = subprocess.Popen([sys.executable, "-c", command, "track", str(frames), "--rig", str(stream["rig"]),
                                "--out", str(lines), "--overlay-video", str(video)],
                               stderr=subprocess.PIPE, text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    deadline = time.time() + 240
    while time.time() < deadline and (not lines.exists() or lines.read_text().count("\n") < 3):
        assert process.poll() is None, process.stderr.read()
        time.sleep(0.2)
    process.send_signal(sent)
    assert process.wait(timeout=60) == 130, process.stderr.read()
    written = lines.read_text().splitlines()
    assert 3 <= len(written) < 96
    assert [json.loads(line)["frame"] for line in written] == list(range(len(written)))
    capture = cv2.VideoCapture(str(video))
    played = 0
    while capture.read()[0]:
        played += 1
    assert played >= 3
