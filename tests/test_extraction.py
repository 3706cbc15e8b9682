"""Extraction: marker edges from rendered images against the simulator's noise-free truth, nothing invented
where the arm is hidden, per-frame statuses for bad images, mask-only frames (the real MoSS frame), the CLI."""

import json
import shutil
from pathlib import Path

import cv2
import jax.numpy as jnp
import numpy as np
import pytest
from shared_data import SHARED, absent

from softshape_jax import cli
from softshape_jax.cli import main
from softshape_jax.extraction import FRAME_STATUSES, extract, extract_frame, read_image, write_png
from softshape_jax.io import InputError, load_dataset, save_dataset
from softshape_jax.model import silhouette

REALDATA = SHARED / "realdata" / "moss_mask"


def _true_edges(folder: Path, dataset):
    """Noise-free silhouette pixels ``(F, M, 2, 2)`` at the markers and whether each is visible."""
    truth = json.loads((folder / "truth.json").read_text())["frames"]
    points = silhouette(jnp.asarray(np.array([f["marker_poses"] for f in truth])), dataset.arm.radius_mm)
    return np.asarray(dataset.camera.project(points)), np.asarray(dataset.camera.visible(points))


@pytest.mark.parametrize("image_noise", [3.0, 10.0])
def test_extracted_edges_lie_on_the_true_silhouette(simulated_rig, image_noise):
    folder = simulated_rig(3, 14, images=True, image_noise=image_noise)
    dataset = load_dataset(folder)
    extraction = extract(dataset, replace=True)
    truth, visible = _true_edges(folder, dataset)
    found = extraction.dataset.observed
    error = np.linalg.norm(extraction.dataset.observations - truth, axis=-1)[found]
    assert not (found & ~visible).any()
    assert np.sqrt(np.mean(error**2)) <= 1.5, np.sqrt(np.mean(error**2))
    assert found.sum() >= 0.9 * visible.sum()
    assert all(frame.status == "ok" for frame in extraction.frames)
    # Frames that came with edge lists keep them unless asked to replace them.
    untouched = extract(dataset)
    assert untouched.frames == [None] * dataset.num_frames
    np.testing.assert_array_equal(untouched.dataset.observations, dataset.observations)


def test_markers_out_of_view_give_null_edges_not_guesses(simulated_rig):
    folder = simulated_rig(3, 14, images=True)
    dataset = load_dataset(folder)
    truth, _ = _true_edges(folder, dataset)
    frame = 8  # the most bent arm: its distal half curls away from the base
    cut = int(np.median(truth[frame, :, :, 1]))
    # The image's top rows gone: the distal markers leave the (smaller) image at its top border.
    view = read_image(dataset.images[frame])[cut:]
    shifted = truth[frame] - np.array([0.0, cut])
    found = extract_frame(view, None, dataset.markers_s_mm, dataset.arm)
    hidden = shifted[..., 1] < 0
    assert hidden.any() and (~hidden).any()
    assert not (found.found & hidden).any()
    assert found.found.sum() >= 4 and found.note
    assert np.linalg.norm(found.edges - shifted, axis=-1)[found.found].max() < 3.0


def test_bad_images_get_a_status_and_the_other_frames_go_on(simulated_rig, tmp_path):
    copy = tmp_path / "rig"
    shutil.copytree(simulated_rig(3, 14, images=True), copy)
    dataset = load_dataset(copy)
    blank = read_image(dataset.images[0])
    blank[:] = 45
    cv2.imwrite(str(dataset.images[0]), blank)
    dataset.images[1].write_bytes(b"not an image")
    extraction = extract(dataset, replace=True)
    statuses = [frame.status for frame in extraction.frames]
    assert statuses[:2] == ["arm not found", "unreadable image"]
    assert set(statuses) <= set(FRAME_STATUSES) and statuses[2:] == ["ok"] * (dataset.num_frames - 2)
    assert not extraction.dataset.observed[:2].any() and extraction.dataset.observed[2:].any()


def test_results_say_each_frames_extraction_status(simulated_rig, tmp_path):
    folder = tmp_path / "rig"
    shutil.copytree(simulated_rig(3, 14, images=True), folder)
    document = json.loads((folder / "dataset.json").read_text())
    for frame in document["frames"]:  # images only: reconstruct extracts every frame on the fly
        del frame["left_px"], frame["right_px"]
    (folder / "dataset.json").write_text(json.dumps(document))
    (folder / document["frames"][1]["image"]).write_bytes(b"not an image")
    out = tmp_path / "results.json"
    assert main(["reconstruct", str(folder), "--out", str(out)]) == 0
    frames = json.loads(out.read_text())["frames"]
    assert frames[1]["extraction"]["status"] == "unreadable image" and frames[1]["tip_pose"] is None
    assert frames[1]["status"] == "underdetermined"
    assert all(f["extraction"]["status"] == "ok" and f["extraction"]["markers_found"] >= 5 and f["converged"]
               for k, f in enumerate(frames) if k != 1)


def test_an_unreadable_image_beside_a_good_mask_leaves_the_mask_s_outline(tmp_path):
    """The image cannot be read, or is not the camera's size: the frame keeps the outline of its mask (what the
    contour cost fits), says why, and finds no markers; a bad mask fails the frame."""
    if not REALDATA.is_dir():
        pytest.skip(absent(REALDATA))
    folder = tmp_path / "moss"
    shutil.copytree(REALDATA, folder)
    mask = read_image(folder / "mask.png", grey=True)
    expected = extract_frame(None, mask, load_dataset(folder).markers_s_mm, load_dataset(folder).arm)
    for content, reason in ((b"hello", "cannot read"), (None, "the camera's is")):
        if content is None:
            write_png(np.zeros((8, 8), np.uint8), folder / "img.png")  # (readable, the wrong size)
        else:
            (folder / "img.png").write_bytes(content)
        frame = extract(load_dataset(folder), outlines=True).frames[0]
        assert frame.status == "ok" and reason in frame.note and "the mask's outline alone" in frame.note
        np.testing.assert_array_equal(frame.outline, expected.outline)
        assert not frame.found.any()
    (folder / "mask.png").write_bytes(b"hello")
    frame = extract(load_dataset(folder), outlines=True).frames[0]
    assert frame.status == "unreadable mask" and frame.outline is None


def test_mask_frames_give_an_outline_and_no_invented_markers():
    if not REALDATA.is_dir():
        pytest.skip(absent(REALDATA))
    dataset = load_dataset(REALDATA)
    mask = read_image(dataset.masks[0], grey=True)
    alone = extract_frame(None, mask, dataset.markers_s_mm, dataset.arm)
    assert alone.status == "ok" and not alone.found.any()
    # The outline is the mask's boundary, to sub-pixel accuracy: where the mask, interpolated, is half-way.
    u, v = alone.outline[:, 0], alone.outline[:, 1]
    j, i = np.floor(u).astype(int), np.floor(v).astype(int)
    fu, fv = u - j, v - i
    level = ((1 - fv) * ((1 - fu) * (mask[i, j] > 0) + fu * (mask[i, j + 1] > 0))
             + fv * ((1 - fu) * (mask[i + 1, j] > 0) + fu * (mask[i + 1, j + 1] > 0)))
    assert len(alone.outline) > 500 and np.mean(np.abs(level - 0.5) < 0.05) > 0.95
    # The real image has no marker bands: extraction with it reports none rather than guessing.
    with_image = extract(dataset, replace=True).frames[0]
    assert with_image.status == "ok" and not with_image.found.any() and with_image.note


def test_dataset_reads_masks_and_refuses_a_missing_one(tmp_path):
    if not REALDATA.is_dir():
        pytest.skip(absent(REALDATA))
    dataset = load_dataset(REALDATA)
    assert dataset.masks[0].name == "mask.png" and dataset.masks[0] in dataset.input_files
    doc = json.loads((REALDATA / "dataset.json").read_text())
    doc["frames"][0]["mask"] = "missing.png"
    for name in ("img.png", "mask.png"):
        shutil.copy(REALDATA / name, tmp_path / name)
    (tmp_path / "dataset.json").write_text(json.dumps(doc))
    with pytest.raises(InputError, match="key 'mask'.*no such file"):
        load_dataset(tmp_path)


def test_saved_references_point_at_the_original_files(simulated_rig, tmp_path):
    source = load_dataset(simulated_rig(3, 14, images=True))
    out = save_dataset(source, tmp_path / "nested" / "copy", files="reference")
    assert not (out / "images").exists() and not (out / "calib_results.txt").exists()
    again = load_dataset(out)
    assert again.images == source.images
    np.testing.assert_array_equal(again.observations, source.observations)
    with pytest.raises(InputError, match="files must be"):
        save_dataset(source, tmp_path / "other", files="link")


def _main(argv, capsys):
    code = cli.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


@pytest.mark.slow
def test_cli_extracts_and_reconstructs_frames_that_have_only_images(simulated_rig, tmp_path, capsys):
    source = simulated_rig(3, 14, images=True)
    extracted, overlays = tmp_path / "extracted", tmp_path / "overlays"
    code, out, err = _main(["extract", source, "--out", extracted, "--overlay", overlays, "--replace"], capsys)
    assert code == 0, err
    assert "extracted 9 frames" in out and len(list(overlays.glob("*.png"))) == 9
    doc = json.loads((extracted / "dataset.json").read_text())
    assert doc["frames"][0]["image"].startswith("../") and doc["frames"][0]["extraction"]["status"] == "ok"
    # Image-only frames: reconstruct extracts them on the fly.
    images_only = tmp_path / "images_only"
    shutil.copytree(source, images_only)
    doc = json.loads((images_only / "dataset.json").read_text())
    for frame in doc["frames"]:
        del frame["left_px"], frame["right_px"]
    (images_only / "dataset.json").write_text(json.dumps(doc))
    code, out, err = _main(["reconstruct", images_only, "--out", tmp_path / "results.json",
                            "--overlay", tmp_path / "fitted"], capsys)
    assert code == 0, err
    assert "extracted 9 frames" in out and "9 converged" in out
    assert len(list((tmp_path / "fitted").glob("*.png"))) == 9
    # The extracted copy keeps its frames' reports: a later run that only finds outlines extracts no edges.
    code, out, err = _main(["reconstruct", extracted, "--cost", "markers+contour", "--out", tmp_path / "again.json"],
                           capsys)
    assert code == 0, err
    assert "extracted" not in out and "outlines of 9 frames" in out


def test_importing_the_package_does_not_load_opencv():
    import subprocess
    import sys

    code = "import sys, softshape_jax; sys.exit(1 if 'cv2' in sys.modules else 0)"
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0


def test_a_contour_cost_without_images_is_refused(simulated_rig, capsys):
    folder = simulated_rig(3, 14)
    code, _, err = _main(["reconstruct", folder, "--cost", "contour", "--out", folder / "never.json"], capsys)
    assert code == 2 and "no frame has an image or a mask" in err and len(err.strip().splitlines()) == 1
    assert not (folder / "never.json").exists()
