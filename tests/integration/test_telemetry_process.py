"""The recording and Rerun sinks in their own process, draining the tick ring through shared memory.

Real processes, a real Rerun file read back: every pushed record and event reaches the recording and the
.rrd; a bad sink option comes back as the child's named error; and when the runtime's process is killed
with SIGKILL mid-run, the child still drains what the ring held and leaves a readable recording.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from core.errors import UsageError
from runtime.hil_loop import record_schema
from runtime.recording import read_recording
from runtime.telemetry import Telemetry
from runtime.telemetry_process import SinkConfig, TelemetryProcess

ROOT = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.timeout(240)


def _push(ring, k: int) -> None:
    i = ring.claim()
    assert i >= 0, "ring full: the child is not draining"
    row = ring.buffer[i]
    row[:] = 0.0
    for name, value in (("tick", k), ("time_s", k * 1e-3)):
        row[ring.offsets[name][0]] = value
    a, b = ring.offsets["accel_mps2"]
    row[a:b] = [np.sin(k * 1e-2), 0.5, -0.5]
    a, b = ring.offsets["cmd_V"]
    row[a:b] = 0.001 * (k % 1000)
    ring.commit()


def _series(rrd: Path, entity: str) -> list[float]:
    """First column of a Scalars entity in an .rrd, in tick order."""
    from rerun.chunk import RrdReader

    rows = []
    for c in RrdReader(rrd).stream():
        rb = c.to_record_batch()
        if c.entity_path == entity and "Scalars:scalars" in rb.schema.names:
            rows += zip(rb.column("tick").to_pylist(), rb.column("Scalars:scalars").to_pylist(), strict=True)
    return [v[0] for _, v in sorted(rows)]


def test_records_events_and_rerun_reach_the_child_and_taps_stay_in_process(tmp_path: Path) -> None:
    schema = record_schema(3, 1, 0)
    rrd = tmp_path / "t.rrd"
    proc = TelemetryProcess(schema, 4096, SinkConfig(
        record_dir=str(tmp_path / "rec"), run_meta={"rig": "test"}, fsync=False, rerun=["save", str(rrd)],
        rerun_kwargs={"n_floors": 3, "damper_names": ("A",), "n_rules": 0}, period_s=0.02, flush_s=0.05))
    proc.start()
    assert proc.pid is not None and proc.pid != os.getpid()
    from collections import deque

    events: deque = deque()
    tel = Telemetry(proc.ring, events=events, period_s=0.01, process=proc)
    tapped: list[int] = []
    tel.add_tap(lambda r: tapped.append(int(r["tick"])), every_n_ticks=500)
    tel.start()
    n = 6000  # more than the ring holds: the child must drain while we push
    for k in range(n):
        _push(proc.ring, k)
        if k == 100:
            events.append((100, "safe_leave", "armed"))
        if k % 200 == 0:
            time.sleep(0.01)
    time.sleep(0.2)
    assert read_recording(tmp_path / "rec").n_ticks > 0  # flushed by the child while running
    tel.stop()
    assert proc.closed and tel.stats()["where"] == "process"
    stats = tel.stats()
    assert stats["rows"] == n and stats["dropped"] == 0 and stats["sink_errors"]["rerun"] == 0, stats
    back = read_recording(tmp_path / "rec")
    assert back["tick"][:, 0].tolist() == list(range(n))
    assert np.allclose(back["accel_mps2"][:, 0], np.sin(np.arange(n) * 1e-2))
    assert back.events == [{"tick": 100, "kind": "safe_leave", "detail": "armed"}]
    assert back.meta["rig"] == "test" and back.run_id  # the writer gives every recording a run id
    assert tapped and all(t % 500 == 0 for t in tapped) and tapped == sorted(set(tapped))
    # the Rerun file the child wrote, read back: every tick of the commands series is there
    series = _series(rrd, "/commands/written")
    assert len(series) == n and np.isclose(series[-1], 0.001 * ((n - 1) % 1000))
    from rerun.chunk import RrdReader

    texts = [rb.column("TextLog:text").to_pylist() for c in RrdReader(rrd).stream()
             if c.entity_path == "/events" and "TextLog:text" in (rb := c.to_record_batch()).schema.names]
    assert texts == [[["   0.100 s  safe state left: armed"]]]  # the event reached the child's Rerun sink too


def test_a_bad_rerun_option_is_the_childs_named_error(tmp_path: Path) -> None:
    proc = TelemetryProcess(record_schema(3, 1, 0), 64, SinkConfig(
        record_dir=None, rerun=["bogus"], rerun_kwargs={"n_floors": 3, "damper_names": ("A",)}))
    with pytest.raises(UsageError, match="--rerun bogus"):
        proc.start()
    assert proc.closed


CRASHING_RUNTIME = textwrap.dedent("""
    import os, sys, time
    sys.path.insert(0, {root!r})
    from runtime.hil_loop import record_schema
    from runtime.telemetry_process import SinkConfig, TelemetryProcess
    proc = TelemetryProcess(record_schema(3, 1, 0), 8192, SinkConfig(record_dir={rec!r}, fsync=False,
                                                                     period_s=0.5, flush_s=5.0))
    proc.start()
    ring = proc.ring
    for k in range(5000):
        i = ring.claim()
        ring.buffer[i] = 0.0
        ring.buffer[i, ring.offsets["tick"][0]] = k
        ring.commit()
    print(proc.pid, flush=True)
    time.sleep(60)  # killed here, long before the child's next flush (5 s)
""")


def test_killing_the_runtime_leaves_the_recording_drained_and_readable(tmp_path: Path) -> None:
    rec = tmp_path / "rec"
    script = tmp_path / "runtime.py"
    script.write_text(CRASHING_RUNTIME.format(root=str(ROOT), rec=str(rec)))
    runtime = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True)
    child_pid = int(runtime.stdout.readline())
    runtime.send_signal(signal.SIGKILL)
    runtime.wait(10)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:  # the child notices, drains, closes, exits
        try:
            os.kill(child_pid, 0)
        except ProcessLookupError:
            break
        time.sleep(0.1)
    else:
        os.kill(child_pid, signal.SIGKILL)
        pytest.fail("the telemetry process outlived its runtime by a minute")
    back = read_recording(rec)
    assert back["tick"][:, 0].tolist() == list(range(5000)) and back.truncated_bytes == 0
    assert back.summary is None  # no clean end: the runtime never wrote its summary


def test_auto_falls_back_to_a_thread_when_the_process_cannot_start_and_explicit_process_fails(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """E.g. no /dev/shm in a minimal VM: `auto` records on a thread (and says so); `process` refuses."""
    from drivers.rig_config import CONFIG_DIR
    from runtime.cli_run import RunOptions, run_hil
    from runtime.telemetry_process import TelemetryProcessError

    def broken(self, timeout_s: float = 0.0) -> None:  # noqa: ARG001
        self._cleanup()
        raise TelemetryProcessError("shared memory unavailable (test)")

    monkeypatch.setattr(TelemetryProcess, "start", broken)
    lines: list[str] = []
    opts = RunOptions(rig=str(CONFIG_DIR / "rig.toml"), bus=f"virtual:fb-{tmp_path.name}", controller="0.5",
                      duration_s=1.0, record_dir=str(tmp_path / "rec"), quiet=True)
    result = run_hil(opts, out=lines.append)
    assert result.summary["telemetry"]["where"] == "thread"
    assert any("telemetry process unavailable" in line for line in lines), lines
    assert read_recording(tmp_path / "rec").n_ticks == result.summary["ticks"] > 500
    opts.telemetry, opts.record_dir = "process", str(tmp_path / "rec2")
    with pytest.raises(TelemetryProcessError, match="shared memory unavailable"):
        run_hil(opts, out=lines.append)
