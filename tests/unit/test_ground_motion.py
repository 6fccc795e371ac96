"""Ground motions: every record loads and scales; the artificial quake has the thesis's shape."""

from __future__ import annotations

import numpy as np
import pytest

from core.errors import UsageError
from sim_plant.ground_motion import RECORD_NAMES, GroundMotion, artificial_earthquake, load_record


@pytest.mark.parametrize("name", RECORD_NAMES)
@pytest.mark.parametrize("pga_gal", [100.0, 200.0])
def test_every_record_scales_to_the_requested_pga(name: str, pga_gal: float) -> None:
    m = load_record(name, 0.001, pga_gal)
    assert m.dt_s == 0.001
    assert m.pga_gal == pytest.approx(pga_gal, rel=1e-12)
    assert m.duration_s > 20.0
    assert np.all(np.isfinite(m.accel_mps2))


def test_records_are_distinct_and_start_near_rest() -> None:
    motions = [load_record(name, 0.001, 100.0) for name in RECORD_NAMES]
    firsts = [m.accel_mps2[:20000] for m in motions]
    for i in range(len(firsts)):
        for j in range(i + 1, len(firsts)):
            assert not np.allclose(firsts[i], firsts[j])
    for m in motions:
        assert abs(m.accel_mps2[0]) < 0.1 * m.pga_gal / 100.0


def test_artificial_quake_energy_lies_near_1_hz() -> None:
    m = artificial_earthquake(dt_s=0.001)
    f = np.fft.rfftfreq(len(m.accel_mps2), m.dt_s)
    power = np.abs(np.fft.rfft(m.accel_mps2)) ** 2
    assert 0.6 < f[np.argmax(power)] < 1.6
    assert power[(f > 0.5) & (f < 2.0)].sum() / power.sum() > 0.6


def test_artificial_quake_envelope_and_length() -> None:
    m = artificial_earthquake(dt_s=0.001)
    t = np.arange(len(m.accel_mps2)) * m.dt_s
    assert m.duration_s == pytest.approx(30.0)
    a = np.abs(m.accel_mps2)
    early, strong, late = a[t < 2.0].max(), a[(t > 7.0) & (t < 12.0)].max(), a[t > 25.0].max()
    assert early < 0.2 * strong          # (t/tb)^2 build-up, tb = 7 s
    assert late < 0.1 * strong           # exp(-0.3 (t - 12)) decay: e^-3.9 at 25 s


def test_artificial_quake_seed_is_reproducible() -> None:
    a = load_record("artificial", 0.001, 100.0, seed=5).accel_mps2
    np.testing.assert_array_equal(a, load_record("artificial", 0.001, 100.0, seed=5).accel_mps2)
    assert not np.allclose(a, load_record("artificial", 0.001, 100.0, seed=6).accel_mps2)


def test_resampling_is_linear_interpolation() -> None:
    m = GroundMotion("ramp", 0.02, np.array([0.0, 1.0, 3.0]))
    r = m.resampled(0.005)
    np.testing.assert_allclose(r.accel_mps2, [0, 0.25, 0.5, 0.75, 1.0, 1.5, 2.0, 2.5, 3.0])
    assert m.resampled(0.02) is m


def test_zero_pga_scales_to_an_all_zero_motion_but_is_refused_as_a_load() -> None:
    assert np.all(load_record("el_centro", 0.001, 100.0).scaled_to(0.0).accel_mps2 == 0.0)
    with pytest.raises(UsageError, match="> 0 gal"):  # every J would be 0/0
        load_record("el_centro", 0.001, 0.0)


@pytest.mark.parametrize("pga", [-1.0, float("nan"), float("inf")])
def test_bad_pga_is_a_usage_error(pga: float) -> None:
    with pytest.raises(UsageError, match="gal"):
        load_record("el_centro", 0.001, pga)


def test_unknown_record_is_a_usage_error_listing_the_choices() -> None:
    with pytest.raises(UsageError, match="el_centro"):
        load_record("northridge", 0.001, 100.0)
