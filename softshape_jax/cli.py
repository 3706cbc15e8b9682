"""``softshape``: the command line. It parses arguments, calls the library and prints; nothing else.

The library (and with it JAX and numpy) is imported inside the commands, so ``--help`` answers at once.

Every refusal of bad input is one line on stderr and exit status 2; nothing is half-written.

Compiled programs are kept between runs in a persistent XLA cache (``$SOFTSHAPE_CACHE_DIR``, default
``~/.cache/softshape-jax``; set it empty to turn the cache off): a cold run spends most of its first seconds
compiling, a warm one loads the programs instead.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import signal
import sys
import threading
import time
from pathlib import Path

from ._errors import InputError

NOTES_SHOWN = 5
"""Frames whose masks' notes `reconstruct` prints when it fits masks alone (the results file has every one)."""


def _fit_masks(dataset, chosen, config, prior):
    """``--cost centreline`` (or ``contour`` in several cameras): every view's centre line (and outline) found,
    its notes printed (a few frames' worth), then fitted; returns the result and each frame's report for the
    results file."""
    from .reconstruction import checked_for_masks, curve_reports, reconstruct_from_masks, view_curves

    if prior is not None:
        raise InputError(f"--prior is not used with --cost {config.cost} from masks", key="prior")
    checked_for_masks(dataset, config)
    curves = view_curves(dataset, outlines=config.cost == "contour", progress=_interactive())
    reports = curve_reports(dataset, curves)
    noted = [(frame_id, report["note"]) for frame_id, report in zip(dataset.frame_ids, reports, strict=True)
             if report]
    for frame_id, note in noted[:NOTES_SHOWN]:
        print(f"  {frame_id}: {note}")
    if len(noted) > NOTES_SHOWN:
        print(f"  and {_counted(len(noted) - NOTES_SHOWN, 'more frame')} with notes (the results' extraction)")
    return reconstruct_from_masks(dataset, chosen, config, curves), reports


def _reconstruct_and_report(dataset, out: Path, args: argparse.Namespace) -> None:
    import numpy as np

    from .io import write_results, write_results_csv
    from .model import basis as make_basis
    from .reconstruction import check_contour_cost, fits_masks, needed_extraction, reconstruct

    _check_output_file(out, dataset.input_files)
    if dataset.base_pose is None:
        raise InputError("base_pose is null: the camera-from-base pose is unknown. Calibrate it from the frames "
                         "first (softshape calibrate DATASET --out CALIBRATED) and reconstruct CALIBRATED",
                         file=str(dataset.file), key="base_pose")
    chosen = make_basis(args.basis, dataset.arm)
    overlay = Path(args.overlay) if getattr(args, "overlay", None) else None
    figures = Path(args.figures) if getattr(args, "figures", None) else None
    for folder, flag in ((overlay, "--overlay"), (figures, "--figures")):
        if folder is not None:
            _check_output_folder(folder, [dataset.path], flag)
    if overlay is not None and not dataset.pictured.any():
        raise InputError("--overlay draws on the frames' images or masks, and no frame has one (--figures draws "
                         "the shapes without them)", file=str(dataset.file))
    config = _reconstruct_config(args)
    check_contour_cost(dataset, config.cost)
    prior = _checked_prior(args, dataset, chosen)
    start = time.perf_counter()
    outlines = None
    overlaid = overlay is not None or (figures is not None and dataset.pictured.any())  # (they draw the outline)
    from_masks = fits_masks(dataset, config.cost)
    extraction = None if from_masks else needed_extraction(
        dataset, outlines=args.cost != "markers" or overlaid, progress=_interactive())
    if extraction is not None:
        dataset = extraction.dataset
        _report_extraction(extraction)
        outlines = extraction.outlines
    reports = [frame.get("extraction") for frame in dataset.raw["frames"]]
    if from_masks:
        result, reports = _fit_masks(dataset, chosen, config, prior)
    else:
        result = reconstruct(dataset, chosen, config, outlines=outlines if args.cost != "markers" else None,
                             prior=prior)
    result.coefficients.block_until_ready()
    elapsed = time.perf_counter() - start
    import jax

    if jax.process_index() != 0:  # several processes: process 0 writes and reports for all
        return
    about_prior = None if prior is None else {"file": str(Path(args.prior).resolve()), "kernel": prior.kernel,
                                              "inputs": list(prior.input_names)}
    if getattr(args, "format", "json") == "csv":  # (demo writes JSON)
        write_results_csv(result, out, dataset.frame_ids, chosen.name)
    else:
        write_results(result, out, dataset.frame_ids, chosen.name, extraction=reports, prior=about_prior)
    converged = result.converged
    rms = np.asarray(result.rms_px)
    quality = f"median RMS {float(np.nanmedian(rms[converged])):.3f} px" if converged.any() else "no RMS"
    print(f"{_counted(dataset.num_frames, 'frame')}, {int(converged.sum())} converged, {quality}, "
          f"{elapsed:.2f} s solving, {time.perf_counter() - args.started:.2f} s in all (basis {chosen.name}, "
          f"{chosen.num_coefficients} coefficients, cost {args.cost}, {_devices(config)}) -> {out}")
    if prior is not None:
        print(f"  {_counted(int(np.sum(result.prior_determined)), 'frame')} determined by the prior on "
              f"{', '.join(prior.input_names)} where the image alone is not")
    flagged = [(i, s) for i, s in zip(dataset.frame_ids, result.status_names, strict=True) if s != "converged"]
    for frame_id, status in flagged[:10]:
        print(f"  frame {frame_id}: {status}")
    if len(flagged) > 10:
        print(f"  ... and {len(flagged) - 10} more frames not converged")
    unmarked = not np.any(dataset.observed)
    if unmarked and args.cost == "markers" and dataset.pictured.any():
        print("  no marker edge was seen in any frame: --cost contour fits the arm's outline in the images or "
              "masks instead")
    if overlay is not None:
        _write_overlays(dataset, overlay, extraction.frames if extraction else None, result)
    if figures is not None:
        from .evaluation import backbones_figure

        shapes = backbones_figure(result, dataset.arm.length_mm, figures / "shapes_3d.png", title=chosen.name)
        print(f"wrote {shapes}")
        if dataset.pictured.any():
            _write_overlays(dataset, figures / "overlays", extraction.frames if extraction else None, result)


def _counted(count: int, noun: str) -> str:
    """``1 frame``, ``2 frames``."""
    return f"{count} {noun}{'' if count == 1 else 's'}"


def _devices(config) -> str:
    """What a run's compiled calls were spread over, for its summary line (``on 4 cpu devices``)."""
    import jax

    count, processes = config.batching.num_devices, jax.process_count()
    return (f"on {count} {jax.default_backend()} device{'s' if count > 1 else ''}"
            + (f" in {processes} processes" if processes > 1 else ""))


def _checked_prior(args: argparse.Namespace, dataset, chosen):
    """The ``--prior`` file, read and checked against the basis, the arm and every frame's inputs before any work;
    None without one."""
    if not getattr(args, "prior", None):
        return None
    from .prior import check_prior, frame_inputs, load_prior

    prior = load_prior(args.prior)
    check_prior(prior, chosen, dataset.arm, file=args.prior)
    frame_inputs(prior, dataset.inputs, dataset.frame_ids, file=dataset.file)
    return prior


def _cmd_fit_prior(args: argparse.Namespace) -> None:
    import numpy as np

    from .io import load_dataset
    from .model import basis as make_basis
    from .prior import save_prior
    from .reconstruction import fit_prior

    dataset = load_dataset(args.dataset)
    out = Path(args.out)
    _check_output_file(out, [*dataset.input_files, *([args.results] if args.results else [])])
    if args.results is None and dataset.base_pose is None:
        raise InputError("base_pose is null: calibrate the dataset first (softshape calibrate), or pass --results",
                         file=str(dataset.file), key="base_pose")
    chosen = make_basis(args.basis, dataset.arm)
    start = time.perf_counter()
    prior, frame_ids = fit_prior(dataset, chosen, _reconstruct_config(args), results=args.results,
                                 kernel=args.kernel, degree=args.degree)
    about = {"dataset": str(dataset.path), "results": str(Path(args.results).resolve()) if args.results else None,
             "frames": len(frame_ids)}
    save_prior(out, prior, frame_ids=frame_ids, about=about)
    lengths = ", ".join(f"{name} {value:.3g}" for name, value in zip(
        prior.input_names, np.exp(np.asarray(prior.log_lengthscales)), strict=True))
    hyper = (f"lengthscales (standardised) {lengths}, noise ratio {float(np.exp(prior.log_noise)):.3g}"
             if prior.kernel == "rbf" else f"degree {prior.degree}, signal {float(np.exp(prior.log_signal)):.3g}")
    print(f"fitted a {prior.kernel} prior from {', '.join(prior.input_names)} to {chosen.name}'s "
          f"{chosen.num_coefficients} coefficients on {len(frame_ids)} of {dataset.num_frames} frames in "
          f"{time.perf_counter() - start:.1f} s ({hyper}) -> {out}")


def _reconstruct_config(args: argparse.Namespace):
    """The ReconstructConfig of ``solver_options``; options left out keep its defaults: one default, in one
    place."""
    from .reconstruction import ReconstructConfig

    given = {name: value for name, value in (("loss_scale", args.loss_scale),
                                             ("memory_limit_gb", getattr(args, "memory_limit", None)))
             if value is not None}
    return ReconstructConfig(integrator=args.integrator, steps=args.steps, loss=args.loss, cost=args.cost,
                             max_iterations=args.max_iterations, dtype=args.dtype, progress=_interactive(), **given)


def _interactive() -> bool:
    """Progress bars on a terminal only: a redirected log gets no bar redraws. Every command's library call takes
    this as its ``progress`` flag (``ReconstructConfig.progress`` for the reconstruction)."""
    return sys.stderr.isatty()


def _report_extraction(extraction) -> None:
    """What the images gave in this run: frames extracted and markers found (camera by camera where there are
    several, from the frames' reports), outlines found, and the (first camera's) frames whose extraction fell
    short."""
    dataset = extraction.dataset
    frame_ids = dataset.frame_ids
    filled = [(i, f) for i, f, taken in zip(frame_ids, extraction.frames, extraction.filled, strict=True) if taken]
    outlined = sum(f is not None and f.outline is not None for f in extraction.frames)
    for camera, extracted in zip(dataset.camera_ids or (None,), extraction.filled_views, strict=True):
        frames = [frame for frame, done in zip(dataset.raw["frames"], extracted, strict=True) if done]
        reports = [frame["extraction"] if camera is None else frame["views"][camera]["extraction"] for frame in frames]
        if reports:
            found, total = sum(report["markers_found"] for report in reports), len(reports) * dataset.num_markers
            source = "its image" if len(reports) == 1 else "their images"
            print(("" if camera is None else f"camera {camera}: ")
                  + f"extracted {_counted(len(reports), 'frame')} from {source}: {found} of {total} markers found")
    if outlined > len(filled):
        print(f"outlines of {_counted(outlined, 'frame')} from their images or masks")
    flagged = [(i, f) for i, f in zip(frame_ids, extraction.frames, strict=True)
               if f is not None and f.status != "ok"] + [(i, f) for i, f in filled if f.status == "ok" and f.note]
    for frame_id, frame in flagged[:10]:
        print(f"  frame {frame_id}: {frame.status}" + (f" ({frame.note})" if frame.note else ""))
    if len(flagged) > 10:
        print(f"  ... and {len(flagged) - 10} more frames with markers missing")


def _write_overlays(dataset, folder: Path, frames, result=None) -> None:
    """One PNG per frame that has an image or a mask: the picture, the detected outline, the markers and (with
    ``result``) the fitted envelope."""
    import numpy as np
    from tqdm.auto import tqdm

    from .extraction import draw_overlay, read_image, write_png
    from .model import silhouette

    folder.mkdir(parents=True, exist_ok=True)
    size = (dataset.camera.width, dataset.camera.height)
    envelopes = None
    if result is not None:
        s_mm = np.linspace(0.0, dataset.arm.length_mm, 60)
        envelopes = np.asarray(dataset.camera.project(
            silhouette(result.poses(s_mm), dataset.arm.section_radii(s_mm))))
    pictured = np.flatnonzero(dataset.pictured)
    for index in tqdm(pictured, desc="overlay", unit="frame", disable=not _interactive()):
        frame = frames[index] if frames else None
        image = read_image(dataset.images[index] or dataset.masks[index])
        caption = dataset.frame_ids[index]
        if result is not None:
            caption += f"  {result.status_names[index]}, RMS {float(result.rms_px[index]):.2f} px"
        picture = draw_overlay(image, size, outline=None if frame is None else frame.outline,
                               edges=dataset.observations[index], found=dataset.observed[index],
                               envelope=None if envelopes is None else envelopes[index], caption=caption)
        write_png(picture, folder / f"{dataset.frame_ids[index]}.png")
    print(f"wrote {_counted(len(pictured), 'overlay')} to {folder}")


def _cmd_extract(args: argparse.Namespace) -> None:
    from .extraction import ExtractConfig, extract
    from .io import load_dataset, save_dataset

    dataset = load_dataset(args.dataset)
    out, overlay = Path(args.out), Path(args.overlay) if args.overlay else None
    for folder, flag in ((out, "--out"), (overlay, "--overlay")):
        if folder is not None:
            _check_output_folder(folder, [dataset.path], flag)
    start = time.perf_counter()
    extraction = extract(dataset, ExtractConfig(band_mm=args.band_mm), replace=args.replace,
                         progress=_interactive())
    elapsed = time.perf_counter() - start
    written = save_dataset(extraction.dataset, out, files="reference")
    _report_extraction(extraction)
    print(f"{elapsed:.2f} s -> {written / 'dataset.json'}")
    if overlay is not None:
        _write_overlays(extraction.dataset, overlay, extraction.frames)


def _cmd_reconstruct(args: argparse.Namespace) -> None:
    _join_processes(args)
    from .io import load_dataset

    dataset = load_dataset(args.dataset)  # a missing or malformed input is named before any output is
    _reconstruct_and_report(dataset, Path(args.out) if args.out else dataset.path / f"results.{args.format}", args)


def _join_processes(args: argparse.Namespace) -> None:
    """With ``--coordinator --num-processes --process-id`` (all three or none), join the other processes before
    any computation (:func:`~softshape_jax.reconstruction.join_processes`)."""
    given = {"--coordinator": args.coordinator, "--num-processes": args.num_processes,
             "--process-id": args.process_id}
    if all(value is None for value in given.values()):
        return
    missing = [flag for flag, value in given.items() if value is None]
    if missing:
        raise InputError(f"--coordinator, --num-processes and --process-id go together: {', '.join(missing)} "
                         "missing (give the same --coordinator and --num-processes to every process)")
    if args.process_id >= args.num_processes:
        raise InputError(f"--process-id {args.process_id} is not one of the {args.num_processes} processes "
                         f"(0 .. {args.num_processes - 1})")
    host, _, port = args.coordinator.rpartition(":")
    if not host or not port.isdigit():
        raise InputError(f"--coordinator {args.coordinator!r}: expected HOST:PORT (process 0's address)")
    from .reconstruction import join_processes

    join_processes(args.coordinator, args.num_processes, args.process_id)


def _cmd_demo(args: argparse.Namespace) -> None:
    from .io import demo_folder, load_dataset

    folder, out = demo_folder(), Path(args.out)
    _check_output_folder(out)
    print(f"Reconstructing the bundled simulated BR2 example ({folder.name}) with basis {args.basis}")
    out.mkdir(parents=True, exist_ok=True)
    _reconstruct_and_report(load_dataset(folder), out / "results.json", args)
    _report_truth(folder / "truth.json", out / "results.json")


def _check_output_file(out: Path, inputs=()) -> None:
    """Refuse, before any work, an output file that is a folder, would replace an input of the run, or lies in a
    folder that is missing or cannot be written."""
    if out.is_dir():
        raise InputError("is a folder: --out takes the path of the file to write", file=out)
    if any(out.resolve() == Path(p).resolve() for p in inputs):
        raise InputError("--out would overwrite an input of this run", file=out)
    if not out.parent.is_dir():
        raise InputError("the folder for --out does not exist", file=out.parent)
    _check_writable(out.parent)


def _check_output_folder(out: Path, inputs=(), flag: str = "--out") -> None:
    """Refuse, before any work, an output folder (the option ``flag``'s) that is a file, is or holds an input
    folder, lies in a folder that is missing (a mistyped path is not created), or cannot be created or
    written."""
    resolved = out.resolve()
    for folder in inputs:
        folder = Path(folder).resolve()
        if resolved == folder or resolved in folder.parents:
            raise InputError(f"{flag} would replace the input folder of this run", file=out)
    existing = next(p for p in (resolved, *resolved.parents) if p.exists())
    if not existing.is_dir():
        raise InputError(f"a file is in the way: {flag} takes a folder", file=existing)
    if existing not in (resolved, resolved.parent):
        raise InputError(f"the folder for {flag} does not exist", file=resolved.parent)
    _check_writable(existing)


def _check_writable(folder: Path) -> None:
    """Refuse a folder in which no file can be created (read-only, immutable, full), by trying to create one."""
    import tempfile

    try:
        with tempfile.TemporaryFile(dir=folder):
            pass
    except OSError as error:
        raise InputError(f"cannot write here ({error.strerror})", file=folder) from None


def _report_truth(truth_path: Path, results_path: Path) -> None:
    """Tip error of the written results against the simulator's truth."""
    import json

    import numpy as np

    truth_frames = json.loads(truth_path.read_text(encoding="utf-8-sig"))["frames"]
    truth = {f["id"]: np.asarray(f["tip_pose"]) for f in truth_frames}
    frames = json.loads(results_path.read_text(encoding="utf-8-sig"))["frames"]
    errors = [np.linalg.norm(np.asarray(f["tip_pose"])[:3, 3] - truth[f["id"]][:3, 3])
              for f in frames if f["tip_pose"] is not None]
    print(f"tip position error against the truth: mean {np.mean(errors):.2f} mm, max {np.max(errors):.2f} mm")


def _cmd_calibrate(args: argparse.Namespace) -> None:
    from .calibration import calibrate
    from .io import load_dataset, save_dataset, write_json_atomically

    dataset = load_dataset(args.dataset)
    _check_output_folder(Path(args.out), [dataset.path])
    start = time.perf_counter()
    found = calibrate(dataset, args.basis, _reconstruct_config(args), progress=_interactive())
    poses = list(found.camera_poses.values()) if found.camera_poses else [found.base_pose]
    out = save_dataset(dataset.with_base_poses(poses), args.out)
    write_json_atomically(found.to_json(), out / "calibration.json")
    tracker = (f", tracker tip-edge RMS {found.tracker_rms_px:.3f} px" if found.X_mag_cam is not None
               else ", no tracker data")
    print(f"calibrated {_counted(dataset.num_frames, 'frame')} in {time.perf_counter() - start:.1f} s: base fit RMS "
          f"{found.base_rms_px:.3f} px{tracker} -> {out / 'dataset.json'}, {out / 'calibration.json'}")


def _cmd_evaluate(args: argparse.Namespace) -> None:
    from .evaluation import evaluate_to_folder
    from .model import split_basis_names

    bases = list(dict.fromkeys(split_basis_names(args.bases)))  # once each; pwc:K1,K2 keeps its knots
    _check_output_folder(Path(args.out), [Path(args.dataset) if Path(args.dataset).is_dir() else
                                          Path(args.dataset).parent])
    evaluation, out = evaluate_to_folder(args.dataset, bases, args.out, truth_path=args.truth,
                                         calibration_basis=args.calibration_basis, config=_reconstruct_config(args),
                                         progress=_interactive())
    print((out / "table.md").read_text(), end="")
    print(f"wrote {out / 'table.md'}, {out / 'table.json'} and {len(list(out.glob('*.png')))} figures "
          f"(region A: {int(evaluation.region_a.sum())} of {evaluation.region_a.size} frames)")
    if args.truth:
        for row in evaluation.rows:
            truth = row["truth_all"]
            print(f"  {row['basis']}: against the truth E1 {truth['E1_mean']:.2f} ± {truth['E1_std']:.2f} mm, "
                  f"E2 {truth['E2_mean']:.2f} ± {truth['E2_std']:.2f} deg")


def _cmd_simulate(args: argparse.Namespace) -> None:
    from .simulation import RigConfig, TubesConfig, VideoConfig, simulate, simulate_tubes, simulate_video

    _check_output_folder(Path(args.out), flag="OUT")
    only = {"br2": ("grid", "markers", "noise", "dropout", "profile", "images", "image_noise", "video"),
            "tubes": ("frames", "masks", "line_width")}

    def given(names):
        return [name for name in names if getattr(args, name) is not None and getattr(args, name) is not False]

    for robot, names in only.items():
        # --frames is the tubes' frame count, and the video's
        refused = [name for name in given(names) if not (args.video and name == "frames")]
        if args.robot != robot and refused:
            flag = "--" + refused[0].replace("_", "-")
            raise InputError(f"{flag} is an option of --robot {robot}, not of --robot {args.robot}")
    not_video = given(("grid", "dropout", "profile", "images", "cameras")) if args.video else []
    if not_video:
        raise InputError(f"--{not_video[0]} is not an option of --video")

    def chosen(name, default):
        return default if getattr(args, name) is None else getattr(args, name)

    if args.video:
        video = VideoConfig(frames=chosen("frames", 300), markers=chosen("markers", 7),
                            pixel_noise=chosen("noise", 1.0), image_noise=chosen("image_noise", 3.0), seed=args.seed)
        out = simulate_video(args.out, video, force=args.force, progress=_interactive())
        print(f"wrote {video.frames} video frames to {out / 'video.mp4'} (rig in {out / 'dataset.json'}, truth in "
              f"{out / 'truth.json'})")
        return
    if args.robot == "tubes":
        config = TubesConfig(frames=chosen("frames", 30), masks=chosen("masks", "silhouette"),
                             line_width_px=chosen("line_width", 40), cameras=chosen("cameras", 2), seed=args.seed)
        out = simulate_tubes(args.out, config, force=args.force, progress=_interactive())
        print(f"wrote {config.frames} frames of {config.masks} masks in {config.cameras} camera"
              f"{'s' if config.cameras > 1 else ''} to {out / 'dataset.json'} (truth in {out / 'truth.json'})")
        return
    config = RigConfig(grid=chosen("grid", 10), markers=chosen("markers", 7), pixel_noise=chosen("noise", 1.0),
                       dropout=chosen("dropout", 0.0), seed=args.seed, profile=chosen("profile", "rising"),
                       images=args.images, image_noise=chosen("image_noise", 3.0), cameras=chosen("cameras", 1))
    out = simulate(args.out, config, force=args.force, progress=_interactive())
    print(f"wrote {config.grid * config.grid} frames to {out / 'dataset.json'} (truth in {out / 'truth.json'})")


def _cmd_track(args: argparse.Namespace) -> None:
    from tqdm.auto import tqdm

    from .io import load_rig
    from .video import FrameSource, OverlayVideo, SmoothConfig, StreamStats, track, tracked_to_file

    if args.camera is not None and args.source:
        raise InputError("give SOURCE (a video file, an image folder or a glob) or --camera INDEX, not both")
    if args.camera is None and not args.source:
        raise InputError("nothing to track: give SOURCE (a video file, an image folder or a glob) or --camera INDEX")
    outputs = [Path(p) for p in (args.out, args.overlay_video) if p not in (None, "-")]
    for path in outputs:
        _check_output_file(path, inputs=[*(args.source or []), *(args.masks or []), args.rig])
    rig = load_rig(args.rig)
    config = _reconstruct_config(args)
    sources = [FrameSource(index) for index in args.camera] if args.camera is not None else [
        FrameSource(source, fps=args.fps) for source in args.source]
    smooth = False
    if args.smooth:
        smooth = SmoothConfig() if args.smooth_acceleration is None else SmoothConfig(args.smooth_acceleration)
    elif args.smooth_acceleration is not None:
        raise InputError("--smooth-acceleration sets the filter of --smooth: give --smooth too")
    frames = track(sources, rig, args.basis, config, masks=args.masks, smooth=smooth, fps=args.fps,
                   envelope=args.overlay_video is not None)
    try:
        overlay = None if args.overlay_video is None else OverlayVideo(
            args.overlay_video, sources[0].fps, [(view.camera.width, view.camera.height) for view in rig.views])
    except BaseException:
        frames.close()
        raise
    # (a kill by SIGTERM ends as Ctrl-C does: every line whole, the video closed)
    previous = signal.signal(signal.SIGTERM, lambda *_: (_ for _ in ()).throw(KeyboardInterrupt()))
    stats = StreamStats()
    bar = tqdm(total=sources[0].total, desc="track", unit="frame", disable=not _interactive(), file=sys.stderr)

    def shown(frame) -> None:
        if overlay is not None:
            overlay.write(frame)
        bar.update()
        bar.set_postfix_str(f"{frame.status}, dropped {sum(s.dropped for s in sources)}", refresh=False)

    try:
        tracked_to_file(frames, args.out or "-", args.format, each=shown, keep=False, stats=stats)
    finally:
        bar.close()
        if overlay is not None:
            overlay.close()
        signal.signal(signal.SIGTERM, previous)
        if stats.latencies_ms:
            print(stats.summary(sum(s.dropped for s in sources)), file=sys.stderr)
            if args.out not in (None, "-"):
                print(f"wrote {args.out}" + ("" if overlay is None else f" and {args.overlay_video}"),
                      file=sys.stderr)


def _cmd_camera_import(args: argparse.Namespace) -> None:
    from .camera import camera_to_dict, load_camera
    from .io import write_json_atomically

    source, out = Path(args.file), Path(args.out)
    if not source.is_file():
        raise InputError("no such calibration file", file=source)
    _check_output_file(out, inputs=[source])
    if (args.format == "kalibr") != (args.camera is not None):
        raise InputError("--camera names the camchain's entry (e.g. cam0): it goes with --format kalibr, and only "
                         "with it")
    spec = {"model": f"{args.format}_yaml", "file": str(source.resolve())}
    camera = load_camera({**spec, "camera": args.camera} if args.camera else spec)
    write_json_atomically(camera_to_dict(camera), out)
    print(f"wrote the {camera.model} camera ({camera.width} x {camera.height}) of {source} to {out}")


def _cmd_learn_basis(args: argparse.Namespace) -> None:
    from .evaluation import basis_functions, learning_curve
    from .io import load_dataset
    from .learning import LearnConfig, learn_basis, save_learned
    from .model import basis as make_basis
    from .reconstruction import ReconstructConfig

    out = Path(args.out)
    datasets = [load_dataset(d) for d in args.dataset]
    validation = [load_dataset(d) for d in args.validation or []]
    _check_output_file(out, [f for d in datasets + validation for f in d.input_files])
    folders = [d.path for d in datasets + validation]
    truths = args.truth or ([str(f / "truth.json") for f in folders] if args.method in ("supervised", "pca") else [])
    calibrations = args.calibration or ([str(f / "calibration.json") for f in folders]
                                        if args.method == "tracker" else [])
    given = {name: getattr(args, option) for name, option in (
        ("dim", "dim"), ("coupling", "coupling"), ("size", "dictionary_size"), ("learning_rate", "learning_rate"),
        ("max_steps", "max_steps"), ("roughness", "roughness")) if getattr(args, option) is not None}
    config = LearnConfig(method=args.method, **given, progress=_interactive(),
                         reconstruct=ReconstructConfig(integrator=args.integrator, steps=args.steps, progress=False))
    learned = learn_basis(datasets, config, validation=validation, truths=truths, calibrations=calibrations)
    save_learned(out, learned)
    figures = out.parent / f"{out.stem}_figures"
    learning_curve({args.method: learned.history}, figures / "learning_curve.png",
                   title=f"learn-basis --method {args.method} --dim {config.dim}")
    reference = {name: make_basis(name, datasets[0].arm) for name in ("pwc2", "poly1")}
    basis_functions({"learned": learned.basis, **reference}, figures / "functions.png")
    final, seconds = learned.about["final"], learned.about["seconds"]
    validated = f", validation {final['validation']:.4g}" if final["validation"] is not None else ""
    print(f"learned {learned.layout.num_coefficients} coefficients ({config.dim} per strain, {args.method}) in "
          f"{seconds['total']:.1f} s: training loss {final['train']:.4g}{validated} per frame after "
          f"{learned.about['steps']} steps -> {out}, {figures / 'learning_curve.png'}, {figures / 'functions.png'}")


def _cmd_bench(args: argparse.Namespace) -> int:
    import dataclasses

    from .bench import BenchConfig, baseline_of, gate, read_baseline, run_suite, write_report

    baseline = read_baseline(Path(args.gate)) if args.gate else None
    out = Path(args.out)
    _check_output_folder(out)
    changes = {"grid": args.grid, "sizes": args.sizes and tuple(sorted(args.sizes)),
               "peers": args.peers and tuple(args.peers.split(","))}
    changes = {key: value for key, value in changes.items() if value}
    config = BenchConfig.quick(**changes) if args.quick else dataclasses.replace(BenchConfig(), **changes)
    run = run_suite(config, progress=lambda line: print(line, file=sys.stderr, flush=True))
    flags = (["--quick"] if args.quick else []) + ([f"--grid {args.grid}"] if args.grid else [])
    flags += [f"--sizes {' '.join(map(str, args.sizes))}"] if args.sizes else []
    flags += [f"--peers {args.peers}"] if args.peers else []
    command = " ".join(["softshape bench --out OUT", *flags])
    for path in write_report(run, out, command):
        print(f"wrote {path}")
    if args.save_baseline:
        from .io import write_json_atomically

        print(f"wrote {write_json_atomically(baseline_of(run), Path(args.save_baseline))}")
    if baseline is None:
        return 0
    failures = gate(run.metrics, run.skipped, baseline)
    for failure in failures:
        print(f"softshape: gate: {failure}", file=sys.stderr)
    print(f"gate: {len(failures)} regression(s) against {args.gate}" if failures else f"gate: passed ({args.gate})")
    return 1 if failures else 0


def _number(kind: type, accept, expected: str):
    """An argparse type: ``kind(text)``, refused with ``expected`` unless ``accept(value)``."""
    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            value = None
        if value is None or not accept(value):
            raise argparse.ArgumentTypeError(f"must be {expected}, got {text}")
        return value
    return parse


_positive_int = _number(int, lambda v: v >= 1, "a positive whole number")
_natural_int = _number(int, lambda v: v >= 0, "a whole number, 0 or more")
_positive_float = _number(float, lambda v: 0 < v < float("inf"), "a positive number")
_non_negative_float = _number(float, lambda v: 0 <= v < float("inf"), "a non-negative number")
_probability = _number(float, lambda v: 0 <= v < 1, "a probability in [0, 1)")


class _Help(argparse.ArgumentDefaultsHelpFormatter):
    """Shows an option's default where it has one (not ``None``, ``False``, or for a required option)."""

    def _get_help_string(self, action):
        if action.default is None or action.default is False or action.required:
            return action.help
        return super()._get_help_string(action)


class _Parser(argparse.ArgumentParser):
    """Refusals in one line (``prog: error: ...``) and exit status 2, like every other refusal of the CLI."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("softshape-jax")
    except PackageNotFoundError:
        return "unknown (not installed)"


def _parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="softshape",
                     description="Reconstruct the 3-D shape of a soft continuum arm from camera images.")
    parser.add_argument("--version", action="version", version=f"softshape-jax {_version()}")
    commands = parser.add_subparsers(dest="command", required=True)

    def command(name: str, help: str) -> argparse.ArgumentParser:
        return commands.add_parser(name, help=help, description=help, formatter_class=_Help)

    def basis_option(p: argparse.ArgumentParser) -> None:
        p.add_argument("--basis", default="pwc2", help="pwcN, pwc:K1,K2,... (segment boundaries in mm), polyN, "
                       "chebN, fourierN, linN or a basis JSON file")

    def solver_options(p: argparse.ArgumentParser) -> None:
        """The ReconstructConfig settings, the same for every command that reconstructs."""
        p.add_argument("--integrator", default="magnus4", choices=["poe", "magnus2", "magnus4"],
                       help="backbone integrator: product of exponentials, 2nd- or 4th-order Magnus")
        p.add_argument("--steps", type=_positive_int,
                       help="integration steps, at most 10000 (magnus4's tip error reaches float64's floor, 5e-12 "
                            "mm, by 3072) (default: exact for pwc bases, 48 otherwise)")
        p.add_argument("--loss", default="linear", choices=["linear", "huber", "cauchy"],
                       help="loss on the pixel residuals (huber and cauchy resist outlier edges)")
        p.add_argument("--loss-scale", type=_positive_float,
                       help="pixels where a robust loss bends (default: ReconstructConfig's, 1 px)")
        p.add_argument("--max-iterations", type=_positive_int, default=100,
                       help="Levenberg-Marquardt steps per frame at most")
        p.add_argument("--memory-limit", type=_positive_float, metavar="GB",
                       help="refuse a run whose working memory is estimated above this, before compiling (default: "
                            "75%% of the memory available)")
        p.add_argument("--cost", default="markers", choices=["markers", "contour", "markers+contour", "centreline"],
                       help="fit the marker edges, the arm's whole outline in the images or masks, or both; or "
                            "every camera's mask by its centre line (thin robots, masks wider than the robot)")
        p.add_argument("--dtype", default="float64", choices=["float64", "float32"],
                       help="precision of the solve (float32: see the documentation's Performance page)")

    rec = command("reconstruct", "reconstruct every frame of a dataset")
    rec.add_argument("dataset", help="dataset folder (or its dataset.json)")
    rec.add_argument("--out", help="results file (default: DATASET/results.json, or results.csv)")
    rec.add_argument("--format", choices=["json", "csv"], default="json",
                     help="json: softshape-results/1 (every field, the backbones); csv: one row per frame (status, "
                          "tip position and tangent, its largest sigma, coefficients) for a spreadsheet or pandas")
    rec.add_argument("--overlay", help="folder for one PNG per frame: image, markers and the fitted envelope")
    rec.add_argument("--figures", help="folder for the backbones of every frame in the base frame (shapes_3d.png) "
                                       "and, for frames with an image or mask, overlays/FRAME.png")
    rec.add_argument("--prior", help="a softshape-prior/1 file (softshape fit-prior): each frame's actuation inputs "
                                     "predict its coefficients, which fills in what the camera cannot see")
    rec.add_argument("--coordinator", metavar="HOST:PORT",
                     help="several processes or hosts: process 0's address, the same on every process; each runs "
                          "this same command with its own --process-id, and process 0 writes the outputs")
    rec.add_argument("--num-processes", type=_positive_int, metavar="N", help="how many processes join")
    rec.add_argument("--process-id", type=_natural_int, metavar="I", help="this process's number, 0 .. N-1")
    basis_option(rec)
    solver_options(rec)
    rec.set_defaults(run=_cmd_reconstruct)

    fit = command("fit-prior", "fit the map from the frames' actuation inputs to their shape coefficients")
    fit.add_argument("dataset", help="dataset folder (or its dataset.json) whose frames have inputs")
    fit.add_argument("--out", required=True, help="prior file to write (softshape-prior/1 JSON)")
    fit.add_argument("--results", help="a results.json of these frames in the same basis (default: reconstruct "
                                       "them here)")
    fit.add_argument("--kernel", default="rbf", choices=["rbf", "poly"],
                     help="Gaussian process with one length per input, or polynomial ridge regression")
    fit.add_argument("--degree", type=_positive_int, default=3, help="poly: the polynomial's degree")
    basis_option(fit)
    solver_options(fit)
    fit.set_defaults(run=_cmd_fit_prior)

    demo = command("demo", "reconstruct the bundled simulated example")
    demo.add_argument("--out", default="softshape-demo", help="folder for results.json")
    basis_option(demo)
    solver_options(demo)
    demo.set_defaults(run=_cmd_demo)

    ext = command("extract", "find the markers' edges in a dataset's images")
    ext.add_argument("dataset", help="dataset folder (or its dataset.json)")
    ext.add_argument("--out", required=True, help="folder for the new dataset (images referenced, not copied)")
    ext.add_argument("--overlay", help="folder for one PNG per frame: image, outline and the markers found")
    ext.add_argument("--replace", action="store_true",
                     help="also frames that come with edge lists (theirs are replaced by the image's)")
    ext.add_argument("--band-mm", type=_positive_float, default=6.0, help="width of the marker bands (mm)")
    ext.set_defaults(run=_cmd_extract)

    cal = command("calibrate", "calibrate the base pose and the tracker's transforms")
    cal.add_argument("dataset", help="dataset folder (or its dataset.json)")
    cal.add_argument("--out", required=True, help="folder for the calibrated copy and calibration.json")
    cal.add_argument("--basis", default="poly3", help="shape model used while calibrating")
    solver_options(cal)
    cal.set_defaults(run=_cmd_calibrate)

    ev = command("evaluate", "score bases against the tracker: Table II and figures")
    ev.add_argument("dataset", help="dataset folder (or its dataset.json)")
    ev.add_argument("--bases", default="pwc1,pwc2,poly1,poly2,poly3", help="comma-separated basis names")
    ev.add_argument("--out", required=True, help="folder for table.md, table.json and the figures")
    ev.add_argument("--truth", help="a simulator truth.json, to also score against the true tips")
    ev.add_argument("--calibration-basis", default="poly3", help="shape model used while calibrating")
    solver_options(ev)
    ev.set_defaults(run=_cmd_evaluate)

    learn = command("learn-basis", "learn a strain basis by gradient descent through the reconstruction")
    learn.add_argument("dataset", nargs="+", help="training dataset folders (or their dataset.json)")
    learn.add_argument("--out", required=True, help="basis file to write (figures go beside it)")
    learn.add_argument("--validation", nargs="+", help="datasets to validate on (default: a fifth of the frames "
                                                       "of the training datasets)")
    learn.add_argument("--dim", type=_positive_int, help="functions per active strain (default 2)")
    learn.add_argument("--method", default="bilevel", choices=["bilevel", "joint", "tracker", "supervised", "pca"],
                       help="outer loss: solved reprojection cost, the same with free coefficients, tip error "
                            "against the tracker, or the simulator's true strains (supervised; pca in closed form)")
    learn.add_argument("--coupling", choices=["per-strain", "shared"],
                       help="functions of one strain each (default), or vector functions of all strains")
    learn.add_argument("--dictionary-size", type=_positive_int, help="cubic B-splines under the basis (default 12)")
    learn.add_argument("--learning-rate", type=_positive_float, help="Adam's initial step size (default 0.02)")
    learn.add_argument("--max-steps", type=_number(int, lambda v: v >= 0, "a non-negative whole number"),
                       help="optimiser steps at most, with early stopping on the validation loss (default 150)")
    learn.add_argument("--roughness", type=_non_negative_float, help="weight of the P-spline penalty (default 1)")
    learn.add_argument("--truth", nargs="+", help="supervised, pca: a truth.json per dataset, training then "
                                                  "validation (default: DATASET/truth.json)")
    learn.add_argument("--calibration", nargs="+", help="tracker: a JSON file with X_mag_cam and X_tip_sen per "
                                                        "dataset, training then validation (default: "
                                                        "DATASET/calibration.json)")
    learn.add_argument("--integrator", default="magnus4", choices=["poe", "magnus2", "magnus4"],
                       help="backbone integrator")
    learn.add_argument("--steps", type=_positive_int, default=None, help="integration steps (default: 48)")
    learn.set_defaults(run=_cmd_learn_basis)

    trk = command("track", "track a video file, an image folder or a live camera frame by frame, writing one "
                            "JSON line per frame as it goes")
    trk.add_argument("source", nargs="*", help="a video file, a folder of images or a glob (quoted), one per camera "
                                               "of the rig, frames paired by index")
    trk.add_argument("--camera", type=_natural_int, nargs="+", metavar="INDEX",
                     help="live cameras by their OpenCV index, one per camera of the rig, instead of SOURCE")
    trk.add_argument("--rig", required=True, help="a dataset (its frames are not used) or a file with the dataset's "
                                                  "header only: arm, camera(s), markers, base pose")
    trk.add_argument("--masks", nargs="+", help="segmentation masks paired with the frames by index: a mask video, "
                                                "folder or glob per camera (default: segmented from the images)")
    trk.add_argument("--out", help="the file to write, - for standard output (default)")
    trk.add_argument("--format", choices=["jsonl", "csv"], default="jsonl",
                     help="jsonl: one JSON object per frame (frame, time_s, status, tip_pose, coefficients, "
                          "tip_cov_mm2, latency_ms, ...); csv: one row per frame")
    trk.add_argument("--overlay-video", help="an MP4 of the input with the detected outline, markers, the fitted "
                                             "envelope and the status drawn, at the input's rate")
    trk.add_argument("--smooth", action="store_true",
                     help="a constant-velocity Kalman filter on the coefficients (each frame's Gauss-Newton "
                          "covariance as its measurement noise; a jump restarts it)")
    trk.add_argument("--smooth-acceleration", type=_positive_float,
                     help="--smooth: the coefficients' acceleration (1/mm per s^2; default 0.02): larger follows "
                          "faster motion, smaller smooths more")
    trk.add_argument("--fps", type=_positive_float, help="the frame rate of an image folder (default 30)")
    basis_option(trk)
    solver_options(trk)
    trk.set_defaults(run=_cmd_track)

    sim = command("simulate", "write a simulated dataset with its truth: the BR2 arm's marker edges (and images, or a "
                              "video of a smooth actuation sequence), or a concentric-tube robot's masks")
    sim.add_argument("out", help="output folder")
    sim.add_argument("--robot", choices=["br2", "tubes"], default="br2",
                     help="br2: the seed's soft arm, marker edges from a pressure grid (default); tubes: a 190 mm "
                          "three-tube robot (radii 1.5 / 1.0 / 0.6 mm, transitions at 75 and 130 mm) in C, J, S and "
                          "3-D shapes of up to 270 degrees, masks only, in 2500 x 2500 pinhole cameras")
    sim.add_argument("--grid", type=_positive_int, help="br2: pressures per actuator (grid x grid frames; default 10)")
    sim.add_argument("--markers", type=_number(int, lambda v: v >= 2, "at least 2"),
                     help="br2: markers, evenly spaced from base to tip (default 7)")
    sim.add_argument("--noise", type=_non_negative_float, help="br2: pixel noise (px; default 1)")
    sim.add_argument("--dropout", type=_probability, help="br2: probability an edge is occluded (default 0)")
    sim.add_argument("--seed", type=int, default=0, help="random seed (noise, base pose, shapes)")
    sim.add_argument("--profile", choices=["rising", "falling"],
                     help="br2: stiffness profile: bending grows towards the tip (the BR2-like arm, default) or "
                          "towards the base")
    sim.add_argument("--images", action="store_true", help="br2: also render a JPEG image per frame")
    sim.add_argument("--cameras", type=_positive_int,
                     help="cameras (br2: default 1, more around the base simulate an arm that bends in every "
                          "direction, the several-camera form; tubes: default 2, 90 degrees apart)")
    sim.add_argument("--image-noise", type=_non_negative_float,
                     help="br2: grey-level noise of the images (standard deviation; default 3)")
    sim.add_argument("--video", action="store_true",
                     help="br2: a smooth actuation sequence as video.mp4 (1280 x 960, 30 fps), its marker edges and "
                          "pressures in dataset.json: a few frames dark, a few with the camera panned away")
    sim.add_argument("--frames", type=_positive_int,
                     help="tubes: number of frames (default 30); --video: video frames (default 300)")
    sim.add_argument("--masks", choices=["silhouette", "centreline"],
                     help="tubes: the tube's filled outline (default), or its centre line drawn as a stroke whose "
                          "width is not the tube's (--line-width), as a segmentation network may give")
    sim.add_argument("--line-width", type=_positive_int, help="tubes: the centre line's stroke width (px; default 40)")
    sim.add_argument("--force", action="store_true",
                     help="write into a non-empty folder that is not an earlier simulation")
    sim.set_defaults(run=_cmd_simulate)

    camera = command("camera", "camera files: import a calibration tool's file as a dataset camera object")
    camera_commands = camera.add_subparsers(dest="camera_command", required=True, metavar="{import}")
    imported = camera_commands.add_parser(
        "import", help="read an OpenCV, ROS or Kalibr calibration file; write its camera object (JSON)",
        description="read an OpenCV FileStorage YAML/XML, a ROS camera_info YAML or a Kalibr camchain entry; write "
                    "the camera object (pinhole or kannala_brandt) that a dataset's camera can be",
        formatter_class=_Help)
    imported.add_argument("file", help="the calibration file")
    imported.add_argument("--format", required=True, choices=["opencv", "ros", "kalibr"],
                          help="opencv: cv2.FileStorage YAML or XML (as OpenCV's calibration sample writes it); ros: "
                               "camera_info YAML; kalibr: camchain YAML (with --camera)")
    imported.add_argument("--camera", help="kalibr: the camchain's entry, e.g. cam0")
    imported.add_argument("--out", required=True, help="the camera JSON to write")
    imported.set_defaults(run=_cmd_camera_import)

    bench = command("bench", "run the benchmark suite: bench.json, bench.md and bench.png")
    bench.add_argument("--out", required=True, help="folder for bench.json, bench.md and bench.png")
    bench.add_argument("--quick", action="store_true", help="the subset for CI and the gate (no sweeps of "
                                                            "integrators, bases and images)")
    bench.add_argument("--gate", metavar="BASELINE", help="exit 1 on a regression against this baseline file "
                                                         "(e.g. benchmarks/baseline.json)")
    bench.add_argument("--save-baseline", metavar="PATH", help="also write this run's gated metrics as a baseline")
    bench.add_argument("--sizes", type=_positive_int, nargs="+", help="batch sizes of the scaling sweep (default: "
                                                                      "1 ... 100000, quick: 100 1000)")
    bench.add_argument("--grid", type=_positive_int, help="pressures per actuator of the simulated set (default 10)")
    bench.add_argument("--peers", help="comma-separated peers to run (default: scipy_fd,scipy_exact,optimistix,"
                                       "plain_lm)")
    bench.set_defaults(run=_cmd_bench)
    return parser


@contextlib.contextmanager
def _interrupts_reach_main():
    """Ctrl-C always ends the command. One that lands inside a garbage-collector callback (JAX registers one) is
    only printed by Python as "Exception ignored", with a traceback, and the run went on to exit 0: here it is
    kept quiet and the signal sent again a moment later, when the callback has returned."""
    reported, active = sys.unraisablehook, threading.Event()

    def resend() -> None:
        if active.is_set():
            os.kill(os.getpid(), signal.SIGINT)

    def hook(unraisable) -> None:
        if isinstance(unraisable.exc_value, KeyboardInterrupt):
            threading.Timer(0.05, resend).start()
        else:
            reported(unraisable)

    active.set()
    sys.unraisablehook = hook
    try:
        yield
    finally:
        active.clear()
        sys.unraisablehook = reported


def main(argv: list[str] | None = None) -> int:
    # ``started``: the reconstruction's summary counts its time in all from here (imports, loading, compiling, writing)
    args = _parser().parse_args(argv, namespace=argparse.Namespace(started=time.perf_counter()))
    with _interrupts_reach_main():
        try:
            from ._cache import use_compilation_cache  # JAX's import is inside: Ctrl-C there is caught too

            use_compilation_cache()
            status = args.run(args)
        except InputError as error:
            print(f"softshape: error: {error}", file=sys.stderr)
            return 2
        except KeyboardInterrupt:  # outputs are written atomically: nothing is left half-written
            print("softshape: interrupted", file=sys.stderr)
            return 130
    return status or 0


if __name__ == "__main__":
    sys.exit(main())
