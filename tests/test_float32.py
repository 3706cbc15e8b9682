"""The float32 mode (``ReconstructConfig(dtype="float32")``): every array the solve computes with is float32 (the
summary's rank test and covariance aside, in float64 by design), and it finds float64's solutions to float32's
precision, near-straight arms (the twist barely seen) included."""

from __future__ import annotations

import jax
import jax.extend as jex
import jax.numpy as jnp
import numpy as np
import pytest
from shared_data import SHARED, absent

from softshape_jax import InputError
from softshape_jax._cache import programs_kept
from softshape_jax.io import load_dataset
from softshape_jax.reconstruction import (
    BatchPolicy,
    ReconstructConfig,
    Tracker,
    make_problem,
    reconstruct,
    reconstruct_on_device,
    with_extraction,
)


@pytest.fixture(scope="module")
def rig(simulated_rig):
    return load_dataset(simulated_rig(4, 3, pixel_noise=1.0))  # its first row of frames is unbent


def _float64_sources(jaxpr) -> set[str]:
    """The functions of the package in which a float64 value is made from no float64 input (recursively)."""
    found = set()
    for eqn in jaxpr.eqns:
        made = any(getattr(v.aval, "dtype", None) == jnp.float64 for v in eqn.outvars)
        if made and not any(getattr(v.aval, "dtype", None) == jnp.float64 for v in eqn.invars):
            frames = [] if eqn.source_info.traceback is None else eqn.source_info.traceback.frames
            ours = [frame.function_name for frame in frames if "softshape_jax" in frame.file_name]
            found.add(ours[0] if ours else "<outside the package>")
        for param in eqn.params.values():
            for sub in param if isinstance(param, tuple | list) else [param]:
                if isinstance(sub, jex.core.ClosedJaxpr):
                    found |= _float64_sources(sub.jaxpr)
                elif isinstance(sub, jex.core.Jaxpr):
                    found |= _float64_sources(sub)
    return found


@pytest.mark.parametrize("basis", ["pwc2", "poly2"])
def test_the_whole_device_program_computes_in_float32(rig, basis):
    problem, frames = make_problem(rig, basis, ReconstructConfig(dtype="float32"))
    assert {leaf.dtype for leaf in jax.tree_util.tree_leaves((problem, frames))
            if jnp.issubdtype(leaf.dtype, jnp.floating)} == {np.dtype("float32")}

    def program(problem, frames):
        return reconstruct_on_device(problem, frames.base_pose[0], frames, jnp.asarray(100), loss="linear", lifts=2,
                                     first_round=6, straggler_slot=4)

    with programs_kept(False):  # (a kept program is one opaque call in the jaxpr)
        jaxpr = jax.make_jaxpr(program)(problem, frames)
    assert _float64_sources(jaxpr.jaxpr) == {"summarise"}, "float64 made outside the summary's rank test"
    floats = [v.aval.dtype for v in jaxpr.jaxpr.outvars if jnp.issubdtype(v.aval.dtype, jnp.floating)]
    assert set(floats) == {np.dtype("float32")}


@pytest.mark.parametrize("device_program", [False, True])
def test_float32_finds_float64s_solutions(rig, device_program):
    policy = BatchPolicy(device_program=device_program)
    double = reconstruct(rig, "pwc2", batching=policy)
    single = reconstruct(rig, "pwc2", batching=policy, dtype="float32")
    assert single.cost.dtype == single.tip_pose.dtype == jnp.float32
    # The straight frames' twist (Gram eigenvalues 1e-7 of the largest) is still resolved: every frame converges.
    assert single.status_names == double.status_names == ["converged"] * rig.num_frames
    np.testing.assert_allclose(np.asarray(single.cost, np.float64), np.asarray(double.cost), rtol=1e-4)
    np.testing.assert_allclose(np.asarray(single.tip_pose, np.float64)[:, :3, 3],
                               np.asarray(double.tip_pose)[:, :3, 3], atol=0.05)


def test_float32_tracker_steps_in_float32(rig):
    pixels = np.where(np.asarray(rig.observed)[..., None], np.asarray(rig.observations), np.nan)
    double, single = Tracker(rig, "pwc2"), Tracker(rig, "pwc2", dtype="float32")
    for index in range(rig.num_frames):
        expected, got = double.step(pixels[index]), single.step(pixels[index])
        assert got.coefficients.dtype == jnp.float32 and got.converged == expected.converged
        np.testing.assert_allclose(np.asarray(got.tip_pose, np.float64)[:3, 3], np.asarray(expected.tip_pose)[:3, 3],
                                   atol=0.05)


def test_an_unknown_precision_is_refused():
    with pytest.raises(InputError, match="dtype"):
        ReconstructConfig(dtype="float16")


REALDATA = SHARED / "realdata" / "moss_mask"


@pytest.mark.skipif(not REALDATA.is_dir(), reason=absent(REALDATA))
def test_float32_fits_a_masks_outline_as_float64_does():
    dataset, outlines = with_extraction(load_dataset(REALDATA), contour=True)
    double = reconstruct(dataset, "pwc2", cost="contour", outlines=outlines)
    single = reconstruct(dataset, "pwc2", cost="contour", outlines=outlines, dtype="float32")
    assert single.status_names == double.status_names == ["converged"] and single.cost.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(single.tip_pose, np.float64)[0, :3, 3],
                               np.asarray(double.tip_pose)[0, :3, 3], atol=0.1)
