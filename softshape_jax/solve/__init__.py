"""Stage: solve. Batched, differentiable Levenberg-Marquardt for small dense least-squares problems.

``levenberg_marquardt(residual_fn, x0, data, options, *, max_iterations, loss, adjoint)`` solves one problem
(``vmap`` it for many; ``levenberg_marquardt_batch`` solves many at once, traces faster and is not differentiable)
and returns a :class:`Solution`; its pieces :func:`init`, :func:`step` and :func:`terminate` are public for
callers that drive their own loop. Gradients of anything computed from the solution flow to ``data`` through the
implicit function theorem (:class:`ImplicitAdjoint`).
"""

from .. import _float64  # noqa: F401  (before any JAX array: float64 throughout)
from ._adjoint import HESSIANS, ImplicitAdjoint
from ._lm import (
    LeastSquaresProblem,
    LMState,
    Solution,
    SolverOptions,
    init,
    levenberg_marquardt,
    levenberg_marquardt_batch,
    step,
    terminate,
)
from ._losses import LOSSES, check_loss, robust_loss
from ._status import Status, converged, status_words

Problem = LeastSquaresProblem
""":class:`LeastSquaresProblem` under its former name (kept for one release; not exported)."""

__all__ = ["HESSIANS", "LOSSES", "ImplicitAdjoint", "LMState", "LeastSquaresProblem", "Solution", "SolverOptions",
           "Status", "check_loss", "converged", "init", "levenberg_marquardt", "levenberg_marquardt_batch",
           "robust_loss", "status_words", "step", "terminate"]
