"""The durable recording: round trip, truncated tails after a crash (kill -9), CSV export to the contract."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np

from analysis.measured_data import load_measured_csv
from runtime.hil_loop import record_schema
from runtime.recording import TICKS_FILE, RecordingWriter, export_csv, read_recording

ROOT = Path(__file__).resolve().parents[2]


def _batch(k0: int, n: int, schema: dict[str, int]) -> dict[str, np.ndarray]:
    b = {k: np.zeros((n, w)) for k, w in schema.items()}
    ticks = np.arange(k0, k0 + n)
    b["tick"][:, 0] = ticks
    b["time_s"][:, 0] = ticks * 1e-3
    b["accel_mps2"][:] = np.sin(ticks)[:, None] * [1.0, 2.0, 3.0]
    b["truth_drift_m"][:] = 1e-3 * np.cos(ticks)[:, None]
    b["truth_disp_m"][:] = np.cumsum(b["truth_drift_m"], axis=1)
    b["truth_force_N"][:] = 1000.0 * np.sin(ticks)[:, None]
    b["truth_ground_accel_mps2"][:, 0] = 0.5 * np.sin(ticks)
    b["cmd_V"][:] = 0.6
    return b


def test_round_trip_events_and_summary(tmp_path: Path) -> None:
    schema = record_schema(3, 1, 0)
    w = RecordingWriter(tmp_path, schema, {"damper_names": ["A"], "rate_hz": 1000}, fsync=False)
    w.append(_batch(0, 100, schema))
    w.append(_batch(100, 50, schema))
    w.append_events([(120, "safe_enter", "stale_sensor")])
    w.flush()
    w.append(_batch(150, 10, schema))
    w.close({"ticks": 160})
    rec = read_recording(tmp_path)
    assert rec.n_ticks == 160 and rec.chunks == 2 and rec.complete
    assert rec["tick"][:, 0].tolist() == list(range(160))
    np.testing.assert_array_equal(rec["accel_mps2"], np.concatenate(
        [_batch(0, 100, schema)["accel_mps2"], _batch(100, 50, schema)["accel_mps2"],
         _batch(150, 10, schema)["accel_mps2"]]))
    assert rec.events == [{"tick": 120, "kind": "safe_enter", "detail": "stale_sensor"}]
    assert rec.summary == {"ticks": 160}


def test_truncated_tail_is_dropped_and_reported(tmp_path: Path) -> None:
    schema = record_schema(3, 1, 0)
    w = RecordingWriter(tmp_path, schema, {}, fsync=False)
    for k in range(3):
        w.append(_batch(100 * k, 100, schema))
        w.flush()
    w._f.close()
    path = tmp_path / TICKS_FILE
    data = path.read_bytes()
    path.write_bytes(data[:-1000])  # a crash in the middle of the last chunk
    rec = read_recording(tmp_path)
    assert rec.n_ticks == 200 and rec.truncated_bytes > 0 and not rec.complete
    corrupt = bytearray(data)
    corrupt[-5] ^= 0xFF  # a flipped bit in the last chunk: its crc fails
    path.write_bytes(bytes(corrupt))
    assert read_recording(tmp_path).n_ticks == 200


def test_kill_9_leaves_the_recording_readable_up_to_the_last_flush(tmp_path: Path) -> None:
    script = textwrap.dedent(f"""
        import sys, time
        sys.path.insert(0, {str(ROOT)!r})
        sys.path.insert(0, {str(Path(__file__).parent)!r})
        from test_runtime_recording import _batch
        from runtime.hil_loop import record_schema
        from runtime.recording import RecordingWriter
        schema = record_schema(3, 1, 0)
        w = RecordingWriter({str(tmp_path)!r}, schema, {{}}, fsync=True)
        k = 0
        while True:
            w.append(_batch(k, 50, schema)); k += 50
            w.flush()
            print(k, flush=True)
            time.sleep(0.01)
    """)
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    flushed = 0
    deadline = time.monotonic() + 60
    while flushed < 1000 and time.monotonic() < deadline:
        flushed = int(proc.stdout.readline())
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    rec = read_recording(tmp_path)
    assert rec.n_ticks >= flushed  # everything reported flushed is there (the writer may have got further)
    assert rec["tick"][:, 0].tolist() == list(range(rec.n_ticks))
    assert rec.summary is None


def test_export_csv_follows_the_measured_data_contract(tmp_path: Path) -> None:
    schema = record_schema(3, 1, 0)
    w = RecordingWriter(tmp_path / "rec", schema, {"damper_names": ["A"], "controller": "passive 0.60 V"},
                        fsync=False)
    w.append(_batch(0, 500, schema))
    w.close({})
    out = export_csv(tmp_path / "rec", tmp_path / "run.csv")
    header = [line for line in out.read_text().splitlines() if not line.startswith("#")][0]
    assert header.split(",") == ["time_s", "ground_accel_mps2", "accel_1_mps2", "accel_2_mps2", "accel_3_mps2",
                                 "disp_1_m", "disp_2_m", "disp_3_m", "damper_A_force_N", "damper_A_cmd_V"]
    data = load_measured_csv(out)
    assert data.n_samples == 500
    np.testing.assert_allclose(data.accel_mps2, _batch(0, 500, schema)["accel_mps2"], rtol=1e-8)
    np.testing.assert_allclose(data.cmd_V["A"], 0.6)


def test_export_fills_skipped_ticks_onto_a_uniform_step(tmp_path: Path) -> None:
    schema = record_schema(3, 1, 0)
    b = _batch(0, 600, schema)
    keep = np.ones(600, dtype=bool)
    keep[100:103] = False  # an overrun skipped three slots
    keep[:5] = False
    b = {k: v[keep] for k, v in b.items()}
    b["truth_ground_accel_mps2"][:2] = np.nan  # no truth yet in the first recorded ticks
    w = RecordingWriter(tmp_path / "rec", schema, {"damper_names": ["A"], "rate_hz": 1000}, fsync=False)
    w.append(b)
    w.close({})
    out = export_csv(tmp_path / "rec", tmp_path / "run.csv")
    data = load_measured_csv(out)
    assert data.n_samples == 600 - 7  # ticks 7..599, uniform
    assert data.time_s[0] == 0.007 and abs(data.dt_s - 1e-3) < 1e-12
    assert "3 of 593 rows linearly interpolated" in out.read_text()
