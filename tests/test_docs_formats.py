"""The dataset examples of docs/formats.md ("Bring your own data") load as they are written.

Every ```json block of the page that is a whole ``softshape-dataset/1`` document is written into a folder of its own,
with a small mask (or image) for each file it names: a black picture of its camera's size with a white line drawn
on it. ``load_dataset`` must then accept it with the frames, markers and cameras the block gives.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import cv2
import numpy as np
import pytest

import softshape_jax as ss

PAGE = Path(__file__).resolve().parents[1] / "docs" / "formats.md"
_JSON_BLOCK = re.compile(r"^```json[ \t]*\n(.*?)^```[ \t]*$", re.MULTILINE | re.DOTALL)


def _format_blocks() -> list[str]:
    """The text of every ```json block that names the dataset format."""
    return [block for block in _JSON_BLOCK.findall(PAGE.read_text(encoding="utf-8"))
            if '"softshape-dataset/1"' in block]


def _dataset_blocks() -> list[str]:
    """The whole datasets among them (with frames)."""
    return [block for block in _format_blocks() if '"frames"' in block]


def _rig_blocks() -> list[str]:
    """The rigs among them (a dataset without frames)."""
    return [block for block in _format_blocks() if '"frames"' not in block]


def _camera_sizes(doc: dict) -> dict[str | None, tuple[int, int]]:
    """Camera id (None in the one-camera form) -> (width, height)."""
    cameras = [(camera.get("id"), camera) for camera in doc["cameras"]] if "cameras" in doc else [(None, doc["camera"])]
    sizes = {}
    for camera_id, camera in cameras:
        assert "width" in camera and "height" in camera, (
            f"camera {camera_id!r}: an example that names pictures needs a camera with width and height")
        sizes[camera_id] = (camera["width"], camera["height"])
    return sizes


def _pictures(doc: dict) -> list[tuple[str, str | None]]:
    """(path, camera id) of every image and mask the frames name."""
    named = []
    for frame in doc["frames"]:
        views = frame["views"].items() if "views" in frame else [(None, frame)]
        for camera_id, view in views:
            named += [(view[key], camera_id) for key in ("image", "mask") if view.get(key) is not None]
    return named


def _write_picture(path: Path, width: int, height: int) -> None:
    """A black picture of the camera's size with a white line a few pixels wide, from low in the middle upwards."""
    picture = np.zeros((height, width), np.uint8)
    cv2.line(picture, (width // 2, (height * 3) // 4), (width // 2 + width // 8, height // 4), 255, thickness=5)
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), picture), f"could not write {path}"


def test_the_page_has_both_dataset_examples():
    docs = [json.loads(block) for block in _dataset_blocks()]
    assert any("camera" in doc for doc in docs), "the one-camera example is gone"
    assert any("cameras" in doc for doc in docs), "the several-camera example is gone"


@pytest.mark.parametrize("index", range(len(_dataset_blocks())))
def test_dataset_example_loads(index, tmp_path):
    block = _dataset_blocks()[index]
    doc = json.loads(block)  # a block that names the format must be the whole, valid document
    assert doc["format"] == "softshape-dataset/1"
    sizes = _camera_sizes(doc) if _pictures(doc) else {}
    for name, camera_id in _pictures(doc):
        _write_picture(tmp_path / name, *sizes[camera_id])
    (tmp_path / "dataset.json").write_text(block, encoding="utf-8")

    data = ss.load_dataset(tmp_path)

    assert data.num_frames == len(doc["frames"])
    assert data.frame_ids == tuple(frame["id"] for frame in doc["frames"])
    assert data.num_markers == len(doc["markers_s_mm"])
    assert data.camera_ids == tuple(camera["id"] for camera in doc.get("cameras", []))
    for k, frame in enumerate(doc["frames"]):  # a null edge is unobserved, every other one observed
        for side, key in enumerate(("left_px", "right_px")):
            if key in frame:
                assert data.observed[k, :, side].tolist() == [edge is not None for edge in frame[key]]
    for view in data.views:
        assert all((mask is None) or mask.is_file() for mask in view.masks)


def test_the_rig_example_loads_as_a_rig(tmp_path):
    assert len(_rig_blocks()) == 1, "the rig example is gone"
    doc = json.loads(_rig_blocks()[0])
    (tmp_path / "dataset.json").write_text(_rig_blocks()[0], encoding="utf-8")
    rig = ss.io.load_rig(tmp_path)
    assert rig.num_markers == len(doc["markers_s_mm"]) and not rig.observed.any()
    np.testing.assert_array_equal(rig.base_pose, doc["base_pose"])
    with pytest.raises(ss.InputError, match="frames"):
        ss.load_dataset(tmp_path)
