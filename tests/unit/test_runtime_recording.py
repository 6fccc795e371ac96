"""The durable recording: round trip, torn batches after a crash (kill -9), run directories, exports (CSV, Parquet,
MAT) with gaps marked."""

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
from runtime.recording import (
    SUMMARY_FILE,
    TICKS_FILE,
    RecordingWriter,
    csv_sidecar,
    export,
    export_csv,
    new_run_dir,
    new_run_id,
    read_recording,
    write_summary,
)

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
    assert rec.summary == {"ticks": 160, "run_id": w.run_id} and rec.run_id == w.run_id


def test_a_torn_or_corrupt_last_batch_is_dropped_and_reported(tmp_path: Path) -> None:
    schema = record_schema(3, 1, 0)
    w = RecordingWriter(tmp_path, schema, {}, fsync=False)
    ends = []
    for k in range(3):
        w.append(_batch(100 * k, 100, schema))
        w.flush()
        ends.append((tmp_path / TICKS_FILE).stat().st_size)
    w._f.close()  # a crash: no end-of-stream marker, no summary
    path = tmp_path / TICKS_FILE
    data = path.read_bytes()
    path.write_bytes(data[:ends[1] + (ends[2] - ends[1]) // 2])  # the disk got half of the last batch
    rec = read_recording(tmp_path)
    assert rec.n_ticks == 200 and rec.chunks == 2 and rec.truncated_bytes > 0 and not rec.complete
    corrupt = bytearray(data)
    corrupt[ends[2] - (ends[2] - ends[1]) // 3] ^= 0xFF  # a flipped bit inside the last batch's values
    path.write_bytes(bytes(corrupt))
    rec = read_recording(tmp_path)
    assert rec.n_ticks == 200 and rec.truncated_bytes > 0


def test_the_recording_is_a_plain_arrow_stream(tmp_path: Path) -> None:
    """Any Arrow reader opens it: widths become numbered columns, the run facts ride in the schema metadata."""
    import json

    import pyarrow.ipc as ipc

    schema = record_schema(3, 1, 0)
    w = RecordingWriter(tmp_path, schema, {"rig": "t"}, fsync=False)
    w.append(_batch(0, 30, schema))
    w.close({"ticks": 30})
    table = ipc.open_stream((tmp_path / TICKS_FILE).read_bytes()).read_all()
    assert table.num_rows == 30 and table.column("tick").to_pylist() == list(range(30))
    assert {"accel_mps2_1", "accel_mps2_3", "cmd_V"} <= set(table.column_names)
    np.testing.assert_array_equal(table.column("accel_mps2_2").to_numpy(), _batch(0, 30, schema)["accel_mps2"][:, 1])
    meta = json.loads(table.schema.metadata[b"quakeloop.meta"])
    assert meta["rig"] == "t" and meta["run_id"] == w.run_id == read_recording(tmp_path).summary["run_id"]


def test_a_recording_is_never_overwritten_and_a_foreign_summary_is_not_complete(tmp_path: Path) -> None:
    import json

    import pytest

    from core.errors import UsageError

    schema = record_schema(3, 1, 0)
    w = RecordingWriter(tmp_path, schema, {"run_id": "run-a"}, fsync=False)
    w.append(_batch(0, 20, schema))
    w.flush()
    before = (tmp_path / TICKS_FILE).read_bytes()
    with pytest.raises(UsageError, match="already holds a recording"):
        RecordingWriter(tmp_path, schema, {"run_id": "run-b"}, fsync=False)
    assert (tmp_path / TICKS_FILE).read_bytes() == before
    w._f.close()  # run-a crashes; a stale summary of another run in the same directory must not vouch for it
    (tmp_path / SUMMARY_FILE).write_text(json.dumps({"run_id": "run-b", "ticks": 5902}))
    rec = read_recording(tmp_path)
    assert rec.run_id == "run-a" and rec.n_ticks == 20 and not rec.complete
    with pytest.raises(UsageError, match="never overwritten"):
        write_summary(tmp_path, {"run_id": "run-a"})


def test_each_run_gets_its_own_directory_and_latest_follows(tmp_path: Path) -> None:
    first = new_run_dir(tmp_path / "runs", new_run_id())
    second = new_run_dir(tmp_path / "runs", new_run_id())
    assert first != second and first.parent == second.parent == tmp_path / "runs"
    latest = tmp_path / "runs" / "latest"
    assert latest.is_symlink() and latest.resolve() == second.resolve()
    assert sorted(p.name for p in (tmp_path / "runs").iterdir()) == sorted([first.name, second.name, "latest"])
    old = tmp_path / "old" / "latest"  # the older layout: runs/latest was a real directory
    old.mkdir(parents=True)
    (old / "ticks.qlr").write_bytes(b"kept")
    third = new_run_dir(tmp_path / "old", new_run_id())
    assert third.is_dir() and not old.is_symlink() and (old / "ticks.qlr").read_bytes() == b"kept"


def test_the_older_qlr_format_is_still_read(tmp_path: Path) -> None:
    """Written here by hand from the format's description (magic, JSON header, QLCK chunks with crc32)."""
    import json
    import struct
    import zlib

    fields = [["tick", 1], ["accel_mps2", 2]]
    ticks, accel = np.arange(4.0).reshape(4, 1), np.arange(8.0).reshape(4, 2) / 10
    payload = ticks.astype("<f8").tobytes() + accel.astype("<f8").tobytes()
    blob = (b"QLREC1\n" + json.dumps({"fields": fields, "meta": {"rig": "old"}}).encode() + b"\n"
            + struct.pack("<4sIII", b"QLCK", 4, len(payload), zlib.crc32(payload)) + payload)
    (tmp_path / "ticks.qlr").write_bytes(blob)
    rec = read_recording(tmp_path)
    assert rec.meta == {"rig": "old"} and rec.n_ticks == 4
    np.testing.assert_array_equal(rec["accel_mps2"], accel)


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


CONTRACT = ["time_s", "ground_accel_mps2", "accel_1_mps2", "accel_2_mps2", "accel_3_mps2", "disp_1_m", "disp_2_m",
            "disp_3_m", "damper_A_force_N", "damper_A_cmd_V", "gap"]


def test_export_csv_reads_in_pandas_as_is_and_in_the_diagnosis(tmp_path: Path) -> None:
    import json

    import pandas as pd

    schema = record_schema(3, 1, 0)
    w = RecordingWriter(tmp_path / "rec", schema, {"damper_names": ["A"], "controller": "passive 0.60 V",
                                                   "rate_hz": 1000}, fsync=False)
    w.append(_batch(0, 500, schema))
    w.close({})
    out = export_csv(tmp_path / "rec", tmp_path / "run.csv")
    frame = pd.read_csv(out)
    assert list(frame.columns) == CONTRACT and len(frame) == 500 and (frame["gap"] == 0).all()
    np.testing.assert_allclose(frame[["accel_1_mps2", "accel_2_mps2", "accel_3_mps2"]].to_numpy(),
                               _batch(0, 500, schema)["accel_mps2"], rtol=1e-8)
    sidecar = json.loads(csv_sidecar(out).read_text())
    assert sidecar["run_id"] == w.run_id and sidecar["gap_rows"] == 0 and sidecar["controller"] == "passive 0.60 V"
    data = load_measured_csv(out)
    assert data.n_samples == 500 and not [x for x in data.warnings if "gap" in x]
    np.testing.assert_allclose(data.cmd_V["A"], 0.6)


def test_skipped_ticks_are_nan_rows_marked_gap_never_interpolated(tmp_path: Path) -> None:
    import pandas as pd
    import pyarrow.parquet as pq
    import scipy.io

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
    rec = read_recording(tmp_path / "rec")
    csv = pd.read_csv(export(rec, tmp_path / "run.csv"))
    assert len(csv) == 600 - 7 and csv["time_s"].iloc[0] == 0.007  # ticks 7..599 on the uniform grid
    gap_rows = csv[csv["gap"] == 1]
    assert gap_rows["time_s"].round(6).tolist() == [0.1, 0.101, 0.102]
    assert gap_rows.drop(columns=["time_s", "gap"]).isna().all().all()  # NaN, not invented values
    assert csv[csv["gap"] == 0].drop(columns=["gap"]).notna().all().all()
    parquet = pq.read_table(export(rec, tmp_path / "run.parquet")).to_pandas()
    pd.testing.assert_frame_equal(parquet, csv, check_exact=False, rtol=1e-8, check_dtype=False)
    mat = scipy.io.loadmat(export(rec, tmp_path / "run.mat"))
    assert mat["gap"].ravel().sum() == 3 and np.isnan(mat["accel_1_mps2"].ravel()[93:96]).all()
    np.testing.assert_allclose(mat["accel_2_mps2"].ravel(), csv["accel_2_mps2"].to_numpy(), equal_nan=True)
    assert '"gap_rows": 3' in str(mat["meta_json"][0])
    data = load_measured_csv(tmp_path / "run.csv")  # the diagnosis's reader sees the marker
    assert any("3 row(s) marked gap=1" in x for x in data.warnings), data.warnings


def test_export_refuses_an_unknown_suffix(tmp_path: Path) -> None:
    import pytest

    from core.errors import UsageError

    schema = record_schema(3, 1, 0)
    w = RecordingWriter(tmp_path / "rec", schema, {}, fsync=False)
    w.append(_batch(0, 50, schema))
    w.close({})
    with pytest.raises(UsageError, match=r"\.csv, \.parquet, \.mat"):
        export(tmp_path / "rec", tmp_path / "run.xlsx")
