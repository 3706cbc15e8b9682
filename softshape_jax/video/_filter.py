"""A temporal filter on the coefficients of a tracked stream: a constant-velocity Kalman filter whose
measurement noise is each frame's own Gauss-Newton covariance (numpy: ``2 n`` states, a few microseconds per
frame; filterpy would add a dependency for the same dozen lines).

The state is the coefficients ``a`` and their rates ``a'``. Between frames ``dt`` apart they move with constant
rate, disturbed by a white acceleration of standard deviation ``SmoothConfig.acceleration`` per coefficient held
over each step (the discrete white-noise-acceleration model)::

    x = [a, a'],   F = [[I, dt I], [0, I]],   Q = q^2 [[dt^4/4 I, dt^3/2 I], [dt^3/2 I, dt^2 I]]

A converged frame's coefficients ``z`` are a measurement of ``a`` with covariance ``R``, its Gauss-Newton
covariance (directions the frame does not determine get ``UNDETERMINED_VARIANCE_SCALE`` times its largest
variance: the prediction sets them). A measurement whose innovation lies beyond the ``gate`` quantile of the
chi-square distribution (``n`` degrees of freedom) is a jump, not noise: the filter restarts there, at the
measurement, its rate known to the rate the acceleration builds in ``rate_prior_s``; so it does after
``max_coast_s`` without a converged frame.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy.stats import chi2

UNDETERMINED_VARIANCE_SCALE = 1e6
"""The variance, over the largest, given to the directions a frame's covariance leaves undetermined."""


@dataclasses.dataclass(frozen=True)
class SmoothConfig:
    """The temporal filter's settings (all plain numbers: nothing here is traced).

    Attributes:
        acceleration: the standard deviation of each coefficient's acceleration (coefficient units, 1/mm for
            strains, per s^2): larger follows faster motion, smaller smooths more.
        gate: the innovation's chi-square quantile beyond which the filter restarts at the measurement.
        max_coast_s: the longest time the filter predicts without a converged frame before it restarts.
        rate_prior_s: at a restart, the rate's standard deviation is ``acceleration x rate_prior_s``.
    """

    acceleration: float = 0.02
    gate: float = 0.9999
    max_coast_s: float = 0.5
    rate_prior_s: float = 1.0

    def __post_init__(self):
        from .._errors import InputError

        if not (self.acceleration > 0 and 0 < self.gate < 1 and self.max_coast_s >= 0 and self.rate_prior_s > 0):
            raise InputError(f"SmoothConfig needs acceleration > 0, 0 < gate < 1, max_coast_s >= 0 and "
                             f"rate_prior_s > 0, got {self}")


class CoefficientFilter:
    """The constant-velocity Kalman filter of the module docstring over ``n`` coefficients."""

    def __init__(self, n: int, config: SmoothConfig = SmoothConfig()):
        self.config = config
        self.n = n
        self.state: np.ndarray | None = None  # (2 n,)
        self.covariance: np.ndarray | None = None  # (2 n, 2 n)
        self.time_s: float | None = None
        self.last_measured_s: float | None = None
        self._threshold = chi2.ppf(config.gate, n)

    def estimate(self, time_s: float) -> tuple[np.ndarray, np.ndarray] | None:
        """The coefficients ``(n,)`` and their covariance ``(n, n)`` predicted to ``time_s``, or None before
        the first measurement or after coasting too long."""
        if self.state is None or time_s - self.last_measured_s > self.config.max_coast_s:
            return None
        self._predict(time_s)
        return self.state[:self.n].copy(), self.covariance[:self.n, :self.n].copy()

    def update(self, time_s: float, measured: np.ndarray, covariance: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Take one converged frame's coefficients ``(n,)`` and their covariance ``(n, n)``; returns the filtered
        coefficients and their covariance. Restarts at the measurement after a jump or a long gap."""
        n = self.n
        noise = _measurement_noise(covariance)
        if self.estimate(time_s) is None:
            return self._restart(time_s, measured, noise)
        innovation = measured - self.state[:n]
        spread = self.covariance[:n, :n] + noise
        if innovation @ np.linalg.solve(spread, innovation) > self._threshold:
            return self._restart(time_s, measured, noise)
        gain = np.linalg.solve(spread, self.covariance[:n]).T  # (2 n, n) = P H^T S^-1
        self.state = self.state + gain @ innovation
        joseph = np.eye(2 * n) - gain @ np.eye(n, 2 * n)
        self.covariance = joseph @ self.covariance @ joseph.T + gain @ noise @ gain.T
        self.last_measured_s = time_s
        return self.state[:n].copy(), self.covariance[:n, :n].copy()

    def _restart(self, time_s: float, measured: np.ndarray, noise: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        n = self.n
        self.state = np.concatenate([measured, np.zeros(n)])
        rate_variance = (self.config.acceleration * self.config.rate_prior_s) ** 2
        self.covariance = np.block([[noise, np.zeros((n, n))], [np.zeros((n, n)), rate_variance * np.eye(n)]])
        self.time_s = self.last_measured_s = time_s
        return measured.copy(), noise.copy()

    def _predict(self, time_s: float) -> None:
        dt = time_s - self.time_s
        if dt <= 0:
            return
        n, eye = self.n, np.eye(self.n)
        transition = np.block([[eye, dt * eye], [np.zeros((n, n)), eye]])
        q = self.config.acceleration**2
        process = q * np.block([[dt**4 / 4 * eye, dt**3 / 2 * eye], [dt**3 / 2 * eye, dt**2 * eye]])
        self.state = transition @ self.state
        self.covariance = transition @ self.covariance @ transition.T + process
        self.time_s = time_s


def _measurement_noise(covariance: np.ndarray) -> np.ndarray:
    """``covariance (n, n)`` with its undetermined directions given a variance far beyond its largest."""
    values, vectors = np.linalg.eigh(0.5 * (covariance + covariance.T))
    largest = max(float(values[-1]), np.finfo(np.float64).tiny)
    values = np.where(values > 1e-12 * largest, values, UNDETERMINED_VARIANCE_SCALE * largest)
    return (vectors * values) @ vectors.T
