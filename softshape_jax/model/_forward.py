"""The forward model: strain coefficients -> backbone poses -> silhouette points -> pixels.

``ShapeModel`` bundles what is fixed for a dataset (arm, basis, camera, integration grid, integrator); it is a
pytree whose sizes and kinds are static and whose values (camera parameters, grid nodes, custom basis samples)
are traced, so one compiled function serves every value of the same shape and calibration can differentiate
through the camera. :func:`forward` is the batched entry point; the ``*_single`` functions are per-frame and
are what the solver ``vmap``s.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from .._errors import InputError
from .._pytree import static_field
from ..camera import Rig
from ..geometry import INTEGRATORS, Grid, PieceGrid, integrate, make_grid, piece_grid
from ._arm import Arm
from ._bases import Basis
from ._silhouette import silhouette

DEFAULT_STEPS = 48
"""Integration steps for bases that are not piecewise constant, when the caller gives none."""


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class ShapeModel:
    """Everything but the coefficients and the base pose that the pixels depend on.

    Attributes:
        arm: geometry and active strains (static).
        basis: the strain basis (pytree).
        camera: a camera model (pytree) with ``project`` and ``visible``, or a :class:`~softshape_jax.camera.Rig`
            of several (then poses are in the first camera's frame and every pixel array has each camera's
            pixels in turn: ``V Q`` rows, view-major).
        grid: integration grid (a :class:`PieceGrid` for piecewise-constant bases integrated exactly); its
            query points are the ``Q`` arc lengths ``s_mm`` the model reports.
        integrator: ``"poe"``, ``"magnus2"`` or ``"magnus4"`` (static).
    """

    arm: Arm = static_field()
    basis: Basis
    camera: Any
    grid: Grid | PieceGrid
    integrator: str = static_field()

    @property
    def s_mm(self) -> jax.Array:
        """``(Q,)`` arc lengths at which poses and pixels are reported."""
        return self.grid.query_s


def make_model(
    arm: Arm,
    basis: Basis,
    camera: Any,
    s_mm: Sequence[float],
    *,
    integrator: str = "magnus4",
    steps: int | None = None,
) -> ShapeModel:
    """A model reporting poses and pixels at arc lengths ``s_mm`` (e.g. the markers).

    ``steps=None`` integrates piecewise-constant bases exactly (one exponential per constant piece and one per
    query point) and other bases with ``DEFAULT_STEPS`` steps; an explicit ``steps`` bounds every step by
    ``L / steps``.
    """
    if integrator not in INTEGRATORS:
        raise InputError(f"unknown integrator {integrator!r}; choose one of {INTEGRATORS}")
    if steps is None and basis.piecewise_constant:
        grid = piece_grid(arm.length_mm, s_mm, basis.knots_mm)
    else:
        grid = make_grid(arm.length_mm, s_mm, basis.knots_mm, DEFAULT_STEPS if steps is None else steps)
    return ShapeModel(arm, basis, camera, grid, integrator)


def poses_single(model: ShapeModel, coefficients: jax.Array, base_pose: jax.Array) -> jax.Array:
    """Backbone poses ``X(s)`` at ``model.s_mm``: coefficients ``(n,)``, base ``(4, 4)`` -> ``(Q, 4, 4)``."""
    return integrate(lambda s: model.basis.strain(s, coefficients), base_pose, model.grid, model.integrator)


def edge_points(model: ShapeModel, poses: jax.Array, s_mm: jax.Array | None = None) -> jax.Array:
    """Camera-frame silhouette points ``(..., 2, 3)`` (left, right) of cross-sections ``(..., 4, 4)`` at arc
    lengths ``s_mm`` (broadcast against ``poses``' leading shape), each with the radius at its own arc length.

    ``s_mm`` may be left out for an arm of constant radius only (the radius is then the same everywhere); the
    model's cross-sections are its query points ``model.s_mm``, so a slice of its poses takes the same slice of
    ``model.s_mm`` (e.g. the markers: ``poses[:M]``, ``model.s_mm[:M]``).
    """
    return silhouette(poses, _section_radii(model.arm, s_mm, poses.dtype))


def _section_radii(arm: Arm, s_mm: jax.Array | None, dtype) -> float | jax.Array:
    """:meth:`Arm.section_radii` of cross-sections at ``s_mm``, in the poses' ``dtype`` (``s_mm`` may be None
    only for a constant radius)."""
    if s_mm is None and not arm.constant_radius:
        raise InputError("the arm has a radius profile: give the cross-sections' arc lengths s_mm")
    return arm.section_radii(None if s_mm is None else jnp.asarray(s_mm, dtype))


def num_views(model: ShapeModel) -> int:
    """How many cameras the model projects into (1 for a plain camera)."""
    return model.camera.num_views if isinstance(model.camera, Rig) else 1


def _view_edges(model: ShapeModel, poses: jax.Array, s_mm: jax.Array | None) -> list[tuple[Any, jax.Array]]:
    """Each camera with the silhouette points ``(..., 2, 3)`` of cross-sections ``(..., 4, 4)`` (first camera's
    frame) at arc lengths ``s_mm`` in its own frame, seen from its own centre."""
    radius = _section_radii(model.arm, s_mm, poses.dtype)  # once for every camera
    if not isinstance(model.camera, Rig):
        return [(model.camera, silhouette(poses, radius))]
    return [(camera, silhouette(transform @ poses, radius))
            for camera, transform in zip(model.camera.cameras, model.camera.from_first, strict=True)]


def edge_pixels(model: ShapeModel, poses: jax.Array, s_mm: jax.Array | None = None) -> jax.Array:
    """Left/right edge pixels of cross-sections ``(Q, 4, 4)`` at arc lengths ``s_mm`` ``(Q,)`` through every
    camera: ``(V Q, 2, 2)`` (each camera's silhouette from its own centre, the spec's formula; view-major).
    ``s_mm`` as for :func:`edge_points` (needed for a radius profile)."""
    return jnp.concatenate([camera.project(points) for camera, points in _view_edges(model, poses, s_mm)])


def edge_visible(model: ShapeModel, poses: jax.Array, s_mm: jax.Array | None = None) -> jax.Array:
    """Whether each of :func:`edge_pixels`'s points lies in its camera's view and image: ``(V Q, 2)``."""
    return jnp.concatenate([camera.visible(points) for camera, points in _view_edges(model, poses, s_mm)])


def pixels_single(model: ShapeModel, coefficients: jax.Array, base_pose: jax.Array) -> jax.Array:
    """Left/right edge pixels ``(V Q, 2, 2)`` (``[marker, side, uv]``, side 0 left; ``V = 1`` for one camera)
    for one frame."""
    return edge_pixels(model, poses_single(model, coefficients, base_pose), model.s_mm)


class Projection(NamedTuple):
    """What the forward model predicts for one or many frames.

    Attributes:
        poses: ``(..., Q, 4, 4)`` camera-from-body poses at ``s_mm`` (the first camera's, for a rig).
        pixels: ``(..., V Q, 2, 2)`` left/right edge pixels ``[u, v]`` (``V = 1`` for one camera).
        visible: ``(..., V Q, 2)`` whether each edge point lies in its camera's view and image.
    """

    poses: jax.Array
    pixels: jax.Array
    visible: jax.Array


def forward(model: ShapeModel, coefficients: jax.Array, base_pose: jax.Array) -> Projection:
    """Poses and pixels for coefficients ``(..., n)`` and base poses ``(..., 4, 4)`` (broadcast together)."""

    def single(a, x0):
        poses = poses_single(model, a, x0)
        views = _view_edges(model, poses, model.s_mm)  # one silhouette per camera for pixels and visibility
        return (poses, jnp.concatenate([camera.project(points) for camera, points in views]),
                jnp.concatenate([camera.visible(points) for camera, points in views]))

    coefficients, base_pose = jnp.asarray(coefficients, jnp.float64), jnp.asarray(base_pose, jnp.float64)
    expected = model.basis.num_coefficients
    if coefficients.ndim < 1 or coefficients.shape[-1] != expected:
        raise InputError(f"coefficients must have shape (..., {expected}) for basis {model.basis.name}, got "
                         f"{coefficients.shape}")
    if base_pose.shape[-2:] != (4, 4):
        raise InputError(f"base_pose must have shape (..., 4, 4), got {base_pose.shape}")
    batched = jnp.vectorize(single, signature="(n),(i,j)->(q,i,j),(q,s,u),(q,s)")
    return Projection(*batched(coefficients, base_pose))
