"""The reconstruction as one device program (``BatchPolicy(device_program=True)``, ``reconstruct_on_device``):
the same solutions as the slotted path, stragglers gathered on the device included, one compiled program for
new frames of the same shapes, and the policy's choice."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from softshape_jax.io import load_dataset
from softshape_jax.reconstruction import (
    BatchPolicy,
    ReconstructConfig,
    fit_prior,
    make_problem,
    memory_estimate,
    reconstruct,
    reconstruct_on_device,
)
from softshape_jax.reconstruction.execution._device import screened_problems

# Small slots and a short first round: stragglers in several rounds, on the device and on the host alike.
SMALL = dict(slot_problems=2, first_round_iterations=2)


@pytest.fixture(scope="module")
def rig(simulated_rig):
    return load_dataset(simulated_rig(4, 3))


def _same(device, slots):
    np.testing.assert_array_equal(np.asarray(device.status), np.asarray(slots.status))
    np.testing.assert_array_equal(np.asarray(device.iterations), np.asarray(slots.iterations))
    np.testing.assert_allclose(np.asarray(device.cost), np.asarray(slots.cost), rtol=1e-9)
    np.testing.assert_allclose(np.asarray(device.tip_pose), np.asarray(slots.tip_pose), atol=1e-8)


@pytest.mark.parametrize("basis", ["pwc2", "poly2"])
def test_device_program_finds_the_slotted_paths_solutions(rig, basis):
    slots = reconstruct(rig, basis, batching=BatchPolicy(device_program=False, **SMALL))
    assert np.asarray(slots.iterations).max() > SMALL["first_round_iterations"]  # stragglers were solved on
    device = reconstruct(rig, basis, batching=BatchPolicy(device_program=True, **SMALL))
    _same(device, slots)


def test_device_program_with_the_actuation_prior(rig):
    """The prior's rows and its mean as one more seed, on the device as on the host."""
    prior, _ = fit_prior(rig, "pwc2")
    slots = reconstruct(rig, "pwc2", prior=prior, batching=BatchPolicy(device_program=False, **SMALL))
    _same(reconstruct(rig, "pwc2", prior=prior, batching=BatchPolicy(device_program=True, **SMALL)), slots)


def test_frames_with_their_own_base_poses_run_one_program_per_pose(rig):
    """Two base poses among the frames: each group padded to the batch's length, solved, put back in order."""
    poses = np.repeat(rig.base_pose[None], rig.num_frames, axis=0)
    poses[1::2, :3, 3] += np.array([0.5, -0.3, 0.2])
    settings = dict(base_pose=poses, batching=BatchPolicy(device_program=True))
    device = reconstruct(rig, "pwc2", **settings)
    slots = reconstruct(rig, "pwc2", base_pose=poses, batching=BatchPolicy(device_program=False))
    _same(device, slots)


def test_new_frames_of_the_same_shapes_do_not_recompile(rig):
    policy = BatchPolicy(device_program=True)
    reconstruct(rig, "pwc2", batching=policy)
    before = reconstruct_on_device._cache_size()
    noisy = rig.observations + np.random.default_rng(0).normal(scale=0.2, size=rig.observations.shape)
    reconstruct(noisy, "pwc2", arm=rig.arm, camera=rig.camera, markers_s_mm=rig.markers_s_mm,
                base_pose=rig.base_pose, batching=policy)
    assert reconstruct_on_device._cache_size() == before


def test_the_policy_chooses_by_backend():
    policy = BatchPolicy()
    assert not policy.on_device("cpu") and policy.on_device("gpu") and policy.on_device("tpu")
    assert BatchPolicy(device_program=True).on_device("cpu")
    assert not BatchPolicy(device_program=False).on_device("gpu")
    with pytest.raises(ValueError, match="device_program must be True, False or None"):
        BatchPolicy(device_program=1)


def test_memory_estimate_bounds_what_xla_allocates_for_the_device_program(rig):
    """``check_memory``'s estimate for the device program (every seed of a chunk at once) against XLA's own
    account of the compiled program's working memory (measured 91 MB against 130 MB estimated)."""
    config = ReconstructConfig(steps=2000)
    problem, frames = make_problem(rig, "poly2", config)
    chunk = 8
    part = jax.tree_util.tree_map(lambda x: x[:chunk], frames)
    program = reconstruct_on_device.lower(problem, np.asarray(rig.base_pose), part, 100, loss="linear",
                                          lifts=config.lifts, first_round=6, straggler_slot=4)
    used = program.compile().memory_analysis().temp_size_in_bytes
    estimate = memory_estimate(problem, chunk, screened_problems(chunk, config.lifts))
    assert used <= estimate <= 1.6 * used, (used, estimate)
