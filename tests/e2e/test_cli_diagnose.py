"""``quakeloop diagnose`` end to end: CSV in, JSON / report out, one-line errors with exit code 2."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from analysis.diagnose.damper_test import default_damper_test_path
from analysis.measured_data import write_measured_csv
from analysis.synthetic_measured import generate_measured
from runtime.cli import dispatch
from sim_plant.effects import parse_effects
from sim_plant.ground_motion import GroundMotion, load_record
from sim_plant.plant import load_system


@pytest.fixture(scope="module")
def csv_with_effect(tmp_path_factory) -> Path:
    m = load_record("el_centro", 0.001, 100)
    motion = GroundMotion(m.name, 0.001, m.accel_mps2[:8000], m.source)
    effects = parse_effects(["stiffness_change:story=2,factor=0.85"])
    data = generate_measured(load_system("miso"), motion, effects=effects, noise=0.01, seed=3)
    return write_measured_csv(tmp_path_factory.mktemp("diag") / "run.csv", data)


def test_json_names_the_cause_and_the_report_is_written(csv_with_effect, tmp_path, capsys):
    code = dispatch(["diagnose", str(csv_with_effect), "--config", "miso", "--json", "--report", str(tmp_path)])
    assert code == 0
    out = json.loads(capsys.readouterr().out)
    assert {"cause", "location", "frequency_hz", "parameters", "evidence", "ranked", "gain"} <= set(out)
    assert out["cause"] == "stiffness_change" and out["location"] == "story 2"
    assert out["parameters"]["factor"] == pytest.approx(0.85, abs=0.01)
    assert out["gain"]["metric"] == "nrmse" and out["gain"]["after"] < out["gain"]["before"]
    assert out["gain"]["improvement"] == pytest.approx(1 - out["gain"]["after"] / out["gain"]["before"], abs=1e-3)
    assert out["ranked"][0]["cause"] == "stiffness_change"
    for name in ("index.html", "time_histories.png", "spectra.png", "transfer.png", "residuals.png",
                 "extended_system.toml", "diagnosis.json"):
        assert (tmp_path / name).stat().st_size > 0, name
    assert "stiffness_change:story=2" in (tmp_path / "extended_system.toml").read_text()


def test_extended_config_is_loadable_and_closes_the_gap(tmp_path, csv_with_effect, capsys):
    from analysis.diagnose import diagnose
    from analysis.measured_data import load_measured_csv
    from sim_plant.effects import load_extended_system

    assert dispatch(["diagnose", str(csv_with_effect), "--config", "miso", "--report", str(tmp_path)]) == 0
    capsys.readouterr()
    system, effects = load_extended_system(tmp_path / "extended_system.toml")
    truth_model = effects.apply_to_system(system)
    again = diagnose(truth_model, load_measured_csv(csv_with_effect))
    assert again.cause == "none"


def test_missing_column_is_a_one_line_error(tmp_path, capsys):
    bad = tmp_path / "bad.csv"
    bad.write_text("time_s,ground_accel_mps2,accel_1_mps2,accel_2_mps2\n" +
                   "\n".join(f"{k * 0.01},0,0,0" for k in range(100)) + "\n")
    assert dispatch(["diagnose", str(bad), "--config", "miso"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "accel_3_mps2" in err


def test_unknown_config_is_a_one_line_error(csv_with_effect, capsys):
    assert dispatch(["diagnose", str(csv_with_effect), "--config", "nope"]) == 2
    assert "unknown config" in capsys.readouterr().err


def test_damper_test_on_a_slice_of_the_real_test(tmp_path, capsys):
    src = default_damper_test_path()
    if not src.exists():
        pytest.skip(f"{src} not present")
    lines = src.read_text().splitlines()
    (tmp_path / "slice.csv").write_text("\n".join(lines[:6001]) + "\n")  # header + 2 s at 3004.8 Hz
    assert dispatch(["diagnose", "--damper-test", str(tmp_path / "slice.csv"), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["cause"] in ("actuator_lag", "actuator_delay", "none")
    assert {r["cause"] for r in out["ranked"]} == {"none", "actuator_lag", "actuator_delay"}
    assert np.isfinite(out["gain"]["before"])


def test_json_has_the_damper_verdict_and_the_split(csv_with_effect, capsys):
    assert dispatch(["diagnose", str(csv_with_effect), "--config", "miso", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["judging"].startswith("structure and damper judged apart")
    assert out["damper"]["cause"] == "none" and {"cause", "parameters", "gain"} <= set(out["damper"])
    assert out["comparison"]["split"]["scheme"] == "interleaved blocks"
    assert 0.3 < out["comparison"]["split"]["heldout_ground_energy_share"] < 0.7
    assert [f["cause"] for f in out["findings"]] == ["stiffness_change"]


def _write(tmp_path: Path, cols: dict[str, np.ndarray]) -> Path:
    from analysis.measured_data import from_columns

    return write_measured_csv(tmp_path / "data.csv", from_columns(cols))


def _columns(csv: Path) -> dict[str, np.ndarray]:
    from analysis.measured_data import load_measured_csv

    return load_measured_csv(csv).columns()


@pytest.mark.parametrize("problem, words", [("short", "at least"), ("still", "no excitation"),
                                            ("floor_in_g", "looks like g")])
def test_data_that_cannot_be_judged_is_a_one_line_error(csv_with_effect, tmp_path, capsys, problem, words):
    cols = {k: v.copy() for k, v in _columns(csv_with_effect).items()}
    if problem == "short":
        cols = {k: v[:1500] for k, v in cols.items()}
    elif problem == "still":
        cols["ground_accel_mps2"][:] = 0.0
    else:
        cols["accel_2_mps2"] /= 9.80665
    path = _write(tmp_path, cols)
    capsys.readouterr()
    assert dispatch(["diagnose", str(path), "--config", "miso"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and words in err, err
