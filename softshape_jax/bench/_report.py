"""What the suite writes (``bench.json``, ``bench.md``, ``bench.png``) and the regression gate.

The gate compares ratios measured in one run (the package against its peers on the same frames), which a
noisy, shared machine moves far less than absolute times: a ratio may fall to ``1 - tolerance`` of its baseline
(``GATE_TOLERANCE``) and a count of frames where the package ends costlier than a peer may not grow.
"""

from __future__ import annotations

import dataclasses
import datetime
import json
from pathlib import Path

from .._errors import InputError
from ..io import write_json_atomically
from . import _peers
from ._suite import BenchRun

BENCH_FORMAT = "softshape-bench/1"
BASELINE_FORMAT = "softshape-bench-baseline/1"
GATE_TOLERANCE = 0.7
"""A speed-up ratio fails the gate below 30 % of its baseline. On a shared 2-core machine the same code's absolute
times drift threefold from hour to hour (docs/performance.md), and a ratio timed within one run cancels only the
drift both sides share: another process taking a core during one side's timing is left. Four runs in a row there
(three quick, one full) gave the package 62-97x over scipy's finite differences, 10.5-18.9x over scipy with
exact Jacobians, 11.3-30.6x over optimistix and 0.65-1.52x over the plain LM: a ratio's lowest at 37 % of its highest,
and at 43 % of the committed baseline (the third quick run)."""
TARGETS = {"batch_ms": ("<=", 15.0), "peer_plain_lm_speedup": (">=", 10.0), "peer_scipy_exact_speedup": (">=", 100.0),
           "peer_scipy_fd_speedup": (">=", 1000.0), "compile_cold_s": ("<=", 5.0), "compile_cached_s": ("<=", 1.0),
           "size_flatness": ("<=", 0.2), "extract_and_fit_median_ms": ("<=", 10.0),
           "masks_contour_frame_s": ("<=", 1.0), "masks_centreline_frame_s": ("<=", 1.0),
           "markers_contour_ms_per_frame": ("<=", 50.0), "video_frames_per_s": (">=", 30.0),
           "video_contour_frames_per_s": (">=", 30.0), "video_smooth_jitter_ratio": ("<=", 0.7)}
"""The targets (2-core CPU, ``pwc2``, 100 frames; extraction and fit per 1280 x 960 frame; a two-view 2500 x 2500
mask frame, extraction included; markers+contour per frame of a warm batch of 1280 x 960 frames; a 1280 x 960 video
tracked end to end, and the jitter its smoothing leaves)."""


def _against_target(name: str, value: float, unit: str = "") -> str:
    """``"<= 15 (missed)"``: the metric's target (:data:`TARGETS`) and whether ``value`` meets it; empty without
    one."""
    if name not in TARGETS:
        return ""
    relation, bound = TARGETS[name]
    met = value <= bound if relation == "<=" else value >= bound
    return f"{relation} {bound:g}{unit} ({'met' if met else 'missed'})"


def _gated(name: str) -> str | None:
    """How a metric is gated: ``"ratio"`` (higher is better), ``"count"`` (may not grow), or None."""
    if name.startswith("peer_") and name.endswith("_speedup"):
        return "ratio"
    if name.startswith("peer_") and name.endswith("_costlier_frames"):
        return "count"
    return None


def baseline_of(run: BenchRun) -> dict:
    """The gate's baseline: the gated metrics of ``run``, with the tolerance."""
    return {"format": BASELINE_FORMAT, "tolerance": GATE_TOLERANCE, "machine": run.machine,
            "date": datetime.date.today().isoformat(),
            "metrics": {name: value for name, value in run.metrics.items() if _gated(name)}}


def gate(metrics: dict, skipped: dict, baseline: dict) -> list[str]:
    """Every regression of ``metrics`` against ``baseline`` (a :func:`baseline_of` dict), one line each; metrics of
    a peer that this run skipped are not compared."""
    tolerance, failures = float(baseline["tolerance"]), []
    for name, reference in baseline["metrics"].items():
        if any(name.startswith(f"peer_{peer}_") for peer in skipped):
            continue
        value = metrics.get(name)
        if value is None:
            failures.append(f"{name}: not measured (baseline {reference:.4g})")
        elif _gated(name) == "ratio" and value < (1.0 - tolerance) * reference:
            failures.append(f"{name}: {value:.4g}, below the baseline {reference:.4g} by more than the tolerance "
                            f"{tolerance:.0%} (at least {(1.0 - tolerance) * reference:.4g})")
        elif _gated(name) == "count" and value > reference:
            failures.append(f"{name}: {value}, more than the baseline {reference} (tolerance: none)")
    return failures


def _number(value) -> str:
    if isinstance(value, int):
        return str(value)
    return f"{value:.3g}" if abs(value) < 1e4 else f"{value:.0f}"


def markdown(run: BenchRun, command: str) -> str:
    """``bench.md``: the headline against the targets, the peers, the sweeps, the notes."""
    m = run.metrics
    lines = [f"Made by `{command}` on {run.machine['cpus']} CPUs, {run.machine['threads']} dispatch "
             f"threads ({run.machine['platform']}, jax "
             f"{run.machine['jax']} on {run.machine['backend']}), {datetime.date.today().isoformat()}; "
             f"basis {run.config.basis}, {m['frames']} simulated frames.", "",
             "| metric | measured | target |", "|---|---|---|"]
    headline = ["compile_cold_s", "compile_cached_s", "batch_ms", "frames_per_s", "per_frame_ms", "tip_mm",
                "one_thread_batch_ms", "threads_speedup", "stage_constant_ms", "stage_screen_ms", "stage_final_ms",
                "stage_summary_ms", "float32_batch_ms",
                "float32_speedup", "float32_tip_mm", "float32_tip_shift_max_mm", "float32_worst_relative_cost",
                "float32_converged", "devices_4_batch_ms",
                "devices_4_single_ms", "devices_4_speedup", "track_median_ms",
                "track_p99_ms", "image_to_shape_median_ms", "image_to_shape_p99_ms", "extract_and_fit_median_ms",
                "extract_and_fit_p99_ms", "markers_contour_ms_per_frame", "markers_only_ms_per_frame",
                "masks_contour_frame_s", "masks_contour_batch_s_per_frame", "masks_contour_backbone_mm",
                "masks_contour_converged", "masks_centreline_frame_s", "masks_centreline_batch_s_per_frame",
                "masks_centreline_backbone_mm", "masks_centreline_converged", "video_frames_per_s",
                "video_latency_p50_ms", "video_latency_p99_ms", "video_tip_mm", "video_converged",
                "video_smooth_jitter_ratio", "video_contour_frames_per_s", "video_contour_latency_p50_ms",
                "video_contour_latency_p99_ms", "video_contour_tip_mm", "video_contour_converged", "size_flatness"]
    for name in (n for n in headline if n in m):
        lines.append(f"| `{name}` | {_number(m[name])} | {_against_target(name, m[name])} |")
    lines += ["", f"Peers on the same frames, starts and tolerances (package: {_number(m['per_frame_ms'])} ms per "
              f"frame in its {m['frames']}-frame batch; a cost is the weighted sum of squared pixel residuals plus "
              "the strain prior):", "",
              "| peer | frames | ms per frame | package speed-up | target | mean final cost, peer / package | "
              "frames where the package ends costlier / the peer does | worst (package - peer) / peer |",
              "|---|---|---|---|---|---|---|---|"]
    for name in _peers.PEERS:
        if name in run.skipped:
            lines.append(f"| {_peers.DESCRIPTIONS[name]} | skipped: {run.skipped[name]} | | | | | | |")
            continue
        key = f"peer_{name}"
        cells = [_peers.DESCRIPTIONS[name], m[f"{key}_frames"], _number(m[f"{key}_ms_per_frame"]),
                 f"{_number(m[f'{key}_speedup'])}x", _against_target(f"{key}_speedup", m[f"{key}_speedup"], "x"),
                 f"{_number(m[f'{key}_mean_cost'])} / {_number(m[f'{key}_package_mean_cost'])}",
                 f"{m[f'{key}_costlier_frames']} / {m[f'{key}_worse_frames']}",
                 f"{m[f'{key}_worst_relative_cost']:+.1e}"]
        lines.append("| " + " | ".join(map(str, cells)) + " |")
    sizes = _batch_sizes(m)
    if sizes:
        lines += ["", "| batch (frames) | ms per frame | frames/s | peak memory per frame (MB) | as one device "
                  "program: ms per frame |", "|---|---|---|---|---|"]
        lines += [f"| {s} | {_number(m[f'size_{s}_ms_per_frame'])} | {_number(m[f'size_{s}_frames_per_s'])} | "
                  f"{_number(m[f'size_{s}_peak_mb_per_frame'])} | "
                  f"{_number(m[f'size_{s}_device_ms_per_frame']) if f'size_{s}_device_ms_per_frame' in m else ''} |"
                  for s in sizes]
    steps = [k[: -len("_ms")] for k in m if k.startswith("steps_") and k.endswith("_ms")]
    if steps:
        lines += ["", "poly2 by integrator and steps: warm batch, mean tip error against the truth, and the "
                  "integration's own tip error (against magnus4 on 2000 steps):", "",
                  "| integrator | steps | batch (ms) | tip error (mm) | integration error (mm) |",
                  "|---|---|---|---|---|"]
        lines += [f"| {k.split('_')[1]} | {k.split('_')[2]} | {_number(m[k + '_ms'])} | {_number(m[k + '_tip_mm'])} | "
                  f"{m[k + '_integration_mm']:.1e} |" for k in steps]
    bases = [k[len("basis_"): -len("_ms")] for k in m if k.startswith("basis_") and k.endswith("_ms")]
    if bases:
        lines += ["", "| basis | batch (ms) | mean tip error (mm) |", "|---|---|---|"]
        lines += [f"| {b} | {_number(m[f'basis_{b}_ms'])} | {_number(m[f'basis_{b}_tip_mm'])} |" for b in bases]
    if run.notes:
        lines += [""] + [f"- {note}" for note in run.notes]
    return "\n".join(lines) + "\n"


def _batch_sizes(metrics: dict) -> list[int]:
    """The scaling sweep's batch sizes, ascending."""
    return sorted(int(k.split("_")[1]) for k in metrics if k.startswith("size_") and k.endswith("_frames_per_s"))


def figure(run: BenchRun, path: Path) -> Path:
    """``bench.png``: time per frame and frames/s against batch size, peak memory per frame, and (with the
    integration sweep) each setting's time against its tip error."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    m = run.metrics
    sizes = _batch_sizes(m)
    fig, axes = plt.subplots(2, 2, figsize=(11, 8))
    (times, memory), (peers, steps) = axes
    times.loglog(sizes, [m[f"size_{s}_ms_per_frame"] for s in sizes], "o-", label="ms per frame")
    on_device = [s for s in sizes if f"size_{s}_device_ms_per_frame" in m]
    times.loglog(on_device, [m[f"size_{s}_device_ms_per_frame"] for s in on_device], "^:",
                 label="ms per frame, one device program")
    times.loglog(sizes, [m[f"size_{s}_frames_per_s"] / 1e3 for s in sizes], "s--", label="thousand frames/s")
    times.set(xlabel="batch size (frames)", title=f"warm batch, {run.config.basis}")
    times.legend()
    memory.semilogx(sizes, [m[f"size_{s}_peak_mb_per_frame"] for s in sizes], "o-")
    memory.set(xlabel="batch size (frames)", ylabel="MB", title="peak resident memory growth per frame")
    names = [n for n in _peers.PEERS if f"peer_{n}_ms_per_frame" in m]
    peers.barh(["package", *names], [m["per_frame_ms"], *(m[f"peer_{n}_ms_per_frame"] for n in names)])
    peers.set(xscale="log", xlabel="ms per frame", title="the package and its peers, same frames")
    for integrator in run.config.integrators:
        keys = [f"steps_{integrator}_{s}" for s in run.config.steps if f"steps_{integrator}_{s}_ms" in m]
        steps.loglog([max(m[k + "_integration_mm"], 1e-14) for k in keys], [m[k + "_ms"] for k in keys], "o-",
                     label=integrator)
    if run.config.integrators and run.config.steps:
        steps.legend()
    else:
        steps.text(0.5, 0.5, "not measured (--quick)", ha="center", transform=steps.transAxes)
    steps.set(xlabel="integration tip error (mm)", ylabel="100-frame batch (ms)", title="poly2: integrator x steps")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_report(run: BenchRun, out: Path, command: str) -> list[Path]:
    """Write ``bench.json`` (metrics, skipped peers, notes, configuration, machine), ``bench.md`` and
    ``bench.png`` into ``out``; returns their paths."""
    out.mkdir(parents=True, exist_ok=True)
    document = {"format": BENCH_FORMAT, "date": datetime.date.today().isoformat(), "command": command,
                "machine": run.machine, "config": dataclasses.asdict(run.config), "metrics": run.metrics,
                "skipped": run.skipped, "notes": run.notes}
    write_json_atomically(document, out / "bench.json")
    (out / "bench.md").write_text(markdown(run, command))
    return [out / "bench.json", out / "bench.md", figure(run, out / "bench.png")]


def read_baseline(path: Path) -> dict:
    """A baseline file written by :func:`baseline_of` (``softshape bench --save-baseline``)."""
    try:
        baseline = json.loads(Path(path).read_text())
    except (OSError, ValueError) as error:
        raise InputError(f"cannot read the baseline: {error}", file=str(Path(path).absolute())) from None
    if not isinstance(baseline, dict) or baseline.get("format") != BASELINE_FORMAT:
        raise InputError(f"not a {BASELINE_FORMAT} file", file=str(Path(path).absolute()), key="format")
    return baseline
