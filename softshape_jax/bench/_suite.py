"""The benchmark suite: every measurement, on simulated BR2 data, as named metrics.

All on one simulated 10 x 10-pressure set (100 frames, 1 px edge noise) unless said otherwise:

- ``compile_cold_s``, ``compile_cached_s``: first call minus warm call of ``reconstruct`` in a fresh process, on an
  empty persistent cache and on the cache that run filled (``_compile``).
- ``batch_ms``, ``frames_per_s``, ``per_frame_ms``: the warm 100-frame batch (best of the repeats), and where its
  time goes, ``stage_constant_ms`` (grid search and ``pwc1`` solve), ``stage_screen_ms``, ``stage_final_ms``,
  ``stage_summary_ms``.
- ``one_thread_batch_ms``, ``threads_speedup`` (its time over the batch's): the warm batch with every call
  dispatched from one thread (``BatchPolicy(threads=1)``), where the default policy uses several.
- ``float32_batch_ms``, ``float32_speedup`` (float64's time over float32's), ``float32_tip_mm``,
  ``float32_tip_shift_max_mm`` (the largest tip distance from float64's solution), ``float32_worst_relative_cost``
  (the largest ``(float32 - float64) / float64`` final cost), ``float32_converged``: the warm batch in float32.
- ``devices_4_batch_ms``, ``devices_4_single_ms``, ``devices_4_speedup``: the warm batch with its frames over 4
  forced host devices and on one, in a fresh process (``_devices``; the forced devices share this machine's cores).
- ``track_median_ms``, ``track_p99_ms``: :class:`~softshape_jax.Tracker` steps over the grid walked back and forth
  (a video of slowly changing pressures), after a lap that warms up.
- ``image_to_shape_median_ms``, ``image_to_shape_p99_ms`` (with images): decode a JPEG, extract its edges, one
  tracker step, per frame of a rendered 4 x 4 sequence; ``extract_and_fit_median_ms``, ``..._p99_ms``: the same
  without the decoding (a camera hands over raw frames).
- ``masks_<cost>_frame_s`` and ``masks_<cost>_batch_s_per_frame`` (with masks; ``contour`` on silhouettes,
  ``centreline`` on 40 px strokes): a warm ``reconstruct`` of one two-view 2500 x 2500 mask frame of the simulated
  concentric-tube robot (:func:`~softshape_jax.simulation.simulate_tubes`, ``pwc:75,130``), reading the masks and
  extracting their centre lines and outlines included, and per frame of a batch of ``MASK_FRAMES``;
  ``masks_<cost>_backbone_mm`` (the batch's mean backbone error over its converged frames, every millimetre) and
  ``masks_<cost>_converged``.
- ``markers_contour_ms_per_frame``, ``markers_only_ms_per_frame`` (with images): the warm ``reconstruct`` of a
  rendered 4 x 4 set of 1280 x 960 frames with marker edges, with ``cost="markers+contour"`` (the outlines
  extracted from the images included) and with ``"markers"``, per frame.
- ``video_frames_per_s``, ``video_latency_p50_ms``, ``video_latency_p99_ms``, ``video_tip_mm``,
  ``video_converged`` (with video): :func:`~softshape_jax.video.track` over the simulated ``VIDEO_FRAMES``-frame
  1280 x 960 video (:func:`~softshape_jax.simulation.simulate_video`), end to end: decoding, extraction, tracker
  step and each frame's JSON line written; the rate after the first frame, latency from each frame's read to its
  estimate, mean tip error over the converged frames; ``video_smooth_jitter_ratio``: the tip's jitter (RMS of its
  second difference over consecutive converged frames) with ``smooth=True`` over without; ``video_contour_*``:
  the same with ``cost="markers+contour"`` (each frame's outline beside its markers).
- ``peer_<name>_ms_per_frame``, ``peer_<name>_speedup`` (the peer's time per frame over the package's in its
  100-frame batch), ``peer_<name>_costlier_frames`` (frames where the package's final cost exceeds the peer's by
  more than ``COST_TOLERANCE`` relative), ``peer_<name>_worse_frames`` (the peer's exceeds the package's),
  ``peer_<name>_worst_relative_cost`` (the largest ``(ours - peer) /
  peer``), ``peer_<name>_mean_cost`` and ``peer_<name>_package_mean_cost`` (on the peer's frames; see ``_peers``).
- ``size_<B>_ms_per_frame``, ``size_<B>_frames_per_s``, ``size_<B>_peak_mb_per_frame``: batches of ``B`` frames
  (the 100 tiled), up to what the memory allows, timed by the median of the repeats, and from 10^3 frames on by
  the median of ``FLATNESS_ROUNDS`` runs taken in turns (every size once a round: a slow minute of a shared machine
  falls on every size alike); the last is the growth of the process's peak resident memory over the sweep's start,
  per frame. ``size_flatness`` is the spread (max / min - 1) of the time per frame from 10^3 frames on.
  ``size_<B>_device_ms_per_frame`` (up to ``DEVICE_PROGRAM_MAX_SIZE`` frames): the same batch as one device
  program, the policy's other path.
- ``steps_<integrator>_<steps>_ms``, ``..._tip_mm``, ``..._integration_mm``: ``poly2`` (a smooth basis: a
  piecewise-constant one is integrated exactly by every rule) by each integrator and step count, warm batch time,
  mean tip error against the simulator's truth, and mean tip distance from the same coefficients integrated by
  ``magnus4`` on ``REFERENCE_STEPS`` steps (the integration error alone).
- ``basis_<name>_ms``, ``basis_<name>_tip_mm``: every basis's warm batch and mean tip error against the truth.
"""

from __future__ import annotations

import dataclasses
import json
import os
import platform
import resource
import statistics
import tempfile
import time
from pathlib import Path

import jax
import numpy as np

from .._errors import InputError
from ..io import load_dataset
from ..reconstruction import (
    MEMORY_FRACTION,
    BatchPolicy,
    ReconstructConfig,
    Tracker,
    available_memory,
    final_solve,
    grid_minima,
    make_problem,
    memory_estimate,
    screen,
    seeds,
    summarise_batch,
)
from ..simulation import (
    RigConfig,
    TubesConfig,
    VideoConfig,
    simulate,
    simulate_tubes,
    simulate_video,
    truth_tip_poses,
)
from ..video import tip_jitter_mm, track, tracked_to_file
from . import _peers
from ._compile import compile_seconds
from ._devices import sharded_batch
from ._timing import batch_ms, best_time

COST_TOLERANCE = 1e-9
"""Relative cost difference below which the package and a peer reached the same minimum (both stop on tolerances
of 1e-10)."""
REFERENCE_STEPS = 2000
FULL_SIZES = (1, 10, 100, 1000, 10_000, 100_000)
QUICK_SIZES = (100, 1000)
ALL_BASES = ("pwc1", "pwc2", "pwc3", "poly1", "poly2", "poly3", "cheb2", "fourier1", "lin3")
INTEGRATORS = ("poe", "magnus2", "magnus4")
STEPS = (10, 20, 50, 100, 200)
SHARDED_DEVICES = 4
DEVICE_PROGRAM_MAX_SIZE = 10_000
"""Largest batch of the scaling sweep also timed as one device program (``BatchPolicy(device_program=True)``)."""
MASK_FRAMES = 8
VIDEO_FRAMES = 300
"""The video stage's frames (10 s at 30 frames/s)."""
MASK_SEED = 5
MASK_BASIS = "pwc:75,130"
"""The masks stage's batch, shapes and basis (the tubes' transitions as knots)."""
FLATNESS_ROUNDS = 3
"""Runs of each batch size from 10^3 frames on, in turns, whose median ``size_flatness`` compares (measured: a
single run of 10^4 frames read 0.306 ms per frame in a sweep whose 10^3 and 10^5 read 0.208 and 0.247; the best
of five at 10^3 against single runs read 33 % where runs in turns read 0.30-0.33 against 0.30-0.31)."""


@dataclasses.dataclass(frozen=True)
class BenchConfig:
    """What the suite measures. :meth:`quick` is the subset for CI and the gate (no sweeps of integrators and
    bases, no images, scipy on a subset of frames).

    Attributes:
        basis: the basis of the headline numbers and the peers.
        grid: pressures per actuator of the simulated set (``grid^2`` frames).
        repeats: warm calls timed (the best counts).
        sizes: batch sizes of the scaling sweep, ascending.
        scipy_frames: frames the scipy peers solve (frame by frame they are slow); the JAX peers solve all.
        bases: bases of the basis sweep.
        integrators, steps: the integration sweep (``poly2``).
        images: measure image to shape on rendered images, and markers+contour on them.
        masks: measure the reconstruction from two-view masks of the concentric-tube robot.
        video: measure tracking a simulated video end to end.
        sequence_laps: timed laps of the tracking sequence.
        peers: the peers to run (``_peers.PEERS``).
    """

    basis: str = "pwc2"
    grid: int = 10
    repeats: int = 5
    sizes: tuple[int, ...] = FULL_SIZES
    scipy_frames: int = 100
    bases: tuple[str, ...] = ALL_BASES
    integrators: tuple[str, ...] = INTEGRATORS
    steps: tuple[int, ...] = STEPS
    images: bool = True
    masks: bool = True
    video: bool = True
    sequence_laps: int = 3
    peers: tuple[str, ...] = _peers.PEERS

    def __post_init__(self):
        unknown = sorted(set(self.peers) - set(_peers.PEERS))
        if unknown:
            raise InputError(f"unknown peers {unknown}; choose from {list(_peers.PEERS)}", key="peers")

    @classmethod
    def quick(cls, **changes) -> BenchConfig:
        """The quick subset (about a minute on two cores once the programs are in the persistent cache)."""
        return dataclasses.replace(cls(sizes=QUICK_SIZES, scipy_frames=20, bases=(), integrators=(), steps=(),
                                       images=False, masks=False, video=False, sequence_laps=1), **changes)


@dataclasses.dataclass(frozen=True)
class BenchRun:
    """What the suite found: named metrics, peers skipped (with why), notes, and the configuration."""

    metrics: dict
    skipped: dict
    notes: list
    config: BenchConfig
    machine: dict


def _tip_error_mm(result, truth: np.ndarray) -> float:
    return float(np.nanmean(np.linalg.norm(np.asarray(result.tip_pose)[:, :3, 3] - truth, axis=1)))


def _serpentine(grid: int) -> list[int]:
    """Frame indices of a ``grid x grid`` pressure set walked row by row, back and forth."""
    return [row * grid + (col if row % 2 == 0 else grid - 1 - col) for row in range(grid) for col in range(grid)]


def _percentiles(prefix: str, seconds: list[float]) -> dict:
    return {f"{prefix}_median_ms": 1e3 * statistics.median(seconds),
            f"{prefix}_p99_ms": 1e3 * float(np.percentile(seconds, 99))}


def _stages(dataset, basis: str, repeats: int) -> tuple[dict, np.ndarray]:
    """Where the warm batch's time goes (ms by stage), and the final solve's starts (the peers' starts)."""
    config = ReconstructConfig()
    problem, frames = make_problem(dataset, basis, config)
    sharding = config.batching.sharding()
    settings = dict(max_iterations=config.max_iterations, loss=config.loss, sharding=sharding,
                    threads=config.batching.host_threads())
    slotted = dict(settings, slot=config.batching.sizes(frames.pixels.shape[0])[1])
    found = best_time(lambda: seeds(problem, frames, grid_minima(problem, frames, lifts=config.lifts, loss=config.loss,
                                                             sharding=sharding), **slotted), repeats)
    constant, (candidates, distinct) = found
    screening, start = best_time(lambda: screen(problem, frames, candidates, distinct, **slotted), repeats)
    final, solution = best_time(lambda: final_solve(problem, frames, start, policy=config.batching, **slotted), repeats)
    summary, _ = best_time(lambda: summarise_batch(problem, solution, frames, loss=config.loss), repeats)
    return {"stage_constant_ms": 1e3 * constant, "stage_screen_ms": 1e3 * screening, "stage_final_ms": 1e3 * final,
            "stage_summary_ms": 1e3 * summary}, start


def _float32(dataset, basis: str, repeats: int, double, double_ms: float, truth: np.ndarray) -> dict:
    """The warm batch in float32 (``ReconstructConfig(dtype="float32")``) against float64's ``double``."""
    milliseconds, single = batch_ms(dataset, basis, repeats, dtype="float32")
    cost, reference = np.asarray(single.cost, np.float64), np.asarray(double.cost)
    relative = (cost - reference) / reference
    tip = np.asarray(single.tip_pose, np.float64)[:, :3, 3] - np.asarray(double.tip_pose)[:, :3, 3]
    return {"float32_batch_ms": milliseconds, "float32_speedup": double_ms / milliseconds,
            "float32_tip_mm": _tip_error_mm(single, truth),
            "float32_tip_shift_max_mm": float(np.nanmax(np.linalg.norm(tip, axis=1))),
            "float32_worst_relative_cost": float(np.max(relative)),
            "float32_converged": int(np.sum(np.asarray(single.converged)))}


def _tracking(dataset, basis: str, grid: int, laps: int) -> dict:
    tracker = Tracker(dataset, basis)
    pixels = np.where(np.asarray(dataset.observed)[..., None], np.asarray(dataset.observations), np.nan)
    order, seconds = _serpentine(grid), []
    for lap in range(laps + 1):  # the first lap warms up
        for index in order if lap % 2 == 0 else order[::-1]:
            began = time.perf_counter()
            jax.block_until_ready(tracker.step(pixels[index]).cost)
            if lap:
                seconds.append(time.perf_counter() - began)
    return _percentiles("track", seconds)


def _image_to_shape(folder: Path, basis: str, laps: int) -> dict:
    from ..extraction import extract_frame, read_image

    dataset = load_dataset(simulate(folder, RigConfig(grid=4, images=True, seed=21), force=True))
    tracker = Tracker(dataset, basis)
    base_px = np.asarray(dataset.camera.project(np.asarray(dataset.base_pose)[:3, 3]))
    order, seconds, after_decode = _serpentine(4), [], []
    for lap in range(laps + 1):
        for index in order:
            began = time.perf_counter()
            image = read_image(dataset.images[index], grey=True)
            decoded = time.perf_counter()
            frame = extract_frame(image, None, dataset.markers_s_mm, dataset.arm, base_px)
            jax.block_until_ready(tracker.step(np.where(frame.found[..., None], frame.edges, np.nan)).cost)
            if lap:
                seconds.append(time.perf_counter() - began)
                after_decode.append(time.perf_counter() - decoded)
    return {**_percentiles("image_to_shape", seconds), **_percentiles("extract_and_fit", after_decode)}


def _markers_contour(folder: Path, basis: str, repeats: int) -> dict:
    """``markers_contour_ms_per_frame`` and ``markers_only_ms_per_frame`` on the rendered set in ``folder``."""
    dataset = load_dataset(folder)
    per_frame = {cost: batch_ms(dataset, basis, repeats, cost=cost)[0] / dataset.num_frames
                 for cost in ("markers+contour", "markers")}
    return {"markers_contour_ms_per_frame": per_frame["markers+contour"],
            "markers_only_ms_per_frame": per_frame["markers"]}


def _masks(folder: Path, repeats: int) -> dict:
    """The ``masks_*`` metrics (module docstring)."""
    metrics = {}
    for kind, cost in (("silhouette", "contour"), ("centreline", "centreline")):
        sets = {count: load_dataset(simulate_tubes(folder / f"{kind}_{count}", TubesConfig(
            frames=count, masks=kind, seed=MASK_SEED))) for count in (1, MASK_FRAMES)}
        one, _ = batch_ms(sets[1], MASK_BASIS, repeats, cost=cost)
        batch, result = batch_ms(sets[MASK_FRAMES], MASK_BASIS, repeats, cost=cost)
        frames = json.loads((folder / f"{kind}_{MASK_FRAMES}" / "truth.json").read_text())["frames"]
        s = np.asarray(frames[0]["backbone_s_mm"])
        errors = np.linalg.norm(np.asarray(result.poses(s))[..., :3, 3]
                                - np.array([frame["backbone_mm"] for frame in frames]), axis=-1)
        converged = np.asarray(result.converged)
        metrics.update({f"masks_{cost}_frame_s": one / 1e3,
                        f"masks_{cost}_batch_s_per_frame": batch / 1e3 / MASK_FRAMES,
                        f"masks_{cost}_backbone_mm": float(errors[converged].mean()) if converged.any() else np.nan,
                        f"masks_{cost}_converged": int(converged.sum())})
    return metrics


def _video(folder: Path, basis: str) -> dict:
    """The ``video_*`` metrics (module docstring)."""
    simulate_video(folder, VideoConfig(frames=VIDEO_FRAMES), force=True)
    truth = truth_tip_poses(folder / "truth.json", [str(k) for k in range(VIDEO_FRAMES)])[:, :3, 3]
    runs = {}
    for name, options in {"plain": {}, "smooth": dict(smooth=True), "contour": dict(cost="markers+contour")}.items():
        frames, stats = tracked_to_file(track(folder / "video.mp4", folder, basis, **options), folder / "track.jsonl")
        tips, reported = np.array([f.tip_pose[:3, 3] for f in frames]), np.array([f.converged for f in frames])
        runs[name] = dict(stats=stats, tips=tips, reported=reported, jitter=tip_jitter_mm(tips, reported))
    metrics = {}
    for name, prefix in (("plain", "video"), ("contour", "video_contour")):
        run, stats = runs[name], runs[name]["stats"]
        metrics.update({f"{prefix}_frames_per_s": stats.frames_per_s, f"{prefix}_latency_p50_ms": stats.latency_ms(50),
                        f"{prefix}_latency_p99_ms": stats.latency_ms(99),
                        f"{prefix}_tip_mm": float(np.linalg.norm(run["tips"] - truth, axis=1)[run["reported"]].mean()),
                        f"{prefix}_converged": int(run["reported"].sum())})
    return {**metrics, "video_smooth_jitter_ratio": runs["smooth"]["jitter"] / runs["plain"]["jitter"]}


def _peer_metrics(name: str, run: _peers.PeerRun, ours: np.ndarray, per_frame_ms: float) -> dict:
    ours = ours[: run.costs.size]
    relative = (ours - run.costs) / run.costs
    peer_ms = 1e3 * run.seconds / run.costs.size
    return {f"peer_{name}_ms_per_frame": peer_ms, f"peer_{name}_speedup": peer_ms / per_frame_ms,
            f"peer_{name}_costlier_frames": int(np.sum(relative > COST_TOLERANCE)),
            f"peer_{name}_worse_frames": int(np.sum(relative < -COST_TOLERANCE)),
            f"peer_{name}_worst_relative_cost": float(np.max(relative)),
            f"peer_{name}_mean_cost": float(np.mean(run.costs)), f"peer_{name}_package_mean_cost": float(np.mean(ours)),
            f"peer_{name}_frames": int(run.costs.size)}


def _peers_of(dataset, basis: str, start: np.ndarray, ours: np.ndarray, per_frame_ms: float,
              config: BenchConfig) -> tuple[dict, dict]:
    problem, frames = make_problem(dataset, basis, ReconstructConfig())
    subset = _peers.frame_list(frames, min(config.scipy_frames, frames.pixels.shape[0]))
    runs = {"scipy_fd": lambda: _peers.scipy_fd(problem, subset, start),
            "scipy_exact": lambda: _peers.scipy_exact(problem, subset, start),
            "optimistix": lambda: _peers.optimistix_lm(problem, frames, start, config.repeats),
            "plain_lm": lambda: _peers.plain_lm(problem, frames, config.repeats)}
    metrics, skipped = {"package_mean_cost": float(np.mean(ours))}, {}
    for name, run in runs.items():
        if name not in config.peers:
            skipped[name] = "not asked for"
        elif (outcome := run()) is None:
            skipped[name] = "optimistix is not installed (pip install 'softshape-jax[peers]')"
        else:
            metrics.update(_peer_metrics(name, outcome, ours, per_frame_ms))
    return metrics, skipped


def _peak_rss_bytes() -> int:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024  # Linux reports kilobytes


def _sizes(dataset, basis: str, sizes: tuple[int, ...], repeats: int) -> tuple[dict, list]:
    """The scaling sweep; stops (with a note) before a size whose estimated memory exceeds what is available."""
    metrics, notes = {}, []
    config = ReconstructConfig()
    problem, frames = make_problem(dataset, basis, config)
    count = frames.pixels.shape[0]
    per_frame_bytes = sum(np.asarray(leaf).nbytes for leaf in frames[:4]) / count
    floor = _peak_rss_bytes()
    settings = dict(arm=dataset.arm, camera=dataset.camera, markers_s_mm=dataset.markers_s_mm,
                    base_pose=dataset.base_pose)
    per_frame, in_turns = {}, []  # ms per frame by size; the sizes the flatness compares, with their frames
    for size in sizes:
        chunk, slot = config.batching.sizes(size)
        needed = (memory_estimate(problem, chunk, slot, threads=config.batching.host_threads())
                  + 4 * size * per_frame_bytes)
        if needed > MEMORY_FRACTION * available_memory():
            notes.append(f"batch sizes from {size} frames skipped: about {needed / 1e9:.2g} GB needed, more than "
                         f"{MEMORY_FRACTION:.0%} of the memory available")
            break
        tiled = np.arange(size) % count
        observations = np.where(np.asarray(dataset.observed)[tiled][..., None], dataset.observations[tiled], np.nan)
        # Sizes with the same chunk and slot make calls of the same shapes (chunks padded): compiled once.
        compiled = any(config.batching.sizes(s) == (chunk, slot) for s in sizes[:sizes.index(size)])
        timing = dict(compiled=compiled, statistic=statistics.median)
        milliseconds, _ = batch_ms(observations, basis, repeats if size < 1000 else 1, **timing, **settings)
        per_frame[size] = [milliseconds / size]
        if size >= 1000:
            in_turns.append((size, observations))
        metrics[f"size_{size}_peak_mb_per_frame"] = max(_peak_rss_bytes() - floor, 0) / 1e6 / size
        if size <= DEVICE_PROGRAM_MAX_SIZE:  # the policy's other path, for the crossover
            on_device = dataclasses.replace(config.batching, device_program=True)
            milliseconds, _ = batch_ms(observations, basis, repeats if size <= 1000 else 1, batching=on_device,
                                       **timing, **settings)
            metrics[f"size_{size}_device_ms_per_frame"] = milliseconds / size
    for _ in range(FLATNESS_ROUNDS - 1):
        for size, observations in in_turns:
            per_frame[size].append(batch_ms(observations, basis, 1, compiled=True, **settings)[0] / size)
    for size, values in per_frame.items():
        milliseconds = statistics.median(values)
        metrics[f"size_{size}_ms_per_frame"], metrics[f"size_{size}_frames_per_s"] = milliseconds, 1e3 / milliseconds
    large = [metrics[f"size_{size}_ms_per_frame"] for size, _ in in_turns]
    if len(large) > 1:
        metrics["size_flatness"] = max(large) / min(large) - 1.0
    return metrics, notes


def _integration(dataset, truth: np.ndarray, config: BenchConfig) -> dict:
    from ..model import forward, make_model

    metrics = {}
    for integrator in config.integrators:
        for steps in config.steps:
            milliseconds, result = batch_ms(dataset, "poly2", config.repeats, integrator=integrator, steps=steps)
            reference = make_model(dataset.arm, result.model.basis, dataset.camera, [dataset.arm.length_mm],
                                   steps=REFERENCE_STEPS)
            tips = np.asarray(forward(reference, np.nan_to_num(result.coefficients), result.base_pose).poses)
            drift = np.linalg.norm(tips[:, -1, :3, 3] - np.asarray(result.tip_pose)[:, :3, 3], axis=1)
            key = f"steps_{integrator}_{steps}"
            metrics.update({f"{key}_ms": milliseconds, f"{key}_tip_mm": _tip_error_mm(result, truth),
                            f"{key}_integration_mm": float(np.mean(drift))})
    return metrics


def _bases(dataset, truth: np.ndarray, config: BenchConfig) -> dict:
    metrics = {}
    for name in config.bases:
        milliseconds, result = batch_ms(dataset, name, config.repeats)
        metrics.update({f"basis_{name}_ms": milliseconds, f"basis_{name}_tip_mm": _tip_error_mm(result, truth)})
    return metrics


def machine() -> dict:
    """Where the suite ran: platform, CPUs, the threads that dispatch a stage's calls, JAX and its backend."""
    return {"platform": platform.platform(), "cpus": os.cpu_count(), "threads": BatchPolicy().host_threads(),
            "python": platform.python_version(), "jax": jax.__version__, "backend": jax.default_backend(),
            "device": str(jax.devices()[0])}


def run_suite(config: BenchConfig = BenchConfig(), *, progress=print) -> BenchRun:
    """Run every measurement of ``config`` (see the module docstring); ``progress`` gets a line per stage.

    The cold compile runs in a subprocess on an empty persistent cache; the in-process measurements use whatever
    cache this process has (the command line's, ``$SOFTSHAPE_CACHE_DIR``), so a second run compiles little.
    """
    metrics, notes = {}, []
    with tempfile.TemporaryDirectory(prefix="softshape-bench-") as scratch:
        scratch = Path(scratch)
        folder = simulate(scratch / "rig", RigConfig(grid=config.grid))
        dataset = load_dataset(folder)
        truth = truth_tip_poses(folder / "truth.json", dataset.frame_ids)[:, :3, 3]
        count = dataset.num_frames
        progress(f"compile: cold, then from the persistent cache ({count} frames, {config.basis})")
        metrics["compile_cold_s"] = compile_seconds(folder, config.basis, scratch / "cache")
        metrics["compile_cached_s"] = compile_seconds(folder, config.basis, scratch / "cache")

        progress(f"warm {count}-frame batch and its stages")
        milliseconds, result = batch_ms(dataset, config.basis, config.repeats)
        metrics.update({"frames": count, "batch_ms": milliseconds, "per_frame_ms": milliseconds / count,
                        "frames_per_s": 1e3 * count / milliseconds, "tip_mm": _tip_error_mm(result, truth)})
        threads = BatchPolicy().host_threads()
        if threads > 1:
            progress("the warm batch dispatched from one thread")
            one_thread, _ = batch_ms(dataset, config.basis, config.repeats, batching=BatchPolicy(threads=1))
            metrics.update({"one_thread_batch_ms": one_thread, "threads_speedup": one_thread / milliseconds})
        stages, start = _stages(dataset, config.basis, config.repeats)
        metrics.update(stages)
        progress("the warm batch in float32")
        metrics.update(_float32(dataset, config.basis, config.repeats, result, milliseconds, truth))
        progress(f"the warm batch over {SHARDED_DEVICES} forced host devices and on one (a fresh process)")
        metrics.update(sharded_batch(folder, config.basis, SHARDED_DEVICES, config.repeats))

        progress("tracking latency over a sequence")
        metrics.update(_tracking(dataset, config.basis, config.grid, config.sequence_laps))
        if config.images:
            progress("image to shape on rendered images")
            metrics.update(_image_to_shape(scratch / "images", config.basis, config.sequence_laps))
            progress("markers+contour on the rendered images")
            metrics.update(_markers_contour(scratch / "images", config.basis, config.repeats))
        if config.masks:
            progress(f"two-view 2500 x 2500 masks of a concentric-tube robot (1 and {MASK_FRAMES} frames)")
            metrics.update(_masks(scratch / "tubes", min(config.repeats, 2)))

        if config.video:
            progress(f"tracking a {VIDEO_FRAMES}-frame 1280 x 960 video end to end, then with smoothing and with "
                     f"each frame's outline")
            metrics.update(_video(scratch / "video", config.basis))

        progress(f"peers (scipy on {min(config.scipy_frames, count)} frames, the JAX peers on {count})")
        peer_metrics, skipped = _peers_of(dataset, config.basis, start, np.asarray(result.cost),
                                          metrics["per_frame_ms"], config)
        metrics.update(peer_metrics)
        notes += [f"{_peers.DESCRIPTIONS[name]}: skipped, {why}" for name, why in skipped.items()]

        progress(f"batch sizes {', '.join(map(str, config.sizes))}")
        size_metrics, size_notes = _sizes(dataset, config.basis, config.sizes, config.repeats)
        metrics.update(size_metrics)
        notes += size_notes
        if config.integrators and config.steps:
            progress("integrators x steps (poly2)")
            metrics.update(_integration(dataset, truth, config))
        if config.bases:
            progress(f"bases {', '.join(config.bases)}")
            metrics.update(_bases(dataset, truth, config))
    return BenchRun(metrics, skipped, notes, config, machine())
