"""Markers against markers+contour, and the masks alone, on masks this package did not render.

The independent renderer of the tests (``tests/tube_rig.py``: closed-form arcs, ``cv2.projectPoints``, ray-cast
masks) draws an arm as thick for its length as a soft arm (radius ``--radius`` mm, 190 mm, three sections of
constant curvature) in one distorted 2500 x 2500 pinhole camera, with five markers' edges (0.5 px noise), and
its masks in variants a segmentation network would give: a flat or a round tip, grown or shrunk by 1-2 px (3 x 3
dilation or erosion, once or twice), blurred (Gaussian, sigma 2 px, thresholded at half). Each basis of
``--bases`` is fitted with ``cost="markers"`` (per tip shape: the markers do not depend on the mask) and with
``cost="markers+contour"`` on every variant. Per variant and basis: how many frames each cost reports (converged),
and how many of them within 5 mm of the true tip; the mean (and median) tip error over the frames both report; the
mean tip error and the mean backbone error (every millimetre of arc) over the frames both report within 5 mm.
Each variant's masks alone (``cost="contour"``, no marker): how many frames it reports, how many of them within
5 mm and 10 mm or more off, their mean tip error, and how many lie within three standard deviations (the largest
axis of the reported tip covariance). Writes ``OUT/independent_masks.md`` and ``OUT/independent_masks.json``.

    python benchmarks/independent_masks_benchmark.py --out bench-masks
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

import cv2
import numpy as np
from tqdm.auto import tqdm

from softshape_jax.io import load_dataset
from softshape_jax.reconstruction import reconstruct

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
import tube_rig  # noqa: E402  (the independent renderer lives beside the tests that use it)

MARKERS_S_MM = (38.0, 76.0, 114.0, 152.0, 190.0)
KERNEL = np.ones((3, 3), np.uint8)
VARIANTS = {
    "flat tip": ("flat", None),
    "flat, grown 1 px": ("flat", lambda m: cv2.dilate(m, KERNEL, iterations=1)),
    "flat, grown 2 px": ("flat", lambda m: cv2.dilate(m, KERNEL, iterations=2)),
    "flat, shrunk 1 px": ("flat", lambda m: cv2.erode(m, KERNEL, iterations=1)),
    "flat, shrunk 2 px": ("flat", lambda m: cv2.erode(m, KERNEL, iterations=2)),
    "flat, blurred": ("flat", lambda m: np.where(cv2.GaussianBlur(m, (0, 0), 2.0) >= 128, 255, 0).astype(np.uint8)),
    "round tip": ("round", None),
    "round, grown 2 px": ("round", lambda m: cv2.dilate(m, KERNEL, iterations=2)),
    "round, shrunk 2 px": ("round", lambda m: cv2.erode(m, KERNEL, iterations=2)),
    "round, blurred": ("round", lambda m: np.where(cv2.GaussianBlur(m, (0, 0), 2.0) >= 128, 255, 0).astype(np.uint8)),
}
"""Variant -> (tip shape, the change to its masks)."""


def _variant(source: Path, out: Path, change) -> Path:
    """A copy of ``source`` with every mask changed by ``change``."""
    shutil.copytree(source, out, dirs_exist_ok=True)
    for path in sorted((out / "masks").glob("*.png")):
        cv2.imwrite(str(path), change(cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)))
    return out


def _scores(markers, combined, truth: dict) -> dict:
    """The comparison of one variant and basis (module docstring)."""
    results = {"markers": markers, "markers+contour": combined}
    tip = np.array([frame["tip_mm"] for frame in truth["frames"]])
    s = np.asarray(truth["frames"][0]["backbone_s_mm"])
    backbone = np.array([frame["backbone_mm"] for frame in truth["frames"]])
    errors = {name: np.linalg.norm(np.asarray(r.tip_pose)[:, :3, 3] - tip, axis=1) for name, r in results.items()}
    shape = {name: np.linalg.norm(np.asarray(r.poses(s))[..., :3, 3] - backbone, axis=-1).mean(axis=1)
             for name, r in results.items()}
    both = np.asarray(markers.converged) & np.asarray(combined.converged)
    close = both & (errors["markers"] < 5.0) & (errors["markers+contour"] < 5.0)
    row = {"frames_both": int(both.sum()), "frames_both_within_5mm": int(close.sum())}
    mean = lambda x, where: float(x[where].mean()) if where.any() else None  # noqa: E731
    for name, result in results.items():
        row[name] = {"reported": int(np.sum(result.converged)),
                     "reported_within_5mm": int(np.sum(np.asarray(result.converged) & (errors[name] < 5.0))),
                     "mean_mm": mean(errors[name], both),
                     "median_mm": float(np.median(errors[name][both])) if both.any() else None,
                     "mean_within_5mm": mean(errors[name], close),
                     "backbone_mean_within_5mm": mean(shape[name], close)}
    return row


def reported_scores(tips: np.ndarray, covariances: np.ndarray, reported: np.ndarray, truth: np.ndarray) -> dict:
    """How the frames a run reports (``reported (F,)``: converged) fare, from their tips ``(F, 3)`` and tip
    covariances ``(F, 3, 3)`` against the true tips ``(F, 3)``: how many, how many within 5 mm and 10 mm or more
    off, their mean and largest tip error, and how many lie within three standard deviations (the covariance's
    largest axis)."""
    errors = np.linalg.norm(tips - truth, axis=1)
    sigma = np.sqrt(np.linalg.eigvalsh(np.nan_to_num(covariances))[:, -1].clip(0.0))
    some = bool(reported.any())
    return {"reported": int(reported.sum()), "frames": int(reported.size),
            "reported_within_5mm": int(np.sum(reported & (errors < 5.0))),
            "reported_10mm_or_more": int(np.sum(reported & (errors >= 10.0))),
            "mean_mm": float(errors[reported].mean()) if some else None,
            "max_mm": float(errors[reported].max()) if some else None,
            "within_3_sigma": int(np.sum(reported & (errors <= 3.0 * sigma)))}


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", required=True, help="folder for the datasets and the report")
    parser.add_argument("--count", type=int, default=24)
    parser.add_argument("--seed", type=int, default=11)
    parser.add_argument("--radius", type=float, default=7.0)
    parser.add_argument("--bases", default="pwc2,poly5,pwc8")
    args = parser.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    options = dict(views=1, radius=args.radius, markers_s_mm=MARKERS_S_MM, edge_noise_px=0.5, seed=args.seed)
    sources = {cap: tube_rig.write_tube_dataset(out / cap, args.count, cap=cap, **options) for cap in ("flat", "round")}
    truth = json.loads((sources["flat"] / "truth.json").read_text())
    folders = {name: sources[cap] if change is None else _variant(sources[cap], out / name.replace(", ", "_")
                                                                        .replace(" ", "_"), change)
               for name, (cap, change) in VARIANTS.items()}
    bases = args.bases.split(",")
    report, started = {"count": args.count, "seed": args.seed, "radius_mm": args.radius, "variants": {}}, time.time()
    with tqdm(total=len(bases) * (2 + 2 * len(VARIANTS)), desc="fits") as bar:
        markers = {}
        for basis in bases:
            for cap, source in sources.items():
                markers[basis, cap] = reconstruct(load_dataset(source), basis, cost="markers")
                bar.update()
        for name, (cap, _) in VARIANTS.items():
            dataset = load_dataset(folders[name])
            for basis in bases:
                combined = reconstruct(dataset, basis, cost="markers+contour")
                row = _scores(markers[basis, cap], combined, truth)
                bar.update()
                alone = reconstruct(dataset, basis, cost="contour")
                row["contour"] = reported_scores(np.asarray(alone.tip_pose)[:, :3, 3],
                                                 np.asarray(alone.tip_covariance), np.asarray(alone.converged),
                                                 np.array([frame["tip_mm"] for frame in truth["frames"]]))
                report["variants"].setdefault(name, {})[basis] = row
                bar.update()
    report["seconds"] = time.time() - started
    (out / "independent_masks.json").write_text(json.dumps(report, indent=1))
    mm = lambda x: "-" if x is None else f"{x:.2f}"  # noqa: E731
    lines = ["| masks | basis | reported (within 5 mm), markers / +contour | mean tip, both report (mm) "
             "| median (mm) | mean tip, both within 5 mm (mm) | mean backbone there (mm) |",
             "| --- | --- | --- | --- | --- | --- | --- |"]
    for name, per_basis in report["variants"].items():
        for basis, row in per_basis.items():
            m, c, close = row["markers"], row["markers+contour"], row["frames_both_within_5mm"]
            lines.append(f"| {name} | `{basis}` | {m['reported']} ({m['reported_within_5mm']}) / {c['reported']} "
                         f"({c['reported_within_5mm']}) | {mm(m['mean_mm'])} → {mm(c['mean_mm'])} "
                         f"({row['frames_both']}) | {mm(m['median_mm'])} → {mm(c['median_mm'])} "
                         f"| {mm(m['mean_within_5mm'])} → {mm(c['mean_within_5mm'])} ({close}) "
                         f"| {mm(m['backbone_mean_within_5mm'])} → {mm(c['backbone_mean_within_5mm'])} |")
    lines += ["", "Masks alone (`contour`, one camera, no marker):", "",
              "| masks | basis | reported | within 5 mm | 10 mm or more | mean tip, reported (mm) | within 3 sigma |",
              "| --- | --- | --- | --- | --- | --- | --- |"]
    for name, per_basis in report["variants"].items():
        for basis, row in per_basis.items():
            a = row["contour"]
            lines.append(f"| {name} | `{basis}` | {a['reported']} | {a['reported_within_5mm']} "
                         f"| {a['reported_10mm_or_more']} | {mm(a['mean_mm'])} | {a['within_3_sigma']} |")
    (out / "independent_masks.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
