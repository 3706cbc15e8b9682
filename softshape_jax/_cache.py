"""The persistent compilation cache: compiled programs kept on disk between processes."""

from __future__ import annotations

import os
from pathlib import Path


def use_compilation_cache(path: str | os.PathLike | None = None) -> Path | None:
    """Keep JAX's compiled programs in a persistent cache, so that a later process loads them instead of
    compiling (a cold ``reconstruct`` spends most of its first seconds compiling).

    ``path`` defaults to ``$SOFTSHAPE_CACHE_DIR``, else ``$XDG_CACHE_HOME/softshape-jax`` (``~/.cache/...``);
    ``$SOFTSHAPE_CACHE_DIR`` set empty turns the cache off. The setting is JAX's and process-wide. Returns the
    cache folder, or None when it is off. Every compiled program is kept, however quick its compile. The
    ``softshape`` command calls this for every run.
    """
    if path is None:
        default = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "softshape-jax"
        path = os.environ.get("SOFTSHAPE_CACHE_DIR", str(default))
    if not str(path):
        return None
    import jax

    jax.config.update("jax_compilation_cache_dir", str(path))
    # Every program, not only those that took JAX's default second to compile: otherwise a warm 100-frame
    # reconstruct recompiled some 190 small ones (11 s of compiling on a loaded 2-core machine, 2 s to load them).
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    return Path(path)
