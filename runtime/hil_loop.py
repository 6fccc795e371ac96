"""One control tick, repeated: read -> update -> guard -> write -> publish (ros2_control's split).

``HILLoop`` owns the tick thread. Hardware sits behind two objects the drivers provide (typed in
``core.interfaces``): a *reader* (``SensorSource``: ``read(tick)`` takes what arrived since the last tick into its
state arrays ``tables`` without blocking; ``read_lockstep(tick, counter, timeout_s)`` waits for the plant's
frames of that tick) and a *writer* (``CommandSink``: ``write(cmd_V, counter, mode)``, raising BusError).
Controllers come from the ControllerSlot, whose pending swap is applied between ticks.

Every tick, real time and lockstep alike, is ``_tick``, top to bottom:

0. the boundary: a pending swap, shadow or rollback applied (``runtime.controller_slot``);
1. read: ``reader.read`` (every frame of the tick validated and applied in compiled code,
   ``drivers.frame_kernel.read_records``; a failed read is a bus fault); when the controller runs compiled (a
   ``RecordReader``, no shadow) only ``reader.receive`` here, and the same ``read_records`` runs first inside
   step 3's call; lockstep has read already (``read_lockstep``: waits for the tick's frames, the same compiled
   decode);
2. update: a Python controller's ``evaluate`` and the shadow's, if any (a compiled FIS is evaluated in step 3);
   a controller with ``sense_force`` (``core.interfaces.ForceSensing``) first gets the tick's measured damper
   forces (the reader's ``tables.force``), and its load cells' staleness is a stale-sensor fault (a controller on
   the accelerations alone never waits for a load cell);
3. guard + publish: ``runtime.fused_tick.tick_kernel``, one compiled call: (the read,) staleness, the FIS,
   the guard (faults, safe state, clamp, slew), the command frames and the ring row;
4. write: ``writer.send_encoded`` (the frames step 3 encoded; a writer without ``CommandTables``:
   ``writer.write(guard.out, tick, mode)``), the heartbeat, the bus health.

Nothing on the tick path allocates more than a few small objects, parses, logs to Rerun or waits on Zenoh: the
tick record goes into a preallocated ring (``runtime.ring``) that a telemetry thread drains. Exceptions from the
controller, the reader or the writer are caught *by type*, counted, recorded as events and turned into a guard
fault (safe state); the loop keeps its rate. A tick that starts more than ``stale_ticks`` periods after its
deadline (the process was stopped or starved) is a lost deadline: a fault, counted and recorded as an event.

Timing convention (same as ``analysis.simulation.simulate``): the command computed from tick k's
sensors is written with counter k and acts on the plant from tick k+1.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from core.errors import QuakeloopError
from core.interfaces import CommandSink, Controller, RecordReader, SensorSource
from drivers.frame_kernel import ERR_FRAMES, CommandTables
from drivers.health import BusHealth
from drivers.record_ring import RecordRing
from runtime.controller_slot import ControllerSlot
from runtime.fixed_rate import FixedRateScheduler, MonotonicClock, configure_realtime
from runtime.fused_tick import ENCODED, NOT_ENCODED, PLANT_ENDED, TickTables, record_schema, tick_kernel, warm
from runtime.guard import F_STALE, FAULT_NAMES, SafetyGuard
from runtime.ring import TickRing

log = logging.getLogger("quakeloop.runtime")

#: ticks between two throttled warnings of the same kind
WARN_EVERY_TICKS = 5000
#: other threads' GIL work (a deploy) starts this long after a tick's deadline: by then the tick's work is
#: done (a fraction of the period), and the loop sleeps for the rest of it
IDLE_AFTER_NS = 300_000
#: command frame modes (drivers.codec MODE_NORMAL / MODE_SAFE; repeated to keep the loop free of CAN imports)
MODE_NORMAL, MODE_SAFE = 0, 1

__all__ = ["HILLoop", "LoopCounters", "record_schema"]


@dataclass
class LoopCounters:
    """Faults the loop itself saw, by kind (the guard and the reader keep their own)."""

    controller_errors: int = 0
    shadow_errors: int = 0
    read_errors: int = 0
    write_errors: int = 0
    lockstep_timeouts: int = 0
    deadlines_lost: int = 0
    force_stale_ticks: int = 0  # ticks a force-sensing controller ran on a load cell older than stale_ticks
    errors_by_type: dict[str, int] = field(default_factory=dict)
    last_error: str = ""

    def count(self, where: str, exc: BaseException) -> None:
        key = f"{where}:{type(exc).__name__}"
        self.errors_by_type[key] = self.errors_by_type.get(key, 0) + 1
        self.last_error = f"{where}: {type(exc).__name__}: {exc}"


class HILLoop:
    """The fixed-rate (or lockstep) control loop against a reader/writer pair."""

    def __init__(self, reader: SensorSource, writer: CommandSink, slot: ControllerSlot, guard: SafetyGuard,
                 ring: TickRing, *, rate_hz: float, n_floors: int, n_dampers: int, lockstep: bool = False,
                 lockstep_timeout_s: float = 0.5, lockstep_give_up_s: float = 2.0,
                 lockstep_first_timeout_s: float = 120.0,
                 scheduler: FixedRateScheduler | None = None,
                 on_tick_done: Callable[[int], None] | None = None, health: BusHealth | None = None,
                 health_every_ticks: int = 10, heartbeat: Callable[[int, bool, int], None] | None = None,
                 heartbeat_every_ticks: int = 10) -> None:
        self.reader, self.writer, self.slot, self.guard, self.ring = reader, writer, slot, guard, ring
        self.rate_hz = float(rate_hz)
        self.dt_s = 1.0 / self.rate_hz
        self.n_floors, self.n_dampers = n_floors, n_dampers
        self.lockstep = lockstep
        self.lockstep_timeout_s = lockstep_timeout_s
        self.lockstep_give_up_s = lockstep_give_up_s
        self.lockstep_first_timeout_s = lockstep_first_timeout_s  # the plant may still be compiling its kernels
        self.sched = scheduler or FixedRateScheduler(round(1e9 / self.rate_hz), MonotonicClock())
        self._on_tick_done = on_tick_done
        self.health = health  # drivers.health.BusHealth: interface state, reopen after a fault
        self.health_every_ticks = max(1, health_every_ticks)
        self.heartbeat = heartbeat
        self.heartbeat_every_ticks = max(1, heartbeat_every_ticks)
        self.heartbeat_errors = 0
        self.counters = LoopCounters()
        self.events: deque[tuple[int, str, str]] = deque(maxlen=10_000)  # (tick, kind, detail)
        self.tick = -1
        self.ticks_run = 0
        self.bus_ok = True
        self.running = False
        self.stop_reason = ""
        self.realtime: dict[str, str] = {}
        self._stop = threading.Event()
        self._read_failing = False
        self._ctrl_failing = False
        self._force_stale = False
        self._senses_force = False  # the active controller reads the load cells (its sense_force)
        self.eval_hist_ns = self.sched.lateness.__class__()  # controller evaluate time histogram
        self.tick_hist_ns = self.sched.lateness.__class__()  # whole tick work time histogram
        self._was_safe = guard.safe  # a guard that starts safe (real time) is "arming", not an entry
        self._timeouts_in_row = 0
        self._silent_since_ns = 0
        self._frames_seen: int | None = None
        self._limit: int | None = None
        self._tick_us_col, self._eval_us_col = ring.offsets["tick_us"][0], ring.offsets["eval_us"][0]
        # the compiled tick's tables (kernel compiled before the run), and each requested controller's FIS table
        # built in the requesting thread (ControllerSlot.prepare), not on the swap tick
        # a writer that hands over its frame tables (CommandWriter) has its frames encoded inside the kernel and
        # sends them with send_encoded; any other CommandSink encodes in its write
        commands = getattr(writer, "tables", None)
        send_encoded = getattr(writer, "send_encoded", None)
        if not isinstance(commands, CommandTables) or send_encoded is None:
            commands = send_encoded = None
        self._send_encoded: Callable[[np.ndarray, bool], None] | None = send_encoded
        self._tables: TickTables = warm(reader.tables.table, guard, ring, n_floors, slot, commands,
                                        getattr(reader, "force_rows", ()))
        if not self._tables.encodes:
            self._send_encoded = None
        # a reader whose frames wait in a RecordRing it decodes with read_records (SensorReader) is read inside the
        # kernel on a tick whose controller runs there too: receive() here, then read and tick in one call
        self._records: RecordReader | None = reader if isinstance(reader, RecordReader) \
            and isinstance(getattr(reader, "ring", None), RecordRing) else None
        if self._records is not None:
            self._tables.set_receive_ring(self._records.ring)
        #: the reader's count of error frames its last read kept for the bus health (reported after the tick)
        self._error_frames = reader.tables.ints[ERR_FRAMES:ERR_FRAMES + 1]
        slot.prepare = self._tables.program
        self._program_of: Controller | None = None  # the controller whose FIS table _program is (None: not a FIS)
        self._program: np.ndarray | None = None
        self._nan_firing = np.full(self._tables.firing.shape, np.nan)

    # -- control ----------------------------------------------------------------------------------
    def stop(self, reason: str = "stopped") -> None:
        """Ask the loop to end after the current tick (any thread)."""
        self.stop_reason = self.stop_reason or reason
        self._stop.set()

    def run(self, n_ticks: int | None = None, *, fifo_priority: int | None = None,
            lock_memory: bool = False) -> None:
        """Run until n_ticks ticks have run (slots in real time), stop() is called, or lockstep gives up."""
        self.realtime = configure_realtime(fifo_priority, lock_memory)
        self._limit = n_ticks
        self.running = True
        self.sched.start()
        try:
            while not self._stop.is_set():
                if n_ticks is not None and self.tick + 1 >= n_ticks:
                    self.stop_reason = self.stop_reason or "done"
                    break
                if self.lockstep:
                    if not self._lockstep_tick():
                        break
                    continue
                timing = self.sched.wait_next()
                n_ticks = self._limit
                if n_ticks is not None and timing.tick >= n_ticks:
                    self.stop_reason = self.stop_reason or "done"
                    break
                if not self._tick(timing.tick, timing.lateness_ns, timing.overrun, timing.start_ns,
                                  timing.missed_slots):
                    break
        finally:
            self.running = False
            self.stop_reason = self.stop_reason or "stopped"

    def wait_idle(self) -> None:
        """Sleep the calling thread (any but the loop's) until IDLE_AFTER_NS after the loop's next deadline.

        Python work in another thread of this process takes the GIL from the loop, so the deploy service's
        own steps (decoding, the signature check, building the controller) overrun ticks when they run across
        a deadline. Started right after a tick's work, a step shorter than the rest of the period is done
        before the loop wakes again. Returns at once when the loop is not running in real time (lockstep is
        paced by the plant, not the clock).
        """
        if self.lockstep or not self.running:
            return
        period = self.sched.period_ns
        now = time.monotonic_ns()
        since = (now - self.sched.t0_ns - IDLE_AFTER_NS) % period
        time.sleep((period - since) / 1e9)

    def limit_to(self, n_ticks: int) -> None:
        """End the run at tick n_ticks (any thread), e.g. when the plant process died and will never say done."""
        self._limit = n_ticks if self._limit is None else min(self._limit, n_ticks)

    # -- one tick ---------------------------------------------------------------------------------
    def _lockstep_tick(self) -> bool:
        """Wait (bounded) for the plant's frames of the next tick; give up after lockstep_give_up_s of silence.

        A tick whose frames did not all arrive in time runs anyway (stale inputs: the guard decides), so a
        silent node or a dead plant drives the loop into its safe state rather than freezing it.
        """
        tick = self.tick + 1
        complete = False
        read_ok = True
        timeout_s = self.lockstep_first_timeout_s if self.ticks_run == 0 else self.lockstep_timeout_s
        t_wait = time.monotonic_ns()
        try:
            complete = self.reader.read_lockstep(tick, tick, timeout_s)
            self._read_failing = False
        except TimeoutError as exc:
            self._event(tick, "lockstep_timeout", str(exc))
            read_ok = False
        except (QuakeloopError, OSError) as exc:
            self._read_error(tick, exc)
            read_ok = False
        start = time.monotonic_ns()  # tick work starts when the frames are in (the wait is the plant's time)
        if self._plant_finished(tick):
            return False
        stale = not complete
        if stale:
            # waited lockstep_timeout_s (hundreds of periods) without the tick's frames: stale, whatever the age
            self.counters.lockstep_timeouts += 1
            frames = self.reader.frames  # any frame at all: the plant is alive, a node is not
            if frames != self._frames_seen:
                self._frames_seen = frames
                self._timeouts_in_row = 0
            if self._timeouts_in_row == 0:
                self._silent_since_ns = t_wait
            self._timeouts_in_row += 1
            if self._timeouts_in_row >= 2 and start - self._silent_since_ns >= self.lockstep_give_up_s * 1e9:
                self.stop_reason = "lockstep: no frames from the plant"
                self._event(tick, "stop", self.stop_reason)
                return False
            if not read_ok:  # the wait failed: what arrived meanwhile, as a real-time tick takes it
                read_ok = self._read(tick)
        else:
            self._timeouts_in_row = 0
            self._frames_seen = self.reader.frames
        return self._tick(tick, 0, False, start, 0, stale, read_ok)

    def _read(self, tick: int) -> bool:
        """The read stage: False when the reader failed (a bus fault for this tick)."""
        try:
            self.reader.read(tick)
        except (QuakeloopError, OSError) as exc:  # BusError: the interface is down, the socket failed
            self._read_error(tick, exc)
            return False
        self._read_failing = False
        return True

    def _receive(self, records: RecordReader, tick: int) -> bool:
        """The read stage's receive (what arrived into the reader's ring; the kernel decodes it): False when it
        failed (a bus fault for this tick)."""
        try:
            records.receive()
        except (QuakeloopError, OSError) as exc:
            self._read_error(tick, exc)
            return False
        self._read_failing = False
        return True

    def _read_error(self, tick: int, exc: BaseException) -> None:
        self.counters.read_errors += 1
        self.counters.count("read", exc)
        if not self._read_failing:  # one event per failing streak, the counter has the rest
            self._event(tick, "read_error", str(exc))
        self._read_failing = True

    def _plant_finished(self, tick: int) -> bool:
        """The simulated plant said done/aborted (its status frame): the run ends before this tick."""
        state = getattr(self.reader.plant_status, "state", "")
        if state not in ("done", "aborted"):
            return False
        self.stop_reason = f"plant {state}"
        self._event(tick, "stop", self.stop_reason)
        return True

    def _tick(self, tick: int, lateness_ns: int, overrun: bool, start_ns: int, missed_slots: int,
              stale: bool = False, lockstep_read_ok: bool | None = None) -> bool:
        """One tick, top to bottom: the boundary (a swap), read, update, guard + publish (one compiled call),
        write. lockstep_read_ok: lockstep read the tick's frames already (whether that read worked). False when
        the plant said done (the run ends before this tick)."""
        slot, guard, t = self.slot, self.guard, self._tables
        kind = slot.at_tick_boundary(tick, defer=True)
        if kind is not None:
            self._event(tick, kind, slot.active.hash or slot.active.controller.name)
        controller = slot.active.controller
        if controller is not self._program_of:  # a swap, rollback or a controller set directly: its table
            self._program, self._program_of = t.program(controller), controller
            self._senses_force = getattr(controller, "sense_force", None) is not None
        fis = self._program
        records = self._records
        # read: inside the compiled call when the controller runs there too (receive only here), else now
        read_in_kernel = lockstep_read_ok is None and fis is not None and records is not None \
            and slot.shadow is None
        if lockstep_read_ok is not None:
            read_ok = lockstep_read_ok
        elif read_in_kernel and records is not None:  # (read_in_kernel implies a records reader)
            read_ok = self._receive(records, tick)
            read_in_kernel = read_ok
        else:
            read_ok = self._read(tick)
            if self._plant_finished(tick):
                return self._ended(kind)
        streak = self.sched.overrun_streak
        if missed_slots or streak or stale or not self.bus_ok:
            faults = guard.fault_bits(0, self.bus_ok, streak, missed_slots)  # age: in the kernel
            if stale:
                faults |= F_STALE
        else:  # a healthy tick: fault_bits(0, True, 0, 0) is 0 (the streak threshold is >= 1)
            faults = 0
        # update: a compiled FIS runs inside the kernel; any other controller here
        t_eval = time.monotonic_ns()
        has_cmd = fis is None and read_ok and self._evaluate(tick, controller)
        if fis is None:
            firing = getattr(controller, "firing", None)
            t.firing[:] = firing if firing is not None and len(firing) == t.n_rules else self._nan_firing
        has_shadow = slot.shadow is not None and read_ok and self._evaluate_shadow()
        # guard + publish
        ring = self.ring
        buffer = ring.buffer
        row_i = ring.claim()
        sensors = self.reader.tables.table
        if read_in_kernel and records is not None and records.ring is not t.rx_ring:  # first such tick, or a new bus
            t.set_receive_ring(records.ring)
        senses_force = self._senses_force
        encoded = tick_kernel(tick, sensors, t.table, t.no_fis if fis is None else fis, fis is not None, has_cmd,
                              has_shadow, read_ok, senses_force, faults, guard.cfg.stale_ticks, buffer, row_i,
                              lateness_ns * 1e-3, overrun, slot.swaps, self.dt_s, t.encodes, read_in_kernel)
        if read_in_kernel and records is not None:
            if encoded == PLANT_ENDED and self._plant_finished(tick):
                return self._ended(kind)  # the claimed row is never committed
            if self._error_frames[0]:
                records.report_error_frames()
        if missed_slots > guard.cfg.stale_ticks:
            self._deadline_lost(tick, missed_slots, lateness_ns)
        if senses_force and read_ok:  # the kernel raised the force-stale fault on the load cells' age
            self._count_force_stale(tick, controller, int(t.force_age[0]))
        eval_ns = time.monotonic_ns() - t_eval
        self.tick = tick
        # write
        self._write(tick, guard.out, encoded)
        if guard.safe != self._was_safe:
            self._was_safe = guard.safe
            reasons = ",".join(n for b, n in FAULT_NAMES.items() if guard.safe_reason & b)
            if guard.safe:
                self._event(tick, "safe_enter", reasons)
            else:  # leaving the start-up safe state is arming, not the end of a fault
                self._event(tick, "safe_leave" if guard.entries else "armed", reasons)
        tick_ns = time.monotonic_ns() - start_ns
        if row_i >= 0:
            buffer[row_i, self._tick_us_col] = tick_ns * 1e-3
            buffer[row_i, self._eval_us_col] = eval_ns * 1e-3
            ring.commit()
        if kind is not None:
            slot.resolve_deferred()  # the swap's ack: after the tick's write, so its waiter runs while we sleep
        self.eval_hist_ns.add(eval_ns)
        self.tick_hist_ns.add(tick_ns)
        self.ticks_run += 1
        if self._on_tick_done is not None:
            self._on_tick_done(tick)
        return True

    def _ended(self, kind: str | None) -> bool:
        """The plant ended the run before this tick: a swap applied at its boundary is still answered."""
        if kind is not None:
            self.slot.resolve_deferred()
        return False

    def _deadline_lost(self, tick: int, missed_slots: int, lateness_ns: int) -> None:
        """More than stale_ticks periods passed without a tick: the guard goes safe (F_DEADLINE); said here."""
        self.counters.deadlines_lost += 1
        detail = f"{missed_slots} periods without a tick ({lateness_ns / 1e6:.1f} ms late): the process was stopped " \
                 "or starved; safe until the guard has seen healthy ticks again"
        self._event(tick, "deadline_lost", detail)
        log.warning("tick %d: %s", tick, detail)

    def _count_force_stale(self, tick: int, controller: Controller, force_age_ticks: int) -> None:
        """A force-sensing controller on a load cell older than stale_ticks (the kernel's fault; counted here,
        one event per streak)."""
        stale = force_age_ticks > self.guard.cfg.stale_ticks
        if stale:
            self.counters.force_stale_ticks += 1
            if not self._force_stale:
                self._event(tick, "force_stale", f"{controller.name} reads the damper forces: a load cell sent no "
                                                 f"valid frame for more than {self.guard.cfg.stale_ticks} ticks")
        self._force_stale = stale

    def _evaluate(self, tick: int, controller: Controller) -> bool:
        """A Python controller's command into the tick table (a force-sensing one given the tick's measured
        forces first); False when it raised (a guard fault)."""
        try:
            sense = getattr(controller, "sense_force", None)
            if sense is not None:
                sense(self.reader.tables.force)
            self._tables.cmd[:] = controller.evaluate(self.reader.tables.accel.copy())
            self._ctrl_failing = False
            return True
        except Exception as exc:  # noqa: BLE001 - any controller failure: count, record, go safe, keep running
            self.counters.controller_errors += 1
            self.counters.count("controller", exc)
            if self.counters.controller_errors % WARN_EVERY_TICKS == 1:
                log.warning("controller %s raised at tick %d: %s (%d so far)", self.slot.active.controller.name,
                            tick, exc, self.counters.controller_errors)
            if not self._ctrl_failing:  # one event per failing streak; the counters have every one
                self._event(tick, "controller_error", f"{type(exc).__name__}: {exc}")
            self._ctrl_failing = True
            return False

    def _evaluate_shadow(self) -> bool:
        """The shadow's command into the tick table (recorded, never applied); False when it raised."""
        try:
            shadow = self.slot.shadow
            if shadow is None:
                return False
            sense = getattr(shadow.controller, "sense_force", None)
            if sense is not None:
                sense(self.reader.tables.force)
            self._tables.shadow[:] = shadow.controller.evaluate(self.reader.tables.accel.copy())
            return True
        except Exception as exc:  # noqa: BLE001 - a failing shadow never touches the dampers; counted
            self.counters.shadow_errors += 1
            self.counters.count("shadow", exc)
            return False

    def _write(self, tick: int, out: np.ndarray, encoded: int = NOT_ENCODED) -> None:
        """Commands (mode safe while the guard is safe; encoded by the kernel, or by the writer's write), the
        heartbeat, and the bus health check."""
        ok = not self._read_failing  # a receive that failed this tick is a bus fault too
        why = "receive failed" if not ok else ""
        try:
            if encoded != NOT_ENCODED and self._send_encoded is not None:
                self._send_encoded(out, encoded == ENCODED)
            else:
                self.writer.write(out, tick, MODE_SAFE if self.guard.safe else MODE_NORMAL)
        except (QuakeloopError, OSError) as exc:  # BusError (send failed), FrameError (encode refused)
            ok = False
            why = str(exc)
            self.counters.write_errors += 1
            self.counters.count("write", exc)
        if self.heartbeat is not None and tick % self.heartbeat_every_ticks == 0 and ok:
            try:
                self.heartbeat(tick, self.guard.safe, self.guard.faults)
            except (QuakeloopError, OSError) as exc:  # BusError: the interface went down after the commands
                self.heartbeat_errors += 1
                self.counters.count("heartbeat", exc)
                ok = False
                why = str(exc)
        health = self.health
        if health is not None:
            if not ok or tick % self.health_every_ticks == 0:
                health.check()  # sysfs read: is the interface still up?
            if not health.ok:  # down, bus-off or failed: until reopened
                ok = False
                why = why or f"bus {health.state}"
                if health.try_reopen():  # rate-limited; rebinds reader/writer
                    self._event(tick, "bus_reopened", str(getattr(health, "spec", "")))
        if ok != self.bus_ok:  # one event per transition, whatever saw it first (read, write, health)
            self._event(tick, "bus_ok" if ok else "bus_fault", "reads and writes succeed again" if ok else why)
        self.bus_ok = ok

    def _event(self, tick: int, kind: str, detail: str) -> None:
        self.events.append((tick, kind, detail))

    # -- status (any thread) ----------------------------------------------------------------------
    def status(self) -> dict:
        """A consistent-enough snapshot for the deploy service / CLI (only reads ints and small dicts)."""
        active = self.slot.active
        shadow = self.slot.shadow
        reader_rejected = getattr(self.reader, "rejected", {})
        return {
            "tick": self.tick, "ticks_run": self.ticks_run, "running": self.running, "lockstep": self.lockstep,
            "rate_hz": self.rate_hz,
            "controller": {"name": active.controller.name, "hash": active.hash,
                           "meta": {k: v for k, v in active.meta.items() if isinstance(v, str | int | float)}},
            "shadow": None if shadow is None else {"name": shadow.controller.name, "hash": shadow.hash},
            "swaps": self.slot.swaps, "last_swap_tick": self.slot.last_swap_tick,
            "guard": self.guard.counters(),
            "faults": {"controller_errors": self.counters.controller_errors,
                       "shadow_errors": self.counters.shadow_errors, "read_errors": self.counters.read_errors,
                       "write_errors": self.counters.write_errors,
                       "lockstep_timeouts": self.counters.lockstep_timeouts,
                       "deadlines_lost": self.counters.deadlines_lost,
                       "force_stale_ticks": self.counters.force_stale_ticks,
                       "errors_by_type": dict(self.counters.errors_by_type), "last_error": self.counters.last_error,
                       "frames_rejected": self.reader.rejected_total,
                       "frames_rejected_by_reason": dict(reader_rejected) if isinstance(reader_rejected, dict)
                       else {}},
            "timing": self.timing(),
            "telemetry_dropped": self.ring.dropped,
            "realtime": dict(self.realtime),
        }

    def timing(self) -> dict:
        s = self.sched.stats()
        s["eval_us"] = self.eval_hist_ns.summary_us()
        s["tick_us"] = self.tick_hist_ns.summary_us()
        s["compiled_ticks"] = self.ticks_run  # every tick's update, guard and row: one runtime.fused_tick call
        if self.lockstep:
            s["ticks"] = self.ticks_run
        return s
