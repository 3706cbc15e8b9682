"""``softshape-results/1``: what ``softshape reconstruct`` writes (``shared/spec/dataset-format.md``)."""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from .._errors import InputError
from .._files import write_json_atomically, written_atomically

if TYPE_CHECKING:  # (io is the first stage: a later stage's type only in annotations)
    from ..reconstruction import Result

RESULTS_FORMAT = "softshape-results/1"
BACKBONE_SAMPLES = 41
"""Backbone points written per frame, evenly spaced in arc length."""


def finite_list(value: Any) -> list | None:
    """A nested list, or None when any entry is not finite (an unsolved frame)."""
    value = np.asarray(value, dtype=np.float64)
    return value.tolist() if np.all(np.isfinite(value)) else None


def _number(value: float) -> float | None:
    value = float(value)
    return value if math.isfinite(value) else None


def results_document(result: Result, frame_ids: Sequence[str], basis_name: str | None = None,
                     backbone_samples: int = BACKBONE_SAMPLES,
                     extraction: Sequence[dict | None] | None = None, prior: dict | None = None) -> dict:
    """The results file's content for ``result`` (frames in the order of ``frame_ids``); a frame whose edges were
    extracted from its image gets that report (``extraction``: ``status``, ``markers_found``, ``note``). With the
    actuation inputs' prior, ``prior`` (what it was: file, inputs) is written at the top and a frame the image alone
    leaves underdetermined and the prior determines gets ``"prior_determined": true``.

    Raises:
        InputError: ``frame_ids`` is not one id per frame of ``result``, or ``basis_name`` (default: the result's
            basis's name) is not its basis's.
    """
    count = int(np.shape(result.coefficients)[0])
    if len(frame_ids) != count:
        raise InputError(f"{len(frame_ids)} frame ids for a result of {count} frames", key="frame_ids")
    basis_name = result.model.basis.name if basis_name is None else basis_name
    if basis_name != result.model.basis.name:
        raise InputError(f"the result is of basis {result.model.basis.name!r}, not {basis_name!r}", key="basis_name")
    length = result.model.arm.length_mm
    backbone_s = np.linspace(0.0, length, backbone_samples)
    backbone = np.asarray(result.poses(backbone_s)[..., :3, 3])
    # Host copies once: indexing the device arrays frame by frame dispatches an operation per entry.
    base_poses, coefficients, tip_poses, cost, rms_px, iterations, tip_covariance = (np.asarray(x) for x in (
        result.base_pose, result.coefficients, result.tip_pose, result.cost, result.rms_px, result.iterations,
        result.tip_covariance))
    converged, status_names = result.converged, result.status_names
    prior_determined = np.asarray(result.prior_determined)
    frames = []
    for k, frame_id in enumerate(frame_ids):
        solved = bool(np.all(np.isfinite(coefficients[k])))
        frames.append({
            "id": frame_id,
            "coefficients": finite_list(coefficients[k]),
            "tip_pose": finite_list(tip_poses[k]),
            "cost": _number(cost[k]),
            "rms_px": _number(rms_px[k]),
            "iterations": int(iterations[k]),
            "converged": bool(converged[k]),
            "status": status_names[k],
            "tip_cov_mm2": finite_list(tip_covariance[k]),
            "backbone_s_mm": backbone_s.tolist() if solved else None,
            "backbone_mm": finite_list(backbone[k]) if solved else None,
            **({"extraction": extraction[k]} if extraction is not None and extraction[k] is not None else {}),
            **({"prior_determined": True} if prior_determined[k] else {}),
        })
    same_base = bool(np.allclose(base_poses, base_poses[:1]))
    return {"format": RESULTS_FORMAT, "basis": basis_name,
            "base_pose": base_poses[0].tolist() if same_base else None, **({"prior": prior} if prior else {}),
            "frames": frames}


def write_results(result: Result, path: str | os.PathLike, frame_ids: Sequence[str], basis_name: str | None = None, *,
                  extraction: Sequence[dict | None] | None = None, prior: dict | None = None) -> Path:
    """Write ``result`` as ``softshape-results/1`` to ``path``, atomically (``extraction``: per frame, its
    extraction report or None; ``prior``: what the actuation inputs' prior was; as :func:`results_document` takes
    them)."""
    return write_json_atomically(results_document(result, frame_ids, basis_name, extraction=extraction,
                                                  prior=prior), path)


CSV_COLUMNS = ("frame", "status", "converged", "rms_px", "cost", "iterations", "tip_x_mm", "tip_y_mm", "tip_z_mm",
               "tangent_x", "tangent_y", "tangent_z", "tip_sigma_mm")
"""The leading columns of :func:`write_results_csv`; the coefficients ``a0``, ``a1``, ... follow."""


def tip_cells(tip_pose: list | None, tip_cov_mm2: list | None) -> list:
    """The tip's position and tangent (the pose's first column) and its largest standard deviation (the square
    root of the covariance's largest eigenvalue, mm): the seven tip columns of a results table, None where a frame
    has none."""
    tip = [None] * 6 if tip_pose is None else [row[3] for row in tip_pose[:3]] + [row[0] for row in tip_pose[:3]]
    sigma = None if tip_cov_mm2 is None else float(np.sqrt(max(np.linalg.eigvalsh(np.asarray(tip_cov_mm2))[-1], 0)))
    return [*tip, sigma]


def write_results_csv(result: Result, path: str | os.PathLike, frame_ids: Sequence[str],
                      basis_name: str | None = None) -> Path:
    """Write ``result`` as a table to ``path``, atomically, one row per frame (the columns ``CSV_COLUMNS``, then
    the coefficients): its status, the tip's position and tangent (camera frame, the tip pose's first column),
    the tip's largest standard deviation (the square root of ``tip_cov_mm2``'s largest eigenvalue) and the
    coefficients, the same numbers as :func:`write_results` writes; empty cells where a frame has none."""
    import csv

    document = results_document(result, frame_ids, basis_name, backbone_samples=2)
    count = int(np.shape(result.coefficients)[1])

    def cells(frame: dict) -> list:
        numbers = [frame["rms_px"], frame["cost"], frame["iterations"]]
        coefficients = frame["coefficients"] or [None] * count
        return [frame["id"], frame["status"], frame["converged"], *numbers,
                *tip_cells(frame["tip_pose"], frame["tip_cov_mm2"]), *coefficients]

    def write(stream):
        writer = csv.writer(stream)
        writer.writerow([*CSV_COLUMNS, *(f"a{i}" for i in range(count))])
        writer.writerows([["" if v is None else v for v in cells(frame)] for frame in document["frames"]])

    return written_atomically(path, write)
