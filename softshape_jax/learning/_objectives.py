"""What a learned basis is scored by: the outer losses, per chunk of frames, as pure functions of the raw weights.

- ``bilevel``: the solved reprojection cost ``sum_f C_f(a_f*(W), W)``; each frame is solved by the package's
  Levenberg-Marquardt from a warm start and the gradient reaches the weights through the solutions by the
  implicit adjoint (at a minimum the ``da*/dW`` term vanishes, so this is also the envelope-theorem gradient,
  which the tests check);
- ``tracker``: the tip's position and direction error against an external tracker (the seed's E1 and E2) at the
  solved shapes, ``sum_f |p_f - p_f^trk|^2 + (l |t_f - t_f^trk|)^2`` with the tip tangents ``t`` and
  ``l = 180 / pi`` mm, so that one degree weighs as one millimetre, as Table II reports them side by side; here
  the solutions' own sensitivity ``da*/dW`` carries the gradient;
- ``joint``: the reprojection cost at free coefficients ``sum_f C_f(a_f, W)``, coefficients and weights alike
  parameters of one optimiser (coefficients in radians over the arm, ``L a``, so one step size suits both);
- ``supervised``: the true strains' residual after projection onto the basis's span,
  ``sum_f L int_0^L |kappa_f - Phi a_f|^2 ds`` (radians squared) with the best ``a_f`` in closed form.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp

from .._cache import jit
from .._errors import InputError
from ..model import FrameData, ShapeModel, poses_single
from ..reconstruction import lift_matrix, objective_residual, strain_prior_factor
from ..solve import ImplicitAdjoint, SolverOptions, levenberg_marquardt, robust_loss
from ._layout import BasisLayout, learned_basis

METHODS = ("bilevel", "joint", "tracker", "supervised", "pca")
TARGET_ADJOINTS = {"cost": None, "tracker": ImplicitAdjoint(hessian="exact")}
"""How each outer loss differentiates the solutions by default (see :func:`solved_loss`): the solved cost by the
envelope theorem, the tracker loss, which depends on the solutions' sensitivity itself, by the implicit adjoint
with the exact Hessian."""
DEGREE_MM = 180.0 / jnp.pi
"""The tracker loss's length ``l``: a tip direction error of one degree costs as much as a millimetre."""


class Chunk(NamedTuple):
    """A fixed-size batch of frames of one dataset (all traced; padding rows have ``mask`` 0).

    Attributes:
        model: the dataset's forward model at the markers and the tip (its basis is replaced by the learned one).
        options: solver settings.
        prior_scale: ``sqrt(strain_prior)``.
        frames: ``(B, ...)`` the frames' observations.
        mask: ``(B,)`` 1 for a frame that counts, 0 for padding (and, in the tracker loss, frames without a
            reading).
        reference: ``(B, 4, 4)`` the tracker's tip poses in the camera frame (identity where there is none).
    """

    model: ShapeModel
    options: SolverOptions
    prior_scale: jax.Array
    frames: FrameData
    mask: jax.Array
    reference: jax.Array


class Truth(NamedTuple):
    """True strain profiles, for the supervised loss.

    Attributes:
        s_mm: ``(S,)`` sample arc lengths from 0 to ``L``.
        strains: ``(F, S, C)`` the active strains at the samples (1/mm).
        mask: ``(F,)`` 1 for a frame that counts.
    """

    s_mm: jax.Array
    strains: jax.Array
    mask: jax.Array


def _learned_model(raw, chunk: Chunk, gram, layout: BasisLayout) -> tuple[ShapeModel, jax.Array]:
    """The chunk's model in the learned basis of ``raw``, and the strain prior's factor for it."""
    new = learned_basis(chunk.model.arm, raw, layout, gram)
    return dataclasses.replace(chunk.model, basis=new), chunk.prior_scale * strain_prior_factor(new)


def _costs(model: ShapeModel, prior: jax.Array, coefficients: jax.Array, chunk: Chunk, loss: str) -> jax.Array:
    """The reprojection cost ``C = 1/2 sum rho(r^2)`` of every frame of the chunk at ``coefficients (B, n)``."""
    residuals = jax.vmap(lambda a, frame: objective_residual(a, (model, prior, frame)))(coefficients, chunk.frames)
    return 0.5 * jnp.sum(robust_loss(loss, residuals**2, chunk.options.loss_scale)[0], axis=1)


def _masked_sum(values: jax.Array, mask: jax.Array) -> jax.Array:
    return jnp.sum(jnp.where(mask > 0, jnp.where(jnp.isfinite(values), values, 0.0), 0.0) * mask)


@functools.partial(jit, static_argnames=("layout", "loss", "target", "adjoint"))
def solved_loss(raw, previous_raw, starts, chunk: Chunk, gram, max_iterations, *, layout: BasisLayout, loss: str,
                target: str, adjoint: ImplicitAdjoint | None = None):
    """The outer loss of a chunk, summed over its frames, and ``(solutions (B, n), costs (B,), status (B,))``.

    Every frame is solved in the learned basis of ``raw`` from ``starts (B, n)``, the coefficients in the
    previous basis (``previous_raw``) mapped into the new span by least squares. ``target``: ``"cost"`` (bilevel:
    the solved reprojection cost) or ``"tracker"``. ``adjoint``: how the solutions are differentiated, an
    :class:`~softshape_jax.solve.ImplicitAdjoint`, or ``None`` (``cost`` only) for the envelope theorem: at a
    minimum ``dC/da = 0``, so ``dC(a*(W), W)/dW = dC/dW`` at ``a = a*`` held fixed, the implicit adjoint's
    gradient without the solutions' sensitivity (which it multiplies by zero) — the same number, compiled
    several times faster (measured: 14 s against 61 s to trace and compile for a 20-frame chunk of BR2 frames).
    """
    if adjoint is None and target != "cost":
        raise InputError("the envelope gradient (adjoint=None) holds for the solved cost only")
    arm = chunk.model.arm
    model, prior = _learned_model(raw, chunk, gram, layout)
    lift = lift_matrix(learned_basis(arm, previous_raw, layout, gram), model.basis)
    start = jax.lax.stop_gradient(starts @ lift.T)
    solve_model, solve_prior = (model, prior) if adjoint else jax.lax.stop_gradient((model, prior))
    solution = jax.vmap(lambda a, frame: levenberg_marquardt(
        objective_residual, a, (solve_model, solve_prior, frame), chunk.options, max_iterations=max_iterations,
        loss=loss, adjoint=adjoint or ImplicitAdjoint()))(start, chunk.frames)
    if target == "cost":
        costs = solution.cost if adjoint else _costs(model, prior, jax.lax.stop_gradient(solution.x), chunk, loss)
        value = _masked_sum(costs, chunk.mask)
    else:
        tips = jax.vmap(poses_single, in_axes=(None, 0, 0))(model, solution.x, chunk.frames.base_pose)[:, -1]
        position = jnp.sum((tips[:, :3, 3] - chunk.reference[:, :3, 3]) ** 2, axis=1)
        direction = DEGREE_MM**2 * jnp.sum((tips[:, :3, 0] - chunk.reference[:, :3, 0]) ** 2, axis=1)
        value = _masked_sum(position + direction, chunk.mask)
    return value, (solution.x, solution.cost, solution.status)


solved_loss_and_gradient = jit(jax.value_and_grad(solved_loss, has_aux=True),
                                   static_argnames=("layout", "loss", "target", "adjoint"))
""":func:`solved_loss` and its gradient with respect to ``raw``."""


@functools.partial(jit, static_argnames=("layout", "loss"))
def joint_loss(params, chunk: Chunk, gram, *, layout: BasisLayout, loss: str):
    """The reprojection cost of a chunk at free coefficients, ``params = (raw, L a (B, n))``, summed."""
    raw, scaled = params
    model, prior = _learned_model(raw, chunk, gram, layout)
    return _masked_sum(_costs(model, prior, scaled / chunk.model.arm.length_mm, chunk, loss), chunk.mask)


joint_loss_and_gradient = jit(jax.value_and_grad(joint_loss), static_argnames=("layout", "loss"))


def trapezoid_weights(s_mm: jax.Array) -> jax.Array:
    """``(S,)`` weights ``w`` with ``int f ds ~= sum_s w_s f(s_s)`` (the trapezoid rule on the samples ``s_mm``)."""
    steps = jnp.diff(s_mm)
    return 0.5 * (jnp.concatenate([steps, jnp.zeros(1)]) + jnp.concatenate([jnp.zeros(1), steps]))


def projection_residuals(basis_, truth: Truth) -> jax.Array:
    """``(F,)`` each true profile's ``L int |kappa - Phi a*|^2 ds`` (rad^2) after least-squares projection onto
    ``basis_``'s span (trapezoid rule on the truth's samples)."""
    length = basis_.length_mm
    phi = basis_.matrix(truth.s_mm)[:, list(basis_.strain_indices), :]  # (S, C, n)
    weights = jnp.sqrt(length * trapezoid_weights(truth.s_mm))
    design = (weights[:, None, None] * phi).reshape(-1, phi.shape[-1])
    observed = (weights[None, :, None] * truth.strains).reshape(truth.strains.shape[0], -1)
    q, _ = jnp.linalg.qr(design)
    return jnp.sum(observed**2, axis=1) - jnp.sum((observed @ q) ** 2, axis=1)


@functools.partial(jit, static_argnames=("layout", "arm"))
def supervised_loss(raw, truth: Truth, gram, *, layout: BasisLayout, arm):
    """:func:`projection_residuals` of the learned basis of ``raw``, summed over the counted frames."""
    return _masked_sum(projection_residuals(learned_basis(arm, raw, layout, gram), truth), truth.mask)


supervised_loss_and_gradient = jit(jax.value_and_grad(supervised_loss), static_argnames=("layout", "arm"))
