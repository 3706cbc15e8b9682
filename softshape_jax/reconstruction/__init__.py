"""Stage: reconstruction. From observed edges to strain coefficients and shapes, batched.

:func:`reconstruct` (every frame independently), :func:`reconstruct_sequence` and :class:`Tracker` (warm-started
frame to frame) take a :class:`ReconstructConfig`; how batches are split is a :class:`BatchPolicy`. The building
blocks: :func:`make_problem` (the objective's inputs), :func:`objective_and_tip` (the residual the solver sees,
``data = (model, prior, frame)``), :func:`lift_matrix` and :func:`strain_prior_factor` (differentiable in the
basis), :func:`solve_frames` (seeding, slotted solve and summary of one batch), :func:`with_extraction`
(edges and outlines from a dataset's images; :func:`needed_extraction`, the whole extraction where one is needed),
:func:`check_contour_cost` (a contour needs images or masks) and
:func:`join_processes` (several processes or hosts as one runtime), with :func:`placed` and :func:`fetched`
(a batch spread over the devices, and brought back from every process).
The actuation inputs' prior (the :mod:`~softshape_jax.prior` stage) fitted to a dataset's reconstruction:
:func:`fit_prior`; ``reconstruct(..., prior=)`` and ``Tracker(..., prior=)`` use one.
"""

from .. import _float64  # noqa: F401  (before any JAX array: float64 throughout)
from ._config import (
    COSTS,
    DEFAULT_CONTOUR_WEIGHT,
    DEFAULT_LOSS_SCALE_PX,
    DEFAULT_MAX_RMS_PX,
    DEFAULT_STRAIN_PRIOR,
    MAX_STEPS,
    MEMORY_FRACTION,
    BatchPolicy,
    ReconstructConfig,
    configured,
)
from ._fit_prior import fit_prior
from ._masks import (
    ViewCurve,
    checked_for_masks,
    curve_reports,
    reconstruct_from_masks,
    transported_strains,
    triangulated,
    view_curves,
)
from ._problem import (
    Problem,
    constant_strain_grid,
    lift_matrix,
    make_problem,
    masked,
    objective_and_tip,
    objective_residual,
    strain_prior_factor,
)
from ._reconstruct import (
    check_contour_cost,
    fits_masks,
    needed_extraction,
    reconstruct,
    solve_frames,
    with_extraction,
)
from ._result import Result
from ._seeding import (
    grid_minima,
    grid_pixels,
    grid_search,
    rig_grid_pixels,
    screen,
    seeds,
    solved_minima,
    solves_in_span,
)
from ._summary import FrameSummary, summarise, summarise_batch
from ._tracking import Estimate, Tracker, reconstruct_sequence, track_step
from .execution._batching import fetched, final_solve, join_processes, placed, solve_batch, solve_in_slots
from .execution._device import reconstruct_on_device
from .execution._memory import available_memory, check_memory, memory_estimate

__all__ = ["COSTS", "DEFAULT_CONTOUR_WEIGHT", "DEFAULT_LOSS_SCALE_PX", "DEFAULT_MAX_RMS_PX", "DEFAULT_STRAIN_PRIOR",
           "MAX_STEPS", "MEMORY_FRACTION", "BatchPolicy", "Estimate", "FrameSummary", "Problem", "ReconstructConfig",
           "Result", "Tracker", "ViewCurve", "available_memory", "check_contour_cost", "check_memory",
           "checked_for_masks", "configured", "constant_strain_grid", "curve_reports", "fetched", "fits_masks",
           "final_solve", "fit_prior", "grid_minima", "grid_pixels", "grid_search", "join_processes", "lift_matrix",
           "make_problem", "masked", "memory_estimate", "needed_extraction", "objective_and_tip", "objective_residual",
           "placed", "reconstruct", "reconstruct_from_masks", "reconstruct_on_device", "reconstruct_sequence",
           "rig_grid_pixels", "screen", "seeds", "solve_batch", "solve_frames", "solve_in_slots", "solved_minima",
           "solves_in_span", "strain_prior_factor", "summarise", "summarise_batch", "track_step", "transported_strains",
           "triangulated", "view_curves", "with_extraction"]
