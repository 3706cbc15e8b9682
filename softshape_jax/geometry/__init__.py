"""Stage: geometry. SE(3) and the integrators of the rod's ``dX/ds = X [[hat(kappa), e1], [0, 0]]``."""

from .. import _float64  # noqa: F401  (before any JAX array: float64 throughout)
from ._integrate import INTEGRATORS, Grid, PieceGrid, StrainFn, integrate, make_grid, piece_grid, step_twists
from ._se3 import compose, hat, homogeneous, lie_bracket, se3_exp, se3_exp_parts, twist_matrix

__all__ = ["INTEGRATORS", "Grid", "PieceGrid", "StrainFn", "compose", "hat", "homogeneous", "integrate",
           "lie_bracket", "make_grid", "piece_grid", "se3_exp", "se3_exp_parts", "step_twists", "twist_matrix"]
