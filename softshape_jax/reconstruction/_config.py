"""What a reconstruction may be told: the settings (:class:`ReconstructConfig`) and how batches are split
(:class:`BatchPolicy`)."""

from __future__ import annotations

import dataclasses
import os

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from .._errors import InputError
from ..solve import SolverOptions, check_loss

DEFAULT_MAX_RMS_PX = 5.0
DEFAULT_STRAIN_PRIOR = 1.0
"""px^2 per rad^2: small against the pixel cost (tens of px^2 per frame at 1 px noise; it moves a simulated BR2
tip by hundredths of a millimetre), but it pins directions the image cannot see (the twist of a straight arm),
which otherwise drift and take the solver a hundred iterations (measured: max 100 -> 25 iterations, warm
100-frame batch 625 -> 385 ms, against 0.01)."""
COSTS = ("markers", "contour", "markers+contour", "centreline")
"""What a frame's objective measures: the marker edges, the whole outline, both, or the masks' centre lines (in
every camera, both ways: ``softshape_jax.reconstruction`` ``reconstruct_from_masks``)."""
DEFAULT_CONTOUR_WEIGHT = 1.0
"""A contour point's weight against a marker edge of weight 1 (``w_m`` runs from 0.1 at the base to 1.1)."""
DEFAULT_LOSS_SCALE_PX = 1.0
"""Pixels where a robust loss starts to bend: about the edge noise of a hand-picked or extracted edge."""
MAX_STEPS = 10_000
"""Most integration steps a reconstruction takes: more buy nothing in float64. Measured on a doubly bent and
twisted quadratic strain of 0.75 turns over the 287 mm arm (the seeding grid's widest bend), the tip's distance from
a 131072-step reference: ``magnus4`` 3.3e-5 mm at 48 steps, 8.1e-9 at 384, 3.5e-11 at 1536, and from 3072 steps on
it stays at float64's floor, 4-6e-12 mm; ``magnus2`` (second order) is within 9.4e-6 mm at 3072 and
1.5e-7 mm at 24576 steps, thousands of times below a pixel's width on the arm either way. The working memory grows
with the steps (see ``MEMORY_FRACTION``): 10000 steps of ``poly5`` need about 0.8 GB on a CPU (slots of 20, chunks
of 256 frames)."""
DTYPES = ("float64", "float32")
"""The precisions a reconstruction computes in (``ReconstructConfig.dtype``)."""
FLOAT32_TOLERANCE = 1e-6
"""The least ``ftol``, ``xtol`` and ``gtol`` in float32 (8 eps: float32 cannot see a cost change or a step
below about that, and the 1e-10 defaults would never stop the solver)."""
MEMORY_FRACTION = 0.75
"""Share of the memory available when a reconstruction starts (the accelerator's, else the host's) that its
estimated working memory may take unless ``memory_limit_gb`` says otherwise: the rest is for the Python process,
the compiler and other programs."""


@dataclasses.dataclass(frozen=True)
class BatchPolicy:
    """How a batch of frames is split into compiled calls (host-side integers: a change re-slices, and a new
    slot size compiles the solver once for that size).

    A vmapped while loop runs until its slowest problem stops and its cost grows with the batch, so on a CPU
    small slots keep a slow frame from holding up many fast ones; on an accelerator the lanes are idle otherwise,
    so one slot per chunk is the default there (a choice, not measured on a GPU).

    Attributes:
        chunk_frames: frames per chunk of the constant-strain stage and the summary; longer batches go chunk by
            chunk behind a progress bar.
        slot_problems: problems per call of the target-basis solver (measured on 2 CPU cores, final solve of 100
            frames at steps=50: 40 ms in slots of 12 or 20, 54 ms in slots of 25, 75 ms in one call).
        first_round_iterations: steps of the final solve before the problems still running are gathered into
            slots of their own (most frames converge in 4-7 steps; a straight arm, whose twist only the prior
            sees, takes up to 30; 6 and 8 steps measured 40 and 42 ms on the set above).
        shard: spread every call's problems over all visible devices (``jax.devices()``), frames along the one
            axis of a ``Mesh``; chunks and slots then hold ``chunk_frames`` and ``slot_problems`` per device.
            With one device (or False) everything runs on the default device.
        device_program: reconstruct each chunk as one compiled program (``reconstruct_on_device``: no return to
            the host between the stages, stragglers gathered on the device ``slot_problems`` at a time) instead of
            the slotted path; None chooses by backend (:meth:`on_device`). Marker costs only: a contour
            cost always takes the slotted path.
        compile_ahead: on the slotted path of one process, compile the target-basis solver, the seeds'
            candidates and the summary in worker threads while the grid is searched (``_ahead``: it saves a cold
            start a second or more, and does nothing once they are compiled). A group of processes
            (``jax.distributed``) compiles in turn.
        threads: host threads that dispatch a stage's calls (its slots) at once; None: :meth:`host_threads`
            chooses. XLA:CPU runs the calls dispatched from one thread one after another, each on one core, so
            on a CPU the slots of one thread leave the other cores idle.
    """

    chunk_frames: int = 256
    slot_problems: int = 20
    first_round_iterations: int = 6
    shard: bool = True
    device_program: bool | None = None
    compile_ahead: bool = True
    threads: int | None = None

    def __post_init__(self):
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            if field.name == "threads" and value is None:
                continue
            if field.name in ("shard", "compile_ahead"):
                if not isinstance(value, bool):
                    raise InputError(f"BatchPolicy.{field.name} must be True or False, got {value!r}")
            elif field.name == "device_program":
                if value is not None and not isinstance(value, bool):
                    raise InputError(f"BatchPolicy.device_program must be True, False or None, got {value!r}")
            elif isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise InputError(f"BatchPolicy.{field.name} must be a positive whole number, got {value!r}")

    def sharding(self) -> NamedSharding | None:
        """Frames along a ``Mesh`` of every visible device (axis ``"frames"``), or None for one device."""
        devices = jax.devices()
        if not self.shard or len(devices) == 1:
            return None
        return NamedSharding(Mesh(np.array(devices), ("frames",)), PartitionSpec("frames"))

    @property
    def num_devices(self) -> int:
        """How many devices a reconstruction under this policy runs on."""
        return 1 if self.sharding() is None else len(jax.devices())

    def host_threads(self) -> int:
        """How many threads dispatch a stage's calls at once: ``threads`` where set, else, on a CPU with one
        device, the cores this process may run on (measured on 2 cores, ``pwc2``, the warm 100-frame batch: see the
        docs/performance.md), and 1 on an accelerator or over several devices (their calls already run
        in parallel). A group of processes (``jax.distributed``) dispatches from one thread, so that every
        process calls its programs in the same order."""
        if jax.process_count() > 1:
            return 1
        if self.threads is not None:
            return self.threads
        if jax.default_backend() != "cpu" or self.num_devices > 1:
            return 1
        return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1

    def sizes(self, count: int) -> tuple[int, int]:
        """Frames per chunk and problems per slot for a batch of ``count`` frames: at most ``count`` (rounded up
        to a whole number per device) and at most ``chunk_frames`` and ``slot_problems`` per device."""
        devices = self.num_devices
        per_device = -(-count // devices)
        chunk = devices * min(per_device, self.chunk_frames)
        return chunk, devices * min(per_device, self.slot_problems)

    def on_device(self, backend: str | None = None) -> bool:
        """Whether chunks run as one device program: ``device_program`` where it is set, else on an accelerator.

        A CPU keeps the slotted path: measured on 2 cores (simulated ``pwc2`` frames, warm, ms per frame, device
        program against slots), 22.7 / 14.9 for one frame, 0.633 / 0.406 for 100, and from 10^3 frames on within
        the machine's noise either way (0.312 / 0.276 and 0.333 / 0.380 at 10^3, 0.327 / 0.289 and 0.358 / 0.311
        at 10^4, in two runs; chunks of 1024 or 4096 frames were slower): on a CPU the vmapped loop's lanes run
        one after another, so the host's round trips cost little and screening every seed costs more. On a GPU
        the lanes run together and the round trips are what remains (not measured on a GPU).
        """
        if self.device_program is not None:
            return self.device_program
        return (backend or jax.default_backend()) != "cpu"

    @classmethod
    def for_backend(cls, backend: str | None = None) -> BatchPolicy:
        """The default policy for ``backend`` (``"cpu"``, ``"gpu"``, ``"tpu"``; default: JAX's default backend)."""
        backend = backend or jax.default_backend()
        if backend == "cpu":
            return cls()
        return cls(chunk_frames=4096, slot_problems=4096, first_round_iterations=100)


_NUMBERS = (("max_iterations", True, 1, False, False), ("lifts", True, 1, False, False),
            ("loss_scale", False, 0, True, False), ("contour_weight", False, 0, False, False),
            ("max_rms_px", False, 0, True, True), ("strain_prior", False, 0, False, False))
"""Numeric settings of :class:`ReconstructConfig` checked on construction: name, whole, least value, whether the
least is excluded, whether +inf is allowed (``max_rms_px``: no frame is ever flagged for its residual)."""


@dataclasses.dataclass(frozen=True)
class ReconstructConfig:
    """Settings of :func:`reconstruct`, :func:`reconstruct_sequence` and :class:`Tracker`.

    Static (a change compiles new programs): ``integrator``, ``steps``, ``loss``, ``cost``, ``lifts``,
    ``batching``, ``dtype``. Traced (change them freely): ``loss_scale``, ``contour_weight``, ``max_iterations``
    (the batch solver's cap; the tracker's is static), ``max_rms_px``, ``strain_prior``, ``options``.

    Attributes:
        integrator: ``"magnus4"``, ``"magnus2"`` or ``"poe"`` (see ``softshape_jax.geometry``).
        steps: integration steps, at most ``MAX_STEPS``; ``None`` integrates piecewise-constant bases exactly and
            others with 48 steps.
        loss: ``"linear"``, ``"huber"`` or ``"cauchy"`` on pixel residuals.
        loss_scale: pixels where a robust loss bends.
        cost: ``"markers"``, ``"contour"``, ``"markers+contour"`` or ``"centreline"`` (``COSTS``): what the
            objective measures.
        contour_weight: a contour point's weight against a marker edge's.
        max_iterations: cap per solve.
        lifts: how many of each frame's best constant-strain grid minima are solved and seed the final basis.
        max_rms_px: a converged frame with a larger reprojection RMS is flagged ``HIGH_RESIDUAL``.
        strain_prior: weight (px^2 per rad^2) of the prior ``L int |kappa|^2 ds``; 0 turns it off.
        options: solver tolerances (:class:`SolverOptions`; its ``loss_scale`` is replaced by ``loss_scale``).
        batching: how batches are split (:class:`BatchPolicy`; default: :meth:`BatchPolicy.for_backend`).
        progress: draw a progress bar on stderr.
        memory_limit_gb: a reconstruction whose working memory is estimated above this (GB, 1e9 bytes) is refused
            before anything is compiled (``memory_estimate``); ``None``: ``MEMORY_FRACTION`` of the memory
            available when it starts.
        dtype: ``"float64"`` (the default) or ``"float32"``: the precision of every array the solve computes
            with (the camera, the model, the frames and the solver's state; the results come back in it). In
            float32 the tolerances are at least ``FLOAT32_TOLERANCE``; the summary's rank test and covariance
            stay in float64, so that a direction the image barely sees (the twist of a near-straight arm) is
            still resolved. docs/performance.md (float32) has its measured cost and speed.
    """

    integrator: str = "magnus4"
    steps: int | None = None
    loss: str = "linear"
    loss_scale: float = DEFAULT_LOSS_SCALE_PX
    cost: str = "markers"
    contour_weight: float = DEFAULT_CONTOUR_WEIGHT
    max_iterations: int = 100
    lifts: int = 2
    max_rms_px: float = DEFAULT_MAX_RMS_PX
    strain_prior: float = DEFAULT_STRAIN_PRIOR
    options: SolverOptions = SolverOptions()
    batching: BatchPolicy | None = None
    progress: bool = False
    memory_limit_gb: float | None = None
    dtype: str = "float64"

    def __post_init__(self):
        check_loss(self.loss)
        if self.dtype not in DTYPES:
            raise InputError(f"must be one of {DTYPES}, got {self.dtype!r}", key="dtype")
        if self.steps is not None and not 1 <= self.steps <= MAX_STEPS:
            raise InputError(f"must be a whole number from 1 to {MAX_STEPS} (more steps buy nothing in float64: "
                             f"magnus4 reaches its floor, 5e-12 mm at the tip, by 3072), got {self.steps}",
                             key="steps")
        if self.memory_limit_gb is not None and not self.memory_limit_gb > 0:
            raise InputError(f"must be a positive number of GB, got {self.memory_limit_gb}", key="memory_limit_gb")
        if self.cost not in COSTS:
            raise InputError(f"unknown cost {self.cost!r}; choose one of {COSTS}", key="cost")
        for name, whole, least, strict, infinite in _NUMBERS:
            value = getattr(self, name)
            if isinstance(value, jax.core.Tracer):  # (a traced setting: checked by whoever made it)
                continue
            number = np.asarray(value)
            if (number.shape != () or number.dtype.kind not in ("iu" if whole else "iuf")
                    or not (np.isfinite(number) or (infinite and number == np.inf))
                    or (number <= least if strict else number < least)):
                kind = "a whole number" if whole else "a number"
                raise InputError(f"must be {kind} {'above' if strict else 'at least'} {least}, got {value!r}",
                                 key=name)
        if self.batching is None:
            object.__setattr__(self, "batching", BatchPolicy.for_backend())

    def solver_options(self) -> SolverOptions:
        """``options`` with this configuration's loss scale (and in float32 its tolerances' floor)."""
        options = self.options._replace(loss_scale=self.loss_scale)
        if self.dtype == "float32":
            options = options._replace(**{name: np.maximum(getattr(options, name), FLOAT32_TOLERANCE)
                                          for name in ("ftol", "xtol", "gtol")})
        return options


def configured(config: ReconstructConfig | None, overrides: dict) -> ReconstructConfig:
    """``config`` (default ``ReconstructConfig()``) with ``overrides`` of its fields; unknown names refused."""
    config = ReconstructConfig() if config is None else config
    names = {field.name for field in dataclasses.fields(ReconstructConfig)}
    unknown = sorted(set(overrides) - names)
    if unknown:
        raise TypeError(f"unknown reconstruction setting(s) {unknown}; ReconstructConfig has {sorted(names)}")
    return dataclasses.replace(config, **overrides) if overrides else config
