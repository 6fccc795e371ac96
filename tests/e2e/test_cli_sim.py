"""The model / sim / sweep commands through the installed console script, as a user runs them."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
QUAKELOOP = ROOT / ".venv" / "bin" / "quakeloop"


def run(*args: str, cwd: Path = ROOT) -> subprocess.CompletedProcess:
    return subprocess.run([str(QUAKELOOP), *args], cwd=cwd, capture_output=True, text=True, timeout=300)


def test_model_json_has_the_default_modes() -> None:
    p = run("model", "--config", "miso", "--json")
    assert p.returncode == 0, p.stderr
    model = json.loads(p.stdout)
    assert set(model) == {"modes_hz", "damping_ratios", "masses_kg", "story_stiffness_N_per_m"}
    assert model["modes_hz"] == pytest.approx([1.00, 3.18, 4.97], abs=0.01)
    assert model["damping_ratios"][0] == pytest.approx(0.0525)
    assert model["masses_kg"] == [5800.0, 5800.0, 6840.0]
    table = run("model", "--config", "mimo")
    assert table.returncode == 0 and "B in story 3" in table.stdout


def test_sim_json_passive_on_against_passive_off() -> None:
    p = run("sim", "--config", "miso", "--controller", "passive-on", "--record", "el_centro", "--pga-gal", "100",
            "--json")
    assert p.returncode == 0, p.stderr
    s = json.loads(p.stdout)
    assert set(s) >= {"J1", "J2", "J3", "J4", "peak_drift_m", "peak_accel_mps2", "rms_drift_m", "rms_accel_mps2"}
    assert 0.0 < s["J1"] < 1.0
    assert set(s["peak_damper_force_N"]) == {"A"}
    off = json.loads(run("sim", "--controller", "passive-off", "--record", "el_centro", "--json").stdout)
    assert (off["J1"], off["J2"], off["J3"], off["J4"]) == (1.0, 1.0, 1.0, 1.0)
    assert s["peak_drift_m"] < off["peak_drift_m"]


def test_sim_table_and_plots(tmp_path: Path) -> None:
    p = run("sim", "--config", "mimo", "--controller", "0.6", "--record", "artificial", "--seed", "3",
            "--plot", str(tmp_path))
    assert p.returncode == 0, p.stderr
    assert "passive 0.60 V" in p.stdout and "passive 0.00 V" in p.stdout  # the passive-off reference row
    for name in ("time_histories.png", "hysteresis.png"):
        png = tmp_path / name
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_sim_seed_changes_the_artificial_quake() -> None:
    a = json.loads(run("sim", "--controller", "uncontrolled", "--seed", "1", "--json").stdout)
    b = json.loads(run("sim", "--controller", "uncontrolled", "--seed", "2", "--json").stdout)
    assert a["peak_drift_m"] != b["peak_drift_m"]
    assert a["peak_damper_force_N"] == {}


def test_sweep_json_and_plot(tmp_path: Path) -> None:
    p = run("sweep", "--config", "miso", "--record", "artificial", "--pga-gal", "100", "--json",
            "--plot", str(tmp_path))
    assert p.returncode == 0, p.stderr
    result = json.loads(p.stdout)
    rows = result["sweep"]
    assert [r["volts_V"] for r in rows] == pytest.approx([i / 10 for i in range(13)])
    assert rows[0]["J1"] == 1.0
    assert result["best_drift_V"] == min(rows, key=lambda r: r["J1"])["volts_V"]
    assert result["best_accel_V"] == min(rows, key=lambda r: r["J2"])["volts_V"]
    assert (tmp_path / "sweep.png").stat().st_size > 1000
    table = run("sweep", "--record", "kobe")
    assert table.returncode == 0 and "best voltage for drift" in table.stdout


def test_unknown_key_in_a_config_file_is_a_one_line_error(tmp_path: Path) -> None:
    config = tmp_path / "odd.toml"
    config.write_text((ROOT / "configs" / "systems" / "miso.toml").read_text().replace(
        'structure = "../structures/ncree_3dof.toml"',
        f'structure = "{ROOT / "configs" / "structures" / "ncree_3dof.toml"}"\ncolour = "red"'))
    p = run("sim", "--config", str(config), "--json")
    assert p.returncode == 2
    assert len(p.stderr.strip().splitlines()) == 1 and "colour" in p.stderr


@pytest.mark.parametrize("args, needle", [
    (("sim", "--record", "northridge"), "unknown record"),
    (("sim", "--config", "nosuch"), "unknown config"),
    (("sim", "--controller", "bang-bang"), "unknown controller"),
    (("sim", "--controller", "missing.fis.json"), "not found"),
    (("sim", "--controller", "5"), "outside"),
    (("sim", "--pga-gal", "-100"), "pga"),
    (("sweep", "--record", "northridge"), "unknown record"),
    (("sweep", "--pga-gal", "-1"), "pga"),
    (("model", "--config", "nosuch"), "unknown config"),
])
def test_bad_arguments_are_one_line_errors_with_exit_code_2(args: tuple[str, ...], needle: str) -> None:
    p = run(*args)
    assert p.returncode == 2
    assert p.stdout == ""
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1, p.stderr
    assert "error" in lines[0] and needle in lines[0].lower()
