"""The actuation inputs' prior from a dataset: its frames' inputs against their reconstructed coefficients (this
package's reconstruction, or a results file of an earlier one), fitted by
:func:`~softshape_jax.prior.fit_input_prior`."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from .._errors import InputError
from ..model import Basis
from ..model import basis as make_basis
from ..prior import DEFAULT_DEGREE, InputPrior, fit_input_prior
from ..solve import converged as converged_codes
from ._config import configured
from ._reconstruct import reconstruct
from ._result import Result

RESULTS_FORMAT = "softshape-results/1"


def fit_prior(dataset: Any, basis: str | Basis = "pwc2", config: Any = None, *,
              results: Result | str | os.PathLike | None = None, kernel: str = "rbf", degree: int = DEFAULT_DEGREE,
              **settings: Any) -> tuple[InputPrior, list[str]]:
    """Fit the map from ``dataset``'s actuation inputs to its frames' coefficients in ``basis``.

    The training frames are those with every input the dataset names and a converged reconstruction: of
    ``results`` (a :class:`Result` of these frames, or the ``softshape-results/1`` file of one, in ``basis``), or
    else of :func:`reconstruct` run here with ``config`` and ``settings``.

    Returns:
        The prior and the ids of its training frames.

    Raises:
        InputError: a dataset without inputs, results for another basis or other frames, a malformed results
            file, or too few training frames.
    """
    arm = dataset.arm
    chosen = basis if isinstance(basis, Basis) else make_basis(basis, arm)
    names = list(dataset.inputs)
    if not names:
        raise InputError("no frame has inputs: a prior maps the actuation inputs to the shape", file=dataset.file,
                         key="frames[].inputs")
    if results is None:
        results = reconstruct(dataset, chosen, configured(config, settings))
    if isinstance(results, Result):
        coefficients, solved = np.asarray(results.coefficients), converged_codes(np.asarray(results.status))
        if coefficients.shape != (dataset.num_frames, chosen.num_coefficients):
            raise InputError(f"results must be ({dataset.num_frames}, {chosen.num_coefficients}) coefficients of "
                             f"the dataset's frames, got {coefficients.shape}")
    else:
        coefficients, solved = _read_results(Path(results), dataset.frame_ids, chosen)
    inputs = np.stack([dataset.inputs[name] for name in names], axis=1)
    train = solved & np.all(np.isfinite(inputs), axis=1) & np.all(np.isfinite(coefficients), axis=1)
    prior = fit_input_prior(inputs[train], coefficients[train], names, chosen, arm, kernel=kernel, degree=degree)
    return prior, [frame_id for frame_id, taken in zip(dataset.frame_ids, train, strict=True) if taken]


def _read_results(path: Path, frame_ids, chosen: Basis) -> tuple[np.ndarray, np.ndarray]:
    """Coefficients ``(F, n)`` and converged ``(F,)`` of a results file, in the order of ``frame_ids``."""
    try:
        doc = json.loads(path.read_text(encoding="utf-8-sig"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise InputError(f"not a readable results file ({error})", file=path) from None
    if not isinstance(doc, dict) or doc.get("format") != RESULTS_FORMAT:
        raise InputError(f"expected {RESULTS_FORMAT!r}", file=path, key="format")
    if doc.get("basis") != chosen.name:
        raise InputError(f"the results are in basis {doc.get('basis')!r}, the prior is for {chosen.name}: pass "
                         f"--basis {doc.get('basis')} or results in {chosen.name}", file=path, key="basis")
    frames = doc.get("frames")
    entries = {f.get("id"): f for f in frames if isinstance(f, dict)} if isinstance(frames, list) else {}
    n = chosen.num_coefficients
    coefficients, solved = np.full((len(frame_ids), n), np.nan), np.zeros(len(frame_ids), dtype=bool)
    for k, frame_id in enumerate(frame_ids):
        if frame_id not in entries:
            raise InputError("the results have no entry for this frame of the dataset", file=path, frame=frame_id)
        entry = entries[frame_id]
        value = entry.get("coefficients")
        if value is None:
            continue
        try:
            values = np.array(value, dtype=np.float64)
        except (TypeError, ValueError):
            values = np.zeros(0)
        if values.shape != (n,):
            raise InputError(f"expected {n} numbers ({chosen.name}) or null", file=path, frame=frame_id,
                             key="coefficients")
        coefficients[k], solved[k] = values, entry.get("status") == "converged"
    return coefficients, solved
