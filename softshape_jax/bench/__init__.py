"""Stage: bench. The benchmark suite behind ``softshape bench``: compile times, warm batches and their stages,
tracking and image-to-shape latency, peers on the same problem (scipy's TRF the paper's way and with exact
Jacobians, optimistix, a plain vmapped LM), batch-size, integrator x steps and basis sweeps, as named metrics;
the report (``bench.json``, ``bench.md``, ``bench.png``) and a gate against a committed baseline of ratios.

``run_suite(BenchConfig.quick())`` measures; ``write_report`` writes; ``gate(metrics, skipped, baseline)`` lists
the regressions. The numpy forward model of the paper's way is ``softshape_jax.bench.numpy_model``.
"""

from .. import _float64  # noqa: F401  (before any JAX array: float64 throughout)
from . import _numpy_model as numpy_model
from ._peers import PEERS, PeerRun
from ._report import (
           BASELINE_FORMAT,
           BENCH_FORMAT,
           GATE_TOLERANCE,
           TARGETS,
           baseline_of,
           gate,
           read_baseline,
           write_report,
)
from ._suite import COST_TOLERANCE, BenchConfig, BenchRun, run_suite

__all__ = ["BASELINE_FORMAT", "BENCH_FORMAT", "COST_TOLERANCE", "GATE_TOLERANCE", "PEERS", "TARGETS", "BenchConfig",
           "BenchRun", "PeerRun", "baseline_of", "gate", "numpy_model", "read_baseline", "run_suite", "write_report"]
