"""Stage: camera. Camera-frame points <-> pixels for OCamCalib (fisheye), pinhole and Kannala-Brandt models.

One module per model (``_ocamcalib``, ``_pinhole``, ``_kannala_brandt``) on a shared base (``_common``: the
interface, the image rectangle, the implicit-derivative Newton polish); ``_files`` reads a dataset's camera object,
``_calibration_files`` the files of OpenCV's, ROS's and Kalibr's calibration tools;
``_rig`` holds several cameras that see one arm.
"""

from .. import _float64  # noqa: F401  (before any JAX array: float64 throughout)
from ._calibration_files import read_kalibr_yaml, read_opencv_yaml, read_ros_yaml
from ._common import CameraBase
from ._files import Camera, camera_to_dict, load_camera
from ._kannala_brandt import KannalaBrandt, kannala_brandt_from_opencv
from ._ocamcalib import OCamCalib, ocamcalib_from_polynomial, read_ocamcalib, write_ocamcalib
from ._pinhole import Pinhole, pinhole_from_opencv
from ._rig import Rig, rig_from_base_poses

__all__ = ["Camera", "CameraBase", "KannalaBrandt", "OCamCalib", "Pinhole", "Rig", "camera_to_dict",
           "kannala_brandt_from_opencv", "load_camera", "ocamcalib_from_polynomial", "pinhole_from_opencv",
           "read_kalibr_yaml", "read_ocamcalib", "read_opencv_yaml", "read_ros_yaml", "rig_from_base_poses",
           "write_ocamcalib"]
