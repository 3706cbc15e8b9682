"""The outline may add to the markers' evidence, never override it (``cost="markers+contour"``).

The outline's nearest-segment matching has minima of its own: refined from a good markers-only fit, a frame can
slide into one that the outline explains worse than the truth and the markers far worse (measured on the
independent renderer's thick arm, one view, five markers at 0.5 px: a frame 0.24 mm off on its markers ended
33.5 mm off with the outline). So a frame's combined fit ``a_c`` is held to its markers-only fit ``a_m``: the
markers' cost may rise by no more than one degree of freedom's share of their noise,

    C_m(a_c) - C_m(a_m) <= chi2_1(CONSISTENT_QUANTILE) sigma^2,     sigma^2 = C_m(a_m) / (N - n)

(``n`` coefficients, ``N`` marker residual rows; ``sigma^2`` at least ``MIN_EDGE_SIGMA_PX^2`` times the mean marker
weight). The rise bounds every profile of the markers' cost, so within it each scalar of the shape (each
coordinate of the tip among them) stays inside the markers' own 99 % confidence interval; the ``n``-degree bound
of the whole coefficient vector lets a combined fit carry the tip out of it (measured on the independent
renderer's thick arm, one view, five markers: ``pwc2``, which cannot follow the arm's three sections, moved two
of its three reported tips from 0.12 and 0.25 mm to 0.84 and 0.72 mm with a rise of 11-12 sigma^2, under
``chi2_4``'s 13.3). A frame beyond it keeps its markers-only fit, its outline not compared (measured there: a frame
resolved with the outline's weight cut to 1/16 still ended 3.8 mm off, its outline 40 px RMS away). Directions the
markers do not see (their cost is flat there) stay the outline's to set.

The outline still judges the fit it did not shape: a held frame whose outline lies farther than ``max_rms_px``
(RMS over its compared contour points) from its markers-only fit in every camera is a wrong minimum of the markers,
and is ``HIGH_RESIDUAL`` rather than converged (measured on the same arm: of three frames of 16 that markers alone
report converged 24-37 mm off the true tip, the two held here, 24 and 37 mm off, are flagged; the third, 26 mm off,
is not held, as its combined fit stays near its markers' wrong minimum). One camera whose outline the fit explains
is enough: where an arm folds over itself in a view, that mask's outline follows the outer edge, not the gap
between the folded legs, so a right fit's silhouette there is an arm's width off, while a wrong minimum of the
markers of several cameras would have to meet every camera's markers (measured in two views, 12 frames: the two
folded frames, 0.05 mm off, have RMS 39.4 and 14.7 px in the folded view, 1.2 and 0.4 px in the other: judging
both views at once would flag them). In one view, trimming far points before judging, or leaving out silhouette
points inside the arm's own projected band, reported both wrong frames above converged (measured), so neither is
done.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
from scipy.stats import chi2

from .._cache import jit
from ..model import FrameData
from ..solve import Solution
from ._problem import Problem, objective_residual
from ._trimming import contour_misfits
from .execution._batching import rows, with_rows

CONSISTENT_QUANTILE = 0.99
"""The chi-square quantile (one degree of freedom) of the markers' cost rise that a combined fit may reach."""
MIN_EDGE_SIGMA_PX = 0.1
"""The least marker-edge noise assumed (pixels), for edges that a fit meets exactly."""


def marker_cost(problem: Problem, a: jax.Array, on_markers: FrameData) -> jax.Array:
    """One frame's markers-only objective ``()`` (weighted edges and the strain prior) at ``a (n,)``; ``on_markers``
    without its outline."""
    return jnp.sum(objective_residual(a, (problem.model, problem.prior, on_markers)) ** 2)


@jit
def marker_costs(problem: Problem, frames: FrameData, coefficients: jax.Array) -> jax.Array:
    """:func:`marker_cost` of every frame ``(B,)`` at ``coefficients (B, n)``."""
    return jax.vmap(lambda a, frame: marker_cost(problem, a, frame))(coefficients, frames)


def rise_bound(base: jax.Array, on_markers: FrameData, n: int) -> jax.Array:
    """How far the markers' cost may rise above ``base``, their markers-only minimum (module docstring): per frame
    of ``on_markers`` (leaves ``(..., V M, ...)``, numpy or traced), ``base`` of the same leading shape."""
    rows_seen = 2 * jnp.sum(on_markers.observed, axis=(-2, -1))
    floor = MIN_EDGE_SIGMA_PX**2 * jnp.mean(jnp.asarray(on_markers.sqrt_weights, jnp.float64) ** 2, axis=-1)
    return chi2.ppf(CONSISTENT_QUANTILE, 1) * jnp.maximum(base / jnp.maximum(rows_seen - n, 1), floor)


def outline_unexplained(misfits: jax.Array, max_rms_px: jax.Array) -> jax.Array:
    """Whether one frame's contour ``misfits`` (``(P,)``, or ``(V, P)`` through several cameras; NaN where not
    compared) leave its outline unexplained: the RMS over the compared points beyond ``max_rms_px`` in every
    camera that compares any (module docstring), ``()`` bool."""
    per_view = misfits if misfits.ndim == 2 else misfits[None]
    compared_ = jnp.isfinite(per_view)
    counts = compared_.sum(axis=1)
    rms = jnp.sqrt(jnp.sum(jnp.where(compared_, per_view, 0.0) ** 2, axis=1) / jnp.maximum(counts, 1))
    return jnp.any(counts > 0) & jnp.all((rms > max_rms_px) | (counts == 0))


def held_to_markers(problem: Problem, frames: FrameData, on_markers: FrameData, marked: np.ndarray,
                    markers_fit: np.ndarray, best: Solution, solve: Callable[[FrameData, np.ndarray], Solution]
                    ) -> tuple[Solution, FrameData, np.ndarray]:
    """``best`` (the combined fits of ``frames``, numpy) with every marked frame (``marked (B,)``) held to its
    markers-only fit ``markers_fit (B, n)`` (module docstring); ``solve(frames, start)`` solves rows again.
    Returns the solutions, the frames (those held with no contour point ``kept``) and which frames ``(B,)`` were
    held with their outline unexplained."""
    base = np.asarray(marker_costs(problem, on_markers, markers_fit))
    bound = np.asarray(rise_bound(base, on_markers, markers_fit.shape[1]))
    excess = np.asarray(marker_costs(problem, on_markers, np.asarray(best.x))) - base
    held = np.flatnonzero(marked & ~(excess <= bound))
    unexplained = np.zeros(len(marked), dtype=bool)
    if held.size == 0:
        return best, frames, unexplained
    misfits = np.asarray(contour_misfits(problem, markers_fit[held], rows(frames, held)))
    unexplained[held] = np.asarray(jax.vmap(outline_unexplained, in_axes=(0, None))(misfits, problem.max_rms_px))
    kept = np.array(frames.outline.kept, copy=True)
    kept[held] = False
    frames = frames._replace(outline=frames.outline._replace(kept=kept))
    return with_rows(best, held, solve(rows(frames, held), markers_fit[held])), frames, unexplained
