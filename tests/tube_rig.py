"""An independent rig for marker-free tests: a thin three-section concentric-tube robot seen by two pinhole cameras.

It makes test material that the package did not make, so that the package's mask (contour / centre-line)
reconstruction is checked against geometry, projection and rendering written separately from it. Nothing here
imports ``softshape_jax``; the only shared thing is the data contract ``shared/spec/dataset-format.md``.

- **Robot.** 190 mm long, three sections ending at ``SECTION_ENDS_MM`` (75, 130, 190 mm) with radii 1.5 / 1.0 /
  0.6 mm (``RADIUS_PROFILE``, the contract's radius-profile knots). Each section has a constant curvature
  ``kappa = (0, bend_y, bend_z)`` (bending only, no twist), so the backbone is a chain of three circular arcs,
  built in closed form by the Rodrigues formula (:func:`arc`, :func:`backbone`), not by an ODE integrator.
  Conventions are the contract's: ``X(s) = [[R, p], [0, 1]]``, the body x axis is the tangent,
  ``dR/ds = R hat(kappa)``, ``dp/ds = R e1``; the base frame has the base at its origin and the initial tangent
  along its x axis.
- **Cameras.** Two OpenCV pinhole cameras (``K``, ``dist = [k1, k2, p1, p2, k3]``, 2500 x 2500), 60-120 degrees
  apart around the robot's base axis, 270-300 mm from the middle of its workspace and looking at it
  (:func:`two_cameras`). Projection is ``cv2.projectPoints`` and back-projection ``cv2.undistortPoints`` (iterated
  to convergence), in the contract's pixel convention (``[u, v] = [column, row]``, the centre of the top-left pixel
  is ``[0, 0]``).
- **Masks.** :func:`silhouette_mask` ray-casts the tube: a pixel is arm when the ray through its centre meets the
  solid made of the backbone polyline's capsules (radius from the profile at the closest point), cut flat at the
  base, at each step of the radius (where a tube ends) and, with ``cap="flat"``, at the tip (``cap="round"`` ends
  in the swept sphere). :func:`centreline_mask` draws the projected backbone as a thick line whose width is not the
  tube's diameter, as a segmentation network for thin robots often gives.
- **Datasets.** :func:`write_tube_dataset` writes a ``softshape-dataset/1`` folder (``cameras`` with pinhole
  objects and base poses, per-frame ``views`` with only a ``mask``) and a ``truth.json`` beside it with the true
  backbone in the first camera's frame.

Run ``python tests/tube_rig.py OUT --count 30 --kind silhouette`` to write a set (``--preview PNG`` also draws an
overlay of the first frames' masks and true backbones).
"""

from __future__ import annotations

import argparse
import json
import math
import time
from collections.abc import Sequence
from pathlib import Path
from typing import NamedTuple

import cv2
import numpy as np
from scipy.spatial import cKDTree

LENGTH_MM = 190.0
SECTION_ENDS_MM = (75.0, 130.0, 190.0)
"""Distal arc length of each section; the sections are ``[0, 75]``, ``[75, 130]``, ``[130, 190]`` mm."""
SECTION_LENGTHS_MM = np.diff([0.0, *SECTION_ENDS_MM])
RADIUS_PROFILE = [[0.0, 1.5], [75.0, 1.5], [75.0, 1.0], [130.0, 1.0], [130.0, 0.6], [190.0, 0.6]]
"""The tube radius (mm) as the contract's ``[s_mm, r_mm]`` knots: a step where each outer tube ends."""
IMAGE_SIZE = (2500, 2500)
"""(width, height) of both cameras' images, pixels."""
WORKSPACE_CENTRE = np.array([65.0, 0.0, 0.0])
"""The point the cameras look at (base frame, mm): about the middle of the shapes' reach (base x from about -65
to 190 mm, up to about 160 mm off the base axis)."""
SHAPE_KINDS = ("C", "J", "S", "3D")
MAX_BEND_RAD = 4.7
"""Largest total bend angle ``sum_i |kappa_i| l_i`` drawn (about 270 degrees)."""
TRUTH_STEP_MM = 1.0
SILHOUETTE_STEP_MM = 0.25
CENTRELINE_STEP_MM = 0.5
BORDER_PX = 10.0
"""Every frame's arm (its silhouette, or its centre-line stroke) keeps at least this far inside both images."""
_CRITERIA = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-10)
_E1 = np.array([1.0, 0.0, 0.0])


# --- geometry ------------------------------------------------------------------------------------------------


def hat(v: np.ndarray) -> np.ndarray:
    """``(..., 3)`` -> ``(..., 3, 3)`` skew matrices, ``hat(a) b = a x b``."""
    v = np.asarray(v, np.float64)
    out = np.zeros((*v.shape[:-1], 3, 3))
    out[..., 0, 1], out[..., 0, 2], out[..., 1, 2] = -v[..., 2], v[..., 1], -v[..., 0]
    out[..., 1, 0], out[..., 2, 0], out[..., 2, 1] = v[..., 2], -v[..., 1], v[..., 0]
    return out


def arc(kappa: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Closed-form ``expm([[hat(kappa), e1], [0, 0]] s)``: the body pose after arc length ``s`` of constant
    curvature ``kappa`` ``(3,)`` (1/mm), relative to the start, for ``s`` ``(S,)`` mm -> ``(S, 4, 4)``.

    With ``k = |kappa|``, ``theta = k s`` and ``Kh = hat(kappa)`` (Rodrigues):
    ``R = I + sin(theta)/k Kh + (1 - cos theta)/k^2 Kh^2`` and
    ``p = s e1 + (1 - cos theta)/k^2 Kh e1 + (s - sin(theta)/k)/k^2 Kh^2 e1`` (the integral of ``R e1``),
    with Taylor series where ``theta`` is small.
    """
    kappa = np.asarray(kappa, np.float64)
    s = np.atleast_1d(np.asarray(s, np.float64))
    k = float(np.linalg.norm(kappa))
    theta = k * s
    small = np.abs(theta) < 1e-3
    t2 = theta**2
    safe_k = k if k > 0.0 else 1.0
    a = np.where(small, s * (1.0 - t2 / 6.0 + t2**2 / 120.0), np.sin(theta) / safe_k)
    b = np.where(small, s**2 * (0.5 - t2 / 24.0 + t2**2 / 720.0), (1.0 - np.cos(theta)) / safe_k**2)
    c = np.where(small, s**3 * (1.0 / 6.0 - t2 / 120.0 + t2**2 / 5040.0), (s - np.sin(theta) / safe_k) / safe_k**2)
    kh = hat(kappa)
    kh2 = kh @ kh
    out = np.zeros((s.size, 4, 4))
    out[:, :3, :3] = np.eye(3) + a[:, None, None] * kh + b[:, None, None] * kh2
    out[:, :3, 3] = s[:, None] * _E1 + b[:, None] * (kh @ _E1) + c[:, None] * (kh2 @ _E1)
    out[:, 3, 3] = 1.0
    return out


def backbone(kappas: np.ndarray, s: np.ndarray, base: np.ndarray | None = None) -> np.ndarray:
    """Body poses ``X(s)`` ``(S, 4, 4)`` at arc lengths ``s`` ``(S,)`` in ``[0, LENGTH_MM]``, for per-section
    curvatures ``kappas`` ``(3, 3)`` (1/mm, row ``i`` the section ending at ``SECTION_ENDS_MM[i]``).

    ``base`` ``(4, 4)`` is ``X(0)`` (default: the identity, i.e. poses in the base frame; pass a camera-from-base
    transform for poses in that camera's frame). A chain of closed-form arcs (:func:`arc`).
    """
    kappas = np.asarray(kappas, np.float64).reshape(len(SECTION_ENDS_MM), 3)
    s = np.asarray(s, np.float64)
    start = np.eye(4) if base is None else np.asarray(base, np.float64)
    out = np.empty((s.size, 4, 4))
    begin = 0.0
    for i, (end, length) in enumerate(zip(SECTION_ENDS_MM, SECTION_LENGTHS_MM, strict=True)):
        last = i == len(SECTION_ENDS_MM) - 1
        here = (s >= begin) & ((s <= end) if last else (s < end))
        if here.any():
            out[here] = start @ arc(kappas[i], s[here] - begin)
        start = start @ arc(kappas[i], [length])[0]
        begin = end
    return out


def radius_at(s: np.ndarray, side: str = "mean", radius=RADIUS_PROFILE) -> np.ndarray:
    """The radius (mm) at arc lengths ``s`` of a profile (``[s_mm, r_mm]`` knots) or a constant ``radius``; at a
    step, ``side="before"`` / ``"after"`` picks the proximal / distal value."""
    knots = np.array([[0.0, radius], [LENGTH_MM, radius]]) if np.isscalar(radius) else np.asarray(radius, float)
    eps = {"before": -1e-9, "after": 1e-9, "mean": 0.0}[side] * LENGTH_MM
    return np.interp(np.clip(np.asarray(s, np.float64) + eps, 0.0, LENGTH_MM), knots[:, 0], knots[:, 1])


def dense_s(step_mm: float) -> np.ndarray:
    """Arc lengths from 0 to ``LENGTH_MM`` at most ``step_mm`` apart, with every section end among them."""
    pieces = [np.linspace(a, b, max(2, math.ceil((b - a) / step_mm) + 1))
              for a, b in zip([0.0, *SECTION_ENDS_MM[:-1]], SECTION_ENDS_MM, strict=True)]
    return np.unique(np.concatenate(pieces))


def self_check(trials: int = 20, seed: int = 0) -> float:
    """Largest difference between :func:`backbone` and products of ``scipy.linalg.expm`` over random curvatures
    (tiny ones included, for the series branch); about 1e-13."""
    from scipy.linalg import expm

    rng = np.random.default_rng(seed)
    worst = 0.0
    for trial in range(trials):
        kappas = rng.normal(scale=0.03 if trial % 2 else 1e-6, size=(3, 3))
        kappas[:, 0] = 0.0
        s = rng.uniform(0.0, LENGTH_MM, 25)
        poses = backbone(kappas, s)
        for si, pose in zip(s, poses, strict=True):
            ref, begin = np.eye(4), 0.0
            for kappa, end in zip(kappas, SECTION_ENDS_MM, strict=True):
                xi = np.zeros((4, 4))
                xi[:3, :3], xi[:3, 3] = hat(kappa), _E1
                ref = ref @ expm(xi * (min(si, end) - begin))
                if si <= end:
                    break
                begin = end
            worst = max(worst, float(np.abs(pose - ref).max()))
    return worst


# --- shapes --------------------------------------------------------------------------------------------------


def _draw_shape(kind: str, total_rad: float, rng: np.random.Generator) -> np.ndarray:
    """One ``(3, 3)`` curvature set of the given kind whose bend angles sum (in absolute value) to ``total_rad``."""
    lengths = SECTION_LENGTHS_MM
    if kind == "J":  # nearly straight proximal section, strongly bent distal one
        weights = np.array([rng.uniform(0.0, 0.08), rng.uniform(0.1, 0.3), 0.0])
        weights[2] = 1.0 - weights[:2].sum()
    else:  # about equally curved sections
        weights = lengths * (1.0 + rng.uniform(-0.4, 0.4, 3))
        weights /= weights.sum()
    phi0 = rng.uniform(0.0, 2.0 * np.pi)
    if kind in ("C", "J"):  # one plane, one way
        phis = np.full(3, phi0)
    elif kind == "S":  # one plane, sections bending opposite ways
        signs = [(1, -1, 1), (1, 1, -1), (1, -1, -1)][rng.integers(3)]
        phis = phi0 + np.pi * (np.array(signs) < 0)
    else:  # out of plane: each section bends in its own direction
        phis = phi0 + np.cumsum([0.0, *rng.uniform(np.pi / 4, 3 * np.pi / 4, 2) * rng.choice([-1, 1], 2)])
    curvature = weights * total_rad / lengths
    return np.stack([np.zeros(3), curvature * np.cos(phis), curvature * np.sin(phis)], axis=1)


def tube_shapes(count: int, rng: np.random.Generator, accept=None, max_tries: int = 500, radius=RADIUS_PROFILE
                ) -> np.ndarray:
    """``count`` per-section curvatures ``(count, 3, 3)`` (1/mm; rows the sections, columns twist, bend_y,
    bend_z), twist always 0.

    Frame ``i`` is of kind ``SHAPE_KINDS[i % 4]``: ``C`` (every section bends the same way, about evenly), ``J``
    (nearly straight proximal section, strongly bent distal one), ``S`` (in one plane, sections bending opposite
    ways) or ``3D`` (each section bends in its own direction: bend_y and bend_z both, out of plane). The total bend
    angle ``sum_i |kappa_i| l_i`` is drawn in ``(pi, MAX_BEND_RAD]`` for the frames with ``i % 5 in (0, 2)``
    (two in five, so at least a third above 180 degrees once ``count >= 3``) and in ``[0.5, pi]`` otherwise.

    A shape is redrawn (same kind and angle range) when it comes within the tubes' radii of itself, or when
    ``accept(kappas)`` (optional) says False, e.g. because it leaves a camera's image.
    """
    out = np.empty((count, 3, 3))
    for i in range(count):
        kind, high = SHAPE_KINDS[i % len(SHAPE_KINDS)], i % 5 in (0, 2)
        for _ in range(max_tries):
            total = rng.uniform(np.pi + 0.05, MAX_BEND_RAD) if high else rng.uniform(0.5, np.pi)
            kappas = _draw_shape(kind, total, rng)
            if not _touches_itself(kappas, radius=radius) and (accept is None or accept(kappas)):
                break
        else:
            raise RuntimeError(f"no acceptable {kind} shape in {max_tries} draws (frame {i})")
        out[i] = kappas
    return out


def tube_motion(count: int, rng: np.random.Generator, accept=None, frames_per_key: int = 8,
                radius=RADIUS_PROFILE) -> np.ndarray:
    """A smooth motion of ``count`` frames ``(count, 3, 3)`` through key shapes drawn by :func:`tube_shapes` (all
    its kinds and bends), ``frames_per_key`` frames apart, the curvatures between them interpolated linearly; a key
    is skipped where a frame on the way to it fails the keys' own checks."""
    keys = math.ceil(count / frames_per_key) + 1
    pool = list(tube_shapes(4 * keys, rng, accept, radius=radius))
    out = [pool.pop(0)]
    while len(out) < count:
        if not pool:
            raise RuntimeError("no key shape reachable from the last one")
        key = pool.pop(0)
        way = [out[-1] + (key - out[-1]) * k / frames_per_key for k in range(1, frames_per_key + 1)]
        if all(not _touches_itself(w, radius=radius) and (accept is None or accept(w)) for w in way):
            out.extend(way)
    return np.asarray(out[:count])


def bend_angle(kappas: np.ndarray) -> np.ndarray:
    """Total bend angle ``sum_i |kappa_i| l_i`` (rad) of curvature sets ``(..., 3, 3)``."""
    return (np.linalg.norm(np.asarray(kappas), axis=-1) * SECTION_LENGTHS_MM).sum(axis=-1)


def _touches_itself(kappas: np.ndarray, clearance_mm: float = 1.0, radius=RADIUS_PROFILE) -> bool:
    """Whether two parts of the tube more than 10 mm (or four radii) apart along it come closer than their radii
    + clearance."""
    s = dense_s(TRUTH_STEP_MM)
    p = backbone(kappas, s)[:, :3, 3]
    r = radius_at(s, radius=radius)
    far_along = np.abs(s[:, None] - s[None, :]) > max(10.0, 4.0 * r.max())
    gap = np.linalg.norm(p[:, None] - p[None, :], axis=-1) - r[:, None] - r[None, :] - clearance_mm
    return bool(np.any(far_along & (gap < 0.0)))


# --- cameras -------------------------------------------------------------------------------------------------


class Camera(NamedTuple):
    """An OpenCV pinhole camera and where it is.

    Attributes:
        id: the camera's id in dataset.json.
        K: ``(3, 3)`` camera matrix.
        dist: ``(5,)`` OpenCV distortion ``k1 k2 p1 p2 k3``.
        size: ``(width, height)`` pixels.
        base_pose: ``(4, 4)`` camera-from-base transform (the arm's base pose ``X(0)`` in this camera's frame).
    """

    id: str
    K: np.ndarray
    dist: np.ndarray
    size: tuple[int, int]
    base_pose: np.ndarray

    def spec(self) -> dict:
        """This camera's contract object (``pinhole``), without ``id`` and ``base_pose``."""
        return {"model": "pinhole", "K": self.K.tolist(), "dist": self.dist.tolist(), "width": self.size[0],
                "height": self.size[1]}


def look_at(eye: np.ndarray, target: np.ndarray, right_hint: np.ndarray, roll_rad: float = 0.0) -> np.ndarray:
    """Camera-from-base ``(4, 4)`` for a camera at ``eye`` (base frame) looking at ``target``, its x axis (image
    right) as close to ``right_hint`` as can be, then rolled by ``roll_rad`` about the optical axis."""
    z = np.asarray(target, np.float64) - eye
    z /= np.linalg.norm(z)
    x = right_hint - (right_hint @ z) * z
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    c, s = np.cos(roll_rad), np.sin(roll_rad)
    x, y = c * x + s * y, -s * x + c * y
    pose = np.eye(4)
    pose[:3, :3] = np.stack([x, y, z])  # rows: the camera's axes in the base frame
    pose[:3, 3] = -pose[:3, :3] @ eye
    return pose


def two_cameras(rng: np.random.Generator | None = None) -> list[Camera]:
    """The rig's two cameras, ``cam0`` and ``cam1``.

    Each looks at ``WORKSPACE_CENTRE`` from ``distance`` mm, with its image's right along the robot's base axis
    (base x) and a small roll; the two sit ``separation`` apart around the base axis and a little off the plane
    through the centre square to it. Without ``rng`` the rig is fixed (fx 2600 / 2750 px, 280 / 290 mm, 95 degrees
    apart); with ``rng`` everything is drawn: fx in [2500, 2900] px (fy within 0.3 %), principal point within 25 px
    of the centre, k1 in [-0.1, 0.1], k2 in [-0.05, 0.05], p1, p2 within 5e-4, k3 within 0.02, distance in
    [270, 300] mm, separation in [60, 120] degrees.
    """
    width, height = IMAGE_SIZE
    if rng is None:
        fx, fy = [2600.0, 2750.0], [2601.5, 2748.0]
        cx, cy = [width / 2 - 0.5 + 7.3, width / 2 - 0.5 - 11.2], [height / 2 - 0.5 - 5.1, height / 2 - 0.5 + 9.6]
        dists = [[-0.08, 0.03, 2e-4, -3e-4, 0.0], [0.06, -0.02, -1e-4, 2e-4, 0.005]]
        distance, around = [280.0, 290.0], np.radians([-35.0, 60.0])
        tilt, roll = np.radians([8.0, -6.0]), np.radians([2.0, -3.0])
    else:
        fx = rng.uniform(2500.0, 2900.0, 2)
        fy = fx * (1.0 + rng.uniform(-0.003, 0.003, 2))
        cx = width / 2 - 0.5 + rng.uniform(-25.0, 25.0, 2)
        cy = height / 2 - 0.5 + rng.uniform(-25.0, 25.0, 2)
        dists = np.stack([rng.uniform(-0.1, 0.1, 2), rng.uniform(-0.05, 0.05, 2), rng.uniform(-5e-4, 5e-4, 2),
                          rng.uniform(-5e-4, 5e-4, 2), rng.uniform(-0.02, 0.02, 2)], axis=1).tolist()
        distance = rng.uniform(270.0, 300.0, 2)
        first = rng.uniform(0.0, 2.0 * np.pi)
        around = [first, first + np.radians(rng.uniform(60.0, 120.0))]
        tilt, roll = np.radians(rng.uniform(-12.0, 12.0, 2)), np.radians(rng.uniform(-5.0, 5.0, 2))
    cameras = []
    for v in range(2):
        direction = np.array([np.sin(tilt[v]), np.cos(tilt[v]) * np.cos(around[v]),
                              np.cos(tilt[v]) * np.sin(around[v])])
        K = np.array([[fx[v], 0.0, cx[v]], [0.0, fy[v], cy[v]], [0.0, 0.0, 1.0]])
        pose = look_at(WORKSPACE_CENTRE + distance[v] * direction, WORKSPACE_CENTRE, _E1, roll[v])
        cameras.append(Camera(f"cam{v}", K, np.asarray(dists[v], np.float64), IMAGE_SIZE, pose))
    return cameras


def project(points_cam: np.ndarray, K: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Pixels ``(N, 2)`` ``[u, v]`` of camera-frame points ``(N, 3)`` (``cv2.projectPoints``)."""
    points = np.ascontiguousarray(np.asarray(points_cam, np.float64).reshape(-1, 1, 3))
    pixels, _ = cv2.projectPoints(points, np.zeros(3), np.zeros(3), np.asarray(K, np.float64),
                                  np.asarray(dist, np.float64))
    return pixels.reshape(-1, 2)


def back_project(pixels: np.ndarray, K: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Normalised ray coordinates ``(N, 2)`` ``(x/z, y/z)`` of pixels ``(N, 2)`` ``[u, v]``
    (``cv2.undistortPoints``, iterated to convergence)."""
    pixels = np.ascontiguousarray(np.asarray(pixels, np.float64).reshape(-1, 1, 2))
    return cv2.undistortPoints(pixels, np.asarray(K, np.float64), np.asarray(dist, np.float64),
                               criteria=_CRITERIA).reshape(-1, 2)


def image_radius_px(poses_cam: np.ndarray, radius_mm: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Upper bounds ``(S,)`` of the tube's half-width in the image at each pose (ignoring distortion, which
    callers allow for): ``f r sqrt(1 + |m|^2) / (z - r)`` with ``m`` the normalised image point."""
    p = poses_cam[:, :3, 3]
    m2 = (p[:, 0] ** 2 + p[:, 1] ** 2) / p[:, 2] ** 2
    return max(K[0, 0], K[1, 1]) * radius_mm * np.sqrt(1.0 + m2) / (p[:, 2] - radius_mm)


# --- masks ---------------------------------------------------------------------------------------------------


def silhouette_mask(poses_cam: np.ndarray, s_mm: np.ndarray, K: np.ndarray, dist: np.ndarray,
                    size: tuple[int, int] = IMAGE_SIZE, *, radius=RADIUS_PROFILE, cap: str = "round",
                    supersample: int = 1, chunk: int = 1 << 21) -> np.ndarray:
    """The tube's silhouette ``(height, width)`` uint8 (255 arm, 0 background), by ray casting.

    The solid is the union of the capsules (radius ``r`` at the closest point) around the backbone polyline
    through ``poses_cam[:, :3, 3]``, cut flat by the base's cross-section plane, by the cross-section plane of each
    step down of the radius (where an outer tube ends) and, for ``cap="flat"``, by the tip's; ``cap="round"``
    leaves the tip's swept half sphere. A pixel is arm when the ray through its centre (``supersample=1``) meets
    the solid; with an odd ``supersample=n`` it is tested at ``n x n`` points spread evenly over the pixel and is
    arm when most of them hit (a binary mask still, nearly the same as the centre's; odd, so there are no ties).

    Only pixels in a band around the projected backbone (``cv2.polylines``, wider than the tube's image) are
    tested; for each polyline segment the candidate rays are those whose normalised image point lies within a
    bound of the segment's midpoint (``cKDTree``), and each (ray, segment) pair is decided exactly: the ray,
    clipped to the segment's cutting half-spaces, is closer to the segment than ``r``.

    Args:
        poses_cam: ``(S, 4, 4)`` body poses in the camera frame at ``s_mm`` (densely: :func:`dense_s`, with the
            radius profile's steps among them).
        s_mm: ``(S,)`` increasing arc lengths.
        K, dist: the camera (OpenCV).
        size: ``(width, height)``.
        radius: a number or ``[s_mm, r_mm]`` knots (linear between knots, a step as two knots at one ``s_mm``).
        cap: ``"round"`` or ``"flat"`` tip.
        supersample: rays per pixel side (odd).
        chunk: (ray, segment) pairs decided at once.
    """
    if cap not in ("round", "flat"):
        raise ValueError(f"cap must be 'round' or 'flat', got {cap!r}")
    if supersample < 1 or supersample % 2 == 0:
        raise ValueError(f"supersample must be a positive odd number, got {supersample!r}")
    width, height = size
    s_mm = np.asarray(s_mm, np.float64)
    knots = np.array([[0.0, radius], [s_mm[-1], radius]]) if np.isscalar(radius) else np.asarray(radius, float)
    eps = 1e-9 * max(1.0, s_mm[-1])

    def r_of(s):
        return np.interp(s, knots[:, 0], knots[:, 1])

    p, t = poses_cam[:, :3, 3], poses_cam[:, :3, 0]
    a_pt, b_pt = p[:-1], p[1:]
    r_a, r_b = r_of(s_mm[:-1] + eps), r_of(s_mm[1:] - eps)  # each segment's own end radii (steps at its ends)
    r_max = np.maximum(r_a, r_b)
    # Cutting planes: keep (q - c) . n <= 0 (distal ends) or >= 0 (proximal ends), for the segments near each end.
    num_seg = len(s_mm) - 1
    dist_n, dist_c, has_dist = np.zeros((num_seg, 3)), np.zeros(num_seg), np.zeros(num_seg, bool)
    prox_n, prox_c, has_prox = np.zeros((num_seg, 3)), np.zeros(num_seg), np.zeros(num_seg, bool)
    ends = [(0, "proximal")]
    for k in range(1, len(s_mm) - 1):
        before, after = r_of(s_mm[k] - eps), r_of(s_mm[k] + eps)
        if before > after + 1e-12:
            ends.append((k, "distal"))
        elif after > before + 1e-12:
            ends.append((k, "proximal"))
    if cap == "flat":
        ends.append((len(s_mm) - 1, "distal"))
    for k, side in ends:
        reach = 3.0 * r_of(s_mm[k] + (eps if side == "proximal" else -eps)) + 1.0
        if side == "distal":
            near = (s_mm[1:] <= s_mm[k] + eps) & (s_mm[1:] >= s_mm[k] - reach)
            dist_n[near], dist_c[near], has_dist[near] = t[k], t[k] @ p[k], True
        else:
            near = (s_mm[:-1] >= s_mm[k] - eps) & (s_mm[:-1] <= s_mm[k] + reach)
            prox_n[near], prox_c[near], has_prox[near] = t[k], t[k] @ p[k], True

    # Candidate pixels: a band around the projected backbone, wider than the tube's image (with room for distortion).
    half_px = image_radius_px(poses_cam, r_of(s_mm), K)
    thickness = int(np.ceil(2.0 * (1.3 * half_px.max() + 4.0))) | 1
    band = np.zeros((height, width), np.uint8)
    cv2.polylines(band, [np.round(project(p, K, dist) * 16).astype(np.int32)], False, 255, thickness,
                  cv2.LINE_8, shift=4)
    rows, cols = np.nonzero(band)
    n = int(supersample)
    offsets = (np.arange(n) + 0.5) / n - 0.5
    du, dv = (x.ravel() for x in np.meshgrid(offsets, offsets))
    pixels = np.stack([(cols[:, None] + du).ravel(), (rows[:, None] + dv).ravel()], axis=1)
    rays_xy = back_project(pixels, K, dist)
    rays = np.concatenate([rays_xy, np.ones((len(rays_xy), 1))], axis=1)
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)

    # Which rays can meet segment j: a point within h/2 + r of its midpoint M projects within
    # (h/2 + r) sqrt(1 + |m|^2) / (M_z - h/2 - r) of m = M_xy / M_z.
    mid = 0.5 * (a_pt + b_pt)
    reach = 0.5 * np.linalg.norm(b_pt - a_pt, axis=1) + r_max
    if np.any(mid[:, 2] <= reach):
        raise ValueError("the tube reaches behind the camera's centre")
    m = mid[:, :2] / mid[:, 2:]
    bound = 1.01 * reach * np.sqrt(1.0 + (m**2).sum(axis=1)) / (mid[:, 2] - reach) + 1e-12
    found = cKDTree(rays_xy).query_ball_point(m, bound, return_sorted=False)
    counts = np.fromiter((len(x) for x in found), np.int64, num_seg)
    ray_index = np.concatenate([np.asarray(x, np.int64) for x in found] + [np.zeros(0, np.int64)])
    seg_index = np.repeat(np.arange(num_seg), counts)

    segments = _Segments(a_pt, b_pt - a_pt, r_a, r_b, dist_n, dist_c, has_dist, prox_n, prox_c, has_prox)
    hit = np.zeros(len(rays), bool)
    for start in range(0, len(ray_index), chunk):
        ri, sj = ray_index[start:start + chunk], seg_index[start:start + chunk]
        hit[ri[_rays_meet_segments(rays[ri], sj, segments)]] = True
    coverage = hit.reshape(-1, n * n).mean(axis=1)
    mask = np.zeros((height, width), np.uint8)
    mask[rows, cols] = np.where(coverage > 0.5, 255, 0).astype(np.uint8)
    rim = cv2.subtract(band, cv2.erode(band, np.ones((3, 3), np.uint8)))
    if np.any(mask[rim > 0]):  # (would mean the band missed some of the tube)
        raise RuntimeError("the silhouette reaches the edge of the candidate band")
    return mask


class _Segments(NamedTuple):
    """The backbone polyline's ``J`` segments ``a + mu e``, ``mu in [0, 1]``, their end radii and cutting planes
    (keep ``q . n <= c`` for a distal cut, ``q . n >= c`` for a proximal one, where ``has_*``)."""

    a: np.ndarray  # (J, 3)
    e: np.ndarray  # (J, 3)
    r_a: np.ndarray  # (J,)
    r_b: np.ndarray
    dist_n: np.ndarray  # (J, 3)
    dist_c: np.ndarray  # (J,)
    has_dist: np.ndarray  # (J,) bool
    prox_n: np.ndarray
    prox_c: np.ndarray
    has_prox: np.ndarray


def _rays_meet_segments(d: np.ndarray, j: np.ndarray, seg: _Segments) -> np.ndarray:
    """Per pair ``(d[i], j[i])``: whether the ray ``lambda d`` (unit ``d`` ``(N, 3)``, ``lambda >= 0``), clipped to
    segment ``j``'s kept half-spaces, comes within ``r(mu)`` (linear from ``r_a`` to ``r_b``) of the segment: the
    exact closest points of two clamped segments (Ericson, Real-Time Collision Detection, 5.1.9)."""
    lo, hi = np.zeros(len(d)), np.full(len(d), np.inf)
    for normal, const, has, distal in ((seg.dist_n, seg.dist_c, seg.has_dist, True),
                                       (seg.prox_n, seg.prox_c, seg.has_prox, False)):
        i = np.nonzero(has[j])[0]
        if i.size == 0:
            continue
        dn, c = np.einsum("ij,ij->i", d[i], normal[j[i]]), const[j[i]]
        sign = 1.0 if distal else -1.0  # keep sign (lambda dn - c) <= 0
        with np.errstate(divide="ignore", invalid="ignore"):
            bound = c / dn
        upper, lower = sign * dn > 0, sign * dn < 0
        hi[i] = np.where(upper, np.minimum(hi[i], bound), hi[i])
        lo[i] = np.where(lower, np.maximum(lo[i], bound), lo[i])
        hi[i] = np.where((dn == 0) & (sign * c < 0), -np.inf, hi[i])
    top = np.maximum(lo, hi)
    a, e_vec = seg.a[j], seg.e[j]
    e = np.einsum("ij,ij->i", e_vec, e_vec)
    aa = np.einsum("ij,ij->i", a, a)
    c = -np.einsum("ij,ij->i", d, a)  # d . (ray origin - a)
    f = -np.einsum("ij,ij->i", e_vec, a)  # e . (ray origin - a)
    bb = np.einsum("ij,ij->i", d, e_vec)
    denom = e - bb**2  # (|d| = 1)
    with np.errstate(divide="ignore", invalid="ignore"):
        lam = np.where(denom > 1e-12 * e, (bb * f - c * e) / denom, lo)
    lam = np.clip(lam, lo, top)
    mu = (bb * lam + f) / e
    lam = np.where(mu < 0.0, np.clip(-c, lo, top), np.where(mu > 1.0, np.clip(bb - c, lo, top), lam))
    mu = np.clip(mu, 0.0, 1.0)
    gap2 = lam**2 + aa + mu**2 * e + 2.0 * lam * c - 2.0 * lam * mu * bb - 2.0 * mu * f
    radius = seg.r_a[j] + mu * (seg.r_b[j] - seg.r_a[j])
    return (lo <= hi) & (gap2 <= radius**2)


def centreline_mask(poses_cam: np.ndarray, K: np.ndarray, dist: np.ndarray, size: tuple[int, int] = IMAGE_SIZE,
                    thickness_px: int = 40) -> np.ndarray:
    """The projected backbone ``(height, width)`` uint8 (255 arm): the pixels of ``poses_cam[:, :3, 3]`` (dense,
    e.g. every 0.5 mm) drawn as one ``thickness_px`` wide polyline (``cv2.polylines``, 8-connected, no
    anti-aliasing, 1/16 px vertex precision). Its width is the stroke's, not the tube's diameter."""
    width, height = size
    mask = np.zeros((height, width), np.uint8)
    cv2.polylines(mask, [np.round(project(poses_cam[:, :3, 3], K, dist) * 16).astype(np.int32)], False, 255,
                  int(thickness_px), cv2.LINE_8, shift=4)
    return mask


def fits_in_image(poses_cam: np.ndarray, s_mm: np.ndarray, camera: Camera, half_width_px: float | None = None,
                  border_px: float = BORDER_PX, radius=RADIUS_PROFILE) -> bool:
    """Whether the arm lies in front of ``camera`` and at least ``border_px`` inside its image: its projected
    backbone, widened by its image half-width (or ``half_width_px``, e.g. half a centre-line stroke)."""
    p = poses_cam[:, :3, 3]
    r = radius_at(s_mm, radius=radius)
    if np.any(p[:, 2] <= 5.0 * r + 1.0):
        return False
    half = image_radius_px(poses_cam, r, camera.K) * 1.2 if half_width_px is None else half_width_px
    uv = project(p, camera.K, camera.dist)
    width, height = camera.size
    margin = half + border_px
    return bool(np.all((uv[:, 0] >= margin) & (uv[:, 0] <= width - 1 - margin)
                       & (uv[:, 1] >= margin) & (uv[:, 1] <= height - 1 - margin)))


def marker_edges(poses_cam: np.ndarray, radius_mm: np.ndarray, K: np.ndarray, dist: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Left and right edge pixels ``(M, 2)`` of circular cross-sections ``(M, 4, 4)`` (camera frame) of radii
    ``(M,)``: the rim points ``x = p + r m`` (``m`` a unit vector normal to the tangent ``t``) whose viewing ray
    grazes the tube, ``x . m = 0``, i.e. ``(p . n1) cos f + (p . n2) sin f = -r`` for ``m = cos f n1 + sin f n2``
    (solved for ``f`` in closed form), projected by ``cv2.projectPoints``. Left is the one on the side of
    ``-(p_perp x t)`` (the contract's ``u x t`` with the sign the other way), ``p_perp`` the part of ``p`` normal
    to ``t``."""
    left, right = [], []
    for pose, r in zip(poses_cam, np.broadcast_to(radius_mm, len(poses_cam)), strict=True):
        t, p = pose[:3, 0], pose[:3, 3]
        n1, n2 = pose[:3, 1], pose[:3, 2]
        a, b = p @ n1, p @ n2
        middle, half = np.arctan2(b, a), np.arccos(np.clip(-r / np.hypot(a, b), -1.0, 1.0))
        points = [p + r * (np.cos(f) * n1 + np.sin(f) * n2) for f in (middle - half, middle + half)]
        p_perp = p - (p @ t) * t
        side = np.cross(p_perp, t)
        first_left = (points[0] - p) @ side < 0.0
        left.append(points[0] if first_left else points[1])
        right.append(points[1] if first_left else points[0])
    return project(np.array(left), K, dist), project(np.array(right), K, dist)


# --- datasets ------------------------------------------------------------------------------------------------


def write_tube_dataset(folder: str | Path, count: int, *, kind: str = "silhouette", seed: int = 0, cap: str = "round",
                       views: int = 2, cameras: Sequence[Camera] | None = None, thickness_px: int = 40,
                       supersample: int = 1, markers_s_mm: Sequence[float] = (LENGTH_MM,), radius=RADIUS_PROFILE,
                       edge_noise_px: float | None = None, motion: bool = False) -> Path:
    """Write a ``softshape-dataset/1`` folder of ``count`` mask-only frames and its ``truth.json``.

    Layout: ``dataset.json``, ``truth.json``, ``masks/f000_cam0.png``, ... With ``views=2`` the dataset has
    ``cameras`` (``cam0``, ``cam1``: pinhole objects with their ``base_pose``) and each frame ``views: {cam0:
    {mask}, cam1: {mask}}``; with ``views=1`` it has ``camera`` and ``base_pose`` at the top level (the first
    camera) and each frame its ``mask``. The arm is ``length_mm`` 190, ``radius_mm`` the profile knots
    ``RADIUS_PROFILE`` (for ``kind="centreline"`` too: the physical tube), ``strains`` ``["bend_y", "bend_z"]``.
    Without ``edge_noise_px`` the frames have no edge lists, so ``markers_s_mm`` (the loader needs at least one
    marker) is only nominal; with it, each view has the markers' ``left_px`` and ``right_px``
    (:func:`marker_edges`) with Gaussian noise of that many pixels in each coordinate (seeded by ``seed``).

    ``truth.json``: ``base_pose`` (the first camera's), ``base_poses`` (per camera id), ``cap``, ``kind`` and per
    frame ``id``, ``shape`` (C/J/S/3D), ``bend_deg``, ``kappas`` (3 x 3, per section), ``section_ends_mm``,
    ``backbone_s_mm`` (every 1 mm), ``backbone_mm`` (``p(s)`` there, first camera's frame), ``tip_mm``,
    ``tip_pose`` (4 x 4), ``marker_poses`` (at ``markers_s_mm``), ``strain_s_mm`` and ``strain`` (``kappa(s)``).

    Args:
        folder: where to write (created; earlier files of the same names are replaced).
        count: number of frames.
        kind: ``"silhouette"`` (ray-cast tube, :func:`silhouette_mask`) or ``"centreline"`` (a ``thickness_px``
            stroke along the projected backbone, :func:`centreline_mask`).
        seed: the shapes' seed (the cameras are the fixed pair unless ``cameras`` is given).
        cap: the tip's end for silhouettes, ``"round"`` or ``"flat"``.
        views: 2, or 1 for the first camera alone.
        cameras: the cameras (default :func:`two_cameras` ``()``).
        thickness_px, supersample: passed to the mask renderers.
        markers_s_mm: the dataset's markers.
        radius: the tube's radius, a number or ``[s_mm, r_mm]`` knots (default ``RADIUS_PROFILE``; e.g. 7 mm
            for an arm as thick for its length as a soft arm).
        edge_noise_px: with a number, the frames have marker edges, that noisy.
        motion: the frames are one smooth motion (:func:`tube_motion`; ``shape`` ``"motion"`` in the truth),
            not independent shapes.

    Returns:
        The folder, as a ``Path``.
    """
    if kind not in ("silhouette", "centreline"):
        raise ValueError(f"kind must be 'silhouette' or 'centreline', got {kind!r}")
    if views not in (1, 2):
        raise ValueError(f"views must be 1 or 2, got {views!r}")
    folder = Path(folder)
    (folder / "masks").mkdir(parents=True, exist_ok=True)
    cameras = list(two_cameras() if cameras is None else cameras)[:views]
    render_s = dense_s(SILHOUETTE_STEP_MM if kind == "silhouette" else CENTRELINE_STEP_MM)
    check_s = dense_s(2.0)
    half = None if kind == "silhouette" else thickness_px / 2.0 + 1.0

    def accept(kappas):
        return all(fits_in_image(backbone(kappas, check_s, camera.base_pose), check_s, camera, half, radius=radius)
                   for camera in cameras)

    rng = np.random.default_rng(seed)
    shapes = (tube_motion if motion else tube_shapes)(count, rng, accept, radius=radius)
    truth_s = dense_s(TRUTH_STEP_MM)
    strain_s = np.linspace(0.0, LENGTH_MM, 57)
    markers = np.asarray(markers_s_mm, np.float64)
    frames, truth_frames = [], []
    for index, kappas in enumerate(shapes):
        frame_id = f"f{index:03d}"
        seen = {}
        for camera in cameras:
            poses = backbone(kappas, render_s, camera.base_pose)
            if kind == "silhouette":
                mask = silhouette_mask(poses, render_s, camera.K, camera.dist, camera.size, radius=radius, cap=cap,
                                       supersample=supersample)
            else:
                mask = centreline_mask(poses, camera.K, camera.dist, camera.size, thickness_px)
            name = f"masks/{frame_id}_{camera.id}.png"
            if not cv2.imwrite(str(folder / name), mask):
                raise OSError(f"could not write {folder / name}")
            seen[camera.id] = {"mask": name}
            if edge_noise_px is not None:
                at_markers = backbone(kappas, markers, camera.base_pose)
                edges = marker_edges(at_markers, radius_at(markers, radius=radius), camera.K, camera.dist)
                for key, pixels in zip(("left_px", "right_px"), edges, strict=True):
                    seen[camera.id][key] = (pixels + rng.normal(0.0, edge_noise_px, pixels.shape)).tolist()
        frames.append({"id": frame_id, "views": seen} if views == 2 else {"id": frame_id, **seen[cameras[0].id]})
        first = cameras[0].base_pose
        truth_poses = backbone(kappas, truth_s, first)
        section = np.searchsorted(np.asarray(SECTION_ENDS_MM[:-1]), strain_s, side="right")
        truth_frames.append({
            "id": frame_id, "shape": "motion" if motion else SHAPE_KINDS[index % len(SHAPE_KINDS)],
            "bend_deg": float(np.degrees(bend_angle(kappas))), "kappas": kappas.tolist(),
            "section_ends_mm": list(SECTION_ENDS_MM),
            "backbone_s_mm": truth_s.tolist(), "backbone_mm": truth_poses[:, :3, 3].tolist(),
            "tip_mm": truth_poses[-1, :3, 3].tolist(), "tip_pose": truth_poses[-1].tolist(),
            "marker_poses": backbone(kappas, markers, first).tolist(),
            "strain_s_mm": strain_s.tolist(), "strain": kappas[section].tolist(),
        })
    arm = {"length_mm": LENGTH_MM, "radius_mm": radius, "strains": ["bend_y", "bend_z"]}
    dataset: dict = {"format": "softshape-dataset/1", "arm": arm, "markers_s_mm": markers.tolist()}
    if views == 2:
        dataset["cameras"] = [{"id": camera.id, **camera.spec(), "base_pose": camera.base_pose.tolist()}
                              for camera in cameras]
    else:
        dataset.update(camera=cameras[0].spec(), base_pose=cameras[0].base_pose.tolist())
    dataset["frames"] = frames
    truth = {"base_pose": cameras[0].base_pose.tolist(),
             "base_poses": {camera.id: camera.base_pose.tolist() for camera in cameras},
             "kind": kind, "cap": cap, "frames": truth_frames}
    (folder / "truth.json").write_text(json.dumps(truth, indent=1) + "\n", encoding="utf-8")
    (folder / "dataset.json").write_text(json.dumps(dataset, indent=1) + "\n", encoding="utf-8")  # last: whole
    return folder


def preview(folder: str | Path, out_png: str | Path, frames: Sequence[int] = (0, 1, 2, 3), tile_px: int = 640
            ) -> Path:
    """Draw, for the given frames of a dataset written by :func:`write_tube_dataset`, each camera's mask (grey)
    with the true backbone projected on it (a thin red line, the base a green dot), one row per frame. Each tile is
    the frame's box in that view (mask and backbone, with a margin), scaled to ``tile_px`` square; its label
    gives the frame, camera, shape kind, total bend and the box's size in image pixels."""
    folder = Path(folder)
    doc = json.loads((folder / "dataset.json").read_text())
    truth = json.loads((folder / "truth.json").read_text())
    specs = doc.get("cameras") or [{"id": "cam0", **doc["camera"], "base_pose": doc["base_pose"]}]
    first_from_base = np.asarray(specs[0]["base_pose"])
    rows = []
    for index in frames:
        frame, true = doc["frames"][index], truth["frames"][index]
        tiles = []
        for spec in specs:
            name = frame["views"][spec["id"]]["mask"] if "views" in frame else frame["mask"]
            mask = cv2.imread(str(folder / name), cv2.IMREAD_GRAYSCALE)
            to_cam = np.asarray(spec["base_pose"]) @ np.linalg.inv(first_from_base)
            p = np.asarray(true["backbone_mm"]) @ to_cam[:3, :3].T + to_cam[:3, 3]
            uv = project(p, np.asarray(spec["K"]), np.asarray(spec["dist"]))
            rr, cc = np.nonzero(mask)
            lo = np.minimum([cc.min(), rr.min()], uv.min(axis=0)) - 40
            hi = np.maximum([cc.max(), rr.max()], uv.max(axis=0)) + 40
            side = float(np.max(hi - lo))
            lo = np.clip((lo + hi) / 2 - side / 2, 0, None).astype(int)
            box = mask[lo[1]:lo[1] + int(side), lo[0]:lo[0] + int(side)]
            scale = tile_px / side
            tile = cv2.resize(box // 2 + 40, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
            tile = cv2.cvtColor(cv2.copyMakeBorder(tile, 0, tile_px - tile.shape[0], 0, tile_px - tile.shape[1],
                                                   cv2.BORDER_CONSTANT, value=40), cv2.COLOR_GRAY2BGR)
            line = np.round((uv - lo + 0.5) * scale * 16 - 8).astype(np.int32)
            cv2.polylines(tile, [line], False, (0, 0, 255), 1, cv2.LINE_AA, shift=4)
            cv2.circle(tile, tuple(int(x) for x in np.round(line[0] / 16)), 4, (0, 255, 0), -1)
            label = f"{true['id']} {spec['id']} {true['shape']} {true['bend_deg']:.0f} deg, box {side:.0f} px"
            cv2.putText(tile, label, (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 1)
            tiles.append(tile)
        rows.append(np.concatenate(tiles, axis=1))
    out_png = Path(out_png)
    cv2.imwrite(str(out_png), np.concatenate(rows, axis=0))
    return out_png


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description="Write a concentric-tube mask dataset (softshape-dataset/1) and "
                                                 "its truth.json.")
    parser.add_argument("out", help="the dataset folder to write")
    parser.add_argument("--count", type=int, default=30)
    parser.add_argument("--kind", choices=("silhouette", "centreline"), default="silhouette")
    parser.add_argument("--cap", choices=("round", "flat"), default="round")
    parser.add_argument("--views", type=int, choices=(1, 2), default=2)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--thickness", type=int, default=40, help="centre-line stroke width, px")
    parser.add_argument("--supersample", type=int, default=1)
    parser.add_argument("--radius", type=float, help="a constant tube radius, mm (default: the three tubes' profile)")
    parser.add_argument("--markers", help="markers' arc lengths, mm, comma-separated (with --edge-noise)")
    parser.add_argument("--edge-noise", type=float, help="write the markers' edges with this much noise, px")
    parser.add_argument("--preview", help="also draw the first frames' masks and true backbones to this PNG")
    parser.add_argument("--preview-frames", type=int, default=4, help="how many frames --preview draws")
    args = parser.parse_args(argv)
    print(f"closed-form arcs vs expm: max difference {self_check():.2e}")
    start = time.perf_counter()
    out = write_tube_dataset(args.out, args.count, kind=args.kind, seed=args.seed, cap=args.cap, views=args.views,
                             thickness_px=args.thickness, supersample=args.supersample,
                             radius=RADIUS_PROFILE if args.radius is None else args.radius,
                             markers_s_mm=[float(m) for m in args.markers.split(",")] if args.markers else (LENGTH_MM,),
                             edge_noise_px=args.edge_noise)
    elapsed = time.perf_counter() - start
    print(f"wrote {out}: {args.count} frames x {args.views} views in {elapsed:.2f} s "
          f"({elapsed / args.count:.3f} s per frame)")
    if args.preview:
        print(f"preview: {preview(out, args.preview, range(min(args.preview_frames, args.count)))}")


if __name__ == "__main__":
    main()
