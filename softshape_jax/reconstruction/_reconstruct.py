"""Shape reconstruction of a batch of frames: seeds (``_seeding``), the final solve in slots (``_batching``) and
the per-frame summary (``_summary``), chunk by chunk behind a progress bar."""

from __future__ import annotations

from typing import Any

import jax
import numpy as np
from tqdm.auto import tqdm

from .._errors import InputError
from ..model import Basis, FrameData
from ..solve import Status, converged
from ._config import BatchPolicy, ReconstructConfig, configured
from ._consistency import held_to_markers
from ._masks import covered_or_refitted, curve_fit, reconstruct_from_masks, view_curves
from ._problem import Problem, make_problem
from ._result import Result
from ._seeding import base_pose_groups, grid_minima, screen, seeds, solves_in_span
from ._summary import FrameSummary, summarise_batch
from ._trimming import contour_misfits, trimmed
from .execution._ahead import Ahead, compile_ahead
from .execution._batching import fetched, final_solve, padded, placed, rows, with_rows
from .execution._device import reconstruct_on_device, runs_on_device
from .execution._memory import check_memory


def solve_frames(problem: Problem, frames: FrameData, *, max_iterations: int, loss: str, lifts: int,
                 policy: BatchPolicy) -> FrameSummary:
    """Reconstruct a batch of frames ``(B, ...)`` (numpy); returns their summaries ``(B, ...)``, every compiled
    call spread over the policy's devices (:meth:`BatchPolicy.sharding`) and each stage's slots dispatched from
    its host threads (:meth:`BatchPolicy.host_threads`).

    The main compiled programs, each compiled once per problem shape: the constant-strain grid search, the
    target-basis solve (screening, final solve and stragglers alike, and for a ``pwcN`` basis the seeds'
    constant-strain solve: ``solves_in_span``; another basis has ``pwc1``'s solver for that), the seeds' candidates
    and the summary; on a cold start the target-basis solver, the candidates and the summary are compiled in worker
    threads while the grid is searched (``BatchPolicy.compile_ahead``, ``_ahead``). With outlines, frames that also
    have marker edges are solved on their markers first and refined with the contour from there (the contour's
    nearest-segment matching has local minima far from the solution: measured, seeding the combined cost directly
    ended two strongly bent frames of 16 in minima 3x costlier); frames without markers are seeded by their outline.
    A frame whose fit finds contour points hidden (the arm behind its mount: ``_trimming``) is solved once more
    without them, and a frame whose combined fit leaves its markers' cost higher than their noise allows keeps its
    markers-only fit (``_consistency``).
    """
    sharding = policy.sharding()
    settings = dict(max_iterations=max_iterations, slot=policy.sizes(frames.pixels.shape[0])[1], loss=loss,
                    sharding=sharding)
    if runs_on_device(policy, frames):
        return _solved_on_device(problem, frames, lifts=lifts, first_round=policy.first_round_iterations,
                                 **settings)

    marked = np.any(frames.observed, axis=(1, 2))
    on_markers = frames if frames.outline is None or not marked.any() else frames._replace(outline=None)
    ahead = compile_ahead(problem, frames, on_markers, lifts=lifts, **settings) if policy.compile_ahead else Ahead()
    in_span = solves_in_span(problem)
    if in_span:  # (else pwc1's solver, traced here, is as long a chain as the worker's)
        ahead.solver_traced()
    threads = policy.host_threads()
    slotted = dict(settings, threads=threads)

    def start_of(batch: FrameData) -> np.ndarray:
        minima = grid_minima(problem, batch, lifts=lifts, loss=loss, sharding=sharding)
        if in_span:  # (the seeds' constant-strain solve is the solver's first call)
            ahead.solver(batch)
        ahead.candidates()
        candidates, distinct = seeds(problem, batch, minima, **slotted)
        ahead.solver(batch)  # (else pwc1's solver compiled here meanwhile)
        return screen(problem, batch, candidates, distinct, **slotted)

    if on_markers is frames:
        start = start_of(frames)
    else:
        start = final_solve(problem, on_markers, start_of(on_markers), policy=policy, **slotted).x
        if not marked.all():
            start[~marked] = start_of(rows(frames, np.flatnonzero(~marked)))
    ahead.solver(frames)
    best = final_solve(problem, frames, start, policy=policy, **slotted)
    if frames.outline is not None:
        frames, changed = trimmed(frames, fetched(contour_misfits(problem, *placed((best.x, frames), sharding))))
        if changed.any():
            again = np.flatnonzero(changed)
            resolved = final_solve(problem, rows(frames, again), best.x[again], policy=policy, **slotted)
            best = with_rows(best, again, resolved)
    unexplained = None
    if on_markers is not frames:  # (the outline may add to the markers' evidence, not override it)
        best, frames, unexplained = held_to_markers(
            problem, frames, on_markers, marked, start, best,
            lambda part, x0: final_solve(problem, part, x0, policy=policy, **slotted))
    ahead.summary()
    summary = summarise_batch(problem, *placed((best, frames), sharding), loss=loss)
    if unexplained is None or not unexplained.any():
        return summary
    return summary._replace(status=np.where(converged(np.asarray(summary.status)) & unexplained,
                                            Status.HIGH_RESIDUAL, np.asarray(summary.status)))


def _solved_on_device(problem: Problem, frames: FrameData, *, max_iterations: int, slot: int, loss: str,
                      lifts: int, first_round: int, sharding: Any) -> FrameSummary:
    """:func:`solve_frames` by :func:`reconstruct_on_device`: one program per base pose the frames share (each
    group padded to the batch's length, so one compiled program serves them all)."""
    count, groups = frames.pixels.shape[0], base_pose_groups(frames)
    settings = dict(loss=loss, lifts=lifts, first_round=first_round, straggler_slot=slot)
    if len(groups) == 1:
        return reconstruct_on_device(problem, groups[0][0], placed(frames, sharding), max_iterations, **settings)
    summary = None
    for pose, members in groups:
        part = jax.tree_util.tree_map(lambda x: padded(x, count), rows(frames, members))
        found = fetched(reconstruct_on_device(problem, pose, placed(part, sharding), max_iterations, **settings))
        summary = found if summary is None else summary  # (every row is overwritten by its own group's)
        summary = with_rows(summary, members, rows(found, np.arange(members.size)))
    return summary


def fits_masks(dataset: Any, cost: str) -> bool:
    """Whether ``cost`` on ``dataset`` is fitted to its masks alone (:func:`reconstruct_from_masks`): the centre
    line in any number of cameras, the outline in several."""
    several = getattr(dataset, "camera_id", None) is not None
    return cost == "centreline" or (cost == "contour" and several)


def check_contour_cost(dataset: Any, cost: str) -> None:
    """Refuse (``InputError``) a cost that fits the arm's outline or centre line on a dataset none of whose frames
    has an image or a mask: there is nothing to fit. Plain arrays and the markers cost pass."""
    if cost == "markers" or not hasattr(dataset, "images"):
        return
    if not dataset.pictured.any():
        raise InputError(f"cost {cost} fits the arm's {'centre line' if cost == 'centreline' else 'outline'}, and "
                         f"no frame has an image or a mask",
                         file=str(dataset.file))


def needed_extraction(dataset: Any, *, outlines: bool, progress: bool = False) -> Any:
    """:func:`~softshape_jax.extraction.extract` of ``dataset`` (with ``outlines``, every frame's outline too)
    where some frame of some camera has no edge lists or outlines are asked for; else None, as for plain
    arrays."""
    if not hasattr(dataset, "has_edges") or (all(np.all(view.has_edges) for view in dataset.views) and not outlines):
        return None
    from ..extraction import extract  # loads OpenCV: only for datasets that need it

    return extract(dataset, outlines=outlines, progress=progress)


def with_extraction(dataset: Any, *, contour: bool, progress: bool = False) -> tuple[Any, list | None]:
    """``dataset`` with the edges of frames that have none extracted from their images, and (with ``contour``)
    every frame's outline and border flags (None for frames without image or mask); plain arrays pass through
    (:func:`needed_extraction`)."""
    extraction = needed_extraction(dataset, outlines=contour, progress=progress)
    if extraction is None:
        return dataset, None
    return extraction.dataset, extraction.outlines if contour else None


def reconstruct(
    dataset: Any,
    basis: str | Basis = "pwc2",
    config: ReconstructConfig | None = None,
    *,
    arm: Any = None,
    camera: Any = None,
    markers_s_mm: Any = None,
    base_pose: Any = None,
    weights: Any = None,
    outlines: Any = None,
    prior: Any = None,
    inputs: Any = None,
    **settings: Any,
) -> Result:
    """Reconstruct every frame of ``dataset`` independently (batched).

    Frames of a dataset that have no edge lists get them from their images (``softshape_jax.extraction``);
    with a contour cost, every frame's outline comes from its image or mask unless ``outlines`` are given.

    Args:
        dataset: what :func:`~softshape_jax.io.load_dataset` returns, or plain observations ``(F, M, 2, 2)``
            with NaN where an edge was not seen (then ``arm``, ``camera``, ``markers_s_mm`` and ``base_pose``
            are required).
        basis: a basis name (``"pwc2"``, ``"poly3"``, ...), a basis JSON path, or a :class:`Basis`.
        config: the settings (:class:`ReconstructConfig`; default ``ReconstructConfig()``).
        arm, camera, markers_s_mm: override (or, for plain arrays, supply) the dataset's.
        base_pose: ``(4, 4)`` or per-frame ``(F, 4, 4)`` camera-from-base, default the dataset's.
        weights: ``(M,)`` marker weights, default ``0.1 + s_m / L``.
        outlines: per frame, a detected outline ``(K, 2)`` and which of its points lie on the image border
            ``(K,)``, or None; for ``cost="contour"`` or ``"markers+contour"`` (default: from the images).
        prior: an :class:`~softshape_jax.prior.InputPrior` or a ``softshape-prior/1`` file (:func:`fit_prior`):
            each frame's coefficients get the Gaussian its actuation inputs predict (a frame lacking one is
            refused).
        inputs: with ``prior``, input name -> ``(F,)`` values (default: the dataset's).
        **settings: fields of :class:`ReconstructConfig` to override (``loss="huber"``, ``steps=50``, ...).

    ``cost="centreline"`` fits every camera's mask (or segmented image) by its centre line, both ways, seeded by
    triangulation across views (:func:`reconstruct_from_masks`), and so does ``cost="contour"`` with several
    cameras, by the outline; the dataset is then taken as it is. ``cost="contour"`` in one camera fits the outline
    objective, and (for a dataset whose arm and camera are not overridden) judges each frame by whether it covers
    its mask's (or segmented image's) outline, refitting it both ways from the mask's seeds where not
    (:func:`~softshape_jax.reconstruction._masks.covered_or_refitted`; the refit has no prior).

    Raises:
        InputError: more than ``MAX_STEPS`` steps, or a working memory estimated above the configuration's
            ``memory_limit_gb`` (:func:`check_memory`), before anything is compiled; a prior for another basis
            or arm, a malformed prior file, or a frame without an input the prior needs.
    """
    config = configured(config, settings)
    if fits_masks(dataset, config.cost):
        check_contour_cost(dataset, config.cost)
        overridden = [name for name, value in (("arm", arm), ("camera", camera), ("markers_s_mm", markers_s_mm),
                                               ("base_pose", base_pose), ("weights", weights),
                                               ("outlines", outlines), ("prior", prior)) if value is not None]
        if overridden or not hasattr(dataset, "views"):
            raise InputError(f"cost {config.cost!r} fits a dataset's masks (or images) as they are: "
                             + (f"{', '.join(overridden)} cannot be given with it" if overridden
                                else "pass a dataset, not plain arrays"), key="cost")
        return reconstruct_from_masks(dataset, basis, config)
    if outlines is None:
        check_contour_cost(dataset, config.cost)
    dataset, found = with_extraction(dataset, contour=config.cost != "markers" and outlines is None,
                                     progress=config.progress)
    problem, frames = make_problem(dataset, basis, config, arm=arm, camera=camera, markers_s_mm=markers_s_mm,
                                   base_pose=base_pose, weights=weights,
                                   outlines=found if outlines is None else outlines, prior=prior, inputs=inputs)
    check_memory(problem, frames, config)
    count = frames.pixels.shape[0]
    chunk = config.batching.sizes(count)[0]
    pieces = []
    with tqdm(total=count, unit="frame", disable=not config.progress, desc="reconstruct") as bar:
        for start in range(0, count, chunk):
            part = jax.tree_util.tree_map(lambda x, s=start: padded(x[s:s + chunk], chunk), frames)
            out = solve_frames(problem, part, max_iterations=config.max_iterations, loss=config.loss,
                               lifts=config.lifts, policy=config.batching)
            pieces.append(jax.tree_util.tree_map(lambda x, s=start: x[: min(chunk, count - s)], fetched(out)))
            bar.update(min(chunk, count - start))
    summary = jax.tree_util.tree_map(lambda *parts: np.concatenate(parts), *pieces)
    if config.cost == "contour" and hasattr(dataset, "views") and arm is None and camera is None:
        # (one camera's masks: the fit judged by whether it covers their outlines)
        fit = curve_fit(dataset, problem.model.basis, config, checked=False)
        curves = view_curves(dataset, outlines=True, progress=config.progress)
        base_poses = np.broadcast_to(np.asarray(frames.base_pose, np.float64), (count, 4, 4))
        summary, _ = covered_or_refitted(fit, curves, base_poses, summary, config)
    return Result.from_summary(summary, frames.base_pose, problem.model)
