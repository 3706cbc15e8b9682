"""The whole-outline cost: the residual against closed forms and finite differences, its place in the solver
(statuses, seeding), and what it buys on rendered images and on the real MoSS mask."""

import dataclasses
import json
import shutil

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import tube_rig
from shared_data import SHARED, absent

from softshape_jax.extraction import extract
from softshape_jax.io import load_dataset
from softshape_jax.model import CONTOUR_POINTS, FrameData, contour_residuals, outline_from_points
from softshape_jax.reconstruction import (
    ReconstructConfig,
    Tracker,
    make_problem,
    objective_residual,
    reconstruct,
    with_extraction,
)
from softshape_jax.reconstruction._trimming import trimmed
from softshape_jax.simulation import truth_tip_poses
from softshape_jax.solve import Status

REALDATA = SHARED / "realdata" / "moss_mask"


def _circle(count: int, radius: float = 50.0, centre=(300.0, 200.0)) -> np.ndarray:
    angle = np.linspace(0.0, 2.0 * np.pi, count, endpoint=False)
    return np.stack([centre[0] + radius * np.cos(angle), centre[1] + radius * np.sin(angle)], axis=1)


def test_contour_residual_is_the_distance_to_the_outline():
    """Against the closed form: the distance to a circle (up to the polyline's chord error); with the offset free,
    the signed distance less its median (the outline's uniform offset: a grown circle leaves points on the true one
    unmoved); none to border parts."""
    rng = np.random.default_rng(3)
    angle, distance = rng.uniform(0.0, 2.0 * np.pi, 200), rng.uniform(40.0, 60.0, 200)
    points = np.array([300.0, 200.0]) + distance[:, None] * np.stack([np.cos(angle), np.sin(angle)], axis=1)
    every = np.ones(200, dtype=bool)  # (200 points to compare, not the model's CONTOUR_POINTS)
    fixed = outline_from_points(_circle(2000), np.zeros(2000, bool), 400, 1.0)._replace(kept=every)
    offsets = np.asarray(contour_residuals(jnp.asarray(points), jnp.ones(200, bool), fixed)).reshape(-1, 2)
    exact = np.abs(np.linalg.norm(points - [300.0, 200.0], axis=1) - 50.0)
    np.testing.assert_allclose(np.linalg.norm(offsets, axis=1), exact, atol=0.02)  # chord sag 50(1-cos(pi/400))
    for radius in (50.0, 52.0):
        outline = outline_from_points(_circle(2000, radius), np.zeros(2000, bool), 400, 1.0, offset_free=True
                                      )._replace(kept=every)
        offsets = np.asarray(contour_residuals(jnp.asarray(points), jnp.ones(200, bool), outline)).reshape(-1, 2)
        signed = np.linalg.norm(points - [300.0, 200.0], axis=1) - radius  # (outwards positive)
        exact = np.abs(signed - np.median(signed))
        np.testing.assert_allclose(np.linalg.norm(offsets, axis=1), exact, atol=0.02)
        on_true = _circle(200, 50.0)  # (the circle before it grew)
        moved = np.asarray(contour_residuals(jnp.asarray(on_true), jnp.ones(200, bool), outline))
        assert np.abs(moved).max() < 0.02
    # The right half of the circle lies on the image border: points nearest it now go to the left half.
    border = _circle(2000)[:, 0] > 300.0
    cut = outline_from_points(_circle(2000), border, 400, 1.0)._replace(kept=every[:41])
    near_and_far = np.vstack([_circle(80)[20:60], [[360.0, 200.0]]])  # (the left half, and a point right)
    far = np.asarray(contour_residuals(jnp.asarray(near_and_far), jnp.ones(41, bool), cut)).reshape(-1, 2)[-1]
    assert np.linalg.norm(far) > 50.0
    # Invisible points and frames without an outline cost nothing.
    assert not np.any(contour_residuals(jnp.asarray(points), jnp.zeros(200, bool), outline))
    empty = outline_from_points(None, None, 400, 1.0)._replace(kept=every)
    assert not np.any(contour_residuals(jnp.asarray(points), jnp.ones(200, bool), empty))


@pytest.fixture(scope="module")
def rendered(simulated_rig):
    """A rendered 9-frame rig, its edges and outlines extracted from the images."""
    folder = simulated_rig(3, 14, images=True)
    dataset = load_dataset(folder)
    from_images = dataclasses.replace(dataset, has_edges=np.zeros(dataset.num_frames, dtype=bool))
    extracted, outlines = with_extraction(from_images, contour=True)
    return folder, extracted, outlines


def test_contour_points_far_off_the_outline_are_trimmed_as_hidden():
    rng = np.random.default_rng(3)
    misfits = np.abs(rng.normal(0.0, 0.5, (3, CONTOUR_POINTS)))
    misfits[0, [0, 1, 2]] = [18.8, 13.0, 9.3]  # the first points behind a mount
    misfits[1] *= 4.0  # a frame fitted 2 px off everywhere: the floor keeps every point
    misfits[2] = np.nan  # a frame with nothing compared (no outline)
    outline = outline_from_points(None, None, 8, 1.0)
    frames = FrameData(np.zeros((3, 2, 2, 2)), np.zeros((3, 2, 2), bool), np.ones((3, 2)),
                       np.tile(np.eye(4), (3, 1, 1)), jax.tree_util.tree_map(lambda x: np.stack([x] * 3), outline))
    frames, changed = trimmed(frames, misfits)
    np.testing.assert_array_equal(changed, [True, False, False])
    np.testing.assert_array_equal(np.flatnonzero(~frames.outline.kept[0]), [0, 1, 2])
    assert frames.outline.kept[1:].all()


def test_contour_jacobian_matches_finite_differences(rendered):
    _, dataset, outlines = rendered
    problem, frames = make_problem(dataset, "poly3", ReconstructConfig(cost="markers+contour"), outlines=outlines)
    frame = jax.tree_util.tree_map(lambda x: jnp.asarray(x[4]), frames)
    a = jnp.asarray(reconstruct(dataset, "poly3").coefficients[4]) + 1e-3
    data = (problem.model, problem.prior, frame)
    exact = np.asarray(jax.jacfwd(objective_residual)(a, data))
    step = 1e-6
    numeric = np.stack([(np.asarray(objective_residual(a + step * e, data))
                         - np.asarray(objective_residual(a - step * e, data))) / (2 * step)
                        for e in np.eye(a.shape[0])], axis=1)
    close = np.isclose(exact, numeric, rtol=1e-5, atol=1e-5 * np.abs(exact).max())
    # Rows whose nearest outline segment switches within the step differ; they are a handful at most.
    assert close.mean() > 0.99, close.mean()
    assert exact.shape[0] == 4 * dataset.num_markers + 2 * (2 * 32 + 7) + a.shape[0]


def test_a_contour_frame_without_an_outline_is_underdetermined(rendered):
    _, dataset, outlines = rendered
    missing = [None] + outlines[1:3]
    result = reconstruct(dataset.observations[:3], "pwc2", arm=dataset.arm, camera=dataset.camera,
                         markers_s_mm=dataset.markers_s_mm, base_pose=dataset.base_pose, cost="contour",
                         outlines=missing)
    assert Status(int(result.status[0])) == Status.UNDERDETERMINED
    assert all(name == "converged" for name in result.status_names[1:])


@pytest.mark.slow
def test_the_outline_improves_the_tip_beyond_the_markers(rendered):
    folder, dataset, outlines = rendered
    truth = truth_tip_poses(folder / "truth.json", dataset.frame_ids)[:, :3, 3]
    results = {cost: reconstruct(dataset, "pwc8", cost=cost, outlines=outlines)
               for cost in ("markers", "markers+contour")}
    # Straight arms hide their distal bands: markers alone leave pwc8's distal pieces to the strain prior there
    # (the Gauss-Newton solver alone took 35-100 steps on those frames, the secant model 17-59), the outline sees
    # them.
    both = results["markers"].converged
    assert results["markers+contour"].converged.all() and both.sum() >= 3
    errors = {cost: np.linalg.norm(np.asarray(result.tip_pose)[both, :3, 3] - truth[both], axis=1).mean()
              for cost, result in results.items()}
    assert errors["markers+contour"] < 0.8 * errors["markers"], errors


@pytest.mark.slow
def test_the_real_frame_from_its_mask_alone():
    if not REALDATA.is_dir():
        pytest.skip(absent(REALDATA))
    dataset = load_dataset(REALDATA)
    tip = np.array(json.loads((REALDATA / "truth.json").read_text())["tip_pose_position_mm"])
    mask_only = dataclasses.replace(dataset, images=(None,) * dataset.num_frames)
    # The mask is the authority on where the arm ends: the image beside it does not move the outline.
    (with_image, _), = extract(dataset, outlines=True).outlines
    (alone, _), = extract(mask_only, outlines=True).outlines
    np.testing.assert_array_equal(with_image, alone)
    result = reconstruct(mask_only, "poly2", cost="contour")  # (the basis of the same frame's marker test)
    # The mount hides the first 16 mm: its 4 contour points, 4-19 px off, are trimmed (the fit's RMS was 3.0 px).
    assert result.status_names == ["converged"] and float(result.rms_px[0]) < 1.0
    # Measured 4.66 mm, with a reported 1-sigma depth uncertainty of 2.7 mm: the silhouette's width is what sets
    # the arm's depth here (pwc2 7.4, pwc3 4.7, cheb2 5.4 mm: other minima of the same flat depth valley).
    assert np.linalg.norm(np.asarray(result.tip_pose)[0, :3, 3] - tip) < 5.0


@pytest.fixture(scope="module")
def thick_arm(tmp_path_factory):
    """The independent renderer's arm as thick for its length as a soft arm (7 mm radius, 190 mm), one view, five
    markers with 0.5 px of noise: ray-cast masks with a flat tip, the same grown by 2 px (a segmentation's bias),
    and with a round tip."""
    root = tmp_path_factory.mktemp("thick")
    options = dict(views=1, radius=7.0, markers_s_mm=(38.0, 76.0, 114.0, 152.0, 190.0), edge_noise_px=0.5, seed=11)
    flat = tube_rig.write_tube_dataset(root / "flat", 16, cap="flat", **options)
    grown = root / "grown"
    shutil.copytree(flat, grown)
    for path in (grown / "masks").glob("*.png"):
        mask = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        cv2.imwrite(str(path), cv2.dilate(mask, np.ones((3, 3), np.uint8), iterations=2))
    return {"flat": flat, "grown": grown, "round": tube_rig.write_tube_dataset(root / "round", 16, cap="round",
                                                                              **options)}


@pytest.mark.slow
@pytest.mark.parametrize("variant", ["flat", "grown", "round"])
def test_the_outline_never_overrides_the_markers(thick_arm, variant):
    """On masks this package did not render, whatever the tip's shape or a 2 px segmentation bias, adding the
    outline to five markers does not worsen ``pwc8``'s tip beyond noise (the mean change over the frames both
    report within two standard errors of the frames' changes), reports as many frames within 5 mm of the truth, and
    no more frames 10 mm off or more (wrong minima: the outline flags those of the markers it does not support)."""
    folder = thick_arm[variant]
    dataset = load_dataset(folder)
    truth = np.array([frame["tip_mm"] for frame in json.loads((folder / "truth.json").read_text())["frames"]])
    results = {cost: reconstruct(dataset, "pwc8", cost=cost) for cost in ("markers", "markers+contour")}
    errors = {cost: np.linalg.norm(np.asarray(r.tip_pose)[:, :3, 3] - truth, axis=1) for cost, r in results.items()}
    both = results["markers"].converged & results["markers+contour"].converged
    assert both.sum() >= 12
    change = errors["markers+contour"][both] - errors["markers"][both]
    assert change.mean() <= 2.0 * change.std(ddof=1) / np.sqrt(change.size), (change, errors)
    good = {cost: int(np.sum(results[cost].converged & (errors[cost] < 5.0))) for cost in results}
    assert good["markers+contour"] >= good["markers"], good
    wrong = {cost: int(np.sum(results[cost].converged & (errors[cost] >= 10.0))) for cost in results}
    assert wrong["markers+contour"] <= wrong["markers"], wrong


@pytest.mark.slow
def test_one_view_of_masks_alone_reports_only_shapes_that_cover_them(thick_arm):
    """One camera, the thick arm's masks alone: the outline objective (model points to the mask's outline) has
    minima that explain part of a mask and run off in depth (measured: 7 of 16 frames reported, every one 16-232 mm
    off). Judged by whether the fit covers the mask's outline, and refitted both ways from the masks' seeds where
    not, every frame reported is within 5 mm of the truth; a tracker of the same masks reports the same way."""
    folder = thick_arm["flat"]
    dataset = load_dataset(folder)
    truth = np.array([frame["tip_mm"] for frame in json.loads((folder / "truth.json").read_text())["frames"]])
    result = reconstruct(dataset, "pwc8", cost="contour")
    errors = np.linalg.norm(np.asarray(result.tip_pose)[:, :3, 3] - truth, axis=1)
    assert result.converged.sum() >= 6 and errors[result.converged].max() < 5.0, (result.status_names, errors)
    assert set(result.status_names) <= {"converged", "outline_unexplained", "high_residual", "max_iterations"}
    tracker = Tracker(dataset, "pwc8", cost="contour")
    tracked = []
    for k in range(4):
        mask = cv2.imread(str(folder / "masks" / f"f{k:03d}_cam0.png"), cv2.IMREAD_GRAYSCALE)
        tracked.append(tracker.step(masks=mask))
    assert any(estimate.converged for estimate in tracked)
    for k, estimate in enumerate(tracked):
        if estimate.converged:
            assert np.linalg.norm(np.asarray(estimate.tip_pose)[:3, 3] - truth[k]) < 5.0, k
    assert Status(int(tracker.step(masks=None).status)) == Status.UNDERDETERMINED


@pytest.mark.slow
def test_markers_and_outlines_in_two_cameras(tmp_path):
    """Two cameras of the independent renderer, five markers each and both masks: markers+contour (every camera's
    outline beside its markers) reports every frame markers alone report, as near the truth, those folded over
    themselves in a view included (that mask's outline follows the outer edge, not the gap between the legs; the
    other camera's outline explains their markers-only fit)."""
    folder = tube_rig.write_tube_dataset(tmp_path / "two", 12, cap="flat", views=2, radius=7.0,
                                         markers_s_mm=(38.0, 76.0, 114.0, 152.0, 190.0), edge_noise_px=0.5, seed=11)
    dataset = load_dataset(folder)
    truth = np.array([frame["tip_mm"] for frame in json.loads((folder / "truth.json").read_text())["frames"]])
    results = {cost: reconstruct(dataset, "pwc8", cost=cost) for cost in ("markers", "markers+contour")}
    errors = {cost: np.linalg.norm(np.asarray(r.tip_pose)[:, :3, 3] - truth, axis=1) for cost, r in results.items()}
    reported = {cost: r.converged & (errors[cost] < 5.0) for cost, r in results.items()}
    lost = reported["markers"] & ~reported["markers+contour"]
    assert reported["markers"].sum() >= 10 and not lost.any(), results["markers+contour"].status_names
    assert not (results["markers+contour"].converged & (errors["markers+contour"] >= 5.0)).any()
    both = reported["markers"] & reported["markers+contour"]
    assert errors["markers+contour"][both].mean() <= errors["markers"][both].mean() + 0.01
