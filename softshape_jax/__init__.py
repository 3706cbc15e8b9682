"""softshape-jax: 3-D shape of a soft continuum arm from one camera image, in JAX.

The pipeline, one subpackage per stage (each uses the earlier ones only through their public names)::

    io           load_dataset ─▶ observations (F, M, 2, 2) + mask; write_results
    extraction   images / masks ─▶ arm outline, marker edges (OpenCV; loaded on first use)
    model        Arm + basis(name) ─▶ kappa(s) = Phi(s) a; silhouette; forward / make_model ─▶ pixels
    geometry     integrate dX/ds = X [[hat(kappa), e1], [0, 0]] (PoE / Magnus / exact pwc)
    camera       project / unproject (OCamCalib, pinhole, Kannala-Brandt)
    solve        batched, differentiable Levenberg-Marquardt (implicit adjoint)
    prior        the actuation inputs' prior: a Gaussian on a frame's coefficients from its inputs
    reconstruction  configuration, problem, seeding, batching policy, summary, tracking ─▶ Result
    video        a video file, image folder or live camera tracked frame by frame ─▶ JSON Lines, overlay video
    calibration  base pose, tracker transforms
    evaluation   Table II, figures
    learning     a strain basis learned by gradient descent through the solve (optax)
    simulation   a BR2 rig with truth and rendered images
    bench        the benchmark suite: peers, sweeps, bench.json / bench.md, the gate (softshape bench)

Everything is float64 unless ``ReconstructConfig(dtype="float32")`` asks for a float32 solve: the first use of a
stage that computes with JAX switches on ``jax_enable_x64`` for the whole process (``softshape_jax._float64``; JAX
has no scoped switch that jitted code honours), so other JAX code in the same process computes in float64 too. The
stages and public names load on first use (PEP 562), so ``import softshape_jax`` and ``softshape --help`` load
neither JAX nor OpenCV.
"""

import importlib

from ._cache import use_compilation_cache
from ._errors import InputError

_STAGES = ("bench", "calibration", "camera", "evaluation", "extraction", "geometry", "io", "learning", "model",
           "prior", "reconstruction", "simulation", "solve", "video")
_STAGE_OF = {
    **dict.fromkeys(("Calibration", "calibrate"), "calibration"),
    **dict.fromkeys(("KannalaBrandt", "OCamCalib", "Pinhole", "load_camera"), "camera"),
    **dict.fromkeys(("Evaluation", "evaluate", "evaluate_to_folder"), "evaluation"),
    **dict.fromkeys(("Dataset", "load_dataset", "save_dataset", "write_results"), "io"),
    **dict.fromkeys(("LearnConfig", "learn_basis", "save_learned"), "learning"),
    **dict.fromkeys(("BR2", "STRAIN_NAMES", "Arm", "Basis", "Projection", "ShapeModel", "basis", "forward",
                     "load_basis", "make_model", "save_basis"), "model"),
    **dict.fromkeys(("InputPrior", "load_prior", "save_prior"), "prior"),
    **dict.fromkeys(("Result", "Tracker", "fit_prior", "reconstruct", "reconstruct_sequence"), "reconstruction"),
    **dict.fromkeys(("RigConfig", "simulate"), "simulation"),
    **dict.fromkeys(("ImplicitAdjoint", "Solution", "SolverOptions", "Status", "levenberg_marquardt"), "solve"),
    **dict.fromkeys(("track",), "video"),
}
"""Each public name's stage: ``softshape_jax.NAME`` imports it from there on first use."""


def __getattr__(name: str):
    """A stage or a public name, imported on first use and kept (later look-ups do not come here)."""
    if name in _STAGES:
        value = importlib.import_module(f".{name}", __name__)
    elif name in _STAGE_OF:
        value = getattr(importlib.import_module(f".{_STAGE_OF[name]}", __name__), name)
    else:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))


__all__ = [
    "Arm",
    "BR2",
    "Basis",
    "Calibration",
    "Dataset",
    "Evaluation",
    "ImplicitAdjoint",
    "InputError",
    "InputPrior",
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
    "fit_prior",
    "forward",
    "geometry",
    "io",
    "learn_basis",
    "learning",
    "levenberg_marquardt",
    "load_basis",
    "load_camera",
    "load_dataset",
    "load_prior",
    "make_model",
    "model",
    "reconstruct",
    "reconstruct_sequence",
    "reconstruction",
    "save_basis",
    "save_dataset",
    "save_learned",
    "save_prior",
    "simulate",
    "simulation",
    "solve",
    "track",
    "use_compilation_cache",
    "video",
    "write_results",
]
__version__ = "0.1.0"
