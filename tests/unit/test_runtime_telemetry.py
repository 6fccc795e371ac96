"""The telemetry thread: drains the ring to the recording, calls taps (decimated) on its own thread,
survives a broken sink (counted), and flushes the recording on its period."""

from __future__ import annotations

import threading
import time
from collections import deque
from pathlib import Path

import numpy as np

from runtime.hil_loop import record_schema
from runtime.recording import RecordingWriter, read_recording
from runtime.ring import TickRing
from runtime.telemetry import Telemetry


def _push(ring: TickRing, k: int) -> None:
    i = ring.claim()
    for col in ring.columns.values():
        col[i] = 0.0
    ring.columns["tick"][i, 0] = k
    ring.columns["time_s"][i, 0] = k * 1e-3
    ring.columns["cmd_V"][i] = 0.5
    ring.commit()


class Broken:
    def send(self, batch: dict) -> None:
        raise RuntimeError("viewer went away")


def test_taps_run_on_the_telemetry_thread_decimated_and_a_broken_sink_is_counted(tmp_path: Path) -> None:
    schema = record_schema(3, 1, 0)
    ring = TickRing(schema, 4096)
    events: deque = deque()
    rec = RecordingWriter(tmp_path, schema, {}, fsync=False)
    tel = Telemetry(ring, events=events, recorder=rec, rerun=Broken(), period_s=0.01, flush_s=0.05)
    seen: list[tuple[int, str]] = []
    tel.add_tap(lambda r: seen.append((int(r["tick"]), threading.current_thread().name)), every_n_ticks=100)
    tel.add_tap(lambda r: 1 / 0, every_n_ticks=500)  # a buggy subscriber
    tel.start()
    for k in range(1000):
        _push(ring, k)
        if k == 10:
            events.append((10, "safe_enter", "stale_sensor"))
        if k % 100 == 0:
            time.sleep(0.005)
    time.sleep(0.2)
    assert read_recording(tmp_path).n_ticks > 0  # flushed while running, before stop
    tel.stop()
    rec.close({})
    assert [t for t, _ in seen] == list(range(0, 1000, 100))
    assert {name for _, name in seen} == {"quakeloop-telemetry"}
    assert tel.sink_errors["rerun"] >= 1 and tel.sink_errors["tap"] == 2
    back = read_recording(tmp_path)
    assert back["tick"][:, 0].tolist() == list(range(1000)) and np.all(back["cmd_V"] == 0.5)
    assert back.events == [{"tick": 10, "kind": "safe_enter", "detail": "stale_sensor"}]
    assert ring.dropped == 0
