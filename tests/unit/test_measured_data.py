"""The measured-data CSV contract: round trip, and the errors and warnings a lab's mistakes get."""

from __future__ import annotations

import numpy as np
import pytest

from analysis.measured_data import MeasuredData, load_measured_csv, write_measured_csv
from core.errors import DataError


def _data(n: int = 2000, dt: float = 0.002, with_optional: bool = True) -> MeasuredData:
    t = np.arange(n) * dt
    ag = 0.8 * np.sin(2 * np.pi * 1.1 * t)
    acc = np.column_stack([(1.0 + 0.3 * j) * np.sin(2 * np.pi * 1.1 * t + 0.2 * j) for j in range(3)])
    disp = acc / (2 * np.pi * 1.1) ** 2 if with_optional else None
    force = {"A": 3000 * np.cos(2 * np.pi * 1.1 * t)} if with_optional else {}
    cmd = {"A": np.where(t > 1.0, 1.2, 0.0)} if with_optional else {}
    return MeasuredData(t, ag, acc, disp, force, cmd)


def _write_rows(path, header: list[str], table: np.ndarray, comments: tuple[str, ...] = ()) -> None:
    lines = [f"# {c}" for c in comments] + [",".join(header)]
    lines += [",".join("" if np.isnan(v) else f"{v:.9g}" for v in row) for row in table]
    path.write_text("\n".join(lines) + "\n")


def test_round_trip_keeps_every_column_and_the_comments(tmp_path):
    data = _data()
    path = write_measured_csv(tmp_path / "run.csv", data, comments=["rig NCREE", "controller passive"])
    back = load_measured_csv(path)
    assert back.comments == ["rig NCREE", "controller passive"]
    assert back.warnings == []
    assert set(back.columns()) == set(data.columns())
    for name, values in data.columns().items():
        np.testing.assert_allclose(back.column(name), values, rtol=1e-8, atol=1e-12)
    assert back.dt_s == pytest.approx(0.002)


def test_only_the_required_columns_is_enough(tmp_path):
    back = load_measured_csv(write_measured_csv(tmp_path / "r.csv", _data(with_optional=False)))
    assert back.disp_m is None and back.force_N == {} and back.cmd_V == {}


def test_missing_required_column_names_it(tmp_path):
    cols = _data().columns()
    del cols["accel_2_mps2"]
    _write_rows(tmp_path / "r.csv", list(cols), np.column_stack(list(cols.values())))
    with pytest.raises(DataError, match="accel_2_mps2"):
        load_measured_csv(tmp_path / "r.csv")


def test_time_going_backwards_is_an_error(tmp_path):
    cols = _data().columns()
    cols["time_s"] = cols["time_s"].copy()
    cols["time_s"][100] = cols["time_s"][98]
    _write_rows(tmp_path / "r.csv", list(cols), np.column_stack(list(cols.values())))
    with pytest.raises(DataError, match="time_s is not increasing"):
        load_measured_csv(tmp_path / "r.csv")


def test_non_uniform_step_is_an_error(tmp_path):
    cols = _data().columns()
    cols["time_s"] = cols["time_s"] + np.where(np.arange(len(cols["time_s"])) > 500, 0.001, 0.0)
    _write_rows(tmp_path / "r.csv", list(cols), np.column_stack(list(cols.values())))
    with pytest.raises(DataError, match="not uniform"):
        load_measured_csv(tmp_path / "r.csv")


def test_jittery_time_is_resampled_only_when_asked(tmp_path):
    cols = _data().columns()
    rng = np.random.default_rng(1)
    cols["time_s"] = cols["time_s"] + rng.uniform(-0.2, 0.2, len(cols["time_s"])) * 0.002  # a logger's clock
    cols["ground_accel_mps2"] = 0.8 * np.sin(2 * np.pi * 1.1 * cols["time_s"])  # sampled at those times
    _write_rows(tmp_path / "r.csv", list(cols), np.column_stack(list(cols.values())))
    with pytest.raises(DataError, match="not uniform .*--resample"):
        load_measured_csv(tmp_path / "r.csv")
    back = load_measured_csv(tmp_path / "r.csv", resample=True)
    assert np.ptp(np.diff(back.time_s)) < 1e-9 and any("resampled" in w for w in back.warnings)
    np.testing.assert_allclose(back.ground_accel_mps2, 0.8 * np.sin(2 * np.pi * 1.1 * back.time_s), atol=1e-4)


def test_a_gap_in_time_is_refused_even_when_resampling(tmp_path):
    cols = _data().columns()
    cols["time_s"] = cols["time_s"] + np.where(np.arange(len(cols["time_s"])) > 500, 0.01, 0.0)
    _write_rows(tmp_path / "r.csv", list(cols), np.column_stack(list(cols.values())))
    with pytest.raises(DataError, match="time_s is a gap"):
        load_measured_csv(tmp_path / "r.csv", resample=True)


def test_short_nan_gap_is_interpolated_with_a_warning_naming_the_column(tmp_path):
    cols = _data().columns()
    cols["accel_3_mps2"] = cols["accel_3_mps2"].copy()
    truth = cols["accel_3_mps2"][300:303].copy()
    cols["accel_3_mps2"][300:303] = np.nan
    _write_rows(tmp_path / "r.csv", list(cols), np.column_stack(list(cols.values())))
    back = load_measured_csv(tmp_path / "r.csv")
    assert any("accel_3_mps2" in w and "interpolated" in w for w in back.warnings)
    np.testing.assert_allclose(back.column("accel_3_mps2")[300:303], truth, atol=1e-3)


def test_long_nan_stretch_in_a_required_column_is_an_error(tmp_path):
    cols = _data().columns()
    cols["ground_accel_mps2"] = cols["ground_accel_mps2"].copy()
    cols["ground_accel_mps2"][300:400] = np.nan
    _write_rows(tmp_path / "r.csv", list(cols), np.column_stack(list(cols.values())))
    with pytest.raises(DataError, match="ground_accel_mps2 has a NaN stretch of 100"):
        load_measured_csv(tmp_path / "r.csv")


def test_long_nan_stretch_in_an_optional_column_drops_it_with_a_warning(tmp_path):
    cols = _data().columns()
    cols["damper_A_force_N"] = cols["damper_A_force_N"].copy()
    cols["damper_A_force_N"][300:400] = np.nan
    _write_rows(tmp_path / "r.csv", list(cols), np.column_stack(list(cols.values())))
    back = load_measured_csv(tmp_path / "r.csv")
    assert "A" not in back.force_N and "A" in back.cmd_V
    assert any("damper_A_force_N" in w and "dropped" in w for w in back.warnings)


def test_accelerations_in_g_are_an_error(tmp_path):
    data = _data(with_optional=False)
    g = MeasuredData(data.time_s, data.ground_accel_mps2 / 9.81, data.accel_mps2 / 9.81)
    with pytest.raises(DataError, match=r"look like g; multiply by 9\.80665"):
        load_measured_csv(write_measured_csv(tmp_path / "r.csv", g))


def test_one_floor_in_g_is_an_error_naming_it(tmp_path):
    data = _data(with_optional=False)
    acc = data.accel_mps2.copy()
    acc[:, 1] /= 9.81
    with pytest.raises(DataError, match="accel_2_mps2 .* looks like g"):
        load_measured_csv(write_measured_csv(tmp_path / "r.csv", MeasuredData(data.time_s, data.ground_accel_mps2,
                                                                                acc)))


@pytest.mark.parametrize(("scale", "unit"), [(1e3, "ms"), (1e6, "us"), (1e9, "ns")])
def test_time_not_in_seconds_is_refused_naming_the_unit(tmp_path, scale, unit):
    data = _data(n=20, with_optional=False)
    cols = data.columns()
    cols["time_s"] = cols["time_s"] * scale
    _write_rows(tmp_path / "r.csv", list(cols), np.column_stack(list(cols.values())))
    with pytest.raises(DataError, match=f"time_s .* looks like {unit}"):
        load_measured_csv(tmp_path / "r.csv")


def test_a_byte_order_mark_before_time_s_is_read(tmp_path):
    path = write_measured_csv(tmp_path / "r.csv", _data(with_optional=False), comments=[])
    path.write_bytes(b"\xef\xbb\xbf" + path.read_bytes())
    assert load_measured_csv(path).n_samples == 2000


def test_python_digit_separators_are_not_numbers(tmp_path):
    cols = _data(with_optional=False).columns()
    lines = [",".join(cols)] + [",".join(f"{v:.9g}" for v in row) for row in np.column_stack(list(cols.values()))]
    lines[5] = lines[5].split(",", 1)[0] + ",1_0," + lines[5].split(",", 2)[2]
    (tmp_path / "r.csv").write_text("\n".join(lines) + "\n")
    with pytest.raises(DataError, match="row 6, column ground_accel_mps2: '1_0' is not a number"):
        load_measured_csv(tmp_path / "r.csv")


def test_a_directory_is_a_one_line_error(tmp_path):
    with pytest.raises(DataError, match="is a directory"):
        load_measured_csv(tmp_path)


def test_accelerations_in_gal_are_an_error(tmp_path):
    data = _data(with_optional=False)
    gal = MeasuredData(data.time_s, data.ground_accel_mps2 * 100, data.accel_mps2 * 100)
    with pytest.raises(DataError, match="gal"):
        load_measured_csv(write_measured_csv(tmp_path / "r.csv", gal))


def test_displacement_in_mm_is_an_error(tmp_path):
    data = _data()
    mm = MeasuredData(data.time_s, data.ground_accel_mps2, data.accel_mps2, data.disp_m * 1000, data.force_N,
                      data.cmd_V)
    with pytest.raises(DataError, match="disp_1_m"):
        load_measured_csv(write_measured_csv(tmp_path / "r.csv", mm))


def test_trailing_commas_and_quoted_header_are_accepted(tmp_path):
    cols = _data(with_optional=False).columns()
    table = np.column_stack(list(cols.values()))
    lines = [",".join(f'"{c}"' for c in cols) + ","] + [",".join(f"{v:.9g}" for v in row) + "," for row in table]
    (tmp_path / "r.csv").write_text("\n".join(lines) + "\n")
    assert load_measured_csv(tmp_path / "r.csv").n_samples == len(table)
