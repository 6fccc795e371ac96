"""``quakeloop tune`` end to end on a tiny run: FIS JSON written and loadable, plots, JSON summary, errors."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from runtime.cli import dispatch


def test_tiny_tune_writes_a_controller_that_behaves_like_its_chromosome(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "designed.fis.json"
    code = dispatch(["tune", "--config", "miso", "--pop", "4", "--gen", "2", "--seed", "1", "--duration-s", "2",
                     "--out", str(out), "--plots", str(tmp_path), "--no-validate", "--json"])
    assert code == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["pop"] == 4 and summary["gen"] == 2 and summary["pareto_size"] >= 1
    J_ga = summary["chosen"]["J_ga"]
    assert set(J_ga) == {"J1", "J2", "J3", "J4"} and all(np.isfinite(list(J_ga.values())))
    assert Path(summary["plots"][0]).stat().st_size > 0

    from fis.controller import FISController
    from fis.json_format import load_json

    fis = load_json(out)
    assert (fis.n_inputs, fis.n_outputs, fis.n_rules) == (3, 1, 10)
    assert fis.inputs[0].range == (-1.0, 1.0) and fis.outputs[0].range == (0.0, 1.2)
    assert all(mf.type == "gaussmf" and 0 < mf.params[0] <= 0.4 for v in fis.inputs + fis.outputs for mf in v.mfs)

    # the exported file, run by the deployed evaluator on the training motion, gives the GA's J's
    from analysis.design.tuning import validate
    from sim_plant.ground_motion import GroundMotion, load_record
    from sim_plant.plant import load_system

    system = load_system("miso")
    full = load_record("artificial", system.dt_s, 100.0)
    train = GroundMotion(full.name, full.dt_s, full.accel_mps2[:2001].copy(), full.source)
    J = validate(system, FISController.from_file(out, 1), train)["controller"]
    for name, value in J_ga.items():
        assert J[name] == pytest.approx(value, abs=5e-3)


def test_tune_rejects_an_odd_population_in_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert dispatch(["tune", "--pop", "5", "--gen", "1", "--out", str(tmp_path / "x.fis.json")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("quakeloop tune: error:") and "--pop 5" in err[0]


def test_tiny_tune_of_a_switching_sugeno_on_observer_inputs(tmp_path: Path,
                                                           capsys: pytest.CaptureFixture[str]) -> None:
    """--inputs/--output/--switch: the file carries the sources, constants and thresholds, its universes come
    from the passive-on training response, and the product's controller reproduces the GA's J's."""
    out = tmp_path / "switching.fis.json"
    code = dispatch(["tune", "--config", "mimo", "--pop", "4", "--gen", "1", "--seed", "2", "--duration-s", "2",
                     "--inputs", "drift_vel:1,force:B,accel:3", "--output", "sugeno", "--switch",
                     "--out", str(out), "--no-validate", "--json", "--engine", "serial"])
    assert code == 0
    J_ga = json.loads(capsys.readouterr().out)["chosen"]["J_ga"]

    from analysis.design.tuning import passive_on_peaks, validate
    from control.registry import build_controller
    from fis.json_format import load_json
    from sim_plant.ground_motion import GroundMotion, load_record
    from sim_plant.plant import load_system

    fis = load_json(out)
    assert fis.type == "sugeno" and [v.source for v in fis.inputs] == ["drift_vel:1", "force:B", "accel:3"]
    assert [v.name for v in fis.inputs] == ["drift_vel_1_mps", "force_B_N", "accel_3_mps2"]
    assert all(mf.type == "constant" for v in fis.outputs for mf in v.mfs)
    assert all(0.0 < v.switch_threshold_V < 1.2 for v in fis.outputs)
    system = load_system("mimo")
    full = load_record("artificial", system.dt_s, 100.0)
    train = GroundMotion(full.name, full.dt_s, full.accel_mps2[:2001].copy(), full.source)
    peaks = passive_on_peaks(system, [train])
    assert fis.inputs[0].range == pytest.approx((-peaks["drift_vel:1"], peaks["drift_vel:1"]))
    assert fis.inputs[1].range == pytest.approx((-peaks["force:B"], peaks["force:B"]))
    assert fis.inputs[2].range == (-1.0, 1.0)  # the thesis objective keeps its +-1 m/s^2 accelerations
    J = validate(system, build_controller(str(out), system), train)["controller"]
    for name, value in J_ga.items():
        assert J[name] == pytest.approx(value, rel=1e-3)


@pytest.mark.parametrize(("args", "message"), [
    (["--inputs", "drift_vel:1,force:B"], "--inputs: 'force:B': miso has no damper 'B'"),
    (["--inputs", "speed:1"], "--inputs: 'speed:1': use accel:N"),
    (["--inputs", "drift:1,drift:1"], "listed twice"),
    (["--inputs", ","], "--inputs is empty"),
    (["--output", "tsk"], "--output"),
])
def test_tune_form_options_are_checked_in_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                   args: list[str], message: str) -> None:
    assert dispatch(["tune", "--pop", "4", "--gen", "1", "--out", str(tmp_path / "x.fis.json"), *args]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0], err
