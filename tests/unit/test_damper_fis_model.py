"""The FIS damper model in the plant: units, sign, the exact seat, and a simulation against Bouc-Wen."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from analysis.simulation import simulate
from fis.anfis import AnfisModel
from fis.damper_model import load_fis_damper
from runtime.controllers import make_controller
from sim_plant.ground_motion import GroundMotion, load_record
from sim_plant.plant import StatelessDamper, load_system

ROOT = Path(__file__).resolve().parents[2]
DAMPERS = ROOT / "configs" / "dampers"


@pytest.mark.parametrize("name", ["A", "B"])
def test_committed_fis_damper_matches_its_anfis_model(name: str) -> None:
    path = DAMPERS / f"damper_{name}_fis.json"
    damper = load_fis_damper(path)
    slot_view: StatelessDamper = damper  # what the plant calls: .name and .force_N(drift, vel, cmd)
    assert slot_view.name == name
    doc = json.loads(path.read_text())
    assert doc["damper"]["table7"]["validation"]["validation"]["E_t"] < 0.15
    rng = np.random.default_rng(0)
    drift_m = rng.uniform(-0.03, 0.03, 500)
    vel_mps = rng.uniform(-0.3, 0.3, 500)
    cmd_V = rng.uniform(0.0, 1.2, 500)
    X = np.column_stack([drift_m * 1000.0, vel_mps * 100.0, cmd_V])  # mm, cm/s, V
    fis = damper.fis
    model = _anfis_from_fis(fis, doc["damper"]["seat"])
    # force on the floor above = minus the resisting force the FIS was trained on
    np.testing.assert_allclose(damper.force_N(drift_m, vel_mps, cmd_V), -model.evaluate(X), rtol=1e-10, atol=1e-6)
    # extending at speed with the coil on: the damper pulls the floor above back
    assert damper.force_N(np.array([0.0]), np.array([0.2]), np.array([1.2]))[0] < -1000.0


@pytest.mark.parametrize("name", ["A", "B"])
def test_fis_damper_gives_exactly_zero_force_at_rest(name: str) -> None:
    damper = load_fis_damper(DAMPERS / f"damper_{name}_fis.json")
    volts = np.linspace(0.0, 1.2, 13)
    assert np.all(damper.force_N(np.zeros(13), np.zeros(13), volts) == 0.0)
    assert np.all(damper.force_N(np.zeros(13), np.full(13, 0.05), volts) != 0.0)


def test_miso_fis_simulation_tracks_bouc_wen_and_stays_at_rest_without_excitation() -> None:
    fis_sys = load_system("miso_fis")
    assert not fis_sys.dampers[0].is_bouc_wen
    motion = load_record("el_centro", 0.001, 100)
    controller = make_controller("passive-on", 1)
    peak_fis = simulate(fis_sys, controller, motion).peak_drift_m()
    peak_bw = simulate(load_system("miso"), make_controller("passive-on", 1), motion).peak_drift_m()
    np.testing.assert_allclose(peak_fis, peak_bw, rtol=0.25)
    quiet = GroundMotion("quiet", 0.001, np.zeros(2000))  # zero excitation, 2 s
    rest = simulate(fis_sys, make_controller("passive-on", 1), quiet)
    assert np.all(rest.drift_m == 0.0) and np.all(rest.accel_mps2 == 0.0) and np.all(rest.force_N == 0.0)


def _anfis_from_fis(fis, seat: dict) -> AnfisModel:
    """Rebuild the array model from the exported FIS (rules are the full grid, in order)."""
    a = [np.array([mf.params[0] for mf in v.mfs]) for v in fis.inputs]
    b = [np.array([mf.params[1] for mf in v.mfs]) for v in fis.inputs]
    c = [np.array([mf.params[2] for mf in v.mfs]) for v in fis.inputs]
    theta = np.array([mf.params for mf in fis.outputs[0].mfs])
    return AnfisModel.from_dict({"a": a, "b": b, "c": c, "theta": theta,
                                 "input_names": [v.name for v in fis.inputs],
                                 "input_ranges": [v.range for v in fis.inputs], "seat": seat})


def test_matlab_fis_file_is_read_with_the_thesis_units(tmp_path: Path) -> None:
    from fis.compiled import CompiledFIS
    from fis.json_format import load_json
    from fis.matlab_fis import save_fis

    fis = load_json(DAMPERS / "damper_A_fis.json")
    save_fis(fis, tmp_path / "damper_a.fis")
    damper = load_fis_damper(tmp_path / "damper_a.fis")
    assert damper.seat is None  # a .fis file carries no seat metadata: its own rules are the model
    drift_m, vel_mps, cmd_V = np.array([0.01, -0.005]), np.array([0.1, 0.2]), np.array([0.3, 1.1])
    X = np.column_stack([drift_m * 1000.0, vel_mps * 100.0, cmd_V])
    np.testing.assert_allclose(damper.force_N(drift_m, vel_mps, cmd_V), -CompiledFIS(fis).evaluate_batch(X)[:, 0],
                               rtol=1e-12)


def test_mimo_fis_uses_both_fis_dampers_and_rests_without_excitation() -> None:
    system = load_system("mimo_fis")
    assert [(d.name, d.story, d.is_bouc_wen) for d in system.dampers] == [("A", 1, False), ("B", 3, False)]
    rest = simulate(system, make_controller("passive-on", 2), GroundMotion("quiet", 0.001, np.zeros(1000)))
    assert np.all(rest.drift_m == 0.0) and np.all(rest.force_N == 0.0)
