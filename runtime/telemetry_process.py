"""The recording and Rerun sinks in a child process, draining a tick ring in shared memory.

Why a process: Rerun's batching and the recording's chunk writes are Python and Rust work that holds
the GIL in long stretches (and Rerun's own threads compete for the cores). In the loop's process that
work delays the tick thread's wake-up by whole periods (``bench/bench_loop.py --compare-thread`` measures
both layouts in one run). Here the tick thread writes its record into shared memory exactly
as into the in-process ring (no lock, no syscall, no pickling) and a child process, which shares no GIL
with it, drains it every ``period_s`` into the recording (``runtime.recording``) and Rerun
(``runtime.rerun_view``).

The child is ``runtime.telemetry_process`` started by ``core.isolated_child`` (nothing from the cwd is
imported; not multiprocessing's spawn, which re-imports the caller's main script: a lab's unguarded
script would run twice). Control goes over a socket pair:
events (rare) from the parent's telemetry thread, ``stop`` at the end. The child reports ``ready``
(with the Rerun URL) after its sinks opened, or ``error`` with the message of the exception that
stopped it (e.g. a bad ``--rerun`` mode), which the parent raises.

Crash safety is better than in-process: when the runtime dies (even ``kill -9``) the child sees its
parent gone, drains what the ring holds, flushes and closes the recording, then exits.
"""

from __future__ import annotations

import logging
import os
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from multiprocessing import resource_tracker
from multiprocessing.connection import Connection
from multiprocessing.shared_memory import SharedMemory
from pathlib import Path
from typing import Any

from core.errors import QuakeloopError, UsageError
from core.isolated_child import module_argv
from runtime.fixed_rate import children_at_normal_priority
from runtime.ring import TickRing, shared_size_bytes

log = logging.getLogger("quakeloop.runtime")

#: seconds the parent waits for the child to open its sinks (imports numpy, and rerun when asked)
START_TIMEOUT_S = 120.0


@dataclass
class SinkConfig:
    """What the child opens: picklable, so it crosses the spawn boundary."""

    record_dir: str | None = None
    run_meta: dict = field(default_factory=dict)
    fsync: bool = True
    rerun: list[str] | None = None          # ["save", FILE] | ["serve"] | ["connect", URL] | ["spawn"]
    rerun_kwargs: dict = field(default_factory=dict)
    period_s: float = 0.05
    flush_s: float = 0.2


class TelemetryProcessError(QuakeloopError, RuntimeError):
    """The telemetry child could not start or stopped with an error."""


class TelemetryProcess:
    """Parent side: owns the shared ring (``ring``, which the tick thread fills) and the child."""

    def __init__(self, schema: Mapping[str, int], capacity: int, sinks: SinkConfig) -> None:
        self.schema = {k: int(v) for k, v in schema.items()}
        self.capacity = int(capacity)
        self.sinks = sinks
        with children_at_normal_priority():  # the first SharedMemory starts multiprocessing's resource tracker
            self._shm = SharedMemory(create=True, size=shared_size_bytes(self.schema, self.capacity))
        self.ring = TickRing(self.schema, self.capacity, shared=self._shm, fresh=True)
        self._proc: subprocess.Popen | None = None
        self._conn: Connection | None = None
        self.info: dict = {}
        self.stats: dict = {}
        self.closed = False

    @property
    def pid(self) -> int | None:
        return None if self._proc is None else self._proc.pid

    @property
    def rerun_url(self) -> str:
        return str(self.info.get("rerun_url", ""))

    def start(self, timeout_s: float = START_TIMEOUT_S) -> None:
        """Start the child and wait until its sinks are open; raises the child's error."""
        ours, theirs = socket.socketpair()
        try:
            with children_at_normal_priority():
                self._proc = subprocess.Popen(module_argv("runtime.telemetry_process", str(theirs.fileno())),
                                              pass_fds=(theirs.fileno(),), stdin=subprocess.DEVNULL)
        except OSError as exc:
            ours.close()
            self._cleanup()
            raise TelemetryProcessError(f"could not start the telemetry process ({sys.executable}): {exc}") from exc
        finally:
            theirs.close()
        self._conn = Connection(ours.detach())
        try:
            self._conn.send(("open", {"shm": self._shm.name, "schema": self.schema, "capacity": self.capacity,
                                      "sinks": self.sinks}))
            deadline = time.monotonic() + timeout_s
            while not self._conn.poll(0.1):
                if self._proc.poll() is not None:
                    raise TelemetryProcessError(f"the telemetry process exited with code {self._proc.returncode} "
                                                "before it was ready (its stderr is above)")
                if time.monotonic() > deadline:
                    raise TelemetryProcessError(f"the telemetry process was not ready within {timeout_s:.0f} s")
            kind, payload = self._conn.recv()
        except (EOFError, OSError) as exc:
            self._abort()
            raise TelemetryProcessError(f"the telemetry process went away while starting: {exc}") from exc
        except TelemetryProcessError:
            self._abort()
            raise
        if kind == "error":
            self._abort()
            exc_type = UsageError if payload.get("type") == "UsageError" else TelemetryProcessError
            raise exc_type(payload.get("message", "telemetry process failed"))
        self.info = dict(payload)

    def _abort(self) -> None:
        if self._proc is not None and self._proc.poll() is None:
            self._proc.kill()
            self._proc.wait(10)
        self._cleanup()

    def send_events(self, events: list[tuple[int, str, str]]) -> None:
        """Events for the recording's events.jsonl (from the parent's telemetry thread)."""
        if events and not self.closed and self._conn is not None:
            try:
                self._conn.send(("events", [(int(t), str(k), str(d)) for t, k, d in events]))
            except (BrokenPipeError, OSError) as exc:
                log.warning("telemetry process gone; %d event(s) not recorded: %s", len(events), exc)

    def stop(self, timeout_s: float = 60.0) -> dict:
        """Drain what is left, close the sinks, end the child; returns its statistics."""
        if self.closed:
            return self.stats
        self.closed = True
        if self._conn is None or self._proc is None:
            return self.stats
        try:
            self._conn.send(("stop", None))
            if self._conn.poll(timeout_s):
                kind, payload = self._conn.recv()
                self.stats = dict(payload) if kind == "stats" else {"error": payload}
            else:
                self.stats = {"error": f"no answer within {timeout_s:.0f} s"}
        except (BrokenPipeError, EOFError, OSError) as exc:
            self.stats = {"error": f"telemetry process gone: {exc}"}
        try:
            self._proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            log.warning("telemetry process did not exit; killing it")
            self._proc.kill()
            self._proc.wait(5)
        self._cleanup()
        if "error" in self.stats:
            log.warning("telemetry process: %s", self.stats["error"])
        return self.stats

    def _cleanup(self) -> None:
        self.closed = True
        if self._conn is not None:
            self._conn.close()
        self.ring.release()
        self._shm.close()
        try:
            self._shm.unlink()
        except FileNotFoundError:
            pass


# -- the child ------------------------------------------------------------------------------------------
def child_main(conn: Connection) -> None:
    """Entry point of the child: open the sinks, drain until told to stop or the parent is gone."""
    from runtime.fixed_rate import normal_scheduling

    normal_scheduling()  # inherited SCHED_FIFO from a --rt runtime: the sinks run at normal priority
    parent = os.getppid()
    _kind, spec = conn.recv()
    schema, capacity, sinks = spec["schema"], spec["capacity"], spec["sinks"]
    shm = SharedMemory(name=spec["shm"])
    # the parent created (and will unlink) the block; without this the child's tracker would warn or unlink it
    resource_tracker.unregister(shm._name, "shared_memory")  # type: ignore[attr-defined]  # private: what was registered
    ring = TickRing(schema, capacity, shared=shm, fresh=False)
    try:
        drainer = _Drainer(ring, sinks)
    except Exception as exc:  # noqa: BLE001 - any failure to open a sink goes back to the parent, named
        conn.send(("error", {"type": type(exc).__name__, "message": str(exc)}))
        ring.release()
        shm.close()
        return
    conn.send(("ready", {"rerun_url": drainer.rerun_url, "pid": os.getpid()}))
    reason = drainer.serve(conn, parent)
    stats = drainer.close()
    stats["end"] = reason
    try:
        conn.send(("stats", stats))
    except (BrokenPipeError, OSError):
        pass  # the parent is gone; the recording is closed and readable
    ring.release()
    shm.close()


class _Drainer:
    """The sinks and the drain loop of the child."""

    def __init__(self, ring: TickRing, sinks: SinkConfig) -> None:
        from runtime.recording import RecordingWriter

        self.ring, self.cfg = ring, sinks
        self.recorder = (RecordingWriter(Path(sinks.record_dir), ring.schema, sinks.run_meta, fsync=sinks.fsync)
                         if sinks.record_dir else None)
        self.sink = None
        self.rerun_url = ""
        if sinks.rerun:
            from runtime.rerun_view import RerunSink

            self.sink = RerunSink(sinks.rerun[0], sinks.rerun[1] if len(sinks.rerun) > 1 else None,
                                  **sinks.rerun_kwargs)
            self.rerun_url = self.sink.url
        self.rows = 0
        self.batches = 0
        self.busy_s = 0.0
        self.sink_errors = {"recording": 0, "rerun": 0}
        self.last_error = ""

    def serve(self, conn: Connection, parent: int) -> str:
        next_flush = time.monotonic() + self.cfg.flush_s
        while True:
            try:
                ready = conn.poll(self.cfg.period_s)
                msg = conn.recv() if ready else None
            except (EOFError, OSError):
                return "parent gone (pipe closed)"
            if msg is not None:
                kind, payload = msg
                if kind == "events":
                    if (recorder := self.recorder) is not None:
                        self._guarded("recording", lambda p: recorder.append_events(p), payload)
                    if (sink := self.sink) is not None:
                        self._guarded("rerun", lambda p: sink.log_events(p), payload)
                elif kind == "stop":
                    return "stop"
            self.drain()
            if time.monotonic() >= next_flush:
                self._flush()
                next_flush = time.monotonic() + self.cfg.flush_s
            if os.getppid() != parent:
                return "parent gone"

    def drain(self) -> None:
        t0 = time.perf_counter()
        batch = self.ring.drain()
        if batch is not None:
            self.rows += len(batch["tick"])
            self.batches += 1
            if (recorder := self.recorder) is not None:
                self._guarded("recording", lambda b: recorder.append(b), batch)
            if (sink := self.sink) is not None:
                self._guarded("rerun", lambda b: sink.send(b), batch)
        self.busy_s += time.perf_counter() - t0

    def _flush(self) -> None:
        if (recorder := self.recorder) is not None:
            self._guarded("recording", lambda _: recorder.flush(), None)

    def _guarded(self, name: str, fn: Callable[[Any], object], arg: object) -> None:
        """Run one sink call; the lookup of the sink's method is inside fn, so a sink without it is counted too."""
        try:
            fn(arg)
        except Exception as exc:  # noqa: BLE001 - a broken sink is counted; draining goes on
            self.sink_errors[name] += 1
            self.last_error = f"{name}: {type(exc).__name__}: {exc}"
            if self.sink_errors[name] in (1, 10, 100, 1000):
                log.warning("telemetry %s sink failed (%d times): %s", name, self.sink_errors[name], self.last_error)

    def close(self) -> dict:
        self.drain()
        if (recorder := self.recorder) is not None:
            self._guarded("recording", lambda _: recorder.close(None), None)
        if (sink := self.sink) is not None:
            self._guarded("rerun", lambda _: sink.close(), None)
        return {"rows": self.rows, "batches": self.batches, "sink_errors": dict(self.sink_errors),
                "busy_s": round(self.busy_s, 3), "last_error": self.last_error, "pid": os.getpid()}


if __name__ == "__main__":
    child_main(Connection(int(sys.argv[1])))
