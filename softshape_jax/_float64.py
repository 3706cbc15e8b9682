"""Switches on ``jax_enable_x64`` for the whole process: every subpackage that uses JAX imports this first.

It lives here, not in the package's ``__init__``, so that ``import softshape_jax`` (and ``softshape --help``)
does not load JAX; the switch still comes before any of the package's arrays exist. JAX has no scoped switch that
jitted code honours, so other JAX code in the same process computes in float64 too.
"""

import jax

jax.config.update("jax_enable_x64", True)


def floating(value) -> jax.Array:
    """``value`` as a JAX array of its own floating dtype (a float32 input stays float32, for the float32 mode),
    anything else (numbers, integers, float64) as float64."""
    array = jax.numpy.asarray(value)
    return array if array.dtype == jax.numpy.float32 else array.astype(jax.numpy.float64)
