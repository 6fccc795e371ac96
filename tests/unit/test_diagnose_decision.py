"""The decision rule: a small extension that only fits noise loses to ``none``; a real one wins."""

from __future__ import annotations

import numpy as np
import pytest

from analysis.diagnose import diagnose
from analysis.diagnose.candidates import Evaluator, _sensor_candidates, fit_sensor
from analysis.diagnose.model import Context
from analysis.synthetic_measured import drop_columns, generate_measured
from sim_plant.effects import parse_effects
from sim_plant.ground_motion import GroundMotion, load_record
from sim_plant.plant import load_system


@pytest.fixture(scope="module")
def setup():
    m = load_record("kobe", 0.001, 100)
    motion = GroundMotion(m.name, 0.001, m.accel_mps2[1500:7500], m.source)
    return load_system("miso"), motion


def test_sensor_fits_recover_gain_bias_and_delay(setup):
    system, motion = setup
    specs = ["sensor_gain:column=accel_1_mps2,factor=1.07", "sensor_bias:column=accel_2_mps2,value=0.03",
             "sensor_delay:column=accel_3_mps2,ms=6"]
    data = drop_columns(generate_measured(system, motion, effects=parse_effects(specs), noise=0.005, seed=1),
                        force=True, disp=True)
    ev = Evaluator(Context(system, data), 3600)
    fitted = {(c.cause, c.location): fit_sensor(ev, c).x[0] for c in _sensor_candidates(ev.ctx, ev.nominal)}
    assert fitted[("sensor_gain", "accel_1_mps2")] == pytest.approx(1.07, abs=0.005)
    assert fitted[("sensor_bias", "accel_2_mps2")] == pytest.approx(0.03, abs=0.002)
    assert fitted[("sensor_delay", "accel_3_mps2")] == pytest.approx(6.0, abs=0.3)


def test_a_tiny_effect_below_the_noise_is_not_claimed(setup):
    system, motion = setup
    data = generate_measured(system, motion, effects=parse_effects(["stiffness_change:story=3,factor=0.999"]),
                             noise=0.02, seed=2)
    d = diagnose(system, data, identify=False)
    assert d.cause == "none" and d.gain["improvement"] == 0.0
    assert d.ranked[0]["score"] > 0 and np.isfinite(d.gain["before"])
