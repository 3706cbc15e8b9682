"""Several cameras that see one arm (dataset-format.md, "Several cameras"): each camera's model and where it sits
relative to the first camera, whose frame every 3-D quantity is in."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp

from .._errors import InputError


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Rig:
    """``V`` cameras, the first one the reference (a pytree: every camera's parameters and the transforms are
    traced, so calibration can differentiate through where the cameras sit).

    Attributes:
        cameras: ``V`` camera models (any mix of kinds).
        from_first: ``(V, 4, 4)`` camera ``v``-from-first-camera transforms (the first is the identity).
    """

    cameras: tuple[Any, ...]
    from_first: jax.Array

    @property
    def num_views(self) -> int:
        return len(self.cameras)


def rig_from_base_poses(cameras: Sequence[Any], base_poses: Any) -> Rig:
    """A :class:`Rig` from each camera's camera-from-base transform, ``(V, 4, 4)`` (or a sequence of ``(4, 4)``;
    traced values too, so calibration can move the cameras): camera ``v`` from the first is ``X0_v X0_1^-1``."""
    poses = jnp.stack([jnp.asarray(pose, jnp.float64) for pose in base_poses])
    if len(cameras) != poses.shape[0] or not cameras:
        raise InputError(f"a rig needs one base pose per camera, got {len(cameras)} cameras and "
                         f"{poses.shape[0]} poses")
    return Rig(tuple(cameras), poses @ jnp.linalg.inv(poses[0]))
