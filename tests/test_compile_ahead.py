"""A cold reconstruction compiles its target-basis solver, candidates and summary in worker threads
(``_ahead``): each exactly once, for the very call the stage makes, with the same results as compiling them in
turn."""

import json
import subprocess
import sys

import numpy as np
import pytest

from softshape_jax.reconstruction import BatchPolicy

_COLD_PROCESS = """
import json, logging, sys
import jax
compiled, traced = [], []

class Recorder(logging.Handler):
    def emit(self, record):
        message = record.getMessage()
        if message.startswith("Finished XLA compilation of jit("):
            compiled.append([record.threadName, message.split("jit(", 1)[1].split(")", 1)[0]])
        elif message.startswith("Finished tracing "):
            traced.append(message.split()[2])

jax.config.update("jax_log_compiles", True)
logging.getLogger("jax").addHandler(Recorder())
logging.getLogger("jax").setLevel(logging.DEBUG)
from softshape_jax import load_dataset, reconstruct
from softshape_jax._cache import use_compilation_cache
from softshape_jax.reconstruction import BatchPolicy
use_compilation_cache(sys.argv[2])
result = reconstruct(load_dataset(sys.argv[1]), sys.argv[5], cost=sys.argv[4],
                     batching=BatchPolicy(compile_ahead=sys.argv[3] == "ahead"))
print(json.dumps({"compiled": compiled, "traced": traced, "cost": result.cost.tolist(),
                  "coefficients": result.coefficients.tolist()}))
"""


def _cold(folder, cache, mode: str, cost: str, basis: str) -> dict:
    done = subprocess.run([sys.executable, "-c", _COLD_PROCESS, str(folder), str(cache), mode, cost, basis],
                          check=True, capture_output=True, text=True)
    return json.loads(done.stdout.strip().splitlines()[-1])


def _where(run: dict, program: str) -> list[str]:
    return sorted(thread for thread, name in run["compiled"] if name == program)


@pytest.mark.parametrize("cost, basis", [("markers", "pwc2"), ("markers+contour", "pwc2"), ("markers", "poly2")])
def test_a_cold_start_compiles_the_solvers_and_summary_once_in_the_worker(simulated_rig, tmp_path, cost, basis):
    folder = simulated_rig(3, 0, images=True)
    ahead, in_turn = (_cold(folder, tmp_path / mode, mode, cost, basis) for mode in ("ahead", "in-turn"))
    # The solver (on the markers, then with the outline) in the worker, the seeds' candidates and the summary in
    # a thread of their own; none compiled twice. A pwcN basis has no other solver (the seeds' constant-strain
    # solve is the target basis's); another basis compiles pwc1's in the main thread meanwhile.
    workers = ["softshape-compile_0"] * (1 if cost == "markers" else 2)
    assert _where(ahead, "solve_batch") == sorted(workers + ([] if basis.startswith("pwc") else ["MainThread"]))
    assert _where(ahead, "summarise_batch") == _where(ahead, "candidates") == ["softshape-summary_0"]
    # With one solver, the longest chain, it is traced before the other programs (tracing holds Python's lock).
    first = ahead["traced"].index("solve_batch")
    assert first < ahead["traced"].index("candidates")
    assert first < ahead["traced"].index("grid_pixels") or not basis.startswith("pwc")
    assert in_turn["traced"].index("grid_pixels") < in_turn["traced"].index("solve_batch")
    assert set(_where(in_turn, "solve_batch") + _where(in_turn, "summarise_batch")) == {"MainThread"}
    assert sorted(name for _, name in ahead["compiled"]) == sorted(name for _, name in in_turn["compiled"])
    np.testing.assert_array_equal(ahead["cost"], in_turn["cost"])
    np.testing.assert_array_equal(np.array(ahead["coefficients"], float), np.array(in_turn["coefficients"], float))


def test_the_policy_switch_is_a_bool():
    assert BatchPolicy().compile_ahead and not BatchPolicy(compile_ahead=False).compile_ahead
    with pytest.raises(ValueError, match="compile_ahead must be True or False"):
        BatchPolicy(compile_ahead=1)
