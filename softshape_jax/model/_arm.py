"""The arm's geometry: length, cross-section radius and which strain components it can have.

The strain vector is ``kappa = (kappa_x, kappa_y, kappa_z)`` in the body frame whose x axis is the tangent
(see ``shared/spec/dataset-format.md``): twist about the tangent, bending about body y, bending about body z.
"""

from __future__ import annotations

import dataclasses

from .._errors import InputError

STRAIN_NAMES = ("twist", "bend_y", "bend_z")
"""Names of the three components of ``kappa``, in order."""


@dataclasses.dataclass(frozen=True)
class Arm:
    """An inextensible, unshearable rod of fixed length and circular cross-section.

    Attributes:
        length_mm: backbone length ``L``.
        radius_mm: cross-section radius ``r`` (the silhouette's half-width).
        strains: the active components of ``kappa``, a non-empty ordered subset of ``STRAIN_NAMES``;
            the others are held at zero. The BR2 arm bends one way and twists: ``("twist", "bend_y")``.

    All fields are static (hashable): they fix sizes and shapes, never traced values.
    """

    length_mm: float = 287.0
    radius_mm: float = 12.0
    strains: tuple[str, ...] = ("twist", "bend_y")

    def __post_init__(self):
        object.__setattr__(self, "strains", tuple(self.strains))
        object.__setattr__(self, "length_mm", float(self.length_mm))
        object.__setattr__(self, "radius_mm", float(self.radius_mm))
        if not (self.length_mm > 0 and self.length_mm < float("inf")):
            raise InputError(f"arm length must be a positive finite number of mm, got {self.length_mm}",
                             key="arm.length_mm")
        if not (self.radius_mm > 0 and self.radius_mm < float("inf")):
            raise InputError(f"arm radius must be a positive finite number of mm, got {self.radius_mm}",
                             key="arm.radius_mm")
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


BR2 = Arm(length_mm=287.0, radius_mm=12.0, strains=("twist", "bend_y"))
"""The reference arm of the seed paper: 287 mm long, 24 mm in diameter, bends one way and twists."""
