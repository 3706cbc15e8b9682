"""Why a problem stopped: one status type for the solver, reconstruction, the tracker and the results file."""

from __future__ import annotations

import enum

import numpy as np


class Status(enum.IntEnum):
    """Outcome of one least-squares problem (a frame). The integer codes travel in arrays (``Solution.status``,
    ``Result.status``); ``Status(code)`` names one, ``.message`` explains it, ``.word`` is what the results file
    says.

    ``GTOL``, ``FTOL`` and ``XTOL`` are the convergence tests (scipy's); the solver sets the first six codes,
    reconstruction's summary the last three after judging a converged solution.
    """

    RUNNING = 0
    GTOL = 1
    FTOL = 2
    XTOL = 3
    MAX_ITERATIONS = 4
    NON_FINITE = 5
    UNDERDETERMINED = 6
    HIGH_RESIDUAL = 7
    OUTLINE_UNEXPLAINED = 8

    @property
    def message(self) -> str:
        """One sentence on what the code means."""
        return _MESSAGES[self]

    @property
    def converged(self) -> bool:
        """Whether a convergence test passed."""
        return bool(converged(int(self)))

    @property
    def word(self) -> str:
        """The results file's ``status``: ``converged`` for any convergence test, else the lower-case name."""
        return "converged" if self.converged else self.name.lower()


_MESSAGES = {
    Status.RUNNING: "still iterating",
    Status.GTOL: "converged: the gradient is orthogonal to the residual to within gtol",
    Status.FTOL: "converged: a good step reduced the cost by less than ftol relative",
    Status.XTOL: "converged: the step fell below xtol relative to the solution",
    Status.MAX_ITERATIONS: "stopped at the iteration cap before any convergence test passed",
    Status.NON_FINITE: "the residual or its Jacobian became non-finite",
    Status.UNDERDETERMINED: "too few observations, or a direction the data do not determine moves the tip",
    Status.HIGH_RESIDUAL: "converged numerically, but the reprojection RMS is above the acceptable fit",
    Status.OUTLINE_UNEXPLAINED: "converged numerically, but the fitted shape leaves part of a mask's centre line "
                                "unexplained: in some view, too many of its points lie off the shape (or of the "
                                "shape's off it) beyond the tolerance",
}


def converged(codes):
    """Whether status codes (any shape; numpy, JAX or int) say a convergence test passed."""
    return (codes >= Status.GTOL) & (codes <= Status.XTOL)


def status_words(codes) -> list[str]:
    """``Status(code).word`` of every code of a ``(F,)`` array."""
    return [Status(int(code)).word for code in np.asarray(codes).reshape(-1)]
