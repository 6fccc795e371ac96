"""The thesis's discrepancy reproduced: a Bouc-Wen (hysteretic, voltage-dynamic) damper in the plant,
a static FIS damper model (configs/systems/miso_fis.toml, or its fitted stand-in) in the model."""

from __future__ import annotations

import numpy as np
import pytest

from analysis.cli_diagnose import load_diagnosis_system
from analysis.diagnose import diagnose
from analysis.diagnose.compare import welch
from analysis.diagnose.model import Context, predict
from analysis.synthetic_measured import drop_columns, generate_measured
from sim_plant.ground_motion import GroundMotion, load_record
from sim_plant.plant import load_system


@pytest.fixture(scope="module")
def run():
    m = load_record("tcu076", 0.001, 100)
    motion = GroundMotion(m.name, 0.001, m.accel_mps2[25000:33000], m.source)
    data = generate_measured(load_system("miso"), motion, noise=0.01, seed=5)
    model, _ = load_diagnosis_system("miso_fis")
    return model, data


def test_fis_model_in_the_loop_misses_a_higher_frequency_floor_1_acceleration(run):
    model, data = run
    data = drop_columns(data, force=True)
    ctx = Context(model, data)
    pred = predict(ctx, ctx.nominal())
    meas = data.column("accel_1_mps2")
    f, p_meas = welch(meas, 1000.0)
    _, p_res = welch(meas - pred["accel_1_mps2"], 1000.0)
    high = (f > 6) & (f < 40)
    share_residual = p_res[high].sum() / p_res.sum()
    share_measured = p_meas[high].sum() / p_meas.sum()
    # The residual is concentrated above the frame's modes (1, 3.2, 5 Hz): the thesis's Fig. 90 vs 75.
    assert share_residual > 3 * share_measured


def test_diagnosis_names_the_damper_model_and_the_extension_gains(run):
    model, data = run
    d = diagnose(model, data)
    # forces measured: the structure (driven by them) is right, the damper law gets its own verdict
    assert d.cause == "none"
    assert d.damper["cause"] == "damper_model" and d.damper["location"] == "damper A"
    assert d.damper["parameters"]["model"] == "bouc_wen" and d.damper["parameters"]["eta"] > 0
    assert d.damper["gain"]["improvement"] > 0.3
    force = d.comparison["channels"]["damper_A_force_N"]
    assert force["nrmse_heldout_extended"] < 0.5 * force["nrmse_heldout_nominal"]
    assert np.isfinite(d.gain["after"])
