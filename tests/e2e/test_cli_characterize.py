"""``quakeloop characterize`` through the installed console script, as a user runs it."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import numpy as np
import pytest

from fis.damper_model import load_fis_damper

ROOT = Path(__file__).resolve().parents[2]
QUAKELOOP = ROOT / ".venv" / "bin" / "quakeloop"
DYKE = ROOT / "analysis" / "data" / "dyke_ranran_50_first12s.csv"


def run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([str(QUAKELOOP), "characterize", *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=300)


def test_truth_model_tests_give_a_table7_json_and_a_loadable_damper(tmp_path: Path) -> None:
    out = tmp_path / "damper_A_fis.json"
    p = run("--damper", "A", "--duration", "12", "--fs", "60", "--epochs", "3", "--out", str(out), "--json",
            "--plots", str(tmp_path / "plots"))
    assert p.returncode == 0, p.stderr
    doc = json.loads(p.stdout)
    assert set(doc["validation"]) == {"E_t", "E_x", "E_v"}
    assert [row["voltage_V"] for row in doc["per_test"]] == pytest.approx([0.0, 0.2, 0.4, 0.6, 0.8, 1.0, 1.2])
    assert all(set(row) >= {"voltage_V", "E_t", "E_x", "E_v"} for row in doc["per_test"])
    assert doc["validation"]["E_t"] == pytest.approx(np.mean([row["E_t"] for row in doc["per_test"]]))
    assert "ANFIS epochs" in p.stderr  # tqdm progress on stderr, not in the JSON
    damper = load_fis_damper(out)
    assert damper.force_N(np.zeros(2), np.zeros(2), np.array([0.0, 1.2]))[0] == 0.0
    assert sorted(f.name for f in (tmp_path / "plots").iterdir()) == [
        "damper_A_predicted_vs_measured.png", "damper_A_surfaces.png", "damper_A_training.png"]


def test_measured_csv_fits_first_seconds_and_validates_on_the_rest(tmp_path: Path) -> None:
    out = tmp_path / "dyke.json"
    p = run("--damper", "dyke", "--data", str(DYKE), "--units", "disp=cm,vel=cm/s,force=N,volt=V",
            "--fit-seconds", "8", "--epochs", "4", "--decimate", "3", "--out", str(out), "--json")
    assert p.returncode == 0, p.stderr
    doc = json.loads(p.stdout)
    (row,) = doc["per_test"]
    assert "8-12 s" in row["test"]
    assert 0.0 < row["E_t"] < 1.0
    assert json.loads(out.read_text())["damper"]["provenance"]["fit_seconds"] == 8.0


def _csv(tmp_path: Path, header: str, rows: list[str]) -> Path:
    path = tmp_path / "bad.csv"
    path.write_text(header + "\n" + "\n".join(rows) + "\n")
    return path


@pytest.mark.parametrize("case", ["missing", "nan", "nonuniform"])
def test_bad_csv_is_a_one_line_error_with_exit_2(tmp_path: Path, case: str) -> None:
    rows = [f"{k * 0.01:.2f},{np.sin(k / 5):.4f},0.5,{np.cos(k / 5):.4f}" for k in range(100)]
    header = "t,disp_mm,volt,force_N"
    if case == "missing":
        header, rows = "t,disp_mm,volt", [r.rsplit(",", 1)[0] for r in rows]
    elif case == "nan":
        rows[40] = rows[40].replace(",0.5,", ",nan,")
    else:
        del rows[50:53]
    p = run("--damper", "X", "--data", str(_csv(tmp_path, header, rows)), "--out", str(tmp_path / "x.json"),
            "--fit-seconds", "0.5", "--no-progress")
    assert p.returncode == 2
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("quakeloop characterize: error:")
    expected = {"missing": "no force column", "nan": "NaN", "nonuniform": "not uniformly sampled"}[case]
    assert expected in lines[0]
    assert not (tmp_path / "x.json").exists()
