"""Stage: simulate. A BR2 rig with truth: strains outside every basis, edges with noise, tracker readings, images."""

from .. import _float64  # noqa: F401  (before any JAX array: float64 throughout)
from ._rig import (
                   RigConfig,
                   default_base_pose,
                   default_camera,
                   render_frame,
                   simulate,
                   true_strain,
                   truth_strains,
                   truth_tip_poses,
)

__all__ = ["RigConfig", "default_base_pose", "default_camera", "render_frame", "simulate", "true_strain",
           "truth_strains", "truth_tip_poses"]
