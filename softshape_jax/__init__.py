"""softshape-jax: 3-D shape of a soft continuum arm from one camera image, in JAX.

The pipeline, one private module per stage::

    load_dataset ─▶ observations (F, M, 2, 2) + mask            (_dataset)
    Arm + basis(name) ─▶ kappa(s) = Phi(s) a                     (_arm, _bases)
    integrate (PoE / Magnus) ─▶ poses X(s_m)                     (_kinematics)
    silhouette ─▶ left/right 3-D points ─▶ camera.project        (_envelope, _camera)
    forward / make_model ─▶ pixels                               (_forward)
    reconstruct (batched Levenberg-Marquardt) ─▶ Result          (_solver, _reconstruct, _results)
    calibrate (base pose, tracker) ─▶ evaluate (Table II, figures) (_calibrate, _evaluate, _figures)
    simulate (a BR2 rig with truth and rendered images)          (_simulate)

Everything is float64 (``jax_enable_x64`` is switched on at import).
"""

import jax

jax.config.update("jax_enable_x64", True)

from ._arm import BR2, STRAIN_NAMES, Arm  # noqa: E402
from ._bases import Basis, basis, load_basis, save_basis  # noqa: E402
from ._calibrate import Calibration, calibrate  # noqa: E402
from ._camera import KannalaBrandt, OCamCalib, Pinhole, load_camera  # noqa: E402
from ._dataset import Dataset, load_dataset, save_dataset  # noqa: E402
from ._errors import InputError  # noqa: E402
from ._evaluate import Evaluation, evaluate, evaluate_to_folder  # noqa: E402
from ._forward import Projection, ShapeModel, forward, make_model  # noqa: E402
from ._reconstruct import FRAME_STATUS_NAMES, Result, Tracker, reconstruct, reconstruct_sequence  # noqa: E402
from ._results import write_results  # noqa: E402
from ._simulate import RigConfig, simulate  # noqa: E402
from ._solver import SolverOptions  # noqa: E402

__all__ = [
    "BR2",
    "FRAME_STATUS_NAMES",
    "STRAIN_NAMES",
    "Arm",
    "Basis",
    "Calibration",
    "Dataset",
    "Evaluation",
    "InputError",
    "KannalaBrandt",
    "OCamCalib",
    "Pinhole",
    "Projection",
    "Result",
    "RigConfig",
    "ShapeModel",
    "SolverOptions",
    "Tracker",
    "basis",
    "calibrate",
    "evaluate",
    "evaluate_to_folder",
    "forward",
    "load_basis",
    "load_camera",
    "load_dataset",
    "make_model",
    "reconstruct",
    "reconstruct_sequence",
    "save_basis",
    "save_dataset",
    "simulate",
    "write_results",
]
__version__ = "0.1.0"
