"""Stage: evaluate. The seed's Table II (E1, E2 against the tracker) and its figures."""

from .. import _float64  # noqa: F401  (before any JAX array: float64 throughout)
from ._evaluate import Evaluation, evaluate, evaluate_to_folder, region_a, table_markdown, tip_errors, tracked_tips
from ._figures import backbones_figure, basis_functions, learning_curve, shared_error_limits

__all__ = ["Evaluation", "backbones_figure", "basis_functions", "evaluate", "evaluate_to_folder", "learning_curve",
           "region_a", "shared_error_limits", "table_markdown", "tip_errors", "tracked_tips"]
