"""Video and control loops: each frame warm-started from the previous frame's solution."""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .._cache import baked_program, jit
from .._errors import InputError
from ..camera import Rig
from ..model import (
    CAP_SAMPLES,
    MAX_OUTLINE_POINTS,
    Basis,
    CoefficientPrior,
    FrameData,
    Outline,
    num_views,
)
from ..prior import InputPrior, as_prior, check_prior, predict
from ..solve import Status, converged, levenberg_marquardt
from ._config import ReconstructConfig, configured
from ._consistency import marker_cost, outline_unexplained, rise_bound
from ._curve_tracking import CurveSteps
from ._masks import ViewCurve, covered_or_refitted
from ._problem import (
    Problem,
    camera_outlines,
    frame_outline,
    in_precision,
    make_problem,
    masked,
    objective_and_tip,
)
from ._reconstruct import fits_masks, solve_frames
from ._result import Result
from ._summary import FrameSummary, summarise
from ._trimming import contour_misfit, hidden
from .execution._ahead import in_worker
from .execution._batching import rows

STEP_ITERATIONS = {"markers": 30, "markers+contour": 100, "contour": 100, "centreline": 100}
"""A tracker step's Levenberg-Marquardt iterations at most (each solve of the step), by cost, unless the tracker
is given its own. The outline's nearest-segment matching converges more slowly from a warm start (measured on
``softshape simulate --video``'s first 120 frames, ``pwc2``: median 6 iterations, 10 % beyond 50, 47 of 120 steps
stopped at 30)."""
OUTLINE_STEP_TOLERANCE = 1e-6
"""The least ``ftol`` and ``xtol`` of a tracker step's solves with the outline: its nearest-segment matching lowers
the cost by ever smaller steps (measured on ``softshape simulate --video``'s first 140 frames, against the
default 1e-10: ``poly3``'s mean step 56 -> 13 ms, ``pwc2``'s 11 -> 8 ms, every tip within 2 um of the tighter
solve's; 1e-4: 8 and 6 ms, tips within 33 um)."""


class Estimate(NamedTuple):
    """What :meth:`Tracker.step` returns for one frame: its :class:`FrameSummary` fields, then two flags.

    Attributes:
        coefficients, tip_pose, cost, rms_px, iterations, status, tip_covariance, coefficient_covariance,
            prior_determined: as :class:`FrameSummary`.
        converged: a convergence test passed.
        recovered: the frame was solved from scratch after the warm start failed (for the masks alone in one
            camera: a seed of the masks, not the previous solution, gave the frame's fit, or its outline's fit was
            refitted both ways).
    """

    coefficients: jax.Array
    tip_pose: jax.Array
    cost: jax.Array
    rms_px: jax.Array
    iterations: jax.Array
    status: jax.Array
    tip_covariance: jax.Array
    coefficient_covariance: jax.Array
    prior_determined: jax.Array
    converged: bool
    recovered: bool


@functools.partial(jit, static_argnames=("max_iterations", "loss"))
def track_step(problem: Problem, previous: jax.Array, frame: FrameData, *, max_iterations: int,
               loss: str) -> tuple[jax.Array, FrameSummary]:
    """One tracking step: solve ``frame`` from ``previous`` coefficients; returns (next start, summary). A frame
    with an outline is solved as :func:`_with_outline` does."""
    if frame.outline is None:
        solution = _solved(problem, previous, frame, max_iterations, loss)
        summary = summarise(problem, solution, frame, loss=loss)
    else:
        summary = _with_outline(problem, previous, frame, max_iterations, loss)
    return jnp.where(converged(summary.status), summary.coefficients, previous), summary


def _solved(problem: Problem, start: jax.Array, frame: FrameData, max_iterations: int, loss: str):
    return levenberg_marquardt(objective_and_tip, start, (problem.model, problem.prior, frame), problem.options,
                               max_iterations=max_iterations, loss=loss, with_outputs=True)


def _with_outline(problem: Problem, previous: jax.Array, frame: FrameData, max_iterations: int,
                  loss: str) -> FrameSummary:
    """``cost="markers+contour"`` for one frame, as :func:`solve_frames` does a batch but from ``previous``: the
    markers alone, the combined cost from their fit, once more without the contour points that fit finds hidden
    (``_trimming``; both combined solves to :data:`OUTLINE_STEP_TOLERANCE`), and the markers' hold
    (``_consistency``): a combined fit that raises the markers' cost past their noise gives way to the markers'
    own, ``HIGH_RESIDUAL`` where the outline is far from it too. A frame without marker edges fits its outline
    alone (its width as the arm's) from ``previous``."""
    marked = jnp.any(frame.observed)
    outline = _beside_markers(frame.outline, marked)
    frame = frame._replace(outline=outline)
    on_markers = frame._replace(outline=None)
    markers = _solved(problem, previous, on_markers, max_iterations, loss)
    options = problem.options
    floor = jnp.asarray(OUTLINE_STEP_TOLERANCE, jnp.result_type(options.ftol))
    loose = problem._replace(options=options._replace(ftol=jnp.maximum(options.ftol, floor),
                                                      xtol=jnp.maximum(options.xtol, floor)))
    combined = _solved(loose, jnp.where(marked, markers.x, previous), frame, max_iterations, loss)
    gone = hidden(contour_misfit(problem, combined.x, frame))
    frame = frame._replace(outline=outline._replace(kept=outline.kept & ~gone))
    combined = jax.lax.cond(gone.any(), lambda: _solved(loose, combined.x, frame, max_iterations, loss),
                            lambda: combined)
    base = marker_cost(problem, markers.x, on_markers)
    rise = marker_cost(problem, combined.x, on_markers) - base
    held = marked & ~(rise <= rise_bound(base, on_markers, previous.shape[0]))
    unexplained = held & outline_unexplained(contour_misfit(problem, markers.x, frame), problem.max_rms_px)
    frame = frame._replace(outline=frame.outline._replace(kept=frame.outline.kept & ~held))
    solution = jax.lax.cond(held, lambda: _solved(problem, markers.x, frame, max_iterations, loss),
                            lambda: combined)
    summary = summarise(problem, solution, frame, loss=loss)
    flagged = unexplained & converged(summary.status)
    return summary._replace(status=jnp.where(flagged, Status.HIGH_RESIDUAL, summary.status))


def _beside_markers(outline: Outline, marked: jax.Array) -> Outline:
    """A step's ``outline`` (built for a frame without markers) for a frame with marker edges (``marked``, a bool
    that may be traced): its uniform offset left free and its tip's cap not compared, as :func:`make_problem`
    builds it for such a frame."""
    cap = jnp.arange(outline.kept.shape[-1]) >= outline.kept.shape[-1] - CAP_SAMPLES
    return outline._replace(offset_free=jnp.broadcast_to(marked, jnp.shape(outline.offset_free)),
                            kept=outline.kept & ~(cap & marked))


def _raw_step(problem: Problem, template: FrameData, previous: jax.Array, pixels: jax.Array, outline: Any,
              input_prior: Any, input_values: Any, *, max_iterations: int, loss: str
              ) -> tuple[jax.Array, FrameSummary]:
    """:meth:`Tracker.step`'s program (``baked_program``, with the problem and the one-frame ``template`` baked
    in): raw ``pixels (V M, 2, 2)`` (NaN where unseen) as the template's observations, its ``outline`` (an
    :class:`~softshape_jax.model.Outline`, or None for the markers alone), with the Gaussian that ``input_prior``
    (or None) predicts from ``input_values (d,)``, solved from ``previous (n,)`` as :func:`track_step`."""
    observed = jnp.all(jnp.isfinite(pixels), axis=-1)
    frame = template._replace(pixels=jnp.where(observed[..., None], pixels, 0.0), observed=observed,
                              outline=outline)
    if input_prior is not None:
        frame = frame._replace(coefficient_prior=predict(input_prior, input_values))
    return track_step(problem, previous, frame, max_iterations=max_iterations, loss=loss)


@functools.partial(jit, static_argnames=("max_iterations", "loss"))
def _track_frames(problem: Problem, initial: jax.Array, frames: FrameData, *, max_iterations: int, loss: str):
    def advance(previous, frame):
        return track_step(problem, previous, frame, max_iterations=max_iterations, loss=loss)

    return jax.lax.scan(advance, initial, frames)[1]


def reconstruct_sequence(dataset: Any, basis: str | Basis = "pwc2", config: ReconstructConfig | None = None, *,
                         initial: Any = None, max_iterations: int = 30, **settings: Any) -> Result:
    """Reconstruct frames of a video in order, each warm-started from the previous frame's solution.

    The first frame (unless ``initial`` coefficients ``(n,)`` are given) is solved as :func:`reconstruct`
    does, with restarts; a frame that fails to converge hands on the last good solution. ``max_iterations``
    caps each warm-started step (static); ``config`` and ``settings`` as for :func:`reconstruct` (the inputs
    ``arm``, ``camera``, ``markers_s_mm``, ``base_pose``, ``weights``, ``prior``, ``inputs`` among them). The whole
    sequence is one compiled ``lax.scan``.
    """
    config, inputs = _split(config, settings)
    if config.cost != "markers":
        raise InputError(f"reconstruct_sequence fits the markers' edges; cost {config.cost!r} tracks frame by "
                         f"frame with a Tracker (markers+contour) or fits recorded frames with reconstruct()",
                         key="cost")
    problem, frames = make_problem(dataset, basis, config, **inputs)
    if initial is None:
        first = jax.tree_util.tree_map(lambda x: x[:1], frames)
        initial = _from_scratch(problem, first, config).coefficients[0]
        initial = jnp.nan_to_num(initial)
    summary = _track_frames(problem, jnp.asarray(initial, problem.dtype), frames, max_iterations=max_iterations,
                            loss=config.loss)
    return Result.from_summary(summary, frames.base_pose, problem.model)


_INPUTS = ("arm", "camera", "markers_s_mm", "base_pose", "weights", "prior", "inputs")


def _split(config: ReconstructConfig | None, settings: dict) -> tuple[ReconstructConfig, dict]:
    """Keyword settings as (configuration, problem inputs)."""
    inputs = {key: settings.pop(key) for key in _INPUTS if key in settings}
    return configured(config, settings), inputs


def _from_scratch(problem: Problem, frames: FrameData, config: ReconstructConfig) -> FrameSummary:
    return solve_frames(problem, frames, max_iterations=config.max_iterations, loss=config.loss,
                        lifts=config.lifts, policy=config.batching)


class Tracker:
    """Online reconstruction for a control loop: ``step`` solves one frame from the previous solution.

    ``Tracker(dataset, "pwc2")`` takes the same ``config`` and settings as :func:`reconstruct` (a dataset supplies
    the arm, camera, markers and base pose; its frames are not used). Each ``step`` is one compiled call that
    takes the raw pixels: the fixed problem (models, camera, priors) is baked into it as constants, so nothing is
    flattened or masked eagerly per frame (measured on 2 cores: 1.09 -> about 0.7 ms per frame), and the
    program is kept on disk beside the compilation cache (``baked_program``): a tracker built in a later process
    loads it instead of tracing it.

    ``max_iterations`` caps each solve of a step (default by cost: :data:`STEP_ITERATIONS`). With ``recover=True`` a
    frame the warm start does not solve (the arm moved too far since the last frame, so the step stops at its
    iteration cap, goes non-finite or ends at a poor fit) is solved again from scratch as :func:`reconstruct` does
    (grid search and seeds), and its estimate has ``recovered=True``; with an outline beside markers, its markers
    are solved so and the step runs again from their fit (the outline is not searched from scratch there: measured
    on a 300-frame video, the first such search mid-stream, compiling, halved the tracked rate). The programs for
    that are compiled when the tracker is built, so a jump costs one batch solve of one frame, not a compile; so is
    the step's own (in the worker thread, meanwhile), so the first step costs no compile either.

    With ``prior`` (an :class:`~softshape_jax.prior.InputPrior` or its file), every ``step`` takes the frame's
    actuation ``inputs`` too, and the prior's Gaussian on the coefficients, predicted inside the compiled step,
    joins the frame's objective: frames whose markers are occluded still track.

    With ``cost="markers+contour"`` every ``step`` takes the frame's detected outline too (one per camera), and the
    outline adds to the markers' evidence as in :func:`reconstruct`, never overriding it (``_with_outline``). The
    costs that fit masks alone take each frame's ``masks`` (one per camera) instead of pixels and are fitted as
    :func:`reconstruct` fits them: ``contour`` in one camera by the mask's outline on the objective above (recovered
    by the outline's own search from scratch), judged by whether it covers the mask's outline and, where not,
    refitted both ways from the mask's seeds (``covered_or_refitted``, whose programs are compiled when the tracker
    is built, with ``recover``); ``centreline``, and ``contour`` in several cameras, by every view's centre line or
    outline matched both ways (``_curve_tracking``: in several cameras the step from the previous solution, the
    recovery from the masks' seeds; in one camera, whose mirror images in depth a warm start would keep, the masks'
    seeds with the previous solution as one more seed, every frame: ``recover`` and ``max_iterations`` do not
    apply).
    """

    def __init__(self, dataset: Any, basis: str | Basis = "pwc2", config: ReconstructConfig | None = None, *,
                 initial: Any = None, max_iterations: int | None = None, recover: bool = True, prior: Any = None,
                 **settings: Any):
        config, inputs = _split(config, settings)
        self.config = config
        self._recover = recover
        if max_iterations is None:
            max_iterations = STEP_ITERATIONS[config.cost]
        self._curves = self._judge = None
        if config.cost in ("contour", "centreline") and not hasattr(dataset, "views"):
            raise InputError(f"cost {config.cost!r} tracks a rig's masks: give the rig as a dataset "
                             f"(softshape_jax.io.load_rig), not plain arrays", key="cost")
        overridden = [name for name in ("arm", "camera", "markers_s_mm", "base_pose") if name in inputs]
        if config.cost in ("contour", "centreline") and overridden:
            raise InputError(f"cost {config.cost!r} tracks a rig's masks as the rig describes them: "
                             f"{', '.join(overridden)} cannot be given with it (set them in the rig)", key="cost")
        if fits_masks(dataset, config.cost):
            if prior is not None or inputs:
                raise InputError(f"cost {config.cost!r} tracks a rig's masks as they are: without a prior or "
                                 f"overrides", key="cost")
            self._curves = CurveSteps(dataset, basis, config, initial=initial, max_iterations=max_iterations,
                                      recover=recover)
            self.basis, self.prior = self._curves.fit.model.basis, None
            return
        if not hasattr(dataset, "observations"):
            views = (inputs["camera"].num_views,) if isinstance(inputs.get("camera"), Rig) else ()
            dataset = np.full((1, *views, len(inputs["markers_s_mm"]), 2, 2), np.nan)
        count = len(dataset.frame_ids) if hasattr(dataset, "observations") else 1
        outlines = [None] * count if config.cost != "markers" else None
        self.problem, frames = make_problem(dataset, basis, config, outlines=outlines, **inputs)
        problem = self.problem
        self.basis = problem.model.basis
        self._views = num_views(problem.model)
        if outlines is not None:  # (every step's outline is resampled to one size: one program)
            empty = self._outline([None] * self._views if self._views > 1 else None)
            frames = frames._replace(outline=jax.tree_util.tree_map(
                lambda x: np.broadcast_to(x, (count, *np.shape(x))), empty))
        n = problem.model.basis.num_coefficients
        self.prior = None
        if prior is not None:
            self.prior = as_prior(prior)
            check_prior(self.prior, problem.model.basis, problem.model.arm,
                        file=None if isinstance(prior, InputPrior) else prior)
            self.prior = in_precision(self.prior, config.dtype)
            count = frames.pixels.shape[0]
            frames = frames._replace(coefficient_prior=CoefficientPrior(np.zeros((count, n), problem.dtype),
                                                                        np.zeros((count, n, n), problem.dtype)))
        self._frame = rows(frames, np.zeros(1, dtype=int))  # a one-frame batch: the recovery's template
        self._shape = ((self._views,) if self._views > 1 else ()) + (frames.pixels.shape[1] // self._views, 2, 2)
        template = jax.tree_util.tree_map(lambda x: jnp.asarray(x[0]), frames)
        # (each step's pixels replace these: zeros keep the dataset's first frame out of the program's key)
        template = template._replace(pixels=jnp.zeros_like(template.pixels),
                                     observed=jnp.zeros_like(template.observed))
        # (committed to the device, as every step's output is: the program compiled for an uncommitted start
        # is another, measured compiling anew at the second step, 22-27 s with an outline)
        self._device = jax.devices()[0]
        self._coefficients = self._committed(np.zeros(n) if initial is None else initial)

        self._step = baked_program(_raw_step, (problem, template), max_iterations=max_iterations, loss=config.loss)
        self._predict = jit(predict)
        # The step's program is compiled now, in the worker thread, while the recovery's are compiled here.
        pixels = np.zeros(frames.pixels.shape[1:], problem.dtype)
        no_outline = template.outline
        compiled = in_worker(lambda: self._step.lower(self._coefficients, pixels, no_outline, self.prior,
                                                      self._no_inputs()).compile())
        if recover:  # (compiled now: the markers' recovery, which a frame with an outline starts from too; the
            # outline's own search where the cost has no markers)
            unseen = np.full(self._frame.pixels.shape[1:], np.nan)
            self._solve_from_scratch(unseen, self._no_inputs(), no_outline if config.cost == "contour" else None)
        if config.cost == "contour":  # (with the masks' fit that judges a step)
            self._judge = CurveSteps(dataset, self.basis, config, recover=recover, judge_only=True)
        compiled.exception()  # (a failure there is the first step's to raise, or not)

    @property
    def coefficients(self) -> Any:
        """``(n,)`` the last solution (the next step's start)."""
        return self._curves.coefficients if self._curves is not None else self._coefficients

    @coefficients.setter
    def coefficients(self, value: Any) -> None:
        if self._curves is not None:
            self._curves.coefficients = np.asarray(value, np.float64).reshape(self._curves.coefficients.shape)
        else:
            self._coefficients = self._committed(value)

    def _committed(self, coefficients: Any) -> jax.Array:
        """``coefficients`` in the problem's precision, committed to the step's device."""
        return jax.device_put(jnp.asarray(coefficients, self.problem.dtype), self._device)

    def _no_inputs(self) -> np.ndarray | None:
        return None if self.prior is None else np.asarray(self.prior.input_mean)

    def _input_values(self, inputs: Any) -> np.ndarray | None:
        """The prior's inputs ``(d,)`` from ``inputs`` (name -> number); refused where one is missing."""
        if self.prior is None:
            return None
        inputs = {} if inputs is None else inputs
        for name in self.prior.input_names:
            if name not in inputs or not np.isfinite(inputs[name]):
                raise InputError("the tracker's prior needs this input at every step", key=f"inputs.{name}")
        return np.array([inputs[name] for name in self.prior.input_names], self.problem.dtype)

    def _outline(self, outline: Any) -> Outline | None:
        """A step's ``outline`` argument as the program's :class:`~softshape_jax.model.Outline` (numpy, every
        camera's stacked), or None for a tracker of the markers alone."""
        if self.config.cost == "markers":
            if outline is not None:
                raise InputError("this tracker fits the markers alone: an outline needs cost='markers+contour'",
                                 key="outline")
            return None
        several = self._views > 1
        per_view = camera_outlines(outline, self._views, several)
        if len(per_view) != self._views:
            raise InputError(f"with {self._views} cameras a step's outline is {self._views} outlines, one per "
                             f"camera (or None)", key="outline")
        made = frame_outline(per_view, MAX_OUTLINE_POINTS, np.sqrt(self.config.contour_weight), False, several)
        return in_precision(made, self.config.dtype)

    def step(self, pixels: Any = None, inputs: Any = None, outline: Any = None, *, masks: Any = None) -> Estimate:
        """Solve one frame: ``pixels (M, 2, 2)`` (``(V, M, 2, 2)`` for a dataset's ``V`` cameras) with NaN for
        unseen edges, with a prior the frame's actuation ``inputs`` (name -> number, every input of the prior),
        and with ``cost="markers+contour"`` its detected ``outline``: the closed loop ``(K, 2)`` and which of its
        points lie on the image's border ``(K,)`` (as :meth:`~softshape_jax.extraction.Extraction.outlines`
        gives them; one per camera, None where a camera has none), or None; returns its :class:`Estimate`.

        The costs that fit masks alone (``contour``, ``centreline``) take the frame's ``masks`` instead: one
        ``(H, W)`` segmentation per camera (non-zero = arm; a single array for one camera), None where a camera
        has none."""
        masks_alone = self.config.cost in ("contour", "centreline")
        if masks_alone and (pixels is not None or outline is not None):
            raise InputError(f"cost {self.config.cost!r} fits masks alone: a step takes masks=, not pixels or an "
                             f"outline", key="masks")
        if not masks_alone and masks is not None:
            raise InputError(f"cost {self.config.cost!r} fits marker edges: a step takes pixels (and an outline), "
                             f"not masks", key="masks")
        if self._curves is not None:
            summary, recovered = self._curves.step(masks)
            return Estimate(*summary, converged=bool(converged(int(summary.status))), recovered=recovered)
        curve = None
        if masks_alone:
            curve = self._judge.curves(masks)[0]
            pixels, outline = np.full(self._shape, np.nan), curve.outline
        elif pixels is None:
            raise InputError("Tracker.step needs the frame's marker pixels", key="pixels")
        pixels = np.asarray(pixels, self.problem.dtype)
        if pixels.shape != self._shape:
            axes = "camera, marker" if self._views > 1 else "marker"
            raise InputError(f"Tracker.step expects pixels of shape {self._shape} ([{axes}, left/right, u/v], NaN "
                             f"where unseen), got {pixels.shape}")
        if np.isinf(pixels).any():
            where = tuple(int(i) for i in np.argwhere(np.isinf(pixels))[0])
            raise InputError(f"Tracker.step takes NaN for an unseen edge, got an infinite pixel at {where}")
        pixels = pixels.reshape(-1, 2, 2)
        values = self._input_values(inputs)
        outline = self._outline(outline)
        previous = self._coefficients
        self._coefficients, summary = self._step(self._committed(previous), pixels, outline, self.prior, values)
        status = int(summary.status)
        recovered = self._recover and not (converged(status) or status == Status.UNDERDETERMINED)
        if recovered:
            # (no markers: the outline's own search from scratch; else the markers', and with an outline the
            # step again from their fit, as reconstruct() seeds the outline)
            summary = self._solve_from_scratch(pixels, values, outline if masks_alone else None)
            stepped = not masks_alone and outline is not None and np.all(np.isfinite(summary.coefficients))
            if stepped:
                self._coefficients, summary = self._step(self._committed(summary.coefficients), pixels, outline,
                                                         self.prior, values)
            elif converged(int(summary.status)):
                self._coefficients = self._committed(summary.coefficients)
            status = int(summary.status)
        if curve is not None and curve.outline is not None:
            summary, refitted = self._judged(summary, curve, previous)
            recovered |= refitted
            status = int(summary.status)
        return Estimate(*summary, converged=bool(converged(status)), recovered=recovered)

    def _judged(self, summary: FrameSummary, curve: ViewCurve, previous: jax.Array) -> tuple[FrameSummary, bool]:
        """One camera's contour step's ``summary`` judged by the mask's ``curve`` as :func:`reconstruct` judges it
        (``covered_or_refitted``, refitted from the mask's seeds with ``recover``); whether it was refitted. A step
        the judgement leaves unconverged hands on ``previous``, the step's start, as an unconverged step does."""
        given = FrameSummary(*(np.asarray(x)[None] for x in summary))
        judged, took = covered_or_refitted(self._judge.fit, [[curve]], self._judge.base_pose, given, self.config,
                                           refit=self._recover)
        if took[0]:
            self._coefficients = self._committed(judged.coefficients[0])
        elif not converged(int(judged.status[0])) and converged(int(given.status[0])):
            self._coefficients = previous
        return FrameSummary(*(jnp.asarray(x[0]) for x in judged)), bool(took[0])

    def _solve_from_scratch(self, pixels: np.ndarray, values: np.ndarray | None,
                            outline: Outline | None = None) -> FrameSummary:
        """The markers' edges ``pixels`` (and an ``outline``, for a frame fitted by it alone) solved from scratch
        (grid search and seeds), with the prior's Gaussian."""
        pixels, observed = masked(np.asarray(pixels, self.problem.dtype)[None])
        batch_outline = None if outline is None else jax.tree_util.tree_map(lambda x: np.asarray(x)[None], outline)
        frame = self._frame._replace(pixels=pixels, observed=observed, outline=batch_outline)
        if values is not None:
            gaussian = self._predict(self.prior, values)
            frame = frame._replace(coefficient_prior=CoefficientPrior(*(np.asarray(x)[None] for x in gaussian)))
        summary = _from_scratch(self.problem, frame, self.config)
        return jax.tree_util.tree_map(lambda value: jnp.asarray(value[0]), summary)
