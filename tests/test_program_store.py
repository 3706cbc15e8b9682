"""Traced programs kept on disk (``softshape_jax._cache.persistent_jit``): loaded instead of traced, keyed by
what their trace depends on, and the same results as ``jax.jit``."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from softshape_jax._cache import PROGRAMS_FOLDER, baked_program, persistent_jit, programs_kept
from softshape_jax._pytree import static_field

traces: list[tuple[int, str]] = []


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Weights:
    scale: jax.Array
    label: object = static_field()


@persistent_jit(static_argnames=("power",))
def weighted_power(x, weights, *, power):
    traces.append((power, weights.label))
    return {"total": jnp.sum(weights.scale * x**power), "first": x[0]}


def scaled_sum(weights, x, *, power):
    traces.append((power, weights.label))
    return jnp.sum(weights.scale * x**power)


@pytest.fixture
def store(tmp_path):
    """The compilation cache (and with it the program store) in a folder of the test's own; JAX's in-memory
    programs dropped before and after, so every call below is a first call of its process."""
    before = jax.config.jax_compilation_cache_dir
    jax.config.update("jax_compilation_cache_dir", str(tmp_path / "cache"))
    jax.clear_caches()
    traces.clear()
    yield tmp_path / "cache" / PROGRAMS_FOLDER
    jax.config.update("jax_compilation_cache_dir", before)
    jax.clear_caches()


@pytest.fixture(scope="module")
def rig_folder(simulated_rig) -> Path:
    return simulated_rig(3, 4)


@pytest.fixture(scope="module")
def rig(rig_folder):
    from softshape_jax.io import load_dataset

    return load_dataset(rig_folder)


def _kept(folder: Path) -> list[str]:
    return sorted(path.name for path in folder.glob("*.jaxexport")) if folder.exists() else []


def test_a_kept_program_is_loaded_not_traced(store):
    x, weights = np.arange(1.0, 4.0), Weights(np.array([1.0, 2.0, 3.0]), "a")
    first = weighted_power(x, weights, power=2)
    assert traces == [(2, "a")] and len(_kept(store)) == 1
    jax.clear_caches()  # as a new process would start
    second = weighted_power(x + 1.0, weights, power=2)
    assert traces == [(2, "a")], "traced again instead of loaded"
    assert float(first["total"]) == pytest.approx(1 + 8 + 27)
    assert float(second["total"]) == pytest.approx(4 + 18 + 48) and float(second["first"]) == 2.0


def test_every_input_of_the_trace_is_in_the_key(store):
    x, weights = np.arange(1.0, 4.0), Weights(np.array([1.0, 2.0, 3.0]), "a")
    weighted_power(x, weights, power=2)
    weighted_power(x, weights, power=3)  # a static argument
    weighted_power(x, Weights(weights.scale, "b"), power=2)  # a static field
    weighted_power(np.arange(1.0, 5.0), Weights(np.ones(4), "a"), power=2)  # shapes
    weighted_power(x.astype(np.float32), weights, power=2)  # a dtype
    assert len(_kept(store)) == 5 and len(traces) == 5
    jax.clear_caches()
    assert float(weighted_power(x, Weights(weights.scale, "b"), power=2)["total"]) == pytest.approx(36.0)
    assert len(traces) == 5


def test_unkeyable_or_switched_off_programs_are_traced_as_jax_jit_ones(store):
    x = np.arange(1.0, 4.0)
    nameless = Weights(np.ones(3), lambda: None)  # known only by its address: no faithful key
    assert float(weighted_power(x, nameless, power=1)["total"]) == pytest.approx(6.0)
    unversioned = Weights(np.ones(3), _kept)  # a function of code outside the key (this test's): may change
    assert float(weighted_power(x, unversioned, power=1)["total"]) == pytest.approx(6.0)
    with programs_kept(False):
        assert float(weighted_power(x, Weights(np.ones(3), "a"), power=1)["total"]) == pytest.approx(6.0)
    assert len(traces) == 3 and _kept(store) == []
    weighted_power(x, Weights(np.ones(3), len), power=1)  # Python's own: its version is in the key
    assert len(_kept(store)) == 1


def test_a_damaged_program_file_is_exported_again(store):
    x, weights = np.arange(1.0, 4.0), Weights(np.ones(3), "a")
    weighted_power(x, weights, power=2)
    (path,) = store.glob("*.jaxexport")
    path.write_bytes(b"not a program")
    jax.clear_caches()
    assert float(weighted_power(x, weights, power=2)["total"]) == pytest.approx(14.0)
    assert len(traces) == 2 and path.stat().st_size > 100


def test_a_baked_program_is_loaded_not_traced_and_keyed_by_its_constants(store):
    """``baked_program``: the constants are in the program (and in its key, by value), the arguments are not."""
    x, weights = np.arange(1.0, 4.0), Weights(np.array([1.0, 2.0, 3.0]), "a")
    assert float(baked_program(scaled_sum, (weights,), power=2)(x)) == pytest.approx(1 + 8 + 27)
    jax.clear_caches()  # as a new process would start
    assert float(baked_program(scaled_sum, (weights,), power=2)(x + 1.0)) == pytest.approx(4 + 18 + 48)
    assert traces == [(2, "a")] and len(_kept(store)) == 1, "traced again instead of loaded"
    other = Weights(np.array([1.0, 2.0, 4.0]), "a")  # another value of a constant: another program
    assert float(baked_program(scaled_sum, (other,), power=2)(x)) == pytest.approx(1 + 8 + 36)
    assert float(baked_program(scaled_sum, (weights,), power=3)(x)) == pytest.approx(1 + 16 + 81)
    assert len(traces) == 3 and len(_kept(store)) == 3
    assert float(baked_program(scaled_sum, (Weights(weights.scale, "b"),), power=2)(x)) == pytest.approx(36.0)
    assert len(traces) == 4 and len(_kept(store)) == 4  # (a static field of a constant)
    strong, weak = Weights(jnp.asarray(2.0, jnp.float64), "a"), Weights(jnp.asarray(2.0), "a")
    single = x.astype(np.float32)
    assert baked_program(scaled_sum, (strong,), power=1)(single).dtype == jnp.float64
    jax.clear_caches()
    assert baked_program(scaled_sum, (weak,), power=1)(single).dtype == jnp.float32  # (a weak constant's own)
    assert len(traces) == 6 and len(_kept(store)) == 6
    with programs_kept(False):
        assert float(baked_program(scaled_sum, (weights,), power=1)(x)) == pytest.approx(14.0)
    assert len(traces) == 7 and len(_kept(store)) == 6


def test_a_tracker_built_again_loads_its_step(rig, store):
    """The tracker's step is a baked program: a tracker of the same rig built after the process's programs are
    dropped loads it (nothing is exported), whatever the dataset's first frame, and steps as the first did."""
    from softshape_jax.reconstruction import Tracker

    pixels = np.where(np.asarray(rig.observed)[0][..., None], np.asarray(rig.observations)[0], np.nan)
    first = Tracker(rig, "pwc2", recover=False).step(pixels)
    kept = _kept(store)
    assert len(kept) == 1  # the step (without recovery, the tracker has no other program)
    jax.clear_caches()
    exported = []
    original = jax.export.export
    jax.export.export = lambda *a, **k: exported.append(1) or original(*a, **k)
    reordered = dataclasses.replace(rig, observations=rig.observations[::-1], observed=rig.observed[::-1])
    try:  # (another first frame: the step does not depend on it)
        again = Tracker(reordered, "pwc2", recover=False).step(pixels)
    finally:
        jax.export.export = original
    assert exported == [] and _kept(store) == kept
    np.testing.assert_allclose(np.asarray(again.coefficients), np.asarray(first.coefficients), rtol=1e-12)
    assert first.converged and again.converged


def test_reconstruct_is_the_same_with_its_programs_kept(rig, store):
    from softshape_jax.reconstruction import reconstruct

    with programs_kept(False):
        plain = reconstruct(rig, "pwc2")
    assert _kept(store) == []
    jax.clear_caches()
    kept = reconstruct(rig, "pwc2")
    assert len(_kept(store)) >= 4  # grid search, candidates, the two solvers, the summary
    jax.clear_caches()
    loaded = reconstruct(rig, "pwc2")
    for result in (kept, loaded):
        np.testing.assert_allclose(result.cost, plain.cost, rtol=1e-12)
        np.testing.assert_allclose(result.coefficients, plain.coefficients, rtol=1e-9, atol=1e-15)
        np.testing.assert_array_equal(result.status, plain.status)


_SECOND_PROCESS = """
import json, sys
import jax
from softshape_jax import _cache, use_compilation_cache
from softshape_jax.io import load_dataset
from softshape_jax.reconstruction import reconstruct
exported = []
original = jax.export.export
jax.export.export = lambda *a, **k: exported.append(1) or original(*a, **k)
use_compilation_cache(sys.argv[2])
result = reconstruct(load_dataset(sys.argv[1]), "pwc2")
print(json.dumps({"exported": len(exported), "cost": [float(c) for c in result.cost]}))
"""


@pytest.mark.slow
def test_a_second_process_traces_no_solver_program(rig_folder, tmp_path):
    def run() -> dict:
        done = subprocess.run([sys.executable, "-c", _SECOND_PROCESS, str(rig_folder), str(tmp_path / "cache")],
                              capture_output=True, text=True, check=True, env=dict(os.environ))
        return json.loads(done.stdout.strip().splitlines()[-1])

    first, second = run(), run()
    assert first["exported"] >= 4 and second["exported"] == 0
    np.testing.assert_allclose(second["cost"], first["cost"], rtol=1e-12)


def test_a_cache_where_programs_cannot_be_written_still_runs(store):
    store.parent.mkdir(parents=True)
    store.write_text("a file where the folder should be")  # (as root, a read-only folder would still be written)
    x, weights = np.arange(1.0, 4.0), Weights(np.ones(3), "a")
    assert float(weighted_power(x, weights, power=2)["total"]) == pytest.approx(14.0)
    assert store.read_text() == "a file where the folder should be" and list(store.parent.glob("*.tmp")) == []


def test_a_program_that_cannot_be_exported_is_traced_as_usual(store, monkeypatch):
    def refused(*args, **kwargs):
        raise ValueError("custom call without a stable ABI")

    monkeypatch.setattr(jax.export, "export", refused)
    x, weights = np.arange(1.0, 4.0), Weights(np.ones(3), "a")
    assert float(weighted_power(x, weights, power=2)["total"]) == pytest.approx(14.0)
    assert _kept(store) == []
