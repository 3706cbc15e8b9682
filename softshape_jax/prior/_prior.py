"""Fusing the actuation inputs: a map from a frame's inputs (pressures, tendon lengths) to a Gaussian on its
strain coefficients, fitted to reconstructed frames, that the objective adds where the camera sees too little
(the seed paper's remedy for occlusion: "accept and fuse other sensor measurements ... such as the internal
pressures").

The map is a Gaussian process with matrix-normal outputs: the centred coefficients ``Y (N, n)`` of ``N`` training
frames are ``Y ~ MN(0, K + eta I, B)``, one input kernel ``K`` shared by the ``n`` coefficients and one output
covariance ``B`` (the frames' noise ``eta B`` has the same shape). ``B`` has the closed-form maximum
``Y^T (K + eta I)^-1 Y / N``, so the marginal likelihood left to maximise,
``-n/2 log|K + eta I| - N/2 log|B(K, eta)|``, depends only on the kernel's few hyperparameters. A new frame with
inputs ``x`` gets the predictive

    mean(x) = ybar + k(x)^T (K + eta I)^-1 Y,      Sigma(x) = v(x) B,
    v(x) = k(x, x) + eta - k(x)^T (K + eta I)^-1 k(x)

(``k(x)`` its kernel against the training inputs), whose spread grows away from the training inputs. Two kernels
(``KERNELS``): ``rbf``, squared exponential with one length per input (ARD) and the noise ratio ``eta`` as
hyperparameters, and ``poly``, ``s^2 phi(x)^T phi(x')`` over the monomials of the inputs up to ``degree`` with
``eta = 1``, which is Bayesian ridge regression (``lambda = 1 / s^2``, chosen by the same marginal likelihood).
Inputs are standardised by the training frames' mean and deviation.

Measured on a simulated 9 x 9 pressure grid split like a chessboard (``benchmarks/prior_benchmark.py``, tabled in
docs/guide/actuation-prior.md), ``rbf``'s mean alone puts held-out tips 3.1 mm (``pwc2``) and 4.0 mm (``poly3``)
from the truth, ``poly`` of degree 2 and 3 5.1-23.8 mm, with held-out coefficient errors within 10 % of each
other: ``rbf`` is the default.
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import json
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import scipy.optimize

from .._cache import jit
from .._errors import InputError
from .._files import write_json_atomically
from ..model import Arm, Basis, CoefficientPrior

PRIOR_FORMAT = "softshape-prior/1"
KERNELS = ("rbf", "poly")
DEFAULT_DEGREE = 3
SIGNATURE_POINTS = 17
"""Arc lengths where the prior file samples its basis, so that a prior for another basis of the same name and size
(a different basis file) is refused."""
HYPERPARAMETER_BOUNDS = (-9.0, 6.0)
"""Natural logarithms of every hyperparameter are kept in this range (lengths in standardised units: 1e-4 to 400;
the noise ratio above 1e-4, so that the training Gram matrix stays invertible on noise-free data)."""
OUTPUT_JITTER = 1e-9
"""Of the output covariance's mean diagonal, added to it: a coefficient constant over the training frames keeps a
finite precision."""


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class InputPrior:
    """A fitted map from inputs to a Gaussian on coefficients (a pytree: the arrays are traced, so a new prior of the
    same sizes does not compile again).

    Attributes:
        kernel: ``"rbf"`` or ``"poly"`` (``KERNELS``).
        degree: the ``poly`` kernel's monomial degree (0 for ``rbf``).
        input_names: the ``d`` inputs, in the order of the arrays.
        basis_name: the basis the coefficients belong to.
        arm: the arm they were reconstructed on.
        train_inputs: ``(N, d)`` the training frames' inputs.
        train_coefficients: ``(N, n)`` their reconstructed coefficients.
        input_mean, input_scale: ``(d,)`` the inputs' standardisation.
        log_lengthscales: ``(d,)`` (``rbf``; zeros for ``poly``).
        log_signal: ``()`` ``log s^2`` (0 for ``rbf``).
        log_noise: ``()`` ``log eta`` (0 for ``poly``).
        covariance: ``(n, n)`` the output covariance ``B``.
        basis_signature: ``(SIGNATURE_POINTS, 3, n)`` the basis matrix at ``signature_s_mm``.
        signature_s_mm: ``(SIGNATURE_POINTS,)``.
    """

    kernel: str = dataclasses.field(metadata=dict(static=True))
    degree: int = dataclasses.field(metadata=dict(static=True))
    input_names: tuple[str, ...] = dataclasses.field(metadata=dict(static=True))
    basis_name: str = dataclasses.field(metadata=dict(static=True))
    arm: Arm = dataclasses.field(metadata=dict(static=True))
    train_inputs: jax.Array
    train_coefficients: jax.Array
    input_mean: jax.Array
    input_scale: jax.Array
    log_lengthscales: jax.Array
    log_signal: jax.Array
    log_noise: jax.Array
    covariance: jax.Array
    basis_signature: jax.Array
    signature_s_mm: jax.Array

    @property
    def num_coefficients(self) -> int:
        return int(np.shape(self.train_coefficients)[1])


def _monomials(x: jax.Array, degree: int) -> jax.Array:
    """``(..., d) -> (..., p)``: every monomial of the inputs of total degree at most ``degree``, 1 first."""
    d = x.shape[-1]
    terms = [jnp.ones(x.shape[:-1])]
    for order in range(1, degree + 1):
        for combination in itertools.combinations_with_replacement(range(d), order):
            terms.append(jnp.prod(x[..., list(combination)], axis=-1))
    return jnp.stack(terms, axis=-1)


def _kernel(kind: str, degree: int, hyper: tuple[jax.Array, jax.Array], a: jax.Array, b: jax.Array) -> jax.Array:
    """The input kernel ``(P, d), (Q, d) -> (P, Q)`` on standardised inputs; ``hyper = (log lengths, log s^2)``."""
    log_lengthscales, log_signal = hyper
    if kind == "rbf":
        scaled_a, scaled_b = a / jnp.exp(log_lengthscales), b / jnp.exp(log_lengthscales)
        squared = jnp.sum((scaled_a[:, None] - scaled_b[None]) ** 2, axis=-1)
        return jnp.exp(-0.5 * squared)
    return jnp.exp(log_signal) * _monomials(a, degree) @ _monomials(b, degree).T


def _standardised(prior: InputPrior, inputs: jax.Array) -> jax.Array:
    return (inputs - prior.input_mean) / prior.input_scale


def _gram(prior: InputPrior) -> tuple[jax.Array, jax.Array]:
    """The training frames' ``K + eta I`` ``(N, N)`` and the standardised training inputs ``(N, d)``."""
    x = _standardised(prior, prior.train_inputs)
    gram = _kernel(prior.kernel, prior.degree, (prior.log_lengthscales, prior.log_signal), x, x)
    return gram + jnp.exp(prior.log_noise) * jnp.eye(x.shape[0]), x


def _negative_log_likelihood(kind: str, degree: int, log_lengthscales, log_signal, log_noise, x, centred):
    """``n/2 log|K + eta I| + N/2 log|B|`` with ``B = Y^T (K + eta I)^-1 Y / N`` (the constant dropped)."""
    count, n = centred.shape
    gram = _kernel(kind, degree, (log_lengthscales, log_signal), x, x) + jnp.exp(log_noise) * jnp.eye(count)
    factor = jnp.linalg.cholesky(gram)
    solved = jax.scipy.linalg.cho_solve((factor, True), centred)
    output = centred.T @ solved / count
    output = output + OUTPUT_JITTER * jnp.trace(output) / n * jnp.eye(n)
    return n * jnp.sum(jnp.log(jnp.diag(factor))) + 0.5 * count * jnp.linalg.slogdet(output)[1]


@functools.partial(jit, static_argnames=("kind", "degree"))
def _likelihood_and_gradient(free: jax.Array, x: jax.Array, centred: jax.Array, *, kind: str, degree: int):
    def value(free):
        d = x.shape[1]
        if kind == "rbf":
            return _negative_log_likelihood(kind, degree, free[:d], 0.0, free[d], x, centred)
        return _negative_log_likelihood(kind, degree, jnp.zeros(d), free[0], 0.0, x, centred)

    return jax.value_and_grad(value)(free)


def fit_input_prior(inputs: Any, coefficients: Any, input_names: Sequence[str], basis_: Basis, arm: Arm, *,
                    kernel: str = "rbf", degree: int = DEFAULT_DEGREE) -> InputPrior:
    """Fit the map from ``inputs (N, d)`` to ``coefficients (N, n)`` (see the module docstring): hyperparameters
    by marginal likelihood (L-BFGS-B from a few starts, exact gradients), the output covariance in closed form.

    Raises:
        InputError: an unknown kernel, non-finite values, or fewer frames than the map has parameters to fit.
    """
    if kernel not in KERNELS:
        raise InputError(f"unknown kernel {kernel!r}; choose one of {list(KERNELS)}", key="kernel")
    inputs, coefficients = np.asarray(inputs, np.float64), np.asarray(coefficients, np.float64)
    count, d = inputs.shape
    needed = max(3, coefficients.shape[1] + 1, _monomials(jnp.zeros((1, d)), degree).shape[1] + 1
                 if kernel == "poly" else 0)
    if count < needed:
        raise InputError(f"{count} training frames (converged, with every input) are too few: the {kernel} map "
                         f"needs at least {needed}", key="inputs")
    if not (np.all(np.isfinite(inputs)) and np.all(np.isfinite(coefficients))):
        raise InputError("training inputs and coefficients must be finite", key="inputs")
    input_mean, input_scale = inputs.mean(axis=0), inputs.std(axis=0)
    input_scale = np.where(input_scale > 0, input_scale, 1.0)
    x = (inputs - input_mean) / input_scale
    centred = coefficients - coefficients.mean(axis=0)
    starts = ([np.r_[np.full(d, np.log(length)), np.log(noise)] for length in (0.5, 2.0) for noise in (1e-3, 1e-1)]
              if kernel == "rbf" else [np.array([np.log(signal)]) for signal in (1e-2, 1.0, 1e2)])

    def objective(free):
        value, gradient = _likelihood_and_gradient(jnp.asarray(free), x, centred, kind=kernel, degree=degree)
        return float(value), np.asarray(gradient)

    fits = [scipy.optimize.minimize(objective, start, jac=True, method="L-BFGS-B",
                                    bounds=[HYPERPARAMETER_BOUNDS] * start.size) for start in starts]
    best = min((fit for fit in fits if np.isfinite(fit.fun)), key=lambda fit: fit.fun).x
    if kernel == "rbf":
        log_lengthscales, log_signal, log_noise = best[:d], 0.0, best[d]
    else:
        log_lengthscales, log_signal, log_noise = np.zeros(d), best[0], 0.0
    prior = _assembled(kernel, degree if kernel == "poly" else 0, tuple(input_names), basis_, arm, inputs,
                       coefficients, input_mean, input_scale, log_lengthscales, log_signal, log_noise,
                       covariance=None)
    gram, _ = _gram(prior)
    covariance = centred.T @ np.linalg.solve(np.asarray(gram), centred) / count
    n = coefficients.shape[1]
    covariance = covariance + OUTPUT_JITTER * np.trace(covariance) / n * np.eye(n)
    return dataclasses.replace(prior, covariance=jnp.asarray(0.5 * (covariance + covariance.T)))


def _assembled(kernel, degree, input_names, basis_: Basis, arm, inputs, coefficients, input_mean, input_scale,
               log_lengthscales, log_signal, log_noise, covariance) -> InputPrior:
    s_mm = np.linspace(0.0, arm.length_mm, SIGNATURE_POINTS)
    n = coefficients.shape[1]
    return InputPrior(
        kernel=kernel, degree=int(degree), input_names=tuple(input_names), basis_name=basis_.name, arm=arm,
        train_inputs=jnp.asarray(inputs), train_coefficients=jnp.asarray(coefficients),
        input_mean=jnp.asarray(input_mean), input_scale=jnp.asarray(input_scale),
        log_lengthscales=jnp.asarray(log_lengthscales, jnp.float64), log_signal=jnp.asarray(log_signal, jnp.float64),
        log_noise=jnp.asarray(log_noise, jnp.float64),
        covariance=jnp.eye(n) if covariance is None else jnp.asarray(covariance, jnp.float64),
        basis_signature=jnp.asarray(basis_.matrix(jnp.asarray(s_mm))), signature_s_mm=jnp.asarray(s_mm))


def predict(prior: InputPrior, inputs: jax.Array) -> CoefficientPrior:
    """The Gaussian on one frame's coefficients from its ``inputs (d,)`` (in ``prior.input_names``' order): the
    predictive mean ``(n,)`` and the factor ``(n, n)`` with ``factor^T factor = Sigma(inputs)^-1``. ``vmap`` it for
    many frames; everything is traced."""
    gram, x = _gram(prior)
    point = _standardised(prior, inputs)[None]
    hyper = (prior.log_lengthscales, prior.log_signal)
    cross = _kernel(prior.kernel, prior.degree, hyper, point, x)[0]  # (N,)
    factor = jnp.linalg.cholesky(gram)
    solved = jax.scipy.linalg.cho_solve((factor, True), cross)
    coefficients = prior.train_coefficients
    average = jnp.mean(coefficients, axis=0)
    mean = average + solved @ (coefficients - average)
    own = _kernel(prior.kernel, prior.degree, hyper, point, point)[0, 0]
    variance = jnp.maximum(own + jnp.exp(prior.log_noise) - cross @ solved, jnp.finfo(jnp.float64).tiny)
    output_factor = jnp.linalg.cholesky(prior.covariance)  # B = C C^T, so Sigma^-1 = C^-T C^-1 / v
    whitening = jax.scipy.linalg.solve_triangular(output_factor, jnp.eye(output_factor.shape[0]), lower=True)
    return CoefficientPrior(mean, whitening / jnp.sqrt(variance))


@jit
def predict_frames(prior: InputPrior, inputs: jax.Array) -> CoefficientPrior:
    """:func:`predict` of every frame of ``inputs (F, d)``: means ``(F, n)``, factors ``(F, n, n)``."""
    return jax.vmap(predict, in_axes=(None, 0))(prior, inputs)


def check_prior(prior: InputPrior, basis_: Basis, arm: Arm, *, file: str | os.PathLike | None = None) -> None:
    """Refuse (``InputError``) a prior fitted for another arm or another basis than the reconstruction's."""
    if prior.arm != arm:
        raise InputError(f"the prior is for another arm ({_arm_words(prior.arm)}) than the dataset's "
                         f"({_arm_words(arm)})", file=file, key="arm")
    theirs = (prior.basis_name, prior.num_coefficients)
    if theirs != (basis_.name, basis_.num_coefficients):
        raise InputError(f"the prior is for basis {prior.basis_name} ({prior.num_coefficients} coefficients), the "
                         f"reconstruction uses {basis_.name} ({basis_.num_coefficients}): fit a prior for this "
                         f"basis (softshape fit-prior DATASET --basis {basis_.name})", file=file, key="basis")
    mine = np.asarray(basis_.matrix(jnp.asarray(prior.signature_s_mm)))
    if not np.allclose(mine, np.asarray(prior.basis_signature), rtol=1e-9, atol=1e-12):
        raise InputError(f"the prior's basis {prior.basis_name} has other functions than this reconstruction's "
                         "basis of the same name (another basis file?)", file=file, key="basis")


def _arm_words(arm: Arm) -> str:
    radius = (f"radius {arm.radius_mm:g} mm" if arm.constant_radius else
              "radius profile " + ", ".join(f"[{s:g}, {r:g}]" for s, r in arm.radius_mm) + " mm")
    return f"{arm.length_mm:g} mm long, {radius}, strains {list(arm.strains)}"


def _radius_entry(value: Any) -> float | list:
    """A prior file's ``arm.radius_mm`` for :class:`Arm`: a number as a float, a profile (a list of ``[s_mm, r_mm]``)
    as it is (the arm checks it); anything else a ``TypeError``."""
    if isinstance(value, list):
        return value
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise TypeError(f"radius_mm must be a number or a list of [s_mm, r_mm] knots, got {value!r}")
    return float(value)


def frame_inputs(prior: InputPrior, inputs: Mapping[str, Any], frame_ids: Sequence[str], *,
                 file: str | os.PathLike | None = None) -> np.ndarray:
    """The inputs the prior needs, ``(F, d)`` in its order, from ``inputs`` (name -> ``(F,)``, NaN where a frame
    lacks it: :attr:`Dataset.inputs`). A frame lacking one is refused, named with the key (``InputError``)."""
    count = len(frame_ids)
    columns = []
    for name in prior.input_names:
        values = np.asarray(inputs[name], np.float64) if name in inputs else np.full(count, np.nan)
        missing = np.flatnonzero(~np.isfinite(values))
        if missing.size:
            raise InputError(f"the prior needs this input and the frame has none ({missing.size} of {count} frames "
                             f"lack it)", file=file, frame=frame_ids[missing[0]], key=f"inputs.{name}")
        columns.append(values)
    return np.stack(columns, axis=1).reshape(count, len(prior.input_names))


def prior_document(prior: InputPrior, *, frame_ids: Sequence[str] | None = None, about: dict | None = None) -> dict:
    """The ``softshape-prior/1`` JSON content of ``prior`` (docs/formats.md: the prior file)."""
    arm = prior.arm
    array = lambda value: np.asarray(value, np.float64).tolist()  # noqa: E731
    return {
        "format": PRIOR_FORMAT,
        "kernel": prior.kernel,
        **({"degree": prior.degree} if prior.kernel == "poly" else {}),
        "basis": {"name": prior.basis_name, "num_coefficients": prior.num_coefficients,
                  "signature_s_mm": array(prior.signature_s_mm), "signature": array(prior.basis_signature)},
        "arm": arm.as_json(),
        "input_names": list(prior.input_names),
        "input_mean": array(prior.input_mean),
        "input_scale": array(prior.input_scale),
        "hyperparameters": {"lengthscales": array(np.exp(prior.log_lengthscales)),
                            "signal": float(np.exp(prior.log_signal)), "noise": float(np.exp(prior.log_noise))},
        "covariance": array(prior.covariance),
        "training": {**({"frame_ids": list(frame_ids)} if frame_ids is not None else {}),
                     "inputs": array(prior.train_inputs), "coefficients": array(prior.train_coefficients)},
        **({"about": about} if about else {}),
    }


def save_prior(path: str | os.PathLike, prior: InputPrior, *, frame_ids: Sequence[str] | None = None,
               about: dict | None = None) -> Path:
    """Write ``prior`` as ``softshape-prior/1`` JSON, atomically; ``frame_ids`` name its training frames and
    ``about`` (free-form) records how it was made."""
    return write_json_atomically(prior_document(prior, frame_ids=frame_ids, about=about), path)


def load_prior(path: str | os.PathLike) -> InputPrior:
    """Read a ``softshape-prior/1`` file; anything malformed is refused (``InputError`` naming the file and key)."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text(encoding="utf-8-sig"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise InputError(f"not a readable prior file ({error})", file=path) from None

    def refuse(key: str, message: str) -> InputError:
        return InputError(message, file=path, key=key)

    def entry(container: Any, key: str, name: str) -> Any:
        if not isinstance(container, dict) or key not in container:
            raise refuse(name, "missing")
        return container[key]

    def numbers(value: Any, key: str, shape: tuple[int, ...]) -> np.ndarray:
        try:
            array = np.array(value, dtype=np.float64)
        except (TypeError, ValueError):
            raise refuse(key, f"expected numbers of shape {shape}") from None
        if array.shape != shape:
            raise refuse(key, f"expected shape {shape}, got {array.shape}")
        if not np.all(np.isfinite(array)):
            raise refuse(key, "expected finite numbers")
        return array

    if not isinstance(doc, dict) or doc.get("format") != PRIOR_FORMAT:
        found = doc.get("format") if isinstance(doc, dict) else type(doc).__name__
        raise refuse("format", f"expected {PRIOR_FORMAT!r}, got {found!r}")
    kernel = entry(doc, "kernel", "kernel")
    if kernel not in KERNELS:
        raise refuse("kernel", f"expected one of {list(KERNELS)}, got {kernel!r}")
    degree = entry(doc, "degree", "degree") if kernel == "poly" else 0
    if isinstance(degree, bool) or not isinstance(degree, int) or degree < 0:
        raise refuse("degree", f"expected a non-negative whole number, got {degree!r}")
    names = entry(doc, "input_names", "input_names")
    if not (isinstance(names, list) and names and all(isinstance(n, str) and n for n in names)
            and len(set(names)) == len(names)):
        raise refuse("input_names", "expected a list of distinct, non-empty names")
    basis_entry, arm_entry = entry(doc, "basis", "basis"), entry(doc, "arm", "arm")
    basis_name = entry(basis_entry, "name", "basis.name")
    n = entry(basis_entry, "num_coefficients", "basis.num_coefficients")
    if not isinstance(basis_name, str) or isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise refuse("basis", "expected a name and a positive number of coefficients")
    try:
        arm = Arm(float(entry(arm_entry, "length_mm", "arm.length_mm")),
                  _radius_entry(entry(arm_entry, "radius_mm", "arm.radius_mm")),
                  tuple(entry(arm_entry, "strains", "arm.strains")))
    except InputError as error:
        raise refuse(error.key, error.reason) from None
    except (TypeError, ValueError) as error:
        raise refuse("arm", f"not an arm ({error})") from None
    d = len(names)
    training = entry(doc, "training", "training")
    train_inputs = entry(training, "inputs", "training.inputs")
    count = len(train_inputs) if isinstance(train_inputs, list) else 0
    if count < 2:
        raise refuse("training.inputs", f"expected a list of at least 2 training frames' inputs, got {count}")
    hyper = entry(doc, "hyperparameters", "hyperparameters")
    lengthscales = numbers(entry(hyper, "lengthscales", "hyperparameters.lengthscales"),
                           "hyperparameters.lengthscales", (d,))
    signal = numbers(entry(hyper, "signal", "hyperparameters.signal"), "hyperparameters.signal", ())
    noise = numbers(entry(hyper, "noise", "hyperparameters.noise"), "hyperparameters.noise", ())
    if np.any(lengthscales <= 0) or signal <= 0 or noise <= 0:
        raise refuse("hyperparameters", "lengthscales, signal and noise must be positive")
    covariance = numbers(entry(doc, "covariance", "covariance"), "covariance", (n, n))
    if not np.allclose(covariance, covariance.T) or np.any(np.linalg.eigvalsh(covariance) <= 0):
        raise refuse("covariance", "expected a symmetric positive definite matrix")
    input_scale = numbers(entry(doc, "input_scale", "input_scale"), "input_scale", (d,))
    if np.any(input_scale <= 0):
        raise refuse("input_scale", "expected positive numbers")
    signature_s = numbers(entry(basis_entry, "signature_s_mm", "basis.signature_s_mm"), "basis.signature_s_mm",
                          (SIGNATURE_POINTS,))
    prior = InputPrior(
        kernel=kernel, degree=degree, input_names=tuple(names), basis_name=basis_name, arm=arm,
        train_inputs=jnp.asarray(numbers(train_inputs, "training.inputs", (count, d))),
        train_coefficients=jnp.asarray(numbers(entry(training, "coefficients", "training.coefficients"),
                                               "training.coefficients", (count, n))),
        input_mean=jnp.asarray(numbers(entry(doc, "input_mean", "input_mean"), "input_mean", (d,))),
        input_scale=jnp.asarray(input_scale), log_lengthscales=jnp.asarray(np.log(lengthscales)),
        log_signal=jnp.asarray(np.log(signal)), log_noise=jnp.asarray(np.log(noise)),
        covariance=jnp.asarray(covariance),
        basis_signature=jnp.asarray(numbers(entry(basis_entry, "signature", "basis.signature"), "basis.signature",
                                            (SIGNATURE_POINTS, 3, n))),
        signature_s_mm=jnp.asarray(signature_s))
    return prior


def as_prior(prior: InputPrior | str | os.PathLike) -> InputPrior:
    """``prior`` itself, or the prior file it names (:func:`load_prior`)."""
    return prior if isinstance(prior, InputPrior) else load_prior(prior)


def frame_priors(prior: InputPrior | str | os.PathLike, basis_: Basis, arm: Arm, inputs: Mapping[str, Any],
                 frame_ids: Sequence[str], *, file: str | os.PathLike | None = None) -> CoefficientPrior:
    """Every frame's Gaussian from ``prior`` (an :class:`InputPrior` or its file): means ``(F, n)`` and factors
    ``(F, n, n)`` (numpy), after refusing a prior for another basis or arm (:func:`check_prior`) and frames that
    lack one of its inputs (:func:`frame_inputs`; ``file`` is the dataset's, for the message)."""
    source = None if isinstance(prior, InputPrior) else prior
    prior = as_prior(prior)
    check_prior(prior, basis_, arm, file=source)
    values = frame_inputs(prior, inputs, frame_ids, file=file)
    return jax.tree_util.tree_map(np.asarray, predict_frames(prior, jnp.asarray(values)))
