"""Strain bases: ``kappa(s) = Phi(s) a`` (seed Sec. III-A), restricted to the arm's active strains.

A *family* of scalar functions ``phi_i(s)`` on ``[0, L]`` is applied to every active strain component, so
``Phi(s)`` is ``(3, n)`` with ``n = (number of functions) x (number of active strains)``. Coefficients are
ordered function-major: ``a[i * C + c]`` multiplies ``phi_i`` in active strain ``c`` (e.g. for ``pwc2`` and
``["twist", "bend_y"]``: twist and bend of segment 1, then twist and bend of segment 2).

Names (``N`` a positive integer; ``K1 < ... < Kk`` arc lengths in mm strictly inside ``(0, L)``):

==================  =========================================================  ===================
name                functions                                                  count per strain
==================  =========================================================  ===================
``pwcN``            indicators of ``N`` equal segments (``pwc1`` = constant)   ``N``
``pwc:K1,K2,...``   indicators of ``[0, K1), [K1, K2), ..., [Kk, L]``          ``k + 1``
``polyN``           Legendre polynomials ``P_0..P_N`` of ``2 s / L - 1``       ``N + 1``
``chebN``           Chebyshev polynomials ``T_0..T_N`` of ``2 s / L - 1``      ``N + 1``
``fourierN``        ``1, cos(2 pi k s / L), sin(2 pi k s / L)``, ``k <= N``    ``2 N + 1``
``linN``            ``N >= 2`` piecewise-linear hats on equally spaced nodes   ``N``
==================  =========================================================  ===================

``pwc:K1,K2,...`` places the segments' boundaries at known arc lengths (mm; the last segment ends at the tip), as
where a concentric-tube robot's curvature changes at a tube's end: ``pwc:75,130`` has 3 segments. ``pwcN`` is its
case of equal segments (knots ``L j / N``); both are integrated exactly, one exponential per segment.

A *trainable* basis (:func:`trainable_basis`, family ``"dictionary"``) is ``k`` vector functions given as weights
``W (k, C, D)`` over a fixed smooth dictionary of ``D`` scalar functions on ``[0, L]``:
``Phi(s)[c, j] = sum_d W[j, c, d] b_d(s)``. The dictionary is ``"bspline3"`` (uniform cubic B-splines, ``C^2``,
a partition of unity on ``[0, L]``; ``D >= 4``) or ``"hat"`` (piecewise-linear hats on ``D`` equally spaced
nodes, ``D >= 2``). The weights are traced, so gradients reach them through the solve; the dictionary's joins
are the basis's knots, which every integration grid contains.

``polyN`` spans the same functions as the seed's monomials ``1, s, ..., s^N`` (Table II's "order"), but its
Legendre form keeps the normal equations well conditioned. A *custom* basis (e.g. a learned one) is a
``softshape-basis/1`` JSON file of vector-valued functions sampled on an arc-length grid and interpolated
linearly between samples::

    {"format": "softshape-basis/1", "name": "learned", "length_mm": 287.0,
     "strains": ["twist", "bend_y"], "s_mm": [0.0, ..., 287.0],
     "functions": [[[k_twist, k_bend_y], ... one per s_mm], ... one per coefficient]}
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from .._errors import InputError
from .._files import write_json_atomically
from .._float64 import floating
from .._pytree import static_field
from ._arm import STRAIN_NAMES, Arm

FAMILIES = ("pwc", "poly", "cheb", "fourier", "lin")
DICTIONARIES = ("bspline3", "hat")
BASIS_FORMAT = "softshape-basis/1"
_NAME = re.compile(r"^(pwc|poly|cheb|fourier|lin)(\d+)$")
_KNOTS_NAME = re.compile(r"^\s*pwc\s*:(.*)$")
_PWC_SLACK = 1e-9
"""A ``pwc`` segment starts this share of a mean segment's length early, so that a node computed as ``L j / N``
lands in segment ``j`` whatever its rounding."""


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Basis:
    """A strain basis for one arm. A pytree: the custom samples are traced, everything else is static.

    Attributes:
        name: ``"pwc2"``, ``"pwc:75,130"``, ``"poly3"``, ... or the custom basis's name.
        family: one of ``FAMILIES`` or ``"custom"``.
        order: ``N`` in the name (a ``pwc:K1,...`` basis: its number of segments; 0 for custom).
        length_mm: arm length ``L``.
        strain_indices: indices into ``kappa`` of the active strains.
        num_functions: functions per strain (families) or vector functions (custom).
        knots_mm: interior arc lengths where ``Phi`` is not smooth, increasing; integration grids must contain
            them (for ``pwc``, the segments' boundaries).
        samples_s_mm: custom only, ``(S,)`` sample arc lengths.
        samples: custom only, ``(n, S, C)`` function values at the samples, ``C`` active strains.
        dictionary: trainable only, the dictionary's kind (``DICTIONARIES``).
        weights: trainable only, ``(n, C, D)`` weights over the dictionary's ``D`` functions.
    """

    name: str = static_field()
    family: str = static_field()
    order: int = static_field()
    length_mm: float = static_field()
    strain_indices: tuple[int, ...] = static_field()
    num_functions: int = static_field()
    knots_mm: tuple[float, ...] = static_field()
    samples_s_mm: jax.Array | None = None
    samples: jax.Array | None = None
    dictionary: str | None = static_field(default=None)
    weights: jax.Array | None = None

    @property
    def num_coefficients(self) -> int:
        """Length ``n`` of the coefficient vector ``a``."""
        if self.family in ("custom", "dictionary"):
            return self.num_functions
        return self.num_functions * len(self.strain_indices)

    @property
    def piecewise_constant(self) -> bool:
        """True when ``kappa`` is constant between knots, so one exponential per piece is exact."""
        return self.family == "pwc"

    def functions(self, s: jax.Array) -> jax.Array:
        """Scalar basis functions ``phi_i(s)`` of a family basis; ``(...,) -> (..., num_functions)``."""
        length, n = self.length_mm, self.num_functions
        if self.family == "pwc":
            # Segment j = how many knots lie at or before s (with the slack); below 0 is the first, beyond L the last.
            knots = jnp.asarray(self.knots_mm, s.dtype)
            segment = jnp.sum(s[..., None] + _PWC_SLACK * (length / n) >= knots, axis=-1)
            return (segment[..., None] == jnp.arange(n)).astype(s.dtype)
        if self.family == "lin":
            spacing = length / (n - 1)
            return jnp.maximum(0.0, 1.0 - jnp.abs(s[..., None] / spacing - jnp.arange(n)))
        if self.family == "fourier":
            k = jnp.arange(1, self.order + 1)
            angle = (2.0 * jnp.pi / length) * s[..., None] * k
            return jnp.concatenate([jnp.ones_like(s)[..., None], jnp.cos(angle), jnp.sin(angle)], -1)
        x = 2.0 * s / length - 1.0
        values = [jnp.ones_like(x), x]
        for k in range(1, self.order):
            if self.family == "poly":  # Bonnet: (k+1) P_{k+1} = (2k+1) x P_k - k P_{k-1}
                values.append(((2 * k + 1) * x * values[k] - k * values[k - 1]) / (k + 1))
            else:  # Chebyshev: T_{k+1} = 2 x T_k - T_{k-1}
                values.append(2.0 * x * values[k] - values[k - 1])
        return jnp.stack(values[: n], axis=-1)

    def matrix(self, s: jax.Array) -> jax.Array:
        """``Phi(s)``: arc lengths ``(...,)`` -> ``(..., 3, n)``, zero rows for inactive strains."""
        s = floating(s)
        select = np.zeros((3, len(self.strain_indices)))
        select[list(self.strain_indices), np.arange(len(self.strain_indices))] = 1.0
        select = jnp.asarray(select, s.dtype)
        if self.family == "custom":
            return jnp.einsum("rc,...cn->...rn", select, self._interpolated_samples(s))
        if self.family == "dictionary":
            atoms = dictionary_functions(self.dictionary, self.weights.shape[-1], self.length_mm, s)
            return jnp.einsum("rc,...d,ncd->...rn", select, atoms, self.weights)
        phi = self.functions(s)
        return jnp.einsum("...i,rc->...ric", phi, select).reshape(s.shape + (3, self.num_coefficients))

    def _interpolated_samples(self, s: jax.Array) -> jax.Array:
        """Custom samples interpolated linearly at ``s``: ``(...,) -> (..., C, n)``."""
        knots = self.samples_s_mm
        left = jnp.clip(jnp.searchsorted(knots, s, side="right") - 1, 0, knots.shape[0] - 2)
        weight = ((s - knots[left]) / (knots[left + 1] - knots[left]))[..., None, None]
        lower = jnp.moveaxis(self.samples[:, left], 0, -1)
        upper = jnp.moveaxis(self.samples[:, left + 1], 0, -1)
        return (1.0 - weight) * lower + weight * upper

    def strain(self, s: jax.Array, coefficients: jax.Array) -> jax.Array:
        """``kappa(s) = Phi(s) a``: arc lengths ``(...,)``, coefficients ``(n,)`` -> ``(..., 3)`` (1/mm)."""
        return jnp.einsum("...rn,n->...r", self.matrix(s), coefficients)


def dictionary_functions(kind: str, size: int, length_mm: float, s: jax.Array) -> jax.Array:
    """The dictionary's ``size`` scalar functions at arc lengths ``s``: ``(...,) -> (..., size)``.

    ``bspline3``: ``b_d(s) = B((s - (d - 1) h) / h)``, ``h = L / (size - 3)``, with the cardinal cubic B-spline
    ``B(x) = 2/3 - x^2 + |x|^3 / 2`` for ``|x| < 1``, ``(2 - |x|)^3 / 6`` for ``1 <= |x| < 2``, else 0.
    ``hat``: ``b_d(s) = max(0, 1 - |s / h - d|)``, ``h = L / (size - 1)``.
    """
    s = floating(s)[..., None]
    index = jnp.arange(size)
    if kind == "hat":
        return jnp.maximum(0.0, 1.0 - jnp.abs(s * ((size - 1) / length_mm) - index))
    if kind != "bspline3":
        raise InputError(f"unknown dictionary {kind!r}; choose one of {DICTIONARIES}")
    x = jnp.abs(s * ((size - 3) / length_mm) - (index - 1))
    near = 2.0 / 3.0 - x**2 + 0.5 * x**3
    far = jnp.maximum(2.0 - x, 0.0) ** 3 / 6.0
    return jnp.where(x < 1.0, near, far)


def _dictionary_knots(kind: str, size: int, length_mm: float) -> tuple[float, ...]:
    """Interior arc lengths where the dictionary's pieces join."""
    pieces = size - 3 if kind == "bspline3" else size - 1
    return tuple(length_mm * j / pieces for j in range(1, pieces))


def trainable_basis(arm: Arm, weights, kind: str = "bspline3", name: str = "trainable") -> Basis:
    """A basis of ``k`` vector functions given by weights ``(k, C, D)`` over a dictionary of ``D`` functions
    (see the module docstring); ``C`` is the arm's number of active strains. The weights stay traced."""
    weights = jnp.asarray(weights, jnp.float64)
    if kind not in DICTIONARIES:
        raise InputError(f"unknown dictionary {kind!r}; choose one of {list(DICTIONARIES)}", key="dictionary")
    minimum = 4 if kind == "bspline3" else 2
    if weights.ndim != 3 or weights.shape[1] != len(arm.strains) or weights.shape[2] < minimum:
        raise InputError(f"weights must have shape (k, {len(arm.strains)}, D) with D >= {minimum}, got "
                         f"{weights.shape}", key="weights")
    size = weights.shape[2]
    return Basis(name, "dictionary", 0, arm.length_mm, arm.strain_indices, weights.shape[0],
                 _dictionary_knots(kind, size, arm.length_mm), dictionary=kind, weights=weights)


def dictionary_weights(basis_: Basis, size: int, kind: str = "bspline3", samples: int = 513) -> jax.Array:
    """Weights ``(n, C, size)`` of the dictionary's least-squares fit to ``basis_``'s functions over ``[0, L]``
    (exact where ``basis_`` lies in the dictionary's span): a trainable start that looks like ``basis_``."""
    s = jnp.asarray(np.union1d(np.linspace(0.0, basis_.length_mm, samples), basis_.knots_mm))
    atoms = dictionary_functions(kind, size, basis_.length_mm, s)  # (S, D)
    phi = basis_.matrix(s)[:, list(basis_.strain_indices), :]  # (S, C, n)
    fit = jnp.linalg.pinv(atoms) @ phi.reshape(s.shape[0], -1)  # (D, C * n)
    return jnp.transpose(fit.reshape(size, len(basis_.strain_indices), -1), (2, 1, 0))


def _family_basis(family: str, order: int, arm: Arm) -> Basis:
    length = arm.length_mm
    if family == "pwc":
        if order < 1:
            raise InputError("pwcN needs N >= 1 segments", key="basis")
        count, knots = order, tuple(length * j / order for j in range(1, order))
    elif family == "lin":
        if order < 2:
            raise InputError("linN needs N >= 2 nodes", key="basis")
        count, knots = order, tuple(length * j / (order - 1) for j in range(1, order - 1))
    elif family == "fourier":
        if order < 1:
            raise InputError("fourierN needs N >= 1 harmonics", key="basis")
        count, knots = 2 * order + 1, ()
    else:
        count, knots = order + 1, ()
    return Basis(f"{family}{order}", family, order, length, arm.strain_indices, count, knots)


def basis(name: str | Path, arm: Arm) -> Basis:
    """The basis called ``name`` (see the module docstring) for ``arm``, or one read from a JSON file.

    Table II's parameter counts for ``strains = ["twist", "bend_y"]``: ``pwc1`` 2, ``pwc2`` 4, ``poly1`` 4,
    ``poly2`` 6, ``poly3`` 8.
    """
    text = str(name)
    match = _NAME.match(text)
    if match:
        return _family_basis(match.group(1), int(match.group(2)), arm)
    knots = _KNOTS_NAME.match(text)
    if knots and not text.endswith(".json"):
        return _knots_basis(knots.group(1), arm)
    if text.endswith(".json") or Path(text).is_file():
        return load_basis(text, arm)
    raise InputError(
        f"unknown basis {text!r}: use pwcN, pwc:K1,K2,... (segment boundaries in mm), polyN, chebN, fourierN, "
        "linN (N a whole number) or the path of a softshape-basis/1 JSON file",
        key="basis",
    )


def _knots_basis(text: str, arm: Arm) -> Basis:
    """The ``pwc`` basis of ``pwc:K1,K2,...`` (``text`` the part after the colon): segments ``[0, K1), [K1, K2),
    ..., [Kk, L]``, named in a normal form (``pwc:75,130``)."""
    parts = [part.strip() for part in text.split(",")]
    try:
        knots = tuple(float(part) for part in parts)
    except ValueError:
        raise InputError(f"pwc knots must be arc lengths in mm separated by commas, got {text.strip()!r}",
                         key="basis") from None
    length = arm.length_mm
    if not all(math.isfinite(k) and 0.0 < k < length for k in knots):
        raise InputError(f"pwc knots must lie strictly inside (0, {length:g}) mm, the arm's length, got "
                         f"{text.strip()!r}", key="basis")
    if any(b <= a for a, b in zip(knots[:-1], knots[1:], strict=True)):
        raise InputError(f"pwc knots must increase strictly, got {text.strip()!r}", key="basis")
    return Basis("pwc:" + ",".join(_knot_text(k) for k in knots), "pwc", len(knots) + 1, length, arm.strain_indices,
                 len(knots) + 1, knots)


def _knot_text(knot: float) -> str:
    """The shortest decimal that reads back as ``knot``, without a trailing ``.0``."""
    text = f"{knot:g}"
    return text if float(text) == knot else repr(knot)


def split_basis_names(text: str) -> list[str]:
    """Basis names from a comma-separated list, a ``pwc:K1,K2,...`` name keeping its knots (a part that is a
    number continues the ``pwc:`` name before it): ``"pwc1,pwc:75,130,poly2"`` -> ``["pwc1", "pwc:75,130",
    "poly2"]``. Empty parts are dropped."""
    names: list[str] = []
    for part in (part.strip() for part in text.split(",")):
        if not part:
            continue
        if names and _KNOTS_NAME.match(names[-1]) and _is_number_text(part):
            names[-1] += "," + part
        else:
            names.append(part)
    return names


def _is_number_text(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def load_basis(path: str | Path, arm: Arm) -> Basis:
    """Read a custom ``softshape-basis/1`` file and check it fits ``arm``."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text(encoding="utf-8-sig"), parse_constant=_refuse_constant)
    except FileNotFoundError:
        raise InputError("basis file not found", file=str(path)) from None
    except (json.JSONDecodeError, ValueError) as error:
        raise InputError(f"not valid JSON: {error}", file=str(path)) from None

    def fail(message: str, key: str) -> InputError:
        return InputError(message, file=str(path), key=key)

    if not isinstance(doc, dict) or doc.get("format") != BASIS_FORMAT:
        raise fail(f"expected format {BASIS_FORMAT!r}", "format")
    strains = doc.get("strains")
    if list(strains or []) != list(arm.strains):
        raise fail(f"basis strains {strains} differ from the arm's {list(arm.strains)}", "strains")
    length = doc.get("length_mm")
    if not isinstance(length, int | float) or not math.isclose(length, arm.length_mm, rel_tol=1e-9):
        raise fail(f"basis length {length} differs from the arm's {arm.length_mm} mm", "length_mm")
    try:
        s = np.asarray(doc.get("s_mm"), dtype=np.float64)
        values = np.asarray(doc.get("functions"), dtype=np.float64)
    except (TypeError, ValueError):
        raise fail("s_mm must be a list of numbers and functions a nested list of numbers",
                   "functions") from None
    if s.ndim != 1 or s.size < 2 or not np.all(np.diff(s) > 0) or s[0] != 0.0 or s[-1] != arm.length_mm:
        raise fail("s_mm must increase strictly from 0 to length_mm", "s_mm")
    if values.ndim != 3 or values.shape[1:] != (s.size, len(arm.strains)) or values.shape[0] < 1:
        raise fail(f"functions must have shape (n, {s.size}, {len(arm.strains)}), got {values.shape}",
                   "functions")
    if not np.all(np.isfinite(values)):
        raise fail("functions contain a non-finite number", "functions")
    name = doc.get("name") or path.stem
    if "dictionary" in doc:
        return _dictionary_from(doc["dictionary"], arm, str(name), fail)
    return Basis(str(name), "custom", 0, arm.length_mm, arm.strain_indices, values.shape[0],
                 tuple(float(x) for x in s[1:-1]), jnp.asarray(s), jnp.asarray(values))


def save_basis(
    path: str | Path, basis_: Basis, s_mm: np.ndarray | None = None, name: str | None = None,
    about: dict | None = None,
) -> None:
    """Write ``basis_`` sampled at ``s_mm`` (default: 129 points, plus its knots) as ``softshape-basis/1``, atomically;
    ``about`` (how a learned basis was learned) is kept as the file's ``learning`` entry, which readers ignore."""
    if s_mm is None:
        s_mm = np.union1d(np.linspace(0.0, basis_.length_mm, 129), basis_.knots_mm)
    s = jnp.asarray(s_mm, dtype=jnp.float64)
    phi = np.asarray(basis_.matrix(s))[:, list(basis_.strain_indices), :]  # (S, C, n)
    doc = {
        "format": BASIS_FORMAT,
        "name": name or basis_.name,
        "length_mm": basis_.length_mm,
        "strains": [STRAIN_NAMES[i] for i in basis_.strain_indices],
        "s_mm": [float(x) for x in s_mm],
        "functions": np.transpose(phi, (2, 0, 1)).tolist(),
    }
    if basis_.family == "dictionary":
        doc["dictionary"] = {"kind": basis_.dictionary, "size": int(basis_.weights.shape[-1]),
                             "weights": np.asarray(basis_.weights).tolist()}
    if about is not None:
        doc["learning"] = about
    write_json_atomically(doc, path, indent=None)


def _dictionary_from(entry, arm: Arm, name: str, fail) -> Basis:
    """A trainable basis from a file's ``dictionary`` entry ``{"kind", "size", "weights"}``."""
    if not isinstance(entry, dict) or entry.get("kind") not in DICTIONARIES:
        raise fail(f"dictionary must be an object with kind one of {list(DICTIONARIES)}", "dictionary.kind")
    try:
        weights = np.asarray(entry.get("weights"), dtype=np.float64)
    except (TypeError, ValueError):
        raise fail("weights must be a nested list of numbers", "dictionary.weights") from None
    if weights.ndim != 3 or weights.shape[2] != entry.get("size") or not np.all(np.isfinite(weights)):
        raise fail(f"weights must be finite with shape (k, {len(arm.strains)}, size)", "dictionary.weights")
    try:
        return trainable_basis(arm, weights, entry["kind"], name)
    except InputError as error:
        raise fail(error.reason, "dictionary.weights") from None


def _refuse_constant(token: str):
    raise ValueError(f"non-finite number {token}")
