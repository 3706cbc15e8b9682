"""Loading, validating and saving ``softshape-dataset/1`` folders (``shared/spec/dataset-format.md``)."""

from __future__ import annotations

import copy
import json
import os
from pathlib import Path

import numpy as np
import pytest
from shared_data import SHARED, absent

from softshape_jax import InputError
from softshape_jax.io import DATASET_FORMAT, load_dataset, replaced_folder, save_dataset

CONFORMANCE = SHARED / "examples" / "conformance"
MOSS = SHARED / "realdata" / "moss_sample"
needs_conformance = pytest.mark.skipif(not CONFORMANCE.is_dir(), reason=absent(CONFORMANCE))
needs_moss = pytest.mark.skipif(not MOSS.is_dir(), reason=absent(MOSS))

PINHOLE = {
    "model": "pinhole",
    "K": [[800.0, 0.0, 320.0], [0.0, 800.0, 240.0], [0.0, 0.0, 1.0]],
    "dist": [],
    "width": 640,
    "height": 480,
}
BASE_POSE = [[0.0, 1.0, 0.0, 3.0], [0.0, 0.0, 1.0, 40.0], [1.0, 0.0, 0.0, 18.0], [0.0, 0.0, 0.0, 1.0]]


def _document() -> dict:
    """A small valid dataset: 3 markers; frame "a" fully observed with a tracker, "b" partly observed, "c"
    image only. It carries unknown keys at the top level and in a frame."""
    return {
        "format": DATASET_FORMAT,
        "arm": {"length_mm": 200.0, "radius_mm": 10.0, "strains": ["twist", "bend_y"]},
        "camera": copy.deepcopy(PINHOLE),
        "markers_s_mm": [0.0, 100.0, 200.0],
        "base_pose": copy.deepcopy(BASE_POSE),
        "frames": [
            {
                "id": "a",
                "left_px": [[10.0, 20.0], [11.0, 21.0], [12.0, 22.0]],
                "right_px": [[30.0, 40.0], [31.0, 41.0], [32.0, 42.0]],
                "tracker": {"position_mm": [1.0, 2.0, 3.0], "quaternion_wxyz": [1.0, 0.0, 0.0, 0.0]},
                "inputs": {"bend_psi": 1.5, "twist_psi": 2},
            },
            {
                "id": "b",
                "left_px": [[1.0, 2.0], None, [3.0, 4.0]],
                "right_px": [None, None, [5.0, 6.0]],
                "inputs": {"bend_psi": 3.0},
            },
            {"id": "c", "image": "images/c.png", "note": "kept"},
        ],
        "source": {"written_by": "test_dataset.py"},
    }


def _write(folder: Path, doc: dict | str) -> Path:
    """Write ``doc`` (a dict, or raw text) as ``folder``/dataset.json next to the image frame "c" names."""
    (folder / "images").mkdir(parents=True, exist_ok=True)
    (folder / "images" / "c.png").write_bytes(b"not really a PNG")
    (folder / "dataset.json").write_text(doc if isinstance(doc, str) else json.dumps(doc))
    return folder


def _edited(path: tuple, value=None, *, delete: bool = False) -> dict:
    """``_document()`` with the entry at ``path`` (keys and indices) set to ``value`` or deleted."""
    doc = _document()
    *parents, last = path
    container = doc
    for step in parents:
        container = container[step]
    if delete:
        del container[last]
    else:
        container[last] = value
    return doc


def _refusal(tmp_path: Path, doc: dict | str) -> InputError:
    folder = _write(tmp_path / "ds", doc)
    with pytest.raises(InputError) as info:
        load_dataset(folder)
    return info.value


def _assert_names(error: InputError, tmp_path: Path, *, frame: str | None, key: str | None) -> None:
    """The refusal names dataset.json, the frame and the key, in its attributes and its message."""
    message = str(error)
    assert error.file == str(tmp_path / "ds" / "dataset.json")
    assert message.startswith(error.file)
    assert error.frame == frame
    assert error.key == key
    if frame is not None:
        assert f"frame {frame!r}" in message
    if key is not None:
        assert f"key {key!r}" in message


# --- valid datasets -----------------------------------------------------------------------------------------


@needs_conformance
def test_conformance_example_loads():
    dataset = load_dataset(CONFORMANCE)
    raw = json.loads((CONFORMANCE / "dataset.json").read_text())
    assert dataset.path == CONFORMANCE.resolve()
    assert dataset.num_frames == 16 and dataset.num_markers == 8
    assert dataset.arm.strains == ("twist", "bend_y") and dataset.arm.length_mm == 287.0
    assert dataset.camera is not None and dataset.camera_spec["model"] == "ocamcalib"
    np.testing.assert_array_equal(dataset.markers_s_mm, raw["markers_s_mm"])
    np.testing.assert_array_equal(dataset.base_pose, raw["base_pose"])
    assert dataset.frame_ids == tuple(frame["id"] for frame in raw["frames"])
    assert dataset.observations.shape == (16, 8, 2, 2) and dataset.observations.dtype == np.float64
    np.testing.assert_array_equal(dataset.observations[3, :, 0], raw["frames"][3]["left_px"])
    np.testing.assert_array_equal(dataset.observations[3, :, 1], raw["frames"][3]["right_px"])
    assert dataset.observed.shape == (16, 8, 2) and dataset.observed.all()
    assert dataset.has_edges.all() and dataset.has_tracker.all()
    assert dataset.images == (None,) * 16
    assert dataset.tracker_position_mm.shape == (16, 3)
    np.testing.assert_allclose(dataset.tracker_position_mm[5], raw["frames"][5]["tracker"]["position_mm"])
    np.testing.assert_allclose(np.linalg.norm(dataset.tracker_quaternion_wxyz, axis=1), 1.0, atol=1e-12)
    quaternion = raw["frames"][5]["tracker"]["quaternion_wxyz"]
    np.testing.assert_allclose(dataset.tracker_quaternion_wxyz[5], quaternion, atol=1e-9)
    assert set(dataset.inputs) == {"bend_psi", "twist_psi"}
    np.testing.assert_array_equal(dataset.inputs["twist_psi"],
                                  [frame["inputs"]["twist_psi"] for frame in raw["frames"]])


@needs_moss
def test_moss_sample_loads_with_its_image_and_unknown_keys():
    dataset = load_dataset(MOSS / "dataset.json")
    assert dataset.num_frames == 1 and dataset.num_markers == 8
    assert dataset.camera_spec["model"] == "pinhole"
    assert dataset.images == ((MOSS / "img.png").resolve(),)
    assert dataset.observed.all() and dataset.has_edges.tolist() == [True]
    assert dataset.has_tracker.tolist() == [False]
    np.testing.assert_array_equal(dataset.tracker_position_mm, np.zeros((1, 3)))
    np.testing.assert_array_equal(dataset.tracker_quaternion_wxyz, np.zeros((1, 4)))
    assert dataset.inputs == {}
    assert "source" in dataset.raw and dataset.raw["frames"][0]["mask"] == "mask.png"


def test_small_dataset_arrays_masks_tracker_and_inputs(tmp_path):
    dataset = load_dataset(_write(tmp_path / "ds", _document()))
    assert dataset.frame_ids == ("a", "b", "c")
    assert dataset.observations.shape == (3, 3, 2, 2) and dataset.observed.shape == (3, 3, 2)
    np.testing.assert_array_equal(dataset.observations[0, 2], [[12.0, 22.0], [32.0, 42.0]])
    # Nulls and frames without edge lists are masked out and hold 0.0, never NaN.
    np.testing.assert_array_equal(dataset.observed[1], [[True, False], [False, False], [True, True]])
    np.testing.assert_array_equal(dataset.observations[1, 1], np.zeros((2, 2)))
    np.testing.assert_array_equal(dataset.observations[1, 0, 1], [0.0, 0.0])
    assert not dataset.observed[2].any() and not dataset.observations[2].any()
    assert np.isfinite(dataset.observations).all()
    assert dataset.has_edges.tolist() == [True, True, False]
    assert dataset.images == (None, None, (tmp_path / "ds" / "images" / "c.png").resolve())
    assert dataset.has_tracker.tolist() == [True, False, False]
    np.testing.assert_array_equal(dataset.tracker_position_mm, [[1.0, 2.0, 3.0], [0, 0, 0], [0, 0, 0]])
    np.testing.assert_array_equal(dataset.tracker_quaternion_wxyz, [[1.0, 0, 0, 0], [0] * 4, [0] * 4])
    assert list(dataset.inputs) == ["bend_psi", "twist_psi"]
    np.testing.assert_array_equal(dataset.inputs["bend_psi"], [1.5, 3.0, np.nan])
    np.testing.assert_array_equal(dataset.inputs["twist_psi"], [2.0, np.nan, np.nan])
    assert dataset.raw["source"] == {"written_by": "test_dataset.py"}
    assert dataset.raw["frames"][2]["note"] == "kept"


def test_a_byte_order_mark_is_read_past(tmp_path):
    """A dataset.json saved with a UTF-8 byte-order mark (as some Windows editors do) reads as without one."""
    folder = _write(tmp_path / "ds", _document())
    (folder / "dataset.json").write_bytes(b"\xef\xbb\xbf" + (folder / "dataset.json").read_bytes())
    assert load_dataset(folder).frame_ids == ("a", "b", "c")


def test_accepts_null_or_absent_base_pose_and_null_optional_keys(tmp_path):
    doc = _edited(("base_pose",), None)
    doc["frames"][1].update(image=None, tracker=None, inputs=None)
    assert load_dataset(_write(tmp_path / "null", doc)).base_pose is None
    assert load_dataset(_write(tmp_path / "absent", _edited(("base_pose",), delete=True))).base_pose is None


def test_normalises_a_nearly_unit_quaternion(tmp_path):
    doc = _edited(("frames", 0, "tracker", "quaternion_wxyz"), [0.0, 0.0, 1.0005, 0.0])
    dataset = load_dataset(_write(tmp_path / "ds", doc))
    np.testing.assert_allclose(dataset.tracker_quaternion_wxyz[0], [0.0, 0.0, 1.0, 0.0], rtol=0, atol=1e-15)


def test_keeps_a_base_pose_within_rounding_of_a_rotation_as_given(tmp_path):
    pose = copy.deepcopy(BASE_POSE)
    pose[0][1] = 1.0 + 1e-8
    dataset = load_dataset(_write(tmp_path / "ds", _edited(("base_pose",), pose)))
    np.testing.assert_array_equal(dataset.base_pose, pose)


# --- refusals -----------------------------------------------------------------------------------------------


def test_refuses_a_missing_file(tmp_path):
    (tmp_path / "ds").mkdir()
    with pytest.raises(InputError, match="no such file") as info:
        load_dataset(tmp_path / "ds")
    _assert_names(info.value, tmp_path, frame=None, key=None)


def test_refuses_text_that_is_not_json_giving_line_and_column(tmp_path):
    error = _refusal(tmp_path, '{\n  "format": "softshape-dataset/1",\n  "arm": {,\n}')
    _assert_names(error, tmp_path, frame=None, key=None)
    assert "not valid JSON" in str(error) and "line 3, column 11" in str(error)


@pytest.mark.parametrize("doc", [[1, 2], "softshape"], ids=["list", "string"])
def test_refuses_a_top_level_that_is_not_an_object(tmp_path, doc):
    error = _refusal(tmp_path, json.dumps(doc))
    _assert_names(error, tmp_path, frame=None, key=None)


@pytest.mark.parametrize("doc, reason", [
    (_edited(("format",), "softshape-dataset/2"), f"expected {DATASET_FORMAT!r}"),
    (_edited(("format",), delete=True), "missing"),
], ids=["other_version", "missing"])
def test_refuses_a_wrong_format(tmp_path, doc, reason):
    error = _refusal(tmp_path, doc)
    _assert_names(error, tmp_path, frame=None, key="format")
    assert reason in str(error)


@pytest.mark.parametrize("path, key", [
    (("arm",), "arm"),
    (("camera",), "camera"),
    (("markers_s_mm",), "markers_s_mm"),
    (("frames",), "frames"),
    (("arm", "length_mm"), "arm.length_mm"),
    (("arm", "radius_mm"), "arm.radius_mm"),
    (("arm", "strains"), "arm.strains"),
], ids=["arm", "camera", "markers_s_mm", "frames", "arm.length_mm", "arm.radius_mm", "arm.strains"])
def test_refuses_a_missing_required_key(tmp_path, path, key):
    error = _refusal(tmp_path, _edited(path, delete=True))
    _assert_names(error, tmp_path, frame=None, key=key)
    assert "missing" in str(error)


@pytest.mark.parametrize("path, value, frame, key", [
    (("arm",), [200.0, 10.0], None, "arm"),
    (("arm", "length_mm"), "200", None, "arm.length_mm"),
    (("arm", "radius_mm"), True, None, "arm.radius_mm"),
    (("arm", "strains"), "twist", None, "arm.strains"),
    (("arm", "strains"), ["twist", 2], None, "arm.strains"),
    (("camera",), "pinhole", None, "camera"),
    (("markers_s_mm",), 100.0, None, "markers_s_mm"),
    (("markers_s_mm",), [0.0, "100", 200.0], None, "markers_s_mm"),
    (("base_pose",), "identity", None, "base_pose"),
    (("frames",), {"a": {}}, None, "frames"),
    (("frames", 1), ["b"], "#1", None),
    (("frames", 0, "left_px"), {"0": [1.0, 2.0]}, "a", "left_px"),
    (("frames", 2, "image"), 7, "c", "image"),
    (("frames", 0, "tracker"), [1.0, 2.0, 3.0], "a", "tracker"),
    (("frames", 0, "tracker", "position_mm"), "origin", "a", "tracker.position_mm"),
    (("frames", 0, "inputs"), [1.5, 2.0], "a", "inputs"),
], ids=["arm", "length_string", "radius_bool", "strains_string", "strain_number", "camera", "markers_number",
        "marker_string", "base_pose_string", "frames_object", "frame_list", "left_px_object", "image_number",
        "tracker_list", "position_string", "inputs_list"])
def test_refuses_a_wrong_type(tmp_path, path, value, frame, key):
    error = _refusal(tmp_path, _edited(path, value))
    _assert_names(error, tmp_path, frame=frame, key=key)
    assert "expected" in str(error)


@pytest.mark.parametrize("path, value, frame, key", [
    (("frames", 0, "left_px", 2, 0), float("nan"), "a", "left_px[2][0]"),
    (("markers_s_mm", 1), float("inf"), None, "markers_s_mm[1]"),
    (("base_pose", 1, 3), float("-inf"), None, "base_pose[1][3]"),
    (("camera", "K", 0, 0), float("nan"), None, "camera.K[0][0]"),
    (("frames", 0, "inputs", "bend_psi"), float("nan"), "a", "inputs.bend_psi"),
    (("frames", 0, "tracker", "quaternion_wxyz", 0), float("nan"), "a", "tracker.quaternion_wxyz[0]"),
    (("source", "written_by"), float("inf"), None, "source.written_by"),
    (("frames", 2, "note"), [0.0, float("nan")], "c", "note[1]"),
], ids=["edge", "marker", "translation", "camera", "input", "quaternion", "unknown_key", "unknown_frame_key"])
def test_refuses_non_finite_numbers_anywhere(tmp_path, path, value, frame, key):
    text = json.dumps(_edited(path, value))  # the NaN, Infinity, -Infinity literals Python's json reads
    assert "NaN" in text or "Infinity" in text
    error = _refusal(tmp_path, text)
    _assert_names(error, tmp_path, frame=frame, key=key)
    assert "finite" in str(error)


def test_refuses_a_number_too_large_for_a_float(tmp_path):
    text = json.dumps(_document()).replace('"bend_psi": 1.5', '"bend_psi": 1e999')
    _assert_names(_refusal(tmp_path, text), tmp_path, frame="a", key="inputs.bend_psi")


@pytest.mark.parametrize("markers, key, reason", [
    ([], "markers_s_mm", "at least one"),
    ([0.0, 100.0, 100.0], "markers_s_mm[2]", "increase strictly"),
    ([0.0, 150.0, 100.0], "markers_s_mm[2]", "increase strictly"),
    ([-1.0, 100.0, 200.0], "markers_s_mm[0]", "outside the arm"),
    ([0.0, 100.0, 200.5], "markers_s_mm[2]", "outside the arm"),
], ids=["empty", "repeated", "decreasing", "negative", "beyond_tip"])
def test_refuses_bad_markers(tmp_path, markers, key, reason):
    error = _refusal(tmp_path, _edited(("markers_s_mm",), markers))
    _assert_names(error, tmp_path, frame=None, key=key)
    assert reason in str(error)


@pytest.mark.parametrize("path, value, key", [
    (("frames", 0, "left_px"), [[10.0, 20.0], [11.0, 21.0]], "left_px"),
    (("frames", 0, "right_px"), [[1.0, 2.0]] * 4, "right_px"),
    (("frames", 1, "left_px", 2), [1.0], "left_px[2]"),
    (("frames", 1, "left_px", 2), [1.0, 2.0, 3.0], "left_px[2]"),
    (("frames", 1, "right_px", 0), ["1", "2"], "right_px[0]"),
    (("frames", 1, "right_px", 0), 5.0, "right_px[0]"),
    (("frames", 1, "right_px", 2), [True, 2.0], "right_px[2]"),
], ids=["short", "long", "one_number", "three_numbers", "strings", "scalar", "boolean"])
def test_refuses_bad_edge_lists(tmp_path, path, value, key):
    error = _refusal(tmp_path, _edited(path, value))
    frame = _document()["frames"][path[1]]["id"]
    _assert_names(error, tmp_path, frame=frame, key=key)


@pytest.mark.parametrize("present, missing", [("left_px", "right_px"), ("right_px", "left_px")])
def test_refuses_only_one_edge_list(tmp_path, present, missing):
    error = _refusal(tmp_path, _edited(("frames", 1, missing), delete=True))
    _assert_names(error, tmp_path, frame="b", key=missing)
    assert "both" in str(error)


@pytest.mark.parametrize("edit, frame", [
    ({"delete": True}, "#1"),
    ({"value": ""}, "#1"),
    ({"value": 7}, "#1"),
    ({"value": "a"}, "#1"),
], ids=["missing", "empty", "not_a_string", "duplicate"])
def test_refuses_a_bad_frame_id(tmp_path, edit, frame):
    error = _refusal(tmp_path, _edited(("frames", 1, "id"), **edit))
    _assert_names(error, tmp_path, frame=frame, key="id")


def test_duplicate_id_names_the_first_frame_with_it(tmp_path):
    assert "frame #0" in str(_refusal(tmp_path, _edited(("frames", 1, "id"), "a")))


def test_refuses_no_frames(tmp_path):
    error = _refusal(tmp_path, _edited(("frames",), []))
    _assert_names(error, tmp_path, frame=None, key="frames")


def test_refuses_a_frame_with_neither_edges_nor_image(tmp_path):
    error = _refusal(tmp_path, _edited(("frames", 2, "image"), delete=True))
    _assert_names(error, tmp_path, frame="c", key="image")


@pytest.mark.parametrize("image", ["images/missing.png", "images", ""], ids=["missing", "folder", "empty"])
def test_refuses_an_image_that_does_not_exist(tmp_path, image):
    error = _refusal(tmp_path, _edited(("frames", 2, "image"), image))
    _assert_names(error, tmp_path, frame="c", key="image")


def _pose_with(**entries) -> list:
    pose = copy.deepcopy(BASE_POSE)
    for name, value in entries.items():
        row, col = int(name[1]), int(name[2])
        pose[row][col] = value
    return pose


@pytest.mark.parametrize("pose, reason", [
    (BASE_POSE[:3], "4x4"),
    ([row[:3] for row in BASE_POSE], "4x4"),
    (_pose_with(e30=0.5), "bottom row"),
    (_pose_with(e33=2.0), "bottom row"),
    (_pose_with(e01=1.01), "not a rotation"),
    (_pose_with(e01=1.0 + 1e-5), "not a rotation"),
    (_pose_with(e01=-1.0), "not a rotation"),
    ([[2.0 * x for x in row[:3]] + row[3:] for row in BASE_POSE[:3]] + [BASE_POSE[3]], "not a rotation"),
], ids=["3_rows", "3_columns", "bottom_row", "bottom_corner", "skewed", "beyond_tolerance", "reflection",
        "scaled"])
def test_refuses_a_base_pose_that_is_not_a_rigid_transform(tmp_path, pose, reason):
    error = _refusal(tmp_path, _edited(("base_pose",), pose))
    _assert_names(error, tmp_path, frame=None, key="base_pose")
    assert reason in str(error)


@pytest.mark.parametrize("path, edit, key", [
    (("position_mm",), {"delete": True}, "tracker.position_mm"),
    (("quaternion_wxyz",), {"delete": True}, "tracker.quaternion_wxyz"),
    (("position_mm",), {"value": [1.0, 2.0]}, "tracker.position_mm"),
    (("quaternion_wxyz",), {"value": [1.0, 0.0, 0.0]}, "tracker.quaternion_wxyz"),
    (("quaternion_wxyz",), {"value": [1.01, 0.0, 0.0, 0.0]}, "tracker.quaternion_wxyz"),
    (("quaternion_wxyz",), {"value": [0.0, 0.0, 0.0, 0.0]}, "tracker.quaternion_wxyz"),
], ids=["no_position", "no_quaternion", "short_position", "short_quaternion", "norm_1.01", "zero_quaternion"])
def test_refuses_a_bad_tracker(tmp_path, path, edit, key):
    error = _refusal(tmp_path, _edited(("frames", 0, "tracker", *path), **edit))
    _assert_names(error, tmp_path, frame="a", key=key)


@pytest.mark.parametrize("value", ["8.3", True, None, [8.3]], ids=["string", "boolean", "null", "list"])
def test_refuses_an_input_that_is_not_a_number(tmp_path, value):
    error = _refusal(tmp_path, _edited(("frames", 1, "inputs", "bend_psi"), value))
    _assert_names(error, tmp_path, frame="b", key="inputs.bend_psi")


@pytest.mark.parametrize("key, value", [
    ("length_mm", -200.0), ("radius_mm", 0.0), ("strains", []), ("strains", ["twist", "stretch"]),
], ids=["negative_length", "zero_radius", "no_strains", "unknown_strain"])
def test_refuses_a_bad_arm_naming_the_file(tmp_path, key, value):
    error = _refusal(tmp_path, _edited(("arm", key), value))
    _assert_names(error, tmp_path, frame=None, key=f"arm.{key}")


def test_refuses_a_bad_camera_under_a_camera_key(tmp_path):
    error = _refusal(tmp_path, _edited(("camera", "K"), [[800.0, 0.0], [0.0, 800.0]]))
    assert error.file == str(tmp_path / "ds" / "dataset.json") and error.frame is None
    assert error.key.startswith("camera")


def test_refuses_a_missing_camera_file(tmp_path):
    error = _refusal(tmp_path, _edited(("camera",), {"model": "ocamcalib", "file": "calib_results.txt"}))
    assert error.file == str(tmp_path / "ds" / "dataset.json") and error.frame is None
    assert error.key == "camera.file"
    assert "calib_results.txt" in str(error)


def test_refuses_a_malformed_camera_file_naming_both_files(tmp_path):
    (tmp_path / "ds").mkdir()
    (tmp_path / "ds" / "calib_results.txt").write_text("#only a comment and one line\n5 -298.3 0 0.001\n")
    error = _refusal(tmp_path, _edited(("camera",), {"model": "ocamcalib", "file": "calib_results.txt"}))
    assert error.file == str(tmp_path / "ds" / "dataset.json") and error.key == "camera.file"
    assert str(tmp_path / "ds" / "calib_results.txt") in str(error)


# --- saving -------------------------------------------------------------------------------------------------


def _assert_same_arrays(a, b):
    assert a.frame_ids == b.frame_ids
    for name in ("markers_s_mm", "observations", "observed", "has_edges", "tracker_position_mm",
                 "tracker_quaternion_wxyz", "has_tracker"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    assert a.inputs.keys() == b.inputs.keys()
    for name in a.inputs:
        np.testing.assert_array_equal(a.inputs[name], b.inputs[name])
    assert a.arm == b.arm and a.camera_spec == b.camera_spec


def test_save_round_trip_with_a_new_base_pose_keeps_everything_else(tmp_path):
    source = _write(tmp_path / "ds", _document())
    before = (source / "dataset.json").read_text()
    dataset = load_dataset(source)
    new_pose = np.array(BASE_POSE)[[1, 2, 0, 3]]
    new_pose[:3, 3] = [-5.0, 0.25, 300.0]

    out = save_dataset(dataset, tmp_path / "calibrated", base_pose=new_pose)
    copied = load_dataset(out)

    assert out == (tmp_path / "calibrated").resolve()
    np.testing.assert_array_equal(copied.base_pose, new_pose)
    _assert_same_arrays(copied, dataset)
    assert copied.images[2] == (out / "images" / "c.png").resolve()
    assert copied.images[2].read_bytes() == dataset.images[2].read_bytes()
    assert copied.raw["source"] == dataset.raw["source"] and copied.raw["frames"][2]["note"] == "kept"
    assert (source / "dataset.json").read_text() == before
    np.testing.assert_array_equal(dataset.base_pose, BASE_POSE)


def test_with_base_pose_returns_a_checked_copy(tmp_path):
    dataset = load_dataset(_write(tmp_path / "ds", _document()))
    assert dataset.with_base_pose(None).base_pose is None
    np.testing.assert_array_equal(dataset.base_pose, BASE_POSE)
    with pytest.raises(InputError, match="not a rotation") as info:
        dataset.with_base_pose(np.diag([1.0, 1.0, -1.0, 1.0]))
    assert info.value.key == "base_pose"
    with pytest.raises(InputError, match="4x4"):
        dataset.with_base_pose([[1.0, 0.0], [0.0]])
    with pytest.raises(InputError, match="finite"):
        dataset.with_base_pose(np.full((4, 4), np.nan))


@needs_conformance
def test_save_copies_the_camera_file(tmp_path):
    dataset = load_dataset(CONFORMANCE)
    out = save_dataset(dataset, tmp_path / "copy")
    assert (out / "calib_results.txt").read_bytes() == (CONFORMANCE / "calib_results.txt").read_bytes()
    assert not (out / "truth.json").exists()
    copied = load_dataset(out)
    _assert_same_arrays(copied, dataset)
    np.testing.assert_array_equal(copied.base_pose, dataset.base_pose)


def test_save_replaces_an_empty_folder_or_a_previous_dataset(tmp_path):
    dataset = load_dataset(_write(tmp_path / "ds", _document()))
    out = tmp_path / "out"
    out.mkdir()
    save_dataset(dataset, out, base_pose=None)
    (out / "stale.txt").write_text("from the previous save")
    save_dataset(dataset, out)
    assert not (out / "stale.txt").exists()
    np.testing.assert_array_equal(load_dataset(out).base_pose, BASE_POSE)
    assert sorted(path.name for path in tmp_path.iterdir()) == ["ds", "out"]


def test_save_refuses_to_overwrite_the_source_or_a_folder_holding_it(tmp_path):
    source = _write(tmp_path / "ds", _document())
    dataset = load_dataset(source)
    for out in (source, source / "images" / "..", tmp_path):
        with pytest.raises(InputError, match="being copied"):
            save_dataset(dataset, out)
    assert load_dataset(source).num_frames == 3


def test_save_refuses_a_non_empty_folder_that_is_not_a_dataset(tmp_path):
    dataset = load_dataset(_write(tmp_path / "ds", _document()))
    (tmp_path / "notes").mkdir()
    (tmp_path / "notes" / "thesis.tex").write_text("precious")
    with pytest.raises(InputError, match="not a softshape dataset") as info:
        save_dataset(dataset, tmp_path / "notes")
    assert info.value.file == str(tmp_path / "notes")
    assert (tmp_path / "notes" / "thesis.tex").read_text() == "precious"


def test_save_refuses_a_bad_base_pose_and_writes_nothing(tmp_path):
    dataset = load_dataset(_write(tmp_path / "ds", _document()))
    with pytest.raises(InputError, match="base_pose"):
        save_dataset(dataset, tmp_path / "out", base_pose=2.0 * np.eye(4))
    assert not (tmp_path / "out").exists()


def test_a_failing_save_leaves_nothing_behind(tmp_path):
    dataset = load_dataset(_write(tmp_path / "ds", _document()))
    dataset.images[2].unlink()  # the copy of frame "c"'s image will fail half-way through the save
    with pytest.raises(InputError, match="could not write") as info:
        save_dataset(dataset, tmp_path / "out")
    assert info.value.file == str(tmp_path / "out")
    assert sorted(path.name for path in tmp_path.iterdir()) == ["ds"]


def test_a_failing_save_keeps_the_previous_dataset(tmp_path):
    dataset = load_dataset(_write(tmp_path / "ds", _document()))
    save_dataset(dataset, tmp_path / "out", base_pose=None)
    previous = (tmp_path / "out" / "dataset.json").read_text()
    dataset.images[2].unlink()
    with pytest.raises(InputError):
        save_dataset(dataset, tmp_path / "out")
    assert (tmp_path / "out" / "dataset.json").read_text() == previous
    assert sorted(path.name for path in tmp_path.iterdir()) == ["ds", "out"]


def test_a_replaced_folder_is_whole_or_as_it_was(tmp_path, monkeypatch):
    """``replaced_folder``: a new folder appears whole, an earlier one is replaced whole, and a failure while
    building (or while moving the new folder in) leaves the earlier one as it was, with no hidden sibling left."""
    out = tmp_path / "out"
    with replaced_folder(out) as building:
        assert not out.exists() and building.is_dir() and not any(building.iterdir())
        (building / "a.txt").write_text("first")
    assert sorted(p.name for p in out.iterdir()) == ["a.txt"]
    umask = os.umask(0)
    os.umask(umask)
    assert out.stat().st_mode & 0o777 == 0o777 & ~umask  # (not the 0700 of a temporary folder)
    with replaced_folder(out) as building:
        (building / "b.txt").write_text("second")
    assert sorted(p.name for p in out.iterdir()) == ["b.txt"]

    with pytest.raises(RuntimeError), replaced_folder(out) as building:
        (building / "c.txt").write_text("third")
        raise RuntimeError("failed while building")
    original = Path.rename

    def refused(self, target):
        if Path(target) == out and self.name == "new":  # (the new folder's move; putting back the old one works)
            raise OSError("the move in failed")
        return original(self, target)

    monkeypatch.setattr(Path, "rename", refused)
    with pytest.raises(OSError, match="move in"), replaced_folder(out) as building:
        (building / "d.txt").write_text("fourth")
    assert sorted(p.name for p in out.iterdir()) == ["b.txt"] and (out / "b.txt").read_text() == "second"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]
    monkeypatch.undo()
    monkeypatch.chdir(out)  # (replacing the folder one stands in, by ".")
    with replaced_folder(".") as building:
        (building / "e.txt").write_text("fifth")
    assert sorted(p.name for p in out.iterdir()) == ["e.txt"] and sorted(p.name for p in tmp_path.iterdir()) == ["out"]


# --- radius profiles (arm.radius_mm as [s_mm, r_mm] knots) ---------------------------------------------------

STEPPED = [[0, 6.0], [80.0, 6.0], [80.0, 4.0], [150.0, 3.0], [200.0, 3.0]]


def test_reads_a_radius_profile_and_writes_it_back(tmp_path):
    dataset = load_dataset(_write(tmp_path / "ds", _edited(("arm", "radius_mm"), STEPPED)))
    arm = dataset.arm
    assert arm.radius_mm == ((0.0, 6.0), (80.0, 6.0), (80.0, 4.0), (150.0, 3.0), (200.0, 3.0))
    assert not arm.constant_radius and arm.max_radius_mm == 6.0
    hash(arm)  # static: it keys compiled programs
    np.testing.assert_allclose(arm.radius_at(np.array([0.0, 40.0, 79.0, 81.0, 115.0, 150.0, 200.0])),
                               [6.0, 6.0, 6.0, 4.0 - 1.0 / 70.0, 3.5, 3.0, 3.0], rtol=0, atol=1e-12)
    assert arm.as_json()["radius_mm"] == [[0.0, 6.0], [80.0, 6.0], [80.0, 4.0], [150.0, 3.0], [200.0, 3.0]]
    out = save_dataset(dataset, tmp_path / "copy")
    assert json.loads((out / "dataset.json").read_text())["arm"]["radius_mm"] == STEPPED
    assert load_dataset(out).arm == arm


def test_a_constant_radius_stays_a_number(tmp_path):
    arm = load_dataset(_write(tmp_path / "ds", _document())).arm
    assert arm.radius_mm == 10.0 and isinstance(arm.radius_mm, float) and arm.constant_radius
    assert arm.max_radius_mm == 10.0 and arm.as_json()["radius_mm"] == 10.0
    np.testing.assert_array_equal(arm.radius_at(np.zeros((2, 3))), np.full((2, 3), 10.0))


@pytest.mark.parametrize("value, words", [
    ([[0.0, 6.0], [120.0, 5.0], [100.0, 4.0], [200.0, 3.0]], "must not decrease"),
    ([[5.0, 6.0], [200.0, 3.0]], "from s = 0"),
    ([[0.0, 6.0], [190.0, 3.0]], "to s = length_mm"),
    ([[0.0, 6.0], [200.0, 0.0]], "positive"),
    ([[0.0, 6.0], [100.0, -1.0], [200.0, 3.0]], "positive"),
    ([[0.0, 6.0, 1.0], [200.0, 3.0, 1.0]], "[s_mm, r_mm]"),
    ([[0.0, 6.0]], "two or more"),
    ([6.0, 3.0], "[s_mm, r_mm]"),
    ([[0.0, "6"], [200.0, 3.0]], "[s_mm, r_mm]"),
    ("6 mm", "a number or a radius profile"),
    ({"0": 6.0}, "a number or a radius profile"),
], ids=["decreasing", "not_from_0", "not_to_length", "zero_radius", "negative_radius", "three_numbers",
        "one_knot", "flat_list", "string_radius", "string", "object"])
def test_refuses_a_malformed_radius_profile_naming_the_file_and_key(tmp_path, value, words):
    error = _refusal(tmp_path, _edited(("arm", "radius_mm"), value))
    _assert_names(error, tmp_path, frame=None, key="arm.radius_mm")
    assert words in str(error)


def test_refuses_a_non_finite_radius_knot(tmp_path):
    text = json.dumps(_edited(("arm", "radius_mm"), [[0.0, 6.0], [200.0, 3.0]])).replace("3.0]]", "NaN]]")
    error = _refusal(tmp_path, text)
    assert error.file == str(tmp_path / "ds" / "dataset.json") and error.key.startswith("arm.radius_mm")
