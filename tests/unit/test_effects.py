"""Effects for the software plant: parsing, the structure/damper changes, the per-tick hooks, batch data."""

from __future__ import annotations

import numpy as np
import pytest

from analysis.simulation import simulate
from analysis.synthetic_measured import generate_measured
from core.errors import UsageError
from runtime.controllers import Replay
from sim_plant.effects import (
    AugmentedBuilding,
    load_extended_system,
    parse_effects,
    random_command_trace,
)
from sim_plant.ground_motion import GroundMotion, load_record
from sim_plant.plant import load_system


@pytest.fixture(scope="module")
def miso():
    return load_system("miso")


@pytest.fixture(scope="module")
def motion():
    m = load_record("el_centro", 0.001, 100)
    return GroundMotion(m.name, m.dt_s, m.accel_mps2[:3000], m.source)


def test_parse_specs_and_defaults():
    es = parse_effects(["stiffness_change:story=2,factor=0.85", "sensor_delay:column=accel_3_mps2,ms=5",
                        "unmodeled_mode:floor=1,hz=12"])
    assert es.kinds == ("stiffness_change", "sensor_delay", "unmodeled_mode")
    assert es.effects[0].params == {"story": 2, "factor": 0.85}
    assert es.effects[2].params["mass_ratio"] == 0.03


@pytest.mark.parametrize("spec, fragment", [("stiffnes_change:story=2", "unknown kind"),
                                            ("stiffness_change:story=2,factr=0.8", "unknown key 'factr'"),
                                            ("stiffness_change:story=2", "missing key"),
                                            ("sensor_gain:column=accel_1_mps2,factor=abc", "must be a number")])
def test_bad_specs_say_what_is_wrong(spec, fragment):
    with pytest.raises(UsageError, match=fragment):
        parse_effects([spec])


def test_bad_target_column_is_refused(miso):
    with pytest.raises(UsageError, match="column must be one of"):
        parse_effects(["sensor_gain:column=accel_9_mps2,factor=1.1"]).apply_to_system(miso)


def test_structure_and_damper_changes_reach_the_system(miso):
    truth = parse_effects(["stiffness_change:story=2,factor=0.8", "mass_change:floor=3,factor=1.1",
                           "damper_model:damper=A,param=alpha_a,factor=1.5"]).apply_to_system(miso)
    assert truth.structure.story_stiffness_N_per_m[1] == pytest.approx(0.8 * miso.structure.story_stiffness_N_per_m[1])
    assert truth.structure.masses_kg[2] == pytest.approx(1.1 * miso.structure.masses_kg[2])
    assert truth.dampers[0].model.alpha_a == pytest.approx(1.5 * miso.dampers[0].model.alpha_a)


def test_unmodeled_mode_adds_a_dof_at_its_frequency_and_leaves_the_frame_alone(miso):
    truth = parse_effects(["unmodeled_mode:floor=1,hz=15,mass_ratio=0.001,zeta=0.02"]).apply_to_system(miso)
    assert isinstance(truth.structure, AugmentedBuilding)
    assert truth.structure.n_floors == 4
    w, _ = truth.structure.undamped_modes()
    w0, _ = miso.structure.undamped_modes()
    np.testing.assert_allclose(w[:3], w0, rtol=2e-3)  # a light oscillator barely moves the frame's modes
    assert w[3] / (2 * np.pi) == pytest.approx(15.0, rel=0.01)


def test_sensor_hooks_gain_bias_delay(miso):
    es = parse_effects(["sensor_gain:column=accel_1_mps2,factor=2", "sensor_bias:column=accel_2_mps2,value=0.5",
                        "sensor_delay:column=accel_3_mps2,ms=3"])
    es.apply_to_system(miso)
    outs = [es.sensors(np.array([1.0, 1.0, float(k)]), k) for k in range(6)]
    assert outs[0][0] == 2.0 and outs[0][1] == 1.5
    assert [o[2] for o in outs] == [0.0, 0.0, 0.0, 0.0, 1.0, 2.0]  # 3 ticks late (first value held)


def test_command_hooks_delay_and_lag(miso):
    es = parse_effects(["actuator_delay:ms=2"])
    es.apply_to_system(miso)
    assert [float(es.commands(np.array([1.0]), k)[0]) for k in range(4)] == [0.0, 0.0, 1.0, 1.0]
    lag = parse_effects(["actuator_lag:ms=10"])
    lag.apply_to_system(miso)
    y = [float(lag.commands(np.array([1.0]), k)[0]) for k in range(10)]
    assert y[-1] == pytest.approx(1 - np.exp(-10 * 0.001 / 0.01))


def test_generate_measured_without_effects_is_the_offline_simulation(miso, motion):
    cmd = random_command_trace(3000, 1, 0.001, seed=4)
    data = generate_measured(miso, motion, Replay(cmd), noise=0.0, seed=0)
    resp = simulate(miso, Replay(cmd), motion)
    np.testing.assert_allclose(data.accel_mps2, resp.accel_mps2, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(data.force_N["A"], resp.force_N[:, 0], rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(data.cmd_V["A"], cmd[:, 0])


def test_generate_measured_noise_and_column_choice(miso, motion):
    data = generate_measured(miso, motion, noise=0.02, seed=1, with_disp=False, with_force=False)
    clean = generate_measured(miso, motion, noise=0.0, seed=1, with_disp=False, with_force=False)
    assert data.disp_m is None and data.force_N == {} and "A" in data.cmd_V
    ratio = np.std(data.accel_mps2 - clean.accel_mps2, axis=0) / np.sqrt(np.mean(clean.accel_mps2**2, axis=0))
    np.testing.assert_allclose(ratio, 0.02, rtol=0.1)


def test_extended_system_config_round_trip(tmp_path, miso):
    path = tmp_path / "ext.toml"
    path.write_text('base = "miso"\n[effects]\nspecs = ["stiffness_change:story=1,factor=0.9"]\n')
    system, effects = load_extended_system(path)
    truth = effects.apply_to_system(system)
    assert truth.structure.story_stiffness_N_per_m[0] == pytest.approx(0.9 * miso.structure.story_stiffness_N_per_m[0])
