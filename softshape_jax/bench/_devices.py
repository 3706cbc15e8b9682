"""The warm batch over forced host devices: ``python -m softshape_jax.bench._devices DATASET BASIS REPEATS``, in a
process started with ``XLA_FLAGS=--xla_force_host_platform_device_count=D``, times the warm reconstruction of
``DATASET`` with its frames over all ``D`` devices (``BatchPolicy()``) and on one (``BatchPolicy(shard=False)``),
best of ``REPEATS``, and prints both (ms) as JSON. The flag splits the CPU into ``D`` devices that share its
cores: the ratio measures what sharding costs or buys on this machine, not what ``D`` real devices would give."""

from __future__ import annotations

import sys
from pathlib import Path

from ._compile import in_fresh_process


def _measure(dataset: str, basis: str, repeats: int) -> dict:
    from .._cache import use_compilation_cache

    use_compilation_cache()
    import jax

    from ..io import load_dataset
    from ..reconstruction import BatchPolicy
    from ._timing import batch_ms

    data = load_dataset(dataset)
    spread, _ = batch_ms(data, basis, repeats, batching=BatchPolicy())
    single, _ = batch_ms(data, basis, repeats, batching=BatchPolicy(shard=False))
    return {"devices": jax.device_count(), "spread_ms": spread, "single_ms": single}


def sharded_batch(dataset: Path, basis: str, devices: int, repeats: int) -> dict:
    """``devices_<D>_batch_ms`` (frames over ``devices`` forced host devices), ``devices_<D>_single_ms`` (one
    device, same process) and ``devices_<D>_speedup`` (their ratio), from a fresh process."""
    measured = in_fresh_process(__name__, [str(dataset), basis, str(repeats)], JAX_PLATFORMS="cpu",
                                XLA_FLAGS=f"--xla_force_host_platform_device_count={devices}")
    if measured["devices"] != devices:
        raise RuntimeError(f"asked for {devices} host devices, the process had {measured['devices']}")
    key = f"devices_{devices}"
    return {f"{key}_batch_ms": measured["spread_ms"], f"{key}_single_ms": measured["single_ms"],
            f"{key}_speedup": measured["single_ms"] / measured["spread_ms"]}


if __name__ == "__main__":
    import json

    print(json.dumps(_measure(sys.argv[1], sys.argv[2], int(sys.argv[3]))))
