"""One control tick, repeated: read -> update -> guard -> write -> publish (ros2_control's split).

``HILLoop`` owns the tick thread. Hardware sits behind two duck-typed objects the drivers provide:
a *reader* (``poll(tick)`` drains CAN rx without blocking and returns a sensor snapshot with
``accel_mps2``, ``age_ticks``, ``fresh``, ``truth``; ``poll_lockstep(tick, counter, timeout_s)`` waits
for the plant's frames of that tick) and a *writer* (``write(cmd_V, counter)``, raising BusError).
Controllers come from the ControllerSlot, whose pending swap is applied between ticks. A snapshot may
also carry plain-Python forms the loop then prefers, to not build arrays only to read them back
(``drivers.sensors.SensorSnapshot``: ``oldest_age_ticks``, ``fresh_by_floor``, ``decoded_truth``).

Nothing on the tick path allocates more than a few small objects, parses, logs to Rerun or waits on
Zenoh: the tick record goes into a preallocated ring (``runtime.ring``) that a telemetry thread drains,
packed into its row with one ``struct.pack_into`` (``_publish``; field by field where a value is not a plain
number or array, ``_publish_numpy``).
Exceptions from the controller, the reader or the writer are caught *by type*, counted, recorded as
events and turned into a guard fault (safe state); the loop keeps its rate.

Healthy real-time ticks of the CAN drivers' reader and writer with a FIS controller run as one compiled call
(``runtime.fused_tick``: frames, FIS, guard clamp and slew, command payloads and the ring row); any tick with
something else to decide (a frame the inline decode refuses, a fault, the safe state, a swap, a shadow) goes
through ``_tick``, the reference path described above, from the point the compiled tick left it.

Timing convention (same as ``analysis.simulation.simulate``): the command computed from tick k's
sensors is written with counter k and acts on the plant from tick k+1.
"""

from __future__ import annotations

import itertools
import logging
import struct
import threading
import time
import weakref
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from core.errors import QuakeloopError
from runtime.controller_slot import ControllerSlot
from runtime.fixed_rate import FixedRateScheduler, MonotonicClock, configure_realtime
from runtime.guard import F_BUS, F_STALE, FAULT_NAMES, SafetyGuard
from runtime.ring import TickRing

log = logging.getLogger("quakeloop.runtime")

#: ticks between two throttled warnings of the same kind
WARN_EVERY_TICKS = 5000
#: other threads' GIL work (a deploy) starts this long after a tick's deadline: the tick's work (p50 ~0.1 ms,
#: p99 ~0.3 ms here) is done, and the loop sleeps for the rest of the period
IDLE_AFTER_NS = 300_000
#: command frame modes (drivers.codec MODE_NORMAL / MODE_SAFE; repeated to keep the loop free of CAN imports)
MODE_NORMAL, MODE_SAFE = 0, 1
#: HILLoop._fused_tick did the whole tick
FUSED_DONE = object()


def record_schema(n_floors: int, n_dampers: int, n_rules: int) -> dict[str, int]:
    """Fields of one tick record and their widths (fixed at deploy time; the ring is built from it)."""
    schema = {
        "tick": 1, "time_s": 1, "lateness_us": 1, "tick_us": 1, "eval_us": 1,
        "accel_mps2": n_floors, "age_ticks": 1, "fresh": 1,
        "cmd_raw_V": n_dampers, "cmd_V": n_dampers, "shadow_cmd_V": n_dampers,
        "faults": 1, "safe": 1, "overrun": 1, "rejected_total": 1, "controller_swaps": 1,
        "truth_ground_accel_mps2": 1, "truth_disp_m": n_floors, "truth_drift_m": n_floors,
        "truth_force_N": n_dampers,
    }
    if n_rules:
        schema["firing"] = n_rules
    return schema


def _max_age(snap: object) -> int:
    """Oldest floor's age in ticks: the snapshot's ``oldest_age_ticks`` where it has one (drivers.sensors), else
    from ``age_ticks`` (an int, or the max of a small array: tolist+max is ~10x np.max here)."""
    oldest = getattr(snap, "oldest_age_ticks", None)
    if oldest is not None:
        return int(oldest)
    age = snap.age_ticks  # type: ignore[attr-defined]
    if isinstance(age, np.ndarray):
        return int(max(age.tolist())) if age.size else 0
    return int(age)


def _complete(snap: object) -> bool:
    """All floors delivered a new frame this tick (every fresh flag set, or a plain bool); a snapshot's
    ``fresh_by_floor`` tuple where it has one (drivers.sensors), without building its ``fresh`` array."""
    flags = getattr(snap, "fresh_by_floor", None)
    if flags is not None:
        return all(flags)
    fresh = getattr(snap, "fresh", True)
    if isinstance(fresh, np.ndarray):
        return all(fresh.tolist())
    return bool(fresh)


def _plant_finished(snap: object) -> str:
    """'done'/'aborted' when the simulated plant said so (its status frame), else ''."""
    status = getattr(snap, "plant_status", None)
    state = getattr(status, "state", "")
    return state if state in ("done", "aborted") else ""


def _truth_field(truth: object, name: str) -> object:
    if truth is None:
        return None
    if isinstance(truth, dict):
        return truth.get(name)
    return getattr(truth, name, None)


@dataclass
class LoopCounters:
    """Faults the loop itself saw, by kind (the guard and the reader keep their own)."""

    controller_errors: int = 0
    shadow_errors: int = 0
    read_errors: int = 0
    write_errors: int = 0
    lockstep_timeouts: int = 0
    errors_by_type: dict[str, int] = field(default_factory=dict)
    last_error: str = ""

    def count(self, where: str, exc: BaseException) -> None:
        key = f"{where}:{type(exc).__name__}"
        self.errors_by_type[key] = self.errors_by_type.get(key, 0) + 1
        self.last_error = f"{where}: {type(exc).__name__}: {exc}"


class HILLoop:
    """The fixed-rate (or lockstep) control loop against a reader/writer pair."""

    def __init__(self, reader: object, writer: object, slot: ControllerSlot, guard: SafetyGuard,
                 ring: TickRing, *, rate_hz: float, n_floors: int, n_dampers: int, lockstep: bool = False,
                 lockstep_timeout_s: float = 0.5, lockstep_give_up_s: float = 2.0,
                 lockstep_first_timeout_s: float = 120.0,
                 scheduler: FixedRateScheduler | None = None, rejected: Callable[[], int] | None = None,
                 on_tick_done: Callable[[int], None] | None = None, health: object | None = None,
                 health_every_ticks: int = 10, heartbeat: Callable[[int, bool, int], None] | None = None,
                 heartbeat_every_ticks: int = 10, fused: bool = True) -> None:
        """fused: run healthy real-time ticks through runtime.fused_tick where reader, writer, guard, ring and
        controller allow it (False: every tick on the reference path, ``_tick``)."""
        self.reader, self.writer, self.slot, self.guard, self.ring = reader, writer, slot, guard, ring
        self.rate_hz = float(rate_hz)
        self.dt_s = 1.0 / self.rate_hz
        self.n_floors, self.n_dampers = n_floors, n_dampers
        self.lockstep = lockstep
        self.lockstep_timeout_s = lockstep_timeout_s
        self.lockstep_give_up_s = lockstep_give_up_s
        self.lockstep_first_timeout_s = lockstep_first_timeout_s  # the plant may still be compiling its kernels
        self.sched = scheduler or FixedRateScheduler(round(1e9 / self.rate_hz), MonotonicClock())
        self._rejected = rejected or (lambda: int(getattr(reader, "rejected_total", 0)))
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
        self.fused_ticks = 0
        self.bus_ok = True
        self.running = False
        self.stop_reason = ""
        self.realtime: dict[str, str] = {}
        self._stop = threading.Event()
        self._read_failing = False
        self._ctrl_failing = False
        self._n_rules = ring.schema.get("firing", 0)
        self._off = {name: a for name, (a, b) in ring.offsets.items()}  # scalar fields: their column
        self._sl = {name: slice(a, b) for name, (a, b) in ring.offsets.items()}
        truth_cols = [ring.offsets[k] for k in ("truth_ground_accel_mps2", "truth_disp_m", "truth_drift_m",
                                                "truth_force_N")]
        self._truth_span = np.concatenate([np.arange(a, b) for a, b in truth_cols])
        # the row packed in one call (struct.pack_into straight into the ring's block: ~1 us for ~40 fields,
        # against ~0.3 us a field for NumPy item and slice stores) where the ring has exactly this loop's schema
        # and is one C-contiguous float64 block; _publish_numpy writes any other ring, and any row with a value
        # that is not a plain number or (n,) array
        packable = (list(ring.schema.items()) == list(record_schema(n_floors, n_dampers, self._n_rules).items())
                    and ring.buffer.dtype == np.float64 and ring.buffer.flags.c_contiguous)
        # weak: the ring's block may be shared memory, which closes only once no view of it is left (ring.release)
        self._packed_buffer: Callable[[], np.ndarray | None] = weakref.ref(ring.buffer) if packable else lambda: None
        self._row = struct.Struct(f"={ring.width}d")
        self._row_bytes = 8 * ring.width
        self._floors_shape, self._dampers_shape, self._rules_shape = (n_floors,), (n_dampers,), (self._n_rules,)
        self._nan_floors = [np.nan] * n_floors
        self._nan_dampers = [np.nan] * n_dampers
        self._nan_rules = [np.nan] * self._n_rules
        self._nan_truth = [np.nan] * (1 + 2 * n_floors + n_dampers)
        self.eval_hist_ns = self.sched.lateness.__class__()  # controller evaluate time histogram
        self.tick_hist_ns = self.sched.lateness.__class__()  # whole tick work time histogram
        self._was_safe = guard.safe  # a guard that starts safe (real time) is "arming", not an entry
        self._timeouts_in_row = 0
        self._silent_since_ns = 0
        self._lockstep_stale = False
        self._frames_seen: int | None = None
        self._limit: int | None = None
        self._tick_us_col, self._eval_us_col = self._off["tick_us"], self._off["eval_us"]
        # healthy real-time ticks in one compiled call (runtime.fused_tick) where the parts are the ones it knows
        self._fused = None
        if fused and not lockstep and packable:
            from runtime.fused_tick import FusedPath  # the compiled tick knows the CAN drivers; the loop does not

            self._fused = FusedPath.build(reader, writer, guard, ring, self.dt_s)
            if self._fused is not None:  # tables built before the run, and for each requested controller
                self._fused.prepare(slot.active.controller)
                slot.prepare = self._fused.prepare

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
                else:
                    timing = self.sched.wait_next()
                    n_ticks = self._limit
                    if n_ticks is not None and timing.tick >= n_ticks:
                        self.stop_reason = self.stop_reason or "done"
                        break
                    if self._fused is not None:
                        snap = self._fused_tick(timing.tick, timing.lateness_ns, timing.overrun, timing.start_ns)
                        if snap is FUSED_DONE:
                            continue
                    else:
                        snap = self._poll(timing.tick)
                    finished = _plant_finished(snap) if snap is not None else ""
                    if finished:
                        self.stop_reason = f"plant {finished}"
                        self._event(timing.tick, "stop", self.stop_reason)
                        break
                    self._tick(timing.tick, snap, timing.lateness_ns, timing.overrun, timing.start_ns)
        finally:
            self.running = False
            self.stop_reason = self.stop_reason or "stopped"

    def wait_idle(self) -> None:
        """Sleep the calling thread (any but the loop's) until IDLE_AFTER_NS after the loop's next deadline.

        Python work in another thread of this process takes the GIL from the loop: measured with 10 deploys
        a second into a run, ticks overran 5-7x more often during the deploy service's own steps (decoding,
        the signature check, building the controller) than elsewhere. Started right after a tick, a step of
        under ~0.6 ms is done before the loop wakes again. Returns at once when the loop is not running in
        real time (lockstep is paced by the plant, not the clock).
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
        snap = None
        timeout_s = self.lockstep_first_timeout_s if self.ticks_run == 0 else self.lockstep_timeout_s
        t_wait = time.monotonic_ns()
        try:
            snap = self.reader.poll_lockstep(tick, tick, timeout_s)  # type: ignore[attr-defined]
        except TimeoutError as exc:
            self._event(tick, "lockstep_timeout", str(exc))
        except (QuakeloopError, OSError) as exc:
            self.counters.read_errors += 1
            self.counters.count("read", exc)
            self._event(tick, "read_error", str(exc))
        start = time.monotonic_ns()  # tick work starts when the frames are in (the wait is the plant's time)
        finished = _plant_finished(snap) if snap is not None else ""
        if finished:
            self.stop_reason = f"plant {finished}"
            self._event(tick, "stop", self.stop_reason)
            return False
        if snap is None or not _complete(snap):
            # waited lockstep_timeout_s (hundreds of periods) without the tick's frames: stale, whatever the age
            self._lockstep_stale = True
            self.counters.lockstep_timeouts += 1
            frames = getattr(self.reader, "frames", None)  # any frame at all: the plant is alive, a node is not
            if frames is not None and frames != self._frames_seen:
                self._frames_seen = frames
                self._timeouts_in_row = 0
            if self._timeouts_in_row == 0:
                self._silent_since_ns = t_wait
            self._timeouts_in_row += 1
            if self._timeouts_in_row >= 2 and start - self._silent_since_ns >= self.lockstep_give_up_s * 1e9:
                self.stop_reason = "lockstep: no frames from the plant"
                self._event(tick, "stop", self.stop_reason)
                return False
            if snap is None:
                snap = self._poll(tick)
        else:
            self._timeouts_in_row = 0
            self._lockstep_stale = False
            self._frames_seen = getattr(self.reader, "frames", None)
        self._tick(tick, snap, 0, False, start)
        return True

    def _poll(self, tick: int) -> object | None:
        try:
            snap = self.reader.poll(tick)  # type: ignore[attr-defined]
        except (QuakeloopError, OSError) as exc:  # BusError: the interface is down, the socket failed
            self._read_error(tick, exc)
            return None
        self._read_failing = False
        return snap

    def _read_error(self, tick: int, exc: BaseException) -> None:
        self.counters.read_errors += 1
        self.counters.count("read", exc)
        if not self._read_failing:  # one event per failing streak, the counter has the rest
            self._event(tick, "read_error", str(exc))
        self._read_failing = True

    def _fused_tick(self, tick: int, lateness_ns: int, overrun: bool, start_ns: int) -> object:
        """The tick through runtime.fused_tick: FUSED_DONE when it did the whole tick, else the snapshot (None
        after a failed read) from which ``_tick``, the reference path, takes the tick over."""
        fused, reader = self._fused, self.reader
        try:
            reader.receive()  # type: ignore[attr-defined]
        except (QuakeloopError, OSError) as exc:
            self._read_error(tick, exc)
            return None
        self._read_failing = False
        slot, guard, ring = self.slot, self.guard, self.ring
        control = None
        if not guard.safe and slot.shadow is None and not slot.pending:
            control = fused.control_for(slot.active.controller)  # type: ignore[union-attr]
        frames = reader.ring  # type: ignore[attr-defined]
        buffer = ring.buffer
        row_i = ring.next_index() if buffer is self._packed_buffer() else -1
        t_eval = time.monotonic_ns()
        r = fused.kernel(frames.array, frames.ctr, tick, fused.sensors,  # type: ignore[union-attr]
                         fused.no_control if control is None else control, control is not None,  # type: ignore[union-attr]
                         guard.cfg.stale_ticks, guard.fault_bits(0, self.bus_ok, self.sched.overrun_streak),
                         MODE_NORMAL, buffer, row_i, lateness_ns * 1e-3, overrun, self._rejected(), slot.swaps)
        eval_ns = time.monotonic_ns() - t_eval
        if r < fused.DONE:  # type: ignore[union-attr]
            # a frame for the reference path: it, then the rest as SensorReader.poll takes them
            if r == fused.REFER:  # type: ignore[union-attr]
                reader.accept_pending(tick)  # type: ignore[attr-defined]
            return reader._snapshot(tick)  # type: ignore[attr-defined]  # noqa: SLF001
        flags = r - fused.DONE  # type: ignore[union-attr]
        self.tick = tick
        guard.faults = 0  # what guard.apply leaves after a tick without faults
        guard.count_limits(flags)
        self._ctrl_failing = False
        self._write(tick, None)
        tick_ns = time.monotonic_ns() - start_ns
        if ring.claim() >= 0 and row_i >= 0:
            buffer[row_i, self._tick_us_col] = tick_ns * 1e-3
            buffer[row_i, self._eval_us_col] = eval_ns * 1e-3
            ring.commit()
        self.eval_hist_ns.add(eval_ns)
        self.tick_hist_ns.add(tick_ns)
        self.ticks_run += 1
        self.fused_ticks += 1
        if self._on_tick_done is not None:
            self._on_tick_done(tick)
        return FUSED_DONE

    def _tick(self, tick: int, snap: object | None, lateness_ns: int, overrun: bool, start_ns: int) -> None:
        """read (done by the caller) -> update -> guard -> write -> publish."""
        self.tick = tick
        kind = self.slot.at_tick_boundary(tick, defer=True)
        if kind is not None:
            self._event(tick, kind, self.slot.active.hash or self.slot.active.controller.name)
        guard = self.guard
        age = -1
        if snap is None:
            faults = F_STALE | F_BUS
            accel = None
        else:
            age = _max_age(snap)
            faults = guard.fault_bits(age, self.bus_ok, self.sched.overrun_streak)
            if self._lockstep_stale:
                faults |= F_STALE
            accel = snap.accel_mps2  # type: ignore[attr-defined]
        # update
        t_eval = time.monotonic_ns()
        cmd = self._evaluate(tick, accel)
        eval_ns = time.monotonic_ns() - t_eval
        # guard
        out = guard.apply(cmd, faults)
        # write
        self._write(tick, out)
        if guard.safe != self._was_safe:
            self._was_safe = guard.safe
            reasons = ",".join(n for b, n in FAULT_NAMES.items() if guard.safe_reason & b)
            if guard.safe:
                self._event(tick, "safe_enter", reasons)
            else:  # leaving the start-up safe state is arming, not the end of a fault
                self._event(tick, "safe_leave" if guard.entries else "armed", reasons)
        # publish
        shadow = self._evaluate_shadow(tick, accel)
        tick_ns = time.monotonic_ns() - start_ns
        self._publish(tick, snap, age, lateness_ns, overrun, eval_ns, tick_ns, cmd, out, shadow, faults | guard.faults)
        if kind is not None:
            self.slot.resolve_deferred()  # the swap's ack: after the tick's write, so its waiter runs while we sleep
        self.eval_hist_ns.add(eval_ns)
        self.tick_hist_ns.add(tick_ns)
        self.ticks_run += 1
        if self._on_tick_done is not None:
            self._on_tick_done(tick)

    def _write(self, tick: int, out: np.ndarray | None) -> None:
        """Commands (mode safe while the guard is safe; out None: the payloads the compiled tick encoded), the
        heartbeat, and the bus health check."""
        ok = not self._read_failing  # a receive that failed this tick is a bus fault too
        why = "receive failed" if not ok else ""
        try:
            if out is None:
                self.writer.send_encoded()  # type: ignore[attr-defined]
            else:
                self.writer.write(out, tick, MODE_SAFE if self.guard.safe else MODE_NORMAL)  # type: ignore[attr-defined]
        except (QuakeloopError, OSError) as exc:  # BusError (send failed), FrameError (encode refused)
            ok = False
            why = str(exc)
            self.counters.write_errors += 1
            self.counters.count("write", exc)
        if self.heartbeat is not None and tick % self.heartbeat_every_ticks == 0 and ok:
            try:
                self.heartbeat(tick, self.guard.safe, self.guard.faults)
            except (QuakeloopError, OSError) as exc:
                self.heartbeat_errors += 1
                self.counters.count("heartbeat", exc)
        health = self.health
        if health is not None:
            if not ok or tick % self.health_every_ticks == 0:
                health.check()  # type: ignore[attr-defined]  # sysfs read: is the interface still up?
            if not health.ok:  # type: ignore[attr-defined]  # down, bus-off or failed: until reopened
                ok = False
                why = why or f"bus {getattr(health, 'state', 'not ok')}"
                if health.try_reopen():  # type: ignore[attr-defined]  # rate-limited; rebinds reader/writer
                    self._event(tick, "bus_reopened", str(getattr(health, "spec", "")))
        if ok != self.bus_ok:  # one event per transition, whatever saw it first (read, write, health)
            self._event(tick, "bus_ok" if ok else "bus_fault", "reads and writes succeed again" if ok else why)
        self.bus_ok = ok

    def _evaluate(self, tick: int, accel: np.ndarray | None) -> np.ndarray | None:
        if accel is None:
            return None
        try:
            cmd = self.slot.active.controller.evaluate(accel)
            self._ctrl_failing = False
            return cmd
        except Exception as exc:  # noqa: BLE001 - any controller failure: count, record, go safe, keep running
            self.counters.controller_errors += 1
            self.counters.count("controller", exc)
            if self.counters.controller_errors % WARN_EVERY_TICKS == 1:
                log.warning("controller %s raised at tick %d: %s (%d so far)", self.slot.active.controller.name,
                            tick, exc, self.counters.controller_errors)
            if not self._ctrl_failing:  # one event per failing streak; the counters have every one
                self._event(tick, "controller_error", f"{type(exc).__name__}: {exc}")
            self._ctrl_failing = True
            return None

    def _evaluate_shadow(self, tick: int, accel: np.ndarray | None) -> np.ndarray | None:
        shadow = self.slot.shadow
        if shadow is None or accel is None:
            return None
        try:
            return shadow.controller.evaluate(accel)
        except Exception as exc:  # noqa: BLE001 - a failing shadow never touches the dampers; counted
            self.counters.shadow_errors += 1
            self.counters.count("shadow", exc)
            return None

    def _publish(self, tick: int, snap: object | None, age: int, lateness_ns: int, overrun: bool, eval_ns: int,
                 tick_ns: int, cmd: np.ndarray | None, out: np.ndarray, shadow: np.ndarray | None,
                 faults: int) -> None:
        """One row of the ring, written in place: packed in one call where it can be, else field by field."""
        ring = self.ring
        i = ring.claim()
        if i < 0:
            return
        buffer = ring.buffer
        if buffer is self._packed_buffer():
            values = self._row_values(tick, snap, age, lateness_ns, overrun, eval_ns, tick_ns, cmd, out, shadow,
                                      faults)
            if values is not None:
                try:
                    self._row.pack_into(buffer, i * self._row_bytes, *values)
                except struct.error:  # a value that is no number (None, complex): the NumPy writer's rules
                    self._publish_numpy(buffer[i], tick, snap, age, lateness_ns, overrun, eval_ns, tick_ns, cmd,
                                        out, shadow, faults)
                ring.commit()
                return
        self._publish_numpy(ring.buffer[i], tick, snap, age, lateness_ns, overrun, eval_ns, tick_ns, cmd, out,
                            shadow, faults)
        ring.commit()

    def _row_values(self, tick: int, snap: object | None, age: int, lateness_ns: int, overrun: bool, eval_ns: int,
                    tick_ns: int, cmd: np.ndarray | None, out: np.ndarray, shadow: np.ndarray | None,
                    faults: int) -> list | None:
        """The row in record_schema's order, the values _publish_numpy stores; None if a part is not a plain
        (n,) array (then _publish_numpy decides, as it always did). The array checks are inline: ~0.2 us a call
        saved six times a tick."""
        ndarray, floors, dampers = np.ndarray, self._floors_shape, self._dampers_shape
        if type(out) is not ndarray or out.shape != dampers:
            return None
        if cmd is None:
            cmd_v = self._nan_dampers
        elif type(cmd) is ndarray and cmd.shape == dampers:
            cmd_v = cmd.tolist()
        else:
            return None
        if shadow is None:
            shadow_v = self._nan_dampers
        elif type(shadow) is ndarray and shadow.shape == dampers:
            shadow_v = shadow.tolist()
        else:
            return None
        if snap is None:
            accel_v = self._nan_floors
            age_v: float = np.nan
            fresh_v = False
            truth_v: list | None = self._nan_truth
        else:
            accel = snap.accel_mps2  # type: ignore[attr-defined]
            if type(accel) is not ndarray or accel.shape != floors:
                return None
            accel_v = accel.tolist()
            age_v = age
            fresh_v = _complete(snap)
            # a drivers.sensors snapshot's truth as decoded (lists), without building its TruthFrame's arrays
            truth = getattr(snap, "decoded_truth", None) or getattr(snap, "truth", None)
            truth_v = self._nan_truth if truth is None else self._truth_values(truth)
            if truth_v is None:
                return None
        firing_v = self._nan_rules
        if self._n_rules:
            firing = getattr(self.slot.active.controller, "firing", None)
            if firing is not None and len(firing) == self._n_rules:
                if type(firing) is not ndarray or firing.shape != self._rules_shape:
                    return None
                firing_v = firing.tolist()
        return [tick, tick * self.dt_s, lateness_ns * 1e-3, tick_ns * 1e-3, eval_ns * 1e-3, *accel_v, age_v,
                fresh_v, *cmd_v, *out.tolist(), *shadow_v, faults, self.guard.safe, overrun, self._rejected(),
                self.slot.swaps, *truth_v, *firing_v]

    def _truth_values(self, truth: object) -> list | None:
        """ground, disp (the running sum of drift, as np.cumsum adds it), drift, force, from a TruthFrame or a
        reader's decoded truth (the same fields as lists of floats); None for a dict, a truth without drift (a
        displacement of its own) or a part that is neither a float list nor a plain float array of its width."""
        if isinstance(truth, dict):
            return None
        drift = getattr(truth, "drift_m", None)
        if type(drift) is list:
            if len(drift) != self.n_floors:
                return None
        elif type(drift) is np.ndarray and drift.shape == self._floors_shape and drift.dtype.kind == "f":
            drift = drift.tolist()
        else:
            return None
        force = getattr(truth, "force_N", None)
        if force is None:
            force = self._nan_dampers
        elif type(force) is list:
            if len(force) != self.n_dampers:
                return None
        elif type(force) is np.ndarray and force.shape == self._dampers_shape:
            force = force.tolist()
        else:
            return None
        ground = getattr(truth, "ground_accel_mps2", None)
        return [np.nan if ground is None else ground, *itertools.accumulate(drift), *drift, *force]

    def _publish_numpy(self, row: np.ndarray, tick: int, snap: object | None, age: int, lateness_ns: int,
                       overrun: bool, eval_ns: int, tick_ns: int, cmd: np.ndarray | None, out: np.ndarray,
                       shadow: np.ndarray | None, faults: int) -> None:
        """The row field by field through precomputed column offsets (~0.1-0.3 us a field): any ring, any value."""
        o = self._off
        row[o["tick"]] = tick
        row[o["time_s"]] = tick * self.dt_s
        row[o["lateness_us"]] = lateness_ns * 1e-3
        row[o["tick_us"]] = tick_ns * 1e-3
        row[o["eval_us"]] = eval_ns * 1e-3
        row[o["faults"]] = faults
        row[o["safe"]] = self.guard.safe
        row[o["overrun"]] = overrun
        row[o["rejected_total"]] = self._rejected()
        row[o["controller_swaps"]] = self.slot.swaps
        row[self._sl["cmd_V"]] = out
        row[self._sl["cmd_raw_V"]] = np.nan if cmd is None else cmd
        row[self._sl["shadow_cmd_V"]] = np.nan if shadow is None else shadow
        if snap is None:
            row[self._sl["accel_mps2"]] = np.nan
            row[o["age_ticks"]] = np.nan
            row[o["fresh"]] = 0
            truth = None
        else:
            row[self._sl["accel_mps2"]] = snap.accel_mps2  # type: ignore[attr-defined]
            row[o["age_ticks"]] = age
            row[o["fresh"]] = _complete(snap)
            truth = getattr(snap, "truth", None)
        self._publish_truth(row, truth)
        if self._n_rules:
            firing = getattr(self.slot.active.controller, "firing", None)
            row[self._sl["firing"]] = firing if firing is not None and len(firing) == self._n_rules else np.nan

    def _publish_truth(self, row: np.ndarray, truth: object) -> None:
        """Plant truth (simulation only). Displacement = cumulative drift, summed into the row in place."""
        sl = self._sl
        if truth is None:
            row[self._truth_span] = np.nan
            return
        v = _truth_field(truth, "ground_accel_mps2")
        row[self._off["truth_ground_accel_mps2"]] = np.nan if v is None else v
        v = _truth_field(truth, "force_N")
        row[sl["truth_force_N"]] = np.nan if v is None else v
        drift = _truth_field(truth, "drift_m")
        if drift is not None:
            row[sl["truth_drift_m"]] = drift
            np.cumsum(row[sl["truth_drift_m"]], out=row[sl["truth_disp_m"]])
        else:
            row[sl["truth_drift_m"]] = np.nan
            v = _truth_field(truth, "disp_m")
            row[sl["truth_disp_m"]] = np.nan if v is None else v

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
                       "errors_by_type": dict(self.counters.errors_by_type), "last_error": self.counters.last_error,
                       "frames_rejected": self._rejected(),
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
        s["compiled_ticks"] = self.fused_ticks  # ticks done whole by runtime.fused_tick (the rest: _tick)
        if self.lockstep:
            s["ticks"] = self.ticks_run
        return s
