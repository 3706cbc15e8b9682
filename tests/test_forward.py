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


# --- pwc with knots: exact integration over unequal pieces ----------------------------------------------------


def _twist_matrix(kappa):
    """``[[hat(kappa), e1], [0, 0]]`` (4, 4): the body twist of the spec's ``dX/ds``."""
    k = np.asarray(kappa, np.float64)
    out = np.zeros((4, 4))
    out[:3, :3] = [[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]]
    out[0, 3] = 1.0
    return out


def test_pwc_knots_integrate_exactly_over_unequal_pieces():
    from scipy.linalg import expm

    from softshape_jax.geometry import PieceGrid
    from softshape_jax.model import poses_single

    arm = Arm(287.0, 12.0, ("twist", "bend_y", "bend_z"))
    chosen = basis("pwc:75,130", arm)
    kappas = np.array([[0.004, 0.011, -0.003], [-0.006, -0.008, 0.012], [0.009, 0.005, 0.007]])  # per segment
    query = np.array([40.0, 75.0, 100.0, 130.0, 200.0, 287.0])
    model = make_model(arm, chosen, _cameras()["pinhole"], query)
    assert isinstance(model.grid, PieceGrid)
    np.testing.assert_array_equal(np.asarray(model.grid.knots), [0.0, 75.0, 130.0, 287.0])
    poses = np.asarray(poses_single(model, jnp.asarray(kappas.reshape(-1)), jnp.asarray(BASE)))

    bounds = [0.0, 75.0, 130.0, 287.0]
    for pose, s in zip(poses, query, strict=True):
        expected = BASE.copy()
        for j, kappa in enumerate(kappas):
            length = min(s, bounds[j + 1]) - bounds[j]
            if length > 0:
                expected = expected @ expm(length * _twist_matrix(kappa))
        np.testing.assert_allclose(pose, expected, rtol=0, atol=1e-10)


# --- radius profiles: each cross-section's silhouette has the radius at its own arc length --------------------

STEPPED = Arm(200.0, [[0.0, 6.0], [100.0, 6.0], [100.0, 3.0], [200.0, 3.0]], ("bend_y",))
DEPTH = 300.0
STRAIGHT_BASE = np.array([[1.0, 0.0, 0.0, -100.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, DEPTH],
                          [0.0, 0.0, 0.0, 1.0]])  # the tube along the camera's x, DEPTH mm in front of it
FOCAL = 800.0


def _straight_camera():
    return pinhole_from_opencv([[FOCAL, 0.0, 640.0], [0.0, FOCAL, 480.0], [0.0, 0.0, 1.0]], [], 1280, 960)


def _straight_edges(s_mm, radius_mm):
    """Closed-form left/right pixels ``(S, 2, 2)`` of the straight tube of ``STRAIGHT_BASE`` (no distortion): at
    ``s`` its centre is ``p = (s - 100, 0, D)``, ``t = e1``, so ``u = e3``, ``d = D``, ``u x t = e2`` and the spec's
    points are ``p + r (-(r / D) e3 -+ sqrt(1 - r^2 / D^2) e2)``, projected by ``fx x / z + cx``, ``fy y / z + cy``."""
    s, r = np.asarray(s_mm, np.float64), np.asarray(radius_mm, np.float64)
    x, z = s - 100.0, DEPTH - r * r / DEPTH
    half = r * np.sqrt(1.0 - (r / DEPTH) ** 2)
    sides = [np.stack([FOCAL * x / z + 640.0, FOCAL * sign * half / z + 480.0], -1) for sign in (-1.0, 1.0)]
    return np.stack(sides, axis=-2)


def test_silhouette_width_follows_a_stepped_radius_profile():
    from softshape_jax.model import edge_pixels, poses_single

    s = np.array([20.0, 60.0, 99.0, 101.0, 140.0, 190.0])
    radius = np.where(s < 100.0, 6.0, 3.0)
    model = make_model(STEPPED, basis("pwc1", STEPPED), _straight_camera(), s)
    zero = jnp.zeros(1)
    pixels = np.asarray(pixels_single(model, zero, jnp.asarray(STRAIGHT_BASE)))
    np.testing.assert_allclose(pixels, _straight_edges(s, radius), rtol=0, atol=1e-9)
    # the separation is the tangent rays' 2 f r / sqrt(D^2 - r^2): 6 mm before the step, 3 mm after it
    width = pixels[:, 1, 1] - pixels[:, 0, 1]
    np.testing.assert_allclose(width, 2 * FOCAL * radius / np.sqrt(DEPTH**2 - radius**2), rtol=1e-12)
    assert width[2] > 1.9 * width[3]
    projection = forward(model, zero, jnp.asarray(STRAIGHT_BASE))
    np.testing.assert_array_equal(np.asarray(projection.pixels), pixels)
    poses = poses_single(model, zero, jnp.asarray(STRAIGHT_BASE))
    np.testing.assert_array_equal(np.asarray(edge_pixels(model, poses[:3], model.s_mm[:3])), pixels[:3])
    with pytest.raises(ValueError, match="s_mm"):
        edge_pixels(model, poses)  # a profile needs the cross-sections' arc lengths


def test_contour_sides_and_tip_cap_follow_the_radius_profile():
    from softshape_jax.model import CAP_SAMPLES, contour_pixels, contour_s, poses_single

    markers = np.array([0.0, 50.0, 150.0])
    sides_s = contour_s(STEPPED.length_mm)
    query = np.concatenate([markers, sides_s, [STEPPED.length_mm]])
    model = make_model(STEPPED, basis("pwc1", STEPPED), _straight_camera(), query)
    poses = poses_single(model, jnp.zeros(1), jnp.asarray(STRAIGHT_BASE))
    pixels, visible = (np.asarray(x) for x in contour_pixels(model, poses, markers.size))
    assert visible.all()
    sides, cap = pixels[:-CAP_SAMPLES].reshape(-1, 2, 2), pixels[-CAP_SAMPLES:]
    off_step = sides_s != 100.0  # (at the step's own s either radius may be taken)
    expected = _straight_edges(sides_s, np.where(sides_s < 100.0, 6.0, 3.0))
    np.testing.assert_allclose(sides[off_step], expected[off_step], rtol=0, atol=1e-9)
    # the cap's arc runs from one of the tip's silhouette points (radius 3) to the other
    tip = _straight_edges([200.0], [3.0])[0]
    ends = cap[[0, -1]][np.argsort(cap[[0, -1], 1])]
    np.testing.assert_allclose(ends, tip, rtol=0, atol=1e-9)


def test_a_constant_radius_gives_the_scalar_silhouette_bitwise():
    from softshape_jax.model import contour_pixels, contour_s, edge_points

    arm = Arm(287.0, 12.0, ("twist", "bend_y"))
    assert arm.radius_mm == 12.0 and arm.section_radii(np.arange(3.0)) == 12.0
    camera = _cameras()["pinhole"]
    query = np.concatenate([MARKERS, contour_s(arm.length_mm), [arm.length_mm]])
    model = make_model(arm, basis("poly2", arm), camera, query)
    a = jnp.asarray([0.002, 0.004, -0.001, 0.003, 0.0005, -0.002])
    projection = forward(model, a, jnp.asarray(BASE))
    poses = projection.poses
    np.testing.assert_array_equal(np.asarray(projection.pixels), np.asarray(camera.project(silhouette(poses, 12.0))))
    np.testing.assert_array_equal(np.asarray(edge_points(model, poses)), np.asarray(silhouette(poses, 12.0)))
    # a flat profile is the same tube, by the profile's path
    flat = Arm(287.0, [[0.0, 12.0], [287.0, 12.0]], ("twist", "bend_y"))
    flat_model = make_model(flat, basis("poly2", flat), camera, query)
    np.testing.assert_allclose(np.asarray(forward(flat_model, a, jnp.asarray(BASE)).pixels),
                               np.asarray(projection.pixels), rtol=0, atol=1e-9)
    np.testing.assert_allclose(np.asarray(contour_pixels(flat_model, poses, MARKERS.size)[0]),
                               np.asarray(contour_pixels(model, poses, MARKERS.size)[0]), rtol=0, atol=1e-9)


def test_radius_at_works_on_numpy_and_traced_jax_arrays():
    s = np.array([[0.0, 50.0], [100.0 + 1e-9, 200.0]])
    expected = [[6.0, 6.0], [3.0, 3.0]]
    np.testing.assert_allclose(STEPPED.radius_at(s), expected)
    assert isinstance(STEPPED.radius_at(s), np.ndarray)
    traced = jax.jit(STEPPED.radius_at)(jnp.asarray(s))
    assert isinstance(traced, jax.Array) and traced.shape == (2, 2)
    np.testing.assert_allclose(np.asarray(traced), expected)
    assert STEPPED.radius_at(jnp.asarray(s, jnp.float32)).dtype == jnp.float32
    assert STEPPED.radius_at(100.0) in (3.0, 6.0) and STEPPED.max_radius_mm == 6.0
    np.testing.assert_array_equal(Arm(200.0, 4.0).radius_at(jnp.zeros((3,))), jnp.full(3, 4.0))
