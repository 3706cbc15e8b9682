"""The working memory a reconstruction will need, estimated from its configuration and checked before anything is
compiled: a run too large for the machine is refused in one line instead of dying in the allocator."""

from __future__ import annotations

import os

import jax

from ..._errors import InputError
from ...geometry import PieceGrid
from ...model import FrameData, ShapeModel
from .._config import MEMORY_FRACTION, ReconstructConfig
from .._problem import Problem
from .._seeding import COARSE_OUTLINE_STRIDE
from ._device import runs_on_device, screened_problems

SOLVE_BYTES_PER_NODE = 280
"""Working memory of the target-basis solve per integration node and Jacobian column (the forward-mode Jacobian
carries ``n`` tangents beside the values), for each problem of a slot and once more for what the program holds
once. Measured with XLA's ``memory_analysis`` of ``solve_batch`` on CPU at 2000 steps: 195 + 253 bytes a problem
(slots of 1, 4 and 20); 257-269 bytes a problem in slots of 20 for ``poly2`` and ``poly5``, ``magnus4``,
``magnus2`` and ``poe``, linear from 1000 to 16000 steps. The peak resident memory of a whole 100-frame
``poly2`` run grew by 242 MB from 48 to 10000 steps, where this estimate says 412 MB: it errs high."""
SUMMARY_BYTES_PER_NODE = 300
"""Working memory of the summary (one integration per frame, every frame of a chunk at once) per node, for each
frame and once more: measured 120 + 290 bytes a frame the same way (272-297 in chunks of 100)."""
SEEDING_BYTES = 16
"""Working memory of the constant-strain grid search per grid point and frame and edge coordinate, and per grid
point, contour point and outline point searched: measured 8.5 bytes (robust loss) and 15.2 bytes (contour)."""


def integration_nodes(model: ShapeModel) -> int:
    """The poses one integration of ``model`` computes: its grid's nodes, or a piece grid's knots and queries."""
    grid = model.grid
    if isinstance(grid, PieceGrid):
        return grid.knots.shape[0] + grid.query_s.shape[0]
    return grid.nodes.shape[0]


def memory_estimate(problem: Problem, chunk: int, slot: int, *, threads: int = 1, outline_points: int = 0) -> int:
    """Bytes of working memory a chunk of ``chunk`` frames needs, solved ``slot`` problems per call by ``threads``
    calls at once (``BatchPolicy.host_threads``): the largest of the target-basis solves (threads x nodes x
    (slot + 1) x (n + 1) Jacobian columns), the summary (nodes x (chunk + 1)) and the constant-strain grid search
    (grid points x chunk x edge coordinates, plus grid points x contour points x outline points searched when
    frames have outlines of ``outline_points``), one stage at a time."""
    nodes, columns = integration_nodes(problem.model), problem.lift.shape[0] + 1
    grid_points, queries = problem.constant_grid.shape[0], problem.model.grid.query_s.shape[0]
    searched = -(-outline_points // COARSE_OUTLINE_STRIDE) * problem.constant_model.grid.query_s.shape[0]
    return max(threads * SOLVE_BYTES_PER_NODE * nodes * (slot + 1) * columns,
               SUMMARY_BYTES_PER_NODE * nodes * (chunk + 1),
               SEEDING_BYTES * grid_points * (chunk * 4 * queries + searched))


def available_memory() -> int:
    """Bytes the default device can still allocate: an accelerator's own (its allocator's limit less what is in
    use), else the host's available memory (Linux ``MemAvailable``; elsewhere the free physical pages)."""
    device = jax.devices()[0]
    stats = device.memory_stats() if device.platform != "cpu" else None
    if stats and "bytes_limit" in stats:
        return int(stats["bytes_limit"]) - int(stats.get("bytes_in_use", 0))
    try:
        with open("/proc/meminfo") as meminfo:
            return next(int(line.split()[1]) * 1024 for line in meminfo if line.startswith("MemAvailable:"))
    except (OSError, StopIteration):
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")


def check_memory(problem: Problem, frames: FrameData, config: ReconstructConfig) -> None:
    """Refuse, before anything is compiled, a reconstruction whose working memory (:func:`memory_estimate` of
    its chunks; as one device program, every seed of a chunk solved at once) exceeds ``config.memory_limit_gb``
    (default ``MEMORY_FRACTION`` of :func:`available_memory`)."""
    chunk, slot = config.batching.sizes(frames.pixels.shape[0])
    threads = config.batching.host_threads()
    if runs_on_device(config.batching, frames):
        slot, threads = screened_problems(chunk, config.lifts), 1
    outline_points = 0 if frames.outline is None else frames.outline.points.shape[-2]
    needed = memory_estimate(problem, chunk, slot, threads=threads, outline_points=outline_points)
    if config.memory_limit_gb is None:
        limit, which = MEMORY_FRACTION * available_memory(), f"{MEMORY_FRACTION:.0%} of the memory available"
    else:
        limit, which = config.memory_limit_gb * 1e9, "memory_limit_gb"
    if needed > limit:
        raise InputError(f"needs about {needed / 1e9:.3g} GB of working memory ({integration_nodes(problem.model)} "
                         f"integration nodes, {problem.lift.shape[0]} coefficients, {chunk} frames a chunk, {threads} "
                         f"solves at once), more than the limit of {limit / 1e9:.3g} GB ({which}): take fewer "
                         f"steps, smaller batches or fewer threads (BatchPolicy), or raise memory_limit_gb "
                         f"(softshape --memory-limit GB)")
