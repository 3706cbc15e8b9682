"""The evaluation figures (softshape_jax.evaluation._figures) on small synthetic inputs.

Each figure is read back with OpenCV and checked for what a reader needs from it: its size, that it is not
blank, and that the things it should show are drawn in their colours.
"""

from __future__ import annotations

import subprocess
import sys

import cv2
import numpy as np
import pytest

from softshape_jax.evaluation._figures import (
    BASIS_COLOURS,
    ESTIMATED_COLOUR,
    OBSERVED_COLOUR,
    TRACKER_COLOUR,
    backbones_figure,
    error_map,
    overlay,
    shapes_figure,
    shared_error_limits,
)
from softshape_jax.simulation import default_camera

WIDTH, HEIGHT = 640, 480
MAGENTA_BGR = (255, 0, 255)


def _read(path):
    assert path.is_file()
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    assert image is not None
    return image


def _pixels_like(image_bgr: np.ndarray, colour: str | tuple[int, int, int], tolerance: int = 40) -> int:
    """How many pixels lie within ``tolerance`` (per channel) of ``colour`` (``"#rrggbb"`` or a BGR tuple)."""
    if isinstance(colour, str):
        colour = tuple(int(colour[i:i + 2], 16) for i in (5, 3, 1))  # "#rrggbb" -> (b, g, r)
    difference = np.abs(image_bgr.astype(np.int32) - np.asarray(colour, np.int32))
    return int(np.all(difference <= tolerance, axis=-1).sum())


def _arm_poses(count: int = 40) -> np.ndarray:
    """Cross-sections of a straight arm 300 mm in front of the camera, its tangent (body x) along camera x."""
    poses = np.tile(np.eye(4), (count, 1, 1))
    poses[:, 0, 3] = np.linspace(-120.0, 120.0, count)
    poses[:, 1, 3] = 20.0
    poses[:, 2, 3] = 300.0
    return poses


@pytest.fixture
def frame_image(tmp_path):
    """A dark noisy 640 x 480 frame with a magenta patch of known area (50 x 40 px)."""
    rng = np.random.default_rng(0)
    image = rng.integers(20, 60, size=(HEIGHT, WIDTH, 3), dtype=np.uint8)
    image[20:60, 30:80] = MAGENTA_BGR
    path = tmp_path / "frame.png"
    assert cv2.imwrite(str(path), image)
    return path


def test_overlay_shows_the_image_at_full_resolution_with_edges_points_and_tip(frame_image, tmp_path):
    camera = default_camera(WIDTH, HEIGHT)
    poses = _arm_poses()
    markers = poses[::8, :3, 3][:, None, :] + np.array([[0.0, -12.0, 0.0], [0.0, 12.0, 0.0]])  # (M, 2, 3)
    observed_px = np.asarray(camera.project(markers))
    observed = np.ones(observed_px.shape[:2], bool)
    observed[1, 0] = False  # an occluded edge: not drawn
    tip = poses[-1, :3, 3]
    out = overlay(frame_image, camera, poses, 12.0, observed_px, observed, tip, tmp_path / "figs" / "overlay.png",
                  title="frame 0, basis pwc1")

    assert out == tmp_path / "figs" / "overlay.png"
    image = _read(out)
    # The image is shown one pixel per pixel; the margins add the ticks, the title and the legend.
    assert WIDTH + 50 <= image.shape[1] <= WIDTH + 400
    assert HEIGHT + 30 <= image.shape[0] <= HEIGHT + 150
    assert image.std() > 20
    assert 0.8 * 50 * 40 <= _pixels_like(image, MAGENTA_BGR) <= 1.2 * 50 * 40
    assert _pixels_like(image, ESTIMATED_COLOUR) > 300  # two edges across ~380 px of image
    assert _pixels_like(image, OBSERVED_COLOUR) > 100
    assert _pixels_like(image, TRACKER_COLOUR) > 20


def test_overlay_leaves_the_tip_out_when_the_tracker_has_none(frame_image, tmp_path):
    camera = default_camera(WIDTH, HEIGHT)
    none = np.zeros((3, 2), bool)
    out = overlay(frame_image, camera, _arm_poses(), 12.0, np.zeros((3, 2, 2)), none, np.full(3, np.nan),
                  tmp_path / "overlay.png")
    image = _read(out)
    assert _pixels_like(image, ESTIMATED_COLOUR) > 300
    # The legend's tracker entry and the tip are both absent; the red of the observed points' legend entry stays.
    assert _pixels_like(image, TRACKER_COLOUR) == 0


def test_overlay_refuses_an_unreadable_image(tmp_path):
    with pytest.raises(OSError, match="could not read image"):
        overlay(tmp_path / "missing.png", default_camera(WIDTH, HEIGHT), _arm_poses(), 12.0, np.zeros((1, 2, 2)),
                np.zeros((1, 2), bool), None, tmp_path / "overlay.png")


def _backbones(bend: float) -> np.ndarray:
    """Three arcs ``(3, 30, 3)`` from a base below the camera, reaching forward and bending up by ``bend``."""
    s = np.linspace(0.0, 280.0, 30)
    curves = []
    for k, amount in enumerate((0.2, 0.6, 1.0)):
        y = 40.0 - bend * amount * (s / 280.0) ** 2 * 150.0
        curves.append(np.stack([10.0 * k * s / 280.0, y, 17.0 + s], axis=-1))
    return np.asarray(curves)


def test_shapes_figure_draws_every_basis_in_its_colour(tmp_path):
    backbones = {"pwc1": _backbones(1.0), "poly2": _backbones(0.8)}
    tips = backbones["pwc1"][:, -1] + 3.0
    out = shapes_figure(backbones, tips, tmp_path / "deep" / "shapes_3d.png")
    assert out == tmp_path / "deep" / "shapes_3d.png"
    image = _read(out)
    assert 400 <= image.shape[1] <= 1250 and 300 <= image.shape[0] <= 650
    assert image.std() > 20
    for colour in BASIS_COLOURS[:2]:
        assert _pixels_like(image, colour, tolerance=30) > 200
    assert _pixels_like(image, BASIS_COLOURS[2], tolerance=30) == 0  # no third basis, no third colour


def _workspace(count: int = 25):
    rng = np.random.default_rng(3)
    grid = np.stack(np.meshgrid(np.linspace(-80, 80, 5), np.linspace(-60, 60, 5)), axis=-1).reshape(-1, 2)
    positions = np.column_stack([grid[:, 0], 40.0 + 0.5 * grid[:, 1], 250.0 + grid[:, 1]])
    e1 = rng.uniform(1.0, 8.0, count)
    e2 = rng.uniform(0.5, 4.0, count)
    return positions, e1, e2


def test_error_map_is_drawn_with_two_colour_scales(tmp_path):
    positions, e1, e2 = _workspace()
    out = error_map(positions, e1, e2, "pwc1: tip errors over the workspace", tmp_path / "maps" / "error_map.png")
    assert out == tmp_path / "maps" / "error_map.png"
    image = _read(out)
    assert 900 <= image.shape[1] <= 1250 and 400 <= image.shape[0] <= 600
    assert image.std() > 20


def test_error_map_limits_give_several_maps_one_scale(tmp_path):
    positions, e1, e2 = _workspace()
    default = _read(error_map(positions, e1, e2, "t", tmp_path / "default.png"))
    # Limits at the data's own maxima are what the default picks: the same picture.
    same = _read(error_map(positions, e1, e2, "t", tmp_path / "same.png", limits=(e1.max(), e2.max())))
    assert same.shape == default.shape and np.array_equal(same, default)
    # A wider shared scale recolours the dots (and relabels the bars).
    wider = _read(error_map(positions, e1, e2, "t", tmp_path / "wider.png", limits=(20.0, 10.0)))
    assert wider.shape != default.shape or np.mean(np.any(wider != default, axis=-1)) > 0.002


def test_error_map_marks_frames_without_an_error(tmp_path):
    positions, e1, e2 = _workspace()
    e1[:3] = np.nan
    e2[:3] = np.nan
    image = _read(error_map(positions, e1, e2, "t", tmp_path / "gaps.png"))
    assert image.std() > 20


def test_importing_the_package_does_not_import_matplotlib():
    code = "import sys, softshape_jax; sys.exit(1 if 'matplotlib' in sys.modules else 0)"
    assert subprocess.run([sys.executable, "-c", code], check=False).returncode == 0


@pytest.mark.parametrize("limits", [(0.0, 5.0), (5.0, float("nan")), (5.0,)])
def test_error_map_refuses_limits_that_are_no_scale(tmp_path, limits):
    positions, e1, e2 = _workspace()
    with pytest.raises(ValueError, match="limits"):
        error_map(positions, e1, e2, "t", tmp_path / "bad.png", limits=limits)


def test_shared_error_limits_are_the_largest_errors_over_every_basis():
    errors = {"pwc1": (np.array([1.0, 7.5, np.nan]), np.array([0.5, np.nan, 2.0])),
              "poly3": (np.array([np.nan, 3.0, 2.0]), np.array([4.0, 1.0, 0.5]))}
    assert shared_error_limits(errors) == (7.5, 4.0)
    # No finite error (every frame unsolved) or none above zero still gives a usable scale.
    assert shared_error_limits({"pwc1": (np.full(3, np.nan), np.zeros(3))}) == (1.0, 1.0)


class _StraightArms:
    """A stand-in for a reconstruction Result: ``F`` straight arms along their base tangent, one unsolved."""

    def __init__(self, count: int, rng):
        self.base_pose = np.tile(np.eye(4), (count, 1, 1))
        self.base_pose[:, :3, 3] = rng.normal(0.0, 50.0, (count, 3)) + [0.0, 0.0, 300.0]
        self.unsolved = 1

    def poses(self, s_mm):
        along = np.tile(np.eye(4), (len(self.base_pose), len(s_mm), 1, 1))
        along[..., 0, 3] = np.asarray(s_mm)
        poses = self.base_pose[:, None] @ along
        poses[self.unsolved] = np.nan
        return poses


def test_backbones_figure_draws_the_solved_frames_in_their_base_frame(tmp_path):
    arms = _StraightArms(6, np.random.default_rng(1))
    out = backbones_figure(arms, 287.0, tmp_path / "figures" / "shapes_3d.png", title="pwc2")
    image = _read(out)
    assert 600 <= image.shape[1] <= 950 and 500 <= image.shape[0] <= 800
    assert image.std() > 20
