"""The reconstruction of a batch of frames."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from .._cache import jit
from ..model import ShapeModel, make_model, poses_single
from ..solve import converged, status_words
from ._summary import FrameSummary


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Result:
    """Reconstruction of ``F`` frames. A pytree.

    Attributes:
        coefficients: ``(F, n)`` strain coefficients (NaN for frames not solved).
        tip_pose: ``(F, 4, 4)`` camera-from-tip ``X(L)``.
        cost: ``(F,)`` the minimised objective: weighted sum of squared pixel residuals (robust when a robust
            loss was used) plus the strain prior's tiny share.
        rms_px: ``(F,)`` unweighted RMS of the pixel distances over observed edges.
        iterations: ``(F,)`` Jacobian evaluations in the final solve.
        status: ``(F,)`` :class:`~softshape_jax.solve.Status` codes.
        tip_covariance: ``(F, 3, 3)`` Gauss-Newton covariance of the tip position (mm^2).
        coefficient_covariance: ``(F, n, n)`` Gauss-Newton covariance of the coefficients.
        prior_determined: ``(F,)`` bool: frames the image alone leaves underdetermined and the actuation inputs'
            prior determines.
        base_pose: ``(F, 4, 4)`` the base pose each frame was solved with.
        model: the forward model at the markers (and the tip).
    """

    coefficients: jax.Array
    tip_pose: jax.Array
    cost: jax.Array
    rms_px: jax.Array
    iterations: jax.Array
    status: jax.Array
    tip_covariance: jax.Array
    coefficient_covariance: jax.Array
    prior_determined: jax.Array
    base_pose: jax.Array
    model: ShapeModel

    @classmethod
    def from_summary(cls, summary: FrameSummary, base_poses, model: ShapeModel) -> Result:
        """A result from batched per-frame summaries ``(F, ...)``."""
        fields = {name: jnp.asarray(value) for name, value in summary._asdict().items()}
        return cls(base_pose=jnp.asarray(base_poses), model=model, **fields)

    @property
    def tip_poses(self) -> jax.Array:
        """:attr:`tip_pose` under its former name (kept for one release)."""
        return self.tip_pose

    @property
    def base_poses(self) -> jax.Array:
        """:attr:`base_pose` under its former name (kept for one release)."""
        return self.base_pose

    @property
    def converged(self) -> np.ndarray:
        """``(F,)`` True where the solution is trustworthy (a convergence test passed, RMS acceptable)."""
        return converged(np.asarray(self.status))

    @property
    def status_names(self) -> list[str]:
        """Status of each frame as the results file writes it (``converged`` for any convergence test)."""
        return status_words(self.status)

    def poses(self, s_mm: Sequence[float], *, steps: int | None = None) -> jax.Array:
        """Poses ``(F, Q, 4, 4)`` at any arc lengths ``s_mm``, integrated as in the solve (NaN for frames not
        solved)."""
        m = self.model
        model = make_model(m.arm, m.basis, m.camera, s_mm, integrator=m.integrator, steps=steps)
        return _solved_poses(model, self.coefficients, self.base_pose)


@jit
def _solved_poses(model: ShapeModel, coefficients: jax.Array, base_poses: jax.Array) -> jax.Array:
    """:meth:`Result.poses` as one compiled program (op by op, it compiled some twenty small ones in every
    process, about 3 s of a warm ``softshape reconstruct``)."""
    poses = jax.vmap(poses_single, in_axes=(None, 0, 0))(model, jnp.nan_to_num(coefficients), base_poses)
    solved = jnp.all(jnp.isfinite(coefficients), axis=1)
    return jnp.where(solved[:, None, None, None], poses, jnp.nan)
