"""Frames spread over several devices (``BatchPolicy.shard``) and over several processes joined by
``jax.distributed`` (``reconstruct --coordinator --num-processes --process-id``): results equal a single
device's. Run in fresh processes with forced host devices (``XLA_FLAGS=--xla_force_host_platform_device_count=4``:
the flag only acts before JAX starts)."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys

import numpy as np
import pytest

from softshape_jax import cli
from softshape_jax.reconstruction import BatchPolicy

_COMPARE = """
import json, sys
import numpy as np
import jax
from softshape_jax.io import load_dataset
from softshape_jax.reconstruction import BatchPolicy, reconstruct
dataset = load_dataset(sys.argv[1])
single = reconstruct(dataset, "pwc2", batching=BatchPolicy(shard=False))
# chunks of 2 and slots of 1 frame per device: padding, several chunks and slots, stragglers across devices
spread = reconstruct(dataset, "pwc2", batching=BatchPolicy(chunk_frames=2, slot_problems=1))
# the device program partitioned over the mesh: its repeats, sorts and scatters across devices
on_device = reconstruct(dataset, "pwc2", batching=BatchPolicy(device_program=True, first_round_iterations=2))
print(json.dumps({"devices": jax.device_count(), "policy_devices": BatchPolicy().num_devices,
                  "single": np.asarray(single.cost).tolist(), "spread": np.asarray(spread.cost).tolist(),
                  "on_device": np.asarray(on_device.cost).tolist(),
                  "tips": float(np.max(np.abs(np.asarray(single.tip_pose) - np.asarray(spread.tip_pose)))),
                  "status": bool((np.asarray(single.status) == np.asarray(spread.status)).all())}))
"""


_LEARN = """
import json
import numpy as np
import jax
import softshape_jax as ss
from softshape_jax.learning import LearnConfig, learn_basis
from softshape_jax.reconstruction import BatchPolicy, ReconstructConfig
runs = {}
for name, shard in (("single", False), ("spread", True)):
    config = LearnConfig(max_steps=2, validate_every=1, chunk_frames=8, progress=False,
                         reconstruct=ReconstructConfig(batching=BatchPolicy(shard=shard)))
    learned = learn_basis([ss.io.demo_folder()], config)
    runs[name] = {"train": [h["train"] for h in learned.history], "raw": np.asarray(learned.raw).tolist()}
print(json.dumps({"devices": jax.device_count(), **runs}))
"""


def _environment(devices: int) -> dict:
    return dict(os.environ, XLA_FLAGS=f"--xla_force_host_platform_device_count={devices}", JAX_PLATFORMS="cpu")


def _four_devices(*argv: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, *argv], capture_output=True, text=True, timeout=900, env=_environment(4))


def test_results_on_four_devices_equal_one_devices(simulated_rig):
    """9 frames (not a multiple of 4) on a Mesh of 4 host devices, by the slotted path and as one device program:
    costs equal to 1e-9 relative."""
    done = _four_devices("-c", _COMPARE, str(simulated_rig(3, 2)))
    assert done.returncode == 0, done.stderr[-2000:]
    out = json.loads(done.stdout.strip().splitlines()[-1])
    assert out["devices"] == 4 and out["policy_devices"] == 4
    np.testing.assert_allclose(out["spread"], out["single"], rtol=1e-9)
    np.testing.assert_allclose(out["on_device"], out["single"], rtol=1e-9)
    assert out["tips"] < 1e-9 and out["status"]


def test_basis_learning_on_four_devices_equals_one_devices():
    """learn-basis's chunks spread over 4 forced host devices: the losses and the learned weights of two Adam
    steps equal one device's."""
    done = _four_devices("-c", _LEARN)
    assert done.returncode == 0, done.stderr[-2000:]
    out = json.loads(done.stdout.strip().splitlines()[-1])
    assert out["devices"] == 4 and len(out["spread"]["train"]) == 3  # the start and two steps
    np.testing.assert_allclose(out["spread"]["train"], out["single"]["train"], rtol=1e-9)
    np.testing.assert_allclose(out["spread"]["raw"], out["single"]["raw"], rtol=1e-7, atol=1e-12)


def test_the_summary_line_says_on_how_many_devices(simulated_rig, tmp_path):
    done = _four_devices("-m", "softshape_jax.cli", "reconstruct", str(simulated_rig(3, 2)), "--out",
                         str(tmp_path / "results.json"))
    assert done.returncode == 0, done.stderr[-2000:]
    assert "on 4 cpu devices" in done.stdout


def test_sizes_hold_a_whole_number_of_frames_per_device():
    policy = BatchPolicy(chunk_frames=5, slot_problems=3)
    assert policy.num_devices == 1 and policy.sizes(7) == (5, 3) and policy.sizes(2) == (2, 2)
    assert BatchPolicy(shard=False).sharding() is None
    with pytest.raises(ValueError, match="shard must be True or False"):
        BatchPolicy(shard=1)


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def test_two_processes_reconstruct_as_one(simulated_rig, tmp_path):
    """Two processes of two host devices each, joined through a coordinator on 127.0.0.1 (gloo collectives):
    the same command on both, process 0 writes the whole results file and reports, process 1 writes nothing
    and prints no report; costs equal one process on one device to 1e-9 relative."""
    dataset = str(simulated_rig(3, 2))  # 9 frames: not a multiple of the 4 devices
    command = [sys.executable, "-m", "softshape_jax.cli", "reconstruct", dataset]
    single = subprocess.run([*command, "--out", str(tmp_path / "single.json")], capture_output=True, text=True,
                            timeout=900, env=_environment(1))
    assert single.returncode == 0, single.stderr[-2000:]
    joined = [*command, "--out", str(tmp_path / "joined.json"), "--coordinator", f"127.0.0.1:{_free_port()}",
              "--num-processes", "2", "--process-id"]
    processes = [subprocess.Popen([*joined, str(index)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                  env=_environment(2)) for index in range(2)]
    outputs = [process.communicate(timeout=900) for process in processes]
    assert [process.returncode for process in processes] == [0, 0], [err[-2000:] for _, err in outputs]
    # (gloo itself prints its connections on every process)
    assert "on 4 cpu devices in 2 processes" in outputs[0][0] and "converged" not in outputs[1][0]
    assert sorted(path.name for path in tmp_path.iterdir()) == ["joined.json", "single.json"]
    one, two = (json.loads((tmp_path / name).read_text())["frames"] for name in ("single.json", "joined.json"))
    assert [frame["status"] for frame in two] == [frame["status"] for frame in one]
    np.testing.assert_allclose([frame["cost"] for frame in two], [frame["cost"] for frame in one], rtol=1e-9)
    # The calls have other widths (the single process splits its constant-strain solve between its threads), so
    # the last digits differ, and a near-straight frame's twist, which only the prior pins, then stops up to
    # 7e-10 /mm apart (2e-7 rad over the arm) within the solver's tolerances.
    np.testing.assert_allclose([frame["coefficients"] for frame in two], [frame["coefficients"] for frame in one],
                               rtol=1e-7, atol=1e-8)


@pytest.mark.parametrize("flags, message", [
    (["--coordinator", "127.0.0.1:1234", "--process-id", "0"], "--num-processes missing"),
    (["--coordinator", "127.0.0.1:1234", "--num-processes", "2", "--process-id", "2"],
     "--process-id 2 is not one of the 2 processes"),
    (["--coordinator", "localhost", "--num-processes", "2", "--process-id", "0"], "expected HOST:PORT"),
])
def test_refuses_an_incomplete_or_wrong_process_group(flags, message, tmp_path, capsys):
    assert cli.main(["reconstruct", "no-such-dataset", "--out", str(tmp_path / "r.json"), *flags]) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1 and not any(tmp_path.iterdir())
