"""A simulated concentric-tube robot seen by pinhole cameras: mask-only frames with truth.

The robot is three tubes, nested: 190 mm long, sections ending at 75, 130 and 190 mm of radii 1.5, 1.0 and
0.6 mm (``arm.radius_mm`` as the contract's radius-profile knots, a step where each outer tube ends). Each section
bends with a constant curvature (``bend_y``, ``bend_z``; no twist), so a shape is three circular arcs, integrated
exactly as a product of exponentials, ``X(s) = X_0 exp(l_1 xi_1) ... exp((s - s_i) xi_i)`` with ``xi_i =
(kappa_i, e1)``. The frames cycle through four families, with a total bend ``sum_i |kappa_i| l_i`` drawn
uniformly between ``min_bend_deg`` and ``max_bend_deg``:

- ``C``: every section bends the same way, in one plane;
- ``J``: the first section nearly straight, the distal two bent the same way (a hook);
- ``S``: the first and last sections bend opposite ways, in one plane;
- ``3D``: each section in a plane of its own.

A shape is kept when every camera sees all of it inside its image (with a margin of the centre line's stroke)
and no two parts of the tube, farther apart along it than twice its radius, come closer than one radius
plus a millimetre.

The cameras are OpenCV pinholes with radial-tangential distortion, ``distance_mm`` from the middle of the
workspace and looking at it, ``separation_deg`` apart about the base's tangent. A frame's mask per camera is
the tube's silhouette (the quadrilaterals between 0.25 mm cross-sections' silhouette points and the tip's end
face, :func:`tube_pieces`, filled at four times the resolution: a pixel is arm where half of it is covered) or
its centre line drawn as a ``line_width_px`` stroke, as a segmentation network for thin robots often gives,
whose width is not the tube's diameter.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from .._errors import InputError, check_fields
from ..camera import camera_to_dict, pinhole_from_opencv
from ..geometry import se3_exp
from ..io import write_json_atomically
from ._rig import RENDER_SUPERSAMPLING, _painted, tube_pieces, written_simulation

SHAPE_FAMILIES = ("C", "J", "S", "3D")
RENDER_STEP_MM = 0.25
"""Cross-section spacing of the rendered silhouettes and strokes (mm)."""


@dataclasses.dataclass(frozen=True)
class TubesConfig:
    """A concentric-tube rig (module docstring). Every field is static: it fixes what is written.

    Attributes:
        frames: number of frames.
        section_ends_mm: the sections' distal arc lengths; the last is the robot's length.
        radii_mm: each section's tube radius.
        masks: ``"silhouette"`` (the tube's outline filled) or ``"centreline"`` (a stroke along the projected
            backbone).
        line_width_px: the centre line's stroke width.
        cameras: number of cameras (1 or more), ``separation_deg`` apart.
        image_size_px: the images' width and height.
        separation_deg: the angle between successive cameras about the base's tangent.
        distance_mm: each camera's distance from the middle of the workspace.
        min_bend_deg, max_bend_deg: range of the total bend.
        seed: random seed of the shapes.
    """

    frames: int = 30
    section_ends_mm: tuple[float, ...] = (75.0, 130.0, 190.0)
    radii_mm: tuple[float, ...] = (1.5, 1.0, 0.6)
    masks: str = "silhouette"
    line_width_px: int = 40
    cameras: int = 2
    image_size_px: int = 2500
    separation_deg: float = 90.0
    distance_mm: float = 260.0
    min_bend_deg: float = 30.0
    max_bend_deg: float = 270.0
    seed: int = 0

    def __post_init__(self):
        ends = np.asarray(self.section_ends_mm, np.float64)
        check_fields(self, [
            ("frames", self.frames >= 1, "a positive whole number"),
            ("section_ends_mm", ends.size >= 1 and bool(np.all(np.diff(ends) > 0)) and ends[0] > 0,
             "increasing positive arc lengths"),
            ("radii_mm", len(self.radii_mm) == ends.size and all(r > 0 for r in self.radii_mm),
             "one positive radius per section"),
            ("masks", self.masks in ("silhouette", "centreline"), "'silhouette' or 'centreline'"),
            ("line_width_px", self.line_width_px >= 1, "a positive whole number of pixels"),
            ("cameras", self.cameras >= 1, "a positive whole number"),
            ("image_size_px", self.image_size_px >= 64, "at least 64 pixels"),
            ("separation_deg", 0 < self.separation_deg < 180, "an angle between 0 and 180 degrees"),
            ("distance_mm", self.distance_mm > 0, "a positive distance"),
            ("max_bend_deg", 0 < self.min_bend_deg <= self.max_bend_deg <= 360,
             "at least min_bend_deg, both in (0, 360]")])

    @property
    def length_mm(self) -> float:
        return float(self.section_ends_mm[-1])

    def radius_profile(self) -> list[list[float]]:
        """``arm.radius_mm`` as ``[s_mm, r_mm]`` knots: a step where each section ends."""
        starts = (0.0, *self.section_ends_mm[:-1])
        return [[float(s), float(r)] for start, end, r in zip(starts, self.section_ends_mm, self.radii_mm,
                                                              strict=True) for s in (start, end)]


def tube_backbone(kappas: np.ndarray, section_ends_mm, s_mm: np.ndarray, base_pose: np.ndarray) -> np.ndarray:
    """Poses ``(S, 4, 4)`` (camera from body) at ``s_mm (S,)`` of the sections' constant curvatures ``kappas
    (N, 3)`` (``[twist, bend_y, bend_z]``, 1/mm), from the base at ``base_pose``: a product of exponentials."""
    ends = np.asarray(section_ends_mm, np.float64)
    starts = np.concatenate([[0.0], ends[:-1]])
    twists = np.concatenate([np.asarray(kappas, np.float64), np.tile([1.0, 0.0, 0.0], (ends.size, 1))], axis=1)
    at_start = [np.asarray(base_pose, np.float64)]
    for twist, length in zip(twists[:-1], ends - starts, strict=False):
        at_start.append(at_start[-1] @ np.asarray(se3_exp(jnp.asarray(length * twist))))
    section = np.minimum(np.searchsorted(ends, s_mm, side="left"), ends.size - 1)
    local = np.asarray(se3_exp(jnp.asarray((s_mm - starts[section])[:, None] * twists[section])))
    return np.einsum("sij,sjk->sik", np.stack(at_start)[section], local)


def _draw_kappas(family: str, total_rad: float, lengths: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """One shape's curvatures ``(N, 3)`` of ``family`` with total bend ``total_rad``."""
    count = lengths.size
    angle = rng.uniform(0.0, 2.0 * np.pi)
    planes = np.full(count, angle)
    shares = rng.uniform(0.5, 1.5, count)
    if family == "J":
        shares[0] = rng.uniform(0.0, 0.1)
    elif family == "S":
        planes[-1] = angle + np.pi
    elif family == "3D":
        planes = angle + rng.uniform(-0.5 * np.pi, 0.5 * np.pi, count).cumsum()
    bends = total_rad * shares / shares.sum()  # each section's bend angle (rad)
    magnitude = bends / lengths
    return np.stack([np.zeros(count), magnitude * np.cos(planes), magnitude * np.sin(planes)], axis=1)


def _look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray) -> np.ndarray:
    """Camera from base ``(4, 4)`` of a camera at ``eye`` looking at ``target`` (base frame), ``up`` about its
    -y axis."""
    forward = (target - eye) / np.linalg.norm(target - eye)
    right = np.cross(forward, up)
    right /= np.linalg.norm(right)
    rotation = np.stack([right, np.cross(forward, right), forward])
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = rotation, -rotation @ eye
    return pose


def tube_cameras(config: TubesConfig):
    """The rig's cameras and their base poses (camera from base), module docstring."""
    size = config.image_size_px
    # A field of view that holds a workspace of the robot's length across at the given distance.
    focal = 0.5 * size * config.distance_mm / (0.85 * config.length_mm)
    K = [[focal, 0.0, 0.5 * (size - 1) + 3.0], [0.0, focal, 0.5 * (size - 1) - 2.0], [0.0, 0.0, 1.0]]
    camera = pinhole_from_opencv(K, [-0.06, 0.012, 4e-4, -3e-4, 0.0], size, size)
    target = np.array([0.45 * config.length_mm, 0.0, 0.0])
    poses = []
    for v in range(config.cameras):
        angle = np.radians(45.0 + v * config.separation_deg)
        side = np.array([0.0, np.cos(angle), np.sin(angle)])
        eye = target + config.distance_mm * side
        poses.append(_look_at(eye, target, np.array([1.0, 0.0, 0.0])))
    return camera, poses


def _fits(camera, poses: np.ndarray, margin_px: float) -> bool:
    """Whether every cross-section at ``poses`` lies in front of the camera and ``margin_px`` inside its image."""
    pixels = np.asarray(camera.project(jnp.asarray(poses[:, :3, 3])))
    size = np.array([camera.width, camera.height])
    return bool(np.all(poses[:, 2, 3] > 10.0) and np.all(pixels > margin_px) and np.all(pixels < size - 1 - margin_px))


def _touches_itself(points: np.ndarray, s_mm: np.ndarray, radius_mm: float) -> bool:
    """Whether two parts of the backbone ``points (S, 3)`` more than ``4 radius`` apart along it come closer than
    ``radius + 1`` mm."""
    apart = np.abs(s_mm[:, None] - s_mm[None, :]) > 4.0 * radius_mm
    distance = np.linalg.norm(points[:, None] - points[None, :], axis=-1)
    return bool(np.any(apart & (distance < radius_mm + 1.0)))


def _mask(camera, poses: np.ndarray, radii: np.ndarray, config: TubesConfig) -> np.ndarray:
    """A frame's ``uint8`` mask (255 arm) in one camera (module docstring)."""
    import cv2

    mask = np.zeros((camera.height, camera.width), np.uint8)
    if config.masks == "centreline":
        pixels = np.asarray(camera.project(jnp.asarray(poses[:, :3, 3])))
        line = np.round(pixels * 16).astype(np.int32)  # (pixel centres at integers, as cv2 draws them)
        cv2.polylines(mask, [line], False, 255, config.line_width_px, cv2.LINE_8, shift=4)
        return mask
    painted = _painted(tube_pieces(camera, poses, radii), [1.0] * (poses.shape[0]), camera.width, camera.height,
                       RENDER_SUPERSAMPLING)
    if painted is not None:
        (low, high), _, cover = painted
        mask[low[1]:high[1], low[0]:high[0]] = np.where(cover >= 0.5, 255, 0)
    return mask


def simulate_tubes(out_dir: str | Path, config: TubesConfig = TubesConfig(), *, force: bool = False,
                   progress: bool = False) -> Path:
    """Write a ``softshape-dataset/1`` folder of mask-only frames of a concentric-tube robot (module docstring)
    and its ``truth.json``; ``progress`` draws a bar over the frames on stderr.

    Layout: ``dataset.json`` (``cameras`` with pinhole objects and base poses, per frame ``views`` with a
    ``mask``; one camera: ``camera`` and ``base_pose`` at the top level, and each frame's ``mask``),
    ``masks/<id>_<camera>.png``. ``truth.json``: ``base_pose`` (the first camera's), ``base_poses`` per camera,
    ``masks``, and per frame ``id``, ``shape`` (C, J, S, 3D), ``bend_deg``, ``kappas`` ``(N, 3)``,
    ``backbone_s_mm`` (every millimetre), ``backbone_mm`` and ``tip_pose`` (first camera's frame),
    ``strain_s_mm`` and ``strain``.

    Raises:
        InputError: ``out_dir`` is a non-empty folder that is not an earlier simulation, unless ``force``; no
            shape of a family fits the cameras' images (a margin of half the stroke inside them) in 1000 draws.
    """
    return written_simulation(out_dir, lambda folder: _write_tubes(folder, config, progress), force=force)


def _write_tubes(folder: Path, config: TubesConfig, progress: bool) -> None:
    """:func:`simulate_tubes`' files, written into ``folder``."""
    import cv2

    rng = np.random.default_rng(config.seed)
    camera, base_poses = tube_cameras(config)
    ends = np.asarray(config.section_ends_mm, np.float64)
    lengths = np.diff(np.concatenate([[0.0], ends]))
    render_s = np.linspace(0.0, config.length_mm, int(round(config.length_mm / RENDER_STEP_MM)) + 1)
    section = np.minimum(np.searchsorted(ends, render_s, side="left"), ends.size - 1)
    radii = np.asarray(config.radii_mm)[section]
    truth_s = np.linspace(0.0, config.length_mm, int(round(config.length_mm)) + 1)
    check_s = truth_s[::2]
    margin = config.line_width_px / 2.0 + 2.0 if config.masks == "centreline" else 2.0 * max(config.radii_mm) + 2.0
    camera_ids = [f"cam{v}" for v in range(config.cameras)]
    (folder / "masks").mkdir()
    frames, truth_frames = [], []
    for index in tqdm(range(config.frames), desc="simulate", unit="frame", disable=not progress):
        family = SHAPE_FAMILIES[index % len(SHAPE_FAMILIES)]
        for _ in range(1000):
            total = np.radians(rng.uniform(config.min_bend_deg, config.max_bend_deg))
            kappas = _draw_kappas(family, total, lengths, rng)
            in_base = tube_backbone(kappas, ends, check_s, np.eye(4))
            if not _touches_itself(in_base[:, :3, 3], check_s, max(config.radii_mm)) and all(
                    _fits(camera, pose @ in_base, margin) for pose in base_poses):
                break
        else:
            raise InputError(f"no {family} shape of {config.min_bend_deg}-{config.max_bend_deg} degrees fits every "
                             f"camera's image, {margin:g} px inside its border, in 1000 draws", key="line_width_px")
        frame_id = f"f{index:03d}"
        views = {}
        for camera_id, pose in zip(camera_ids, base_poses, strict=True):
            name = f"masks/{frame_id}_{camera_id}.png"
            if not cv2.imwrite(str(folder / name), _mask(camera, tube_backbone(kappas, ends, render_s, pose),
                                                         radii, config)):
                raise OSError(f"could not write {folder / name}")
            views[camera_id] = {"mask": name}
        frames.append({"id": frame_id, "views": views} if config.cameras > 1 else {"id": frame_id,
                                                                                   **views[camera_ids[0]]})
        truth_poses = tube_backbone(kappas, ends, truth_s, base_poses[0])
        strain_s = np.linspace(0.0, config.length_mm, 57)
        truth_frames.append({
            "id": frame_id, "shape": family,
            "bend_deg": float(np.degrees(np.sum(np.linalg.norm(kappas, axis=1) * lengths))),
            "kappas": kappas.tolist(), "backbone_s_mm": truth_s.tolist(),
            "backbone_mm": truth_poses[:, :3, 3].tolist(), "tip_pose": truth_poses[-1].tolist(),
            "strain_s_mm": strain_s.tolist(),
            "strain": kappas[np.minimum(np.searchsorted(ends, strain_s, side="left"), ends.size - 1)].tolist()})
    arm = {"length_mm": config.length_mm, "radius_mm": config.radius_profile(), "strains": ["bend_y", "bend_z"]}
    dataset: dict = {"format": "softshape-dataset/1", "arm": arm, "markers_s_mm": [config.length_mm]}
    spec = camera_to_dict(camera)
    if config.cameras > 1:
        dataset["cameras"] = [{"id": camera_id, **spec, "base_pose": pose.tolist()}
                              for camera_id, pose in zip(camera_ids, base_poses, strict=True)]
    else:
        dataset.update(camera=spec, base_pose=base_poses[0].tolist())
    dataset["frames"] = frames
    truth = {"base_pose": base_poses[0].tolist(),
             "base_poses": {camera_id: pose.tolist() for camera_id, pose in zip(camera_ids, base_poses,
                                                                                strict=True)},
             "masks": config.masks, "frames": truth_frames}
    write_json_atomically(truth, folder / "truth.json")
    write_json_atomically(dataset, folder / "dataset.json")

