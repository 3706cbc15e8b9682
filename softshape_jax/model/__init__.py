"""Stage: model. The arm, its strain basis ``kappa(s) = Phi(s) a``, the silhouette, and the forward model from
coefficients to pixels, with the observation models the solver fits (marker edges, the whole outline)."""

from .. import _float64  # noqa: F401  (before any JAX array: float64 throughout)
from ._arm import BR2, STRAIN_NAMES, Arm
from ._bases import (
    BASIS_FORMAT,
    DICTIONARIES,
    FAMILIES,
    Basis,
    basis,
    dictionary_functions,
    dictionary_weights,
    load_basis,
    save_basis,
    split_basis_names,
    trainable_basis,
)
from ._contour import (
    CAP_SAMPLES,
    CONTOUR_POINTS,
    CONTOUR_SAMPLES,
    MAX_OUTLINE_POINTS,
    Outline,
    compared,
    contour_pixels,
    contour_residuals,
    contour_s,
    outline_from_points,
)
from ._curves import (
    CURVE_WEIGHT,
    TIP_WEIGHT,
    Curve,
    CurveMisfit,
    centre_line_pixels,
    curve_from_points,
    curve_misfit,
    curve_residuals,
    nearest_offsets,
    open_segments,
    outline_curve,
    outline_pixels,
)
from ._forward import (
    DEFAULT_STEPS,
    Projection,
    ShapeModel,
    edge_pixels,
    edge_points,
    edge_visible,
    forward,
    make_model,
    num_views,
    pixels_single,
    poses_single,
)
from ._markers import (
    CoefficientPrior,
    FrameData,
    default_weights,
    edge_residuals,
    edge_residuals_from_poses,
    observation_counts,
    observation_residuals,
    prior_residuals,
)
from ._silhouette import silhouette

__all__ = ["Arm", "BASIS_FORMAT", "BR2", "Basis", "CAP_SAMPLES", "CONTOUR_POINTS", "CONTOUR_SAMPLES", "CURVE_WEIGHT",
           "CoefficientPrior", "Curve", "CurveMisfit", "DEFAULT_STEPS", "DICTIONARIES", "FAMILIES", "FrameData",
           "MAX_OUTLINE_POINTS", "Outline", "Projection", "STRAIN_NAMES", "ShapeModel", "TIP_WEIGHT", "basis",
           "centre_line_pixels", "compared", "contour_pixels", "contour_residuals", "contour_s", "curve_from_points",
           "curve_misfit", "curve_residuals", "default_weights", "dictionary_functions", "dictionary_weights",
           "edge_pixels", "edge_points", "edge_residuals", "edge_residuals_from_poses", "edge_visible", "forward",
           "load_basis", "make_model", "nearest_offsets", "num_views", "observation_counts", "observation_residuals",
           "open_segments", "outline_curve", "outline_from_points", "outline_pixels", "pixels_single", "poses_single",
           "prior_residuals", "save_basis", "silhouette", "split_basis_names", "trainable_basis"]
