"""``quakeloop evaluate`` through the console script: the JSON keys, plots, and one-line errors."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
QUAKELOOP = ROOT / ".venv" / "bin" / "quakeloop"


def run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([str(QUAKELOOP), "evaluate", *args], cwd=ROOT, capture_output=True, text=True, timeout=300)


def test_evaluate_json_and_plots_on_one_record(tmp_path: Path) -> None:
    p = run("--config", "miso", "--controller", "passive-on", "--records", "el_centro", "--pga-gal", "100",
            "--json", "--plot", str(tmp_path))
    assert p.returncode == 0, p.stderr
    table = json.loads(p.stdout)
    assert len(table["cases"]) == 4
    assert table["beats_both_passive_share"] == 0.0 and table["beats_both_passive_share_1pct"] == 0.0
    assert table["beats_passive_off_share"] > 0.0
    assert {c["J"] for c in table["cases"]} == {"J1", "J2", "J3", "J4"}
    assert (tmp_path / "evaluation_heatmap.png").stat().st_size > 1000
    assert (tmp_path / "evaluation_J.png").stat().st_size > 1000


def test_evaluate_bad_input_is_one_line_and_exit_2() -> None:
    for args, word in ((("--controller", "passive-on", "--pga-gal", "abc"), "--pga-gal"),
                       (("--controller", "nonsense"), "nonsense"),
                       (("--controller", "passive-on", "--records", "atlantis", "--pga-gal", "100"), "atlantis")):
        p = run(*args)
        assert p.returncode == 2, p.stderr
        assert word in p.stderr and "Traceback" not in p.stderr
        assert len(p.stderr.strip().splitlines()) == 1, p.stderr


def test_evaluate_on_a_seeded_training_quake() -> None:
    p = run("--config", "miso", "--controller", "passive-off", "--records", "artificial-7", "--pga-gal", "200",
            "--json")
    assert p.returncode == 0, p.stderr
    table = json.loads(p.stdout)
    assert {c["record"] for c in table["cases"]} == {"artificial-7"}
    assert all(c["controller"] == 1.0 for c in table["cases"])


def test_evaluate_takes_record_files_and_space_separated_lists() -> None:
    """The shipped .AT2 copy of El Centro scores as the built-in record does (same samples, same J)."""
    at2 = ROOT / "sim_plant" / "records" / "example_elcentro_ns.AT2"
    p = run("--config", "miso", "--controller", "passive-on", "--records", str(at2), "el_centro",
            "--pga-gal", "100", "--json", "--no-progress")
    assert p.returncode == 0, p.stderr
    cases = json.loads(p.stdout)["cases"]
    by_file = {c["J"]: c for c in cases if c["record"] != "el_centro"}
    by_name = {c["J"]: c for c in cases if c["record"] == "el_centro"}
    assert set(by_file) == set(by_name) == {"J1", "J2", "J3", "J4"}
    for j, case in by_name.items():
        for key in ("controller", "passive_on", "passive_off"):
            assert abs(by_file[j][key] - case[key]) <= 1e-9, (j, key, by_file[j][key], case[key])
