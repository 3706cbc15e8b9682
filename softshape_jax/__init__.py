"""softshape-jax: 3-D shape of a soft continuum arm from one camera image, in JAX.

The pipeline, one subpackage per stage (each uses the earlier ones only through their public names)::

    io           load_dataset ─▶ observations (F, M, 2, 2) + mask; write_results
    extraction   images / masks ─▶ arm outline, marker edges (OpenCV; loaded on first use)
    model        Arm + basis(name) ─▶ kappa(s) = Phi(s) a; silhouette; forward / make_model ─▶ pixels
    geometry     integrate dX/ds = X [[hat(kappa), e1], [0, 0]] (PoE / Magnus / exact pwc)
    camera       project / unproject (OCamCalib, pinhole, Kannala-Brandt)
    solve        batched, differentiable Levenberg-Marquardt (implicit adjoint)
    reconstruction  configuration, seeding, batching policy, summary, tracking ─▶ Result
    calibration  base pose, tracker transforms
    evaluation   Table II, figures
    learning     a strain basis learned by gradient descent through the solve (optax)
    simulation   a BR2 rig with truth and rendered images

Everything is float64: importing the package switches on ``jax_enable_x64`` for the whole process (JAX has no
scoped switch that jitted code honours), so other JAX code in the same process computes in float64 too.
"""

import jax

jax.config.update("jax_enable_x64", True)

from . import calibration, camera, evaluation, geometry, io, learning, model, reconstruction, simulation, solve  # noqa: E402
from ._cache import use_compilation_cache  # noqa: E402
from ._errors import InputError  # noqa: E402
from .calibration import Calibration, calibrate  # noqa: E402
from .camera import KannalaBrandt, OCamCalib, Pinhole, load_camera  # noqa: E402
from .evaluation import Evaluation, evaluate, evaluate_to_folder  # noqa: E402
from .io import Dataset, load_dataset, save_dataset, write_results  # noqa: E402
from .learning import LearnConfig, learn_basis, save_learned  # noqa: E402
from .model import (  # noqa: E402
    BR2,
    STRAIN_NAMES,
    Arm,
    Basis,
    Projection,
    ShapeModel,
    basis,
    forward,
    load_basis,
    make_model,
    save_basis,  # noqa: E402
)
from .reconstruction import Result, Tracker, reconstruct, reconstruct_sequence  # noqa: E402
from .simulation import RigConfig, simulate  # noqa: E402
from .solve import ImplicitAdjoint, Solution, SolverOptions, Status, levenberg_marquardt  # noqa: E402


def __getattr__(name: str):
    """``softshape_jax.extraction`` on first use: it loads OpenCV, which ``import softshape_jax`` does not."""
    if name == "extraction":
        import importlib

        return importlib.import_module(".extraction", __name__)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = [
    "Arm",
    "BR2",
    "Basis",
    "Calibration",
    "Dataset",
    "Evaluation",
    "ImplicitAdjoint",
    "InputError",
    "KannalaBrandt",
    "LearnConfig",
    "OCamCalib",
    "Pinhole",
    "Projection",
    "Result",
    "RigConfig",
    "STRAIN_NAMES",
    "ShapeModel",
    "Solution",
    "SolverOptions",
    "Status",
    "Tracker",
    "basis",
    "calibrate",
    "calibration",
    "camera",
    "evaluate",
    "evaluate_to_folder",
    "evaluation",
    "extraction",
    "forward",
    "geometry",
    "io",
    "learn_basis",
    "learning",
    "levenberg_marquardt",
    "load_basis",
    "load_camera",
    "load_dataset",
    "make_model",
    "model",
    "reconstruct",
    "reconstruct_sequence",
    "reconstruction",
    "save_basis",
    "save_dataset",
    "save_learned",
    "simulate",
    "simulation",
    "solve",
    "use_compilation_cache",
    "write_results",
]
__version__ = "0.1.0"
