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
(RMS over its compared contour points) from its markers-only fit is a wrong minimum of the markers, and is
``HIGH_RESIDUAL`` rather than converged (measured on the same arm: of three frames of 16 that markers alone report
converged 24-37 mm off the true tip, the two held here, 24 and 37 mm off, are flagged; the third, 26 mm off, is not
held, as its combined fit stays near its markers' wrong minimum). The rule is conservative where an arm folds over
itself: the mask's outline follows its outer edge, not the gap between the folded legs, so a right fit's silhouette
there is an arm's width off (measured in two views: 2 of 12 frames 0.05 mm off flagged). Trimming far points before
judging, or leaving out silhouette points inside the arm's own projected band, reported both wrong frames above
converged (measured), so neither is done.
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
from ._batching import rows, with_rows
from ._problem import Problem, objective_residual
from ._trimming import contour_misfits

CONSISTENT_QUANTILE = 0.99
"""The chi-square quantile (one degree of freedom) of the markers' cost rise that a combined fit may reach."""
MIN_EDGE_SIGMA_PX = 0.1
"""The least marker-edge noise assumed (pixels), for edges that a fit meets exactly."""


@jit
def marker_costs(problem: Problem, frames: FrameData, coefficients: jax.Array) -> jax.Array:
    """Each frame's markers-only objective ``(B,)`` (weighted edges and the strain prior) at ``coefficients
    (B, n)``; ``frames`` without outlines."""
    return jax.vmap(lambda a, frame: jnp.sum(objective_residual(a, (problem.model, problem.prior, frame)) ** 2))(
        coefficients, frames)


def held_to_markers(problem: Problem, frames: FrameData, on_markers: FrameData, marked: np.ndarray,
                    markers_fit: np.ndarray, best: Solution, solve: Callable[[FrameData, np.ndarray], Solution]
                    ) -> tuple[Solution, FrameData, np.ndarray]:
    """``best`` (the combined fits of ``frames``, numpy) with every marked frame (``marked (B,)``) held to its
    markers-only fit ``markers_fit (B, n)`` (module docstring); ``solve(frames, start)`` solves rows again.
    Returns the solutions, the frames (those held with no contour point ``kept``) and which frames ``(B,)`` were
    held with their outline unexplained."""
    n = markers_fit.shape[1]
    base = np.asarray(marker_costs(problem, on_markers, markers_fit))
    rows_seen = 2 * np.asarray(on_markers.observed).reshape(len(marked), -1).sum(axis=1)
    weights = np.asarray(on_markers.sqrt_weights).astype(np.float64) ** 2
    floor = MIN_EDGE_SIGMA_PX**2 * weights.mean(axis=1)
    bound = chi2.ppf(CONSISTENT_QUANTILE, 1) * np.maximum(base / np.maximum(rows_seen - n, 1), floor)
    excess = np.asarray(marker_costs(problem, on_markers, np.asarray(best.x))) - base
    held = np.flatnonzero(marked & ~(excess <= bound))
    unexplained = np.zeros(len(marked), dtype=bool)
    if held.size == 0:
        return best, frames, unexplained
    misfits = np.asarray(contour_misfits(problem, markers_fit[held], rows(frames, held))).reshape(held.size, -1)
    compared = np.isfinite(misfits)
    rms = np.sqrt(np.sum(np.where(compared, misfits, 0.0) ** 2, axis=1) / np.maximum(compared.sum(axis=1), 1))
    unexplained[held] = rms > float(problem.max_rms_px)
    kept = np.array(frames.outline.kept, copy=True)
    kept[held] = False
    frames = frames._replace(outline=frames.outline._replace(kept=kept))
    return with_rows(best, held, solve(rows(frames, held), markers_fit[held])), frames, unexplained
