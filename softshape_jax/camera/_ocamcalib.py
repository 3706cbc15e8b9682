"""OCamCalib (Scaramuzza's omnidirectional model, the seed paper's camera). A sensor point ``(x, y)`` in OCam's
frame (x down the rows, y along the columns) sees the ray ``(x, y, f(rho))``, ``rho = |(x, y)|``,
``f(rho) = poly(ss, rho) = a0 + a1 rho + a2 rho^2 + ...`` with ``a0 < 0`` (OCam looks along its -z); the pixel
is ``(row, col) = A (x, y) + (xc, yc)`` with ``A = [[c, d], [e, 1]]``; OCam's frame is ours with
``(x, y, z)_ocam = (y, x, -z)``. The paper's image-sphere model is the same map: its ``A`` and ``c`` are the
inverse affine map and the centre (``[u_bar, v_bar] = A^-1 ([row, col] - [xc, yc])``), its
``g(rho) = a0 + a2 rho^2 + a3 rho^3 + a4 rho^4`` is ``poly(ss, rho)`` with ``a1 = 0`` (the toolbox's choice),
and its ``P(x) = x / |x|`` is the normalisation that ``unproject`` ends with.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from .._cache import jit
from .._errors import InputError
from .._pytree import static_field
from ._common import (
    CameraBase,
    checked_numbers,
    is_nonempty_list,
    polyder,
    polyval,
    positive_int,
    safe_hypot,
)

_LUT_SIZE = 1024
"""Entries of OCamCalib's theta -> r lookup table, evenly spaced in theta, which starts and brackets the Newton
solve: its linear interpolation is within about 1e-3 px of the root."""

_OCAM_NEWTON_STEPS = 4
"""Safeguarded Newton steps of OCamCalib's projection from the table's start: two reach machine precision from
1e-3 px; near a fold of ``theta(r)``, where ``dG/dr`` vanishes, convergence is slower and needs four (tested)."""




@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True, eq=False)
class OCamCalib(CameraBase):
    """Scaramuzza's omnidirectional camera, as exported by the OCamCalib toolbox (see the module docstring).

    Build one with ``read_ocamcalib`` or ``ocamcalib_from_polynomial``, which validate the parameters and
    precompute the lookup table.

    Attributes:
        ss: ``(n,)`` direct polynomial ``a0, a1, ...`` (``a0 < 0``), sensor radius -> OCam's z.
        invpol: ``(m,)`` the toolbox's inverse polynomial, OCam's elevation ``atan(z / rho)`` -> sensor
            radius, used only when ``use_invpol``.
        center: ``(2,)`` ``(xc, yc)`` = (row, column) of the optical axis.
        affine: ``(3,)`` ``(c, d, e)``: ``row = c x + d y + xc``, ``col = e x + y + yc``.
        lut_theta, lut_r: ``(_LUT_SIZE,)`` angle from the optical axis, evenly spaced from 0, and the sensor
            radius there, out to ``r_max``: the start and bracket of the exact inverse. They are not updated
            when ``ss`` is (say, traced by a calibration): the solve stays exact while the root stays within
            ``[0, r_max]`` and Newton's method converges from the table's start.
        width, height: image size in pixels (static).
        use_invpol: project with the toolbox's ``world2cam`` (``invpol``, about 0.01 px accurate) instead of
            the exact inverse of ``ss`` (static).
    """

    model: ClassVar[str] = "ocamcalib"

    ss: jax.Array
    invpol: jax.Array
    center: jax.Array
    affine: jax.Array
    lut_theta: jax.Array
    lut_r: jax.Array
    width: int = static_field()
    height: int = static_field()
    use_invpol: bool = static_field(default=False)

    @property
    def r_max(self) -> jax.Array:
        """Sensor radius where the field of view ends: the angle stops increasing there, or the search did."""
        return self.lut_r[-1]

    @property
    def theta_max(self) -> jax.Array:
        """Largest angle from the optical axis (+z) in the field of view, radians (may exceed pi / 2)."""
        return self.lut_theta[-1]

    @jit
    def in_field_of_view(self, points: jax.Array) -> jax.Array:
        """Whether points ``(..., 3)``, the origin excepted, are within ``theta_max`` of the axis.

        Returns bool ``(...)``.
        """
        x, y, z = points[..., 0], points[..., 1], points[..., 2]
        rho = jnp.hypot(x, y)
        return (jnp.arctan2(rho, z) < self.theta_max) & (rho + jnp.abs(z) > 0)

    @jit
    def project(self, points: jax.Array) -> jax.Array:
        """Points ``(..., 3)`` -> pixels ``(..., 2)``; beyond the field of view, clamped to ``r_max``."""
        x, y, z = points[..., 0], points[..., 1], points[..., 2]
        rho, on_axis = safe_hypot(x, y)
        # On the axis the sensor direction is undefined; in front of the camera the scale's limit is used.
        z_front = jnp.where(z > 0, z, 1.0)
        if self.use_invpol:
            scale = self._invpol_scale(rho, z, on_axis, z_front)
        else:
            scale = self._exact_scale(rho, z, on_axis, z_front, self.in_field_of_view(points))
        # OCam's sensor x runs down the rows (our y), its y along the columns (our x).
        return self._sensor_to_pixel(scale * y, scale * x)

    def _exact_scale(self, rho, z, on_axis, z_front, in_view):
        """``t = r / rho`` ``(...)``, sensor radius per unit distance from the axis, solving ``ss`` exactly.

        The sensor radius ``r`` of a point at distance ``rho`` from the axis and depth ``z`` makes the ray
        ``(r, -f(r))`` parallel to ``(rho, z)``: ``r z + f(r) rho = 0``. With ``r = t rho`` this is
        ``H(t) = t z + f(t rho) = 0``, smooth through the axis, where ``t = -a0 / z``.
        """
        frozen = lax.stop_gradient
        r = _solve_sensor_radius(*map(frozen, (self.ss, self.lut_theta, self.lut_r, rho, z)))
        t_start = jnp.where(on_axis, frozen(-self.ss[0] / z_front), r / jnp.where(on_axis, 1.0, frozen(rho)))
        t = _polished_scale(self.ss, rho, z, in_view, frozen(t_start))
        t_clamped = self.r_max / jnp.where(on_axis, 1.0, rho)
        return jnp.where(in_view, t, t_clamped)

    def _invpol_scale(self, rho, z, on_axis, z_front):
        """``t = r / rho`` ``(...)`` as OCamCalib's ``world2cam``: ``r = poly(invpol, atan(z_ocam/rho))``."""
        elevation = jnp.arctan2(-z, rho)  # OCam's atan(z_ocam / norm), also defined on the axis
        r = polyval(self.invpol, elevation)
        # world2cam maps the axis to the centre; the limit of dr/drho there keeps the Jacobian finite.
        axis_scale = polyval(polyder(self.invpol), elevation) / z_front
        return jnp.where(on_axis, axis_scale, r / jnp.where(on_axis, 1.0, rho))

    def _sensor_to_pixel(self, x_sensor, y_sensor):
        """OCam sensor coordinates ``(...)`` each -> pixels ``[u, v] = [col, row]`` ``(..., 2)``."""
        c, d, e = self.affine
        row = c * x_sensor + d * y_sensor + self.center[0]
        col = e * x_sensor + y_sensor + self.center[1]
        return jnp.stack([col, row], axis=-1)

    @jit
    def unproject(self, uv: jax.Array) -> jax.Array:
        """Pixels ``(..., 2)`` -> unit rays ``(..., 3)``: OCamCalib's ``cam2world``, in our frame."""
        c, d, e = self.affine
        row = uv[..., 1] - self.center[0]
        col = uv[..., 0] - self.center[1]
        det = c - d * e
        x_sensor = (row - d * col) / det
        y_sensor = (c * col - e * row) / det
        z_sensor = polyval(self.ss, safe_hypot(x_sensor, y_sensor)[0])
        ray = jnp.stack([y_sensor, x_sensor, -z_sensor], axis=-1)
        return ray / jnp.linalg.norm(ray, axis=-1, keepdims=True)


@jax.custom_jvp
def _polished_scale(ss, rho, z, in_view, t_start):
    """Two Newton steps on ``H(t) = t z + f(t rho)`` from ``t_start`` (a root to within rounding: they leave it
    there), differentiated by the implicit function theorem, ``dt = -(t dz + t f'(t rho) drho + f_d(t rho)) /
    (z + rho f'(t rho))`` with ``f_d`` the polynomial of the tangents of ``ss``: the derivative that the Newton
    steps' own would reach at the root (see ``_common``), with none of their work per tangent (measured on 2
    cores, the ``pwc2`` reconstruction's Jacobian for 400 frames at once: 8.7 -> 7.4 us a frame). Its second
    derivatives, taken through this rule, are exact too (equal to the Newton steps' to 1e-14)."""

    def newton(t):
        residual = t * z + polyval(ss, t * rho)
        slope = z + rho * polyval(polyder(ss), t * rho)
        return t - residual / jnp.where(in_view, slope, 1.0)

    return newton(newton(t_start))


@_polished_scale.defjvp
def _polished_scale_jvp(primals, tangents):
    ss, rho, z, in_view, t_start = primals
    d_ss, d_rho, d_z, _, _ = tangents
    t = _polished_scale(ss, rho, z, in_view, t_start)
    x = t * rho
    slope_f = polyval(polyder(ss), x)
    d_residual = t * d_z + t * slope_f * d_rho + polyval(d_ss, x)
    return t, -d_residual / jnp.where(in_view, z + rho * slope_f, 1.0)


def _solve_sensor_radius(ss, lut_theta, lut_r, rho, z):
    """The root ``r`` in ``[0, r_max]`` of ``G(r) = r z + f(r) rho``, ``(...)``, to machine precision.

    The table's entries on either side of the point's angle bracket the root (``lut_theta`` is evenly spaced,
    so they are found by arithmetic, not a search). ``G < 0`` below the root and ``> 0`` above it while the
    angle ``atan2(r, -f(r))`` increases, so each step shrinks the bracket by the sign of ``G`` and takes the
    Newton step when it stays inside, else bisects. Call it with stopped gradients.
    """

    def step(_, state):
        r, low, high = state
        residual = r * z + polyval(ss, r) * rho
        slope = z + polyval(polyder(ss), r) * rho
        below = residual < 0
        low, high = jnp.where(below, r, low), jnp.where(below, high, r)
        newton = r - residual / jnp.where(slope > 0, slope, 1.0)
        accept = (slope > 0) & (newton >= low) & (newton <= high)
        return jnp.where(accept, newton, 0.5 * (low + high)), low, high

    last = lut_theta.shape[0] - 1
    position = jnp.clip(jnp.arctan2(rho, z) * (last / lut_theta[-1]), 0.0, last)
    index = jnp.minimum(position.astype(jnp.int32), last - 1)
    low, high = lut_r[index], lut_r[index + 1]
    start = low + (position - index) * (high - low)
    return lax.fori_loop(0, _OCAM_NEWTON_STEPS, step, (start, low, high))[0]


def ocamcalib_from_polynomial(ss, center, affine, width: int, height: int, *, invpol=None) -> OCamCalib:
    """An ``OCamCalib`` camera from its direct polynomial, checked, with ``invpol`` fitted unless given.

    Args:
        ss: ``(n,)`` direct polynomial ``a0, a1, ...``, ``a0 < 0``.
        center: ``(xc, yc)`` = (row, column) of the optical axis.
        affine: ``(c, d, e)``.
        width, height: image size in pixels.
        invpol: the toolbox's inverse polynomial; when ``None`` it is fitted as the toolbox does, by least
            squares in OCam's elevation angle over the image, of the lowest degree with errors below 0.01 px.

    The field of view ends at ``r_max``, where the angle from the axis stops increasing, searched out to 1.1
    times the sensor radius of the farthest image corner. Raises ``InputError`` (key: the parameter) for
    non-finite numbers, ``a0 >= 0``, a singular or mirroring affine map, a non-positive size, or a field of
    view that ends within a quarter of the image's smaller side from the centre.
    """
    ss = checked_numbers(ss, "ss", is_nonempty_list, "a list of coefficients")
    center = checked_numbers(center, "center", lambda shape: shape == (2,), "[row, column]")
    affine = checked_numbers(affine, "affine", lambda shape: shape == (3,), "[c, d, e]")
    width, height = positive_int(width, "width"), positive_int(height, "height")
    if ss[0] >= 0:
        raise InputError(f"a0 = {ss[0]} must be negative (OCamCalib looks along its -z)", key="ss")
    c, d, e = affine
    if c - d * e <= 0:
        raise InputError(f"the affine map [[c, d], [e, 1]] must have a positive determinant, got {c - d * e}",
                         key="affine")
    last_row, last_col = height - 0.5, width - 0.5
    corners = np.array([[-0.5, -0.5], [-0.5, last_col], [last_row, -0.5], [last_row, last_col]])  # (row, col)
    offsets = corners - center
    corner_radius = float(np.max(np.linalg.norm(np.linalg.solve([[c, d], [e, 1.0]], offsets.T), axis=0)))
    r_max = _fold_radius(ss, 1.1 * corner_radius)
    if r_max < 0.25 * min(width, height):
        raise InputError(f"the direct polynomial is not monotone near the centre: the angle from the axis "
                         f"stops increasing at a sensor radius of {r_max:.4g} px", key="ss")
    if invpol is None:
        invpol = _fit_invpol(ss, min(r_max, corner_radius))
    else:
        invpol = checked_numbers(invpol, "invpol", is_nonempty_list, "a list of coefficients")
    lut_theta, lut_r = _radius_table(ss, r_max)
    return OCamCalib(ss=jnp.asarray(ss), invpol=jnp.asarray(invpol), center=jnp.asarray(center),
                     affine=jnp.asarray(affine), lut_theta=jnp.asarray(lut_theta), lut_r=jnp.asarray(lut_r),
                     width=width, height=height)


def _radius_table(ss: np.ndarray, r_max: float) -> tuple[np.ndarray, np.ndarray]:
    """``(_LUT_SIZE,)`` evenly spaced angles ``theta`` from 0 to ``theta(r_max)`` and the radii ``r(theta)``.

    ``theta(r) = atan2(r, -f(r))`` increases on ``[0, r_max]``; it is inverted by interpolation on a fine grid
    and polished by Newton's method with ``dtheta/dr = (r f' - f) / (r^2 + f^2)``.
    """
    polyval, derivative = np.polynomial.polynomial.polyval, np.polynomial.polynomial.polyder(ss)

    def theta(r):
        return np.arctan2(r, -polyval(r, ss))

    fine = np.linspace(0.0, r_max, 64 * _LUT_SIZE)
    angles = np.linspace(0.0, theta(r_max), _LUT_SIZE)
    radii = np.interp(angles, theta(fine), fine)
    for _ in range(4):
        f = polyval(radii, ss)
        slope = (radii * polyval(radii, derivative) - f) / (radii**2 + f**2)
        radii = np.clip(radii - (theta(radii) - angles) / slope, 0.0, r_max)
    radii[0], radii[-1] = 0.0, r_max
    return angles, radii


def _fold_radius(ss: np.ndarray, search_radius: float) -> float:
    """Smallest sensor radius in ``(0, search_radius]`` where ``theta(r) = atan2(r, -f(r))`` stops increasing.

    ``dtheta/dr = (r f' - f) / (r^2 + f^2)`` and ``r f' - f = sum_i (i - 1) a_i r^i``, whose smallest positive
    real root it is; ``search_radius`` when there is none.
    """
    roots = np.polynomial.polynomial.polyroots(ss * (np.arange(len(ss)) - 1))
    real = roots.real[(np.abs(roots.imag) <= 1e-9 * np.abs(roots)) & (roots.real > 0)]
    return float(min(real.min(initial=np.inf), search_radius))


def _fit_invpol(ss: np.ndarray, radius: float, tolerance_px: float = 0.01, max_degree: int = 24):
    """Ascending coefficients of a least-squares polynomial from OCam's elevation ``atan(f(r) / r)`` to ``r``.

    Fitted over ``r`` in ``[0, radius]``, of the lowest degree whose largest error is below ``tolerance_px``
    (as the toolbox's ``findinvpoly``); ``InputError`` when none is, e.g. across a fold of ``theta(r)``, where
    ``r(theta)`` is vertical.
    """
    r = np.linspace(0.0, radius, 2001)
    elevation = np.arctan2(np.polynomial.polynomial.polyval(r, ss), r)
    for degree in range(1, max_degree + 1):
        invpol = np.polynomial.Polynomial.fit(elevation, r, degree).convert().coef
        if np.max(np.abs(np.polynomial.polynomial.polyval(elevation, invpol) - r)) < tolerance_px:
            return invpol
    raise InputError(f"no inverse polynomial up to degree {max_degree} fits the direct one to {tolerance_px} "
                     "px", key="invpol")


_OCAM_BLOCKS = ("ss", "invpol", "center", "affine", "image size")

_OCAM_HEADINGS = ("direct", "inverse", "center", "affine", "image size")
"""A word of each block's comment in the toolbox's file, in order (they tell a missing block from the next one)."""
_OCAM_COMMENTS = (
    "#polynomial coefficients for the DIRECT mapping function (ocam_model.ss in MATLAB). "
    "These are used by cam2world",
    "#polynomial coefficients for the inverse mapping function (ocam_model.invpol in MATLAB). "
    "These are used by world2cam",
    '#center: "row" and "column", starting from 0 (C convention)',
    '#affine parameters "c", "d", "e"',
    '#image size: "height" and "width"',
)


def read_ocamcalib(path: str | os.PathLike) -> OCamCalib:
    """Read an OCamCalib ``calib_results.txt``.

    Lines starting with ``#`` and blank lines are skipped; the five remaining lines are, in order: ss (count
    first), invpol (count first), center ``row col``, affine ``c d e``, image size ``height width``. A
    malformed file raises ``InputError`` naming the file, the block and what is wrong.
    """
    file = str(path)
    try:
        text = Path(path).read_text(encoding="utf-8-sig")  # (a byte-order mark, as some editors write, is dropped)
    except (OSError, UnicodeDecodeError) as error:
        raise InputError(f"cannot read the camera file: {error}", file=file) from None
    lines = [(number, line.split()) for number, line in enumerate(text.splitlines(), start=1)
             if line.strip() and not line.lstrip().startswith("#")]
    try:
        if len(lines) < len(_OCAM_BLOCKS):
            block, what = _missing_block(text.splitlines()) or (_OCAM_BLOCKS[len(lines)], "missing block")
            raise InputError(f"{what} (expected, in order: {', '.join(_OCAM_BLOCKS)})", key=block)
        if len(lines) > len(_OCAM_BLOCKS):
            extra = lines[len(_OCAM_BLOCKS)][0]
            raise InputError(f"line {extra}: unexpected data after the image size block")
        ss = _counted_numbers(lines[0], "ss")
        invpol = _counted_numbers(lines[1], "invpol")
        center = _fixed_numbers(lines[2], "center", 2, float)
        affine = _fixed_numbers(lines[3], "affine", 3, float)
        height, width = _fixed_numbers(lines[4], "image size", 2, int)
        return ocamcalib_from_polynomial(ss, center, affine, width, height, invpol=invpol)
    except InputError as error:
        raise InputError(error.reason, file=file, key=error.key) from None


def _missing_block(lines: list[str]) -> tuple[str, str] | None:
    """The first block whose comment (the toolbox's, ``_OCAM_HEADINGS``) no data line follows, and what to say
    of it (naming the comment's line), where every block's comment is there in order; else None."""
    found: list[list] = []  # [block, comment's line number, data lines after it]
    for number, line in enumerate(lines, start=1):
        text = line.strip()
        if text.startswith("#"):
            heading = [block for block, word in zip(_OCAM_BLOCKS, _OCAM_HEADINGS, strict=True) if word in text.lower()]
            if heading:
                found.append([heading[0], number, 0])
        elif text and found:
            found[-1][2] += 1
    if [block for block, _, _ in found] != list(_OCAM_BLOCKS):
        return None
    return next(((block, f"line {number}: no line of numbers after the {block} block's comment")
                 for block, number, data in found if data == 0), None)


def _counted_numbers(line: tuple[int, list[str]], block: str) -> list[float]:
    """A block ``count v_1 ... v_count`` -> ``[v_1, ..., v_count]``."""
    number, tokens = line
    count = _parse(tokens[0], int, number, block)
    if count < 1 or len(tokens) - 1 != count:
        raise InputError(f"line {number}: the count says {count} coefficients but {len(tokens) - 1} follow",
                         key=block)
    return [_parse(token, float, number, block) for token in tokens[1:]]


def _fixed_numbers(line: tuple[int, list[str]], block: str, count: int, kind: type) -> list:
    """A block of exactly ``count`` numbers of ``kind``."""
    number, tokens = line
    if len(tokens) != count:
        raise InputError(f"line {number}: expected {count} numbers, found {len(tokens)}", key=block)
    return [_parse(token, kind, number, block) for token in tokens]


def _parse(token: str, kind: type, number: int, block: str):
    """``kind(token)``, finite, or an ``InputError`` naming the line."""
    try:
        value = kind(token)
    except ValueError:
        raise InputError(f"line {number}: {token!r} is not {'an integer' if kind is int else 'a number'}",
                         key=block) from None
    if not np.isfinite(value):
        raise InputError(f"line {number}: non-finite number {token!r}", key=block)
    return value


def write_ocamcalib(camera: OCamCalib, path: str | os.PathLike) -> None:
    """Write ``camera`` as an OCamCalib ``calib_results.txt`` (the toolbox's layout, full precision)."""

    def numbers(values) -> str:
        return " ".join(repr(float(value)) for value in np.asarray(values))

    blocks = (
        f"{len(camera.ss)} {numbers(camera.ss)} ",
        f"{len(camera.invpol)} {numbers(camera.invpol)} ",
        numbers(camera.center),
        numbers(camera.affine),
        f"{camera.height} {camera.width}",
    )
    text = "".join(f"{comment}\n\n{block}\n\n" for comment, block in zip(_OCAM_COMMENTS, blocks, strict=True))
    Path(path).write_text(text)


