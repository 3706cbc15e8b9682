"""Two cameras against one: an arm that bends in every direction, seen from opposite sides of its base.

Simulates a ``--grid`` x ``--grid`` two-camera rig (``softshape simulate --cameras 2``: bending pressure x bending
direction, 1 px edge noise), reconstructs every frame with each basis from both views together and from each view
alone, and scores the tips against the truth in the first camera's frame (a single view's tips are moved there
with the true camera placement, so only the reconstruction is compared). Writes ``OUT/cameras.md`` and
``OUT/cameras.json``.

    python benchmarks/cameras_benchmark.py --out bench-cameras
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from softshape_jax.io import load_dataset
from softshape_jax.reconstruction import reconstruct
from softshape_jax.simulation import RigConfig, simulate, truth_tip_poses


def _tip_errors(result, to_first: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Tip position errors (mm, NaN where not reported) of a result whose poses are in a camera ``to_first``
    ``(4, 4)`` maps into the first camera's frame."""
    tips = (to_first @ np.asarray(result.tip_pose))[:, :3, 3]
    return np.where(np.asarray(result.converged), np.linalg.norm(tips - truth[:, :3, 3], axis=1), np.nan)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, required=True, help="output folder")
    parser.add_argument("--grid", type=int, default=8, help="pressures x directions (grid x grid frames)")
    parser.add_argument("--bases", default="pwc2,poly2,poly3,pwc4", help="comma-separated bases")
    parser.add_argument("--noise", type=float, default=1.0, help="edge pixel noise (px)")
    parser.add_argument("--seed", type=int, default=11)
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    folder = simulate(args.out / "rig", RigConfig(grid=args.grid, cameras=2, pixel_noise=args.noise,
                                                  seed=args.seed), force=True)
    dataset = load_dataset(folder)
    truth = truth_tip_poses(folder / "truth.json", dataset.frame_ids)
    to_first = {view.id: dataset.base_pose @ np.linalg.inv(view.base_pose) for view in dataset.views}
    rows = []
    for name in [b.strip() for b in args.bases.split(",") if b.strip()]:
        start = time.perf_counter()
        errors = {"both": _tip_errors(reconstruct(dataset, name), np.eye(4), truth)}
        for view in dataset.views:
            errors[view.id] = _tip_errors(reconstruct(dataset.view(view.id), name), to_first[view.id], truth)
        singles = [view.id for view in dataset.views]
        better = min(singles, key=lambda k: np.nanmean(errors[k]))
        row = {"basis": name, "frames": dataset.num_frames, "seconds": time.perf_counter() - start,
               **{f"{k}_mean_mm": float(np.nanmean(e)) for k, e in errors.items()},
               **{f"{k}_max_mm": float(np.nanmax(e)) for k, e in errors.items()},
               **{f"{k}_reported": int(np.isfinite(e).sum()) for k, e in errors.items()},
               "better_single": better}
        row["ratio"] = row["both_mean_mm"] / row[f"{better}_mean_mm"]
        rows.append(row)
        print(json.dumps(row))
    ids = [view.id for view in dataset.views]
    lines = ["| basis | both views: mean / max tip error (mm) | " + " | ".join(f"{k} alone" for k in ids)
             + " | both / better single |", "| --- | --- | " + " | ".join("---" for _ in ids) + " | --- |"]
    for row in rows:
        singles = " | ".join(f"{row[f'{k}_mean_mm']:.2f} / {row[f'{k}_max_mm']:.2f} ({row[f'{k}_reported']})"
                             for k in ids)
        lines.append(f"| {row['basis']} | {row['both_mean_mm']:.2f} / {row['both_max_mm']:.2f} "
                     f"({row['both_reported']}) | {singles} | {row['ratio']:.2f} |")
    note = (f"\n{dataset.num_frames} frames ({args.grid} bending pressures x {args.grid} directions), two cameras "
            f"on opposite sides of the base, {args.noise:g} px noise, seed {args.seed}; in brackets the frames "
            f"reported (converged).\n")
    (args.out / "cameras.md").write_text("\n".join(lines) + "\n" + note)
    (args.out / "cameras.json").write_text(json.dumps({"rows": rows}, indent=1))
    print("\n".join(lines) + "\n" + note)


if __name__ == "__main__":
    main()
