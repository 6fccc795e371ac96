"""Record files through the commands: same J as the built-in record, warnings and one-line errors.

The file is the shipped PEER .AT2 copy of El Centro (the same samples as the built-in ``el_centro``), so a
command given the file must score exactly what it scores given the name.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
RECORDS = ROOT / "sim_plant" / "records"
pytestmark = pytest.mark.timeout(300)


def _quakeloop(*argv: str) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-c", "import sys; from runtime.cli import dispatch; sys.exit(dispatch(sys.argv[1:]))",
           *argv]
    return subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=240)


@pytest.mark.parametrize("extra", [
    ["--record", str(RECORDS / "example_elcentro_ns.AT2")],
    ["--record", str(RECORDS / "example_elcentro_ns.csv")],
    ["--record", str(RECORDS / "example_elcentro_ns_1col.txt"), "--record-dt-s", "0.02"]])
def test_sim_on_a_file_scores_as_the_built_in_record(extra: list[str]) -> None:
    by_name = _quakeloop("sim", "--config", "miso", "--controller", "passive-on", "--record", "el_centro",
                         "--pga-gal", "100", "--json")
    by_file = _quakeloop("sim", "--config", "miso", "--controller", "passive-on", *extra, "--pga-gal", "100", "--json")
    assert by_name.returncode == 0 and by_file.returncode == 0, by_file.stderr
    j_name, j_file = json.loads(by_name.stdout), json.loads(by_file.stdout)
    for key in ("J1", "J2", "J3", "J4"):
        assert j_file[key] == pytest.approx(j_name[key], rel=0, abs=1e-9), key
    assert "warning" not in by_file.stderr


def test_sweep_on_a_file_plays_it_unscaled_and_warns_about_an_assumed_unit(tmp_path: Path) -> None:
    lines = (RECORDS / "example_elcentro_ns_1col.txt").read_text().splitlines()
    values = [float(v) / 9.80665 for v in lines if not v.startswith("#")][:500]  # 10 s, in g, no header
    (tmp_path / "bare.txt").write_text("\n".join(f"{k * 0.02:.2f} {v:.6f}" for k, v in enumerate(values)) + "\n")
    proc = _quakeloop("sweep", "--config", "miso", "--record", str(tmp_path / "bare.txt"), "--json")
    assert proc.returncode == 0, proc.stderr
    assert "warning: record file" in proc.stderr and "assuming g" in proc.stderr
    assert json.loads(proc.stdout)["pga_gal"] == pytest.approx(312.66, rel=1e-3)  # as recorded


@pytest.mark.parametrize(("text", "argv", "match"), [
    ("0 1\n0.01 300\n0.02 100\n", [], "unit is wrong"),
    ("time_s,accel_g\n0,0.1\n0.01,nan\n", [], "line 3"),
    ("time_s,accel_g\n0,0.1\n0.01,0.2\n0.025,0.1\n0.03,0.1\n", [], "not uniform"),
    ("# units: g\n0.1\n0.2\n", [], "--record-dt-s"),
    ("# units: g\n0.1\n0.2\n", ["--record-dt-s", "0"], "not a positive time step"),
])
def test_bad_record_files_are_one_line_errors_with_exit_2(tmp_path: Path, text: str, argv: list[str],
                                                          match: str) -> None:
    (tmp_path / "bad.txt").write_text(text)
    for command in (["sim", "--config", "miso"], ["plant", "--bus", f"virtual:bad-{tmp_path.name}"]):
        proc = _quakeloop(*command, "--record", str(tmp_path / "bad.txt"), *argv)
        assert proc.returncode == 2, (command, proc.stderr)
        lines = proc.stderr.strip().splitlines()
        assert len(lines) == 1 and match in lines[0] and "Traceback" not in proc.stderr, (command, proc.stderr)


def test_plant_loads_a_record_file(tmp_path: Path) -> None:
    proc = _quakeloop("plant", "--bus", f"virtual:pl-{tmp_path.name}", "--record",
                      str(RECORDS / "example_elcentro_ns.AT2"), "--pga-gal", "100", "--wait-start",
                      "--start-timeout-s", "0.5")
    assert "example_elcentro_ns 100 gal, 31181 samples" in proc.stdout, proc.stdout + proc.stderr
