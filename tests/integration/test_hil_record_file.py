"""`quakeloop run` and its plant replay a record file in lockstep exactly as they replay the built-in record.

The PEER .AT2 example holds the built-in El Centro's samples, so the run on the file must record the same
ticks, commands, truth and J1-J4 as the run on the name.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from drivers.rig_config import CONFIG_DIR, load_rig
from runtime.cli_run import RunOptions, run_hil
from runtime.recording import read_recording
from sim_plant.ground_motion import RECORDS_DIR, load_record
from sim_plant.plant import load_system

AT2 = RECORDS_DIR / "example_elcentro_ns.AT2"
pytestmark = pytest.mark.timeout(600)


def _run(tmp_path: Path, name: str, record: str, duration_s: float) -> tuple[dict, object]:
    opts = RunOptions(rig=str(CONFIG_DIR / "rig.toml"), bus=f"virtual:{name}-{tmp_path.name}", record=record,
                      pga_gal=100.0, controller="0.6", lockstep=True, lockstep_timeout_s=10.0, plant="thread",
                      duration_s=duration_s, record_dir=str(tmp_path / name), quiet=True)
    result = run_hil(opts, out=lambda _line: None)
    return result.summary, read_recording(tmp_path / name)


def test_lockstep_run_on_a_record_file_equals_the_run_on_the_built_in(tmp_path: Path) -> None:
    s_file, rec_file = _run(tmp_path, "file", str(AT2), 2.0)
    s_name, rec_name = _run(tmp_path, "name", "el_centro", 2.0)
    assert s_file["ticks"] == s_name["ticks"] == 2001 and s_file["safe_state_entries"] == 0
    for key in ("cmd_V", "accel_mps2", "truth_drift_m", "truth_ground_accel_mps2"):
        np.testing.assert_array_equal(rec_file[key], rec_name[key], err_msg=key)
    for key in ("J1", "J2", "J3", "J4"):
        assert s_file[key] == pytest.approx(s_name[key], rel=0, abs=1e-12), key
    # and the plant played the file's motion (resampled by the first-order hold), to the truth frame's
    # quantization (1 mm/s^2: half of it either way)
    system = load_system(load_rig(CONFIG_DIR / "rig.toml").system_path)
    motion = load_record(str(AT2), system.dt_s, 100.0)
    played = rec_file["truth_ground_accel_mps2"][:, 0]
    np.testing.assert_allclose(played, motion.accel_mps2[:2001], rtol=0, atol=0.5e-3 + 1e-12)
