"""Record files (PEER .AT2, two columns, one column, measured-data CSV): samples, units, refusals.

The oracle for every format is a file this test writes itself from samples it chose (or a parse of its
own, with numpy/pandas, of a shipped example), never the reader under test.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pytest

from core.errors import DataError, UsageError
from sim_plant.ground_motion import RECORDS_DIR, GroundMotion, load_record
from sim_plant.record_args import RecordSpec, add_record_arguments, motion_from_args, record_spec
from sim_plant.record_files import read_record_file, unit_from_text

G = 9.80665


def _samples(n: int = 997, seed: int = 3) -> np.ndarray:
    """A plausible motion in g: a decaying 2 Hz burst plus noise, peak about 0.3 g."""
    t = np.arange(n) * 0.01
    rng = np.random.default_rng(seed)
    return np.round(0.3 * np.exp(-0.3 * t) * np.sin(2 * np.pi * 2 * t) + 0.01 * rng.standard_normal(n), 6)


def _write_at2(path: Path, a_g: np.ndarray, dt_s: float, per_row: int = 8, old_header: bool = False) -> Path:
    head = ["PEER NGA STRONG MOTION DATABASE RECORD", "TEST 1/1/00, STATION, 000",
            "ACCELERATION TIME SERIES IN UNITS OF G",
            f"{len(a_g)}    {dt_s:.4f}    NPTS, DT" if old_header else f"NPTS=  {len(a_g)}, DT=   {dt_s:.4f} SEC"]
    rows = ["  ".join(f"{v:.6E}" for v in a_g[i:i + per_row]) for i in range(0, len(a_g), per_row)]
    path.write_text("\n".join(head + rows) + "\n")
    return path


@pytest.mark.parametrize("old_header", [False, True])
def test_peer_at2_reads_the_samples_written(tmp_path: Path, old_header: bool) -> None:
    a_g = _samples()
    raw = read_record_file(_write_at2(tmp_path / "rec.AT2", a_g, 0.01, per_row=7, old_header=old_header))
    assert raw.file_format == "peer-at2" and raw.unit == "g" and raw.dt_s == 0.01
    np.testing.assert_array_equal(raw.values, a_g)
    motion = load_record(str(tmp_path / "rec.AT2"))
    np.testing.assert_allclose(motion.accel_mps2, a_g * G, rtol=0, atol=1e-15)
    assert motion.warnings == () and motion.dt_s == 0.01


def test_two_column_csv_reads_the_samples_written(tmp_path: Path) -> None:
    a_gal = _samples() * 981.0
    t = np.arange(len(a_gal)) * 0.005 + 2.0  # a time column need not start at 0
    np.savetxt(tmp_path / "rec.csv", np.column_stack([t, a_gal]), delimiter=",", header="time_s,accel_gal",
               comments="", fmt="%.10g")
    raw = read_record_file(tmp_path / "rec.csv")
    assert (raw.file_format, raw.unit, raw.unit_source) == ("two-column", "gal", "column name")
    assert raw.dt_s == pytest.approx(0.005, rel=1e-12)
    np.testing.assert_allclose(raw.values, a_gal, rtol=1e-9)


def test_two_column_whitespace_with_a_comment_naming_the_unit(tmp_path: Path) -> None:
    a = _samples() * G
    lines = ["% ground motion, acceleration in m/s^2"] + [f"{k * 0.02:8.3f}   {v: .8f}" for k, v in enumerate(a)]
    (tmp_path / "rec.txt").write_text("\n".join(lines) + "\n")
    raw = read_record_file(tmp_path / "rec.txt")
    assert (raw.unit, raw.unit_source) == ("mps2", "header")
    np.testing.assert_allclose(raw.values, a, atol=5e-9)


def test_one_column_needs_its_step(tmp_path: Path) -> None:
    a = _samples()
    (tmp_path / "one.txt").write_text("# units: g\n" + "\n".join(f"{v:.6f}" for v in a) + "\n")
    with pytest.raises(UsageError, match="--record-dt-s"):
        read_record_file(tmp_path / "one.txt")
    raw = read_record_file(tmp_path / "one.txt", record_dt_s=0.01)
    assert (raw.file_format, raw.unit, raw.dt_s) == ("one-column", "g", 0.01)
    np.testing.assert_array_equal(raw.values, a)


def test_measured_csv_ground_column_matches_the_measured_data_reader() -> None:
    from analysis.measured_data import load_measured_csv

    path = RECORDS_DIR / "example_table_motion.csv"
    data = load_measured_csv(path)
    raw = read_record_file(path)
    assert (raw.file_format, raw.unit) == ("measured-csv", "mps2")
    assert raw.dt_s == pytest.approx(data.dt_s, rel=1e-12)
    np.testing.assert_array_equal(raw.values, data.ground_accel_mps2)


def test_measured_csv_ignores_gaps_in_columns_it_does_not_play(tmp_path: Path) -> None:
    rows = ["time_s,ground_accel_mps2,accel_1_mps2"] + [f"{k * 0.001},{0.5 * np.sin(k / 50)},{'nan' if k == 7 else 0}"
                                                        for k in range(400)]
    (tmp_path / "m.csv").write_text("\n".join(rows) + "\n")
    raw = read_record_file(tmp_path / "m.csv")
    np.testing.assert_allclose(raw.values, 0.5 * np.sin(np.arange(400) / 50), atol=1e-15)


def test_shipped_examples_equal_the_built_in_el_centro() -> None:
    lines = (RECORDS_DIR / "elcentro_1940_ns.dat").read_text().splitlines()
    a_g = np.array([float(v) for ln in lines if not ln.startswith("#") for v in ln.split()])
    import pandas as pd

    csv = pd.read_csv(RECORDS_DIR / "example_elcentro_ns.csv", comment="#")
    one = np.loadtxt(RECORDS_DIR / "example_elcentro_ns_1col.txt", comments="#")
    specs = {"example_elcentro_ns.AT2": ({}, a_g * G), "example_elcentro_ns.csv": ({}, csv["accel_gal"] / 100),
             "example_elcentro_ns_1col.txt": ({"record_dt_s": 0.02}, one)}
    for name, (kw, expected_mps2) in specs.items():
        motion = load_record(str(RECORDS_DIR / name), **kw)
        assert motion.dt_s == pytest.approx(0.02, rel=1e-12) and motion.warnings == (), name
        np.testing.assert_allclose(motion.accel_mps2, expected_mps2, rtol=1e-12, atol=0, err_msg=name)
        np.testing.assert_allclose(motion.accel_mps2, a_g * G, rtol=0, atol=1e-8, err_msg=name)


@pytest.mark.parametrize(("text", "unit"), [
    ("Acc. in cm/sec^2 and dt=0.005 sec.", "gal"), ("ACCELERATION TIME SERIES IN UNITS OF G", "g"),
    ("The units are (g)", "g"), ("accel [m/s^2]", "mps2"), ("time_s accel_mps2", "mps2"), ("a_gal", "gal"),
    ("Recorded in Gilroy, dt 0.01 s", None), ("time_s,accel", None)])
def test_unit_from_header_text(text: str, unit: str | None) -> None:
    assert unit_from_text(text) == unit


def test_missing_unit_is_assumed_g_with_a_warning_naming_it(tmp_path: Path) -> None:
    a = _samples()
    (tmp_path / "bare.txt").write_text("\n".join(f"{k * 0.01:.2f} {v:.6f}" for k, v in enumerate(a)) + "\n")
    motion = load_record(str(tmp_path / "bare.txt"))
    assert len(motion.warnings) == 1 and "assuming g" in motion.warnings[0] and "--record-units" in motion.warnings[0]
    np.testing.assert_allclose(motion.accel_mps2, a * G, atol=1e-12)
    explicit = load_record(str(tmp_path / "bare.txt"), units="g")
    assert explicit.warnings == ()


def test_a_unit_the_peak_makes_implausible_is_refused(tmp_path: Path) -> None:
    a_gal = _samples() * 981.0  # about 300 gal
    (tmp_path / "gal.txt").write_text("\n".join(f"{k * 0.01:.2f} {v:.4f}" for k, v in enumerate(a_gal)) + "\n")
    with pytest.raises(DataError, match=r"unit is wrong.*plausible motion in .*gal"):
        load_record(str(tmp_path / "gal.txt"))  # no header: assumed g -> ~300 g
    with pytest.raises(DataError, match="unit is wrong"):
        load_record(str(tmp_path / "gal.txt"), units="mps2")  # ~30 g
    assert load_record(str(tmp_path / "gal.txt"), units="gal").pga_gal == pytest.approx(np.abs(a_gal).max())
    a_g = _samples()
    (tmp_path / "g.txt").write_text("# units: gal\n" + "\n".join(f"{k * 0.01:.2f} {v:.6f}"
                                                                 for k, v in enumerate(a_g)) + "\n")
    with pytest.raises(DataError, match="outside 1-"):
        load_record(str(tmp_path / "g.txt"))  # values in g labelled gal: 0.3 gal


@pytest.mark.parametrize(("name", "text", "kw", "match"), [
    ("nan.csv", "time_s,accel_g\n0,0.1\n0.01,nan\n0.02,0.1\n", {}, r"line 3: an acceleration is nan"),
    ("empty.csv", "time_s,accel_g\n0,0.1\n0.01,\n0.02,0.1\n", {}, r"line 3"),
    ("jitter.csv", "time_s,accel_g\n0,0.1\n0.01,0.2\n0.025,0.1\n0.03,0\n", {}, "not uniform"),
    ("backwards.csv", "time_s,accel_g\n0,0.1\n0.01,0.2\n0.005,0.1\n", {}, "not increasing"),
    ("dt0.csv", "time_s,accel_g\n0,0.1\n0,0.2\n0,0.1\n", {}, "not increasing"),
    ("zero_dt.txt", "# units: g\n0.1\n0.2\n", {"record_dt_s": 0.0}, "not a positive time step"),
    ("word.txt", "# units: g\n0 0.1\n0.01 abc\n", {}, "'abc' is not a number"),
    ("ragged.txt", "# units: g\n0 0.1\n0.01 0.2 7\n", {}, "every row needs the same columns"),
    ("three.txt", "# units: g\n0 0.1 1\n0.01 0.2 1\n", {}, "3 columns"),
    ("nothing.txt", "# units: g\n", {}, "no rows of numbers"),
    ("noheader.AT2", "0.1 0.2\n0.3 0.4\n0.1 0.2\n0.3 0.4\n0.1 0.2\n", {}, "NPTS="),
    ("short.AT2", "PEER\nx\nUNITS OF G\nNPTS= 5, DT= 0.01 SEC\n0.1 0.2\n", {}, "NPTS=5 but the file has 2"),
    ("dt0.AT2", "PEER\nx\nUNITS OF G\nNPTS= 2, DT= 0.0 SEC\n0.1 0.2\n", {}, "not a positive time step"),
    ("nan.AT2", "PEER\nx\nUNITS OF G\nNPTS= 2, DT= 0.01 SEC\n0.1 NaN\n", {}, "line 5: an acceleration is nan"),
])
def test_bad_files_are_one_line_errors(tmp_path: Path, name: str, text: str, kw: dict, match: str) -> None:
    (tmp_path / name).write_text(text)
    with pytest.raises((DataError, UsageError), match=match) as err:
        load_record(str(tmp_path / name), 0.001, 100.0, **kw)
    assert "\n" not in str(err.value) and name in str(err.value)


def test_names_and_paths_are_told_apart(tmp_path: Path) -> None:
    with pytest.raises(UsageError, match="unknown record 'el_centr'.*record file"):
        load_record("el_centr", 0.001, 100.0)
    with pytest.raises(DataError, match="not a readable file"):
        load_record(str(tmp_path / "missing.AT2"), 0.001, 100.0)
    with pytest.raises(UsageError, match="for record files"):
        load_record("kobe", 0.001, 100.0, units="g")
    with pytest.raises(UsageError, match="needs --pga-gal"):
        load_record("artificial", 0.001)


def test_resampled_with_the_built_ins_first_order_hold_and_scaled_only_when_asked() -> None:
    path = str(RECORDS_DIR / "example_elcentro_ns.AT2")
    native = load_record(path)
    fine = load_record(path, 0.001)
    t_fine = np.arange(len(fine.accel_mps2)) * 0.001
    # linear interpolation between the file's samples: the plant's first-order hold
    np.testing.assert_allclose(fine.accel_mps2, np.interp(t_fine, np.arange(len(native.accel_mps2)) * 0.02,
                                                          native.accel_mps2), atol=1e-15)
    assert fine.pga_gal == pytest.approx(native.pga_gal)  # unscaled: plays as recorded (0.319 g)
    assert native.pga_gal == pytest.approx(0.3188 * G * 100, rel=1e-3)
    assert load_record(path, 0.001, 200.0).pga_gal == pytest.approx(200.0)
    built_in = load_record("el_centro", 0.001, 200.0)
    np.testing.assert_allclose(load_record(path, 0.001, 200.0).accel_mps2, built_in.accel_mps2, rtol=0, atol=1e-12)


def _parse(argv: list[str], default: str = "el_centro") -> argparse.Namespace:
    p = argparse.ArgumentParser()
    add_record_arguments(p, default=default)
    p.add_argument("--seed", type=int, default=2006)
    return p.parse_args(argv)


def test_cli_arguments_round_trip_for_a_child_process(tmp_path: Path) -> None:
    a = _samples()
    (tmp_path / "one.txt").write_text("\n".join(f"{v:.6f}" for v in a) + "\n")
    args = _parse(["--record", str(tmp_path / "one.txt"), "--record-dt-s", "0.01", "--record-units", "g"])
    spec = record_spec(args)
    assert spec == RecordSpec(str(tmp_path / "one.txt"), None, "g", 0.01) and spec.is_file
    child = _parse(spec.argv())  # what `quakeloop run` passes to its plant process
    warned: list[str] = []
    m1, m2 = spec.load(0.001, warned.append), motion_from_args(child, 0.001, warn=warned.append)
    np.testing.assert_array_equal(m1.accel_mps2, m2.accel_mps2)
    assert warned == [] and child.pga_gal == pytest.approx(m1.pga_gal)  # set to the PGA played
    built_in = _parse([])
    assert record_spec(built_in) == RecordSpec("el_centro", 100.0) and record_spec(built_in).describe() == \
        "el_centro at 100 gal"
    assert _parse(record_spec(built_in).argv()).pga_gal == 100.0


def test_truncated_motion_keeps_its_fields() -> None:
    m = GroundMotion("x", 0.01, np.ones(5), "src", ("w",))
    assert m.resampled(0.005).warnings == ("w",) and m.scaled_to(50.0).source == "src"
