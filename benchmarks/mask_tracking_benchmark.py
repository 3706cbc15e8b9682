"""Tracking from masks alone against the batch reconstruction of the same masks, on a renderer this package did not
write.

The independent renderer of the tests (``tests/tube_rig.py``: closed-form arcs, ``cv2.projectPoints``, its own
rasterisers) draws one smooth motion (``tube_motion``: key shapes of 30-270 degrees of bend, interpolated) of its
190 mm three-section tube in two distorted 2500 x 2500 pinhole cameras, as 40 px strokes along the centre line and
as ray-cast silhouettes (flat tip). Each set is fitted with ``pwc:75,130`` frame by frame by
:func:`~softshape_jax.reconstruction.reconstruct` and tracked by a :class:`~softshape_jax.reconstruction.Tracker`
(each step given the frame's masks), in both cameras and in the first alone: strokes by ``cost="centreline"``,
silhouettes by ``cost="contour"``. Per set and run: frames reported (converged), their mean and largest tip error,
how many lie within three standard deviations (the largest axis of the reported tip covariance), and for the
tracker the median and largest step (centre lines and outlines found from the masks, solve, judgement). Writes
``OUT/mask_tracking.md`` and ``OUT/mask_tracking.json``.

    python benchmarks/mask_tracking_benchmark.py --out bench-mask-tracking
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import cv2
import numpy as np
from tqdm.auto import tqdm

from softshape_jax.io import load_dataset
from softshape_jax.reconstruction import Tracker, reconstruct

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
import tube_rig  # noqa: E402  (the independent renderer lives beside the tests that use it)
from independent_masks_benchmark import reported_scores  # noqa: E402  (beside this file)

BASIS = "pwc:75,130"
SETS = {"strokes": ("centreline", "centreline"), "silhouettes": ("silhouette", "contour")}
"""Set -> (the renderer's kind of mask, the cost that fits it)."""


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", required=True, help="folder for the datasets and the report")
    parser.add_argument("--count", type=int, default=24)
    parser.add_argument("--seed", type=int, default=11)
    args = parser.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    report = {"count": args.count, "seed": args.seed, "basis": BASIS, "runs": {}}
    runs = [(name, views) for name in SETS for views in (2, 1)]
    for name, views in tqdm(runs, desc="sets"):
        kind, cost = SETS[name]
        folder = tube_rig.write_tube_dataset(out / f"{name}_{views}", args.count, kind=kind, seed=args.seed,
                                             views=views, cap="flat", motion=True)
        dataset = load_dataset(folder)
        truth = np.array([frame["tip_mm"] for frame in json.loads((folder / "truth.json").read_text())["frames"]])
        batch = reconstruct(dataset, BASIS, cost=cost)
        built = time.perf_counter()
        tracker = Tracker(dataset, BASIS, cost=cost)
        built = time.perf_counter() - built
        tips, covariances, reported, steps, recovered = [], [], [], [], 0
        for k in range(dataset.num_frames):
            masks = [cv2.imread(str(view.masks[k]), cv2.IMREAD_GRAYSCALE) for view in dataset.views]
            started = time.perf_counter()
            estimate = tracker.step(masks=masks if views > 1 else masks[0])
            steps.append(time.perf_counter() - started)
            tips.append(np.asarray(estimate.tip_pose)[:3, 3])
            covariances.append(np.asarray(estimate.tip_covariance))
            reported.append(estimate.converged)
            recovered += estimate.recovered
        batch_scores = reported_scores(np.asarray(batch.tip_pose)[:, :3, 3], np.asarray(batch.tip_covariance),
                               np.asarray(batch.converged), truth)
        tracked = reported_scores(np.array(tips), np.array(covariances), np.array(reported), truth)
        tracked.update(median_step_ms=float(np.median(steps[1:]) * 1e3), max_step_ms=float(np.max(steps[1:]) * 1e3),
                       recovered=int(recovered), build_s=built)
        report["runs"][f"{name}, {views} camera{'s' * (views > 1)}"] = {"cost": cost, "reconstruct": batch_scores,
                                                                       "track": tracked}
    (out / "mask_tracking.json").write_text(json.dumps(report, indent=1))
    mm = lambda x: "-" if x is None else f"{x:.2f}"  # noqa: E731
    lines = ["| masks | cost | run | reported | mean / max tip error (mm) | within 3 sigma | step median / max (ms) "
             "| recovered |", "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for name, row in report["runs"].items():
        for run in ("reconstruct", "track"):
            r = row[run]
            timing = f"{r['median_step_ms']:.0f} / {r['max_step_ms']:.0f}" if run == "track" else ""
            lines.append(f"| {name} | `{row['cost']}` | {run} | {r['reported']}/{r['frames']} | {mm(r['mean_mm'])} / "
                         f"{mm(r['max_mm'])} | {r['within_3_sigma']} | {timing} | {r.get('recovered', '')} |")
    (out / "mask_tracking.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
