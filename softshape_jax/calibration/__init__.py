"""Stage: calibrate. The base pose from the frames (every camera's, for several), and an external tracker's
``X_mag_cam`` and ``X_tip_sen``."""

from .. import _float64  # noqa: F401  (before any JAX array: float64 throughout)
from ._calibrate import (
    Calibration,
    calibrate,
    calibrate_base_pose,
    calibrate_camera_poses,
    calibrate_tracker,
    initial_base_pose,
    sensor_roll,
    tracker_poses,
)

__all__ = ["Calibration", "calibrate", "calibrate_base_pose", "calibrate_camera_poses", "calibrate_tracker",
           "initial_base_pose", "sensor_roll", "tracker_poses"]
