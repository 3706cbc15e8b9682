"""Frames spread over several devices (``BatchPolicy.shard``): results equal a single device's. Run in a fresh
process with four forced host devices (``XLA_FLAGS=--xla_force_host_platform_device_count=4``: the flag only
acts before JAX starts)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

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
print(json.dumps({"devices": jax.device_count(), "policy_devices": BatchPolicy().num_devices,
                  "single": np.asarray(single.cost).tolist(), "spread": np.asarray(spread.cost).tolist(),
                  "tips": float(np.max(np.abs(np.asarray(single.tip_poses) - np.asarray(spread.tip_poses)))),
                  "status": bool((np.asarray(single.status) == np.asarray(spread.status)).all())}))
"""


def _four_devices(*argv: str) -> subprocess.CompletedProcess:
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4", JAX_PLATFORMS="cpu")
    return subprocess.run([sys.executable, *argv], capture_output=True, text=True, timeout=900, env=env)


def test_results_on_four_devices_equal_one_devices(simulated_rig):
    """9 frames (not a multiple of 4) on a Mesh of 4 host devices: costs equal to 1e-9 relative."""
    done = _four_devices("-c", _COMPARE, str(simulated_rig(3, 2)))
    assert done.returncode == 0, done.stderr[-2000:]
    out = json.loads(done.stdout.strip().splitlines()[-1])
    assert out["devices"] == 4 and out["policy_devices"] == 4
    np.testing.assert_allclose(out["spread"], out["single"], rtol=1e-9)
    assert out["tips"] < 1e-9 and out["status"]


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
