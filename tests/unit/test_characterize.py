"""Damper characterization: test signals, eq. 9, error metrics, CSV loading, and a short RD1/RD2 fit."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from analysis import characterize as ch
from analysis.damper_data import load_damper_csv, velocity_backward_4th
from core.errors import DataError
from sim_plant.mr_damper import load_bouc_wen

ROOT = Path(__file__).resolve().parents[2]
DYKE = ROOT / "analysis" / "data" / "dyke_ranran_50_first12s.csv"


def test_backward_difference_is_exact_for_quartics() -> None:
    dt = 0.01
    t = np.arange(200) * dt
    x = 3.0 - 2.0 * t + 0.5 * t**2 - 1.5 * t**3 + 0.25 * t**4
    v_true = -2.0 + t - 4.5 * t**2 + t**3
    v = velocity_backward_4th(x, dt)
    np.testing.assert_allclose(v[4:], v_true[4:], rtol=0, atol=1e-9)


def test_random_displacement_stays_in_the_thesis_ranges_and_starts_at_rest() -> None:
    t = np.arange(0, ch.RD1.duration_s, 0.002)
    for motion in (ch.RD1, ch.RD2):
        x_mm, v_cms = motion.sample(t)
        assert np.max(np.abs(x_mm)) <= 35.0 + 1e-9
        assert np.max(np.abs(v_cms)) <= 30.0 + 1e-9
        assert np.max(np.abs(v_cms)) > 15.0  # it does exercise the velocity range
        assert abs(x_mm[0]) < 1e-12 and abs(v_cms[0]) < 1e-12
    x1, _ = ch.RD1.sample(t)
    x2, _ = ch.RD2.sample(t)
    assert np.array_equal(x1, ch.RD1.sample(t)[0])  # seeded
    assert abs(np.corrcoef(x1, x2)[0, 1]) < 0.3  # RD2 is a different history


def test_error_metrics_definitions() -> None:
    dt = 0.005
    t = np.arange(0, 10, dt)
    force = 1000.0 * np.sin(2 * np.pi * t)
    vel = np.cos(2 * np.pi * t)
    perfect = ch.error_metrics(force, force, vel, dt)
    assert perfect == {"E_t": 0.0, "E_x": 0.0, "E_v": 0.0}
    mean_only = ch.error_metrics(force, np.full_like(force, force.mean()), vel, dt)
    assert mean_only["E_t"] == pytest.approx(1.0, rel=1e-9)  # predicting the mean: eps_t = sigma_F
    offset = ch.error_metrics(force, force + 100.0, vel, dt)  # uniform error: all three agree
    assert offset["E_t"] == pytest.approx(100.0 / np.std(force), rel=1e-3)
    assert offset["E_x"] == pytest.approx(offset["E_t"], rel=1e-2)
    assert offset["E_v"] == pytest.approx(offset["E_t"], rel=1e-2)


def test_short_characterization_of_damper_b_meets_the_table7_bar() -> None:
    params = load_bouc_wen(ROOT / "configs" / "dampers" / "damper_B.toml")
    rd1 = dataclasses.replace(ch.RD1, duration_s=20.0)
    rd2 = dataclasses.replace(ch.RD2, duration_s=20.0)
    train = ch.run_test_suite(params, rd1, "RD1", fs_hz=100.0)
    val = ch.run_test_suite(params, rd2, "RD2", fs_hz=100.0)
    assert len(train) == len(val) == 7
    forces = [np.max(np.abs(t.force_N)) for t in train]
    assert forces[-1] > 2.0 * forces[0]  # passive-on resists far more than passive-off
    X, _ = ch.stack(train, trim_mm=25.0)
    assert np.max(np.abs(X[:, 0])) <= 25.0
    fit = ch.fit_damper(train, val, ch.FitOptions(epochs=25, step_size=0.3))
    result = ch.validate(fit.model, val)
    assert [round(p["voltage_V"], 1) for p in result["per_test"]] == list(ch.VOLTAGES_V)
    assert result["validation"]["E_t"] < 0.15
    assert fit.history.check_rmse[fit.history.best_epoch] < fit.history.check_rmse[0]


def test_dyke_csv_columns_units_and_velocity() -> None:
    test = load_damper_csv(DYKE, units="disp=cm,vel=cm/s,force=N")
    assert 1.0 / test.dt_s == pytest.approx(3004.8, rel=1e-4)
    assert np.max(np.abs(test.disp_mm)) == pytest.approx(6.67, rel=0.01)  # D is in cm, the model wants mm
    assert 0.0 <= np.median(test.cmd_V) <= 2.3  # 'Y' is the voltage, not 'V'
    lab = load_damper_csv(DYKE, units="disp=cm,vel=cm/s,force=N", velocity="column")
    assert np.corrcoef(test.vel_cms, lab.vel_cms)[0, 1] > 0.95  # eq. 9 agrees with the lab's velocity


def _write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "test.csv"
    path.write_text(text)
    return path


def _rows(n: int = 50, dt: float = 0.01) -> list[str]:
    return [f"{k * dt:.4f},{np.sin(k / 5):.5f},{0.5:.3f},{100 * np.cos(k / 5):.3f}" for k in range(n)]


def test_csv_errors_name_the_fault(tmp_path: Path) -> None:
    ok = "t,disp_mm,volt,force_N\n" + "\n".join(_rows())
    assert load_damper_csv(_write(tmp_path, ok)).n == 50
    with pytest.raises(DataError, match="no force column"):
        load_damper_csv(_write(tmp_path, "t,disp_mm,volt\n" + "\n".join(r.rsplit(",", 1)[0] for r in _rows())))
    rows = _rows()
    rows[10] = rows[10].replace("0.500", "nan")
    with pytest.raises(DataError, match="row 12, column 'volt'"):
        load_damper_csv(_write(tmp_path, "t,disp_mm,volt,force_N\n" + "\n".join(rows)))
    rows = _rows()
    del rows[20]
    with pytest.raises(DataError, match="not uniformly sampled"):
        load_damper_csv(_write(tmp_path, "t,disp_mm,volt,force_N\n" + "\n".join(rows)))
    with pytest.raises(DataError, match="unit of the disp column"):
        load_damper_csv(_write(tmp_path, "t,disp,volt,force_N\n" + "\n".join(_rows())))
    with pytest.raises(DataError, match="'V' is ambiguous"):
        load_damper_csv(_write(tmp_path, "t,disp_mm,V,force_N\n" + "\n".join(_rows())))
    assert load_damper_csv(_write(tmp_path, "t,disp_mm,V,force_N\n" + "\n".join(_rows())), columns="volt=V").n == 50
    with pytest.raises(DataError, match="that is a velocity"):
        load_damper_csv(DYKE, columns="volt=V", units="disp=cm,force=N")
