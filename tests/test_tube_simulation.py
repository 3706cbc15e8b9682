"""The package's concentric-tube simulator (``simulate_tubes``) against the independent tube renderer of the tests
(``tube_rig``: closed-form arcs, ``cv2.projectPoints``, ray-cast masks), and the mask reconstruction on its sets."""

import json

import cv2
import numpy as np
import pytest
import tube_rig

from softshape_jax import InputError, load_dataset, reconstruct
from softshape_jax.simulation import TubesConfig, simulate_tubes, tube_backbone, tube_cameras


@pytest.fixture(scope="module")
def tube_sets(tmp_path_factory):
    root = tmp_path_factory.mktemp("tubes")
    return {kind: simulate_tubes(root / kind, TubesConfig(frames=8, masks=kind, seed=3))
            for kind in ("silhouette", "centreline")}


def test_the_backbone_is_the_closed_form_arcs():
    rng = np.random.default_rng(0)
    kappas = np.column_stack([np.zeros(3), rng.normal(0.0, 0.02, (3, 2))])
    base = tube_rig.look_at(np.array([10.0, 200.0, -40.0]), np.array([90.0, 0.0, 0.0]), np.array([0.0, 0.0, 1.0]))
    s = np.linspace(0.0, 190.0, 381)
    np.testing.assert_allclose(tube_backbone(kappas, (75.0, 130.0, 190.0), s, base), tube_rig.backbone(kappas, s, base),
                               atol=1e-9)


def test_the_silhouette_matches_an_independent_ray_caster(tube_sets):
    """The masks (filled quadrilaterals between cross-sections, a flat end face) against ``tube_rig``'s ray-cast
    tube with a flat tip, for the same shape, camera and pose: nearly every pixel agrees, and the outlines lie
    within a pixel of each other."""
    folder = tube_sets["silhouette"]
    truth = json.loads((folder / "truth.json").read_text())
    camera, poses = tube_cameras(TubesConfig())
    K, dist = np.asarray(camera.K), np.asarray(camera.dist)
    s = tube_rig.dense_s(0.25)
    for frame in truth["frames"][:4]:
        for v, pose in enumerate(poses):
            ours = cv2.imread(str(folder / "masks" / f"{frame['id']}_cam{v}.png"), cv2.IMREAD_GRAYSCALE) > 0
            theirs = tube_rig.silhouette_mask(tube_rig.backbone(np.asarray(frame["kappas"]), s, pose), s, K, dist,
                                              (camera.width, camera.height), cap="flat") > 0
            union = np.sum(ours | theirs)
            assert np.sum(ours & theirs) / union > 0.93, (frame["id"], v)
            edge = {name: cv2.Canny(mask.astype(np.uint8) * 255, 100, 200) > 0
                    for name, mask in (("ours", ours), ("theirs", theirs))}
            to_theirs = cv2.distanceTransform((~edge["theirs"]).astype(np.uint8), cv2.DIST_L2, 5)
            assert np.percentile(to_theirs[edge["ours"]], 95) <= 1.0, (frame["id"], v)


def test_the_dataset_and_truth_follow_the_contract(tube_sets):
    dataset = load_dataset(tube_sets["centreline"])
    truth = json.loads((tube_sets["centreline"] / "truth.json").read_text())
    assert dataset.num_frames == 8 and [view.id for view in dataset.views] == ["cam0", "cam1"]
    assert dataset.arm.radius_mm[0] == (0.0, 1.5) and dataset.arm.length_mm == 190.0
    assert [frame["shape"] for frame in truth["frames"][:4]] == ["C", "J", "S", "3D"]
    assert all(30.0 <= frame["bend_deg"] <= 270.0 for frame in truth["frames"])
    mask = cv2.imread(str(tube_sets["centreline"] / "masks" / "f000_cam0.png"), cv2.IMREAD_GRAYSCALE)
    widths = cv2.distanceTransform((mask > 0).astype(np.uint8), cv2.DIST_L2, 5).max() * 2
    assert 38 <= widths <= 43  # the 40 px stroke, not the tube's few pixels


def test_a_rig_that_cannot_hold_the_shapes_is_refused(tmp_path):
    with pytest.raises(InputError, match="px inside its border"):
        simulate_tubes(tmp_path / "wide", TubesConfig(frames=1, masks="centreline", line_width_px=2400))
    assert not (tmp_path / "wide").exists()
    with pytest.raises(InputError, match="masks"):
        TubesConfig(masks="edges")


@pytest.mark.slow
@pytest.mark.parametrize("kind, cost", [("silhouette", "contour"), ("centreline", "centreline")])
def test_two_views_reconstruct_the_simulated_tubes(tube_sets, kind, cost):
    folder = tube_sets[kind]
    result = reconstruct(load_dataset(folder), "pwc:75,130", cost=cost)
    frames = json.loads((folder / "truth.json").read_text())["frames"]
    s = np.asarray(frames[0]["backbone_s_mm"])
    errors = np.linalg.norm(np.asarray(result.poses(s))[..., :3, 3] - np.array([f["backbone_mm"] for f in frames]),
                            axis=-1)[np.asarray(result.converged)]
    assert len(errors) >= 6
    assert errors.mean() <= 0.5 and errors.max() <= 1.0, (errors.mean(), errors.max())
