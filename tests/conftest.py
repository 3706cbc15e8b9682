"""Shared test data: each distinct simulated rig is simulated once per test run and shared by every module.

``simulated_rig(grid, seed, **config)`` returns the folder of ``simulate(..., RigConfig(grid=grid, seed=seed,
**config))``; a configuration asked for again (by any module) gets the same folder. The folders are shared, so
tests read them and copy them first (``shutil.copytree``) when they change anything: at the end of the run
every shared folder is checked to be byte for byte what the simulator wrote.

Slow tests carry ``@pytest.mark.slow``: ``python -m pytest -m "not slow"`` is the quick run, ``python -m pytest``
runs everything.
"""

import hashlib
from pathlib import Path

import pytest

from softshape_jax.simulation import RigConfig, simulate


def _fingerprint(folder: Path) -> dict[str, str]:
    """SHA-256 of every file under ``folder``, by relative path."""
    return {p.relative_to(folder).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture(scope="session", autouse=True)
def _private_compilation_cache(tmp_path_factory):
    """The CLI turns on JAX's persistent compilation cache (process-wide): the tests give it a fresh folder of
    their own, so they never load programs another process or an earlier run wrote (nor leave theirs in the user's)."""
    import os

    os.environ["SOFTSHAPE_CACHE_DIR"] = str(tmp_path_factory.mktemp("compilation-cache"))


@pytest.fixture(scope="module", autouse=True)
def _release_compiled_programs():
    """After each test module, JAX's in-memory compiled programs are dropped (later modules reload theirs from the
    private persistent cache). Why: the whole suite in one process twice segfaulted inside XLA while compiling, at
    the same test, after some thousand programs (each holds memory mappings; the kernel allows 65530), and the
    same test passes in a shorter run."""
    yield
    import gc

    import jax

    jax.clear_caches()
    gc.collect()


@pytest.fixture(scope="session")
def fingerprint():
    """``fingerprint(folder)``: the SHA-256 of every file under it, to assert that a refusal changed nothing."""
    return _fingerprint


@pytest.fixture(scope="session")
def simulated_rig(tmp_path_factory):
    """A factory ``simulated_rig(grid, seed, **config) -> Path``: a simulated dataset folder (with ``truth.json``),
    simulated once per test run per configuration. Read-only by contract: copy it before changing it."""
    cache: dict[RigConfig, tuple[Path, dict[str, str]]] = {}

    def make(grid: int, seed: int, **config) -> Path:
        key = RigConfig(grid=grid, seed=seed, **config)
        if key not in cache:
            name = f"rig_g{grid}_s{seed}" + "".join(f"_{k}{v}" for k, v in sorted(config.items()))
            folder = simulate(tmp_path_factory.mktemp(f"{name}_") / "dataset", key)
            cache[key] = (folder, _fingerprint(folder))
        return cache[key][0]

    yield make
    changed = [str(folder) for folder, before in cache.values() if _fingerprint(folder) != before]
    assert not changed, f"tests changed shared simulated rigs (copy them before editing): {changed}"


@pytest.fixture(scope="session")
def rig_10x10(simulated_rig) -> Path:
    """The seed's acceptance set: 10 x 10 pressures (100 frames), 1 px noise, seed 0 (every other default).

    Used by the reconstruction tests and the calibration acceptance test.
    """
    return simulated_rig(10, 0, pixel_noise=1.0)
