"""Cameras from the calibration files of common tools (dataset-format.md, "Camera objects"): OpenCV's
``FileStorage`` YAML or XML (``opencv_yaml``), ROS ``camera_info`` YAML (``ros_yaml``) and Kalibr camchain YAML
(``kalibr_yaml``), each a pinhole with OpenCV's distortion (radial-tangential, and the rational, thin-prism and tilt
terms of an 8, 12 or 14-coefficient vector) or an equidistant fisheye (Kannala-Brandt, as ``cv2.fisheye``). Any
other distortion model is refused, naming the file.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .._errors import InputError
from ._kannala_brandt import KannalaBrandt, kannala_brandt_from_opencv
from ._pinhole import DIST_LENGTHS, DIST_NAMES, Pinhole, pinhole_from_opencv


def _pinhole_or_fisheye(K, coefficients, width, height, fisheye: bool) -> Pinhole | KannalaBrandt:
    coefficients = np.asarray(coefficients, np.float64).ravel()
    if fisheye:
        return kannala_brandt_from_opencv(K, coefficients, width, height)
    if coefficients.size not in DIST_LENGTHS:
        raise InputError(f"{coefficients.size} distortion coefficients: expected {DIST_NAMES}",
                         key="distortion_coefficients")
    return pinhole_from_opencv(K, coefficients, width, height)


def read_opencv_yaml(path: str | Path) -> Pinhole | KannalaBrandt:
    """A camera from an OpenCV ``FileStorage`` file (YAML or XML) as OpenCV's calibration sample writes it:
    ``camera_matrix``, ``distortion_coefficients``, ``image_width``, ``image_height``; a fisheye camera where the
    file says so (``fisheye_model`` non-zero, or ``distortion_model`` ``fisheye`` / ``equidistant``).

    Raises ``InputError`` naming the file and the missing or malformed node.
    """
    import cv2

    path = Path(path)
    try:
        storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except (cv2.error, SystemError) as error:  # (OpenCV's Python binding raises SystemError on a parse error)
        reason = getattr(error.__cause__, "msg", None) or getattr(error, "msg", None) or "it does not parse"
        raise InputError(f"not an OpenCV FileStorage file ({reason.strip()})", file=str(path)) from None
    try:
        if not storage.isOpened():
            raise InputError("not an OpenCV FileStorage file", file=str(path))

        def node(name: str):
            found = storage.getNode(name)
            if found.empty():
                raise InputError("missing, required for an opencv_yaml camera", file=str(path), key=name)
            return found

        K = node("camera_matrix").mat()
        coefficients = node("distortion_coefficients").mat()
        if K is None or coefficients is None:
            raise InputError("expected a matrix (!!opencv-matrix)", file=str(path),
                             key="camera_matrix" if K is None else "distortion_coefficients")
        model = storage.getNode("distortion_model")
        fisheye = (not storage.getNode("fisheye_model").empty() and storage.getNode("fisheye_model").real() != 0) or (
            not model.empty() and model.string().lower() in ("fisheye", "equidistant"))
        size = [node(name).real() for name in ("image_width", "image_height")]
        return _in_file(path, _pinhole_or_fisheye, K, coefficients, *(int(round(v)) for v in size), fisheye)
    finally:
        storage.release()


def read_ros_yaml(path: str | Path) -> Pinhole | KannalaBrandt:
    """A camera from a ROS ``camera_info`` YAML (the ``camera_calibration`` package's output): ``camera_matrix``
    and ``distortion_coefficients`` (``rows``, ``cols``, ``data``), ``distortion_model`` ``plumb_bob`` or
    ``rational_polynomial`` (pinhole) or ``equidistant`` (fisheye), ``image_width``, ``image_height``."""
    doc = _yaml(path)
    model = _entry(doc, "distortion_model", path)
    if model not in ("plumb_bob", "rational_polynomial", "equidistant"):
        raise InputError(f"distortion model {model!r}: expected 'plumb_bob', 'rational_polynomial' or 'equidistant'",
                         file=str(path), key="distortion_model")
    K = np.asarray(_matrix(doc, "camera_matrix", path), np.float64).reshape(3, 3)
    coefficients = _matrix(doc, "distortion_coefficients", path)
    size = [_entry(doc, name, path) for name in ("image_width", "image_height")]
    return _in_file(path, _pinhole_or_fisheye, K, coefficients, *size, model == "equidistant")


def read_kalibr_yaml(path: str | Path, camera: str) -> Pinhole | KannalaBrandt:
    """Camera ``camera`` (e.g. ``cam0``) of a Kalibr camchain YAML: ``camera_model`` ``pinhole``, ``intrinsics``
    ``[fu, fv, pu, pv]``, ``distortion_model`` ``radtan`` (``[k1, k2, r1, r2]``, OpenCV's ``k1 k2 p1 p2``) or
    ``equidistant`` (``[k1, k2, k3, k4]``, ``cv2.fisheye``'s), ``resolution`` ``[width, height]``."""
    doc = _yaml(path)
    entry = doc.get(camera) if isinstance(doc, dict) else None
    if not isinstance(entry, dict):
        names = sorted(doc) if isinstance(doc, dict) else []
        raise InputError(f"no camera {camera!r} in the camchain (it has {names})", file=str(path), key="camera")
    if _entry(entry, "camera_model", path) != "pinhole":
        raise InputError(f"camera model {entry['camera_model']!r}: expected 'pinhole'", file=str(path),
                         key=f"{camera}.camera_model")
    model = _entry(entry, "distortion_model", path)
    if model not in ("radtan", "equidistant"):
        raise InputError(f"distortion model {model!r}: expected 'radtan' or 'equidistant'", file=str(path),
                         key=f"{camera}.distortion_model")
    fu, fv, pu, pv = _numbers(entry, "intrinsics", 4, path)
    width, height = _numbers(entry, "resolution", 2, path)
    coefficients = _numbers(entry, "distortion_coeffs", 4, path)
    K = [[fu, 0.0, pu], [0.0, fv, pv], [0.0, 0.0, 1.0]]
    return _in_file(path, _pinhole_or_fisheye, K, coefficients, int(width), int(height), model == "equidistant")


def _in_file(path, build, *args):
    """``build(*args)``, its refusals naming ``path``."""
    try:
        return build(*args)
    except InputError as error:
        raise InputError(error.reason, file=str(path), key=error.key) from None


def _yaml(path: str | Path):
    import yaml

    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
        # (a YAML 1.0 directive, which OpenCV writes and PyYAML does not read, is dropped)
        return yaml.safe_load(text[text.index("\n") + 1:] if text.startswith("%YAML:1.0") else text)
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as error:
        raise InputError(f"cannot read the YAML: {error}", file=str(path)) from None


def _entry(doc, name: str, path):
    if not isinstance(doc, dict) or name not in doc:
        raise InputError("missing", file=str(path), key=name)
    return doc[name]


def _matrix(doc, name: str, path) -> list[float]:
    entry = _entry(doc, name, path)
    data = entry.get("data") if isinstance(entry, dict) else None
    if not _finite_numbers(data):
        raise InputError(f"expected a matrix with rows, cols and data (numbers), got {entry!r}", file=str(path),
                         key=name)
    return [float(v) for v in data]


def _numbers(doc, name: str, count: int, path) -> list[float]:
    values = _entry(doc, name, path)
    if not _finite_numbers(values) or len(values) != count:
        raise InputError(f"expected {count} numbers, got {values!r}", file=str(path), key=name)
    return [float(v) for v in values]


def _finite_numbers(values) -> bool:
    return isinstance(values, list) and all(isinstance(v, (int, float)) and not isinstance(v, bool)
                                            and np.isfinite(v) for v in values)
