"""Fusing the actuation inputs: occluded frames recovered by the pressures' prior.

Simulates a ``--grid`` x ``--grid`` BR2 set (pressures on a grid) and splits its frames like a chessboard: frames
``(i, j)`` with ``i + j`` even fit the prior (the grid's four corners among them, so every test frame's pressures
lie inside the fit range), the others are the test frames. The fit frames are reconstructed with ``--basis`` and
the prior fitted to them (``fit_prior``); every kernel (``rbf``; ``poly`` of degree 2 and 3) is scored on the test
frames by its predictive mean alone: coefficient RMS against the test frames' own unoccluded reconstructions, tip
error against the simulator's truth, and the calibration of its covariance (mean squared Mahalanobis distance of
those coefficients per coefficient: 1 is calibrated). Then the test frames' distal markers are nulled in their
dataset.json (none, the distal quarter, the distal half, all but the base marker) and reconstructed without and
with the ``rbf`` prior: mean tip error against the truth over the frames each run reports (converged), frames
reported, and how many of them only the prior determines. Every basis of ``--bases`` in turn. Writes
``OUT/prior.md``, ``OUT/prior_benchmark.json`` and the priors, ``OUT/prior_BASIS.json``.

    python benchmarks/prior_benchmark.py --out bench-prior
"""

from __future__ import annotations

import argparse
import json
import shutil
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from softshape_jax.io import load_dataset
from softshape_jax.model import make_model, poses_single
from softshape_jax.prior import frame_inputs, predict_frames, save_prior
from softshape_jax.reconstruction import fit_prior, reconstruct
from softshape_jax.simulation import RigConfig, simulate, truth_tip_poses

OCCLUSIONS = {"none": None, "distal quarter": 0.75, "distal half": 0.5, "all but the base marker": 0.0}
"""Occlusion level -> markers with ``s > fraction * L`` are nulled (None: nothing)."""
KERNELS = (("rbf", 0), ("poly", 2), ("poly", 3))


def _subset(source: Path, out: Path, keep: np.ndarray, occluded_above_mm: float | None) -> Path:
    """A copy of ``source`` with the frames ``keep`` (bool) only, their markers beyond ``occluded_above_mm``
    nulled."""
    doc = json.loads((source / "dataset.json").read_text())
    markers = np.asarray(doc["markers_s_mm"])
    doc["frames"] = [frame for frame, taken in zip(doc["frames"], keep, strict=True) if taken]
    if occluded_above_mm is not None:
        for frame in doc["frames"]:
            for side in ("left_px", "right_px"):
                frame[side] = [None if s > occluded_above_mm else edge for s, edge in zip(markers, frame[side],
                                                                                          strict=True)]
    out.mkdir(parents=True, exist_ok=True)
    shutil.copy(source / "calib_results.txt", out / "calib_results.txt")
    (out / "dataset.json").write_text(json.dumps(doc))
    return out


def _tip_errors(result, truth: np.ndarray) -> tuple[float, int]:
    """Mean tip error (mm) over the frames reported (converged), and how many."""
    reported = result.converged
    errors = np.linalg.norm(np.asarray(result.tip_pose)[:, :3, 3] - truth, axis=1)[reported]
    return (float(errors.mean()) if errors.size else float("nan")), int(reported.sum())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="bench-prior")
    parser.add_argument("--grid", type=int, default=9, help="pressures per actuator (odd: corners in the fit half)")
    parser.add_argument("--bases", default="poly3,pwc2", help="comma-separated basis names")
    parser.add_argument("--seed", type=int, default=13)
    args = parser.parse_args()
    out = Path(args.out)
    folder = simulate(out / "sim", RigConfig(grid=args.grid, seed=args.seed), force=True)
    whole = load_dataset(folder)
    i, j = np.divmod(np.arange(whole.num_frames), args.grid)
    fit_frames = (i + j) % 2 == 0
    fit_set = load_dataset(_subset(folder, out / "fit", fit_frames, None))
    tests = {level: load_dataset(_subset(folder, out / f"test_{level.replace(' ', '_')}", ~fit_frames,
                                         None if fraction is None else fraction * whole.arm.length_mm))
             for level, fraction in OCCLUSIONS.items()}
    truth = truth_tip_poses(folder / "truth.json", tests["none"].frame_ids)[:, :3, 3]
    reports = [_benchmark(basis, fit_set, tests, truth, whole, out, args)
               for basis in (name.strip() for name in args.bases.split(",")) if basis]
    (out / "prior_benchmark.json").write_text(json.dumps(reports, indent=1))
    text = "\n".join(_markdown(report) for report in reports)
    (out / "prior.md").write_text(text)
    print(text, end="")


def _benchmark(basis: str, fit_set, tests: dict, truth: np.ndarray, whole, out: Path, args) -> dict:
    """Every kernel's held-out scores and every occlusion level without and with the rbf prior, in ``basis``."""
    clean_test = tests["none"]
    report: dict = {"grid": args.grid, "basis": basis, "seed": args.seed, "fit_frames": fit_set.num_frames,
                    "test_frames": clean_test.num_frames, "kernels": [], "occlusions": []}
    started = time.perf_counter()
    fit_result = reconstruct(fit_set, basis)
    reference = reconstruct(clean_test, basis)
    model = fit_result.model
    tip_model = make_model(model.arm, model.basis, model.camera, [model.arm.length_mm])
    tips = jax.jit(jax.vmap(lambda a, pose: poses_single(tip_model, a, pose)[-1, :3, 3], in_axes=(0, None)))
    seen = reference.converged
    priors = {}
    for kernel, degree in KERNELS:
        begin = time.perf_counter()
        prior, frame_ids = fit_prior(fit_set, basis, results=fit_result, kernel=kernel, degree=max(degree, 1))
        seconds = time.perf_counter() - begin
        gaussian = predict_frames(prior, jnp.asarray(frame_inputs(prior, clean_test.inputs, clean_test.frame_ids)))
        mean, factor = np.asarray(gaussian.mean), np.asarray(gaussian.factor)
        difference = np.asarray(reference.coefficients) - mean
        whitened = np.einsum("fij,fj->fi", factor, difference)[seen]
        tip = np.asarray(tips(jnp.asarray(mean), jnp.asarray(clean_test.base_pose)))
        name = kernel if kernel == "rbf" else f"poly{degree}"
        priors[name] = prior
        report["kernels"].append({
            "kernel": name, "fit_seconds": seconds, "training_frames": len(frame_ids),
            "coefficient_rms": float(np.sqrt(np.mean(difference[seen] ** 2))),
            "prior_mean_tip_mm": float(np.mean(np.linalg.norm(tip - truth, axis=1))),
            "mahalanobis_per_coefficient": float(np.mean(np.sum(whitened**2, axis=1)) / mean.shape[1])})
        if name == "rbf":
            save_prior(out / f"prior_{basis}.json", prior, frame_ids=frame_ids)

    for level, fraction in OCCLUSIONS.items():
        test = tests[level]
        without = reference if fraction is None else reconstruct(test, basis)
        with_prior = reconstruct(test, basis, prior=priors["rbf"])
        error_without, reported_without = _tip_errors(without, truth)
        error_with, reported_with = _tip_errors(with_prior, truth)
        report["occlusions"].append({
            "occlusion": level, "markers_seen": int(np.sum(whole.markers_s_mm <= fraction * whole.arm.length_mm))
            if fraction is not None else whole.num_markers, "without_tip_mm": error_without,
            "without_reported": reported_without, "with_tip_mm": error_with, "with_reported": reported_with,
            "prior_determined": int(np.sum(np.asarray(with_prior.prior_determined) & with_prior.converged))})
    report["seconds"] = time.perf_counter() - started
    return report


def _markdown(report: dict) -> str:
    tests = report["test_frames"]
    lines = [f"Basis {report['basis']}, {report['grid']} x {report['grid']} grid (seed {report['seed']}): "
             f"{report['fit_frames']} frames fit the prior, {tests} test frames ({report['seconds']:.0f} s).", "",
             "| kernel | held-out coefficient RMS (1/mm) | prior mean's tip error (mm) | Mahalanobis^2 per coefficient "
             "| fit (s) |", "|---|---|---|---|---|"]
    for row in report["kernels"]:
        lines.append(f"| {row['kernel']} | {row['coefficient_rms']:.2e} | {row['prior_mean_tip_mm']:.2f} | "
                     f"{row['mahalanobis_per_coefficient']:.2f} | {row['fit_seconds']:.1f} |")
    lines += ["", "| occlusion | markers seen | without prior: tip (mm), reported | with prior: tip (mm), reported "
              "| prior-determined |", "|---|---|---|---|---|"]
    for row in report["occlusions"]:
        def cell(error, reported):
            return f"{error:.2f} ({reported}/{tests})" if reported else f"- (0/{tests})"
        lines.append(f"| {row['occlusion']} | {row['markers_seen']} | "
                     f"{cell(row['without_tip_mm'], row['without_reported'])} | "
                     f"{cell(row['with_tip_mm'], row['with_reported'])} | {row['prior_determined']} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
