"""Compile time in a fresh process: ``python -m softshape_jax.bench._compile DATASET BASIS`` reconstructs
``DATASET`` twice with JAX's persistent compilation cache at ``$SOFTSHAPE_CACHE_DIR`` and prints, as JSON, the
first call's and the second (warm) call's seconds; the compile time is their difference (tracing, compiling or
loading the programs from the cache). The suite runs it once on an empty cache (cold) and once more on the cache
the first run filled."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path


def _measure(dataset: str, basis: str) -> dict:
    from .._cache import use_compilation_cache

    use_compilation_cache()
    import jax

    from ..io import load_dataset
    from ..reconstruction import reconstruct

    data = load_dataset(dataset)
    times = []
    for _ in range(2):
        began = time.perf_counter()
        jax.block_until_ready(reconstruct(data, basis).cost)
        times.append(time.perf_counter() - began)
    return {"first_s": times[0], "warm_s": times[1]}


def in_fresh_process(module: str, arguments: list[str], **environment: str) -> dict:
    """Run ``python -m module arguments`` in a new process with ``environment`` added to this one's; the JSON
    object it printed last."""
    done = subprocess.run([sys.executable, "-m", module, *arguments], env=dict(os.environ, **environment),
                          check=True, capture_output=True, text=True)
    return json.loads(done.stdout.strip().splitlines()[-1])


def compile_seconds(dataset: Path, basis: str, cache: Path) -> float:
    """First call minus warm call of ``reconstruct(dataset, basis)`` in a new process whose persistent cache is
    ``cache`` (empty: a cold compile; filled by an earlier run: loaded from the cache)."""
    times = in_fresh_process(__name__, [str(dataset), basis], SOFTSHAPE_CACHE_DIR=str(cache))
    return times["first_s"] - times["warm_s"]


if __name__ == "__main__":
    print(json.dumps(_measure(sys.argv[1], sys.argv[2])))
