"""The diagnosis's fast model runs must be the plant itself when nothing is hidden."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.linalg import expm

from analysis.diagnose.compare import noise_sigma, nrmse, xcorr
from analysis.diagnose.damper_fit import fit_viscous_coulomb
from analysis.diagnose.model import Context, predict, small_expm
from analysis.synthetic_measured import drop_columns, generate_measured
from sim_plant.ground_motion import GroundMotion, load_record
from sim_plant.plant import load_system


@pytest.fixture(scope="module")
def clean():
    m = load_record("kobe", 0.001, 100)
    motion = GroundMotion(m.name, 0.001, m.accel_mps2[1000:5000], m.source)
    system = load_system("mimo")
    return system, generate_measured(system, motion, noise=0.0, seed=2)


def test_small_expm_matches_scipy():
    M = np.random.default_rng(0).standard_normal((12, 12)) * 3
    np.testing.assert_allclose(small_expm(M), expm(M), rtol=1e-10, atol=1e-10 * np.abs(expm(M)).max())


@pytest.mark.parametrize("drop", [False, True], ids=["forces-measured", "commands-only"])
def test_nominal_prediction_reproduces_noise_free_plant_data(clean, drop):
    system, data = clean
    if drop:
        data = drop_columns(data, force=True, disp=True)
    ctx = Context(system, data)
    pred = predict(ctx, ctx.nominal())
    assert ctx.forced is not drop
    for c in ctx.channels:
        assert nrmse(data.column(c), pred[c]) < 1e-6, c


def test_noise_sigma_sees_white_noise_under_a_smooth_signal():
    t = np.arange(20000) * 0.001
    x = np.sin(2 * np.pi * 2 * t) + 0.01 * np.random.default_rng(1).standard_normal(len(t))
    assert noise_sigma(x) == pytest.approx(0.01, rel=0.05)


def test_xcorr_finds_a_lag():
    u = np.random.default_rng(2).standard_normal(5000)
    y = np.roll(u, 7)
    r = xcorr(y, u, 20)
    assert int(np.argmax(r)) - 20 == 7


def test_static_stand_in_fits_the_bouc_wen_damper():
    model = load_system("miso").dampers[0].model
    static = fit_viscous_coulomb(model)
    v = np.linspace(-0.2, 0.2, 41)
    f = static.force_N(np.zeros_like(v), v, np.full_like(v, 1.2))
    assert np.all(np.sign(f[v != 0]) == -np.sign(v[v != 0]))  # it resists the motion
    assert 3e3 < np.max(np.abs(f)) < 4e4


def test_a_noisy_accelerometer_is_reported_as_a_data_quality_warning():
    from analysis.diagnose.run import noisy_channels
    from sim_plant.effects import parse_effects

    m = load_record("el_centro", 0.001, 100)
    motion = GroundMotion(m.name, 0.001, m.accel_mps2[:3000], m.source)
    system = load_system("miso")
    quiet = generate_measured(system, motion, noise=0.01, seed=4)
    assert noisy_channels(quiet) == []
    loud = generate_measured(system, motion, effects=parse_effects(["sensor_noise:column=accel_2_mps2,rms=0.03"]),
                             noise=0.01, seed=4)
    warnings = noisy_channels(loud)
    assert len(warnings) == 1 and "accel_2_mps2" in warnings[0]
