"""Stage: prior. The actuation inputs' prior on a frame's strain coefficients: an :class:`InputPrior` fitted to
reconstructed frames (:func:`fit_input_prior` from arrays; ``reconstruction.fit_prior`` reconstructs a dataset
first), that :func:`predict` turns into a Gaussian on a frame's coefficients (:func:`frame_priors` for a batch's
frames, from their :func:`frame_inputs`), saved and read as ``softshape-prior/1`` (:func:`save_prior`,
:func:`load_prior`); ``reconstruct(..., prior=)`` and ``Tracker(..., prior=)`` use it."""

from .. import _float64  # noqa: F401  (before any JAX array: float64 throughout)
from ._prior import (
    DEFAULT_DEGREE,
    KERNELS,
    PRIOR_FORMAT,
    InputPrior,
    as_prior,
    check_prior,
    fit_input_prior,
    frame_inputs,
    frame_priors,
    load_prior,
    predict,
    predict_frames,
    save_prior,
)

__all__ = ["DEFAULT_DEGREE", "KERNELS", "PRIOR_FORMAT", "InputPrior", "as_prior", "check_prior", "fit_input_prior",
           "frame_inputs", "frame_priors", "load_prior", "predict", "predict_frames", "save_prior"]
