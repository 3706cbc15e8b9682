"""Tracking a recorded video against reconstructing its frames one by one, with and without the temporal filter.

The video is ``softshape simulate DIR --video`` (300 frames, 1280 x 960, 30 fps, the BR2 arm moving smoothly, a
dark stretch and a stretch where the camera turns away). Per basis of ``--bases``:

- ``track``: :func:`softshape_jax.video.track` over the video file, each frame's line written to a JSON Lines file
  (decode, extraction, tracker step, writing: the end-to-end rate and each frame's latency, capture to result);
- ``track --smooth``: the same with the constant-velocity Kalman filter;
- ``batch``: the same decoded frames' edges (extracted once more) reconstructed independently by
  :func:`softshape_jax.reconstruction.reconstruct`.

Reported: frames converged, mean and median tip error against the simulator's truth over the frames all three
report, the jitter (RMS of the tip's second difference over runs of consecutive reported frames, mm), what the
dark and turned-away frames were reported as, and how many frames after each such stretch the tracker needed to
report again. ``--cost markers+contour`` fits each frame's outline beside its markers, in all three. Writes
``OUT/video.md`` and ``OUT/video.json`` (``OUT/video_markers_contour.*`` for that cost).

    python benchmarks/video_benchmark.py --out bench-video [--cost markers+contour]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from softshape_jax.extraction import extract_frame
from softshape_jax.io import load_rig
from softshape_jax.reconstruction import reconstruct
from softshape_jax.simulation import VideoConfig, simulate_video, truth_tip_poses
from softshape_jax.video import FrameSource, tip_jitter_mm, track, tracked_to_file


def _tracked(video: Path, rig, basis: str, cost: str, smooth: bool, lines: Path) -> dict:
    with tqdm(desc=f"{basis} track{' --smooth' * smooth}", unit="frame", leave=False) as bar:
        frames, stats = tracked_to_file(track(video, rig, basis, smooth=smooth, cost=cost), lines,
                                        each=lambda _: bar.update())
    return {"tips": np.array([f.tip_pose[:3, 3] for f in frames]), "converged": np.array([f.converged for f in frames]),
            "status": [f.status for f in frames], "stats": stats}


def _batch(video: Path, rig, basis: str, cost: str) -> dict:
    edges, outlines = [], []
    base_px = np.asarray(rig.camera.project(rig.base_pose[:3, 3]))
    with FrameSource(video) as source:
        for frame in source:
            found = extract_frame(frame.image, None, rig.markers_s_mm, rig.arm, base_px)
            edges.append(np.where(found.found[..., None], found.edges, np.nan))
            outlines.append(None if found.outline is None else (found.outline, found.border))
    result = reconstruct(np.stack(edges), basis, arm=rig.arm, camera=rig.camera, markers_s_mm=rig.markers_s_mm,
                         base_pose=rig.base_pose, cost=cost, outlines=outlines if cost != "markers" else None)
    return {"tips": np.asarray(result.tip_pose)[:, :3, 3], "converged": result.converged,
            "status": result.status_names}


def _back_after(reported: np.ndarray, stretch: list[int]) -> int | None:
    """Frames after the end of ``stretch`` until the first reported one (0: the next frame is reported)."""
    after = np.flatnonzero(reported[stretch[-1] + 1:])
    return int(after[0]) if after.size else None


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", required=True, help="folder for the video and the report")
    parser.add_argument("--bases", default="pwc2,poly3")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--cost", default="markers", choices=["markers", "markers+contour"])
    args = parser.parse_args(argv)
    out = Path(args.out)
    folder = out / "video"
    if not (folder / "video.mp4").exists():
        simulate_video(folder, VideoConfig(seed=args.seed), progress=True)
    rig = load_rig(folder)
    truth_doc = json.loads((folder / "truth.json").read_text())
    ids = [frame["id"] for frame in truth_doc["frames"]]
    truth = truth_tip_poses(folder / "truth.json", ids)[:, :3, 3]
    report = {"seed": args.seed, "frames": len(ids), "cost": args.cost, "bases": {}}
    for basis in args.bases.split(","):
        name = f"{basis}_{args.cost.replace('+', '_')}"
        runs = {"track": _tracked(folder / "video.mp4", rig, basis, args.cost, False, out / f"{name}.jsonl"),
                "track --smooth": _tracked(folder / "video.mp4", rig, basis, args.cost, True,
                                           out / f"{name}_smooth.jsonl"),
                "batch": _batch(folder / "video.mp4", rig, basis, args.cost)}
        every = np.logical_and.reduce([run["converged"] for run in runs.values()])
        rows = {}
        for name, run in runs.items():
            error = np.linalg.norm(run["tips"] - truth, axis=1)
            row = {"converged": int(run["converged"].sum()), "mean_mm": float(error[every].mean()),
                   "median_mm": float(np.median(error[every])),
                   "jitter_mm": tip_jitter_mm(run["tips"], run["converged"]),
                   "dark": sorted(set(run["status"][k] for k in truth_doc["dark_frames"])),
                   "turned_away": sorted(set(run["status"][k] for k in truth_doc["off_view_frames"])),
                   "back_after_dark": _back_after(run["converged"], truth_doc["dark_frames"]),
                   "back_after_turn": _back_after(run["converged"], truth_doc["off_view_frames"])}
            if "stats" in run:
                row.update(frames_per_s=run["stats"].frames_per_s, latency_p50_ms=run["stats"].latency_ms(50),
                           latency_p99_ms=run["stats"].latency_ms(99))
            rows[name] = row
        report["bases"][basis] = {"frames_all_report": int(every.sum()), "runs": rows}
    stem = "video" if args.cost == "markers" else f"video_{args.cost.replace('+', '_')}"
    (out / f"{stem}.json").write_text(json.dumps(report, indent=1))
    lines = ["| basis | run | converged | mean tip (mm) | median (mm) | jitter (mm) | dark frames | turned away "
             "| back after dark / turn (frames) | frames/s | latency p50 / p99 (ms) |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for basis, per_basis in report["bases"].items():
        for name, row in per_basis["runs"].items():
            speed = (f"{row['frames_per_s']:.1f} | {row['latency_p50_ms']:.1f} / {row['latency_p99_ms']:.1f}"
                     if "frames_per_s" in row else "- | -")
            lines.append(f"| `{basis}` | {name} | {row['converged']}/{report['frames']} | {row['mean_mm']:.2f} "
                         f"({per_basis['frames_all_report']}) | {row['median_mm']:.2f} | {row['jitter_mm']:.3f} "
                         f"| {', '.join(row['dark'])} | {', '.join(row['turned_away'])} "
                         f"| {row['back_after_dark']} / {row['back_after_turn']} | {speed} |")
    (out / f"{stem}.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
