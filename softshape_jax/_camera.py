"""Camera models: 3-D points in the camera frame <-> pixels.

Conventions (``shared/spec/dataset-format.md``): the camera frame has x right, y down, z forward (OpenCV);
a pixel is ``[u, v] = [column, row]``, 0-based, with the centre of the top-left pixel at ``[0, 0]``, and the
image covers ``[-0.5, width - 0.5] x [-0.5, height - 0.5]``.

Three models share one interface, every method pure and jit / vmap / grad / jacfwd-able over arbitrary leading
batch dimensions:

- ``project(points)``: ``(..., 3)`` points (mm) -> ``(..., 2)`` pixels ``[u, v]``;
- ``unproject(uv)``: ``(..., 2)`` pixels -> ``(..., 3)`` unit rays;
- ``in_image(uv)``: ``(..., 2)`` -> bool ``(...)``;
- ``in_field_of_view(points)``: bool ``(...)``, the point is where the model is valid (one-to-one);
- ``visible(points)``: bool ``(...)``, in the field of view and projecting inside the image.

Each camera is a frozen dataclass registered as a pytree: its parameter arrays are traced leaves (so
calibration can differentiate through them and one compiled function serves every camera of the same kind and
shapes), the image size and mode flags are static. The methods are jitted, so that eager calls, too, compile
once per kind and shapes.

Iterative inverses (OCamCalib's projection, the undistortion of the others) run a fixed number of Newton
steps with every input under ``stop_gradient`` and then take one more Newton step with gradients flowing. At a
converged root that step leaves the value unchanged and its derivative is exactly the implicit-function
theorem's ``-(dF/dinput) / (dF/dx)``, with respect to the point and the camera parameters alike.

OCamCalib (Scaramuzza's omnidirectional model, the seed paper's camera). A sensor point ``(x, y)`` in OCam's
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
import functools
import json
import numbers
import os
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from ._errors import InputError

jax.config.update("jax_enable_x64", True)

_NEWTON_STEPS = 10
"""Newton iterations of the OpenCV models' iterative inverses (they converge quadratically from a close start)."""

_LUT_SIZE = 1024
"""Entries of OCamCalib's theta -> r lookup table, evenly spaced in theta, which starts and brackets the Newton
solve: its linear interpolation is within about 1e-3 px of the root."""

_OCAM_NEWTON_STEPS = 4
"""Safeguarded Newton steps of OCamCalib's projection from the table's start: two reach machine precision from
1e-3 px; near a fold of ``theta(r)``, where ``dG/dr`` vanishes, convergence is slower and needs four (tested)."""

_MONOTONE_SAMPLES = 32
"""Radii at which the distortion of the OpenCV models is checked to be increasing, out to a point's own."""

_static = functools.partial(dataclasses.field, metadata={"static": True})


# ------------------------------------------------------------------------------------------------------------
# Small pure helpers.


def _polyval(coefficients: jax.Array, x: jax.Array) -> jax.Array:
    """``sum_i coefficients[i] x^i``, ascending as OCamCalib stores them: ``(n,)``, ``(...)`` -> ``(...)``."""
    value = jnp.zeros_like(x)
    for i in reversed(range(coefficients.shape[0])):
        value = value * x + coefficients[i]
    return value


def _polyder(coefficients: jax.Array) -> jax.Array:
    """Ascending coefficients ``(n - 1,)`` of the derivative of the polynomial with coefficients ``(n,)``."""
    return coefficients[1:] * jnp.arange(1, coefficients.shape[0])


def _safe_hypot(a: jax.Array, b: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``sqrt(a^2 + b^2)`` and whether it is 0, ``(...)`` each.

    The double ``where`` keeps the derivative finite (zero) at the origin, where ``sqrt``'s is infinite.
    """
    squared = a * a + b * b
    at_origin = squared == 0
    return jnp.where(at_origin, 0.0, jnp.sqrt(jnp.where(at_origin, 1.0, squared))), at_origin


def _polish(step: Callable, camera, start: jax.Array, *args: jax.Array) -> jax.Array:
    """Iterate ``x <- step(camera, x, *args)`` from ``start`` with gradients stopped, then once with them.

    The last step at the converged ``x`` has the implicit-function derivatives (see the module docstring).
    """
    frozen_camera, frozen_start, frozen_args = jax.tree.map(lax.stop_gradient, (camera, start, args))
    x = lax.fori_loop(0, _NEWTON_STEPS, lambda _, x: step(frozen_camera, x, *frozen_args), frozen_start)
    return step(camera, x, *args)


def _increasing_up_to(slope: Callable[[jax.Array], jax.Array], extent: jax.Array) -> jax.Array:
    """Whether ``slope > 0`` at ``_MONOTONE_SAMPLES`` evenly spaced values in ``(0, extent]``: bool ``(...)``.

    ``slope`` maps an array to an array of the same shape.
    """
    fractions = jnp.arange(1, _MONOTONE_SAMPLES + 1) / _MONOTONE_SAMPLES
    return jnp.all(slope(extent[..., None] * fractions) > 0, axis=-1)


def _apply_K(K: jax.Array, xy: jax.Array) -> jax.Array:
    """Normalised ``(x, y)`` ``(..., 2)`` -> pixels ``(..., 2)`` by ``K`` ``(3, 3)``.

    ``u = fx x + skew y + cx``, ``v = fy y + cy``.
    """
    x, y = xy[..., 0], xy[..., 1]
    return jnp.stack([K[0, 0] * x + K[0, 1] * y + K[0, 2], K[1, 1] * y + K[1, 2]], axis=-1)


def _invert_K(K: jax.Array, uv: jax.Array) -> jax.Array:
    """Pixels ``(..., 2)`` -> normalised image coordinates ``(..., 2)``, the inverse of ``_apply_K``."""
    y = (uv[..., 1] - K[1, 2]) / K[1, 1]
    x = (uv[..., 0] - K[0, 2] - K[0, 1] * y) / K[0, 0]
    return jnp.stack([x, y], axis=-1)


class _Camera:
    """What every camera model shares: the image rectangle and visibility (subclasses set width, height)."""

    @jax.jit
    def in_image(self, uv: jax.Array) -> jax.Array:
        """Whether pixels ``(..., 2)`` are in ``[-0.5, width-0.5] x [-0.5, height-0.5]``: bool ``(...)``."""
        u, v = uv[..., 0], uv[..., 1]
        return (u >= -0.5) & (u <= self.width - 0.5) & (v >= -0.5) & (v <= self.height - 0.5)

    @jax.jit
    def visible(self, points: jax.Array) -> jax.Array:
        """Whether points ``(..., 3)`` are in the field of view and project into the image: bool ``(...)``."""
        return self.in_field_of_view(points) & self.in_image(self.project(points))


# ------------------------------------------------------------------------------------------------------------
# OCamCalib.


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True, eq=False)
class OCamCalib(_Camera):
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
    width: int = _static()
    height: int = _static()
    use_invpol: bool = _static(default=False)

    @property
    def r_max(self) -> jax.Array:
        """Sensor radius where the field of view ends: the angle stops increasing there, or the search did."""
        return self.lut_r[-1]

    @property
    def theta_max(self) -> jax.Array:
        """Largest angle from the optical axis (+z) in the field of view, radians (may exceed pi / 2)."""
        return self.lut_theta[-1]

    @jax.jit
    def in_field_of_view(self, points: jax.Array) -> jax.Array:
        """Whether points ``(..., 3)``, the origin excepted, are within ``theta_max`` of the axis.

        Returns bool ``(...)``.
        """
        x, y, z = points[..., 0], points[..., 1], points[..., 2]
        rho = jnp.hypot(x, y)
        return (jnp.arctan2(rho, z) < self.theta_max) & (rho + jnp.abs(z) > 0)

    @jax.jit
    def project(self, points: jax.Array) -> jax.Array:
        """Points ``(..., 3)`` -> pixels ``(..., 2)``; beyond the field of view, clamped to ``r_max``."""
        x, y, z = points[..., 0], points[..., 1], points[..., 2]
        rho, on_axis = _safe_hypot(x, y)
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
        residual = t_start * z + _polyval(self.ss, t_start * rho)
        slope = z + rho * _polyval(_polyder(self.ss), t_start * rho)
        t = t_start - residual / jnp.where(in_view, slope, 1.0)
        t_clamped = self.r_max / jnp.where(on_axis, 1.0, rho)
        return jnp.where(in_view, t, t_clamped)

    def _invpol_scale(self, rho, z, on_axis, z_front):
        """``t = r / rho`` ``(...)`` as OCamCalib's ``world2cam``: ``r = poly(invpol, atan(z_ocam/rho))``."""
        elevation = jnp.arctan2(-z, rho)  # OCam's atan(z_ocam / norm), also defined on the axis
        r = _polyval(self.invpol, elevation)
        # world2cam maps the axis to the centre; the limit of dr/drho there keeps the Jacobian finite.
        axis_scale = _polyval(_polyder(self.invpol), elevation) / z_front
        return jnp.where(on_axis, axis_scale, r / jnp.where(on_axis, 1.0, rho))

    def _sensor_to_pixel(self, x_sensor, y_sensor):
        """OCam sensor coordinates ``(...)`` each -> pixels ``[u, v] = [col, row]`` ``(..., 2)``."""
        c, d, e = self.affine
        row = c * x_sensor + d * y_sensor + self.center[0]
        col = e * x_sensor + y_sensor + self.center[1]
        return jnp.stack([col, row], axis=-1)

    @jax.jit
    def unproject(self, uv: jax.Array) -> jax.Array:
        """Pixels ``(..., 2)`` -> unit rays ``(..., 3)``: OCamCalib's ``cam2world``, in our frame."""
        c, d, e = self.affine
        row = uv[..., 1] - self.center[0]
        col = uv[..., 0] - self.center[1]
        det = c - d * e
        x_sensor = (row - d * col) / det
        y_sensor = (c * col - e * row) / det
        z_sensor = _polyval(self.ss, _safe_hypot(x_sensor, y_sensor)[0])
        ray = jnp.stack([y_sensor, x_sensor, -z_sensor], axis=-1)
        return ray / jnp.linalg.norm(ray, axis=-1, keepdims=True)


def _solve_sensor_radius(ss, lut_theta, lut_r, rho, z):
    """The root ``r`` in ``[0, r_max]`` of ``G(r) = r z + f(r) rho``, ``(...)``, to machine precision.

    The table's entries on either side of the point's angle bracket the root (``lut_theta`` is evenly spaced,
    so they are found by arithmetic, not a search). ``G < 0`` below the root and ``> 0`` above it while the
    angle ``atan2(r, -f(r))`` increases, so each step shrinks the bracket by the sign of ``G`` and takes the
    Newton step when it stays inside, else bisects. Call it with stopped gradients.
    """

    def step(_, state):
        r, low, high = state
        residual = r * z + _polyval(ss, r) * rho
        slope = z + _polyval(_polyder(ss), r) * rho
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
    ss = _numbers(ss, "ss", _is_nonempty_list, "a list of coefficients")
    center = _numbers(center, "center", lambda shape: shape == (2,), "[row, column]")
    affine = _numbers(affine, "affine", lambda shape: shape == (3,), "[c, d, e]")
    width, height = _positive_int(width, "width"), _positive_int(height, "height")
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
        invpol = _numbers(invpol, "invpol", _is_nonempty_list, "a list of coefficients")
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
        text = Path(path).read_text()
    except (OSError, UnicodeDecodeError) as error:
        raise InputError(f"cannot read the camera file: {error}", file=file) from None
    lines = [(number, line.split()) for number, line in enumerate(text.splitlines(), start=1)
             if line.strip() and not line.lstrip().startswith("#")]
    try:
        if len(lines) < len(_OCAM_BLOCKS):
            block = _OCAM_BLOCKS[len(lines)]
            raise InputError(f"missing block (expected, in order: {', '.join(_OCAM_BLOCKS)})", key=block)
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


# ------------------------------------------------------------------------------------------------------------
# OpenCV's pinhole (radial-tangential) and fisheye (Kannala-Brandt) models.


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True, eq=False)
class Pinhole(_Camera):
    """OpenCV's pinhole camera with radial-tangential distortion, as ``cv2.projectPoints``.

    Build one with ``pinhole_from_opencv``, which validates and pads ``dist``.

    Attributes:
        K: ``(3, 3)`` ``[[fx, skew, cx], [0, fy, cy], [0, 0, 1]]`` (OpenCV ignores the skew; here
            ``u = fx x'' + skew y'' + cx``).
        dist: ``(5,)`` ``k1, k2, p1, p2, k3``.
        width, height: image size in pixels (static).
    """

    model: ClassVar[str] = "pinhole"

    K: jax.Array
    dist: jax.Array
    width: int = _static()
    height: int = _static()

    def _distort(self, xy: jax.Array) -> jax.Array:
        """Undistorted ``(x', y')`` ``(..., 2)`` -> distorted ``(x'', y'')`` ``(..., 2)``."""
        k1, k2, p1, p2, k3 = self.dist
        x, y = xy[..., 0], xy[..., 1]
        r2 = x * x + y * y
        radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        return jnp.stack([x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x),
                          y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y], axis=-1)

    @jax.jit
    def in_field_of_view(self, points: jax.Array) -> jax.Array:
        """Whether points ``(..., 3)`` are in front (``z > 0``) where the radial distortion increases."""
        z = points[..., 2]
        front = z > 0
        r2 = jnp.sum(points[..., :2] ** 2, axis=-1) / jnp.where(front, z, 1.0) ** 2
        k1, k2, _, _, k3 = self.dist
        # d/dr [r (1 + k1 r^2 + k2 r^4 + k3 r^6)] as a function of s = r^2
        return front & _increasing_up_to(lambda s: 1 + s * (3 * k1 + s * (5 * k2 + s * 7 * k3)), r2)

    @jax.jit
    def project(self, points: jax.Array) -> jax.Array:
        """Points ``(..., 3)`` -> pixels ``(..., 2)``, exactly ``cv2.projectPoints`` (with the skew added)."""
        z = points[..., 2:]
        z = jnp.where(z == 0, 1.0, z)  # as OpenCV: a point in the focal plane is divided by 1
        return _apply_K(self.K, self._distort(points[..., :2] / z))

    @jax.jit
    def unproject(self, uv: jax.Array) -> jax.Array:
        """Pixels ``(..., 2)`` -> unit rays ``(..., 3)``, undistorting by Newton's method on the 2x2 map."""
        distorted = _invert_K(self.K, uv)
        xy = _polish(Pinhole._undistort_step, self, distorted, distorted)
        ray = jnp.concatenate([xy, jnp.ones_like(xy[..., :1])], axis=-1)
        return ray / jnp.linalg.norm(ray, axis=-1, keepdims=True)

    def _undistort_step(self, xy: jax.Array, target: jax.Array) -> jax.Array:
        """One Newton step ``(..., 2)`` towards ``distort(xy) = target``."""
        residual = self._distort(xy) - target
        d_dx = jax.jvp(self._distort, (xy,), (jnp.broadcast_to(jnp.array([1.0, 0.0]), xy.shape),))[1]
        d_dy = jax.jvp(self._distort, (xy,), (jnp.broadcast_to(jnp.array([0.0, 1.0]), xy.shape),))[1]
        det = d_dx[..., 0] * d_dy[..., 1] - d_dy[..., 0] * d_dx[..., 1]
        det = jnp.where(det != 0, det, 1.0)
        step_x = (d_dy[..., 1] * residual[..., 0] - d_dy[..., 0] * residual[..., 1]) / det
        step_y = (d_dx[..., 0] * residual[..., 1] - d_dx[..., 1] * residual[..., 0]) / det
        return xy - jnp.stack([step_x, step_y], axis=-1)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True, eq=False)
class KannalaBrandt(_Camera):
    """OpenCV's fisheye camera (Kannala-Brandt), as ``cv2.fisheye.projectPoints``, extended beyond 90 degrees.

    ``theta = atan2(rho, z)`` is the angle from the axis (any, up to 180 degrees),
    ``theta_d = theta (1 + k1 theta^2 + k2 theta^4 + k3 theta^6 + k4 theta^8)``, and the pixel is ``K``
    applied to ``(theta_d / rho) (x, y)``, with skew ``alpha = K[0, 1] / fx``: ``u = fx (x + alpha y) + cx``.
    Build one with ``kannala_brandt_from_opencv``.

    Attributes:
        K: ``(3, 3)`` camera matrix.
        D: ``(4,)`` ``k1, k2, k3, k4``.
        width, height: image size in pixels (static).
    """

    model: ClassVar[str] = "kannala_brandt"

    K: jax.Array
    D: jax.Array
    width: int = _static()
    height: int = _static()

    def _distortion_factor(self, theta: jax.Array) -> jax.Array:
        """``theta_d / theta`` ``(...)``."""
        k1, k2, k3, k4 = self.D
        t2 = theta * theta
        return 1 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4)))

    def _distortion_slope(self, theta: jax.Array) -> jax.Array:
        """``d theta_d / d theta`` ``(...)``."""
        k1, k2, k3, k4 = self.D
        t2 = theta * theta
        return 1 + t2 * (3 * k1 + t2 * (5 * k2 + t2 * (7 * k3 + t2 * 9 * k4)))

    @jax.jit
    def in_field_of_view(self, points: jax.Array) -> jax.Array:
        """Whether points ``(..., 3)`` are off the backward axis where ``theta_d(theta)`` still increases."""
        theta = jnp.arctan2(jnp.hypot(points[..., 0], points[..., 1]), points[..., 2])
        nonzero = jnp.any(points != 0, axis=-1)
        return nonzero & (theta < jnp.pi) & _increasing_up_to(self._distortion_slope, theta)

    @jax.jit
    def project(self, points: jax.Array) -> jax.Array:
        """Points ``(..., 3)`` -> pixels ``(..., 2)``, as ``cv2.fisheye.projectPoints`` for ``z > 0``."""
        x, y, z = points[..., 0], points[..., 1], points[..., 2]
        rho, on_axis = _safe_hypot(x, y)
        theta = jnp.arctan2(rho, z)
        # On the axis theta / rho -> 1 / z in front; behind, the direction is undefined: the centre.
        axis_limit = 1.0 / jnp.where(z > 0, z, 1.0)
        theta_per_rho = jnp.where(on_axis, axis_limit, theta / jnp.where(on_axis, 1.0, rho))
        scale = theta_per_rho * self._distortion_factor(theta)
        return _apply_K(self.K, scale[..., None] * points[..., :2])

    @jax.jit
    def unproject(self, uv: jax.Array) -> jax.Array:
        """Pixels ``(..., 2)`` -> unit rays ``(..., 3)``, inverting ``theta_d(theta)`` by Newton's method."""
        xy = _invert_K(self.K, uv)  # theta_d times the unit direction
        theta_d, at_centre = _safe_hypot(xy[..., 0], xy[..., 1])
        theta = _polish(KannalaBrandt._undistort_step, self, theta_d, theta_d)
        sin_per_theta_d = jnp.where(at_centre, 1.0, jnp.sin(theta) / jnp.where(at_centre, 1.0, theta_d))
        return jnp.concatenate([sin_per_theta_d[..., None] * xy, jnp.cos(theta)[..., None]], axis=-1)

    def _undistort_step(self, theta: jax.Array, theta_d: jax.Array) -> jax.Array:
        """One Newton step ``(...)`` towards ``theta_d(theta) = theta_d``, kept in ``[0, pi]``."""
        residual = theta * self._distortion_factor(theta) - theta_d
        slope = self._distortion_slope(theta)
        return jnp.clip(theta - residual / jnp.where(slope > 0, slope, 1.0), 0.0, jnp.pi)


Camera = OCamCalib | Pinhole | KannalaBrandt
"""Any camera model."""


def pinhole_from_opencv(K, dist, width: int, height: int) -> Pinhole:
    """A ``Pinhole`` camera from OpenCV's ``K`` and ``dist`` (``k1 k2 p1 p2 [k3]``, possibly empty), checked.

    Raises ``InputError`` (keys ``camera.K``, ``camera.dist``, ``camera.width``, ``camera.height``).
    """
    dist = _numbers(dist, "camera.dist", lambda shape: shape in {(0,), (4,), (5,)}, "k1 k2 p1 p2 [k3], or []")
    return Pinhole(K=jnp.asarray(_camera_matrix(K)), dist=jnp.asarray(np.pad(dist, (0, 5 - len(dist)))),
                   width=_positive_int(width, "camera.width"), height=_positive_int(height, "camera.height"))


def kannala_brandt_from_opencv(K, D, width: int, height: int) -> KannalaBrandt:
    """A ``KannalaBrandt`` camera from ``cv2.fisheye``'s ``K`` and ``D`` (``k1 k2 k3 k4``), checked.

    Raises ``InputError`` (keys ``camera.K``, ``camera.D``, ``camera.width``, ``camera.height``).
    """
    D = _numbers(D, "camera.D", lambda shape: shape == (4,), "k1 k2 k3 k4")
    return KannalaBrandt(K=jnp.asarray(_camera_matrix(K)), D=jnp.asarray(D),
                         width=_positive_int(width, "camera.width"),
                         height=_positive_int(height, "camera.height"))


# ------------------------------------------------------------------------------------------------------------
# Camera objects of a dataset (dataset-format.md, "Camera objects").


def load_camera(spec, base_dir: str | os.PathLike | None = None) -> Camera:
    """A camera from a dataset's camera object, a ``calib_results.txt`` or a ``.json`` file holding one.

    Args:
        spec: a dict ``{"model": "ocamcalib", "file": ...}``, ``{"model": "pinhole", "K", "dist", "width",
            "height"}`` or ``{"model": "kannala_brandt", "K", "D", "width", "height"}``; or a path to an
            OCamCalib file; or a path to a ``.json`` file holding such a dict (or a dataset with ``camera``).
        base_dir: where a dict's ``file`` and a relative ``spec`` path are resolved (default: the working
            directory); a ``.json`` file's own folder for the dict it holds.

    Raises ``InputError`` naming the key (``camera.K``, ``camera.file``, ...) and the file it came from.
    """
    base = Path(base_dir) if base_dir is not None else Path()
    if isinstance(spec, Mapping):
        return _camera_from_object(spec, base, file=None)
    if not isinstance(spec, (str, os.PathLike)):
        raise InputError(f"expected a camera object or a path, got {type(spec).__name__}", key="camera")
    path = base / spec
    if not path.is_file():
        raise InputError("no such camera file", file=str(path))
    if path.suffix.lower() != ".json":
        return read_ocamcalib(path)
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, ValueError) as error:
        raise InputError(f"cannot read the JSON: {error}", file=str(path)) from None
    if isinstance(data, Mapping) and "model" not in data and "camera" in data:
        data = data["camera"]
    return _camera_from_object(data, path.parent, file=str(path))


_CAMERA_FIELDS = {"ocamcalib": ("file",), "pinhole": ("K", "dist", "width", "height"),
                  "kannala_brandt": ("K", "D", "width", "height")}
"""The required keys of each model's camera object."""


def _camera_from_object(spec, base: Path, file: str | None) -> Camera:
    """A camera from a camera object; ``file`` names the JSON it came from in refusals."""
    try:
        if not isinstance(spec, Mapping):
            raise InputError(f"expected a camera object, got {type(spec).__name__}", key="camera")
        model = spec.get("model")
        fields = _CAMERA_FIELDS.get(model)
        if fields is None:
            raise InputError(f"unknown camera model {model!r}, expected one of 'ocamcalib', 'pinhole', "
                             "'kannala_brandt'", key="camera.model")
        for name in fields:
            if name not in spec:
                hint = " (use [] for no distortion)" if name == "dist" else ""
                raise InputError(f"missing, required for the {model} model{hint}", key=f"camera.{name}")
        if model == "pinhole":
            return pinhole_from_opencv(spec["K"], spec["dist"], spec["width"], spec["height"])
        if model == "kannala_brandt":
            return kannala_brandt_from_opencv(spec["K"], spec["D"], spec["width"], spec["height"])
        name = spec["file"]
        if not isinstance(name, str) or not name:
            raise InputError(f"expected the camera file's name, got {name!r}", key="camera.file")
        if not (base / name).is_file():
            raise InputError(f"camera file {str(base / name)!r} does not exist", key="camera.file")
        return read_ocamcalib(base / name)
    except InputError as error:
        raise InputError(error.reason, file=error.file or file, key=error.key) from None


def camera_to_dict(camera: Camera, file: str = "calib_results.txt") -> dict:
    """The dataset camera object of ``camera`` (JSON-ready); for OCamCalib, ``{"model", "file": file}``.

    For OCamCalib the caller writes the camera file itself: ``write_ocamcalib(camera, dataset_dir / file)``.
    """
    if isinstance(camera, OCamCalib):
        return {"model": camera.model, "file": file}
    if isinstance(camera, Pinhole):
        distortion = {"dist": np.asarray(camera.dist).tolist()}
    else:
        distortion = {"D": np.asarray(camera.D).tolist()}
    return {"model": camera.model, "K": np.asarray(camera.K).tolist(), **distortion,
            "width": camera.width, "height": camera.height}


# ------------------------------------------------------------------------------------------------------------
# Validation.


def _numbers(value, key: str, shape_ok: Callable[[tuple], bool], expected: str) -> np.ndarray:
    """``value`` as a finite float64 array whose shape passes ``shape_ok``; else ``InputError`` at ``key``."""
    try:
        array = np.asarray(value)
    except ValueError:  # ragged nesting
        array = np.asarray(None)
    if array.dtype.kind not in "iuf" or not shape_ok(array.shape):
        raise InputError(f"expected {expected}, got {value!r}", key=key)
    if not np.all(np.isfinite(array)):
        raise InputError(f"non-finite number in {value!r}", key=key)
    return array.astype(np.float64)


def _camera_matrix(K) -> np.ndarray:
    """``K`` checked to be ``[[fx, skew, cx], [0, fy, cy], [0, 0, 1]]`` with ``fx, fy > 0``."""
    K = _numbers(K, "camera.K", lambda shape: shape == (3, 3), "a 3x3 matrix")
    if not (K[0, 0] > 0 and K[1, 1] > 0):
        raise InputError(f"the focal lengths K[0][0], K[1][1] must be positive, got {K[0, 0]}, {K[1, 1]}",
                         key="camera.K")
    if K[1, 0] != 0 or list(K[2]) != [0, 0, 1]:
        raise InputError(f"expected [[fx, skew, cx], [0, fy, cy], [0, 0, 1]], got {K.tolist()}",
                         key="camera.K")
    return K


def _is_nonempty_list(shape: tuple) -> bool:
    """Whether ``shape`` is that of a non-empty vector."""
    return len(shape) == 1 and shape[0] >= 1


def _positive_int(value, key: str) -> int:
    """``value`` checked to be a positive integer (not a bool, not a float)."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value <= 0:
        raise InputError(f"expected a positive integer, got {value!r}", key=key)
    return int(value)
