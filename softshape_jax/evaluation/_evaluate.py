"""Scoring against an external tracker, the way the seed's experiment did (Sec. IV, Table II).

For each basis every frame is reconstructed; the tracker readings are mapped into the camera frame with the
calibrated transforms, ``X_tip = X_mag^cam X_sen^mag X_tip^sen``, and compared with the estimated tip:

- ``E1``: tip position error, ``|p_est - p_tracker|`` (mm);
- ``E2``: tip direction error, the angle between the estimated and the tracked tip tangents (body x axes), deg.

Both are summarised (mean, standard deviation, maximum) over the whole workspace and over *region A*. The seed
defines region A as "the upper half region of the workspace" of its Fig. 5, the more-bent half; the package
makes that precise as the frames whose tracked tip tangent is turned furthest from the base tangent (the half
above the median bending angle), which needs no knowledge of the rig's orientation.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from .._errors import InputError
from .._files import write_json_atomically
from ..calibration import Calibration, calibrate, tracker_poses
from ..io import load_dataset, replaced_folder
from ..model import basis as make_basis
from ..reconstruction import ReconstructConfig, Result, check_contour_cost, reconstruct, with_extraction
from ..simulation import truth_tip_poses
from ._figures import error_map, overlay, shapes_figure, shared_error_limits

SUMMARY_KEYS = ("E1_mean", "E1_std", "E1_max", "E2_mean", "E2_std", "E2_max")


def tip_errors(tip_poses: np.ndarray, reference: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``E1`` (mm) and ``E2`` (deg), each ``(F,)``, of tip poses ``(F, 4, 4)`` against reference poses."""
    e1 = np.linalg.norm(tip_poses[:, :3, 3] - reference[:, :3, 3], axis=1)
    cosine = np.sum(tip_poses[:, :3, 0] * reference[:, :3, 0], axis=1)
    return e1, np.degrees(np.arccos(np.clip(cosine, -1.0, 1.0)))


def tracked_tips(dataset: Any, calibration: Calibration) -> np.ndarray:
    """Tracker readings mapped to camera-frame tip poses ``(F, 4, 4)`` (NaN for frames without a reading)."""
    tips = calibration.X_mag_cam @ tracker_poses(dataset) @ calibration.X_tip_sen
    return np.where(np.asarray(dataset.has_tracker)[:, None, None], tips, np.nan)


def region_a(base_pose: np.ndarray, tips: np.ndarray) -> np.ndarray:
    """``(F,)`` bool: frames whose tip tangent turns more from the base tangent than the median frame's."""
    bending = np.degrees(np.arccos(np.clip(tips[:, :3, 0] @ base_pose[:3, 0], -1.0, 1.0)))
    return bending > np.nanmedian(bending)


def _summary(e1: np.ndarray, e2: np.ndarray) -> dict:
    def stats(x):
        x = x[np.isfinite(x)]
        return (float(x.mean()), float(x.std()), float(x.max())) if x.size else (float("nan"),) * 3

    return dict(zip(SUMMARY_KEYS, (*stats(e1), *stats(e2)), strict=True))


@dataclasses.dataclass(frozen=True)
class Evaluation:
    """Per-basis results and errors.

    Attributes:
        rows: one dict per basis, as in ``table.json`` (``basis``, ``order``, ``segments``, ``parameters``,
            ``frames`` scored (solved, with a tracker reading), how many of them ``converged``, ``all`` and
            ``region_a`` summaries, and ``truth_all`` when a truth file was given).
        results: basis name -> :class:`Result`.
        errors: basis name -> ``(E1 (F,), E2 (F,))`` against the tracker.
        tracked: ``(F, 4, 4)`` tracker tips in the camera frame.
        region_a: ``(F,)`` bool.
    """

    rows: list[dict]
    results: dict[str, Result]
    errors: dict[str, tuple[np.ndarray, np.ndarray]]
    tracked: np.ndarray
    region_a: np.ndarray


def _order_and_segments(basis_) -> tuple[str, str]:
    """Table II's "Order" and "Segments" columns."""
    family, n = basis_.family, basis_.order
    return {
        "pwc": ("0", str(n)), "poly": (str(n), "1"), "cheb": (str(n), "1"), "lin": ("1", str(n - 1)),
        "fourier": (f"{n} harmonics", "1"),
    }.get(family, ("learned", "1"))


def evaluate(dataset: Any, calibration: Calibration, bases: Sequence[str],
             truth_tips: np.ndarray | None = None, config: ReconstructConfig | None = None, *,
             outlines: list | None = None, progress: bool = False) -> Evaluation:
    """Reconstruct with each basis and score the tips against the tracker (and the truth, when given);
    ``progress`` draws a bar over the bases on stderr.

    Every reconstruction uses ``config`` (default ``ReconstructConfig()``) and, for a contour cost, ``outlines``
    (default: found from the frames' images or masks, as :func:`~softshape_jax.reconstruction.reconstruct` does).
    """
    if calibration.X_mag_cam is None:
        raise InputError("evaluation needs the tracker transforms; the calibration found no tracker data")
    tracked = tracked_tips(dataset, calibration)
    in_region = region_a(calibration.base_pose, tracked)
    rows, results, errors = [], {}, {}
    for name in tqdm(bases, desc="evaluate", unit="basis", disable=not progress):
        chosen = make_basis(name, dataset.arm)
        result = reconstruct(dataset, chosen, config, base_pose=calibration.base_pose, outlines=outlines)
        # Every solved frame counts, a poor fit included: the table scores what the basis can do.
        tips = np.asarray(result.tip_pose)
        e1, e2 = tip_errors(tips, tracked)
        order, segments = _order_and_segments(chosen)
        row = {"basis": chosen.name, "order": order, "segments": segments, "parameters": chosen.num_coefficients,
               "frames": int(np.isfinite(e1).sum()), "converged": int((result.converged & np.isfinite(e1)).sum()),
               "all": _summary(e1, e2),
               "region_a": _summary(e1[in_region], e2[in_region])}
        if truth_tips is not None:
            row["truth_all"] = _summary(*tip_errors(tips, truth_tips))
        rows.append(row)
        results[chosen.name], errors[chosen.name] = result, (e1, e2)
    return Evaluation(rows, results, errors, tracked, in_region)


def table_markdown(rows: list[dict]) -> str:
    """Table II as Markdown: the best row (lowest mean E1 over the workspace) in bold. Beside the seed's columns,
    how many of the scored frames converged: every solved frame is scored, so a basis that often fails to
    converge shows it here and not only in ``table.json``."""
    best = min(range(len(rows)), key=lambda i: rows[i]["all"]["E1_mean"])
    header = ("| basis | order | segments (parameters) | converged / scored | E1 mean ± std (mm) | max E1 (mm) "
              "| E2 mean ± std (deg) | max E2 (deg) | A: E1 mean ± std (mm) | A: max E1 (mm) | A: E2 mean ± std (deg) "
              "| A: max E2 (deg) |")
    lines = [header, "|" + "---|" * 12]
    for i, row in enumerate(rows):
        cells = []
        for part in ("all", "region_a"):
            s = row[part]
            cells += [f"{s['E1_mean']:.1f} ± {s['E1_std']:.1f}", f"{s['E1_max']:.1f}",
                      f"{s['E2_mean']:.1f} ± {s['E2_std']:.1f}", f"{s['E2_max']:.1f}"]
        if i == best:
            cells = [f"**{c}**" for c in cells]
        lines.append(f"| {row['basis']} | {row['order']} | {row['segments']} ({row['parameters']}) | "
                     f"{row['converged']} / {row['frames']} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def evaluate_to_folder(dataset_path: str | Path, bases: Sequence[str], out: str | Path, *,
                       truth_path: str | Path | None = None, calibration_basis: str = "poly3",
                       config: ReconstructConfig | None = None, progress: bool = False) -> tuple[Evaluation, Path]:
    """``softshape evaluate``: calibrate, reconstruct with every basis, write the tables and figures.

    Calibration and every basis's reconstruction use ``config`` (default ``ReconstructConfig()``); a contour
    cost's outlines are found once, from the frames' images or masks (a dataset with neither is refused).

    Everything is built in a temporary sibling folder and moved into ``out`` at the end: a failure leaves
    nothing half-written. ``progress`` draws the calibration's and the evaluation's bars on stderr.
    """
    dataset = load_dataset(dataset_path)
    if not bases:
        raise InputError("no basis given", key="--bases")
    for name in bases:
        make_basis(name, dataset.arm)
    if not np.asarray(dataset.has_tracker).any():
        raise InputError("no frame has tracker data: evaluation scores the tips against a tracker",
                         file=str(dataset.file), key="tracker")
    if dataset.num_frames < 3:
        raise InputError(f"evaluation needs at least 3 frames, the dataset has {dataset.num_frames}",
                         file=str(dataset.file), key="frames")
    out = Path(out)
    if out.exists() and any(out.iterdir()) and not (out / "table.json").exists():
        raise InputError("refusing to write into a non-empty folder that is not an earlier evaluation",
                         file=str(out))
    config = ReconstructConfig() if config is None else config
    check_contour_cost(dataset, config.cost)
    truth = None if truth_path is None else truth_tip_poses(truth_path, dataset.frame_ids)
    dataset, outlines = with_extraction(dataset, contour=config.cost != "markers", progress=progress)
    calibration = calibrate(dataset, calibration_basis, config, outlines=outlines, progress=progress)
    evaluation = evaluate(dataset, calibration, bases, truth, config, outlines=outlines, progress=progress)

    with replaced_folder(out) as building:
        _write_outputs(dataset, calibration, evaluation, building)
    return evaluation, out


def _write_outputs(dataset: Any, calibration: Calibration, evaluation: Evaluation, folder: Path) -> None:
    (folder / "table.md").write_text(table_markdown(evaluation.rows))
    write_json_atomically({"rows": evaluation.rows, "calibration": calibration.to_json(),
                           "region_a": "tracked tip tangent turned more than the median"}, folder / "table.json")
    length = dataset.arm.length_mm
    s = np.linspace(0.0, length, 41)
    tracked = evaluation.tracked
    bending = np.degrees(np.arccos(np.clip(tracked[:, :3, 0] @ calibration.base_pose[:3, 0], -1.0, 1.0)))
    order = np.argsort(np.nan_to_num(bending, nan=-1.0))
    shown = order[np.linspace(0, len(order) - 1, min(4, len(order))).astype(int)]
    backbones = {name: np.asarray(result.poses(s)[..., :3, 3])[shown]
                 for name, result in evaluation.results.items()}
    shapes_figure(backbones, tracked[shown, :3, 3], folder / "shapes_3d.png")
    shared = shared_error_limits(evaluation.errors)
    for name, (e1, e2) in evaluation.errors.items():
        error_map(tracked[:, :3, 3], e1, e2, f"{name}: tip errors over the workspace",
                  folder / f"error_map_{name}.png", limits=shared)
    best = min(evaluation.rows, key=lambda row: row["all"]["E1_mean"])["basis"]
    result = evaluation.results[best]
    dense_s = np.linspace(0.0, length, 60)
    dense = np.asarray(result.poses(dense_s))
    radius = dataset.arm.section_radii(dense_s)
    for k in (k for k in shown if dataset.images[k] is not None):  # the same spread of bending as above
        overlay(dataset.images[k], dataset.camera, dense[k], radius, dataset.observations[k],
                np.asarray(dataset.observed[k]), tracked[k, :3, 3], folder / f"overlay_{dataset.frame_ids[k]}.png",
                title=f"frame {dataset.frame_ids[k]}, basis {best}")
