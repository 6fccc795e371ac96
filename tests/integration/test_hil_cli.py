"""`quakeloop run` end to end as a subprocess: --json keys, the recording, the measured-data CSV export."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from analysis.measured_data import load_measured_csv
from runtime.recording import read_recording

ROOT = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.timeout(300)


def test_quakeloop_run_json_recording_and_csv(tmp_path: Path) -> None:
    cmd = [sys.executable, "-c", "import sys; from runtime.cli import dispatch; sys.exit(dispatch(sys.argv[1:]))",
           "run", "--rig", "configs/rig.toml", "--bus", f"virtual:cli-{tmp_path.name}", "--lockstep",
           "--duration", "1", "--controller", "passive-on", "--record-dir", str(tmp_path / "rec"),
           "--export-csv", str(tmp_path / "run.csv"), "--json"]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    assert set(result) >= {"ticks", "overruns", "lateness_us", "frames_rejected", "safe_state_entries",
                           "J1", "J2", "J3", "J4"}
    assert result["ticks"] == 1001 and result["overruns"] == 0 and result["safe_state_entries"] == 0
    assert result["lateness_us"] == {"p50": None, "p99": None, "max": None}  # lockstep: no clock
    assert 0 < result["J1"] < 1.5
    rec = read_recording(tmp_path / "rec")
    assert rec.complete and rec.n_ticks == 1001 and rec.summary["controller"].startswith("passive")
    data = load_measured_csv(tmp_path / "run.csv")
    assert data.n_samples == 1001 and set(data.cmd_V) == {"A"} and data.disp_m is not None
    assert abs(data.cmd_V["A"][-1] - 1.2) < 1e-9
