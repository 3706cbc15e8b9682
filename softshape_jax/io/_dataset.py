"""Reading, validating and writing ``softshape-dataset/1`` folders (``shared/spec/dataset-format.md``).

``load_dataset`` either returns a complete ``Dataset`` or raises exactly one ``InputError`` that names the
file, the frame and the key at fault; it never returns a partial result. ``save_dataset`` writes a copy of a
dataset folder (with, say, a calibrated base pose) atomically: it builds the copy in a hidden sibling folder
and renames it into place, so a failure leaves nothing half-written.
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import json
import math
import os
import shutil
import tempfile
from collections.abc import Iterator
from importlib import resources
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from .._errors import InputError, absolute_path
from ..camera import load_camera
from ..model import Arm

DATASET_FORMAT = "softshape-dataset/1"
"""The value of a dataset's ``format`` key."""

_SIDES = ("left_px", "right_px")
_ROTATION_TOL = 1e-6
_QUATERNION_NORM_TOL = 1e-3
_KEEP: Any = object()


class View(NamedTuple):
    """One camera of a several-camera dataset beyond the first, and what it saw in each of the ``F`` frames.

    Attributes:
        id: the camera's ``id``.
        camera: its camera model.
        camera_spec: its entry of ``cameras`` as written (``id`` and ``base_pose`` included).
        base_pose: ``(4, 4)`` this camera's camera-from-base transform, or None when it must be calibrated.
        observations: ``(F, M, 2, 2)`` edge pixels as :attr:`Dataset.observations` (0 where not observed; a
            frame without this view observes nothing).
        observed: ``(F, M, 2)`` bool.
        has_edges: ``(F,)`` bool, False where the view gives no ``left_px``/``right_px``.
        images, masks: ``F`` absolute paths or None.
    """

    id: str
    camera: Any
    camera_spec: dict
    base_pose: np.ndarray | None
    observations: np.ndarray
    observed: np.ndarray
    has_edges: np.ndarray
    images: tuple[Path | None, ...]
    masks: tuple[Path | None, ...]


@dataclasses.dataclass(frozen=True, eq=False, repr=False)
class Dataset:
    """A validated dataset, the solver's input: ``F`` frames, ``M`` markers; arrays are float64 unless noted.

    Attributes:
        path: the dataset folder (absolute).
        arm: the arm's geometry (its ``radius_mm`` a number or a radius profile).
        camera: the camera model, as built by ``load_camera``.
        camera_spec: the ``camera`` object of dataset.json as written, kept to write it back.
        markers_s_mm: ``(M,)`` strictly increasing arc lengths of the markers, in ``[0, arm.length_mm]``.
        base_pose: ``(4, 4)`` camera-from-base transform ``X(0)``, or None when it must be calibrated.
        frame_ids: ``F`` unique frame ids, in file order.
        observations: ``(F, M, 2, 2)`` edge pixels ``[frame, marker, side, (u, v)]``, side 0 left and 1 right;
            0.0 (never NaN) where not observed.
        observed: ``(F, M, 2)`` bool, True where ``observations`` holds a measured edge.
        has_edges: ``(F,)`` bool, False for frames without ``left_px``/``right_px`` (edges from their image).
        images: ``F`` absolute image paths, None for frames without an image.
        masks: ``F`` absolute paths of the frames' segmentation masks (non-zero = arm), None where absent.
        tracker_position_mm: ``(F, 3)`` sensor positions in the tracker's own source frame, 0 where absent.
        tracker_quaternion_wxyz: ``(F, 4)`` unit quaternions ``[w, x, y, z]`` of the sensor; 0 where absent.
        has_tracker: ``(F,)`` bool, True for frames with a tracker pose.
        inputs: actuation input name -> ``(F,)`` values, NaN for frames without that input.
        raw: the parsed dataset.json as read (unknown keys included); ``save_dataset`` writes it back with the
            typed fields above taking precedence.
        camera_id: the first camera's ``id`` in a several-camera dataset (``cameras``), None in the one-camera
            form. The fields above (camera, base pose, edges, images, masks) are then the first camera's, whose
            frame results and the tracker refer to.
        more_views: the other cameras of a several-camera dataset, in file order (empty for one camera).
    """

    path: Path
    arm: Arm
    camera: Any
    camera_spec: dict
    markers_s_mm: np.ndarray
    base_pose: np.ndarray | None
    frame_ids: tuple[str, ...]
    observations: np.ndarray
    observed: np.ndarray
    has_edges: np.ndarray
    images: tuple[Path | None, ...]
    masks: tuple[Path | None, ...]
    tracker_position_mm: np.ndarray
    tracker_quaternion_wxyz: np.ndarray
    has_tracker: np.ndarray
    inputs: dict[str, np.ndarray]
    raw: dict
    camera_id: str | None = None
    more_views: tuple[View, ...] = ()

    @property
    def file(self) -> Path:
        """The dataset.json this dataset is read from (what refusals about it name)."""
        return self.path / "dataset.json"

    @property
    def input_files(self) -> tuple[Path, ...]:
        """The files this dataset is read from: its dataset.json, its cameras' files, its frames' images and
        masks."""
        files = [self.file]
        for spec, images, masks in [(self.camera_spec, self.images, self.masks)] + [
                (view.camera_spec, view.images, view.masks) for view in self.more_views]:
            camera = spec.get("file")
            files += ([self.path / camera] if isinstance(camera, str) else []) + [
                file for file in images + masks if file is not None]
        return tuple(files)

    @property
    def camera_ids(self) -> tuple[str, ...]:
        """The cameras' ids, first camera first (empty in the one-camera form)."""
        return () if self.camera_id is None else (self.camera_id, *(view.id for view in self.more_views))

    @property
    def views(self) -> tuple[View, ...]:
        """Every camera's :class:`View`, the first camera's included (one, without an id, in the one-camera
        form)."""
        first = View(self.camera_id, self.camera, self.camera_spec, self.base_pose, self.observations,
                     self.observed, self.has_edges, self.images, self.masks)
        return (first, *self.more_views)

    def view(self, camera_id: str) -> Dataset:
        """The one-camera dataset of what camera ``camera_id`` saw (its base pose, edges, images and masks at
        frame level; poses in its own frame), e.g. to reconstruct from one view alone.

        Raises:
            InputError: no camera has that id.
        """
        if camera_id not in self.camera_ids:
            raise InputError(f"no camera has the id {camera_id!r} (the cameras are "
                             f"{', '.join(map(repr, self.camera_ids)) or 'none: a one-camera dataset'})",
                             file=str(self.file), key="cameras")
        view = self.views[self.camera_ids.index(camera_id)]
        spec = {name: x for name, x in view.camera_spec.items() if name not in ("id", "base_pose")}
        raw = {name: x for name, x in self.raw.items() if name != "cameras"}
        raw.update(camera=spec, base_pose=None if view.base_pose is None else view.base_pose.tolist(),
                   frames=[_frame_of_view(frame, camera_id) for frame in self.raw["frames"]])
        return dataclasses.replace(self, camera=view.camera, camera_spec=spec, base_pose=view.base_pose,
                                   observations=view.observations, observed=view.observed,
                                   has_edges=view.has_edges, images=view.images, masks=view.masks, raw=raw,
                                   camera_id=None, more_views=())

    @property
    def pictured(self) -> np.ndarray:
        """``(F,)`` bool: the frames that have an image or a mask (what extraction and the contour cost read)."""
        return np.array([image is not None or mask is not None for image, mask in zip(self.images, self.masks,
                                                                                       strict=True)], dtype=bool)

    @property
    def num_frames(self) -> int:
        return len(self.frame_ids)

    @property
    def num_markers(self) -> int:
        return len(self.markers_s_mm)

    def with_edges(self, observations: np.ndarray, observed: np.ndarray, camera_id: str | None = None) -> Dataset:
        """A copy whose first camera (or camera ``camera_id``) holds the edges ``(F, M, 2, 2)`` seen where
        ``observed`` ``(F, M, 2)``, every frame now with edge lists (e.g. extracted from its images)."""
        return self._with_view(camera_id, observations=np.asarray(observations, np.float64),
                               observed=np.asarray(observed, bool), has_edges=np.ones(self.num_frames, dtype=bool))

    def with_base_pose(self, base_pose: Any, camera_id: str | None = None) -> Dataset:
        """A copy with ``base_pose`` (``(4, 4)`` array-like, or None) in place of the current one: the first
        camera's, or that of the camera ``camera_id`` of a several-camera dataset.

        Raises:
            InputError: ``base_pose`` is not a rigid transform, or no camera has the id ``camera_id``.
        """
        pose = None if base_pose is None else _checked_pose(_matrix(base_pose), _Where())
        return self._with_view(camera_id, base_pose=pose)

    def with_base_poses(self, base_poses: Any) -> Dataset:
        """A copy with every camera's base pose: ``base_poses`` one ``(4, 4)`` (or None) per camera, in the order
        of :attr:`views` (one for a one-camera dataset), e.g. what calibration found.

        Raises:
            InputError: a pose is not a rigid transform, or there is not one per camera.
        """
        if len(base_poses) != len(self.views):
            raise InputError(f"expected {len(self.views)} base poses, one per camera, got {len(base_poses)}",
                             key="base_pose")
        dataset = self
        for view, pose in zip(self.views, base_poses, strict=True):
            dataset = dataset.with_base_pose(pose, view.id)
        return dataset

    def _with_view(self, camera_id: str | None, **fields: Any) -> Dataset:
        """A copy with ``fields`` of the first camera (``camera_id`` None or its id) or of camera ``camera_id``
        replaced; an unknown id is refused, naming the cameras."""
        if camera_id is None or camera_id == self.camera_id:
            return dataclasses.replace(self, **fields)
        if camera_id not in self.camera_ids:
            self.view(camera_id)  # refuses, naming the cameras
        return dataclasses.replace(self, more_views=tuple(view._replace(**fields) if view.id == camera_id else view
                                                          for view in self.more_views))

    def __repr__(self) -> str:
        return f"Dataset({str(self.path)!r}, num_frames={self.num_frames}, num_markers={self.num_markers})"


def _matrix(value: Any) -> np.ndarray:
    try:
        return np.array(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"expected a 4x4 matrix, got {value!r:.60}", key="base_pose") from None


def _frame_of_view(frame: dict, camera_id: str) -> dict:
    """A several-camera frame of dataset.json as the one-camera frame of camera ``camera_id``'s view."""
    one = {name: x for name, x in frame.items() if name != "views"}
    one.update((frame.get("views") or {}).get(camera_id) or {})
    return one


def demo_folder() -> Path:
    """The bundled example: a simulated BR2 dataset of 16 frames with its ``truth.json`` (what ``softshape demo``
    reconstructs)."""
    return Path(str(resources.files("softshape_jax") / "data" / "br2_demo"))


def load_dataset(path: str | os.PathLike) -> Dataset:
    """Read and validate a dataset.

    Args:
        path: the dataset folder, or its dataset.json.

    Raises:
        InputError: anything in the dataset breaks ``shared/spec/dataset-format.md``; the message names the
            file, the frame (its id, or ``#index`` when the id itself is at fault) and the key.
    """
    json_path = Path(path)
    if json_path.is_dir():
        json_path = json_path / "dataset.json"
    where = _Where(absolute_path(json_path))
    return _parse_dataset(_read_json(json_path, where), json_path.parent.resolve(), where)


def load_rig(path: str | os.PathLike) -> Dataset:
    """Read a dataset file for its rig alone: the arm, the camera(s), the markers and the base pose(s), as a video
    or a live camera is tracked with. Its ``frames`` are not read and may be left out (the header-only form of
    ``docs/formats.md``); the dataset returned has one frame, ``"rig"``, that sees nothing.

    Raises:
        InputError: as :func:`load_dataset`, for anything but the frames.
    """
    json_path = Path(path)
    if json_path.is_dir():
        json_path = json_path / "dataset.json"
    where = _Where(absolute_path(json_path))
    doc = _read_json(json_path, where)
    if isinstance(doc, dict):
        markers = doc.get("markers_s_mm")
        unseen = {"left_px": [None] * len(markers), "right_px": [None] * len(markers)} if isinstance(
            markers, list) else {}
        cameras = doc.get("cameras")
        ids = [c.get("id") for c in cameras if isinstance(c, dict)] if isinstance(cameras, list) else None
        frame = {"id": "rig", **({"views": {i: dict(unseen) for i in ids if isinstance(i, str)}} if ids is not None
                                 else unseen)}
        doc = {**doc, "frames": [frame]}
    return _parse_dataset(doc, json_path.parent.resolve(), where)


def save_dataset(dataset: Dataset, out_dir: str | os.PathLike, *, base_pose: Any = _KEEP,
                 files: str = "copy") -> Path:
    """Write ``dataset`` as a new dataset folder ``out_dir``, atomically.

    The new dataset.json is ``dataset.raw`` (unknown keys kept) with ``dataset.base_pose`` and each frame's
    edges (``observations`` where ``has_edges``) written in. With ``files="copy"`` the camera file, images and
    masks are copied to the same relative paths (a file outside the source folder is not copied but referenced
    by its absolute path); with ``files="reference"`` nothing is copied and the new dataset.json refers to the
    originals by paths relative to ``out_dir``. ``out_dir`` may be missing, empty, or a previous dataset
    folder, which is replaced as a whole.

    Args:
        dataset: the dataset to write.
        out_dir: the folder to create or replace.
        base_pose: ``(4, 4)`` camera-from-base transform (or None) to write instead of ``dataset.base_pose``.
        files: ``"copy"`` or ``"reference"`` (see above).

    Returns:
        ``out_dir``, resolved.

    Raises:
        InputError: ``out_dir`` is (or holds) the source folder, or is a non-empty folder that is not a
            dataset; ``base_pose`` is not a rigid transform; or writing failed. ``out_dir`` is then left as
            it was.
    """
    if files not in ("copy", "reference"):
        raise InputError(f"files must be 'copy' or 'reference', got {files!r}", key="files")
    if base_pose is not _KEEP:
        dataset = dataset.with_base_pose(base_pose)
    out = Path(out_dir).resolve()
    _check_can_replace(out, dataset.path.resolve())
    try:
        with replaced_folder(out) as built:
            _write_folder(dataset, built, out if files == "reference" else None)
    except OSError as err:
        raise InputError(f"could not write the dataset: {err}", file=str(out)) from None
    return out


# --- reading ------------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class _Where:
    """Where in the input a value sits, to build refusals."""

    file: str | None = None
    frame: str | None = None

    def in_frame(self, frame: str) -> _Where:
        return dataclasses.replace(self, frame=frame)

    def refuse(self, key: str | None, message: str) -> InputError:
        return InputError(message, file=self.file, frame=self.frame, key=key)


class _Seen(NamedTuple):
    """What one camera saw in one frame, validated."""

    uv: np.ndarray  # (M, 2, 2)
    observed: np.ndarray  # (M, 2) bool
    has_edges: bool
    image: Path | None
    mask: Path | None


class _Frame(NamedTuple):
    """One validated frame, before stacking."""

    id: str
    views: list[_Seen]  # one per camera, in the order of the dataset's cameras
    tracker_position_mm: np.ndarray  # (3,)
    tracker_quaternion_wxyz: np.ndarray  # (4,)
    has_tracker: bool
    inputs: dict[str, float]


def _read_json(json_path: Path, where: _Where) -> Any:
    try:
        text = json_path.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise where.refuse(None, "no such file") from None
    except UnicodeDecodeError as err:
        raise where.refuse(None, f"not UTF-8 text (byte {err.start})") from None
    except OSError as err:
        raise where.refuse(None, f"cannot read: {err.strerror}") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as err:
        position = f"line {err.lineno}, column {err.colno}"
        raise where.refuse(None, f"not valid JSON: {err.msg} at {position}") from None
    except RecursionError:
        raise where.refuse(None, "not valid JSON: nested too deeply") from None


def _parse_dataset(doc: Any, folder: Path, where: _Where) -> Dataset:
    if not isinstance(doc, dict):
        raise where.refuse(None, f"expected a JSON object at the top level, got {_describe(doc)}")
    if _required(doc, "format", where) != DATASET_FORMAT:
        raise where.refuse("format", f"expected {DATASET_FORMAT!r}, got {_describe(doc['format'])}")
    _refuse_non_finite(doc, where)
    arm = _parse_arm(_required(doc, "arm", where), where)
    if "cameras" in doc:
        cameras = _parse_cameras(doc, folder, where)
    else:
        camera_spec = _object(_required(doc, "camera", where), where, "camera")
        cameras = [_CameraEntry(None, _load_camera(camera_spec, folder, where), camera_spec,
                                _parse_base_pose(doc.get("base_pose"), where))]
    markers_s_mm = _parse_markers(_required(doc, "markers_s_mm", where), arm.length_mm, where)
    frames = _parse_frames(_required(doc, "frames", where), len(markers_s_mm), folder, where,
                           [entry.id for entry in cameras] if "cameras" in doc else None)
    for view, entry in enumerate(cameras):
        _refuse_far_edges([frame.views[view] for frame in frames], [frame.id for frame in frames], entry,
                          where)
    first = _view(cameras[0], frames, 0)
    input_names = dict.fromkeys(name for frame in frames for name in frame.inputs)
    return Dataset(
        path=folder,
        arm=arm,
        camera=first.camera,
        camera_spec=first.camera_spec,
        markers_s_mm=markers_s_mm,
        base_pose=first.base_pose,
        frame_ids=tuple(frame.id for frame in frames),
        observations=first.observations,
        observed=first.observed,
        has_edges=first.has_edges,
        images=first.images,
        masks=first.masks,
        tracker_position_mm=np.stack([frame.tracker_position_mm for frame in frames]),
        tracker_quaternion_wxyz=np.stack([frame.tracker_quaternion_wxyz for frame in frames]),
        has_tracker=np.array([frame.has_tracker for frame in frames]),
        inputs={name: np.array([frame.inputs.get(name, np.nan) for frame in frames]) for name in input_names},
        raw=doc,
        camera_id=cameras[0].id,
        more_views=tuple(_view(entry, frames, view) for view, entry in enumerate(cameras) if view > 0),
    )


class _CameraEntry(NamedTuple):
    """One validated camera: its id (None in the one-camera form), model, object as written and base pose."""

    id: str | None
    camera: Any
    spec: dict
    base_pose: np.ndarray | None


def _parse_cameras(doc: dict, folder: Path, where: _Where) -> list[_CameraEntry]:
    """The several-camera form's ``cameras`` list (dataset-format.md, "Several cameras")."""
    for key in ("camera", "base_pose"):
        if key in doc:
            raise where.refuse(key, "a dataset has either camera (with base_pose) or cameras, never both; "
                                    "with cameras, each camera has its own base_pose")
    value = doc["cameras"]
    if not isinstance(value, list) or not value:
        raise where.refuse("cameras", f"expected a non-empty list of cameras, got {_describe(value)}")
    entries: list[_CameraEntry] = []
    for index, item in enumerate(value):
        key = f"cameras[{index}]"
        spec = _object(item, where, key)
        camera_id = _required(spec, "id", where, f"{key}.")
        if not isinstance(camera_id, str) or not camera_id:
            raise where.refuse(f"{key}.id", f"expected a non-empty string, got {_describe(camera_id)}")
        if camera_id in [entry.id for entry in entries]:
            raise where.refuse(f"{key}.id", f"{camera_id!r} is already the id of another camera")
        model_spec = {name: x for name, x in spec.items() if name not in ("id", "base_pose")}
        camera = _load_camera(model_spec, folder, where, prefix=key)
        entries.append(_CameraEntry(camera_id, camera, spec,
                                    _parse_base_pose(spec.get("base_pose"), where, f"{key}.base_pose")))
    return entries


def _view(entry: _CameraEntry, frames: list[_Frame], view: int) -> View:
    """One camera's view of every frame, stacked."""
    seen = [frame.views[view] for frame in frames]
    return View(id=entry.id, camera=entry.camera, camera_spec=entry.spec, base_pose=entry.base_pose,
                observations=np.stack([v.uv for v in seen]), observed=np.stack([v.observed for v in seen]),
                has_edges=np.array([v.has_edges for v in seen]), images=tuple(v.image for v in seen),
                masks=tuple(v.mask for v in seen))


def _refuse_non_finite(doc: dict, where: _Where) -> None:
    """Refuse NaN and infinities anywhere, unknown keys included: Python's json reads the non-standard
    ``NaN``/``Infinity`` literals (and ``1e999`` as inf), and they could not be written back as JSON."""
    scopes = [(where, {name: value for name, value in doc.items() if name != "frames"})]
    if isinstance(doc.get("frames"), list):
        scopes += [(where.in_frame(_frame_label(frame, i)), frame) for i, frame in enumerate(doc["frames"])]
    for scope, value in scopes:
        for key, number in _non_finite_numbers(value):
            raise scope.refuse(key, f"expected a finite number, got {number}")


def _non_finite_numbers(value: Any) -> Iterator[tuple[str, float]]:
    """Yield ``(key path, number)`` for the non-finite numbers in a JSON value, in document order."""
    pending = [("", value)]  # a stack rather than recursion: JSON may nest deeper than Python's stack
    while pending:
        key, item = pending.pop()
        if isinstance(item, dict):
            pending.extend(reversed([(f"{key}.{name}" if key else name, v) for name, v in item.items()]))
        elif isinstance(item, list):
            pending.extend(reversed([(f"{key}[{i}]", v) for i, v in enumerate(item)]))
        elif _is_number(item) and not _is_finite(item):
            yield key, item


def _parse_arm(value: Any, where: _Where) -> Arm:
    arm = _object(value, where, "arm")
    length_mm = _number(_required(arm, "length_mm", where, "arm."), where, "arm.length_mm")
    radius_mm = _parse_radius(_required(arm, "radius_mm", where, "arm."), where)
    strains = _required(arm, "strains", where, "arm.")
    if not isinstance(strains, list) or not all(isinstance(name, str) for name in strains):
        raise where.refuse("arm.strains", f"expected a list of strain names, got {_describe(strains)}")
    try:
        return Arm(length_mm, radius_mm, tuple(strains))
    except InputError as err:
        raise where.refuse(err.key, err.reason) from None


def _parse_radius(value: Any, where: _Where) -> float | list[list[float]]:
    """``arm.radius_mm``: a number, or a radius profile, a list of ``[s_mm, r_mm]`` knots (the :class:`Arm` checks
    that they run from 0 to ``length_mm`` without decreasing and that the radii are positive)."""
    if _is_number(value):
        return float(value)
    profile = "a number or a radius profile, a list of two or more [s_mm, r_mm] knots"
    if not (isinstance(value, list) and len(value) >= 2 and all(
            isinstance(knot, list) and len(knot) == 2 and all(_is_number(x) for x in knot) for knot in value)):
        raise where.refuse("arm.radius_mm", f"expected {profile}, got {_describe(value)}")
    return [[float(s), float(r)] for s, r in value]


def _load_camera(spec: dict, folder: Path, where: _Where, prefix: str = "camera") -> Any:
    try:
        return load_camera(spec, base_dir=folder)
    except InputError as err:
        raise _camera_refusal(err, where, prefix) from None


def _camera_refusal(err: InputError, where: _Where, prefix: str = "camera") -> InputError:
    """Re-address a camera refusal to dataset.json, under the camera object's key (``camera.``, or
    ``cameras[i].`` in the several-camera form)."""
    if err.file is not None and err.file != where.file:
        # The problem is inside the camera file: keep its own location in the message.
        return where.refuse(f"{prefix}.file", str(err))
    key = (err.key or "camera").removeprefix("camera").removeprefix(".")
    return where.refuse(f"{prefix}.{key}" if key else prefix, err.reason)


def _parse_markers(value: Any, length_mm: float, where: _Where) -> np.ndarray:
    s_mm = _numbers(value, where, "markers_s_mm", what="a list of arc lengths in mm")
    if s_mm.size == 0:
        raise where.refuse("markers_s_mm", "expected at least one marker")
    for m, s in enumerate(s_mm):
        if not 0.0 <= s <= length_mm:
            raise where.refuse(f"markers_s_mm[{m}]", f"{s} mm is outside the arm's [0, {length_mm}] mm")
    for m in range(1, len(s_mm)):
        if s_mm[m] <= s_mm[m - 1]:
            raise where.refuse(f"markers_s_mm[{m}]",
                               f"arc lengths must increase strictly, got {s_mm[m - 1]} then {s_mm[m]}")
    return s_mm


def _parse_base_pose(value: Any, where: _Where, key: str = "base_pose") -> np.ndarray | None:
    if value is None:
        return None
    ok = isinstance(value, list) and len(value) == 4 and all(
        isinstance(row, list) and len(row) == 4 and all(_is_number(x) for x in row) for row in value
    )
    if not ok:
        raise where.refuse(key, f"expected a 4x4 matrix of numbers or null, got {_describe(value)}")
    return _checked_pose(np.array(value, dtype=np.float64), where, key)


def _checked_pose(pose: np.ndarray, where: _Where, key: str = "base_pose") -> np.ndarray:
    """``pose`` itself if it is a finite rigid transform. Taken as given, never re-orthonormalised."""
    if pose.shape != (4, 4):
        raise where.refuse(key, f"expected a 4x4 matrix, got shape {pose.shape}")
    if not np.all(np.isfinite(pose)):
        raise where.refuse(key, "expected finite numbers, got NaN or infinity")
    if not np.array_equal(pose[3], [0.0, 0.0, 0.0, 1.0]):
        raise where.refuse(key, f"expected the bottom row [0, 0, 0, 1], got {pose[3].tolist()}")
    rotation = pose[:3, :3]
    error = np.abs(rotation.T @ rotation - np.eye(3)).max()
    det = np.linalg.det(rotation)
    if error > _ROTATION_TOL or abs(det - 1.0) > _ROTATION_TOL:
        raise where.refuse(key, f"the top-left 3x3 block is not a rotation: max |R^T R - I| = "
                                        f"{error:.3g}, det R = {det:.9g}")
    return pose


def _refuse_far_edges(seen: list[_Seen], frame_ids: list[str], entry: _CameraEntry, where: _Where) -> None:
    """An edge more than one image size outside the image is a typo or a unit error, not an observation."""
    camera = entry.camera
    size = np.array([camera.width, camera.height], np.float64)
    prefix = "" if entry.id is None else f"views.{entry.id}."
    for view, frame_id in zip(seen, frame_ids, strict=True):
        far = view.observed & np.any((view.uv < -size) | (view.uv > 2.0 * size - 1.0), axis=-1)
        if far.any():
            marker, side = (int(i) for i in np.argwhere(far)[0])
            raise where.in_frame(frame_id).refuse(
                f"{prefix}{_SIDES[side]}[{marker}]", f"{view.uv[marker, side].tolist()} lies more than one "
                f"image size outside the {camera.width} x {camera.height} image")


def _parse_frames(value: Any, num_markers: int, folder: Path, where: _Where,
                  camera_ids: list[str] | None) -> list[_Frame]:
    """Every frame; ``camera_ids`` the several-camera form's cameras (None: the one-camera form)."""
    if not isinstance(value, list) or not value:
        raise where.refuse("frames", f"expected a non-empty list of frames, got {_describe(value)}")
    index_of_id: dict[str, int] = {}
    frames = []
    for index, frame in enumerate(value):
        at_index = where.in_frame(f"#{index}")
        if not isinstance(frame, dict):
            raise at_index.refuse(None, f"expected a frame object, got {_describe(frame)}")
        frame_id = _required(frame, "id", at_index)
        if not isinstance(frame_id, str) or not frame_id:
            raise at_index.refuse("id", f"expected a non-empty string, got {_describe(frame_id)}")
        if frame_id in index_of_id:
            raise at_index.refuse("id", f"{frame_id!r} is already the id of frame #{index_of_id[frame_id]}")
        index_of_id[frame_id] = index
        frames.append(_parse_frame(frame, num_markers, folder, where.in_frame(frame_id), camera_ids))
    return frames


def _parse_frame(frame: dict, num_markers: int, folder: Path, where: _Where, camera_ids: list[str] | None
                 ) -> _Frame:
    """One frame. An optional key set to null counts as absent."""
    if camera_ids is None:
        if frame.get("views") is not None:
            raise where.refuse("views", "views need the several-camera form: a cameras list instead of camera")
        views = [_parse_seen(frame, num_markers, folder, where, "")]
        if not (views[0].has_edges or views[0].image or views[0].mask):
            raise where.refuse("image", "a frame without left_px/right_px needs an image or a mask to take its "
                                        "edges from")
    else:
        views = _parse_views(frame, num_markers, folder, where, camera_ids)
    tracker = _parse_tracker(frame.get("tracker"), where)
    position_mm, quaternion_wxyz = tracker or (np.zeros(3), np.zeros(4))
    return _Frame(
        id=frame["id"],
        views=views,
        tracker_position_mm=position_mm,
        tracker_quaternion_wxyz=quaternion_wxyz,
        has_tracker=tracker is not None,
        inputs=_parse_inputs(frame.get("inputs"), where),
    )


def _parse_views(frame: dict, num_markers: int, folder: Path, where: _Where, camera_ids: list[str]
                 ) -> list[_Seen]:
    """A several-camera frame's ``views``, one entry per camera (an empty one where a camera saw nothing)."""
    for key in (*_SIDES, "image", "mask"):
        if frame.get(key) is not None:
            raise where.refuse(key, f"with cameras, a frame's {key} goes into its views (views.<camera id>.{key})")
    views = _object(_required(frame, "views", where), where, "views")
    for camera_id in views:
        if camera_id not in camera_ids:
            raise where.refuse(f"views.{camera_id}", f"no camera has the id {camera_id!r} (the cameras are "
                                                     f"{', '.join(map(repr, camera_ids))})")
    seen = []
    for camera_id in camera_ids:
        view = views.get(camera_id)
        view = {} if view is None else _object(view, where, f"views.{camera_id}")
        seen.append(_parse_seen(view, num_markers, folder, where, f"views.{camera_id}."))
    if not any(v.has_edges or v.image or v.mask for v in seen):
        raise where.refuse("views", "no view of this frame has left_px/right_px, an image or a mask")
    return seen


def _parse_seen(view: dict, num_markers: int, folder: Path, where: _Where, prefix: str) -> _Seen:
    """What one camera saw: a one-camera frame's (or a view's) edges, image and mask; keys named ``prefix`` +
    key in refusals."""
    edges = _parse_edges(view, num_markers, where, prefix)
    uv, observed = edges or (np.zeros((num_markers, 2, 2)), np.zeros((num_markers, 2), dtype=bool))
    return _Seen(uv, observed, edges is not None,
                 _parse_file(view.get("image"), folder, where, f"{prefix}image"),
                 _parse_file(view.get("mask"), folder, where, f"{prefix}mask"))


def _parse_edges(frame: dict, num_markers: int, where: _Where, prefix: str = ""
                 ) -> tuple[np.ndarray, np.ndarray] | None:
    """``(M, 2, 2)`` edge pixels and their ``(M, 2)`` mask, or None when the frame gives neither list."""
    given = [frame.get(side) is not None for side in _SIDES]
    if not any(given):
        return None
    if not all(given):
        present, missing = _SIDES if given[0] else _SIDES[::-1]
        raise where.refuse(prefix + missing, f"{present} is given without {missing}: give both lists or neither")
    uv = np.zeros((num_markers, 2, 2))
    observed = np.zeros((num_markers, 2), dtype=bool)
    for side, key in enumerate(_SIDES):
        entries = frame[key]
        if not isinstance(entries, list) or len(entries) != num_markers:
            raise where.refuse(prefix + key, f"expected a list of {num_markers} entries (one per marker), "
                                             f"got {_describe(entries)}")
        for m, entry in enumerate(entries):
            if entry is not None:
                uv[m, side] = _numbers(entry, where, f"{prefix}{key}[{m}]", length=2, what="[u, v] or null")
                observed[m, side] = True
    return uv, observed


def _parse_file(value: Any, folder: Path, where: _Where, key: str) -> Path | None:
    """A frame's ``image`` or ``mask``: an existing file, by a path relative to the dataset folder."""
    if value is None:
        return None
    if not isinstance(value, str) or not value:
        raise where.refuse(key, f"expected a path relative to the dataset folder, got {_describe(value)}")
    file = (folder / value).resolve()
    if not file.is_file():
        raise where.refuse(key, f"no such file: {file}")
    return file


def _parse_tracker(value: Any, where: _Where) -> tuple[np.ndarray, np.ndarray] | None:
    """``(3,)`` position and ``(4,)`` unit quaternion, or None when the frame has no tracker pose."""
    if value is None:
        return None
    tracker = _object(value, where, "tracker")
    position_mm = _numbers(_required(tracker, "position_mm", where, "tracker."), where,
                           "tracker.position_mm", length=3)
    quaternion = _numbers(_required(tracker, "quaternion_wxyz", where, "tracker."), where,
                          "tracker.quaternion_wxyz", length=4)
    norm = np.linalg.norm(quaternion)
    # Rounded unit quaternions are normalised; anything further off is a mistake, not rounding.
    if abs(norm - 1.0) > _QUATERNION_NORM_TOL:
        raise where.refuse("tracker.quaternion_wxyz", f"expected a unit quaternion, its norm is {norm:.6g}")
    return position_mm, quaternion / norm


def _parse_inputs(value: Any, where: _Where) -> dict[str, float]:
    if value is None:
        return {}
    inputs = _object(value, where, "inputs")
    return {name: _number(x, where, f"inputs.{name}") for name, x in inputs.items()}


# --- small validators ---------------------------------------------------------------------------------------


def _required(obj: dict, name: str, where: _Where, prefix: str = "") -> Any:
    if name not in obj:
        raise where.refuse(prefix + name, "missing required key")
    return obj[name]


def _object(value: Any, where: _Where, key: str) -> dict:
    if not isinstance(value, dict):
        raise where.refuse(key, f"expected a JSON object, got {_describe(value)}")
    return value


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _is_finite(number: float) -> bool:
    try:
        return math.isfinite(number)
    except OverflowError:  # an integer too large for a float
        return False


def _number(value: Any, where: _Where, key: str) -> float:
    if not _is_number(value):
        raise where.refuse(key, f"expected a number, got {_describe(value)}")
    return float(value)


def _numbers(value: Any, where: _Where, key: str, *, length: int | None = None, what: str | None = None
             ) -> np.ndarray:
    """A JSON list of numbers (of exactly ``length`` entries, when given) as a float64 array."""
    if not (isinstance(value, list) and all(_is_number(x) for x in value)
            and (length is None or len(value) == length)):
        what = what or (f"a list of {length} numbers" if length else "a list of numbers")
        raise where.refuse(key, f"expected {what}, got {_describe(value)}")
    return np.array(value, dtype=np.float64)


def _describe(value: Any, limit: int = 60) -> str:
    """A short JSON rendering of an offending value, for messages."""
    text = json.dumps(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _frame_label(frame: Any, index: int) -> str:
    frame_id = frame.get("id") if isinstance(frame, dict) else None
    return frame_id if isinstance(frame_id, str) and frame_id else f"#{index}"


# --- writing ------------------------------------------------------------------------------------------------


def _check_can_replace(out: Path, source: Path) -> None:
    """Refuse to replace ``out`` unless it is missing, empty or another dataset (paths resolved)."""
    if out == source or out in source.parents:
        raise InputError("refusing to overwrite the dataset being copied (or a folder holding it)",
                         file=str(out))
    if not out.exists():
        return
    if not out.is_dir():
        raise InputError("exists and is not a folder", file=str(out))
    if any(out.iterdir()) and not _is_dataset_folder(out):
        raise InputError("refusing to overwrite a non-empty folder that is not a softshape dataset",
                         file=str(out))


def _is_dataset_folder(folder: Path) -> bool:
    try:
        doc = json.loads((folder / "dataset.json").read_text(encoding="utf-8-sig"))
    except (OSError, ValueError):
        return False
    return isinstance(doc, dict) and doc.get("format") == DATASET_FORMAT


def _write_folder(dataset: Dataset, folder: Path, referenced_from: Path | None) -> None:
    """Write the dataset into the empty ``folder``; its files copied, or (``referenced_from``: the folder's final
    place) referred to by relative paths."""

    def place(file: Path) -> str:
        if referenced_from is None:
            return _copy_file(file, dataset.path, folder)
        return Path(os.path.relpath(file.resolve(), referenced_from)).as_posix()

    doc = copy.deepcopy(dataset.raw)
    several = dataset.camera_id is not None
    if several:
        doc["cameras"] = []
    for view in dataset.views:
        spec = copy.deepcopy(view.camera_spec)
        if isinstance(spec.get("file"), str):
            spec["file"] = place(dataset.path / spec["file"])
        pose = None if view.base_pose is None else view.base_pose.tolist()
        if several:
            doc["cameras"].append({**spec, "base_pose": pose})
        else:
            doc.update(camera=spec, base_pose=pose)
        for index, frame in enumerate(doc["frames"]):
            target = frame.setdefault("views", {}).setdefault(view.id, {}) if several else frame
            for key, file in (("image", view.images[index]), ("mask", view.masks[index])):
                if file is not None:
                    target[key] = place(file)
            if view.has_edges[index]:
                for side, key in enumerate(_SIDES):
                    target[key] = [uv[side].tolist() if seen[side] else None for uv, seen in
                                   zip(view.observations[index], view.observed[index], strict=True)]
            if several and not target:
                del frame["views"][view.id]
    text = json.dumps(doc, indent=1, allow_nan=False)
    (folder / "dataset.json").write_text(text + "\n", encoding="utf-8")


def _copy_file(file: Path, source: Path, target: Path) -> str:
    """Copy ``file`` to the same relative place under ``target`` as under ``source``; return the reference
    to write. A file outside ``source`` is not copied but referenced by its absolute path."""
    file, source = file.resolve(), source.resolve()
    if not file.is_relative_to(source):
        return str(file)
    relative = file.relative_to(source)
    (target / relative).parent.mkdir(parents=True, exist_ok=True)
    shutil.copy2(file, target / relative)
    return relative.as_posix()


@contextlib.contextmanager
def replaced_folder(out: str | os.PathLike) -> Iterator[Path]:
    """An empty folder to build ``out`` in, in a hidden sibling of it: when the block ends, the folder is moved
    into place whole, replacing any earlier ``out``; when the block raises, it is removed and ``out`` is left as
    it was. (POSIX cannot swap two folders atomically: an earlier ``out`` is moved aside first, and put back if
    the move in fails or is interrupted; should even that fail, it is kept in a sibling the error names.)"""
    out = Path(out).resolve()  # (``.`` or ``x/..`` have no name to make a sibling of)
    out.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix=f".{out.name}.", dir=out.parent, ignore_cleanup_errors=True) as staging:
        built, previous = Path(staging) / "new", Path(staging) / "previous"
        built.mkdir()  # (with the umask's permissions, not those of the 0700 staging folder)
        yield built
        if out.exists():
            out.rename(previous)
        try:
            built.rename(out)
        except BaseException:
            if previous.exists():
                _put_back(previous, out)
            raise


def _put_back(previous: Path, out: Path) -> None:
    """Move ``previous`` (an earlier ``out``, set aside) back to ``out``, or where that fails, out of the staging
    folder that is about to be removed, to a sibling of ``out`` that the error names."""
    try:
        previous.rename(out)
    except OSError:
        kept = Path(tempfile.mkdtemp(prefix=f"{out.name}.previous.", dir=out.parent)) / out.name
        previous.rename(kept)
        raise OSError(f"could not put the earlier {out} back: it is kept at {kept}") from None
