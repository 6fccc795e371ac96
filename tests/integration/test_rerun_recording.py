"""A HIL run's Rerun recording, read back (not just written): entities, series, values, timeline, the wall layout
(views, their contents, the 3-D camera, fitted scales), the event log, and a compact chunking."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from rerun.chunk import RrdReader

from drivers.rig_config import CONFIG_DIR
from runtime.cli_run import CONTROLLERS_DIR, RunOptions, run_hil
from runtime.recording import read_recording

pytestmark = pytest.mark.timeout(300)

EXPECTED = {"/sensors/accel", "/truth/drift", "/truth/ground_accel", "/commands/written", "/commands/controller",
            "/forces", "/forces/load_cell", "/timing", "/health/safe", "/health/counters", "/fis/firing",
            "/frame/floors", "/frame/columns", "/frame/ground"}
WALL_VIEWS = {"Ground and floor acceleration (m/s²)", "Inter-story drift (mm, plant truth)", "Damper force (kN)",
              "Damper command (V): written, controller, shadow", "Frame (displacement exaggerated; red: safe state)",
              "FIS rule firing strength (0..1)", "Events", "Safe state (1 = safe)", "Fault counters",
              "Loop timing (µs)"}


def _views(reader: RrdReader, store: object) -> dict[str, dict]:
    """The views of one blueprint store by title: origin, kind, contents query, y range, eye position."""
    parts: dict[str, dict] = {}
    for c in reader.stream(store=store):
        rb = c.to_record_batch()
        view_id = c.entity_path.split("/")[2] if c.entity_path.startswith("/view/") else None
        if view_id is None:
            continue
        entry = parts.setdefault(view_id, {})
        for col in rb.schema.names:
            if col.split(":")[0] in ("ViewBlueprint", "ViewContents", "ScalarAxis", "EyeControls3D"):
                entry[col] = rb.column(col).to_pylist()[-1]
    return {v["ViewBlueprint:display_name"][0]: v for v in parts.values() if "ViewBlueprint:display_name" in v}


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
    opts = RunOptions(rig=str(CONFIG_DIR / "rig.toml"), bus=f"virtual:rr-{tmp_path.name}",
                      controller=str(CONTROLLERS_DIR / "miso_designed.fis.json"), duration_s=1.0, lockstep=True,
                      rerun=["save", str(rrd)], record_dir=str(tmp_path / "rec"), quiet=True, telemetry=telemetry)
    result = run_hil(opts, out=lambda _line: None)
    assert result.summary["ticks"] == 1001
    assert result.summary["telemetry"]["where"] == telemetry and result.summary["telemetry"]["rows"] == 1001
    rec = read_recording(tmp_path / "rec")

    reader = RrdReader(rrd)
    assert [r.recording_id for r in reader.recordings()] == [result.summary["run_id"] == rec.run_id and rec.run_id]
    blueprints = reader.blueprints()  # the lab layout travels with the data: the live one, then the fitted one
    assert len(blueprints) == 2
    for store in blueprints:
        views = _views(reader, store)
        assert set(views) == WALL_VIEWS
        accel = views["Ground and floor acceleration (m/s²)"]["ViewContents:query"]
        assert any("/truth/ground_accel" in q for q in accel) and any("/sensors/accel" in q for q in accel)
        assert views["Events"]["ViewBlueprint:class_identifier"] == ["TextLog"]
        eye = views["Frame (displacement exaggerated; red: safe state)"]
        assert eye["ViewBlueprint:class_identifier"] == ["3D"] and eye["EyeControls3D:look_target"][0][2] == 4.5
    drift_view = "Inter-story drift (mm, plant truth)"
    fitted = [v for v in map(lambda b: _views(reader, b), blueprints) if "ScalarAxis:range" in v[drift_view]]
    assert len(fitted) == 1  # the live layout scales itself; the final one is fitted to the run
    peak_drift_mm = float(np.nanmax(np.abs(rec["truth_drift_m"]))) * 1e3
    lo, hi = fitted[0][drift_view]["ScalarAxis:range"][0]
    assert lo == -hi and peak_drift_mm <= hi <= 10 * peak_drift_mm
    chunks = list(reader.stream(store=reader.recordings()[0]))
    entities = {c.entity_path for c in chunks}
    assert EXPECTED <= entities, EXPECTED - entities

    ticks, accel = _scalars(chunks, "/sensors/accel")
    assert ticks.tolist() == list(range(1001)) and accel.shape == (1001, 3)
    np.testing.assert_array_equal(accel, rec["accel_mps2"])
    _, cmd = _scalars(chunks, "/commands/written")
    np.testing.assert_array_equal(cmd[:, 0], rec["cmd_V"][:, 0])
    assert 0.0 <= cmd.min() and cmd.max() <= 1.2  # the designed FIS, within the damper's range
    _, drift = _scalars(chunks, "/truth/drift")
    np.testing.assert_allclose(drift[1:], rec["truth_drift_m"][1:] * 1e3)  # mm
    # the damper force panel: the plant's truth and what load cell A measured (the recording's force_N), in kN
    _, truth_kN = _scalars(chunks, "/forces")
    np.testing.assert_allclose(truth_kN[1:], rec["truth_force_N"][1:] * 1e-3)
    measured_ticks, measured_kN = _scalars(chunks, "/forces/load_cell")
    assert len(measured_ticks) == 1001 and np.isfinite(measured_kN[1:]).all()
    np.testing.assert_allclose(measured_kN, rec["force_N"] * 1e-3, equal_nan=True)
    assert not np.allclose(measured_kN[1:], truth_kN[1:])  # measured, quantized on the bus: not the truth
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
    centers = [c for c in floors if "Boxes3D:centers" in c.to_record_batch().schema.names][0]
    first = centers.to_record_batch().column("Boxes3D:centers").to_pylist()[0]
    assert len(first) == 3 and [round(p[2]) for p in first] == [3, 6, 9]
    # compact: a 1001-tick run is one chunk per temporal entity (plus the static ones), not one per batch
    temporal = [c for c in chunks if not c.is_static] if hasattr(chunks[0], "is_static") else chunks
    per_entity = {e: sum(1 for c in temporal if c.entity_path == e) for e in EXPECTED - {"/frame/ground"}}
    assert max(per_entity.values()) <= 2, per_entity


def test_events_are_a_text_log_with_levels_reasons_and_hashes(tmp_path: Path) -> None:
    """Events sent to the sink come back from the .rrd as TextLog rows at their tick, with level and text."""
    from runtime.hil_loop import record_schema
    from runtime.rerun_view import RerunSink

    rrd = tmp_path / "events.rrd"
    sink = RerunSink("save", str(rrd), n_floors=3, damper_names=("A",), rate_hz=1000.0)
    schema = record_schema(3, 1, 0)
    batch = {k: np.zeros((50, w)) for k, w in schema.items()}
    batch["tick"][:, 0] = np.arange(50)
    batch["time_s"][:, 0] = np.arange(50) * 1e-3
    sink.send(batch)
    sink.log_events([(3, "safe_enter", "stale_sensor"), (20, "armed", "healthy"), (30, "swap", "ab12cd34ef56"),
                     (40, "rollback", "0011aa22bb33"), (45, "bus_fault", "write failed"),
                     (47, "audit", '{"outcome": "accepted", "cn": "deployer-1", "hash": "ab12cd34ef56"}')])
    sink.close()
    rows = []
    for c in RrdReader(rrd).stream():
        rb = c.to_record_batch()
        if c.entity_path == "/events" and "TextLog:text" in rb.schema.names:
            rows += zip(rb.column("tick").to_pylist(), rb.column("TextLog:level").to_pylist(),
                        rb.column("TextLog:text").to_pylist(), strict=True)
    rows = [(t, lv[0], tx[0]) for t, lv, tx in sorted(rows)]
    assert [t for t, _, _ in rows] == [3, 20, 30, 40, 45, 47]
    assert rows[0] == (3, "WARN", "   0.003 s  SAFE STATE entered: stale_sensor")
    assert rows[2] == (30, "INFO", "   0.030 s  deploy: controller ab12cd34ef56 active")
    assert rows[3][1] == "WARN" and "0011aa22bb33" in rows[3][2] and rows[4][1] == "ERROR"
    assert rows[5][2].endswith("s  audit: outcome=accepted, cn=deployer-1, hash=ab12cd34ef56")


def test_a_long_saved_run_is_compact_for_rerun_rrd_stats(tmp_path: Path) -> None:
    """30 s at 1 kHz in 100-tick batches with 200 events: chunks of ~4096 rows, and `rerun rrd stats` (Rerun's
    own judge) does not call the file unoptimized."""
    import subprocess
    import sys

    from runtime.hil_loop import record_schema
    from runtime.rerun_view import SAVE_CHUNK_ROWS, RerunSink

    rrd = tmp_path / "long.rrd"
    sink = RerunSink("save", str(rrd), n_floors=3, damper_names=("A",), n_rules=10)
    schema = record_schema(3, 1, 10)
    n, step = 30_000, 100
    for k0 in range(0, n, step):
        ticks = np.arange(k0, k0 + step)
        batch = {k: np.sin(ticks[:, None] * 1e-3 + np.arange(w)) for k, w in schema.items()}
        batch["tick"][:, 0], batch["time_s"][:, 0] = ticks, ticks * 1e-3
        sink.send(batch)
        if k0 % 300 == 0:
            sink.log_events([(k0, "safe_enter", "overrun_streak"), (k0 + 50, "safe_leave", "overrun_streak")])
    sink.close()
    chunks = list(RrdReader(rrd).stream(store=RrdReader(rrd).recordings()[0]))
    per_entity: dict[str, int] = {}
    for c in chunks:
        per_entity[c.entity_path] = per_entity.get(c.entity_path, 0) + 1
    assert max(per_entity.values()) <= -(-n // SAVE_CHUNK_ROWS) + 1, per_entity
    rerun = Path(sys.executable).with_name("rerun")
    stats = subprocess.run([str(rerun), "rrd", "stats", str(rrd)], capture_output=True, text=True, timeout=120)
    assert stats.returncode == 0 and "Optimization check" in stats.stdout + stats.stderr
    assert "unoptimized" not in stats.stdout + stats.stderr


def test_a_live_view_gets_its_scales_refitted_when_a_peak_outgrows_them(tmp_path: Path) -> None:
    """The live path (every batch sent at once), written to a file so it can be read back: one layout per new
    labelled range (+-1 mm, then +-10 mm), not one per batch."""
    from runtime.hil_loop import record_schema
    from runtime.rerun_view import RerunSink

    rrd = tmp_path / "live.rrd"
    sink = RerunSink("save", str(rrd), n_floors=3, damper_names=("A",))
    sink.live, sink.chunk_rows = True, 1
    schema = record_schema(3, 1, 0)
    for k0, drift_mm in ((0, 0.5), (100, 0.6), (200, 3.0), (300, 2.0)):
        batch = {k: np.full((100, w), 0.1) for k, w in schema.items()}
        batch["tick"][:, 0] = np.arange(k0, k0 + 100)
        batch["time_s"][:, 0] = batch["tick"][:, 0] * 1e-3
        batch["truth_drift_m"][:] = drift_mm * 1e-3
        sink.send(batch)
    sink.close()
    reader = RrdReader(rrd)
    drift = [v["Inter-story drift (mm, plant truth)"].get("ScalarAxis:range") for v in
             (_views(reader, b) for b in reader.blueprints())]
    assert sorted(map(str, drift)) == sorted(map(str, [None, [[-1.0, 1.0]], [[-10.0, 10.0]], [[-10.0, 10.0]]]))
