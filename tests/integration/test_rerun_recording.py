"""A HIL run's Rerun recording, read back (not just written): entities, series, values, timeline, blueprint."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from rerun.chunk import RrdReader

from drivers.rig_config import CONFIG_DIR
from runtime.cli_run import RunOptions, run_hil
from runtime.recording import read_recording

pytestmark = pytest.mark.timeout(300)

EXPECTED = {"/sensors/accel", "/truth/drift", "/truth/ground_accel", "/commands/written", "/commands/controller",
            "/forces", "/timing", "/faults", "/frame/floors", "/frame/columns"}


def _scalars(chunks: list, entity: str) -> tuple[np.ndarray, np.ndarray]:
    """(tick sequence, values (N, k)) of a Scalars entity, over all its chunks, sorted by tick."""
    ticks, values = [], []
    for c in chunks:
        if c.entity_path != entity:
            continue
        rb = c.to_record_batch()
        if "Scalars:scalars" not in rb.schema.names:
            continue
        ticks += rb.column("tick").to_pylist()
        values += rb.column("Scalars:scalars").to_pylist()
    order = np.argsort(ticks)
    return np.asarray(ticks)[order], np.asarray(values, dtype=float)[order]


@pytest.mark.parametrize("telemetry", ["thread", "process"])
def test_rerun_recording_reads_back_with_the_run_values(tmp_path: Path, telemetry: str) -> None:
    """Same values whether the sinks run on a thread of the runtime or in the telemetry process."""
    rrd = tmp_path / "run.rrd"
    opts = RunOptions(rig=str(CONFIG_DIR / "rig.toml"), bus=f"virtual:rr-{tmp_path.name}", controller="0.7",
                      duration_s=1.0, lockstep=True, rerun=["save", str(rrd)], record_dir=str(tmp_path / "rec"),
                      quiet=True, telemetry=telemetry)
    result = run_hil(opts, out=lambda _line: None)
    assert result.summary["ticks"] == 1001
    assert result.summary["telemetry"]["where"] == telemetry and result.summary["telemetry"]["rows"] == 1001
    rec = read_recording(tmp_path / "rec")

    reader = RrdReader(rrd)
    assert reader.recordings() and reader.blueprints()  # the lab layout travels with the data
    chunks = list(reader.stream())
    entities = {c.entity_path for c in chunks}
    assert EXPECTED <= entities, EXPECTED - entities

    ticks, accel = _scalars(chunks, "/sensors/accel")
    assert ticks.tolist() == list(range(1001)) and accel.shape == (1001, 3)
    np.testing.assert_array_equal(accel, rec["accel_mps2"])
    _, cmd = _scalars(chunks, "/commands/written")
    np.testing.assert_array_equal(cmd[:, 0], rec["cmd_V"][:, 0])
    assert cmd[-1, 0] == pytest.approx(0.7)
    _, drift = _scalars(chunks, "/truth/drift")
    np.testing.assert_allclose(drift[1:], rec["truth_drift_m"][1:] * 1e3)  # mm
    _, timing = _scalars(chunks, "/timing")
    assert timing.shape[1] == 3 and np.isfinite(timing).all()

    # the time timeline is plant time (tick * dt)
    for c in chunks:
        rb = c.to_record_batch()
        if c.entity_path == "/sensors/accel" and "time" in rb.schema.names:
            t = rb.column("time").to_pylist()
            assert t[1].total_seconds() - t[0].total_seconds() == pytest.approx(1e-3)
            break
    # the 3-D frame is decimated (25 Hz) and has the three floors
    floors = [c for c in chunks if c.entity_path == "/frame/floors"]
    n_frames = sum(c.num_rows for c in floors)
    assert 20 <= n_frames <= 30
    centers = floors[0].to_record_batch().column("Boxes3D:centers").to_pylist()[0]
    assert len(centers) == 3 and [round(p[2]) for p in centers] == [3, 6, 9]
