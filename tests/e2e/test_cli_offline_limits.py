"""Offline tools refuse or clamp as the rig does: commands clamped to the damper's rating, a PGA of 0 or 1e308 and
a FIS universe of +-1e308 refused with a one-line error and exit 2 (never NaN scores with exit 0)."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import pytest

from runtime.deploy.standin import example_fis

ROOT = Path(__file__).resolve().parents[2]
QUAKELOOP = ROOT / ".venv" / "bin" / "quakeloop"
pytestmark = pytest.mark.timeout(600)


def run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([str(QUAKELOOP), *args], cwd=ROOT, capture_output=True, text=True, timeout=300)


def _one_line_error(p: subprocess.CompletedProcess, needle: str) -> None:
    assert p.returncode == 2, (p.returncode, p.stdout, p.stderr)
    lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in p.stderr and needle in lines[0], p.stderr


@pytest.mark.parametrize("pga", ["0", "1e308"])
def test_a_pga_of_nothing_or_of_everything_is_refused(pga):
    _one_line_error(run("sim", "--controller", "passive-on", "--record", "el_centro", "--pga-gal", pga, "--json"),
                    "PGA")


def test_a_fis_with_a_huge_output_universe_is_refused_in_eval_and_sim(tmp_path):
    fis = example_fis(level_V=0.6, name="huge")
    fis["outputs"][0]["range"] = [-1e308, 1e308]
    path = tmp_path / "huge.fis.json"
    path.write_text(json.dumps(fis))
    _one_line_error(run("fis", "eval", str(path), "--inputs=0.1,0.2,0.3"), "1e+09")
    _one_line_error(run("sim", "--controller", str(path), "--record", "el_centro", "--json"), "1e+09")


def test_a_controller_above_the_dampers_rating_is_simulated_clamped(tmp_path):
    fis = example_fis(level_V=4.5, v_hi=5.0, name="too-high")  # what the rig's guard would clamp to 1.2 V
    path = tmp_path / "high.fis.json"
    path.write_text(json.dumps(fis))
    high = run("sim", "--controller", str(path), "--record", "el_centro", "--json")
    assert high.returncode == 0, high.stderr
    on = run("sim", "--controller", "passive-on", "--record", "el_centro", "--json")
    f_high = json.loads(high.stdout)["peak_damper_force_N"]["A"]
    f_on = json.loads(on.stdout)["peak_damper_force_N"]["A"]
    assert f_high == pytest.approx(f_on, rel=0.02), (f_high, f_on)  # not 13.95 kN against 9.02 kN
