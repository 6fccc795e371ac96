"""The telemetry thread: drains the tick ring into the recording, Rerun and subscriber taps.

The tick thread only ever pushes into the ring (``runtime.ring``); everything slow happens here, every
``period_s`` (20 ms: batches of ~20 ticks at 1 kHz, large enough that Rerun's per-call cost is paid per
batch, small enough that the live view is smooth). The recording gets a chunk every ``flush_s``.
Taps (the deploy service's decimated tick stream, ``add_tap(callback, every_n_ticks)``) are called
here with one small dict per selected tick, never from the tick thread. A sink that raises is counted
and reported, and the thread keeps draining, so the ring never backs up because of a broken viewer.

With ``process=`` (a ``runtime.telemetry_process.TelemetryProcess``, the default of real-time runs)
the recording and Rerun live in a child process that drains the shared ring; this thread then only
forwards events to it and *peeks* at the ring for the taps (a second reader that consumes nothing).
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from runtime.recording import RecordingWriter
from runtime.ring import TickRing

if TYPE_CHECKING:  # the hints only: a loop without these sinks needs neither module
    from runtime.rerun_view import RerunSink
    from runtime.telemetry_process import TelemetryProcess

log = logging.getLogger("quakeloop.runtime")


@dataclass
class _Tap:
    callback: Callable[[dict], None]
    every_n_ticks: int
    errors: int = 0


class Telemetry:
    """Owns the consumer side of the ring; start() / stop() around the loop's run."""

    def __init__(self, ring: TickRing, *, events: deque | None = None, recorder: RecordingWriter | None = None,
                 rerun: RerunSink | None = None, period_s: float = 0.02, flush_s: float = 0.2,
                 process: TelemetryProcess | None = None) -> None:
        if process is not None and (recorder is not None or rerun is not None):
            raise ValueError("with a telemetry process the recording and Rerun belong to the process")
        self.ring = ring
        self.process = process
        self.process_stats: dict = {}
        self._peek_from = 0
        self.events = events
        self.recorder = recorder
        self.rerun = rerun
        self.period_s = period_s
        self.flush_s = flush_s
        self._taps: list[_Tap] = []
        self._taps_lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.rows = 0
        self.batches = 0
        self.sink_errors: dict[str, int] = {"recording": 0, "rerun": 0, "tap": 0}
        self.last_error = ""
        self.busy_s = 0.0

    def add_tap(self, callback: Callable[[dict], None], every_n_ticks: int = 100) -> None:
        """Call callback(record) from this thread for every tick with tick % every_n_ticks == 0."""
        if every_n_ticks < 1:
            raise ValueError("every_n_ticks must be >= 1")
        with self._taps_lock:
            self._taps.append(_Tap(callback, int(every_n_ticks)))

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="quakeloop-telemetry", daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float = 30.0) -> None:
        """End the thread after it drained what is left and flushed (taps stay on the telemetry thread);
        then end the telemetry process, if any (it drains the rest of the ring and closes its sinks)."""
        self._stop.set()
        if self._thread is not None and self._thread.is_alive():
            self._thread.join(timeout_s)
            if self._thread.is_alive():
                log.warning("telemetry thread did not finish within %.0f s; draining from %s", timeout_s,
                            threading.current_thread().name)
                self._drain_once()
                self._flush_recording()
        else:
            self._drain_once()
            self._flush_recording()
        if self.process is not None and not self.process.closed:
            self.process_stats = self.process.stop()

    def _run(self) -> None:
        next_flush = time.monotonic() + self.flush_s
        while not self._stop.wait(self.period_s):
            self._drain_once()
            if time.monotonic() >= next_flush:
                self._flush_recording()
                next_flush = time.monotonic() + self.flush_s
        self._drain_once()  # the loop has ended: the last records, then the last flush
        self._flush_recording()

    def _drain_once(self) -> None:
        t0 = time.perf_counter()
        events = self._pop_events()
        if self.process is not None:  # the child drains the ring; here: its events, and the taps
            self.process.send_events(events)
            with self._taps_lock:
                tapped = bool(self._taps)
            if tapped:
                self._peek_from, batch = self.ring.peek_since(self._peek_from, self.ring.capacity // 2)
                if batch is not None:
                    self._call_taps(batch)
            self.busy_s += time.perf_counter() - t0
            return
        batch = self.ring.drain()
        if self.recorder is not None and events:
            self._guarded("recording", self.recorder.append_events, events)
        if (rerun := self.rerun) is not None and events:
            # the method looked up inside the guard: a sink without it is a broken sink, counted, not a dead thread
            self._guarded("rerun", lambda ev: rerun.log_events(ev), events)
        if batch is not None:
            self.rows += len(batch["tick"])
            self.batches += 1
            if self.recorder is not None:
                self._guarded("recording", self.recorder.append, batch)
            if self.rerun is not None:
                self._guarded("rerun", self.rerun.send, batch)
            self._call_taps(batch)
        self.busy_s += time.perf_counter() - t0

    def _pop_events(self) -> list:
        out = []
        if self.events is not None:
            while self.events:
                out.append(self.events.popleft())
        return out

    def _call_taps(self, batch: dict[str, np.ndarray]) -> None:
        with self._taps_lock:
            taps = list(self._taps)
        if not taps:
            return
        ticks = batch["tick"][:, 0].astype(np.int64)
        for tap in taps:
            for k in np.flatnonzero(ticks % tap.every_n_ticks == 0):
                record = {name: (float(col[k, 0]) if col.shape[1] == 1 else col[k].tolist())
                          for name, col in batch.items()}
                try:
                    tap.callback(record)
                except Exception as exc:  # noqa: BLE001 - a subscriber's bug must not stop telemetry
                    tap.errors += 1
                    self._count("tap", exc)

    def _guarded(self, sink: str, fn: Callable, arg: object) -> None:
        try:
            fn(arg)
        except Exception as exc:  # noqa: BLE001 - a broken sink is counted; draining goes on
            self._count(sink, exc)

    def _count(self, sink: str, exc: BaseException) -> None:
        self.sink_errors[sink] += 1
        self.last_error = f"{sink}: {type(exc).__name__}: {exc}"
        if self.sink_errors[sink] in (1, 10, 100, 1000) or self.sink_errors[sink] % 10_000 == 0:
            log.warning("telemetry %s sink failed (%d times): %s", sink, self.sink_errors[sink], self.last_error)

    def _flush_recording(self) -> None:
        if (recorder := self.recorder) is not None:
            self._guarded("recording", lambda _: recorder.flush(), None)

    def stats(self) -> dict:
        if self.process is not None:
            child = dict(self.process_stats)
            return {"where": "process", "rows": child.get("rows", 0), "batches": child.get("batches", 0),
                    "dropped": self.ring.dropped, "sink_errors": {**child.get("sink_errors", {}),
                                                                  "tap": self.sink_errors["tap"]},
                    "busy_s": child.get("busy_s", 0.0), "relay_busy_s": round(self.busy_s, 3),
                    **({"error": child["error"]} if "error" in child else {})}
        return {"where": "thread", "rows": self.rows, "batches": self.batches, "dropped": self.ring.dropped,
                "sink_errors": dict(self.sink_errors), "busy_s": round(self.busy_s, 3)}
