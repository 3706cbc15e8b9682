"""Stage: simulate. A BR2 rig with truth: strains outside every basis, edges with noise, tracker readings, images;
the same rig's smooth actuation sequence as a video (``simulate_video``); and a concentric-tube robot's mask-only
frames in pinhole cameras (``simulate_tubes``)."""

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
                   tube_pieces,
)
from ._tubes import TubesConfig, simulate_tubes, tube_backbone, tube_cameras
from ._video import VideoConfig, simulate_video

__all__ = ["RigConfig", "TubesConfig", "VideoConfig", "default_base_pose", "default_camera", "render_frame",
           "simulate", "simulate_tubes", "simulate_video", "true_strain", "truth_strains", "truth_tip_poses",
           "tube_backbone", "tube_cameras", "tube_pieces"]
