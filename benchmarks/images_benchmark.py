"""From pixels to shape on rendered images: extraction accuracy, the outline's gain over markers, and the time an
image takes.

Simulates a ``--grid`` x ``--grid`` BR2 set with images over the full pressure range for each grey-level image
noise in ``--noise``; extracts every frame's marker edges and outline from its image alone; scores the extracted
edges against the simulator's noise-free silhouette points (RMS, share of the visible markers found); reconstructs
with every basis and cost and scores the tips against the truth; times the warm batch fit per frame; and times
image to shape as a control loop meets it: per frame of a sequence (the grid walked back and forth), decoding the
JPEG, extracting from the decoded image, and one warm :class:`~softshape_jax.Tracker` step on the extracted
edges (median and 90th percentile). Writes ``OUT/images.md`` and ``OUT/images.json``.

    python benchmarks/images_benchmark.py --out bench-images
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from softshape_jax.extraction import extract_frame, read_image
from softshape_jax.io import load_dataset
from softshape_jax.model import silhouette
from softshape_jax.reconstruction import Tracker, reconstruct, with_extraction
from softshape_jax.simulation import RigConfig, simulate, truth_tip_poses

COSTS = ("markers", "markers+contour", "contour")


def _extraction_scores(folder: Path, dataset, extracted) -> dict:
    truth = json.loads((folder / "truth.json").read_text())["frames"]
    points = silhouette(jnp.asarray(np.array([f["marker_poses"] for f in truth])), dataset.arm.radius_mm)
    pixels, visible = np.asarray(dataset.camera.project(points)), np.asarray(dataset.camera.visible(points))
    found = extracted.observed
    error = np.linalg.norm(extracted.observations - pixels, axis=-1)[found & visible]
    return {"edge_rms_px": float(np.sqrt(np.mean(error**2))), "edge_max_px": float(error.max()),
            "found_share": float((found & visible).sum() / visible.sum()), "invented": int((found & ~visible).sum())}


def _latency(dataset, truth: np.ndarray, basis: str) -> dict:
    """Per frame of a sequence: decode, extract and track times (ms, median and 90th percentile) and the
    tracker's mean tip error (mm)."""
    grid = int(round(np.sqrt(dataset.num_frames)))
    order = [row * grid + (col if row % 2 == 0 else grid - 1 - col) for row in range(grid) for col in range(grid)]
    base_px = np.asarray(dataset.camera.project(np.asarray(dataset.base_pose)[:3, 3]))
    tracker = Tracker(dataset, basis)
    times, errors = {"decode": [], "extract": [], "track": []}, []
    for lap in range(2):  # the first lap compiles and warms up
        for index in order:
            start = time.perf_counter()
            grey = read_image(dataset.images[index], grey=True)
            decoded = time.perf_counter()
            frame = extract_frame(grey, None, dataset.markers_s_mm, dataset.arm, base_px)
            extracted = time.perf_counter()
            estimate = tracker.step(np.where(frame.found[..., None], frame.edges, np.nan))
            estimate.coefficients.block_until_ready()
            tracked = time.perf_counter()
            if lap:
                for name, took in zip(times, (decoded - start, extracted - decoded, tracked - extracted),
                                      strict=True):
                    times[name].append(1e3 * took)
                errors.append(float(np.linalg.norm(np.asarray(estimate.tip_pose)[:3, 3] - truth[index])))
    whole = np.sum([times["extract"], times["track"]], axis=0)
    return {**{f"{name}_ms_{q}": float(np.percentile(values, p)) for name, values in times.items()
               for q, p in (("median", 50), ("p90", 90))},
            "extract_and_track_ms_median": float(np.median(whole)), "extract_and_track_ms_p90":
            float(np.percentile(whole, 90)), "tracker_tip_mean_mm": float(np.mean(errors)), "basis": basis}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="bench-images", help="folder for the data and tables")
    parser.add_argument("--grid", type=int, default=6, help="pressures per actuator")
    parser.add_argument("--noise", default="3,10", help="comma-separated grey-level image noise")
    parser.add_argument("--bases", default="pwc2,pwc8,poly5", help="comma-separated bases")
    args = parser.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rows, extraction_rows, timing = [], [], {}
    for noise in (float(n) for n in args.noise.split(",")):
        folder = simulate(out / f"rig_noise{noise:g}", RigConfig(grid=args.grid, images=True, image_noise=noise,
                                                                 seed=21), force=True)
        dataset = load_dataset(folder)
        truth = truth_tip_poses(folder / "truth.json", dataset.frame_ids)[:, :3, 3]
        from_images = dataclasses.replace(dataset, has_edges=np.zeros(dataset.num_frames, dtype=bool))
        start = time.perf_counter()
        extracted, outlines = with_extraction(from_images, contour=True)
        extract_s = (time.perf_counter() - start) / dataset.num_frames
        extraction_rows.append({"image_noise": noise, **_extraction_scores(folder, dataset, extracted),
                                "extract_ms_per_frame": 1e3 * extract_s})
        for basis in args.bases.split(","):
            for cost in COSTS:
                result = reconstruct(extracted, basis, cost=cost, outlines=outlines)
                error = np.linalg.norm(np.asarray(result.tip_pose)[:, :3, 3] - truth, axis=1)
                rows.append({"image_noise": noise, "basis": basis, "cost": cost,
                             "tip_mean_mm": float(np.nanmean(error)), "tip_max_mm": float(np.nanmax(error)),
                             "reported": int(np.isfinite(error).sum()), "converged": int(result.converged.sum()),
                             "frames": dataset.num_frames})
                print(rows[-1], flush=True)
        if not timing:  # warm batch fit times of the richest basis, compiled above
            basis = args.bases.split(",")[-1]
            timing = {"basis": basis, "frames": dataset.num_frames}
            for cost in ("markers", "markers+contour"):
                start = time.perf_counter()
                reconstruct(extracted, basis, cost=cost, outlines=outlines)
                timing[f"{cost}_fit_ms_per_frame"] = 1e3 * (time.perf_counter() - start) / dataset.num_frames
            timing["sequence"] = _latency(dataset, truth, basis)
    (out / "images.json").write_text(json.dumps({"extraction": extraction_rows, "fits": rows, "timing": timing},
                                                indent=1))
    lines = ["| image noise | edge RMS (px) | edge max (px) | visible markers found | invented | extract (ms/frame) |",
             "|---|---|---|---|---|---|"]
    lines += [f"| {r['image_noise']:g} | {r['edge_rms_px']:.2f} | {r['edge_max_px']:.2f} | "
              f"{100 * r['found_share']:.1f} % | {r['invented']} | {r['extract_ms_per_frame']:.0f} |"
              for r in extraction_rows]
    lines += ["", "| image noise | basis | " + " | ".join(f"{c} tip (mm)" for c in COSTS) + " |",
              "|---|---|" + "---|" * len(COSTS)]
    for noise in dict.fromkeys(r["image_noise"] for r in rows):
        for basis in args.bases.split(","):
            cells = [next(r for r in rows if r["image_noise"] == noise and r["basis"] == basis and r["cost"] == c)
                     for c in COSTS]
            lines.append(f"| {noise:g} | {basis} | " + " | ".join(
                f"{r['tip_mean_mm']:.2f} ({r['reported']}/{r['frames']})" for r in cells) + " |")
    sequence = timing["sequence"]
    lines += ["", f"Warm batch fit of {timing['frames']} frames, {timing['basis']}: markers "
                  f"{timing['markers_fit_ms_per_frame']:.1f} ms, markers+contour "
                  f"{timing['markers+contour_fit_ms_per_frame']:.1f} ms per frame.", "",
              f"Image to shape per frame of a {timing['frames']}-frame sequence ({sequence['basis']} Tracker, "
              f"tip error {sequence['tracker_tip_mean_mm']:.2f} mm mean), median / 90th percentile:", "",
              "| decode JPEG (ms) | extract (ms) | track (ms) | extract + track (ms) |", "|---|---|---|---|",
              " | ".join(["", *(f"{sequence[f'{n}_ms_median']:.1f} / {sequence[f'{n}_ms_p90']:.1f}"
                              for n in ("decode", "extract", "track", "extract_and_track")), ""]).strip()]
    (out / "images.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
