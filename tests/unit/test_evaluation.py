"""J1-J4: the maximum over floors is taken before dividing (calcpi.m), raw peak and RMS values."""

from __future__ import annotations

import numpy as np
import pytest

from analysis.evaluation import raw_measures, score, score_population
from analysis.simulation import PeakStats, Response


def _response(drift: np.ndarray, accel: np.ndarray, force: np.ndarray | None = None) -> Response:
    N, n = drift.shape
    force = np.zeros((N, 0)) if force is None else force
    names = tuple("AB"[: force.shape[1]])
    return Response(np.arange(N) * 0.001, np.zeros(N), drift.cumsum(1), np.zeros((N, n)), drift, accel,
                    force, np.zeros_like(force), names, "test")


def test_max_over_floors_is_taken_before_dividing() -> None:
    """Floor 1 peaks 3 vs 2, floor 2 peaks 2 vs 4: calcpi.m gives 3/4, not max(3/2, 2/4) = 1.5."""
    controlled = _response(np.array([[3.0, 0.0], [0.0, -2.0]]), np.array([[1.0, 0.0], [0.0, 1.0]]))
    off = _response(np.array([[2.0, 0.0], [0.0, -4.0]]), np.array([[2.0, 0.0], [0.0, 1.0]]))
    s = score(controlled, off)
    assert s.J1 == pytest.approx(3.0 / 4.0)
    assert s.J2 == pytest.approx(1.0 / 2.0)
    rms_c = np.sqrt(np.mean(np.array([[9.0, 0.0], [0.0, 4.0]]), axis=0)).max()
    rms_o = np.sqrt(np.mean(np.array([[4.0, 0.0], [0.0, 16.0]]), axis=0)).max()
    assert s.J3 == pytest.approx(rms_c / rms_o)
    assert s.peak_drift_m == 3.0 and s.peak_accel_mps2 == 1.0
    assert s.rms_drift_m == pytest.approx(rms_c)


def test_peak_damper_force_per_damper() -> None:
    force = np.array([[1.0, -5.0], [-2.0, 3.0]])
    r = _response(np.ones((2, 3)), np.ones((2, 3)), force)
    assert score(r, r).peak_damper_force_N == {"A": 2.0, "B": 5.0}
    assert set(score(r, r).as_dict()) == {"J1", "J2", "J3", "J4", "peak_drift_m", "peak_accel_mps2",
                                         "rms_drift_m", "rms_accel_mps2", "peak_damper_force_N"}


def test_zero_reference_gives_nan_not_a_crash() -> None:
    zero = _response(np.zeros((3, 2)), np.zeros((3, 2)))
    assert np.isnan(score(zero, zero).J1)


def test_population_scores_agree_with_single_scores() -> None:
    rng = np.random.default_rng(1)
    stats = PeakStats(*(rng.random((4, 3)) for _ in range(4)), rng.random((4, 1)))
    off = raw_measures(stats, 0)
    J = score_population(stats, off)
    np.testing.assert_array_equal(J[0], 1.0)
    for i in range(4):
        np.testing.assert_allclose(J[i], np.array(raw_measures(stats, i)) / np.array(off))
