"""The package's ``jit`` (``softshape_jax._cache``): a program compiles with ``COMPILER_OPTIONS`` where it runs at
the top level, plainly where another program traces it (JAX refuses compiler options there) and where this XLA
lacks an option."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from softshape_jax import _cache
from softshape_jax._cache import jit


def cubed_sum(x):
    return jnp.sum(x**3)


X = np.arange(4.0)


def test_a_top_level_program_compiles_with_the_options_this_xla_knows():
    program = jit(cubed_sum)
    assert float(program(X)) == 36.0
    assert program._tuned is not None  # the options were accepted, and are used from now on
    assert program._cache_size() == 1
    program(X + 1.0)
    assert program._cache_size() == 1  # a second call of the same shapes does not compile again


def test_an_option_this_xla_lacks_falls_back_to_a_plain_compile(monkeypatch):
    monkeypatch.setattr(_cache, "COMPILER_OPTIONS", {"xla_cpu_no_such_option": False})
    program = jit(cubed_sum)
    assert float(program(X)) == 36.0  # the tuned compile was refused (so the options reach XLA) ...
    assert program._tuned is None  # ... and the program compiles plainly from now on
    assert float(program(X + 1.0)) == 100.0


def test_an_error_of_the_function_itself_is_raised():
    def refuses(x):
        raise ValueError("bad frame")

    with pytest.raises(ValueError, match="bad frame"):
        jit(refuses)(X)


def test_a_program_traced_into_another_compiles_with_it():
    inner = jit(cubed_sum)
    assert float(jax.jit(lambda x: inner(x) + 1.0)(X)) == 37.0
    np.testing.assert_allclose(jax.grad(inner)(X), 3.0 * X**2)
    np.testing.assert_allclose(jax.vmap(inner)(X[:, None]), X**3)
    assert jax.eval_shape(lambda: inner(X)).shape == ()  # traced, though from constant arguments
    assert float(jax.jit(lambda: inner(X))()) == 36.0


def test_static_arguments_and_methods():
    @jax.tree_util.register_dataclass
    @dataclasses.dataclass(frozen=True)
    class Scaled:
        scale: jax.Array

        @jit
        def apply(self, x):
            return self.scale * x

    power = jit(lambda x, *, exponent: jnp.sum(x**exponent), static_argnames=("exponent",))
    assert float(power(X, exponent=2)) == 14.0
    np.testing.assert_allclose(Scaled(jnp.asarray(2.0)).apply(X), 2.0 * X)
    np.testing.assert_allclose(jax.jit(lambda s: Scaled(s).apply(X))(3.0), 3.0 * X)
