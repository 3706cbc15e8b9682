"""The temporal filter of tracked streams against closed forms: with no acceleration it is the weighted
least-squares line through every measurement (the Kalman filter of a linear-Gaussian model is the exact
posterior), its gate restarts it at a jump, and it predicts through short gaps only."""

import numpy as np
import pytest

from softshape_jax.io import InputError
from softshape_jax.video import CoefficientFilter, SmoothConfig


def _line_fit(times, measurements, sigmas, at):
    """The weighted least-squares straight line through ``measurements (T,)``, evaluated at ``at``."""
    slope, intercept = np.polyfit(times, measurements, 1, w=1.0 / sigmas)
    return intercept + slope * at


def test_without_acceleration_the_filter_is_the_least_squares_line():
    rng = np.random.default_rng(0)
    times = np.arange(40) / 30.0
    truth = np.stack([0.003 + 0.002 * times, -0.001 + 0.0005 * times], axis=1)
    sigmas = rng.uniform(0.5e-4, 2e-4, size=times.size)
    measured = truth + sigmas[:, None] * rng.normal(size=truth.shape)
    smoother = CoefficientFilter(2, SmoothConfig(acceleration=1e-12, gate=1 - 1e-12, rate_prior_s=1e12))
    for t, z, s in zip(times, measured, sigmas, strict=True):
        filtered, covariance = smoother.update(t, z, s**2 * np.eye(2))
    for k in range(2):
        expected = _line_fit(times, measured[:, k], sigmas, times[-1])
        np.testing.assert_allclose(filtered[k], expected, rtol=0, atol=1e-9)
    # ... and its variance that of the line's end point: (A^T W A)^-1 of the design [1, t].
    design = np.stack([np.ones_like(times), times - times[-1]], axis=1)
    end_variance = np.linalg.inv(design.T @ (design / sigmas[:, None] ** 2))[0, 0]
    np.testing.assert_allclose(np.diag(covariance), end_variance, rtol=1e-6)


def test_smoothing_lowers_the_jitter_of_a_smooth_motion():
    rng = np.random.default_rng(1)
    times = np.arange(300) / 30.0
    truth = 0.004 * np.sin(2 * np.pi * times / 6.0)[:, None] * np.array([1.0, -0.5])
    sigma = 1e-4
    measured = truth + sigma * rng.normal(size=truth.shape)
    smoother = CoefficientFilter(2)
    filtered = np.array([smoother.update(t, z, sigma**2 * np.eye(2))[0] for t, z in zip(times, measured,
                                                                                          strict=True)])
    jitter = lambda x: np.sqrt(np.mean(np.diff(x, 2, axis=0) ** 2))  # noqa: E731
    assert jitter(filtered) < 0.5 * jitter(measured)
    assert np.mean(np.abs(filtered - truth)) < np.mean(np.abs(measured - truth))


def test_a_jump_beyond_the_gate_restarts_at_the_measurement():
    smoother = CoefficientFilter(1)
    for k in range(10):
        smoother.update(k / 30.0, np.array([0.001]), np.array([[1e-10]]))
    filtered, covariance = smoother.update(10 / 30.0, np.array([0.01]), np.array([[1e-10]]))
    assert filtered[0] == 0.01 and covariance[0, 0] == pytest.approx(1e-10)


def test_the_filter_predicts_through_short_gaps_only():
    smoother = CoefficientFilter(1, SmoothConfig(max_coast_s=0.2))
    assert smoother.estimate(0.0) is None
    for k in range(5):
        smoother.update(k / 10.0, np.array([0.001 * k]), np.array([[1e-12]]))
    predicted, _ = smoother.estimate(0.5)
    assert predicted[0] == pytest.approx(0.005, abs=1e-6)  # constant rate, one step on
    assert smoother.estimate(0.7) is None  # 0.3 s since the last measurement


def test_undetermined_directions_are_left_to_the_prediction():
    """A frame's covariance that is singular along a direction (the twist of a straight arm) does not pin it: a
    value there moves the estimate by a millionth of its step."""
    smoother = CoefficientFilter(2)
    for k in range(5):
        smoother.update(k / 30.0, np.array([0.001, 0.002]), np.diag([1e-10, 1e-10]))
    filtered, _ = smoother.update(5 / 30.0, np.array([0.001, 0.01]), np.diag([1e-10, 0.0]))
    assert filtered[1] == pytest.approx(0.002, abs=1e-5)


def test_settings_are_checked():
    with pytest.raises(InputError, match="acceleration > 0"):
        SmoothConfig(acceleration=0.0)
