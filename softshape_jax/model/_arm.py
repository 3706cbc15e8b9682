"""The arm's geometry: length, cross-section radius and which strain components it can have.

The strain vector is ``kappa = (kappa_x, kappa_y, kappa_z)`` in the body frame whose x axis is the tangent
(see ``shared/spec/dataset-format.md``): twist about the tangent, bending about body y, bending about body z.

The radius is a number or a *profile* (``shared/spec/dataset-format.md``, ``arm.radius_mm``): knots ``(s, r)``
with ``s`` non-decreasing from 0 to ``L``, the radius linear between knots; a step (where a concentric tube
ends) is two knots at the same ``s``.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from .._errors import InputError

STRAIN_NAMES = ("twist", "bend_y", "bend_z")
"""Names of the three components of ``kappa``, in order."""

_END_TOLERANCE = 1e-9
"""Relative slack (of ``L``) with which a profile's first and last knots may miss 0 and ``L`` (a value written
by a spreadsheet); they are then set to exactly 0 and ``L``."""


@dataclasses.dataclass(frozen=True)
class Arm:
    """An inextensible, unshearable rod of fixed length and circular cross-section.

    Attributes:
        length_mm: backbone length ``L``.
        radius_mm: cross-section radius ``r`` (the silhouette's half-width): a number, or a profile, a tuple of
            knots ``(s_mm, r_mm)`` with ``s`` non-decreasing from 0 to ``L`` (a step: two knots at one ``s``),
            positive finite radii, linear between knots (given as any sequence of pairs; stored as tuples).
        strains: the active components of ``kappa``, a non-empty ordered subset of ``STRAIN_NAMES``;
            the others are held at zero. The BR2 arm bends one way and twists: ``("twist", "bend_y")``.

    All fields are static (hashable): they fix sizes and shapes, never traced values.
    """

    length_mm: float = 287.0
    radius_mm: float | tuple[tuple[float, float], ...] = 12.0
    strains: tuple[str, ...] = ("twist", "bend_y")

    def __post_init__(self):
        object.__setattr__(self, "strains", tuple(self.strains))
        object.__setattr__(self, "length_mm", float(self.length_mm))
        if not (self.length_mm > 0 and self.length_mm < float("inf")):
            raise InputError(f"arm length must be a positive finite number of mm, got {self.length_mm}",
                             key="arm.length_mm")
        object.__setattr__(self, "radius_mm", _checked_radius(self.radius_mm, self.length_mm))
        if not self.strains or len(set(self.strains)) != len(self.strains) or any(
            s not in STRAIN_NAMES for s in self.strains
        ):
            raise InputError(
                f"strains must be a non-empty list of distinct names from {list(STRAIN_NAMES)}, "
                f"got {list(self.strains)}",
                key="arm.strains",
            )

    @property
    def strain_indices(self) -> tuple[int, ...]:
        """Indices into ``kappa`` of the active strains, in the order of ``strains``."""
        return tuple(STRAIN_NAMES.index(s) for s in self.strains)

    @property
    def constant_radius(self) -> bool:
        """True when ``radius_mm`` is one number, False for a profile."""
        return isinstance(self.radius_mm, float)

    @property
    def max_radius_mm(self) -> float:
        """The largest radius along the arm (``radius_mm`` itself when constant)."""
        if self.constant_radius:
            return self.radius_mm
        return max(r for _, r in self.radius_mm)

    def radius_at(self, s: Any) -> Any:
        """The radius at arc lengths ``s``: ``(...,) -> (...,)``, numpy for numpy input (or numbers, lists), JAX
        for a JAX array (traced or not), in ``s``'s floating dtype.

        A profile is interpolated linearly between its knots (held at its end values outside ``[0, L]``); at a
        step's own ``s`` either side's radius may come back. A constant radius is broadcast to ``s``'s shape.
        """
        if isinstance(s, jax.Array):
            dtype = s.dtype if jnp.issubdtype(s.dtype, jnp.floating) else jnp.float64
            s = s.astype(dtype)
            if self.constant_radius:
                return jnp.full(s.shape, self.radius_mm, dtype)
            knots = np.asarray(self.radius_mm)
            return jnp.interp(s, jnp.asarray(knots[:, 0], dtype), jnp.asarray(knots[:, 1], dtype))
        s = np.asarray(s)
        dtype = s.dtype if np.issubdtype(s.dtype, np.floating) else np.float64
        if self.constant_radius:
            return np.full(s.shape, self.radius_mm, dtype)
        knots = np.asarray(self.radius_mm)
        return np.interp(s, knots[:, 0], knots[:, 1]).astype(dtype)

    def section_radii(self, s: Any) -> Any:
        """The radius to give :func:`~softshape_jax.model.silhouette` for cross-sections at arc lengths ``s``: the
        number itself for a constant radius (so every result stays bitwise that of a scalar radius, whatever
        ``s``), else :meth:`radius_at` ``(s)``."""
        return self.radius_mm if self.constant_radius else self.radius_at(s)

    def as_json(self) -> dict:
        """The arm as dataset.json's ``arm`` object (a profile as a list of ``[s_mm, r_mm]``)."""
        radius = self.radius_mm if self.constant_radius else [list(knot) for knot in self.radius_mm]
        return {"length_mm": self.length_mm, "radius_mm": radius, "strains": list(self.strains)}


def _is_number(value: Any) -> bool:
    return isinstance(value, int | float | np.integer | np.floating) and not isinstance(value, bool | np.bool_)


def _checked_radius(value: Any, length_mm: float) -> float | tuple[tuple[float, float], ...]:
    """``radius_mm`` as a float or a profile of float pairs, or an ``InputError`` (key ``arm.radius_mm``)."""

    def refuse(message: str) -> InputError:
        return InputError(message, key="arm.radius_mm")

    if _is_number(value):
        radius = float(value)
        if not (radius > 0 and radius < float("inf")):
            raise refuse(f"arm radius must be a positive finite number of mm, got {radius}")
        return radius
    if isinstance(value, str | bytes | dict) or not hasattr(value, "__len__"):
        raise refuse(f"arm radius must be a number or a list of [s_mm, r_mm] knots, got {value!r}")
    knots = list(value)
    if len(knots) < 2 or not all(
        not isinstance(knot, str | bytes | dict) and hasattr(knot, "__len__") and len(knot) == 2
        and all(_is_number(x) for x in knot) for knot in knots
    ):
        raise refuse("a radius profile must be a list of two or more [s_mm, r_mm] pairs of numbers")
    s = [float(knot[0]) for knot in knots]
    r = [float(knot[1]) for knot in knots]
    if not all(math.isfinite(x) for x in s + r):
        raise refuse("a radius profile's arc lengths and radii must be finite numbers")
    slack = _END_TOLERANCE * length_mm
    if abs(s[0]) > slack or abs(s[-1] - length_mm) > slack:
        raise refuse(f"a radius profile must run from s = 0 to s = length_mm = {length_mm:g}, got {s[0]:g} to "
                     f"{s[-1]:g}")
    s[0], s[-1] = 0.0, length_mm
    bad = next((k for k in range(1, len(s)) if s[k] < s[k - 1]), None)
    if bad is not None:
        raise refuse(f"a radius profile's arc lengths must not decrease: knot {bad} is at {s[bad]:g} mm, after "
                     f"{s[bad - 1]:g} mm")
    if not all(x > 0 for x in r):
        raise refuse(f"a radius profile's radii must be positive, got {min(r):g} mm")
    return tuple(zip(s, r, strict=True))


BR2 = Arm(length_mm=287.0, radius_mm=12.0, strains=("twist", "bend_y"))
"""The reference arm of the seed paper: 287 mm long, 24 mm in diameter, bends one way and twists."""
