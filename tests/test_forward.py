"""The forward model end to end: conformance pixels, silhouette geometry, exact Jacobians, batching."""

import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from shared_data import SHARED, absent

from softshape_jax import Arm, basis, forward, load_dataset, make_model, save_basis
from softshape_jax.camera import kannala_brandt_from_opencv, pinhole_from_opencv, read_ocamcalib
from softshape_jax.model import pixels_single, silhouette

CONFORMANCE = SHARED / "examples" / "conformance"
FIXTURES = Path(__file__).parent / "fixtures" / "cameras"
ARM = Arm(length_mm=287.0, radius_mm=12.0, strains=("twist", "bend_y"))
MARKERS = np.linspace(0.0, 287.0, 8)
BASE = np.array([[0.0, 1.0, 0.0, -3.0], [0.0, 0.0, 1.0, 40.0], [1.0, 0.0, 0.0, 60.0], [0.0, 0.0, 0.0, 1.0]])


@pytest.mark.skipif(not CONFORMANCE.is_dir(), reason=absent(CONFORMANCE))
def test_true_poses_reproduce_the_conformance_pixels():
    dataset = load_dataset(CONFORMANCE)
    truth = json.loads((CONFORMANCE / "truth.json").read_text())
    poses = jnp.asarray([frame["marker_poses"] for frame in truth["frames"]])  # (F, M, 4, 4)
    pixels = np.asarray(dataset.camera.project(silhouette(poses, dataset.arm.radius_mm)))
    error = np.abs(pixels - dataset.observations)[dataset.observed]
    assert dataset.observed.all() and error.max() < 1e-3


def test_silhouette_points_are_tangent_points_of_the_cross_section():
    rng = np.random.default_rng(0)
    for _ in range(20):
        axis = rng.normal(size=3)
        rot = np.asarray(jax.scipy.linalg.expm(jnp.asarray([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]],
                                                             [-axis[1], axis[0], 0]])))
        pose = np.eye(4)
        pose[:3, :3], pose[:3, 3] = rot, rng.normal(size=3) * 60 + [0, 0, 300]
        r = 12.0
        left, right = np.asarray(silhouette(jnp.asarray(pose), r))
        p, t = pose[:3, 3], rot[:, 0]
        for q in (left, right):
            np.testing.assert_allclose(np.linalg.norm(q - p), r, rtol=1e-12)  # on the circle
            assert abs(np.dot(q - p, t)) < 1e-9  # in the cross-section's plane
            assert abs(np.dot(q, q - p)) < 1e-7 * np.linalg.norm(q) * r  # the camera ray grazes the tube
        # Walking along the arm's image, "right" is on the walker's right: in pixels (x right, y down) the
        # right-hand side of a direction (du, dv) is (-dv, du).
        def pinhole(x):
            return x[:2] / x[2]

        walk = pinhole(p + 1e-3 * t) - pinhole(p)
        across = pinhole(right) - pinhole(left)
        assert np.dot(across, [-walk[1], walk[0]]) > 0


def test_silhouette_stays_finite_when_the_camera_is_on_the_axis_line():
    pose = jnp.eye(4).at[:3, 3].set(jnp.array([50.0, 0.0, 0.0]))  # tangent e1 points at the camera centre
    points = silhouette(pose, 12.0)
    jac = jax.jacfwd(lambda x: silhouette(x, 12.0))(pose)
    assert np.all(np.isfinite(np.asarray(points))) and np.all(np.isfinite(np.asarray(jac)))


def _cameras():
    k = np.array([[420.0, 0.0, 640.0], [0.0, 420.0, 480.0], [0.0, 0.0, 1.0]])
    return {
        "ocamcalib": read_ocamcalib(FIXTURES / "fisheye160_1280x960.txt"),
        "pinhole": pinhole_from_opencv(k, [-0.12, 0.03, 1e-3, -5e-4, -0.004], 1280, 960),
        "kannala_brandt": kannala_brandt_from_opencv(k * [[0.7], [0.7], [1]], [0.05, -0.01, 0.002, -1e-4], 1280,
                                                     960),
    }


BASES = ["pwc1", "pwc2", "poly1", "poly2", "poly3", "cheb2", "fourier1", "lin3", "custom"]


def _basis(name, tmp_path_factory):
    if name != "custom":
        return basis(name, ARM)
    path = tmp_path_factory.mktemp("basis") / "learned.json"
    save_basis(path, basis("poly2", ARM), s_mm=np.linspace(0.0, 287.0, 30), name="learned")
    return basis(str(path), ARM)


@pytest.mark.parametrize("camera_name", ["ocamcalib", "pinhole", "kannala_brandt"])
@pytest.mark.parametrize("basis_name", BASES)
def test_jacobian_of_pixels_matches_central_differences(basis_name, camera_name, tmp_path_factory):
    chosen = _basis(basis_name, tmp_path_factory)
    model = make_model(ARM, chosen, _cameras()[camera_name], MARKERS)
    rng = np.random.default_rng(1)
    # A moderately bent and twisted arm, comfortably inside every camera's view.
    a = jnp.asarray(rng.uniform(0.5, 1.0, chosen.num_coefficients) * np.tile([0.002, 0.003],
                                                                           chosen.num_coefficients // 2))
    pixels = jax.jit(lambda x: pixels_single(model, x, jnp.asarray(BASE)).reshape(-1))
    assert np.all(np.asarray(forward(model, a, BASE).visible))
    exact = np.asarray(jax.jit(jax.jacfwd(lambda x: pixels_single(model, x, jnp.asarray(BASE)).reshape(-1)))(a))
    step = 1e-7
    central = np.stack([(np.asarray(pixels(a + step * e)) - np.asarray(pixels(a - step * e))) / (2 * step)
                        for e in np.eye(chosen.num_coefficients)], axis=1)
    assert np.all(np.isfinite(exact))
    assert np.linalg.norm(exact - central) <= 1e-6 * np.linalg.norm(exact)


def test_forward_batches_over_coefficients_and_base_poses():
    model = make_model(ARM, basis("poly2", ARM), _cameras()["ocamcalib"], MARKERS)
    rng = np.random.default_rng(2)
    coefficients = jnp.asarray(rng.normal(scale=0.002, size=(3, 5, 6)))
    out = forward(model, coefficients, BASE)
    assert out.poses.shape == (3, 5, 8, 4, 4) and out.pixels.shape == (3, 5, 8, 2, 2)
    assert out.visible.shape == (3, 5, 8, 2) and out.visible.dtype == bool
    single = forward(model, coefficients[1, 2], BASE)
    np.testing.assert_allclose(np.asarray(out.pixels[1, 2]), np.asarray(single.pixels), atol=1e-12)
    np.testing.assert_allclose(np.asarray(out.poses[1, 2, 0]), BASE, atol=1e-15)


def test_jitted_forward_does_not_recompile_for_new_values():
    traces = []

    @jax.jit
    def pixels(model, a, base):
        traces.append(1)
        return forward(model, a, base).pixels

    cameras = _cameras()
    model = make_model(ARM, basis("pwc2", ARM), cameras["pinhole"], MARKERS)
    pixels(model, jnp.zeros(4), jnp.asarray(BASE))
    other_camera = pinhole_from_opencv(np.array([[400.0, 0, 600], [0, 410.0, 470], [0, 0, 1]]), [0.1, 0, 0, 0, 0],
                                       1280, 960)
    moved = jnp.asarray(BASE).at[0, 3].set(1.0)
    pixels(make_model(ARM, basis("pwc2", ARM), other_camera, MARKERS), jnp.asarray(np.full(4, 1e-3)), moved)
    assert len(traces) == 1


def test_forward_names_the_expected_shapes():
    from softshape_jax import BR2
    from softshape_jax.simulation import default_camera

    model = make_model(BR2, basis("poly2", BR2), default_camera(), [0.0, 287.0])
    with pytest.raises(ValueError, match=r"coefficients must have shape \(\.\.\., 6\) for basis poly2"):
        forward(model, [0.0, 0.01], np.eye(4))
    with pytest.raises(ValueError, match=r"base_pose must have shape \(\.\.\., 4, 4\)"):
        forward(model, np.zeros(6), np.eye(3))
