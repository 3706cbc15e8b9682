"""Figures as PNG, drawn with matplotlib (Agg, no display needed): the seed's Figs. 3, 4 and 5.

- :func:`overlay`: the estimated silhouette edges and the observed edge points over a frame's image, in pixel
  coordinates, with the tracker's tip when known (Fig. 3);
- :func:`shapes_figure`: backbones of several bases for a few frames on 3-D axes in the camera frame, with the
  tracker's tips (Fig. 4);
- :func:`error_map`: tracked tip positions over the workspace coloured by E1 and by E2 (Fig. 5), on the scales
  :func:`shared_error_limits` picks for all bases of a run;
- :func:`backbones_figure`: every frame's reconstructed backbone in the base frame (a reconstruction alone, no
  tracker);
- :func:`learning_curve` and :func:`basis_functions`: a learned basis's training and validation losses, and its
  functions beside hand-made bases'.

Figures are made with :class:`matplotlib.figure.Figure` and an explicit Agg canvas, never through ``pyplot``:
no global backend is chosen or changed, and nothing opens a window. matplotlib is imported only when a figure
is drawn, so importing the package does not pay for it.
"""

from __future__ import annotations

from pathlib import Path

import jax.numpy as jnp
import numpy as np

from .._errors import InputError
from ..model import STRAIN_NAMES, silhouette

BASIS_COLOURS = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b"]
"""One colour per basis (matplotlib's first six), repeated when there are more bases."""
ESTIMATED_COLOUR = "#39ff14"
"""The estimated edges in image overlays: a bright green that reads on the dark background and the arm."""
OBSERVED_COLOUR = "#ff2a2a"
TRACKER_COLOUR = "#3cb4ff"
"""The tracker's tip in image overlays: a light blue that reads on a dark background."""
DPI = 100


def _new_figure(width_px: float, height_px: float, layout: str | None = None):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    figure = Figure(figsize=(width_px / DPI, height_px / DPI), dpi=DPI, layout=layout)
    FigureCanvasAgg(figure)  # attaches itself: savefig renders with Agg whatever pyplot's backend is
    return figure


def _save(figure, path: Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=DPI, bbox_inches="tight", pad_inches=0.1)
    return path


def overlay(image_path: Path, camera, poses: np.ndarray, radius_mm: float | np.ndarray, observed_px: np.ndarray,
            observed: np.ndarray, tracker_tip: np.ndarray | None, out: Path, title: str = "") -> Path:
    """Draw estimated edges (poses ``(S, 4, 4)`` densely along the arm, of radius ``radius_mm``: a number or ``(S,)``
    one per pose, for a radius profile) and observed edges ``(M, 2, 2)`` (where ``observed`` ``(M, 2)`` is True)
    over the image, in pixels, titled ``title``."""
    import cv2  # imported where images are touched: `import softshape_jax` does not load OpenCV

    image = cv2.imread(str(image_path), cv2.IMREAD_COLOR)
    if image is None:
        raise OSError(f"could not read image {image_path}")
    image = cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
    height, width = image.shape[:2]
    edges = np.asarray(camera.project(silhouette(jnp.asarray(poses), radius_mm)))  # (S, 2, 2)
    points = np.asarray(observed_px)[np.asarray(observed, bool)].reshape(-1, 2)

    # The axes get exactly the image's pixels (one figure pixel per image pixel at DPI); the margins hold the
    # ticks, the title and, on the right, the legend, so that nothing is drawn over the arm.
    margin_left, margin_bottom, margin_top, margin_right = 60, 45, 40, 190
    figure = _new_figure(width + margin_left + margin_right, height + margin_bottom + margin_top)
    size = figure.get_size_inches() * DPI
    axes = figure.add_axes((margin_left / size[0], margin_bottom / size[1], width / size[0], height / size[1]))
    # Pixel centres at whole numbers, the top-left one at (0, 0): the convention of the cameras' project().
    axes.imshow(image, extent=(-0.5, width - 0.5, height - 0.5, -0.5), interpolation="nearest")
    for side in range(2):
        axes.plot(edges[:, side, 0], edges[:, side, 1], "-", color=ESTIMATED_COLOUR, linewidth=1.6,
                  label="estimated edges" if side == 0 else None)
    axes.plot(points[:, 0], points[:, 1], "o", markersize=9, markerfacecolor="none", markeredgewidth=1.6,
              color=OBSERVED_COLOUR, label=f"observed edges ({len(points)})", linestyle="none")
    if tracker_tip is not None and np.all(np.isfinite(tracker_tip)):
        tip = np.asarray(camera.project(jnp.asarray(tracker_tip)))
        axes.plot(tip[0], tip[1], marker="*", markersize=16, color=TRACKER_COLOUR, markeredgecolor="black",
                  markeredgewidth=0.8, linestyle="none", label="tracker tip")
    # Edges that leave the image (a fisheye clamps, a pinhole does not) must not rescale the axes.
    axes.set_xlim(-0.5, width - 0.5)
    axes.set_ylim(height - 0.5, -0.5)
    axes.set_xlabel("u (px)")
    axes.set_ylabel("v (px)")
    if title:
        axes.set_title(title)
    axes.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0, frameon=False)
    return _save(figure, out)


def _equal_box(axes, points: np.ndarray, *, downward: bool = True, least: float = 0.0) -> None:
    """Limits just around ``points`` ``(N, 3)`` (plot axes order) with one scale and one tick step on all three
    axes, few enough ticks that their labels do not run into each other; ``downward``: the vertical axis grows
    down the page; ``least``: the shortest span of an axis (a straight arm's box is not a sliver)."""
    from matplotlib.ticker import MultipleLocator

    finite = points[np.all(np.isfinite(points), axis=1)]
    low, high = finite.min(axis=0), finite.max(axis=0)
    widen = 0.5 * np.maximum(least - (high - low), 0.0)
    low, high = low - widen, high + widen
    pad = 0.04 * max(float(np.max(high - low)), 1.0)
    low, high = low - pad, high + pad
    axes.set_xlim(low[0], high[0])
    axes.set_ylim(low[1], high[1])
    axes.set_zlim(*((high[2], low[2]) if downward else (low[2], high[2])))
    axes.set_box_aspect(tuple(high - low), zoom=0.95)
    step = _round_step(float(np.max(high - low)) / 8)
    for axis in (axes.xaxis, axes.yaxis, axes.zaxis):
        axis.set_major_locator(MultipleLocator(step))


def _round_step(raw: float) -> float:
    """The smallest of 1, 2 or 5 times a power of ten that is at least ``raw``."""
    power = 10.0 ** np.floor(np.log10(max(raw, 1e-12)))
    return float(power * min(m for m in (1.0, 2.0, 5.0, 10.0) if m * power >= raw))


def shapes_figure(backbones: dict[str, np.ndarray], tracker_tips: np.ndarray, out: Path,
                  size: tuple[int, int] = (1200, 600)) -> Path:
    """Backbones ``{basis: (K, S, 3)}`` of ``K`` frames and tracker tips ``(K, 3)`` (black crosses), camera frame
    (mm), on 3-D axes. ``size`` is the figure's size in pixels before the tight crop."""
    from matplotlib.lines import Line2D

    figure = _new_figure(*size)
    axes = figure.add_subplot(projection="3d")

    # Camera frame (x right, y down, z forward) drawn as x across, z into the page and y vertical (down), so that
    # the arm reaching forward from the camera looks as it does on the rig.
    def plotted(p):
        return np.stack([p[..., 0], p[..., 2], p[..., 1]], axis=-1)

    handles = []
    for k, (name, curves) in enumerate(backbones.items()):
        colour = BASIS_COLOURS[k % len(BASIS_COLOURS)]
        for curve in np.asarray(curves):
            xyz = plotted(curve)
            axes.plot(xyz[:, 0], xyz[:, 1], xyz[:, 2], color=colour, linewidth=2.0)
        handles.append(Line2D([], [], color=colour, linewidth=2.0, label=name))
    tips = plotted(np.asarray(tracker_tips).reshape(-1, 3))
    axes.scatter(tips[:, 0], tips[:, 1], tips[:, 2], marker="x", s=60, color="black", linewidths=2, depthshade=False)
    handles.append(Line2D([], [], marker="x", color="black", linestyle="none", markersize=8, markeredgewidth=2,
                          label=f"tracker tip ({len(tips)} frames)"))
    everything = np.concatenate([plotted(np.asarray(b).reshape(-1, 3)) for b in backbones.values()] + [tips])
    _equal_box(axes, everything)  # camera y points down: larger y lower on the page
    axes.set_xlabel("x, right (mm)", labelpad=8)
    axes.set_ylabel("z, forward (mm)", labelpad=8)
    axes.set_zlabel("y, down (mm)", labelpad=22)
    axes.view_init(elev=20, azim=-60)
    axes.set_title("backbones in the camera frame")
    # From this view the vertical axis is on the right: its labels start at the tick, where centred ones would
    # run their minus signs into the tick marks.
    axes.zaxis.set_tick_params(pad=0)
    for tick in axes.zaxis.get_major_ticks():
        tick.label1.set_horizontalalignment("left")
    # The legend just right of what the 3-D box really covers (much less than its axes' rectangle, with equal
    # aspect), so that neither it covers a backbone nor a wide empty strip separates them.
    box = axes.get_tightbbox(figure.canvas.get_renderer()).transformed(figure.transFigure.inverted())
    figure.legend(handles=handles, loc="upper left", bbox_to_anchor=(box.x1 + 0.01, box.y1 - 0.05), frameon=False)
    return _save(figure, out)


def backbones_figure(result, length_mm: float, out: Path, title: str = "", samples: int = 41,
                     size: tuple[int, int] = (900, 760)) -> Path:
    """Every solved frame's backbone of a :class:`~softshape_jax.reconstruction.Result` in its base frame (mm; x
    along the base tangent, drawn upwards), on 3-D axes with one scale on all three; a frame's colour is its
    place in the dataset (colour bar). Frames that could not be solved are left out and counted in the title."""
    from matplotlib import colormaps
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import Normalize

    s_mm = np.linspace(0.0, length_mm, samples)
    in_base = np.linalg.inv(np.asarray(result.base_pose))[:, None] @ np.asarray(result.poses(s_mm))
    curves = in_base[..., :3, 3]  # (F, S, 3)
    solved = np.all(np.isfinite(curves), axis=(1, 2))
    figure = _new_figure(*size)
    axes = figure.add_subplot(projection="3d")
    # Base y across, base z into the page, base x (the tangent at the base) up: the arm rises from its base.
    plotted = curves[..., [1, 2, 0]]
    scale = Normalize(0, max(len(curves) - 1, 1))
    for index in np.flatnonzero(solved):
        axes.plot(*plotted[index].T, color=colormaps["viridis"](scale(index)), linewidth=1.4)
    axes.scatter([0.0], [0.0], [0.0], marker="s", s=40, color="black", depthshade=False)
    _equal_box(axes, plotted[solved].reshape(-1, 3) if solved.any() else np.zeros((1, 3)), downward=False,
               least=0.5 * length_mm)
    axes.set_xlabel("y (mm)", labelpad=8)
    axes.set_ylabel("z (mm)", labelpad=8)
    axes.set_zlabel("x, base tangent (mm)", labelpad=12)
    axes.view_init(elev=20, azim=-60)
    left_out = f", {int((~solved).sum())} unsolved left out" if not solved.all() else ""
    count = int(solved.sum())
    axes.set_title(f"{title or 'backbones'}: {count} frame{'' if count == 1 else 's'} in the base frame{left_out}")
    if len(curves) > 1:  # (one frame's colour says nothing)
        bar = figure.colorbar(ScalarMappable(scale, "viridis"), ax=axes, shrink=0.6, pad=0.1)
        bar.set_label("frame (dataset order)")
    return _save(figure, out)


def shared_error_limits(errors: dict[str, tuple[np.ndarray, np.ndarray]]) -> tuple[float, float]:
    """One colour scale for every basis's error map, so that they compare at a glance: the largest E1 (mm) and E2
    (deg) over all bases ``{name: (e1 (F,), e2 (F,))}``, NaNs ignored; 1 where a measure has no finite error."""
    def top(values):
        finite = np.concatenate([np.ravel(v) for v in values])
        finite = finite[np.isfinite(finite)]
        return float(finite.max()) if finite.size and finite.max() > 0 else 1.0

    return top([e1 for e1, _ in errors.values()]), top([e2 for _, e2 in errors.values()])


def error_map(positions: np.ndarray, e1: np.ndarray, e2: np.ndarray, title: str, out: Path,
              size: tuple[int, int] = (1200, 560), limits: tuple[float, float] | None = None) -> Path:
    """Tip positions ``(F, 3)`` projected on their two principal directions, coloured by E1 (left) and E2.

    ``limits`` ``(e1_max, e2_max)`` fixes the top of the colour scales (mm, degrees), so that several bases'
    maps can share them; by default each scale runs to its own panel's largest error.
    """
    if limits is not None and not (len(limits) == 2 and all(np.isfinite(v) and v > 0 for v in limits)):
        raise InputError(f"limits must be two positive numbers (e1_max in mm, e2_max in degrees), not {limits!r}")
    positions = np.asarray(positions, np.float64)
    finite = np.all(np.isfinite(positions), axis=1)
    centre = positions[finite].mean(axis=0)
    _, _, directions = np.linalg.svd(positions[finite] - centre, full_matrices=False)
    plane = (positions - centre) @ directions[:2].T
    figure = _new_figure(*size, layout="constrained")  # room for both colour bars and the suptitle
    panels = figure.subplots(1, 2)
    figure.suptitle(title)
    labels = (("E1 tip position error", "mm"), ("E2 tip direction error", "deg"))
    for k, (axes, values, (label, unit)) in enumerate(zip(panels, (e1, e2), labels, strict=True)):
        values = np.asarray(values, np.float64)
        ok = finite & np.isfinite(values)
        own_top = float(np.max(values[ok])) if ok.any() else 1.0
        top = own_top if limits is None else float(limits[k])
        dots = axes.scatter(plane[ok, 0], plane[ok, 1], c=values[ok], cmap="viridis", vmin=0.0,
                            vmax=max(top, 1e-9), s=70, edgecolors="0.25", linewidths=0.6)
        if (~ok & finite).any():  # frames without an error (no tracker) still show where they were
            axes.scatter(plane[~ok & finite, 0], plane[~ok & finite, 1], marker="x", s=30, color="0.5",
                         label="no error")
            axes.legend(loc="upper right", framealpha=0.7)
        # An arrow at the top says that some errors lie beyond a scale fixed by ``limits``.
        beyond = bool(ok.any() and own_top > top)
        bar = figure.colorbar(dots, ax=axes, fraction=0.05, pad=0.03, extend="max" if beyond else "neither")
        bar.set_label(f"{label.split()[0]} ({unit})")
        axes.set_title(f"{label} ({unit})")
        axes.set_aspect("equal", adjustable="datalim")
        axes.set_xlabel("principal direction 1 (mm)")
        axes.set_ylabel("principal direction 2 (mm)")
        axes.grid(True, color="0.9", linewidth=0.6)
        axes.set_axisbelow(True)
    return _save(figure, out)


def learning_curve(histories: dict[str, list[dict]], out: Path, title: str = "") -> Path:
    """Training (solid) and validation (dashed, markers) loss per optimiser step of one or more learning runs
    (``name -> history``, as :class:`~softshape_jax.learning.Learned` keeps it), on a log scale."""
    figure = _new_figure(720, 440, layout="constrained")
    axes = figure.add_subplot()
    for i, (name, history) in enumerate(histories.items()):
        colour = BASIS_COLOURS[i % len(BASIS_COLOURS)]
        steps = [h["step"] for h in history]
        axes.plot(steps, [h["train"] for h in history], color=colour, label=f"{name}: training")
        validated = [h for h in history if h.get("validation") is not None]
        if validated:
            axes.plot([h["step"] for h in validated], [h["validation"] for h in validated], "o--", color=colour,
                      markersize=3, label=f"{name}: validation")
    axes.set_yscale("log")
    axes.set_xlabel("optimiser step")
    axes.set_ylabel("loss per frame")
    axes.set_title(title or "learning curve")
    axes.grid(True, which="both", alpha=0.3)
    axes.legend(fontsize="small")
    return _save(figure, out)


def basis_functions(bases: dict[str, object], out: Path, samples: int = 400) -> Path:
    """Every basis's functions (``name -> Basis``), one column per basis and one row per active strain, each
    orthonormalised in ``L2([0, L])`` within its span (so that spans, not scalings, are compared)."""
    names = list(bases)
    first = bases[names[0]]
    strains = list(first.strain_indices)
    s = np.linspace(0.0, first.length_mm, samples)
    figure = _new_figure(300 * len(names), 230 * len(strains), layout="constrained")
    grid = figure.subplots(len(strains), len(names), squeeze=False, sharex=True)
    for column, name in enumerate(names):
        phi = np.asarray(bases[name].matrix(jnp.asarray(s)))[:, strains, :]  # (S, C, n)
        flat = phi.reshape(samples * len(strains), -1) / np.sqrt(samples)
        q, r = np.linalg.qr(flat)  # the span's orthonormal functions (discrete L2 with equal weights)
        q = q[:, np.abs(np.diag(r)) > 1e-9 * np.max(np.abs(np.diag(r)))] * np.sqrt(samples)
        q = (q * np.where(np.sum(q, axis=0) < 0, -1.0, 1.0)).reshape(samples, len(strains), -1)  # QR's signs
        for row, strain in enumerate(strains):
            axes = grid[row, column]
            for j in range(q.shape[2]):
                if np.max(np.abs(q[:, row, j])) > 1e-9:
                    axes.plot(s, q[:, row, j], color=BASIS_COLOURS[j % len(BASIS_COLOURS)], linewidth=1.2)
            axes.axhline(0.0, color="0.6", linewidth=0.6)
            axes.set_title(f"{name}: {STRAIN_NAMES[strain]}", fontsize="medium")
            if row == len(strains) - 1:
                axes.set_xlabel("s (mm)")
    return _save(figure, out)
