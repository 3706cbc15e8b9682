"""Tests of the camera models (softshape_jax.camera).

The OCamCalib fixtures under ``fixtures/cameras`` are made by ``fixtures/cameras/make_fixtures.py``; the
real-looking export and the conformance dataset come from ``shared/examples/conformance``, beside the
repository.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from shared_data import SHARED, absent

from softshape_jax import InputError
from softshape_jax.camera import (
    KannalaBrandt,
    OCamCalib,
    Pinhole,
    camera_to_dict,
    kannala_brandt_from_opencv,
    load_camera,
    ocamcalib_from_polynomial,
    pinhole_from_opencv,
    read_ocamcalib,
    write_ocamcalib,
)

FIXTURES = Path(__file__).resolve().parent / "fixtures" / "cameras"
CONFORMANCE = SHARED / "examples" / "conformance"
REAL_FILE = CONFORMANCE / "calib_results.txt"
NO_CONFORMANCE = absent(CONFORMANCE)
needs_conformance = pytest.mark.skipif(not REAL_FILE.is_file(), reason=NO_CONFORMANCE)

OCAM_FILES = [pytest.param(path, id=path.stem) for path in sorted(FIXTURES.glob("*.txt"))] + [
    pytest.param(REAL_FILE, id="conformance", marks=needs_conformance)]

PINHOLE = dict(K=[[910.3, 0.0, 641.2], [0.0, 905.8, 362.9], [0.0, 0.0, 1.0]],
               dist=[-0.28, 0.09, 1.2e-3, -6.0e-4, -0.012], width=1280, height=720)
KANNALA_BRANDT = dict(K=[[380.1, 0.0, 642.3], [0.0, 379.6, 481.7], [0.0, 0.0, 1.0]],
                      D=[0.021, -0.008, 0.0012, -0.0001], width=1280, height=960)


@pytest.fixture(scope="module", params=OCAM_FILES)
def ocam(request) -> OCamCalib:
    return read_ocamcalib(request.param)


@pytest.fixture(scope="module")
def real_ocam() -> OCamCalib:
    if not REAL_FILE.is_file():
        pytest.skip(NO_CONFORMANCE)
    return read_ocamcalib(REAL_FILE)


def image_grid(camera, columns: int = 161, rows: int = 121, margin: float = 0.0) -> np.ndarray:
    """``(columns * rows, 2)`` pixels covering the image, its edges and corners, ``margin`` px inside."""
    u = np.linspace(-0.5 + margin, camera.width - 0.5 - margin, columns)
    v = np.linspace(-0.5 + margin, camera.height - 0.5 - margin, rows)
    return np.stack(np.meshgrid(u, v), axis=-1).reshape(-1, 2)


def central_differences(f, x: np.ndarray, step) -> np.ndarray:
    """Jacobian ``(..., m, n)`` of ``f: (..., n) -> (..., m)`` at ``x`` ``(..., n)``, with steps ``(n,)``."""
    step = np.broadcast_to(np.asarray(step, dtype=float), x.shape[-1:])
    shifts = np.diag(step)
    plus, minus = np.asarray(f(x[..., None, :] + shifts)), np.asarray(f(x[..., None, :] - shifts))
    return np.swapaxes((plus - minus) / (2 * step[:, None]), -1, -2)


def assert_jacobian_close(jacobian, expected, rtol=1e-6):
    jacobian, expected = np.asarray(jacobian), np.asarray(expected)
    assert np.all(np.isfinite(jacobian))
    np.testing.assert_allclose(jacobian, expected, rtol=rtol, atol=rtol * np.max(np.abs(expected)))


# ------------------------------------------------------------------------------------------------------------
# OCamCalib: the exact inverse, the toolbox's functions, derivatives.


def test_ocamcalib_round_trip_over_the_whole_image(ocam):
    uv = np.concatenate([image_grid(ocam), [np.asarray(ocam.center)[::-1]]])  # + the optical axis exactly
    assert np.max(np.abs(np.asarray(ocam.project(ocam.unproject(uv))) - uv)) < 1e-9


def cam2world(point2d, ocam_model):
    """OCamCalib's C ``cam2world`` (ocam_functions.cpp), line for line; ``point2d`` is (row, col)."""
    pol = np.asarray(ocam_model.ss)
    (xc, yc), (c, d, e) = np.asarray(ocam_model.center), np.asarray(ocam_model.affine)
    invdet = 1 / (c - d * e)
    xp = invdet * ((point2d[0] - xc) - d * (point2d[1] - yc))
    yp = invdet * (-e * (point2d[0] - xc) + c * (point2d[1] - yc))
    r = np.sqrt(xp * xp + yp * yp)
    zp = pol[0]
    r_i = 1.0
    for i in range(1, len(pol)):
        r_i *= r
        zp += r_i * pol[i]
    invnorm = 1 / np.sqrt(xp * xp + yp * yp + zp * zp)
    return invnorm * xp, invnorm * yp, invnorm * zp


def world2cam(point3d, ocam_model):
    """OCamCalib's C ``world2cam``, line for line; returns (row, col)."""
    invpol = np.asarray(ocam_model.invpol)
    (xc, yc), (c, d, e) = np.asarray(ocam_model.center), np.asarray(ocam_model.affine)
    norm = np.sqrt(point3d[0] * point3d[0] + point3d[1] * point3d[1])
    if norm == 0:
        return xc, yc
    theta = np.arctan(point3d[2] / norm)
    rho, t_i = invpol[0], 1.0
    for i in range(1, len(invpol)):
        t_i *= theta
        rho += t_i * invpol[i]
    x, y = point3d[0] / norm * rho, point3d[1] / norm * rho
    return x * c + y * d + xc, x * e + y + yc


def test_unproject_is_cam2world(ocam):
    uv = image_grid(ocam, columns=17, rows=13)
    expected = [cam2world((v, u), ocam) for u, v in uv]
    expected_ours = np.array([(y, x, -z) for x, y, z in expected])  # (x, y, z)_ocam = (y, x, -z)
    np.testing.assert_allclose(ocam.unproject(uv), expected_ours, rtol=0, atol=1e-14)


def test_optical_axis_is_the_centre(ocam):
    np.testing.assert_allclose(ocam.unproject(ocam.center[::-1]), [0, 0, 1], atol=1e-15)
    np.testing.assert_allclose(ocam.project(jnp.array([0.0, 0.0, 250.0])), ocam.center[::-1], atol=1e-12)


def test_use_invpol_is_world2cam(ocam):
    toolbox = dataclasses.replace(ocam, use_invpol=True)
    points = 300.0 * np.asarray(ocam.unproject(image_grid(ocam, columns=17, rows=13)))
    points = np.concatenate([points, [[0.0, 0.0, 200.0]]])
    expected = np.array([world2cam((y, x, -z), ocam)[::-1] for x, y, z in points])  # ours -> OCam's frame
    np.testing.assert_allclose(toolbox.project(points), expected, rtol=0, atol=1e-9)


def invpol_error(camera) -> float:
    """Largest distance (px) between the toolbox's projection and the exact one over the image."""
    uv = image_grid(camera)
    toolbox = dataclasses.replace(camera, use_invpol=True)
    return float(np.max(np.linalg.norm(np.asarray(toolbox.project(camera.unproject(uv))) - uv, axis=-1)))


def test_invpol_of_the_conformance_file_is_close_to_the_exact_projection(real_ocam):
    assert invpol_error(real_ocam) < 0.05


@pytest.mark.parametrize("path", sorted(FIXTURES.glob("*.txt")), ids=lambda path: path.stem)
def test_fitted_invpol_is_within_0_01_px(path):
    # The fit bounds the radial error by 0.01 px; the affine map may stretch it by |c| ~ 1.02.
    assert invpol_error(read_ocamcalib(path)) < 0.0105


def test_conformance_dataset_pixels(real_ocam):
    """The exact projection of the true silhouette points gives the dataset's pixels (rounded to 1e-3 px)."""
    dataset = json.loads((CONFORMANCE / "dataset.json").read_text())
    truth = json.loads((CONFORMANCE / "truth.json").read_text())
    radius = dataset["arm"]["radius_mm"]
    for frame, true_frame in zip(dataset["frames"], truth["frames"], strict=True):
        poses = np.asarray(true_frame["marker_poses"])
        p, tangent = poses[:, :3, 3], poses[:, :3, 0]
        p_perp = p - np.sum(p * tangent, axis=-1, keepdims=True) * tangent
        d = np.linalg.norm(p_perp, axis=-1, keepdims=True)
        u = p_perp / d
        across = np.sqrt(1 - radius**2 / d**2) * np.cross(u, tangent)
        for side, sign in (("right_px", 1), ("left_px", -1)):
            edges = p + radius * (-(radius / d) * u + sign * across)
            observed = frame[side]
            seen = [i for i, pixel in enumerate(observed) if pixel is not None]
            projected = np.asarray(real_ocam.project(edges[seen]))
            np.testing.assert_allclose(projected, [observed[i] for i in seen], rtol=0, atol=1e-3)


def test_fisheye_sees_beyond_90_degrees():
    camera = read_ocamcalib(FIXTURES / "fisheye190_1024x1024.txt")
    rays = np.asarray(camera.unproject(image_grid(camera, margin=0.01)))
    assert np.degrees(np.arccos(rays[:, 2].min())) > 110
    behind = rays[rays[:, 2] < 0]
    assert len(behind) > 100
    assert np.all(camera.visible(50.0 * behind))


def test_beyond_the_field_of_view_clamps_to_r_max():
    # theta(r) folds at r = (300 / 8e-6)^(1/3) = 334.7 px (36.6 degrees), inside the image: the view ends.
    folding = dict(ss=[-300.0, 0.0, 0.0, -4e-6], center=[480.0, 640.0], affine=[1.0, 0.0, 0.0], width=1280,
                   height=960)
    with pytest.raises(InputError, match="no inverse polynomial"):  # r(theta) is vertical at the fold
        ocamcalib_from_polynomial(**folding)
    camera = ocamcalib_from_polynomial(**folding, invpol=[0.0])
    np.testing.assert_allclose(camera.r_max, (300 / 8e-6) ** (1 / 3), rtol=1e-12)
    angles = np.radians([10.0, 30.0, 45.0, 90.0, 150.0, 180.0])
    points = 100.0 * np.stack([np.sin(angles), 0 * angles, np.cos(angles)], axis=-1)
    points = np.concatenate([points, [[0.0, 0.0, 0.0]]])
    uv = np.asarray(camera.project(points))
    assert np.all(np.isfinite(uv))
    assert np.all(np.isfinite(np.asarray(jax.vmap(jax.jacfwd(camera.project))(points))))
    np.testing.assert_array_equal(camera.visible(points), [True, True, False, False, False, False, False])
    np.testing.assert_allclose(uv[2:6] - [640.0, 480.0], [[camera.r_max, 0.0]] * 4, rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(uv[6], [640.0, 480.0])  # the origin: no direction, the centre
    uv_in = image_grid(camera)[np.linalg.norm(image_grid(camera) - [640.0, 480.0], axis=-1) < 330]
    np.testing.assert_allclose(camera.project(camera.unproject(uv_in)), uv_in, rtol=0, atol=1e-9)


def jacobian_points(camera) -> np.ndarray:
    """Points ``(n, 3)`` to differentiate at: exactly on the axis, next to it, across the image (corners)."""
    uv = np.concatenate([image_grid(camera, columns=5, rows=4), [[camera.width / 3, camera.height / 2]]])
    axis = [[0.0, 0.0, 250.0], [1e-3, -2e-3, 300.0], [1e-9, 0.0, 80.0]]
    return np.concatenate([axis, 200.0 * np.asarray(camera.unproject(uv))])


def test_ocamcalib_jacobian_matches_finite_differences(ocam):
    points = jacobian_points(ocam)
    assert np.any(points[:, 2] < 0) or ocam.theta_max < np.pi / 2  # beyond 90 degrees where the lens sees it
    jacobian = jax.vmap(jax.jacfwd(ocam.project))(points)
    assert_jacobian_close(jacobian, central_differences(jax.jit(ocam.project), points, 1e-3))
    np.testing.assert_allclose(jax.vmap(jax.jacrev(ocam.project))(points), jacobian, rtol=1e-12, atol=1e-12)
    # On the axis the sensor radius per unit distance from it is -a0 / z.
    c, d, e = np.asarray(ocam.affine)
    scale = -float(ocam.ss[0]) / 250.0
    np.testing.assert_allclose(jacobian[0], scale * np.array([[1, e, 0], [d, c, 0]]), rtol=1e-12, atol=1e-15)


def test_ocamcalib_jacobian_in_the_camera_parameters(ocam):
    """Through the final Newton step the derivatives in ss, center and affine are the implicit function's."""
    points = jacobian_points(ocam)
    for name in ("ss", "center", "affine"):
        value = np.asarray(getattr(ocam, name))
        steps = np.full(value.shape, 1e-6)
        if name == "ss":  # steps of equal effect: each term changes f(r_max) by 1e-7 |a0|
            steps = 1e-7 * abs(value[0]) / float(ocam.r_max) ** np.arange(len(value))

        @jax.jit
        def project(parameter, name=name):
            return dataclasses.replace(ocam, **{name: parameter}).project(points)

        columns = [(project(value + shift) - project(value - shift)) / (2 * step)
                   for step, shift in zip(steps, np.diag(steps), strict=True)]
        assert_jacobian_close(jax.jacfwd(project)(value), np.stack(columns, axis=-1), rtol=2e-6)


def test_ocamcalib_unproject_jacobian(ocam):
    centre = np.asarray(ocam.center)[::-1]
    uv = np.concatenate([image_grid(ocam, columns=5, rows=4), [centre, centre + [3.0, -2.0]]])
    jacobian = jax.vmap(jax.jacfwd(ocam.unproject))(uv)
    assert_jacobian_close(jacobian, central_differences(jax.jit(ocam.unproject), uv, 1e-4))


# ------------------------------------------------------------------------------------------------------------
# OCamCalib files.


def test_reading_the_conformance_file(real_ocam):
    np.testing.assert_array_equal(real_ocam.ss, [-298.3543, 0.0, 1.163316e-03, -3.743674e-07, 1.670895e-09])
    assert real_ocam.invpol.shape == (13,) and float(real_ocam.invpol[0]) == 469.161579
    np.testing.assert_array_equal(real_ocam.center, [479.690655, 647.054982])
    np.testing.assert_array_equal(real_ocam.affine, [1.000460, 0.000068, -0.000213])
    assert (real_ocam.width, real_ocam.height, real_ocam.use_invpol) == (1280, 960, False)


def test_writing_reproduces_the_file(ocam, tmp_path):
    write_ocamcalib(ocam, tmp_path / "calib_results.txt")
    again = read_ocamcalib(tmp_path / "calib_results.txt")
    for name in ("ss", "invpol", "center", "affine", "lut_theta", "lut_r"):
        np.testing.assert_array_equal(getattr(again, name), getattr(ocam, name))
    assert (again.width, again.height) == (ocam.width, ocam.height)
    lines = (tmp_path / "calib_results.txt").read_text().splitlines()
    comments = [line for line in lines if line.startswith("#")]
    assert len(comments) == 5 and "DIRECT" in comments[0] and '"height" and "width"' in comments[4]


def test_fixture_files_are_written_by_write_ocamcalib(tmp_path):
    for path in sorted(FIXTURES.glob("*.txt")):
        write_ocamcalib(read_ocamcalib(path), tmp_path / path.name)
        assert (tmp_path / path.name).read_text() == path.read_text()


GOOD_FILE = """#polynomial coefficients for the DIRECT mapping function (ocam_model.ss in MATLAB).

5 -2.983543e+02 0.000000e+00 1.163316e-03 -3.743674e-07 1.670895e-09

#polynomial coefficients for the inverse mapping function (ocam_model.invpol in MATLAB).

4 469.161579 305.730341 26.055022 37.952766

#center: "row" and "column", starting from 0 (C convention)

479.690655 647.054982

#affine parameters "c", "d", "e"

1.000460 0.000068 -0.000213

#image size: "height" and "width"

960 1280
"""

MALFORMED_FILES = {
    "missing image size": (GOOD_FILE.replace("960 1280", ""), "no line of numbers after the image size block"),
    "missing center": (GOOD_FILE.split("#center")[0], "missing block"),
    "ss count mismatch": (GOOD_FILE.replace("5 -2.983543e+02", "6 -2.983543e+02"), "count says 6"),
    "invpol count mismatch": (GOOD_FILE.replace("4 469.161579", "3 469.161579"), "count says 3"),
    "non-finite": (GOOD_FILE.replace("479.690655", "nan"), "non-finite"),
    "not a number": (GOOD_FILE.replace("1.000460", "1,000460"), "not a number"),
    "a0 not negative": (GOOD_FILE.replace("-2.983543e+02", "2.983543e+02"), "a0"),
    "non-positive size": (GOOD_FILE.replace("960 1280", "0 1280"), "positive integer"),
    "fractional size": (GOOD_FILE.replace("960 1280", "960.5 1280"), "not an integer"),
    "singular affine": (GOOD_FILE.replace("1.000460 0.000068 -0.000213", "1 1 1"), "determinant"),
    "not monotone": (GOOD_FILE.replace("1.163316e-03 -3.743674e-07", "0 -1e-4"), "not monotone"),
    "extra data": (GOOD_FILE + "\n1 2 3\n", "unexpected data"),
}


def test_a_good_file_reads(tmp_path):
    (tmp_path / "calib_results.txt").write_text(GOOD_FILE)
    assert read_ocamcalib(tmp_path / "calib_results.txt").invpol.shape == (4,)
    (tmp_path / "with_bom.txt").write_bytes(b"\xef\xbb\xbf" + GOOD_FILE.encode())  # (as some editors save it)
    assert read_ocamcalib(tmp_path / "with_bom.txt").invpol.shape == (4,)


@pytest.mark.parametrize("block, numbers", [("ss", "5 -2.983543e+02"), ("invpol", "4 469.161579"),
                                            ("center", "479.690655 647.054982"),
                                            ("affine", "1.000460 0.000068 -0.000213")])
def test_a_missing_block_is_named_by_its_comment(tmp_path, block, numbers):
    """A block's line of numbers left out: the error names that block and its comment's line, not the next
    block (whose numbers would otherwise be read in its place)."""
    lines = [line for line in GOOD_FILE.splitlines() if not line.startswith(numbers)]
    (tmp_path / "calib_results.txt").write_text("\n".join(lines))
    comment = next(number for number, line in enumerate(lines, start=1)
                   if line.startswith("#") and _OCAM_HEADING[block] in line.lower())
    with pytest.raises(InputError, match=f"line {comment}: no line of numbers after the {block} block") as error:
        read_ocamcalib(tmp_path / "calib_results.txt")
    assert error.value.key == block


_OCAM_HEADING = {"ss": "direct", "invpol": "inverse", "center": "center", "affine": "affine"}


@pytest.mark.parametrize("case", MALFORMED_FILES)
def test_reading_refuses_a_malformed_file(tmp_path, case):
    text, reason = MALFORMED_FILES[case]
    path = tmp_path / "calib_results.txt"
    path.write_text(text)
    with pytest.raises(InputError, match=reason) as error:
        read_ocamcalib(path)
    assert error.value.file == str(path) and str(path) in str(error.value)


def test_reading_refuses_a_missing_file(tmp_path):
    with pytest.raises(InputError, match="cannot read") as error:
        read_ocamcalib(tmp_path / "nowhere.txt")
    assert error.value.file == str(tmp_path / "nowhere.txt")


# ------------------------------------------------------------------------------------------------------------
# OpenCV models.


def random_points(rng, count: int, max_angle_deg: float) -> np.ndarray:
    """``(count, 3)`` points at 50..2000 mm within ``max_angle_deg`` of the optical axis."""
    theta = np.radians(max_angle_deg) * np.sqrt(rng.uniform(0, 1, count))
    phi = rng.uniform(0, 2 * np.pi, count)
    directions = np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], axis=-1)
    return rng.uniform(50, 2000, (count, 1)) * directions


@pytest.mark.parametrize("dist", [PINHOLE["dist"], PINHOLE["dist"][:4], []], ids=["five", "four", "none"])
def test_pinhole_is_cv2_project_points(dist):
    camera = pinhole_from_opencv(PINHOLE["K"], dist, PINHOLE["width"], PINHOLE["height"])
    points = random_points(np.random.default_rng(1), 500, 40.0)
    expected = cv2.projectPoints(points, np.zeros(3), np.zeros(3), np.array(PINHOLE["K"]), np.array(dist))[0]
    np.testing.assert_allclose(camera.project(points), expected[:, 0], rtol=0, atol=1e-6)


def test_pinhole_skew():
    K = np.array(PINHOLE["K"])
    skewed = pinhole_from_opencv(K + [[0, 3.0, 0], [0, 0, 0], [0, 0, 0]], PINHOLE["dist"], 1280, 720)
    points = random_points(np.random.default_rng(2), 100, 40.0)
    u, v = cv2.projectPoints(points, np.zeros(3), np.zeros(3), K, np.array(PINHOLE["dist"]))[0][:, 0].T
    np.testing.assert_allclose(skewed.project(points), np.stack([u + 3.0 * (v - K[1, 2]) / K[1, 1], v], -1),
                               rtol=0, atol=1e-6)
    uv = image_grid(skewed, columns=21, rows=15)
    np.testing.assert_allclose(skewed.project(skewed.unproject(uv)), uv, rtol=0, atol=1e-9)


def test_pinhole_round_trip_and_visibility():
    camera = pinhole_from_opencv(**PINHOLE)
    uv = image_grid(camera, margin=0.01)
    rays = camera.unproject(uv)
    np.testing.assert_allclose(np.linalg.norm(rays, axis=-1), 1.0, rtol=1e-15)
    np.testing.assert_allclose(camera.project(rays), uv, rtol=0, atol=1e-9)
    assert np.all(camera.visible(3.0 * rays))
    behind = np.array([[0.1, 0.2, -1.0], [0.1, 0.2, 0.0], [0.0, 0.0, -1.0], [0.0, 0.0, 0.0]])
    assert not np.any(camera.visible(behind))
    assert np.all(np.isfinite(camera.project(behind)))
    assert np.all(np.isfinite(jax.vmap(jax.jacfwd(camera.project))(behind)))
    # The radial map folds at r ~ 1.84 (61 degrees): beyond, nothing is visible, though it lands in the image.
    folded = np.array([[2.5, 0.0, 1.0]])
    assert camera.in_image(camera.project(folded))[0] and not camera.visible(folded)[0]


def test_pinhole_jacobians():
    camera = pinhole_from_opencv(**PINHOLE)
    points = np.concatenate([[[0.0, 0.0, 500.0]], random_points(np.random.default_rng(3), 20, 40.0)])
    jacobian = jax.vmap(jax.jacfwd(camera.project))(points)
    assert_jacobian_close(jacobian, central_differences(jax.jit(camera.project), points, 1e-3))
    uv = image_grid(camera, columns=5, rows=4)
    jacobian = jax.vmap(jax.jacfwd(camera.unproject))(uv)
    assert_jacobian_close(jacobian, central_differences(jax.jit(camera.unproject), uv, 1e-4))


def test_kannala_brandt_is_cv2_fisheye():
    K = np.array(KANNALA_BRANDT["K"]) + [[0, 0.9, 0], [0, 0, 0], [0, 0, 0]]
    camera = kannala_brandt_from_opencv(K, KANNALA_BRANDT["D"], 1280, 960)
    points = random_points(np.random.default_rng(4), 500, 85.0)
    K_cv2, D = np.array(KANNALA_BRANDT["K"]), np.array(KANNALA_BRANDT["D"])  # cv2 takes the skew as alpha
    zero = np.zeros(3)
    expected = cv2.fisheye.projectPoints(points[None], zero, zero, K_cv2, D, alpha=0.9 / K[0, 0])[0][0]
    np.testing.assert_allclose(camera.project(points), expected, rtol=0, atol=1e-6)


def test_kannala_brandt_round_trip_beyond_90_degrees():
    camera = kannala_brandt_from_opencv(**KANNALA_BRANDT)
    uv = np.concatenate([image_grid(camera, margin=0.01), [[642.3, 481.7]]])
    rays = camera.unproject(uv)
    assert float(jnp.min(rays[:, 2])) < -0.3  # the corners are about 110 degrees off the axis
    np.testing.assert_allclose(np.linalg.norm(rays, axis=-1), 1.0, rtol=1e-15)
    np.testing.assert_allclose(camera.project(rays), uv, rtol=0, atol=1e-9)
    assert np.all(camera.visible(7.0 * rays))
    assert not np.any(camera.visible(np.array([[0.0, 0.0, -1.0], [0.0, 0.0, 0.0]])))


def test_kannala_brandt_jacobians():
    camera = kannala_brandt_from_opencv(**KANNALA_BRANDT)
    points = np.concatenate([[[0.0, 0.0, 400.0], [1e-3, 2e-3, 300.0], [100.0, 50.0, -60.0]],
                             random_points(np.random.default_rng(5), 20, 100.0)])
    jacobian = jax.vmap(jax.jacfwd(camera.project))(points)
    assert_jacobian_close(jacobian, central_differences(jax.jit(camera.project), points, 1e-3))
    on_axis = [[380.1 / 400, 0, 0], [0, 379.6 / 400, 0]]  # K / z
    np.testing.assert_allclose(jacobian[0], on_axis, rtol=1e-14, atol=1e-15)
    np.testing.assert_allclose(jax.vmap(jax.jacrev(camera.project))(points), jacobian, rtol=1e-12, atol=1e-12)
    uv = np.concatenate([image_grid(camera, columns=5, rows=4), [[642.3, 481.7]]])
    jacobian = jax.vmap(jax.jacfwd(camera.unproject))(uv)
    assert_jacobian_close(jacobian, central_differences(jax.jit(camera.unproject), uv, 1e-4))


# ------------------------------------------------------------------------------------------------------------
# All models: pytrees, batching, compilation.


def all_cameras():
    return {"ocamcalib": read_ocamcalib(FIXTURES / "fisheye160_1280x960.txt"),
            "pinhole": pinhole_from_opencv(**PINHOLE),
            "kannala_brandt": kannala_brandt_from_opencv(**KANNALA_BRANDT)}


def another_camera(camera):
    """A camera of the same kind and shapes with other parameter values."""
    if isinstance(camera, OCamCalib):
        return dataclasses.replace(camera, center=camera.center + 1.5, ss=camera.ss * 1.01)
    if isinstance(camera, Pinhole):
        return dataclasses.replace(camera, K=camera.K * 1.01, dist=camera.dist * 0.9)
    return dataclasses.replace(camera, K=camera.K * 1.01, D=camera.D * 1.1)


@pytest.mark.parametrize("kind", ["ocamcalib", "pinhole", "kannala_brandt"])
def test_project_compiles_once_per_kind_and_shape(kind):
    camera = all_cameras()[kind]
    assert camera.model == kind
    traces = []

    def project(camera, points):
        traces.append(camera.model)  # runs only while tracing
        return camera.project(points)

    jitted = jax.jit(project)
    rng = np.random.default_rng(6)
    first, second = random_points(rng, 10, 60.0), random_points(rng, 10, 60.0)
    outputs = [jitted(camera, first), jitted(camera, second), jitted(another_camera(camera), first)]
    assert len(traces) == 1
    np.testing.assert_allclose(outputs[1], camera.project(second), rtol=0, atol=1e-9)
    np.testing.assert_allclose(outputs[2], another_camera(camera).project(first), rtol=0, atol=1e-9)
    assert not np.allclose(outputs[2], outputs[0])


@pytest.mark.parametrize("kind", ["ocamcalib", "pinhole", "kannala_brandt"])
def test_batch_dimensions_and_vmap_over_cameras(kind):
    camera = all_cameras()[kind]
    points = random_points(np.random.default_rng(7), 24, 60.0)
    uv = np.asarray(camera.project(points))
    np.testing.assert_allclose(camera.project(points.reshape(2, 3, 4, 3)), uv.reshape(2, 3, 4, 2), atol=1e-12)
    np.testing.assert_allclose(camera.project(points[5]), uv[5], atol=1e-12)
    rays = np.asarray(camera.unproject(uv))
    np.testing.assert_allclose(camera.unproject(uv.reshape(4, 6, 2)), rays.reshape(4, 6, 3), atol=1e-15)
    assert camera.visible(points.reshape(6, 4, 3)).shape == (6, 4)
    assert camera.in_image(uv.reshape(6, 4, 2)).shape == (6, 4)
    cameras = jax.tree.map(lambda *leaves: jnp.stack(leaves), camera, another_camera(camera))
    both = jax.vmap(lambda camera: camera.project(points))(cameras)
    np.testing.assert_allclose(both[1], another_camera(camera).project(points), rtol=0, atol=1e-9)
    data_fields = {"ocamcalib": 6, "pinhole": 2, "kannala_brandt": 2}[kind]
    assert len(jax.tree.leaves(camera)) == data_fields  # width, height, use_invpol are static


def test_in_image_bounds():
    camera = pinhole_from_opencv(**PINHOLE)
    uv = np.array([[-0.5, -0.5], [1279.5, 719.5], [-0.51, 0.0], [0.0, 719.51], [640.0, 360.0]])
    np.testing.assert_array_equal(camera.in_image(uv), [True, True, False, False, True])


# ------------------------------------------------------------------------------------------------------------
# load_camera and camera_to_dict.


def test_load_camera_from_objects_and_files(tmp_path):
    pinhole = load_camera({"model": "pinhole", **PINHOLE})
    assert isinstance(pinhole, Pinhole) and pinhole.dist.shape == (14,)  # (OpenCV's whole vector, 0 beyond k3)
    assert isinstance(load_camera({"model": "kannala_brandt", **KANNALA_BRANDT}), KannalaBrandt)
    by_object = load_camera({"model": "ocamcalib", "file": "skewed_800x600.txt"}, base_dir=FIXTURES)
    by_path = load_camera(FIXTURES / "skewed_800x600.txt")
    assert isinstance(by_object, OCamCalib) and (by_object.width, by_object.height) == (800, 600)
    np.testing.assert_array_equal(by_object.ss, by_path.ss)
    shutil.copy(FIXTURES / "skewed_800x600.txt", tmp_path / "camera.txt")
    (tmp_path / "camera.json").write_text(json.dumps({"model": "ocamcalib", "file": "camera.txt"}))
    dataset = {"format": "softshape-dataset/1", "camera": {"model": "pinhole", **PINHOLE}}
    (tmp_path / "dataset.json").write_text(json.dumps(dataset))
    np.testing.assert_array_equal(load_camera(tmp_path / "camera.json").ss, by_path.ss)
    np.testing.assert_array_equal(load_camera("camera.json", base_dir=tmp_path).ss, by_path.ss)
    np.testing.assert_array_equal(load_camera(str(tmp_path / "dataset.json")).K, pinhole.K)


@pytest.mark.parametrize("kind", ["ocamcalib", "pinhole", "kannala_brandt"])
def test_camera_to_dict_round_trip(kind, tmp_path):
    camera = all_cameras()[kind]
    spec = camera_to_dict(camera, file="camera.txt")
    assert spec["model"] == kind
    json.dumps(spec)
    if kind == "ocamcalib":
        assert spec == {"model": "ocamcalib", "file": "camera.txt"}
        write_ocamcalib(camera, tmp_path / "camera.txt")
    again = load_camera(spec, base_dir=tmp_path)
    for original, loaded in zip(jax.tree.leaves(camera), jax.tree.leaves(again), strict=True):
        np.testing.assert_array_equal(loaded, original)
    assert jax.tree.structure(again) == jax.tree.structure(camera)


def refusal(spec, key, match, **kwargs):
    with pytest.raises(InputError, match=match) as error:
        load_camera(spec, **kwargs)
    assert error.value.key == key
    return error.value


def test_load_camera_refuses_an_unknown_model():
    refusal({"model": "orthographic"}, "camera.model", "unknown camera model")
    refusal({"K": PINHOLE["K"]}, "camera.model", "unknown camera model")


def test_load_camera_refuses_a_missing_camera_file(tmp_path):
    refusal({"model": "ocamcalib", "file": "absent.txt"}, "camera.file", "does not exist", base_dir=tmp_path)
    refusal({"model": "ocamcalib"}, "camera.file", "missing")
    dataset = {"camera": {"model": "ocamcalib", "file": "absent.txt"}}
    (tmp_path / "dataset.json").write_text(json.dumps(dataset))
    error = refusal(tmp_path / "dataset.json", "camera.file", "does not exist")
    assert error.file == str(tmp_path / "dataset.json")
    with pytest.raises(InputError, match="no such camera file"):
        load_camera(tmp_path / "absent_calib_results.txt")


NOT_3X3 = [[[1.0, 0.0], [0.0, 1.0]], [[900, 0, 640], [0, 900, 360]], "K", [[1, 2, 3], [4, 5]], 900.0]


@pytest.mark.parametrize("K", NOT_3X3)
def test_load_camera_refuses_K_not_3x3(K):
    refusal({"model": "pinhole", **PINHOLE, "K": K}, "camera.K", "3x3")


def test_load_camera_refuses_K_not_finite():
    refusal({"model": "kannala_brandt", **KANNALA_BRANDT, "K": [[np.nan, 0, 640], [0, 900, 360], [0, 0, 1]]},
            "camera.K", "non-finite")
    not_a_camera_matrix = [[900, 0, 640], [0, 900, 360], [0, 1, 1]]
    refusal({"model": "pinhole", **PINHOLE, "K": not_a_camera_matrix}, "camera.K", r"\[0, 0, 1\]")


@pytest.mark.parametrize("fx, fy", [(0.0, 900.0), (-900.0, 900.0), (900.0, -1.0)])
def test_load_camera_refuses_non_positive_focal_lengths(fx, fy):
    K = [[fx, 0, 640], [0, fy, 360], [0, 0, 1]]
    refusal({"model": "pinhole", **PINHOLE, "K": K}, "camera.K", "positive")


BAD_DIST = [[0.1], [0.1, 0.2, 0.3], [0.1] * 6, [[0.1] * 5], ["0.1"] * 5, [0, np.inf, 0, 0], None]


@pytest.mark.parametrize("dist", BAD_DIST)
def test_load_camera_refuses_a_bad_dist(dist):
    refusal({"model": "pinhole", **PINHOLE, "dist": dist}, "camera.dist", "k1 k2 p1 p2|non-finite")


def test_load_camera_refuses_a_missing_dist():
    refusal({"model": "pinhole", "K": PINHOLE["K"], "width": 1280, "height": 720}, "camera.dist", r"use \[\]")


@pytest.mark.parametrize("D", [[], [0.1, 0.2, 0.3], [0.1] * 5, None])
def test_load_camera_refuses_D_not_length_4(D):
    refusal({"model": "kannala_brandt", **KANNALA_BRANDT, "D": D}, "camera.D", "k1 k2 k3 k4")


@pytest.mark.parametrize("key", ["width", "height"])
@pytest.mark.parametrize("value", [0, -640, 640.0, "640", True, None])
def test_load_camera_refuses_a_size_not_a_positive_integer(key, value):
    refusal({"model": "pinhole", **PINHOLE, key: value}, f"camera.{key}", "positive integer")


def test_load_camera_refuses_what_is_not_a_camera(tmp_path):
    refusal(42, "camera", "expected a camera object or a path")
    (tmp_path / "camera.json").write_text("[1, 2]")
    error = refusal(tmp_path / "camera.json", "camera", "expected a camera object")
    assert error.file == str(tmp_path / "camera.json")
    (tmp_path / "broken.json").write_text("{")
    with pytest.raises(InputError, match="cannot read the JSON") as error:
        load_camera(tmp_path / "broken.json")
    assert error.value.file == str(tmp_path / "broken.json")
