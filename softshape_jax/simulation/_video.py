"""A simulated BR2 video: the rig of :func:`simulate` (the same arm, camera, base pose and marker bands) driven
through a smooth actuation sequence and rendered frame by frame into ``video.mp4``, for tests, documentation and a
benchmark of online tracking.

The pressures follow two slow sinusoids each, with phases drawn from the seed, inside the rig's pressure ranges
(``RigConfig``: bending 0-25 psi, twist 0-20 psi)::

    P(t) = lo + (hi - lo) (0.5 + 0.28 sin(2 pi t / T_1 + phi_1) + 0.2 sin(2 pi t / T_2 + phi_2)),

``t`` the frame's time (s), ``T_1``, ``T_2`` the bending's ``periods_s`` and the twist's 1.3 times as long. At the
defaults (30 fps) the tip moves 1.4-1.5 mm from one frame to the next (median) and 4.2 mm at most (measured on
seeds 0, 1 and 2).

Two events disturb the sequence, as in a real recording:

- ``dark``: stretches of frames where the image goes black (sensor noise only) and nothing is seen;
- ``off_view``: stretches where the camera pans away (turns about its vertical axis by ``pan_deg``) so that most of
  the arm projects outside the image, in and out along a raised cosine over ``pan_frames`` frames either side of
  the stretch.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from .._errors import check_fields
from ..geometry import se3_exp
from ..io import write_json_atomically
from ._rig import RigConfig, _scene, written_simulation

DARK_FRAMES = 5
"""Length of the default ``dark`` stretch, from half-way through the video."""
OFF_VIEW_FRAMES = 6
"""Length of the default ``off_view`` stretch, from 11/15 of the way through the video."""


@dataclasses.dataclass(frozen=True)
class VideoConfig:
    """A simulated video of the BR2 rig (module docstring). Every field is static: it fixes what is written.

    Attributes:
        frames: number of video frames.
        fps: frame rate of the video (frames per second); the actuation's time is ``frame / fps``.
        markers: number of markers, evenly spaced from base to tip.
        pixel_noise: standard deviation of the edge pixels written in ``dataset.json`` (px).
        image_noise: grey-level standard deviation of the images' sensor noise.
        seed: random seed (base pose, actuation phases, noise).
        dark: stretches ``(start, stop)`` of frame indices (``stop`` excluded) where the image is black; None: one
            stretch of ``DARK_FRAMES`` frames from ``frames // 2`` (``((150, 155),)`` at 300 frames).
        off_view: stretches ``(start, stop)`` where the camera has panned away from the arm; None: one stretch of
            ``OFF_VIEW_FRAMES`` frames from ``frames * 11 // 15`` (``((220, 226),)`` at 300 frames).
        pan_deg: how far the camera turns away in ``off_view`` (degrees about its vertical axis; at 150 at most 2
            of the 7 markers keep an edge in the image, measured over a 6 x 5 pressure grid at seed 0's base pose).
        pan_frames: frames of the camera's turn away before each ``off_view`` stretch, and back after it.
        periods_s: the bending pressure's two periods (s); the twist pressure's are 1.3 times as long.
    """

    frames: int = 300
    fps: float = 30.0
    markers: int = 7
    pixel_noise: float = 1.0
    image_noise: float = 3.0
    seed: int = 0
    dark: tuple[tuple[int, int], ...] | None = None
    off_view: tuple[tuple[int, int], ...] | None = None
    pan_deg: float = 150.0
    pan_frames: int = 8
    periods_s: tuple[float, float] = (14.0, 6.0)

    def __post_init__(self):
        stretches = "stretches (start, stop) of frame indices with 0 <= start < stop <= frames"
        check_fields(self, [
            ("frames", self.frames >= 1, "a positive whole number"),
            ("fps", self.fps > 0, "a positive frame rate"),
            ("markers", self.markers >= 2, "at least 2"),
            ("pixel_noise", self.pixel_noise >= 0, "a non-negative number of pixels"),
            ("image_noise", self.image_noise >= 0, "a non-negative grey-level deviation"),
            ("dark", self.dark is None or _stretches_within(self.dark, self.frames), stretches),
            ("off_view", self.off_view is None or _stretches_within(self.off_view, self.frames), stretches),
            ("pan_deg", 0 < self.pan_deg <= 180, "an angle in (0, 180] degrees"),
            ("pan_frames", self.pan_frames >= 0, "a non-negative whole number"),
            ("periods_s", len(self.periods_s) == 2 and all(p > 0 for p in self.periods_s), "two positive periods")])

    def dark_stretches(self) -> tuple[tuple[int, int], ...]:
        """``dark``, or its default (see the attributes)."""
        return self.dark if self.dark is not None else _default_stretch(self.frames, self.frames // 2, DARK_FRAMES)

    def off_view_stretches(self) -> tuple[tuple[int, int], ...]:
        """``off_view``, or its default (see the attributes)."""
        if self.off_view is not None:
            return self.off_view
        return _default_stretch(self.frames, self.frames * 11 // 15, OFF_VIEW_FRAMES)


def _stretches_within(stretches, frames: int) -> bool:
    try:
        return all(len(pair) == 2 and all(isinstance(i, (int, np.integer)) for i in pair)
                   and 0 <= pair[0] < pair[1] <= frames for pair in stretches)
    except TypeError:
        return False


def _default_stretch(frames: int, start: int, length: int) -> tuple[tuple[int, int], ...]:
    """``((start, start + length),)`` cut at the last frame; none for a video too short to hold it."""
    stop = min(start + length, frames)
    return ((start, stop),) if start < stop else ()


def _frames_in(stretches) -> list[int]:
    return sorted({i for start, stop in stretches for i in range(start, stop)})


def _pan_weights(frames: int, stretches, ramp: int) -> np.ndarray:
    """Per frame, how far the camera has turned away ``(frames,)``, 0 to 1: 1 through each stretch, a raised
    cosine ``(1 + cos(pi d / (ramp + 1))) / 2`` at ``d`` frames before or after it, up to ``ramp`` frames."""
    index = np.arange(frames)
    weight = np.zeros(frames)
    for start, stop in stretches:
        distance = np.maximum(np.maximum(start - index, index - (stop - 1)), 0)
        weight = np.maximum(weight, np.where(distance <= ramp, 0.5 * (1.0 + np.cos(np.pi * distance / (ramp + 1))),
                                             0.0))
    return weight


def _actuation(config: VideoConfig, rig: RigConfig, phases: np.ndarray) -> np.ndarray:
    """Bending and twist pressures ``(frames, 2)`` (psi) of the video (module docstring), ``phases (4,)`` rad."""
    t = np.arange(config.frames) / config.fps
    columns = []
    for (low, high), scale, phase in ((rig.bend_psi, 1.0, phases[:2]), (rig.twist_psi, 1.3, phases[2:])):
        first, second = (2.0 * np.pi * t / (scale * period) for period in config.periods_s)
        wave = 0.5 + 0.28 * np.sin(first + phase[0]) + 0.2 * np.sin(second + phase[1])
        columns.append(low + (high - low) * wave)
    return np.stack(columns, axis=1)


def simulate_video(out_dir: str | Path, config: VideoConfig = VideoConfig(), *, force: bool = False,
                   progress: bool = False) -> Path:
    """Write a video of the simulated BR2 rig (module docstring) with its dataset and truth; ``progress`` draws a
    bar over the frames on stderr.

    Layout of ``out_dir``:

    - ``video.mp4``: the frames (MPEG-4 part 2, ``mp4v``), ``fps``, 1280 x 960, rendered as ``simulate --images``
      renders its JPEGs (:func:`render_frame`).
    - ``dataset.json`` (softshape-dataset/1) and ``calib_results.txt``: the rig (arm, camera, ``markers_s_mm``,
      the rig's ``base_pose``) and one frame per video frame, ids ``"0"``, ``"1"``, ..., with its noisy marker
      edges (null where not visible or outside the image; every edge null in a dark frame) and ``inputs``
      (``bend_psi``, ``twist_psi``); no ``image`` (the images are the video's). The format has no per-frame base
      pose: where the camera pans (``off_view`` and its turns), the edges are the panned camera's, which the
      dataset's ``base_pose``, the rig's, does not describe; ``truth.json`` has each frame's.
    - ``truth.json``: ``base_pose`` (the rig's), ``fps``, ``dark_frames`` and ``off_view_frames`` (frame indices),
      and per frame ``id``, ``marker_poses``, ``tip_pose``, ``backbone_mm`` (41 points), ``strain_s_mm`` and
      ``strain`` as :func:`simulate` writes them, the poses in the rig's camera frame (that of the dataset's
      ``base_pose``, so they move smoothly through a pan), and ``base_pose`` (camera-from-base of the frame as the
      video shows it) and ``pan_deg``.

    The rig (base pose) of a seed is that of :func:`simulate` with the same seed.

    Raises:
        InputError: ``out_dir`` is a non-empty folder that is not an earlier simulation, unless ``force``.
        OSError: OpenCV cannot write the video.
    """
    return written_simulation(out_dir, lambda folder: _write_video(folder, config, progress), force=force)


def _write_video(folder: Path, config: VideoConfig, progress: bool) -> None:
    """:func:`simulate_video`'s files, written into ``folder``."""
    import cv2

    rig = RigConfig(markers=config.markers, pixel_noise=config.pixel_noise, image_noise=config.image_noise,
                    seed=config.seed)
    rng = np.random.default_rng(config.seed)
    image_rng = np.random.default_rng([config.seed, 1])  # as simulate's: the images' noise a stream of its own
    scene = _scene(rig, rig.arm, rng)
    pressures = _actuation(config, rig, rng.uniform(0.0, 2.0 * np.pi, 4))
    dark = set(_frames_in(config.dark_stretches()))
    pan = config.pan_deg * _pan_weights(config.frames, config.off_view_stretches(), config.pan_frames)
    camera = scene.camera
    path = folder / "video.mp4"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), float(config.fps),
                             (camera.width, camera.height))
    if not writer.isOpened():
        raise OSError(f"OpenCV could not open a video writer (mp4v) for {path}")
    frames, truth_frames = [], []
    try:
        for index in tqdm(range(config.frames), desc="simulate", unit="frame", disable=not progress):
            bend, twist = (float(p) for p in pressures[index])
            # The camera pans: in its frame the scene turns by pan[index] about its y axis.
            turn = np.asarray(se3_exp(jnp.asarray([0.0, np.radians(pan[index]), 0.0, 0.0, 0.0, 0.0]))) \
                if pan[index] > 0 else np.eye(4)
            poses, pixels, visible = (np.asarray(x) for x in scene.shape(bend, twist, 0.0, turn))
            edges = scene.edges(pixels, visible, rng)
            if index in dark:
                edges = {side: [None] * scene.markers.size for side in edges}
                image = np.clip(image_rng.normal(scale=config.image_noise, size=(camera.height, camera.width, 3)),
                                0, 255).round().astype(np.uint8)
            else:
                image = scene.image(poses, image_rng)
            writer.write(image)
            frame_id = str(index)
            frames.append({"id": frame_id, **edges, "inputs": {"bend_psi": bend, "twist_psi": twist}})
            truth_frames.append({**scene.truth(frame_id, np.linalg.inv(turn) @ poses, bend, twist, 0.0),
                                 "base_pose": (turn @ scene.base_pose).tolist(), "pan_deg": float(pan[index])})
    finally:
        writer.release()
    truth = {"base_pose": scene.base_pose.tolist(), "fps": float(config.fps), "dark_frames": sorted(dark),
             "off_view_frames": _frames_in(config.off_view_stretches()), "frames": truth_frames}
    dataset = scene.dataset(frames, folder)
    write_json_atomically(truth, folder / "truth.json")
    write_json_atomically(dataset, folder / "dataset.json")
