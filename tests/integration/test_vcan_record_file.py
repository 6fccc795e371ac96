"""`quakeloop run` with its plant as a separate process on vcan0 replays a record file in lockstep.

The runtime hands the record to the plant process as arguments (``RecordSpec.argv``: the file's absolute
path, its unit); the run must record what an in-process plant playing the same samples by the built-in
name records: same ticks, accelerations, truth drifts and commands.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from drivers.rig_config import CONFIG_DIR
from runtime.cli_run import RunOptions, run_hil
from runtime.recording import read_recording
from sim_plant.ground_motion import RECORDS_DIR

pytestmark = [pytest.mark.vcan, pytest.mark.timeout(900)]


def _run(tmp_path: Path, name: str, bus: str, plant: str, **record: object) -> tuple[dict, object]:
    # lockstep: the emulated VM is slow, so every tick waits for the plant's frames (10 s before it gives up)
    opts = RunOptions(rig=str(CONFIG_DIR / "rig.toml"), bus=bus, controller="0.6", lockstep=True,
                      lockstep_timeout_s=10.0, plant=plant, duration_s=0.3, record_dir=str(tmp_path / name),
                      quiet=True, **record)
    return run_hil(opts, out=lambda _line: None).summary, read_recording(tmp_path / name)


def test_vcan_plant_process_replays_a_record_file_as_the_built_in(tmp_path: Path, vcan_channel: str) -> None:
    at2 = str(RECORDS_DIR / "example_elcentro_ns.AT2")
    s_file, rec_file = _run(tmp_path, "file", vcan_channel, "process", record=at2, pga_gal=100.0, record_units="g")
    s_name, rec_name = _run(tmp_path, "name", f"virtual:rf-{tmp_path.name}", "thread", record="el_centro",
                            pga_gal=100.0)
    assert s_file["ticks"] == s_name["ticks"] == 301 and s_file["safe_state_entries"] == 0, s_file
    for key in ("accel_mps2", "truth_drift_m", "truth_ground_accel_mps2", "cmd_V"):
        np.testing.assert_array_equal(rec_file[key], rec_name[key], err_msg=key)
    assert np.abs(rec_file["truth_ground_accel_mps2"]).max() > 0.01  # the plant played the motion
