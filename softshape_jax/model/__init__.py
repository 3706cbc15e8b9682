"""Stage: model. The arm, its strain basis ``kappa(s) = Phi(s) a``, the silhouette, and the forward model from
coefficients to pixels, with the observation model the solver fits (marker edges)."""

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
    trainable_basis,
)
from ._forward import (
           DEFAULT_STEPS,
           Projection,
           ShapeModel,
           edge_points,
           forward,
           make_model,
           pixels_single,
           poses_single,
)
from ._markers import FrameData, default_weights, edge_residuals, edge_residuals_from_poses
from ._silhouette import silhouette

__all__ = ["BASIS_FORMAT", "BR2", "DEFAULT_STEPS", "DICTIONARIES", "FAMILIES", "STRAIN_NAMES", "Arm", "Basis",
           "FrameData", "Projection", "ShapeModel", "basis", "default_weights", "dictionary_functions",
           "dictionary_weights", "edge_points", "edge_residuals", "edge_residuals_from_poses", "forward",
           "load_basis", "make_model", "pixels_single", "poses_single", "save_basis", "silhouette",
           "trainable_basis"]
