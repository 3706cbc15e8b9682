"""Camera objects of a dataset (dataset-format.md, "Camera objects") and camera files."""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from .._errors import InputError, absolute_path
from ._calibration_files import read_kalibr_yaml, read_opencv_yaml, read_ros_yaml
from ._kannala_brandt import KannalaBrandt, kannala_brandt_from_opencv
from ._ocamcalib import OCamCalib, read_ocamcalib
from ._pinhole import Pinhole, opencv_dist, pinhole_from_opencv

Camera = OCamCalib | Pinhole | KannalaBrandt
"""Any camera model."""




def load_camera(spec, base_dir: str | os.PathLike | None = None) -> Camera:
    """A camera from a dataset's camera object, a ``calib_results.txt`` or a ``.json`` file holding one.

    Args:
        spec: a dict ``{"model": "ocamcalib", "file": ...}``, ``{"model": "pinhole", "K", "dist", "width",
            "height"}``, ``{"model": "kannala_brandt", "K", "D", "width", "height"}``, or a calibration tool's
            file: ``{"model": "opencv_yaml", "file"}``, ``{"model": "ros_yaml", "file"}``, ``{"model":
            "kalibr_yaml", "file", "camera": "cam0"}`` (``_calibration_files``); or a path to an OCamCalib
            file; or a path to a ``.json`` file holding such a dict (or a dataset with ``camera``).
        base_dir: where a dict's ``file`` and a relative ``spec`` path are resolved (default: the working
            directory); a ``.json`` file's own folder for the dict it holds.

    Raises ``InputError`` naming the key (``camera.K``, ``camera.file``, ...) and the file it came from.
    """
    base = Path(base_dir) if base_dir is not None else Path()
    if isinstance(spec, Mapping):
        return _camera_from_object(spec, base, file=None)
    if not isinstance(spec, (str, os.PathLike)):
        raise InputError(f"expected a camera object or a path, got {type(spec).__name__}", key="camera")
    path = base / spec
    if not path.is_file():
        raise InputError("no such camera file", file=str(path))
    if path.suffix.lower() != ".json":
        return read_ocamcalib(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8-sig"))
    except (OSError, UnicodeDecodeError, ValueError) as error:
        raise InputError(f"cannot read the JSON: {error}", file=str(path)) from None
    if isinstance(data, Mapping) and "model" not in data and "camera" in data:
        data = data["camera"]
    return _camera_from_object(data, path.parent, file=str(path))


_CAMERA_FIELDS = {"ocamcalib": ("file",), "pinhole": ("K", "dist", "width", "height"),
                  "kannala_brandt": ("K", "D", "width", "height"), "opencv_yaml": ("file",), "ros_yaml": ("file",),
                  "kalibr_yaml": ("file", "camera")}
"""The required keys of each model's camera object."""


def _camera_from_object(spec, base: Path, file: str | None) -> Camera:
    """A camera from a camera object; ``file`` names the JSON it came from in refusals."""
    try:
        if not isinstance(spec, Mapping):
            raise InputError(f"expected a camera object, got {type(spec).__name__}", key="camera")
        model = spec.get("model")
        fields = _CAMERA_FIELDS.get(model)
        if fields is None:
            raise InputError(f"unknown camera model {model!r}, expected one of "
                             f"{', '.join(map(repr, _CAMERA_FIELDS))}", key="camera.model")
        for name in fields:
            if name not in spec:
                hint = " (use [] for no distortion)" if name == "dist" else ""
                raise InputError(f"missing, required for the {model} model{hint}", key=f"camera.{name}")
        if model == "pinhole":
            return pinhole_from_opencv(spec["K"], spec["dist"], spec["width"], spec["height"])
        if model == "kannala_brandt":
            return kannala_brandt_from_opencv(spec["K"], spec["D"], spec["width"], spec["height"])
        name = spec["file"]
        if not isinstance(name, str) or not name:
            raise InputError(f"expected the camera file's name, got {name!r}", key="camera.file")
        if not (base / name).is_file():
            raise InputError(f"camera file {absolute_path(base / name)!r} does not exist", key="camera.file")
        if model == "opencv_yaml":
            return read_opencv_yaml(base / name)
        if model == "ros_yaml":
            return read_ros_yaml(base / name)
        if model == "kalibr_yaml":
            if not isinstance(spec["camera"], str):
                raise InputError(f"expected the camchain's camera name (e.g. 'cam0'), got {spec['camera']!r}",
                                 key="camera.camera")
            return read_kalibr_yaml(base / name, spec["camera"])
        return read_ocamcalib(base / name)
    except InputError as error:
        raise InputError(error.reason, file=error.file or file, key=error.key) from None


def camera_to_dict(camera: Camera, file: str = "calib_results.txt") -> dict:
    """The dataset camera object of ``camera`` (JSON-ready); for OCamCalib, ``{"model", "file": file}``.

    For OCamCalib the caller writes the camera file itself: ``write_ocamcalib(camera, dataset_dir / file)``.
    """
    if isinstance(camera, OCamCalib):
        return {"model": camera.model, "file": file}
    distortion = {"dist": opencv_dist(camera)} if isinstance(camera, Pinhole) else {"D": np.asarray(camera.D).tolist()}
    return {"model": camera.model, "K": np.asarray(camera.K).tolist(), **distortion,
            "width": camera.width, "height": camera.height}


