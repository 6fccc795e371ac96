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
