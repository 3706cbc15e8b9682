"""Learning a strain basis by gradient descent (optax Adam) on one of the outer losses of ``_objectives``.

The driver: split the frames into training and validation sets, seed every frame's coefficients by the full
reconstruction pipeline in the starting basis, then take optimiser steps (each one warm-started solve of every
training frame plus its adjoint, chunk by chunk), validating every few steps and keeping the best weights
(early stopping on the validation loss).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from tqdm.auto import tqdm

from .._cache import jit
from .._errors import InputError, check_fields
from ..evaluation import tracked_tips
from ..io import Dataset, load_dataset
from ..model import DEFAULT_STEPS, Basis, dictionary_functions, make_model, poses_single, save_basis
from ..reconstruction import BatchPolicy, ReconstructConfig, fetched, make_problem, placed, solve_frames
from ..simulation import truth_strains
from ..solve import ImplicitAdjoint
from ._layout import BasisLayout, dictionary_gram, initial_raw, learned_basis, orthonormal_weights, roughness
from ._objectives import (
    METHODS,
    TARGET_ADJOINTS,
    Chunk,
    Truth,
    joint_loss_and_gradient,
    solved_loss,
    solved_loss_and_gradient,
    supervised_loss,
    supervised_loss_and_gradient,
    trapezoid_weights,
)

INTEGRATION_CHECK_FACTOR = 8
"""The learned basis's integration error is measured against this many times the configured steps."""
CHECK_TURNS = 0.75
"""Amplitude of each function in the integration check, in turns over the arm (the seeding grid's range)."""


@dataclasses.dataclass(frozen=True)
class LearnConfig:
    """How a basis is learned (plain settings; none is traced).

    Attributes:
        dim: ``k``, functions per active strain (``k C`` coefficients).
        method: one of ``METHODS`` (see ``_objectives``; ``pca`` is the closed-form baseline of the truth).
        coupling: ``"per-strain"`` or ``"shared"`` (see ``_layout``).
        dictionary, size: the dictionary under the learned functions.
        start: the hand-made basis the weights start from (default ``poly{k-1}``).
        learning_rate: Adam's step size on the raw weights (and, in ``joint``, on ``L a``).
        max_steps: optimiser steps at most.
        validate_every: steps between validations.
        patience: validations without improvement before stopping early.
        min_improvement: relative decrease of the validation loss that counts as an improvement.
        roughness: weight of the P-spline penalty, added to the mean loss per frame.
        validation_fraction: frames held out for validation when no validation dataset is given.
        chunk_frames: frames per compiled solve (the programs are compiled for this size once).
        seed: the random split's seed.
        adjoint: how the solutions are differentiated (an :class:`~softshape_jax.solve.ImplicitAdjoint`;
            default by outer loss, ``_objectives.TARGET_ADJOINTS``).
        reconstruct: the inner solver's settings (integrator, steps, loss, strain prior, ...).
        progress: show a progress bar.
    """

    dim: int = 2
    method: str = "bilevel"
    coupling: str = "per-strain"
    dictionary: str = "bspline3"
    size: int = 12
    start: str | None = None
    learning_rate: float = 0.02
    max_steps: int = 150
    validate_every: int = 5
    patience: int = 4
    min_improvement: float = 1e-4
    roughness: float = 1.0
    validation_fraction: float = 0.2
    chunk_frames: int = 20
    seed: int = 0
    adjoint: ImplicitAdjoint | None = None
    reconstruct: ReconstructConfig = ReconstructConfig(progress=False)
    progress: bool = True

    def __post_init__(self):
        checks = [("method", self.method in METHODS, f"one of {list(METHODS)}"),
                  ("learning_rate", self.learning_rate > 0, "positive"),
                  ("max_steps", self.max_steps >= 0, "a non-negative whole number"),
                  ("validate_every", self.validate_every >= 1, "a positive whole number"),
                  ("patience", self.patience >= 1, "a positive whole number"),
                  ("roughness", self.roughness >= 0, "non-negative"),
                  ("validation_fraction", 0 <= self.validation_fraction < 1, "in [0, 1)"),
                  ("chunk_frames", self.chunk_frames >= 1, "a positive whole number")]
        check_fields(self, checks)


@dataclasses.dataclass(frozen=True)
class Learned:
    """A learned basis and how it was learned.

    Attributes:
        basis: the learned :class:`~softshape_jax.model.Basis` (a trainable one, weights orthonormalised).
        raw: its raw weights (``layout.raw_shape``).
        layout: its shape.
        history: one entry per step: ``step``, ``train`` (mean loss per training frame, roughness included),
            ``validation`` (where validated), ``seconds`` since the start.
        about: what ``basis.json`` records (see :func:`save_learned`).
    """

    basis: Basis
    raw: np.ndarray
    layout: BasisLayout
    history: list[dict]
    about: dict


class _Split:
    """Frames ``index`` of one dataset, padded and chunked for the compiled programs, with their current
    coefficients ``starts`` and the raw weights of the basis those are expressed in."""

    def __init__(self, problem, frames, coefficients, index, reference, has_reference, raw, config: LearnConfig):
        size = config.chunk_frames
        self.raw = raw
        self.sharding = config.reconstruct.batching.sharding()
        padded = -(-index.size // size) * size
        take = np.concatenate([index, np.repeat(index[-1:], padded - index.size)])
        mask = np.concatenate([np.ones(index.size), np.zeros(padded - index.size)]) * has_reference[take]
        taken = jax.tree_util.tree_map(lambda x: np.asarray(x)[take], frames)
        # Each chunk's frames spread over the devices (where its length divides among them), as reconstruct's are.
        self.chunks = [Chunk(problem.model, problem.options, jnp.sqrt(config.reconstruct.strain_prior),
                             *placed((jax.tree_util.tree_map(lambda x, b=b: x[b:b + size], taken), mask[b:b + size],
                                      reference[take][b:b + size]), self.sharding))
                       for b in range(0, padded, size)]
        self.starts = np.asarray(coefficients)[take]


@contextlib.contextmanager
def _timed(timings: dict, name: str):
    """Add the wall time of the block to ``timings[name]`` (the block must wait for its results)."""
    start = time.perf_counter()
    yield
    timings[name] = timings.get(name, 0.0) + time.perf_counter() - start


def _check_same_arm(datasets: Sequence[Dataset]):
    arm = datasets[0].arm
    for dataset in datasets[1:]:
        if dataset.arm != arm:
            raise InputError(f"every dataset must describe the same arm ({arm}), got {dataset.arm}",
                             file=str(dataset.file), key="arm")
    return arm


def _references(dataset: Dataset, calibration: Any) -> tuple[np.ndarray, np.ndarray]:
    """Tracker tip poses ``(F, 4, 4)`` (identity where none) and which frames have one ``(F,)``."""
    if calibration is None:
        return np.broadcast_to(np.eye(4), (dataset.num_frames, 4, 4)), np.ones(dataset.num_frames)
    tips = tracked_tips(dataset, calibration)
    has = np.all(np.isfinite(tips), axis=(1, 2))
    return np.where(has[:, None, None], tips, np.eye(4)), has.astype(np.float64)


def _split_frames(count: int, config: LearnConfig, has_validation: bool) -> tuple[np.ndarray, np.ndarray]:
    if has_validation or config.validation_fraction == 0:
        return np.arange(count), np.zeros(0, int)
    order = np.random.default_rng(config.seed).permutation(count)
    held = max(1, int(round(config.validation_fraction * count))) if count > 1 else 0
    return np.sort(order[held:]), np.sort(order[:held])


def learn_basis(
    datasets: Sequence[Dataset | str | Path],
    config: LearnConfig = LearnConfig(),
    *,
    validation: Sequence[Dataset | str | Path] = (),
    truths: Sequence[str | Path] = (),
    calibrations: Sequence[Any] = (),
) -> Learned:
    """Learn a basis of ``config.dim`` functions per active strain from the frames of ``datasets``.

    Args:
        datasets: training datasets (loaded or folders), all of the same arm.
        config: the settings.
        validation: datasets to validate on; without them ``config.validation_fraction`` of the training frames
            are held out.
        truths: ``supervised`` and ``pca``: each dataset's simulator ``truth.json`` (training, then validation).
        calibrations: ``tracker``: each dataset's calibration (a :class:`~softshape_jax.calibration.Calibration`
            or a JSON file with ``X_mag_cam`` and ``X_tip_sen``, as ``softshape calibrate`` writes it), training
            then validation.
    """
    started = time.perf_counter()
    train_sets = [d if isinstance(d, Dataset) else load_dataset(d) for d in datasets]
    valid_sets = [d if isinstance(d, Dataset) else load_dataset(d) for d in validation]
    if not train_sets:
        raise InputError("learning a basis needs at least one dataset", key="datasets")
    every = train_sets + valid_sets
    arm = _check_same_arm(every)
    layout = BasisLayout(config.dim, len(arm.strains), config.coupling, config.dictionary, config.size)
    gram = jnp.asarray(dictionary_gram(layout.dictionary, layout.size, arm.length_mm))
    raw = jnp.asarray(initial_raw(arm, layout, config.start))
    splits = _split_frames_of(every, len(train_sets), config)
    timings: dict = {}

    if config.method in ("supervised", "pca"):
        learned_raw, history = _learn_from_truth(arm, layout, gram, raw, every, splits, truths, config, timings)
    else:
        calibration_list = _calibrations(every, calibrations, config.method)
        with _timed(timings, "seeding"):
            train_parts, valid_parts = _problems(every, splits, raw, layout, gram, calibration_list, config)
        learned_raw, history = _learn_from_images(arm, layout, gram, raw, train_parts, valid_parts, config, timings)

    basis_ = learned_basis(arm, jnp.asarray(learned_raw), layout, gram)
    about = {
        "method": config.method, "dim": config.dim, "coupling": config.coupling,
        "coefficients": layout.num_coefficients,
        "dictionary": {"kind": layout.dictionary, "size": layout.size},
        "datasets": [str(d.path) for d in train_sets], "validation_datasets": [str(d.path) for d in valid_sets],
        "train_frames": int(sum(len(s[0]) for s in splits)), "validation_frames": int(sum(len(s[1]) for s in splits)),
        "start": config.start or f"poly{config.dim - 1}",
        "optimizer": "closed form" if config.method == "pca" else "adam", "learning_rate": config.learning_rate,
        "roughness": config.roughness, "roughness_value": float(roughness(basis_.weights)),
        "steps": len(history) - 1 if history else 0,
        "final": _final_losses(history),
        "integration": _integration_error(basis_, arm, config),
    }
    timings["total"] = time.perf_counter() - started
    about["seconds"] = {name: round(value, 2) for name, value in timings.items()}
    return Learned(basis_, np.asarray(learned_raw), layout, history, about)


def _split_frames_of(every, train_count, config):
    """Per dataset (training, then validation): ``(training frame indices, validation frame indices)``."""
    splits = []
    for i, dataset in enumerate(every):
        if i < train_count:
            splits.append(_split_frames(dataset.num_frames, config, len(every) > train_count))
        else:
            splits.append((np.zeros(0, int), np.arange(dataset.num_frames)))
    return splits


def _calibrations(every, calibrations, method):
    if method != "tracker":
        return [None] * len(every)
    if len(calibrations) != len(every):
        raise InputError(f"the tracker method needs one calibration (X_mag_cam, X_tip_sen) per dataset: "
                         f"{len(every)} datasets, {len(calibrations)} calibrations", key="calibration")
    found = [_calibration(c) for c in calibrations]
    for dataset in every:
        if not np.any(dataset.has_tracker):
            raise InputError("the tracker method needs tracker readings; this dataset has none",
                             file=str(dataset.file), key="tracker")
    return found


def _calibration(value):
    """A calibration object, or one read from a JSON file with ``X_mag_cam`` and ``X_tip_sen``."""
    from ..calibration import Calibration

    if not isinstance(value, str | Path):
        return value
    path = Path(value)
    try:
        doc = json.loads(path.read_text())
        transforms = [np.asarray(doc[key], np.float64) for key in ("X_mag_cam", "X_tip_sen")]
    except FileNotFoundError:
        raise InputError("calibration file not found", file=str(path)) from None
    except (ValueError, KeyError, TypeError) as error:
        raise InputError(f"expected a JSON object with X_mag_cam and X_tip_sen ({error})", file=str(path)) from None
    if any(t.shape != (4, 4) or not np.all(np.isfinite(t)) for t in transforms):
        raise InputError("X_mag_cam and X_tip_sen must be finite 4 x 4 matrices", file=str(path), key="X_mag_cam")
    return Calibration(np.eye(4), float("nan"), *transforms)


def _problems(every, splits, raw, layout, gram, calibrations, config):
    """Per dataset, the training and validation parts, their coefficients seeded by the reconstruction in the
    starting basis (``raw``)."""
    start_basis = learned_basis(every[0].arm, raw, layout, gram)
    train_parts, valid_parts = [], []
    policy = BatchPolicy().for_backend()
    for dataset, (train, valid), calibration in zip(every, splits, calibrations, strict=True):
        if dataset.base_pose is None:
            raise InputError("base_pose is null: calibrate the dataset first (softshape calibrate)",
                             file=str(dataset.file), key="base_pose")
        problem, frames = make_problem(dataset, start_basis, config.reconstruct)
        reference, has = _references(dataset, calibration)
        seeded = solve_frames(problem, frames, max_iterations=config.reconstruct.max_iterations,
                              loss=config.reconstruct.loss, lifts=config.reconstruct.lifts, policy=policy)
        for index, parts in ((train, train_parts), (valid, valid_parts)):
            if index.size:
                parts.append(_Split(problem, frames, seeded.coefficients, index, reference, has, raw, config))
    return train_parts, valid_parts


def _evaluate_parts(parts, raw, gram, config, layout, *, gradient: bool):
    """Sum of the outer loss over ``parts`` in the basis of ``raw`` and, if asked, its gradient; each part's
    solutions become its next warm starts."""
    target = "tracker" if config.method == "tracker" else "cost"
    total, grad = 0.0, jnp.zeros_like(raw)
    program = solved_loss_and_gradient if gradient else solved_loss
    for part in parts:
        solutions = []
        for i, chunk in enumerate(part.chunks):
            size = config.chunk_frames
            out = program(raw, part.raw, placed(part.starts[i * size:(i + 1) * size], part.sharding), chunk, gram,
                          config.reconstruct.max_iterations, layout=layout, loss=config.reconstruct.loss,
                          target=target, adjoint=config.adjoint or TARGET_ADJOINTS[target])
            (value, (x, _, _)), g = out if gradient else (out, None)
            total = total + value
            grad = grad + g if gradient else grad
            solutions.append(x)
        part.starts, part.raw = np.concatenate(fetched(solutions)), raw
    return total, grad


def _penalty(raw, layout, gram, weight):
    return weight * roughness(orthonormal_weights(raw, layout, gram))


_penalty_and_gradient = jit(jax.value_and_grad(_penalty), static_argnames=("layout",))


def _optimizer(config: LearnConfig) -> optax.GradientTransformation:
    """Adam with a cosine decay of the step size to a tenth over ``max_steps`` (late steps refine, not wander)."""
    return optax.adam(optax.cosine_decay_schedule(config.learning_rate, max(config.max_steps, 1), alpha=0.1))


def _descend(params, train_step, validate, raw_of, config: LearnConfig, timings: dict, label: str):
    """Adam steps on ``params``, validating every ``validate_every`` steps and stopping after ``patience``
    validations without improvement; returns the best raw weights (``raw_of(params)``) and the history.

    ``train_step(params, with_gradient) -> (mean loss per frame, gradient)``, penalty included (its time is
    ``timings[label]``); ``validate(raw) -> mean loss per validation frame`` or None without validation frames.
    """
    optimizer = _optimizer(config)
    state = optimizer.init(params)
    history, best, waited, started = [], (np.inf, np.asarray(raw_of(params))), 0, time.perf_counter()
    with tqdm(total=config.max_steps, desc=f"learn-basis ({config.method})", unit="step",
              disable=not config.progress) as bar:
        for step in range(config.max_steps + 1):
            with _timed(timings, label):
                train, grads = train_step(params, step < config.max_steps)
            entry = {"step": step, "train": train, "seconds": round(time.perf_counter() - started, 3)}
            if step % config.validate_every == 0 or step == config.max_steps:
                with _timed(timings, "validation"):
                    entry["validation"] = validate(raw_of(params))
                score = entry["validation"] if entry["validation"] is not None else train
                if score < best[0] * (1.0 - config.min_improvement):
                    best, waited = (score, np.asarray(raw_of(params))), 0
                else:
                    waited += 1
            history.append(entry)
            bar.set_postfix(train=f"{train:.4g}", validation=f"{best[0]:.4g}")
            if step == config.max_steps or waited >= config.patience:
                break
            with _timed(timings, "optimizer"):
                updates, state = optimizer.update(grads, state, params)
                params = jax.block_until_ready(optax.apply_updates(params, updates))
            bar.update(1)
    return best[1], history


def _learn_from_images(arm, layout, gram, raw, train_parts, valid_parts, config, timings):
    """Adam on ``bilevel``, ``tracker`` or ``joint``; validation by the solved loss of the held-out frames."""
    train_count = max(sum(float(np.sum(np.asarray(c.mask))) for p in train_parts for c in p.chunks), 1.0)
    valid_count = max(sum(float(np.sum(np.asarray(c.mask))) for p in valid_parts for c in p.chunks), 1.0)
    joint = config.method == "joint"

    def train_step(params, with_gradient):
        current = params[0] if joint else params
        if joint:
            value, (grad_raw, grad_coefficients) = _joint_step(params, train_parts, gram, config, layout)
        else:
            value, grad_raw = _evaluate_parts(train_parts, current, gram, config, layout, gradient=with_gradient)
        penalty, penalty_grad = _penalty_and_gradient(current, layout, gram, config.roughness)
        grad_raw = grad_raw / train_count + penalty_grad
        grads = (grad_raw, [g / train_count for g in grad_coefficients]) if joint else grad_raw
        return float(value) / train_count + float(penalty), grads

    def validate(current):
        if not valid_parts:
            return None
        value, _ = _evaluate_parts(valid_parts, current, gram, config, layout, gradient=False)
        return float(value) / valid_count + float(_penalty(current, layout, gram, config.roughness))

    params = (raw, [jnp.asarray(p.starts) * arm.length_mm for p in train_parts]) if joint else raw
    return _descend(params, train_step, validate, (lambda p: p[0]) if joint else (lambda p: p), config, timings,
                    "solves_and_adjoint")


def _joint_step(params, train_parts, gram, config, layout):
    """The joint loss summed over the training parts and its gradient ``(raw, [L a per part])``."""
    raw, coefficients = params
    total, grad_raw, grad_coefficients = 0.0, jnp.zeros_like(raw), []
    size = config.chunk_frames
    for part, scaled in zip(train_parts, coefficients, strict=True):
        grads = []
        for i, chunk in enumerate(part.chunks):
            value, (g_raw, g_a) = joint_loss_and_gradient((raw, scaled[i * size:(i + 1) * size]), chunk, gram,
                                                          layout=layout, loss=config.reconstruct.loss)
            total, grad_raw = total + value, grad_raw + g_raw
            grads.append(g_a)
        grad_coefficients.append(jnp.concatenate(grads))
    return total, (grad_raw, grad_coefficients)


def _learn_from_truth(arm, layout, gram, raw, every, splits, truths, config, timings):
    """``pca`` (closed form) or ``supervised`` (Adam on the projection residual) from simulator strains."""
    if len(truths) != len(every):
        raise InputError(f"the {config.method} method needs one truth.json per dataset: {len(every)} datasets, "
                         f"{len(truths)} truth files", key="truth")
    parts = {"train": [], "validation": []}
    for dataset, truth_path, (train, valid) in zip(every, truths, splits, strict=True):
        s, strains = truth_strains(truth_path, dataset.frame_ids)
        active = strains[..., list(arm.strain_indices)]
        for name, index in (("train", train), ("validation", valid)):
            if index.size:
                parts[name].append(Truth(jnp.asarray(s), jnp.asarray(active[index]), jnp.ones(index.size)))
    if config.method == "pca":
        found = pca_raw(arm, layout, parts["train"], config.roughness)
        value = _truth_loss(found, parts["train"], arm, layout, gram, config)
        entry = {"step": 0, "train": value, "validation": _truth_loss(found, parts["validation"], arm, layout,
                                                                        gram, config) if parts["validation"] else None,
                 "seconds": 0.0}
        return found, [entry]
    train_count = sum(t.strains.shape[0] for t in parts["train"])

    def train_step(params, with_gradient):
        value, grads = 0.0, jnp.zeros_like(params)
        for truth in parts["train"]:
            v, g = supervised_loss_and_gradient(params, truth, gram, layout=layout, arm=arm)
            value, grads = value + v, grads + g
        penalty, penalty_grad = _penalty_and_gradient(params, layout, gram, config.roughness)
        return float(value) / train_count + float(penalty), grads / train_count + penalty_grad

    def validate(current):
        return _truth_loss(current, parts["validation"], arm, layout, gram, config) if parts["validation"] else None

    return _descend(raw, train_step, validate, lambda p: p, config, timings, "loss_and_gradient")


def _truth_loss(raw, truths, arm, layout, gram, config) -> float:
    count = sum(t.strains.shape[0] for t in truths)
    total = sum(float(supervised_loss(jnp.asarray(raw), t, gram, layout=layout, arm=arm)) for t in truths)
    return total / count + float(_penalty(jnp.asarray(raw), layout, gram, config.roughness))


def pca_raw(arm, layout: BasisLayout, truths: Sequence[Truth], roughness_weight: float) -> np.ndarray:
    """Raw weights of the principal components of the true strains in the dictionary's span: the closed-form
    minimum of the supervised loss (projection residual plus the roughness penalty) over orthonormal functions.

    Uncentred (the basis must hold the strains themselves), in the ``L2([0, L])`` inner product, penalised like
    Silverman's smoothed functional PCA: the top ``k`` eigenvectors of ``L^2 M - lambda P`` in the metric ``G``
    (``M`` the mean outer product of the profiles' projections ``(1/L) int b_d kappa ds``, ``P`` the P-spline
    penalty, ``G`` the dictionary's Gram matrix; both integrals by the trapezoid rule on the truth's samples, as
    the supervised loss takes them), per strain or, shared, for all strains at once. Where the strains span fewer
    functions than asked for, the penalty picks the smoothest of the rest.
    """
    s = np.asarray(truths[0].s_mm)
    weights = np.asarray(trapezoid_weights(jnp.asarray(s))) / arm.length_mm
    atoms = np.asarray(dictionary_functions(layout.dictionary, layout.size, arm.length_mm, jnp.asarray(s)))
    strains = np.concatenate([np.asarray(t.strains) for t in truths])  # (F, S, C)
    moments = np.einsum("s,sd,fsc->fcd", weights, atoms, strains)  # (F, C, D)
    gram = atoms.T @ (weights[:, None] * atoms)
    difference = np.diff(np.eye(layout.size), n=2, axis=0)
    penalty = difference.T @ difference

    def components(m: np.ndarray, metric: np.ndarray, rough: np.ndarray, count: int) -> np.ndarray:
        factor = np.linalg.cholesky(metric)
        target = arm.length_mm**2 * m.T @ m / m.shape[0] - roughness_weight * rough
        inverse = np.linalg.inv(factor)
        values, vectors = np.linalg.eigh(inverse @ target @ inverse.T)
        return (inverse.T @ vectors[:, ::-1][:, :count]).T  # (count, X), orthonormal in ``metric``

    if layout.coupling == "shared":
        eye = np.eye(layout.strains)
        found = components(moments.reshape(moments.shape[0], -1), np.kron(eye, gram), np.kron(eye, penalty),
                           layout.num_coefficients)
        return found.reshape(layout.raw_shape)
    return np.stack([components(moments[:, c], gram, penalty, layout.dim) for c in range(layout.strains)], axis=1)


def _final_losses(history: list[dict]) -> dict:
    validated = [h for h in history if h.get("validation") is not None]
    best = min(validated, key=lambda h: h["validation"]) if validated else (history[-1] if history else {})
    return {"train": best.get("train"), "validation": best.get("validation"), "best_step": best.get("step")}


@jit
def _tip_positions(model, coefficients: jax.Array) -> jax.Array:
    """Tip positions ``(B, 3)`` of coefficients ``(B, n)`` from an identity base."""
    return jax.vmap(poses_single, in_axes=(None, 0, None))(model, coefficients, jnp.eye(4))[:, -1, :3, 3]


def _integration_error(basis_: Basis, arm, config: LearnConfig) -> dict:
    """How well the configured integrator integrates the learned basis: every function alone, at plus and minus
    ``CHECK_TURNS`` turns over the arm, integrated with the configured steps and with ``INTEGRATION_CHECK_FACTOR``
    times as many; the largest tip difference (mm)."""
    steps = config.reconstruct.steps or DEFAULT_STEPS
    amplitude = 2.0 * np.pi * CHECK_TURNS / basis_.length_mm
    coefficients = jnp.asarray(np.concatenate([np.eye(basis_.num_coefficients), -np.eye(basis_.num_coefficients)])
                               * amplitude)

    def tips(count: int) -> np.ndarray:
        model = make_model(arm, basis_, None, [basis_.length_mm], integrator=config.reconstruct.integrator,
                           steps=count)
        return np.asarray(_tip_positions(model, coefficients))

    difference = np.linalg.norm(tips(steps) - tips(INTEGRATION_CHECK_FACTOR * steps), axis=1)
    return {"integrator": config.reconstruct.integrator, "steps": steps,
            "reference_steps": INTEGRATION_CHECK_FACTOR * steps, "turns": CHECK_TURNS,
            "max_tip_difference_mm": float(np.max(difference))}


def save_learned(path: str | Path, learned: Learned) -> Path:
    """Write the learned basis as ``softshape-basis/1`` (functions sampled, the dictionary weights, and a
    ``learning`` entry: method, dim, coupling, dictionary, datasets, frames, final losses, integration check)."""
    path = Path(path)
    save_basis(path, learned.basis, about=learned.about)
    return path

