"""Cameras from OpenCV, ROS and Kalibr calibration files, against OpenCV's own projection (``cv2.projectPoints``,
``cv2.fisheye.projectPoints``) to 1e-6 px; the files written as those tools write them (OpenCV's with
``cv2.FileStorage``, ROS's and Kalibr's as their YAML text)."""

import json
import shutil

import cv2
import numpy as np
import pytest

from softshape_jax import InputError, load_dataset, save_dataset
from softshape_jax.camera import KannalaBrandt, Pinhole, camera_to_dict, load_camera

K = np.array([[812.4, 0.0, 641.7], [0.0, 809.9, 478.2], [0.0, 0.0, 1.0]])
RADTAN = np.array([-0.213, 0.087, 6e-4, -4e-4, -0.011])
EQUIDISTANT = np.array([0.031, -0.012, 0.004, -8e-4])
FULL = np.r_[RADTAN, 0.012, -0.004, 0.0015, 2e-4, -1e-4, 3e-4, 1.5e-4, 0.004, -0.003]
"""OpenCV's whole vector: radial-tangential, rational (k4 k5 k6), thin prism (s1..s4) and tilt (tau_x, tau_y)."""
SIZE = (1280, 960)


def _points(count: int = 200) -> np.ndarray:
    rng = np.random.default_rng(4)
    xy = rng.uniform(-0.55, 0.55, (count, 2))
    depth = rng.uniform(150.0, 600.0, count)
    return np.column_stack([xy * depth[:, None], depth])


def _assert_projects_as_opencv(camera, fisheye: bool, K_=K, D=None):
    points = _points()
    zero = np.zeros(3)
    if fisheye:
        expected, _ = cv2.fisheye.projectPoints(points[:, None], zero, zero, K_, EQUIDISTANT if D is None else D)
    else:
        expected, _ = cv2.projectPoints(points, zero, zero, K_, RADTAN if D is None else D)
    np.testing.assert_allclose(np.asarray(camera.project(points)), expected.reshape(-1, 2), rtol=0, atol=1e-6)


def _write_opencv(path, coefficients, fisheye=False):
    storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    storage.write("calibration_time", "Fri Dec 25 06:00:00 2026")
    storage.write("image_width", SIZE[0])
    storage.write("image_height", SIZE[1])
    storage.write("flags", 0)
    if fisheye:
        storage.write("fisheye_model", 1)
    storage.write("camera_matrix", K)
    storage.write("distortion_coefficients", np.asarray(coefficients).reshape(-1, 1))
    storage.write("avg_reprojection_error", 0.21)
    storage.release()
    return path


ROS = """image_width: 1280
image_height: 960
camera_name: arm_camera
camera_matrix:
  rows: 3
  cols: 3
  data: [{K}]
distortion_model: {model}
distortion_coefficients:
  rows: 1
  cols: {count}
  data: [{D}]
rectification_matrix:
  rows: 3
  cols: 3
  data: [1, 0, 0, 0, 1, 0, 0, 0, 1]
projection_matrix:
  rows: 3
  cols: 4
  data: [812.4, 0, 641.7, 0, 0, 809.9, 478.2, 0, 0, 0, 1, 0]
"""

KALIBR = """cam0:
  camera_model: pinhole
  intrinsics: [812.4, 809.9, 641.7, 478.2]
  distortion_model: radtan
  distortion_coeffs: [-0.213, 0.087, 0.0006, -0.0004]
  resolution: [1280, 960]
  rostopic: /cam0/image_raw
cam1:
  T_cn_cnm1:
  - [0.0, 0.0, 1.0, 0.1]
  - [0.0, 1.0, 0.0, 0.0]
  - [-1.0, 0.0, 0.0, 0.1]
  - [0.0, 0.0, 0.0, 1.0]
  camera_model: pinhole
  intrinsics: [812.4, 809.9, 641.7, 478.2]
  distortion_model: equidistant
  distortion_coeffs: [0.031, -0.012, 0.004, -0.0008]
  resolution: [1280, 960]
  rostopic: /cam1/image_raw
"""


def _ros(path, model, coefficients):
    text = ROS.format(K=", ".join(map(repr, K.ravel().tolist())), model=model, count=len(coefficients),
                      D=", ".join(map(repr, np.asarray(coefficients).tolist())))
    path.write_text(text)
    return path


@pytest.mark.parametrize("suffix", [".yml", ".xml"])
def test_an_opencv_file_projects_as_opencv(tmp_path, suffix):
    _write_opencv(tmp_path / f"camera{suffix}", RADTAN)
    camera = load_camera({"model": "opencv_yaml", "file": f"camera{suffix}"}, tmp_path)
    assert isinstance(camera, Pinhole) and (camera.width, camera.height) == SIZE
    _assert_projects_as_opencv(camera, fisheye=False)


def test_an_opencv_fisheye_file_projects_as_cv2_fisheye(tmp_path):
    _write_opencv(tmp_path / "fisheye.yml", EQUIDISTANT, fisheye=True)
    camera = load_camera({"model": "opencv_yaml", "file": "fisheye.yml"}, tmp_path)
    assert isinstance(camera, KannalaBrandt)
    _assert_projects_as_opencv(camera, fisheye=True)


@pytest.mark.parametrize("count", [8, 12, 14])
def test_opencv_s_rational_thin_prism_and_tilt_terms_project_as_opencv(tmp_path, count):
    """The 8-, 12- and 14-coefficient vectors of ``cv2.calibrateCamera`` (CALIB_RATIONAL_MODEL, THIN_PRISM_MODEL,
    TILTED_MODEL), read from OpenCV's own file, and written back as a camera object of the same length."""
    _write_opencv(tmp_path / "full.yml", FULL[:count])
    camera = load_camera({"model": "opencv_yaml", "file": "full.yml"}, tmp_path)
    _assert_projects_as_opencv(camera, fisheye=False, D=FULL[:count])
    written = camera_to_dict(camera)
    assert len(written["dist"]) == count
    _assert_projects_as_opencv(load_camera(written, tmp_path), fisheye=False, D=FULL[:count])
    rays = np.asarray(camera.unproject(camera.project(_points())))
    np.testing.assert_allclose(rays, _points() / np.linalg.norm(_points(), axis=1, keepdims=True), atol=1e-9)


@pytest.mark.parametrize("model, coefficients, fisheye", [("plumb_bob", RADTAN, False),
                                                          ("rational_polynomial", FULL[:8], False),
                                                          ("equidistant", EQUIDISTANT, True)])
def test_a_ros_camera_info_projects_as_opencv(tmp_path, model, coefficients, fisheye):
    _ros(tmp_path / "camera_info.yaml", model, coefficients)
    camera = load_camera({"model": "ros_yaml", "file": "camera_info.yaml"}, tmp_path)
    _assert_projects_as_opencv(camera, fisheye=fisheye, D=None if model == "plumb_bob" else coefficients)


def test_a_kalibr_camchain_s_cameras_project_as_opencv(tmp_path):
    (tmp_path / "camchain.yaml").write_text(KALIBR)
    radtan = load_camera({"model": "kalibr_yaml", "file": "camchain.yaml", "camera": "cam0"}, tmp_path)
    _assert_projects_as_opencv(radtan, fisheye=False, D=RADTAN[:4])
    fisheye = load_camera({"model": "kalibr_yaml", "file": "camchain.yaml", "camera": "cam1"}, tmp_path)
    _assert_projects_as_opencv(fisheye, fisheye=True)


def test_a_dataset_with_a_ros_camera_loads_and_its_copy_carries_the_file(tmp_path):
    folder = tmp_path / "ds"
    folder.mkdir()
    _ros(folder / "camera_info.yaml", "plumb_bob", RADTAN)
    document = {"format": "softshape-dataset/1",
                "arm": {"length_mm": 287.0, "radius_mm": 12.0, "strains": ["twist", "bend_y"]},
                "camera": {"model": "ros_yaml", "file": "camera_info.yaml"}, "base_pose": np.eye(4).tolist(),
                "markers_s_mm": [0.0, 287.0],
                "frames": [{"id": "a", "left_px": [[600.0, 400.0], None], "right_px": [[640.0, 400.0], None]}]}
    (folder / "dataset.json").write_text(json.dumps(document))
    dataset = load_dataset(folder)
    assert isinstance(dataset.camera, Pinhole)
    copy = save_dataset(dataset, tmp_path / "copy")
    assert (copy / "camera_info.yaml").read_text() == (folder / "camera_info.yaml").read_text()
    np.testing.assert_array_equal(np.asarray(load_dataset(copy).camera.K), np.asarray(dataset.camera.K))


def test_what_the_model_cannot_represent_is_refused_naming_the_file(tmp_path):
    _write_opencv(tmp_path / "seven.yml", FULL[:7])
    with pytest.raises(InputError, match="7 distortion coefficients.*k4 k5 k6") as refused:
        load_camera({"model": "opencv_yaml", "file": "seven.yml"}, tmp_path)
    assert "seven.yml" in str(refused.value)
    _ros(tmp_path / "unknown.yaml", "fov", [0.9])
    with pytest.raises(InputError, match="'fov'.*rational_polynomial"):
        load_camera({"model": "ros_yaml", "file": "unknown.yaml"}, tmp_path)
    (tmp_path / "words.yaml").write_text(ROS.format(K="a, b, c, d, e, f, g, h, i", model="plumb_bob", count=1, D="0"))
    with pytest.raises(InputError, match="camera_matrix"):
        load_camera({"model": "ros_yaml", "file": "words.yaml"}, tmp_path)
    (tmp_path / "camchain.yaml").write_text(KALIBR)
    with pytest.raises(InputError, match="no camera 'cam2'.*cam0"):
        load_camera({"model": "kalibr_yaml", "file": "camchain.yaml", "camera": "cam2"}, tmp_path)
    with pytest.raises(InputError, match="camera.camera"):
        load_camera({"model": "kalibr_yaml", "file": "camchain.yaml"}, tmp_path)
    storage = cv2.FileStorage(str(tmp_path / "partial.yml"), cv2.FILE_STORAGE_WRITE)
    storage.write("camera_matrix", K)
    storage.release()
    with pytest.raises(InputError, match="distortion_coefficients"):
        load_camera({"model": "opencv_yaml", "file": "partial.yml"}, tmp_path)
    shutil.copy(tmp_path / "camchain.yaml", tmp_path / "not_opencv.yml")
    with pytest.raises(InputError):
        load_camera({"model": "opencv_yaml", "file": "not_opencv.yml"}, tmp_path)


def test_camera_import_writes_a_camera_object_that_projects_the_same(tmp_path, capsys):
    from softshape_jax import cli

    (tmp_path / "camchain.yaml").write_text(KALIBR)
    out = tmp_path / "cam1.json"
    assert cli.main(["camera", "import", str(tmp_path / "camchain.yaml"), "--format", "kalibr", "--camera", "cam1",
                     "--out", str(out)]) == 0
    assert "wrote the kannala_brandt camera (1280 x 960)" in capsys.readouterr().out
    _assert_projects_as_opencv(load_camera(out), fisheye=True)
    assert cli.main(["camera", "import", str(tmp_path / "camchain.yaml"), "--format", "kalibr",
                     "--out", str(tmp_path / "refused.json")]) == 2
    assert capsys.readouterr().err.count("\n") == 1 and not (tmp_path / "refused.json").exists()
