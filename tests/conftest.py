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
def _compilation_cache(tmp_path_factory):
    """JAX's persistent compilation cache (and the package's traced programs beside it), on from the first test and
    in a folder kept between runs: ``$SOFTSHAPE_TEST_CACHE_DIR``, else ``softshape-jax-tests`` in the user's cache
    folder (``$XDG_CACHE_HOME``, ``~/.cache``); set empty, a fresh folder of this run's. Never the user's own cache,
    nor the checkout. The programs are keyed by everything they are built from (the package's source among it), so
    a kept one is reused only where it is the same program; the CLI commands the tests run, in this process or
    another, use the same folder."""
    import os

    from softshape_jax import use_compilation_cache

    chosen = os.environ.get("SOFTSHAPE_TEST_CACHE_DIR")
    if chosen == "":
        folder = tmp_path_factory.mktemp("compilation-cache")
    else:
        home = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
        folder = Path(chosen) if chosen else home / "softshape-jax-tests"
    os.environ["SOFTSHAPE_CACHE_DIR"] = str(folder)
    use_compilation_cache(folder)


@pytest.fixture(scope="module", autouse=True)
def _release_compiled_programs():
    """After each test module, JAX's in-memory compiled programs are dropped (later modules reload theirs from the
    persistent cache). Why: the whole suite in one process twice segfaulted inside XLA while compiling, at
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
