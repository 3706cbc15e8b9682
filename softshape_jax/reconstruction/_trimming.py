"""Contour points that a fit finds hidden: trimmed, and the frame solved again without them.

A mask or an image shows only what is in view: where the arm runs behind its mount or an occluder, the model's
silhouette points there have no outline to meet, and the nearest outline point is the region's cut end, many pixels
away. Those few residuals then outweigh the rest of the outline and bend the fit (measured on the real MoSS mask:
the 4 points of the first 16 mm, which its mount hides, 4-19 px off against at most 1.9 px for the other 67, bowed
the arm 19 mm in depth and made the fit's RMS 3.0 px; trimmed, it is 0.5 px). As trimmed ICP does, a fit's contour
points farther from the outline than ``TRIM_SIGMAS`` robust deviations (``1.4826 x`` their median distance) and
``TRIM_FLOOR_PX`` are dropped (the outline's ``kept``), and the frame is solved again from its solution, once.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from .._cache import persistent_jit
from ..model import FrameData, compared, contour_pixels, contour_residuals, num_views, poses_single
from ._problem import Problem

TRIM_SIGMAS = 3.0
"""Robust deviations beyond which a contour point is taken for hidden."""
TRIM_FLOOR_PX = 3.0
"""Distance (px) below which no contour point is trimmed (an outline's own edge blur and rounding are ~1 px)."""


def contour_misfit(problem: Problem, a: jax.Array, frame: FrameData) -> jax.Array:
    """One frame's model contour points' distances (px) from its outline at ``a (n,)``: ``(P,)`` (``(V, P)``
    through several cameras), NaN for points not compared (out of view, trimmed already, or no outline)."""
    poses = poses_single(problem.model, a, frame.base_pose)
    pixels, visible = contour_pixels(problem.model, poses, frame.pixels.shape[0] // num_views(problem.model))
    outline = frame.outline._replace(sqrt_weight=jnp.ones_like(frame.outline.sqrt_weight))
    distance = jnp.linalg.norm(contour_residuals(pixels, visible, outline).reshape(-1, 2), axis=1)
    return jnp.where(compared(visible, outline), distance.reshape(visible.shape), jnp.nan)


@persistent_jit
def contour_misfits(problem: Problem, coefficients: jax.Array, frames: FrameData) -> jax.Array:
    """:func:`contour_misfit` of every frame at ``coefficients (B, n)``: ``(B, P)`` (or ``(B, V, P)``)."""
    return jax.vmap(lambda a, frame: contour_misfit(problem, a, frame))(coefficients, frames)


def hidden(misfits: jax.Array) -> jax.Array:
    """Which of one frame's compared contour points its ``misfits`` (any shape, NaN where not compared) mark
    hidden (module docstring): the robust deviation is over all of them, every camera's."""
    flat = misfits.reshape(-1)
    compared_ = jnp.isfinite(flat)
    scale = 1.4826 * jnp.nanmedian(jnp.where(compared_.any(), flat, 0.0))
    limit = jnp.maximum(TRIM_FLOOR_PX, TRIM_SIGMAS * scale)
    return (compared_ & (jnp.where(compared_, flat, 0.0) > limit)).reshape(misfits.shape)


def trimmed(frames: FrameData, misfits: np.ndarray) -> tuple[FrameData, np.ndarray]:
    """``frames`` (numpy) with the contour points whose ``misfits (B, P)`` (or ``(B, V, P)``) mark them hidden no
    longer kept, and which frames ``(B,)`` lost a point."""
    gone = np.asarray(jax.vmap(hidden)(jnp.asarray(misfits, jnp.float64)))
    kept = np.asarray(frames.outline.kept) & ~gone
    return frames._replace(outline=frames.outline._replace(kept=kept)), gone.reshape(gone.shape[0], -1).any(axis=1)
