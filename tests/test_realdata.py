"""Real pixels: one MoSS-Real frame (a tendon-driven arm with a shape-sensing fibre as ground truth)."""

import json

import numpy as np
import pytest
from shared_data import SHARED, absent

import softshape_jax as ss

SAMPLE = SHARED / "realdata" / "moss_sample"


@pytest.mark.skipif(not SAMPLE.is_dir(), reason=absent(SAMPLE))
def test_moss_frame_is_reconstructed_close_to_the_fibre():
    dataset = ss.load_dataset(SAMPLE)
    truth = json.loads((SAMPLE / "truth.json").read_text())
    s = np.clip(np.asarray(truth["backbone_s_mm"]), 0.0, dataset.arm.length_mm)
    fibre = np.asarray(truth["backbone_mm"])
    result = ss.reconstruct(dataset, "poly2")
    assert result.status_names == ["converged"] and float(result.rms_px[0]) < 1.5
    error = np.linalg.norm(np.asarray(result.poses(s))[0, :, :3, 3] - fibre, axis=1)
    # The truth's own pose is good to ~5 mm mid-arm and 2-3 mm at the tip (SOURCE.md); measured 0.8 / 2.1 mm.
    assert error.mean() < 3.0 and error[-1] < 6.0, (error.mean(), error[-1])
