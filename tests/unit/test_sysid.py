"""GA system identification: recover k1..k3 and zeta from noisy synthetic bare-frame data (and the CLI)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from analysis.design.nsga2 import NSGA2CE, compromise_index
from analysis.design.sysid_problem import SysidData, SysidProblem, backward_difference_4, discretize_bare
from analysis.measured_data import MeasuredData, load_measured_csv, write_measured_csv
from analysis.simulation import simulate
from runtime.cli import dispatch
from runtime.controllers import Uncontrolled
from sim_plant.ground_motion import load_record
from sim_plant.plant import load_system

DT_S = 0.005  # a coarser step than the rig's 1 ms keeps the test fast; the method does not depend on it
TRUE_K = (1000.0e3, 1750.2e3, 1998.3e3)
TRUE_ZETA = 0.0525
NOISE = 0.02  # sensor noise, fraction of each channel's RMS


def synthetic_test(seed: int = 3) -> MeasuredData:
    """The bare frame's response to El Centro at 100 gal, with white sensor noise."""
    system = load_system("miso").replace(dt_s=DT_S).without_dampers()
    structure = system.structure.with_changes(story_stiffness_N_per_m=TRUE_K, damping_ratio=TRUE_ZETA)
    system = system.replace(structure=structure)
    r = simulate(system, Uncontrolled(0), load_record("el_centro", DT_S, 100.0))
    rng = np.random.default_rng(seed)

    def noisy(x: np.ndarray) -> np.ndarray:
        return x + NOISE * np.sqrt(np.mean(x**2, axis=0)) * rng.standard_normal(x.shape)

    return MeasuredData(r.t_s, r.ground_accel_mps2, noisy(r.accel_mps2), noisy(r.disp_m), source="synthetic")


@pytest.fixture(scope="module")
def measured_csv(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("sysid") / "bare_el_centro_100gal.csv"
    return write_measured_csv(path, synthetic_test(), ["synthetic bare-frame test for tests/unit/test_sysid.py"])


def test_backward_difference_is_exact_for_quartics() -> None:
    t = np.arange(20) * 0.01
    x = 3 * t**4 - t**3 + 2 * t
    v = backward_difference_4(x[:, None], 0.01)[:, 0]
    np.testing.assert_allclose(v[4:], (12 * t**3 - 3 * t**2 + 2)[4:], rtol=1e-9, atol=1e-9)


def test_objectives_are_smallest_at_the_truth(measured_csv: Path) -> None:
    data = SysidData.from_measured(load_measured_csv(measured_csv))
    problem = SysidProblem(load_system("miso").structure, data)
    truth = np.array([*TRUE_K, TRUE_ZETA])
    off = truth * np.array([1.1, 1.0, 1.0, 1.0])
    F = problem.evaluate(np.vstack([truth, off]))
    assert np.all(F[0] < F[1])
    assert F[0, 0] < 3 * NOISE and F[0, 2] < 3 * NOISE  # only the sensor noise is left


def test_identifies_stiffness_and_damping(measured_csv: Path) -> None:
    data = SysidData.from_measured(load_measured_csv(measured_csv))
    problem = SysidProblem(load_system("miso").structure, data)
    pop = NSGA2CE(problem, pop_size=40, n_gen=40, seed=11).run()
    front = np.flatnonzero(pop.rank == 0)
    x = pop.X[front[compromise_index(pop.F[front], "sum")]]
    np.testing.assert_allclose(x[:3], TRUE_K, rtol=0.03)
    assert x[3] == pytest.approx(TRUE_ZETA, rel=0.10)


def test_identify_cli_prints_json_and_writes_a_structure(measured_csv: Path, tmp_path: Path,
                                                         capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "identified.toml"
    code = dispatch(["identify", str(measured_csv), "--pop", "20", "--gen", "15", "--seed", "2", "--json",
                     "--out", str(out)])
    assert code == 0
    result = json.loads(capsys.readouterr().out)
    assert len(result["story_stiffness_N_per_m"]) == 3 and len(result["objectives"]) == 3
    assert 0.01 <= result["damping_ratio"] <= 0.1
    from sim_plant.structure import load_structure

    identified = load_structure(out)
    np.testing.assert_allclose(identified.story_stiffness_N_per_m, result["story_stiffness_N_per_m"], rtol=1e-5)


def test_identify_cli_reports_bad_input_in_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert dispatch(["identify", str(tmp_path / "missing.csv"), "--json"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("quakeloop identify: error:")


@pytest.mark.parametrize("hold", ["foh", "zoh"])
def test_fast_discretization_matches_the_plant(hold: str) -> None:
    structure = load_system("miso").structure.with_changes(story_stiffness_N_per_m=(1.4e6, 2.2e6, 2.9e6),
                                                           damping_ratio=0.03)
    for dt in (0.001, 0.005, 0.02):
        dm = structure.discretize(dt, (), hold)
        Ad, Bg0, Bg1, Ca = discretize_bare(structure, dt, hold)
        for ours, theirs in ((Ad, dm.Ad), (Bg0, dm.Bg0), (Bg1, dm.Bg1), (Ca, dm.Ca)):
            np.testing.assert_allclose(ours, theirs, rtol=1e-10, atol=1e-13)
