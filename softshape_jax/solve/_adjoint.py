"""How a solution is differentiated: the implicit function theorem at the optimum.

At a minimum ``x*(theta)`` of ``C(x, theta)`` the gradient vanishes, ``g(x*, theta) = grad_x C = 0``, so

    dx*/dtheta = -H^{-1} dg/dtheta,    H = d^2 C / dx^2 at (x*, theta),

whatever path the iterations took (no differentiation through the loop, which reverse mode cannot do for a
``while_loop`` anyway). The solver's custom JVP applies this; JAX transposes it for ``grad`` / ``vjp``.
"""

from __future__ import annotations

import dataclasses

from .._errors import InputError

HESSIANS = ("exact", "gauss_newton")


@dataclasses.dataclass(frozen=True)
class ImplicitAdjoint:
    """Policy: differentiate the solution by the implicit function theorem (static, hashable).

    Attributes:
        hessian: ``"exact"`` (default) uses the objective's full Hessian at the optimum, second derivatives of the
            residuals included: the true derivative of the minimiser. ``"gauss_newton"`` uses ``J^T W J`` (``W``
            the robust loss's IRLS weights): cheaper (no second derivatives of the model), and exact only where
            the residuals vanish at the optimum (noise-free data) and the loss is linear; with residuals left it
            is the variable-projection (Kaufman) approximation.
        rcond: eigenvalues of ``H`` with ``|lambda| <= rcond * max |lambda|`` are treated as zero: ``H^{-1}`` is
            the pseudo-inverse, so a direction the objective does not determine (the twist of a straight arm
            without a strain prior) gets no sensitivity instead of a NaN or an infinity. An indefinite ``H``
            (a saddle, or a problem stopped before a minimum) is inverted on its non-zero eigenvalues as they are.
    """

    hessian: str = "exact"
    rcond: float = 1e-12

    def __post_init__(self):
        if self.hessian not in HESSIANS:
            raise InputError(f"unknown hessian {self.hessian!r}; choose one of {HESSIANS}")


def adjoint_policy(adjoint: str | ImplicitAdjoint) -> ImplicitAdjoint:
    """``"implicit"`` (exact Hessian), ``"gauss_newton"`` or an :class:`ImplicitAdjoint` as the policy object."""
    if isinstance(adjoint, ImplicitAdjoint):
        return adjoint
    if adjoint == "implicit":
        return ImplicitAdjoint()
    if adjoint == "gauss_newton":
        return ImplicitAdjoint(hessian="gauss_newton")
    raise InputError(f"unknown adjoint {adjoint!r}; choose 'implicit', 'gauss_newton' or an ImplicitAdjoint")
