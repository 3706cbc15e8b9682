"""Robust losses ``rho`` on squared residuals, as scipy's ``least_squares`` defines them.

``C = 1/2 sum_i s^2 rho(r_i^2 / s^2)`` with the loss scale ``s``: ``linear`` ``rho(z) = z``, ``huber``
``rho(z) = z`` for ``z <= 1`` and ``2 sqrt(z) - 1`` beyond, ``cauchy`` ``rho(z) = log(1 + z)``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from .._errors import InputError

LOSSES = ("linear", "huber", "cauchy")


def check_loss(loss: str) -> str:
    """``loss`` if it names a loss, else ``ValueError`` listing them."""
    if loss not in LOSSES:
        raise InputError(f"unknown loss {loss!r}; choose one of {LOSSES}")
    return loss


def robust_loss(loss: str, squared: jax.Array, scale: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``s^2 rho(r^2 / s^2)`` and its slope ``rho'(r^2 / s^2)`` for squared residuals ``(...,)``; ``loss`` static.

    The slope is the weight of iteratively reweighted Gauss-Newton: rows scaled by ``sqrt(rho')``.
    """
    if check_loss(loss) == "linear":
        return squared, jnp.ones_like(squared)
    z = squared / scale**2
    if loss == "huber":
        root = jnp.sqrt(jnp.where(z > 1.0, z, 1.0))  # NaN-free sqrt on the branch jnp.where discards
        rho = jnp.where(z <= 1.0, z, 2.0 * root - 1.0)
        slope = jnp.where(z <= 1.0, 1.0, 1.0 / root)
    else:
        rho, slope = jnp.log1p(z), 1.0 / (1.0 + z)
    return scale**2 * rho, slope
