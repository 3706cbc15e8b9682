"""Switches on ``jax_enable_x64`` for the whole process: every subpackage that uses JAX imports this first.

It lives here, not in the package's ``__init__``, so that ``import softshape_jax`` (and ``softshape --help``)
does not load JAX; the switch still comes before any of the package's arrays exist. JAX has no scoped switch that
jitted code honours, so other JAX code in the same process computes in float64 too.
"""

import jax

jax.config.update("jax_enable_x64", True)
