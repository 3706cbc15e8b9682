"""How a learned basis is parametrised: raw weights over the trainable basis type's dictionary, made well posed.

The reconstruction depends on a basis only through its span (the solver finds the best coefficients in it, and
the strain prior ``L int |kappa|^2`` is a property of the strain, not of its coordinates), so the raw weights
have a gauge freedom (any invertible mix of the functions, any scale). The layout fixes it: the functions are
orthonormalised in the ``L2([0, L])`` inner product ``<f, g> = (1/L) int_0^L f . g ds`` by a Cholesky
factorisation of their Gram matrix (Gram-Schmidt, in closed form and differentiable), so every learned function
has unit RMS like ``pwc1`` and ``P_0``, and the coefficients keep the hand-made bases' units (1/mm).

Two couplings, with the same number ``n = k C`` of coefficients for ``C`` active strains:

- ``per-strain`` (default): ``k`` scalar functions for each active strain, ``kappa_c(s) = sum_i a_{iC+c}
  phi_{i,c}(s)``, the structure of every hand-made basis (coefficients function-major, as theirs);
- ``shared``: ``k C`` vector functions, each bending and twisting at once, which can express couplings between
  strains (the BR2 twists a little when it bends) that a per-strain basis of the same size spends functions on.

Roughness is the P-spline penalty (second differences of the orthonormal weights, Eilers and Marx 1996), which for
cubic B-splines is ``int (phi'')^2 ds`` up to a constant factor ``h^3``.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from .._errors import InputError, check_fields
from ..model import DICTIONARIES, Arm, Basis, basis, dictionary_functions, dictionary_weights, trainable_basis

COUPLINGS = ("per-strain", "shared")
GAUSS_POINTS = 4
"""Gauss-Legendre points per dictionary piece: exact for the Gram matrix of cubic pieces (degree 6 products)."""


@dataclasses.dataclass(frozen=True)
class BasisLayout:
    """The static shape of a learned basis (hashable: a change compiles new programs).

    Attributes:
        dim: ``k``, functions per active strain; the basis has ``k C`` coefficients either way.
        strains: ``C``, the arm's number of active strains.
        coupling: ``"per-strain"`` or ``"shared"`` (see the module docstring).
        dictionary: the trainable basis type's dictionary (``"bspline3"`` or ``"hat"``).
        size: ``D``, the dictionary's number of functions.
    """

    dim: int
    strains: int
    coupling: str = "per-strain"
    dictionary: str = "bspline3"
    size: int = 12

    def __post_init__(self):
        minimum = 4 if self.dictionary == "bspline3" else 2
        checks = [("dim", self.dim >= 1, "a positive whole number"),
                  ("coupling", self.coupling in COUPLINGS, f"one of {list(COUPLINGS)}"),
                  ("dictionary", self.dictionary in DICTIONARIES, f"one of {list(DICTIONARIES)}"),
                  ("size", self.size >= max(minimum, self.dim), f"at least {max(minimum, self.dim)}")]
        check_fields(self, checks)

    @property
    def num_coefficients(self) -> int:
        return self.dim * self.strains

    @property
    def raw_shape(self) -> tuple[int, int, int]:
        """``(k, C, D)`` per strain, ``(k C, C, D)`` shared."""
        rows = self.dim if self.coupling == "per-strain" else self.num_coefficients
        return rows, self.strains, self.size


def dictionary_gram(kind: str, size: int, length_mm: float) -> np.ndarray:
    """``G (D, D)``, ``G_de = (1/L) int_0^L b_d b_e ds``, by Gauss-Legendre quadrature on every piece."""
    pieces = size - 3 if kind == "bspline3" else size - 1
    nodes, weights = np.polynomial.legendre.leggauss(GAUSS_POINTS)
    edges = np.linspace(0.0, length_mm, pieces + 1)
    half = 0.5 * np.diff(edges)[:, None]
    s = (0.5 * (edges[1:] + edges[:-1]))[:, None] + half * nodes
    w = (half * weights).reshape(-1) / length_mm
    atoms = np.asarray(dictionary_functions(kind, size, length_mm, jnp.asarray(s.reshape(-1))))
    return atoms.T @ (w[:, None] * atoms)


def orthonormal_weights(raw: jax.Array, layout: BasisLayout, gram: jax.Array) -> jax.Array:
    """Dictionary weights ``(k C, C, D)`` of the orthonormalised functions of ``raw`` (``layout.raw_shape``).

    ``gram`` is :func:`dictionary_gram`. Per strain, each strain's ``k`` functions are orthonormalised on their
    own and placed in its row (coefficient ``i C + c`` drives strain ``c`` only).
    """
    if layout.coupling == "shared":
        overlap = jnp.einsum("icd,de,jce->ij", raw, gram, raw)
        factor = jnp.linalg.cholesky(overlap)
        flat = jax.scipy.linalg.solve_triangular(factor, raw.reshape(raw.shape[0], -1), lower=True)
        return flat.reshape(raw.shape)
    overlap = jnp.einsum("icd,de,jce->cij", raw, gram, raw)  # (C, k, k)
    factor = jnp.linalg.cholesky(overlap)
    per_strain = jax.vmap(lambda f, v: jax.scipy.linalg.solve_triangular(f, v, lower=True))(
        factor, jnp.swapaxes(raw, 0, 1))  # (C, k, D)
    placed = jnp.einsum("ec,cid->iecd", jnp.eye(layout.strains), per_strain)  # (k, C, C, D)
    return placed.reshape(layout.num_coefficients, layout.strains, layout.size)


def roughness(weights: jax.Array) -> jax.Array:
    """The P-spline penalty ``sum (second differences of the weights along the dictionary)^2`` of a basis's
    weights ``(n, C, D)``."""
    second = weights[..., 2:] - 2.0 * weights[..., 1:-1] + weights[..., :-2]
    return jnp.sum(second**2)


def learned_basis(arm: Arm, raw: jax.Array, layout: BasisLayout, gram: jax.Array, name: str = "learned") -> Basis:
    """The trainable basis of the orthonormalised ``raw`` weights (traced: gradients reach ``raw``)."""
    return trainable_basis(arm, orthonormal_weights(raw, layout, gram), layout.dictionary, name)


def raw_from_functions(functions: jax.Array, layout: BasisLayout) -> np.ndarray:
    """Raw weights ``layout.raw_shape`` from dictionary weights ``(k C, C, D)`` of a basis with ``k`` functions
    per strain in the function-major order (a hand-made basis, a PCA): per strain, the diagonal blocks."""
    functions = np.asarray(functions)
    if layout.coupling == "shared":
        return functions
    rows = functions.reshape(layout.dim, layout.strains, layout.strains, layout.size)
    return np.stack([rows[:, c, c] for c in range(layout.strains)], axis=1)


def initial_raw(arm: Arm, layout: BasisLayout, start: str | None = None) -> np.ndarray:
    """Raw weights that look like the hand-made basis ``start`` (default ``poly{k-1}``: the Legendre polynomials
    up to degree ``k - 1``), fitted by least squares in the dictionary's span."""
    start = start or f"poly{layout.dim - 1}"
    hand_made = basis(start, arm)
    if hand_made.num_coefficients != layout.num_coefficients or hand_made.family in ("custom", "dictionary"):
        raise InputError(f"the starting basis {start} has {hand_made.num_coefficients} coefficients; a learned "
                         f"basis of dim {layout.dim} needs a hand-made basis of {layout.num_coefficients}",
                         key="start")
    fitted = dictionary_weights(hand_made, layout.size, layout.dictionary)
    return raw_from_functions(fitted, layout)
