"""A simulated BR2 rig: ground-truth shapes from pressures, a fisheye camera, markers, a tracker.

The truth is deliberately outside every basis the package offers, so comparing bases means something:

- bending ``kappa_b(s) = K_b(P_b) f(s)`` grows nonlinearly with the bending pressure (``K_b ~ P_b^1.3``) and
  is non-uniform along the arm (``f`` rises towards the tip with a ripple);
- twist ``kappa_t(s) = K_t(P_t) g(s) + c kappa_b(s)`` tapers along the arm and couples a little to bending;
- an optional small out-of-plane bend ``kappa_z`` that a ``["twist", "bend_y"]`` estimator cannot represent.

Two stiffness profiles (``PROFILES``): ``rising`` (the default: bending grows towards the softer tip) and
``falling`` (a second arm, stiffer towards the tip: bending concentrates near the base), so that what is learned
on one arm can be tested on another.

Shapes are integrated with the fourth-order Magnus rule on 2000 steps, far finer than the estimator's.
The camera sits beside the base looking along the arm (as on the seed's rig): the base is ~40 mm below the
optical centre and ~17 mm in front of it, the arm's tangent along the optical axis.

With several cameras (``RigConfig.cameras``) the rig is one of cameras around the base: camera ``v`` is the first
turned about the base's tangent by ``2 pi v / V`` (opposite sides for two), and the arm bends in every direction
(``strains: ["twist", "bend_y", "bend_z"]``): its frames sweep the bending pressure and the bending direction
(``inputs``: ``bend_psi``, ``bend_direction_deg``, ``twist_psi``), the bend profile turned about the tangent.

The simulated tracker reports ``X_sen^mag = (X_mag^cam)^-1 X_tip (X_tip^sen)^-1`` with noise, so that
``X_tip = X_mag^cam X_sen^mag X_tip^sen`` (the seed's Sec. IV-C convention).
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from .._cache import jit
from .._errors import InputError, check_fields
from ..camera import ocamcalib_from_polynomial, write_ocamcalib
from ..geometry import integrate, make_grid, se3_exp
from ..io import write_json_atomically
from ..model import BR2, Arm, silhouette

TRUTH_STEPS = 2000
PROFILES = ("rising", "falling")
RENDER_SECTIONS = 400
RENDER_SUPERSAMPLING = 4

EVERY_DIRECTION = ("twist", "bend_y", "bend_z")
"""The strains of the several-camera rig's arm, which bends in every direction."""

@dataclasses.dataclass(frozen=True)
class RigConfig:
    """What a simulated experiment looks like. Defaults follow the seed's BR2 experiment (Sec. IV).

    Attributes:
        arm: the arm (BR2: 287 mm, radius 12 mm, twist and one-way bending).
        bend_psi, twist_psi: pressure grid ranges; ``grid`` pressures each (``grid x grid`` frames).
        markers: number of markers, evenly spaced from base to tip.
        pixel_noise: standard deviation of the edge pixels (px).
        dropout: probability that an edge is occluded (written as null).
        out_of_plane: amplitude of the unmodelled ``bend_z`` strain (1/mm).
        tracker_noise_mm, tracker_noise_deg: tracker position and orientation noise.
        seed: random seed.
        profile: the arm's stiffness profile, one of ``PROFILES`` (see the module docstring).
        images: also render a JPEG per frame (``images/<id>.jpg``, named by each frame's ``image``).
        band_mm: width of the white marker bands in the images.
        image_noise: grey-level standard deviation of the images' sensor noise.
        jpeg_quality: JPEG quality of the images (0-100).
        cameras: cameras around the base (1: the seed's rig; more: the several-camera form, an arm that bends in
            every direction, see the module docstring).
    """

    arm: Arm = BR2
    grid: int = 10
    bend_psi: tuple[float, float] = (0.0, 25.0)
    twist_psi: tuple[float, float] = (0.0, 20.0)
    markers: int = 7
    pixel_noise: float = 1.0
    dropout: float = 0.0
    out_of_plane: float = 3e-4
    tracker_noise_mm: float = 1.0
    tracker_noise_deg: float = 0.5
    seed: int = 0
    profile: str = "rising"
    images: bool = False
    band_mm: float = 6.0
    image_noise: float = 3.0
    jpeg_quality: int = 90
    cameras: int = 1

    def __post_init__(self):
        checks = [("grid", self.grid >= 1, "a positive whole number"),
                  ("markers", self.markers >= 2, "at least 2"),
                  ("pixel_noise", self.pixel_noise >= 0, "a non-negative number of pixels"),
                  ("dropout", 0 <= self.dropout < 1, "a probability in [0, 1)"),
                  ("tracker_noise_mm", self.tracker_noise_mm >= 0, "a non-negative number of mm"),
                  ("tracker_noise_deg", self.tracker_noise_deg >= 0, "a non-negative number of degrees"),
                  ("band_mm", self.band_mm > 0, "a positive width in mm"),
                  ("image_noise", self.image_noise >= 0, "a non-negative grey-level deviation"),
                  ("profile", self.profile in PROFILES, f"one of {list(PROFILES)}"),
                  ("jpeg_quality", 0 <= self.jpeg_quality <= 100, "a quality from 0 to 100"),
                  ("cameras", self.cameras >= 1, "a positive whole number")]
        check_fields(self, checks)


def true_strain(s: jax.Array, bend_psi: float, twist_psi: float, length_mm: float,
                out_of_plane: float, profile: str = "rising", direction_rad: float = 0.0) -> jax.Array:
    """Ground-truth ``kappa(s)`` ``(..., 3)`` (1/mm) for pressures in psi (see the module docstring); the
    bending turned by ``direction_rad`` from body y towards body z (0 for the one-way BR2)."""
    x = s / length_mm
    # Profiles of unit-order mean over [0, 1]: about 3.2 rad of bending at 25 psi, 2 rad of twist at 20 psi.
    bend_total = 3.4 * (bend_psi / 25.0) ** 1.3
    twist_total = 2.0 * (twist_psi / 20.0) ** 1.1
    if profile == "rising":
        profile_b = 0.55 + 0.9 * x**1.5 + 0.08 * jnp.sin(3.0 * jnp.pi * x)
        profile_t = 1.25 - 0.5 * x + 0.1 * jnp.cos(2.0 * jnp.pi * x)
    else:
        profile_b = 1.5 - 1.1 * x**1.2 + 0.06 * jnp.sin(4.0 * jnp.pi * x)
        profile_t = 0.8 + 0.4 * x**2
    kappa_b = bend_total / length_mm * profile_b
    kappa_t = twist_total / length_mm * profile_t + 0.08 * kappa_b
    kappa_z = out_of_plane * (bend_psi / 25.0) * jnp.sin(jnp.pi * x)
    cos, sin = jnp.cos(direction_rad), jnp.sin(direction_rad)
    return jnp.stack([kappa_t, cos * kappa_b - sin * kappa_z, sin * kappa_b + cos * kappa_z], axis=-1)


def default_camera(width: int = 1280, height: int = 960):
    """A ~180 deg OCamCalib fisheye like the seed's (equidistant-like, ``a0 ~ -300`` px)."""
    ss = np.array([-3.0e2, 0.0, 1.1e-3, -3.5e-7, 1.6e-9])
    return ocamcalib_from_polynomial(ss, center=(height / 2 - 0.3, width / 2 + 7.0),
                                     affine=(1.0004, 0.00007, -0.0002), width=width, height=height)


def default_base_pose(rng: np.random.Generator) -> np.ndarray:
    """Camera-from-base: arm along the optical axis, base below and in front of the lens, a few degrees off."""
    nominal = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
    tilt = np.asarray(se3_exp(jnp.asarray(np.concatenate([rng.normal(scale=0.04, size=3), np.zeros(3)]))))
    pose = np.eye(4)
    pose[:3, :3] = tilt[:3, :3] @ nominal
    pose[:3, 3] = [-3.0, 40.0, 17.0] + rng.normal(scale=1.0, size=3)
    return pose


def rig_base_poses(base_pose: np.ndarray, cameras: int) -> list[np.ndarray]:
    """Camera-from-base transforms ``(4, 4)`` of ``cameras`` cameras around the base: camera ``v`` is the first
    turned about the base's tangent (body x) by ``2 pi v / cameras``."""
    turns = [np.asarray(se3_exp(jnp.asarray([-2.0 * np.pi * v / cameras, 0.0, 0.0, 0.0, 0.0, 0.0])))
             for v in range(cameras)]
    return [base_pose @ turn for turn in turns]


def _rotation_to_quaternion(rot: np.ndarray) -> np.ndarray:
    """Unit quaternion ``[w, x, y, z]`` of a rotation matrix (Shepperd's method)."""
    trace = np.trace(rot)
    candidates = np.array([trace, rot[0, 0], rot[1, 1], rot[2, 2]])
    k = int(np.argmax(candidates))
    if k == 0:
        w = 0.5 * np.sqrt(1.0 + trace)
        q = [w, (rot[2, 1] - rot[1, 2]) / (4 * w), (rot[0, 2] - rot[2, 0]) / (4 * w), (rot[1, 0] - rot[0, 1]) / (4 * w)]
    else:
        i, j, m = k - 1, k % 3, (k + 1) % 3
        v = np.zeros(3)
        v[i] = 0.5 * np.sqrt(1.0 + 2 * rot[i, i] - trace)
        v[j] = (rot[j, i] + rot[i, j]) / (4 * v[i])
        v[m] = (rot[m, i] + rot[i, m]) / (4 * v[i])
        q = [(rot[m, j] - rot[j, m]) / (4 * v[i]), *v]
    q = np.asarray(q)
    return q / np.linalg.norm(q) * (1.0 if q[0] >= 0 else -1.0)


def _random_small_rotation(rng: np.random.Generator, degrees: float) -> np.ndarray:
    return np.asarray(se3_exp(jnp.asarray(np.concatenate([rng.normal(scale=np.radians(degrees), size=3),
                                                          np.zeros(3)]))))[:3, :3]


def simulate(out_dir: str | Path, config: RigConfig = RigConfig(), *, force: bool = False,
             progress: bool = False) -> Path:
    """Write a softshape-dataset/1 folder (``dataset.json``, ``calib_results.txt``) and ``truth.json`` beside it;
    ``progress`` draws a bar over the frames on stderr (rendering images takes most of the time).

    Returns the dataset folder. ``truth.json`` holds ``base_pose``, ``X_mag_cam``, ``X_tip_sen`` and per frame
    ``marker_poses``, ``tip_pose``, ``backbone_mm`` (41 points), ``strain_s_mm`` and ``strain`` samples.

    Raises:
        InputError: ``out_dir`` is a non-empty folder that is not an earlier simulation (it has no
            ``truth.json``), unless ``force``: a user's own dataset there is never replaced by accident.
    """
    return written_simulation(out_dir, lambda folder: _write_simulation(folder, config, progress), force=force)


def written_simulation(out_dir: str | Path, write, *, force: bool = False) -> Path:
    """``write(folder)`` a simulation into ``out_dir``: into a temporary sibling first, moved into ``out_dir`` at
    the end (``dataset.json`` last), so an interrupted simulation (Ctrl-C while rendering) leaves ``out_dir`` as it
    was, not images without a dataset. Returns ``out_dir`` as a ``Path``.

    Raises:
        InputError: ``out_dir`` is a non-empty folder that is not an earlier simulation (it has no ``truth.json``),
            unless ``force``.
    """
    out = Path(out_dir)
    if out.is_dir() and any(out.iterdir()) and not (out / "truth.json").exists() and not force:
        raise InputError("refusing to write into a non-empty folder that is not an earlier simulation "
                         "(--force, or force=True, writes there anyway)", file=out)
    out.parent.mkdir(parents=True, exist_ok=True)
    building = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        write(building)
        out.mkdir(exist_ok=True)
        # dataset.json last: the dataset is whole once it is there
        for name in sorted((p.name for p in building.iterdir()), key=lambda name: name == "dataset.json"):
            if (out / name).is_dir():
                shutil.rmtree(out / name)
            os.replace(building / name, out / name)
    finally:
        shutil.rmtree(building, ignore_errors=True)
    return out


@dataclasses.dataclass(frozen=True, eq=False)
class _Scene:
    """What the BR2 simulators share: the arm, the camera, the rig's base pose, the sampled arc lengths and the
    compiled shape (:func:`_scene`)."""

    arm: Arm
    config: RigConfig
    camera: Any
    base_pose: np.ndarray
    markers: np.ndarray
    backbone_s: np.ndarray
    strain_s: np.ndarray
    render_s: np.ndarray
    strain: Callable
    """``(s, bend_psi, twist_psi, direction_rad)`` -> the true strain ``(..., 3)`` (:func:`true_strain`)."""
    shape: Callable
    """``(bend_psi, twist_psi, direction_rad, transform (4, 4))`` -> the poses at ``markers``, ``backbone_s``,
    ``render_s`` (``transform`` times the rig's camera-from-body), the markers' edge pixels ``(M, 2, 2)`` and their
    visibility ``(M, 2)``."""

    def edges(self, pixels: np.ndarray, visible: np.ndarray, rng: np.random.Generator) -> dict:
        """A frame's ``left_px`` and ``right_px``: the edge ``pixels`` with noise, null where not ``visible``,
        dropped out or outside the image."""
        noisy = pixels + rng.normal(scale=self.config.pixel_noise, size=pixels.shape)
        in_image = np.asarray(self.camera.in_image(jnp.asarray(noisy)))
        seen = visible & (rng.random(visible.shape) >= self.config.dropout) & in_image
        return {side: [noisy[m, k].round(4).tolist() if seen[m, k] else None for m in range(self.markers.size)]
                for k, side in enumerate(("left_px", "right_px"))}

    def image(self, poses: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """The frame of ``poses`` (as :attr:`shape` gives them) rendered by :func:`render_frame`."""
        return render_frame(self.camera, poses[self.markers.size + self.backbone_s.size:], self.render_s,
                            self.markers, self.arm.section_radii(self.render_s), self.config.band_mm, rng,
                            self.config.image_noise)

    def tip(self, poses: np.ndarray) -> np.ndarray:
        return poses[self.markers.size + self.backbone_s.size - 1]

    def truth(self, frame_id: str, poses: np.ndarray, bend: float, twist: float, direction: float) -> dict:
        """A frame's entry of ``truth.json``."""
        markers, backbone = self.markers.size, self.backbone_s.size
        return {"id": frame_id, "marker_poses": poses[:markers].tolist(), "tip_pose": self.tip(poses).tolist(),
                "backbone_mm": poses[markers:markers + backbone, :3, 3].tolist(),
                "strain_s_mm": self.strain_s.tolist(),
                "strain": np.asarray(self.strain(jnp.asarray(self.strain_s), bend, twist, direction)).tolist()}

    def dataset(self, frames: list, folder: Path, cameras: dict | None = None) -> dict:
        """``dataset.json`` of ``frames``, its camera files written into ``folder``: one camera
        (``calib_results.txt``) at the rig's base pose, or ``cameras`` (id -> base pose), ``calib_<id>.txt`` each."""
        dataset = {"format": "softshape-dataset/1", "arm": self.arm.as_json(), "markers_s_mm": self.markers.tolist(),
                   "frames": frames}
        if cameras is None:
            dataset.update(camera={"model": "ocamcalib", "file": "calib_results.txt"},
                           base_pose=self.base_pose.tolist())
            write_ocamcalib(self.camera, folder / "calib_results.txt")
            return dataset
        dataset["cameras"] = [{"id": camera_id, "model": "ocamcalib", "file": f"calib_{camera_id}.txt",
                               "base_pose": pose.tolist()} for camera_id, pose in cameras.items()]
        for camera_id in cameras:
            write_ocamcalib(self.camera, folder / f"calib_{camera_id}.txt")
        return dataset


def _scene(config: RigConfig, arm: Arm, rng: np.random.Generator) -> _Scene:
    """The scene of ``config`` with ``arm``; the base pose drawn from ``rng`` (:func:`default_base_pose`)."""
    camera = default_camera()
    base_pose = default_base_pose(rng)
    markers = np.linspace(0.0, arm.length_mm, config.markers)
    backbone_s = np.linspace(0.0, arm.length_mm, 41)
    strain_s = np.linspace(0.0, arm.length_mm, 57)
    render_s = np.linspace(0.0, arm.length_mm, RENDER_SECTIONS)
    grid = make_grid(arm.length_mm, np.concatenate([markers, backbone_s, render_s]), steps=TRUTH_STEPS)

    def strain(s, bend, twist, direction):
        return true_strain(s, bend, twist, arm.length_mm, config.out_of_plane, config.profile, direction)

    @jit
    def shape(bend, twist, direction, transform):
        poses = transform @ integrate(lambda s: strain(s, bend, twist, direction), jnp.asarray(base_pose), grid,
                                      "magnus4")
        edges = silhouette(poses[: markers.size], arm.section_radii(markers))
        return poses, camera.project(edges), camera.visible(edges)

    return _Scene(arm, config, camera, base_pose, markers, backbone_s, strain_s, render_s, strain, shape)


def _write_simulation(folder: Path, config: RigConfig, progress: bool) -> None:
    """:func:`simulate`'s files, written into ``folder``."""
    rng = np.random.default_rng(config.seed)
    # The images' noise has a stream of its own, so a seed gives the same edges and readings with or without them.
    image_rng = np.random.default_rng([config.seed, 1])
    several = config.cameras > 1
    scene = _scene(config, dataclasses.replace(config.arm, strains=EVERY_DIRECTION) if several else config.arm, rng)
    base_pose = scene.base_pose
    base_poses = rig_base_poses(base_pose, config.cameras)
    from_first = [np.eye(4)] + [pose @ np.linalg.inv(base_pose) for pose in base_poses[1:]]  # the first exact
    camera_ids = [f"cam{v}" for v in range(config.cameras)] if several else [None]

    x_mag_cam = np.asarray(se3_exp(jnp.asarray([0.3, -0.2, 1.4, 80.0, 120.0, 10.0])))
    # The paper's sensor mount: offsets along the tip's x and z, a roll about its x (nothing else).
    x_tip_sen = np.array(se3_exp(jnp.asarray([0.32, 0.0, 0.0, 0.0, 0.0, 0.0])))
    x_tip_sen[:3, 3] = [-7.0, 0.0, -4.0]
    x_sen_tip = np.linalg.inv(x_tip_sen)
    x_cam_mag = np.linalg.inv(x_mag_cam)

    frames, truth_frames = [], []
    for i, j, inputs in tqdm(_pressures(config), desc="simulate", unit="frame", disable=not progress):
        bend, twist, direction = inputs["bend_psi"], inputs["twist_psi"], np.radians(inputs.get("bend_direction_deg",
                                                                                                    0.0))
        frame_id = f"b{i:02d}_t{j:02d}" if not several else f"b{i:02d}_d{j:02d}"
        views = {}
        for camera_id, transform in zip(camera_ids, from_first, strict=True):
            poses, pixels, visible = (np.asarray(x) for x in scene.shape(bend, twist, direction, transform))
            view = scene.edges(pixels, visible, rng)
            if config.images:
                view["image"] = _image_name(frame_id, camera_id)
                (folder / view["image"]).parent.mkdir(parents=True, exist_ok=True)
                _write_jpeg(str(folder / view["image"]), scene.image(poses, image_rng), config.jpeg_quality)
            views[camera_id] = view
            if camera_id == camera_ids[0]:
                first_poses = poses
        reading = x_cam_mag @ scene.tip(first_poses) @ x_sen_tip
        reading[:3, :3] = reading[:3, :3] @ _random_small_rotation(rng, config.tracker_noise_deg)
        reading[:3, 3] += rng.normal(scale=config.tracker_noise_mm / np.sqrt(3.0), size=3)
        frames.append({
            "id": frame_id, **({"views": views} if several else views[None]),
            "tracker": {"position_mm": reading[:3, 3].tolist(),
                        "quaternion_wxyz": _rotation_to_quaternion(reading[:3, :3]).tolist()},
            "inputs": inputs,
        })
        truth_frames.append(scene.truth(frame_id, first_poses, bend, twist, direction))

    by_id = dict(zip(camera_ids, base_poses, strict=True))
    dataset = scene.dataset(frames, folder, by_id if several else None)
    truth = {"base_pose": base_pose.tolist(), "X_mag_cam": x_mag_cam.tolist(), "X_tip_sen": x_tip_sen.tolist(),
             "frames": truth_frames}
    if several:
        truth["base_poses"] = {camera_id: pose.tolist() for camera_id, pose in by_id.items()}
    write_json_atomically(truth, folder / "truth.json")
    write_json_atomically(dataset, folder / "dataset.json")


def _pressures(config: RigConfig) -> list[tuple[int, int, dict]]:
    """Each frame's grid indices and actuation ``inputs``: bending x twist pressures for the one-way BR2;
    bending pressure x bending direction (the twist pressure swept with both) for an arm that bends every way."""
    bends = np.linspace(*config.bend_psi, config.grid)
    twists = np.linspace(*config.twist_psi, config.grid)
    if config.cameras == 1:
        return [(i, j, {"bend_psi": float(bend), "twist_psi": float(twist)})
                for i, bend in enumerate(bends) for j, twist in enumerate(twists)]
    directions = np.linspace(0.0, 360.0, config.grid, endpoint=False)
    return [(i, j, {"bend_psi": float(bend), "bend_direction_deg": float(direction),
                    "twist_psi": float(twists[(i + j) % config.grid])})
            for i, bend in enumerate(bends) for j, direction in enumerate(directions)]


def _write_jpeg(path: str, image: np.ndarray, quality: int) -> None:
    import cv2

    if not cv2.imwrite(path, image, [cv2.IMWRITE_JPEG_QUALITY, quality]):
        raise OSError(f"could not write {path}")


def _image_name(frame_id: str, camera_id: str | None = None) -> str:
    """A frame's image (by one camera of several), relative to the dataset folder."""
    return f"images/{frame_id}.jpg" if camera_id is None else f"images/{camera_id}/{frame_id}.jpg"


def render_frame(camera, poses: np.ndarray, s_mm: np.ndarray, markers_s_mm: np.ndarray,
                 radius_mm: float | np.ndarray, band_mm: float, rng: np.random.Generator, noise: float = 3.0
                 ) -> np.ndarray:
    """A BGR image of the tube (grey) with white marker bands on a dark noisy background.

    The tube is drawn as quadrilaterals between consecutive cross-sections' silhouette points (poses
    ``(S, 4, 4)`` at ``s_mm``, of radius ``radius_mm``: a number, or ``(S,)`` one per cross-section for a radius
    profile) and the tip's end face as a disc (of the last cross-section's radius), farthest first so nearer parts
    cover farther ones, at ``RENDER_SUPERSAMPLING`` times the resolution and averaged down: each pixel's shade is
    the area it has of each polygon, so edges lie where the projection puts them (OpenCV's anti-aliased fill
    spreads them ~0.7 px outwards).
    ``noise`` is the grey-level standard deviation of the sensor noise added last.
    """
    import cv2  # imported where images are touched: `import softshape_jax` does not load OpenCV

    height, width = camera.height, camera.width
    image = np.clip(45.0 + rng.normal(scale=6.0, size=(height, width, 1)), 0, 255).repeat(3, axis=2)
    pieces = tube_pieces(camera, poses, radius_mm)
    middle = 0.5 * (s_mm[1:] + s_mm[:-1])
    on_band = np.min(np.abs(middle[:, None] - markers_s_mm[None, :]), axis=1) <= band_mm / 2
    band, tube = (235, 235, 235), (95, 110, 120)
    painted = _painted(pieces, [band if on_band[k] else tube for _, _, k in pieces], width, height,
                       RENDER_SUPERSAMPLING)
    if painted is not None:
        (low, high), colour, cover = painted
        window = image[low[1]:high[1], low[0]:high[0]]
        image[low[1]:high[1], low[0]:high[0]] = window * (1.0 - cover[..., None]) + colour
    image = cv2.GaussianBlur(image.astype(np.float32), (3, 3), 0.8)
    return np.clip(image + rng.normal(scale=noise, size=image.shape), 0, 255).round().astype(np.uint8)


def tube_pieces(camera, poses: np.ndarray, radius_mm: float | np.ndarray) -> list[tuple[float, np.ndarray, int]]:
    """The tube's polygons in pixels, as ``(depth, polygon (K, 2), piece)``: the quadrilateral between
    cross-sections ``piece`` and ``piece + 1`` of ``poses (S, 4, 4)`` (camera from body; ``radius_mm`` a number or
    ``(S,)``) where the camera sees both, and the tip's end face (``piece`` ``S - 2``, the last quadrilateral's)
    just in front of its last quadrilateral where the camera sees the face, just behind it where the tube hides
    the face (the base's face is on the mount, not seen)."""
    points = silhouette(jnp.asarray(poses), radius_mm)
    pixels = np.asarray(camera.project(points))  # (S, 2, 2)
    visible = np.asarray(camera.visible(points)).all(axis=1)
    depth = np.linalg.norm(poses[:, :3, 3], axis=1)
    drawn = visible[1:] & visible[:-1]
    pieces = [(0.5 * (depth[k] + depth[k + 1]), np.array([pixels[k, 0], pixels[k, 1], pixels[k + 1, 1],
                                                          pixels[k + 1, 0]]), int(k))
              for k in np.flatnonzero(drawn)]
    rim = _end_face(poses[-1], radius_mm if np.ndim(radius_mm) == 0 else float(np.asarray(radius_mm)[-1]))
    if drawn.size and drawn[-1] and np.asarray(camera.visible(jnp.asarray(rim))).all():
        facing = float(np.dot(-poses[-1][:3, 3], poses[-1][:3, 0])) > 0
        key = 0.5 * (depth[-2] + depth[-1]) + (-1e-6 if facing else 1e-6)
        pieces.append((key, np.asarray(camera.project(jnp.asarray(rim))), drawn.size - 1))
    return pieces


def _painted(pieces, shades, width: int, height: int, scale: int):
    """The pieces filled with their shades (BGR triples or grey numbers), farthest first, at ``scale`` times the
    resolution and averaged down, over their bounding box in a ``width x height`` image: ``((low, high), colour
    (h, w[, 3]), cover (h, w))`` with ``low``, ``high`` the box's corners (pixels, ``[u, v]``), or None without
    a piece. ``cover`` is each pixel's area inside some polygon."""
    import cv2

    if not pieces:
        return None
    corners = np.concatenate([polygon for _, polygon, _ in pieces])
    low = np.clip(np.floor(corners.min(axis=0)).astype(int) - 2, 0, [width - 1, height - 1])
    high = np.clip(np.ceil(corners.max(axis=0)).astype(int) + 3, low + 1, [width, height])
    size = (high - low) * scale
    channels = np.size(shades[0])
    colour = np.zeros((size[1], size[0], channels), np.float32)
    cover = np.zeros((size[1], size[0]), np.float32)
    for index in sorted(range(len(pieces)), key=lambda i: -pieces[i][0]):
        # Pixel centres at integers: pixel j of the image spans [j - 0.5, j + 0.5], sub-pixels likewise.
        fine = np.round(((pieces[index][1] - low + 0.5) * scale - 0.5) * 16).astype(np.int32)
        cv2.fillPoly(colour, [fine], np.broadcast_to(shades[index], (channels,)).tolist(), cv2.LINE_8, shift=4)
        cv2.fillPoly(cover, [fine], 1.0, cv2.LINE_8, shift=4)
    down = (high - low)[0], (high - low)[1]
    colour = cv2.resize(colour, down, interpolation=cv2.INTER_AREA).reshape(down[1], down[0], channels)
    return (low, high), colour, cv2.resize(cover, down, interpolation=cv2.INTER_AREA)


def _end_face(pose: np.ndarray, radius_mm: float, count: int = 64) -> np.ndarray:
    """``count`` points ``(count, 3)`` of the rim of the cross-section at ``pose`` (the tube's end face)."""
    angle = np.linspace(0.0, 2.0 * np.pi, count, endpoint=False)
    normal_plane = pose[:3, 1:3]
    return pose[:3, 3] + radius_mm * (np.cos(angle)[:, None] * normal_plane[:, 0] + np.sin(angle)[:, None]
                                      * normal_plane[:, 1])


def _truth_frames(path: str | Path, frame_ids: Sequence[str], keys: Sequence[str]) -> list[list]:
    """Per key, the values of a simulator ``truth.json``'s frames in the order of ``frame_ids``."""
    path = Path(path)
    try:
        frames = {frame["id"]: [frame[key] for key in keys] for frame in json.loads(path.read_text())["frames"]}
    except (OSError, ValueError, KeyError, TypeError) as error:
        raise InputError(f"not a readable truth file ({error})", file=str(path)) from None
    missing = [i for i in frame_ids if i not in frames]
    if missing:
        raise InputError("the truth has no entry for this frame", file=str(path), frame=missing[0])
    return [[frames[i][k] for i in frame_ids] for k in range(len(keys))]


def truth_tip_poses(path: str | Path, frame_ids: Sequence[str]) -> np.ndarray:
    """True tip poses ``(F, 4, 4)`` from a simulator ``truth.json``, in the order of ``frame_ids``."""
    return np.asarray(_truth_frames(path, frame_ids, ["tip_pose"])[0], np.float64)


def truth_strains(path: str | Path, frame_ids: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
    """True strain samples from a simulator ``truth.json``: arc lengths ``(S,)`` and ``kappa (F, S, 3)``
    (1/mm), in the order of ``frame_ids``."""
    s_mm, strains = _truth_frames(path, frame_ids, ["strain_s_mm", "strain"])
    return np.asarray(s_mm[0], np.float64), np.asarray(strains, np.float64)
