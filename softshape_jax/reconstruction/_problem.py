"""The reconstruction problem: the objective (seed eq. for ``f(A; I, X0)``, Sec. III-B) and everything a compiled
call needs besides the frames, built from a dataset (or plain arrays) and a configuration.

Per frame the solver minimises

    sum_m sum_{k in {l, r}} w_m || y_k(s_m) - P_k(X(s_m; a, X0)) ||^2  +  lambda L int_0^L |kappa(s)|^2 ds

over the observed edges, with the base pose ``X0`` fixed. The strain prior (``lambda = 1`` px^2 per rad^2 by
default) only matters in directions the image cannot see. Weights default to ``w_m = 0.1 + s_m / L`` (the paper
weights the tip more). Missing edges are masked residuals (exactly zero), never NaNs.

The lift matrix (constant strain into the target basis) and the strain-prior factor are computed in
``jax.numpy`` from the basis, so gradients reach a trainable basis's weights through them.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .._cache import jit
from .._errors import InputError
from ..camera import Rig, rig_from_base_poses
from ..model import (
    MAX_OUTLINE_POINTS,
    Arm,
    Basis,
    FrameData,
    Outline,
    ShapeModel,
    basis,
    contour_s,
    default_weights,
    make_model,
    num_views,
    observation_residuals,
    outline_from_points,
    poses_single,
    prior_residuals,
)
from ..prior import frame_priors
from ..solve import SolverOptions
from ._config import ReconstructConfig

CONSTANT_GRID_POINTS = {1: 61, 2: 31, 3: 11}
"""Points per active strain of the constant-strain search grid, by the number of active strains (the grid has
``points^C`` entries; 31 x 31 spaces a two-strain grid 0.3 rad apart)."""
CONSTANT_GRID_TURNS = 0.75
"""Half-width of the constant-strain search grid, in turns over the arm (a simulated BR2 bends 3.4 rad at 25
psi; 0.75 turns is 4.7 rad)."""
BASIS_SAMPLES = 513
"""Arc-length samples (plus the knots) of the integrals over ``[0, L]`` behind the lift and the prior."""
SPAN_PENALTY = 1e3
"""Pixels per radian of strain outside the constant strains' span, over the arm, in stage 1's penalty
(:func:`span_penalised`): 1 mrad is a 1 px residual, about what a fit leaves per marker edge. Measured on five
simulated 100-frame sets x ``pwc2``, ``poly2``, ``pwc3``, all three seeded in their own basis, against ``pwc1``'s
own solver: every final cost the same to 3e-11 relative, 15 frames of 1500 one step apart (with the initial
damping undivided, :meth:`Problem.in_span`: 6 frames worse with 1e3 or 1e4, 12 with 1e5)."""


class Problem(NamedTuple):
    """What one compiled reconstruction call needs besides the frames (a pytree; all leaves traced).

    Attributes:
        model: the target basis's forward model at the markers and the tip.
        prior: ``(n, n)`` the strain prior's factor times ``sqrt(strain_prior)``.
        span_prior: ``(n, n)`` ``prior`` with a stiff penalty on the strain outside the constant strains' span
            (:func:`span_penalised`): the target-basis solver with it solves constant strains (:meth:`in_span`).
        constant_model: the constant-strain (``pwc1``) model that seeds the solve.
        constant_prior: ``(C, C)`` its prior factor.
        lift: ``(n, C)`` constant strains into target coefficients.
        constant_grid: ``(G, C)`` the constant strains searched first.
        options: solver settings.
        max_rms_px: the fit-quality threshold.
    """

    model: ShapeModel
    prior: jax.Array
    span_prior: jax.Array
    constant_model: ShapeModel
    constant_prior: jax.Array
    lift: jax.Array
    constant_grid: jax.Array
    options: SolverOptions
    max_rms_px: jax.Array

    def in_span(self) -> Problem:
        """This problem confined to constant strains (``lift``'s span) by its ``span_prior``: the seeds' constant-
        strain solve (stage 1) in the target basis's own compiled solver, not a solver of its own (measured, a cold
        100-frame ``pwc2`` reconstruction: that one took 1.3 s to trace and 2.6 s to compile).

        Its initial damping is divided by ``SPAN_PENALTY**2``: the Jacobi scaling of the coefficients that the
        penalty couples (``pwcN``'s pieces) holds the penalty's share, which would damp the steps along the span
        as much (measured on a near-straight frame: 3 steps moved its bend 0.005 rad, against 0.36 rad for
        ``pwc1``'s solver; 0.357 with the damping divided).
        """
        options = self.options._replace(initial_damping=self.options.initial_damping / SPAN_PENALTY**2)
        return self._replace(prior=self.span_prior, options=options)

    @property
    def dtype(self) -> np.dtype:
        """The floating-point type everything is computed in (``ReconstructConfig.dtype``)."""
        return self.constant_grid.dtype


def _basis_samples(*bases: Basis) -> np.ndarray:
    """Arc lengths ``(S,)`` for integrals over ``[0, L]``: even samples plus every knot of ``bases``."""
    length = bases[0].length_mm
    return np.union1d(np.linspace(0.0, length, BASIS_SAMPLES), np.concatenate([b.knots_mm for b in bases]))


@jit  # (one dispatch, not dozens of eager ones: 5 ms of a 100-frame reconstruction's host time)
def lift_matrix(source: Basis, target: Basis) -> jax.Array:
    """``T (n_target, n_source)`` with ``Phi_target T ~= Phi_source`` in least squares over ``[0, L]``.

    Exact when the source span lies inside the target span (``pwc1`` into any basis with constants).
    Differentiable in both bases' traced values (a pseudo-inverse, not a host ``lstsq``).
    """
    s = jnp.asarray(_basis_samples(source, target))
    phi_source = source.matrix(s).reshape(-1, source.num_coefficients)
    phi_target = target.matrix(s).reshape(-1, target.num_coefficients)
    return jnp.linalg.pinv(phi_target) @ phi_source


@jit
def span_penalised(prior: jax.Array, lift: jax.Array, length_mm: float) -> jax.Array:
    """Upper-triangular ``R (n, n)`` with ``|R a|^2 = |prior a|^2 + (SPAN_PENALTY L |(I - T T^+) a|)^2``: the
    strain prior ``prior (n, n)`` plus a stiff penalty on the coefficients ``a`` outside the span of ``lift``
    ``T (n, C)`` (a QR factor, so a zero prior is allowed)."""
    outside = length_mm * (jnp.eye(lift.shape[0]) - lift @ jnp.linalg.pinv(lift))
    return jnp.linalg.qr(jnp.concatenate([prior, SPAN_PENALTY * outside]), mode="r")


@jit
def strain_prior_factor(basis_: Basis) -> jax.Array:
    """Upper-triangular ``R (n, n)`` with ``|R a|^2 = L int_0^L |kappa(s; a)|^2 ds`` (radians squared).

    The strain prior's residuals are ``sqrt(strain_prior) R a``: a bend or twist of one radian over the arm
    costs ``strain_prior`` px^2. ``R`` is the Cholesky factor of the Gram matrix (trapezoid rule over
    ``[0, L]``), regularised by ``1e-12`` of its mean diagonal so that a basis with dependent functions still
    has one; unlike an eigendecomposition it is differentiable where eigenvalues repeat (every ``pwcN``).
    """
    s = jnp.asarray(_basis_samples(basis_))
    phi = basis_.matrix(s)  # (S, 3, n)
    gram = basis_.length_mm * jnp.trapezoid(jnp.einsum("sri,srj->sij", phi, phi), s, axis=0)
    n = gram.shape[0]
    jitter = 1e-12 * jnp.maximum(jnp.trace(gram) / n, jnp.finfo(jnp.float64).tiny)
    return jnp.linalg.cholesky(gram + jitter * jnp.eye(n)).T


def constant_strain_grid(arm: Arm) -> np.ndarray:
    """The constant strains ``(G, C)`` searched before any solve: every active strain evenly from
    ``-CONSTANT_GRID_TURNS`` to ``+CONSTANT_GRID_TURNS`` turns over the arm, zero included (1/mm)."""
    points = CONSTANT_GRID_POINTS[len(arm.strains)]
    values = np.linspace(-1.0, 1.0, points) * (2.0 * np.pi * CONSTANT_GRID_TURNS / arm.length_mm)
    axes = np.meshgrid(*[values] * len(arm.strains), indexing="ij")  # (the last strain varies fastest)
    return np.stack(axes, axis=-1).reshape(-1, len(arm.strains))


def objective_and_tip(a: jax.Array, data: tuple[ShapeModel, jax.Array, FrameData]) -> tuple[jax.Array, jax.Array]:
    """The solver's residual function: weighted edge residuals (and contour residuals where the frame has an
    outline), the strain prior's ``sqrt(lambda) R a`` and, where the frame has a coefficient prior, its
    ``factor (a - mean)``: ``(4 M [+ 2 P] + n [+ n],)``; and the tip position ``(3,)`` (the model's last query
    point), from one integration.

    ``data = (model, prior, frame)``: everything traced reaches the residual here, so the solution can be
    differentiated with respect to the model (camera, basis), the prior and the frame (pixels, base pose).
    """
    model, prior, frame = data
    poses = poses_single(model, a, frame.base_pose)
    rows = [observation_residuals(model, poses, frame), prior @ a]
    if frame.coefficient_prior is not None:
        rows.append(prior_residuals(a, frame.coefficient_prior))
    return jnp.concatenate(rows), poses[-1, :3, 3]


def objective_residual(a: jax.Array, data: tuple[ShapeModel, jax.Array, FrameData]) -> jax.Array:
    """:func:`objective_and_tip`'s residuals alone: ``(4 M [+ 2 P] + n [+ n],)``."""
    return objective_and_tip(a, data)[0]


def masked(pixels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """NaN-marked pixels ``(..., M, 2, 2)`` -> pixels with 0 where unobserved, and the mask ``(..., M, 2)``."""
    observed = np.all(np.isfinite(pixels), axis=-1)
    return np.where(observed[..., None], pixels, 0.0), observed


def dataset_rig(dataset: Any) -> Rig:
    """The :class:`~softshape_jax.camera.Rig` of a several-camera dataset, from its cameras' base poses.

    Raises:
        InputError: a camera's base pose is unknown (``null``: calibrate it first).
    """
    for view in dataset.views:
        if view.base_pose is None:
            raise InputError(f"camera {view.id!r} has no base_pose: calibrate it first (softshape calibrate)",
                             file=str(dataset.file), key="cameras")
    return rig_from_base_poses([view.camera for view in dataset.views], [view.base_pose for view in dataset.views])


def _frames_from(dataset: Any, arm, camera, markers_s_mm, base_pose):
    """Normalise a Dataset or plain arrays into (arm, camera, markers, pixels, observed, base pose), every
    camera's markers in turn along the pixels' marker axis ``(F, V M, 2, 2)``.

    A several-camera dataset gives its :class:`Rig` (unless ``camera`` is given); ``base_pose`` then moves the
    first camera and the others with it. Plain arrays for a rig are ``(F, V, M, 2, 2)``.
    """
    if hasattr(dataset, "observations"):
        several = dataset.camera_id is not None
        arm = arm or dataset.arm
        camera = camera or (dataset_rig(dataset) if several else dataset.camera)
        markers_s_mm = dataset.markers_s_mm if markers_s_mm is None else markers_s_mm
        base_pose = dataset.base_pose if base_pose is None else base_pose
        pixels = np.concatenate([np.asarray(view.observations) for view in dataset.views], axis=1)
        observed = np.concatenate([np.asarray(view.observed) for view in dataset.views], axis=1)
    else:
        pixels, observed = masked(np.asarray(dataset, np.float64))
        if isinstance(camera, Rig) and pixels.ndim == 5:
            pixels, observed = (x.reshape(x.shape[0], -1, *x.shape[3:]) for x in (pixels, observed))
    missing = [name for name, value in (("arm", arm), ("camera", camera), ("markers_s_mm", markers_s_mm),
                                        ("base_pose", base_pose)) if value is None]
    if missing:
        uncalibrated = "base_pose" in missing and hasattr(dataset, "observations")
        raise InputError(f"the reconstruction needs {', '.join(missing)}: pass them, or a dataset that has them"
                         + (" (a dataset's base_pose is null until it is calibrated: softshape calibrate DATASET "
                            "--out CALIBRATED, or softshape_jax.calibrate)" if uncalibrated else ""),
                         file=str(dataset.file) if uncalibrated else None, key=missing[0])
    views = camera.num_views if isinstance(camera, Rig) else 1
    if pixels.ndim != 4 or pixels.shape[1:] != (views * len(markers_s_mm), 2, 2):
        expected = f"(F, {views}, {len(markers_s_mm)}, 2, 2)" if views > 1 else f"(F, {len(markers_s_mm)}, 2, 2)"
        raise InputError(f"observations must be {expected}, got {pixels.shape}")
    return arm, camera, np.asarray(markers_s_mm, np.float64), pixels, observed, np.asarray(base_pose, np.float64)


def make_problem(
    dataset: Any,
    basis_: str | Basis,
    config: ReconstructConfig,
    *,
    arm: Arm | None = None,
    camera: Any = None,
    markers_s_mm: Sequence[float] | None = None,
    base_pose: Any = None,
    weights: Sequence[float] | None = None,
    outlines: Sequence[tuple[np.ndarray, np.ndarray] | None] | None = None,
    prior: Any = None,
    inputs: dict[str, Any] | None = None,
) -> tuple[Problem, FrameData]:
    """The compiled calls' inputs: the :class:`Problem` and the frames ``(F, ...)`` (numpy).

    Args:
        dataset: a :class:`~softshape_jax.io.Dataset`, or plain observations ``(F, M, 2, 2)`` with NaN where an
            edge was not seen (then ``arm``, ``camera``, ``markers_s_mm`` and ``base_pose`` are required).
        basis_: a basis name, a basis JSON path, or a :class:`Basis`.
        config: the settings.
        arm, camera, markers_s_mm: override (or, for plain arrays, supply) the dataset's.
        base_pose: ``(4, 4)`` or per-frame ``(F, 4, 4)`` camera-from-base, default the dataset's.
        weights: ``(M,)`` marker weights, default ``0.1 + s_m / L``.
        outlines: per frame, the detected outline ``(K, 2)`` and which of its points lie on the image border
            ``(K,)``, or None (that frame has none); with several cameras, per frame one such entry per camera
            (or None for a frame no camera outlines); required when ``config.cost`` uses the contour.
        prior: an :class:`~softshape_jax.prior.InputPrior` (or its file) that gives every frame a Gaussian on its
            coefficients from its actuation inputs, or None.
        inputs: with ``prior``, input name -> ``(F,)`` values (default: the dataset's ``inputs``).
    """
    arm, camera, markers, pixels, observed, base_pose = _frames_from(dataset, arm, camera, markers_s_mm,
                                                                     base_pose)
    target = basis_ if isinstance(basis_, Basis) else basis(basis_, arm)
    constant = basis("pwc1", arm)
    contour = config.cost != "markers"
    several = isinstance(camera, Rig)
    if config.cost == "contour" and several:
        raise InputError("cost 'contour' with several cameras fits their masks as they are: reconstruct() takes it "
                         "from a dataset", key="cameras")
    query = np.concatenate([markers, contour_s(arm.length_mm) if contour else [], [arm.length_mm]])
    model = make_model(arm, target, camera, query, integrator=config.integrator, steps=config.steps)
    constant_model = make_model(arm, constant, camera, query, integrator=config.integrator)
    weights = default_weights(markers, arm.length_mm) if weights is None else np.asarray(weights, np.float64)
    if weights.shape != markers.shape or np.any(~(weights > 0)):
        raise InputError(f"weights must be {markers.shape[0]} positive numbers, got {weights}")
    weights = np.tile(weights, num_views(model))
    prior_scale = np.sqrt(config.strain_prior)
    strains_prior, lift = prior_scale * strain_prior_factor(target), lift_matrix(constant, target)
    problem = Problem(model, strains_prior, span_penalised(strains_prior, lift, arm.length_mm), constant_model,
                      prior_scale * strain_prior_factor(constant), lift,
                      jnp.asarray(constant_strain_grid(arm)), config.solver_options(),
                      jnp.asarray(config.max_rms_px, jnp.float64))
    count = pixels.shape[0]
    outline = None
    if contour:
        views = camera.num_views if several else 1
        if outlines is None or len(outlines) != count:
            raise InputError(f"cost {config.cost!r} needs an outline (or None) for each of the {count} frames")
        per_view = [camera_outlines(o, views, several) for o in outlines]
        if any(len(row) != views for row in per_view):
            raise InputError(f"with {views} cameras each frame's outlines are {views}, one per camera (or None)",
                             key="outlines")
        size = min(MAX_OUTLINE_POINTS, max([len(o[0]) for row in per_view for o in row if o is not None] + [3]))
        # Beside marker edges, which set the arm's depth, the outline's uniform offset is not read as its width.
        marked = np.any(observed, axis=(1, 2)) & (config.cost == "markers+contour")
        per_frame = [frame_outline(row, size, np.sqrt(config.contour_weight), bool(free), several)
                     for row, free in zip(per_view, marked, strict=True)]
        outline = _stacked(per_frame)
        if config.cost == "contour":
            observed = np.zeros_like(observed)
    coefficient_prior = None
    if prior is not None:
        frame_ids = getattr(dataset, "frame_ids", None) or [f"#{k}" for k in range(count)]
        coefficient_prior = frame_priors(prior, target, arm, getattr(dataset, "inputs", {}) if inputs is None
                                         else inputs, frame_ids, file=getattr(dataset, "file", None))
    frames = FrameData(pixels, observed, np.broadcast_to(np.sqrt(weights), (count, weights.size)),
                       np.broadcast_to(base_pose, (count, 4, 4)), outline, coefficient_prior)
    return in_precision((problem, frames), config.dtype)


def camera_outlines(outline: Any, views: int, several: bool) -> list:
    """One frame's detected outline(s) as a list of one per camera: for a rig (``several``) the frame's entries
    (None where a camera has none), or None for all ``views``; for one camera, ``[outline]``."""
    if outline is None:
        return [None] * views
    return list(outline) if several else [outline]


def frame_outline(per_view: list, size: int, sqrt_weight: float, offset_free: bool, several: bool) -> Outline:
    """One frame's :class:`~softshape_jax.model.Outline` (numpy) from its :func:`camera_outlines`, each resampled to
    ``size`` points; a rig's (``several``) stacked ``(V, ...)``."""
    made = [outline_from_points(*(o if o is not None else (None, None)), size, sqrt_weight, offset_free)
            for o in per_view]
    return _stacked(made) if several else made[0]


def _stacked(trees: list) -> Any:
    return jax.tree_util.tree_map(lambda *leaves: np.stack(leaves), *trees)


def in_precision(tree: Any, dtype: str) -> Any:
    """``tree`` with its floating-point leaves in ``dtype`` (``ReconstructConfig.dtype``); others unchanged."""
    if dtype == "float64":
        return tree

    def cast(leaf):
        if not jnp.issubdtype(jnp.result_type(leaf), jnp.floating):
            return leaf
        return leaf.astype(dtype) if hasattr(leaf, "astype") else np.asarray(leaf, dtype)

    return jax.tree_util.tree_map(cast, tree)
