"""The software plant on the CAN bus: it looks like the rig (accelerometer nodes, current drivers).

``PlantNode`` steps ``SimulatedPlant`` on a ground motion and, each tick, sends one accelerometer
frame per floor (absolute acceleration), one load-cell frame per damper that has one in the rig config
(the damper's measured force, as the rig's load-cell nodes do), plus the simulation-only truth frames
(drift, damper force, ground acceleration), and applies the damper commands it receives (the
current-driver dynamics are inside the Bouc-Wen truth model). A tick's truth and load-cell frames go
out before its accelerometer frames, so a reader that has every floor of a tick has its forces too.

Timing (the same as ``analysis.simulation.simulate`` with command_delay_ticks = 1): at sample k the
plant publishes y_k; the command computed from y_k (sent with y_k's counter) acts over the step
from k+1 to k+2; before any command arrives the plant applies 0 V.

Modes:
- real time: absolute deadlines (time.sleep to the next deadline, never a spin); at each deadline
  the plant drains rx (the latest command per damper wins), publishes y_k and advances with it.
- lockstep: no clock. After publishing y_k the plant blocks (recv with timeout) for the command
  frame of every damper with y_k's counter, then advances; so a HIL run is deterministic and equal
  sample for sample to ``simulate`` with the same controller.

Start handshake (lockstep; real time with ``wait_start``): the plant sends SIM_PLANT_STATUS
"waiting" every 0.1 s until a RUNTIME_HEARTBEAT arrives; that heartbeat's tick T becomes the
plant's tick of sample 0, so every frame's counter is (T + k) mod 256 = the runtime's tick, and the
status frames carry T + k. The run ends with SIM_PLANT_STATUS "done" (tick of the last sample), or
"aborted"; a heartbeat with state "stopped" ends it early.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import can
import numpy as np

from core.errors import BusError, ConfigError, FrameError
from drivers.codec import (
    PLANT_FLAG_CMD_TIMEOUT,
    PLANT_FLAG_LOCKSTEP,
    STATUS_SATURATED,
    CommandFrame,
    Frame,
    HeartbeatFrame,
    RigCodec,
)
from drivers.rig_config import RigConfig
from sim_plant.ground_motion import GroundMotion
from sim_plant.plant import SimulatedPlant, System, load_system

if TYPE_CHECKING:
    from sim_plant.effects import EffectSet

log = logging.getLogger("quakeloop.plant")

WAITING_STATUS_EVERY_S = 0.1


@dataclass
class PlantRunResult:
    """What happened in one run (printed by `quakeloop plant`, asserted by tests)."""

    state: str = "waiting"            # done | aborted | stopped
    reason: str = ""
    start_tick: int = 0
    samples: int = 0                  # samples published
    commands: int = 0                 # valid command frames applied
    rejected: dict[str, int] = field(default_factory=dict)
    cmd_timeouts: int = 0             # lockstep: waits for a command that timed out
    overruns: int = 0                 # real time: ticks that started more than one period late
    max_late_us: float = 0.0
    wall_s: float = 0.0
    last_cmd_V: list[float] = field(default_factory=list)

    def summary(self) -> str:
        rej = sum(self.rejected.values())
        return (f"plant {self.state}{' (' + self.reason + ')' if self.reason else ''}: {self.samples} samples "
                f"from tick {self.start_tick} in {self.wall_s:.2f} s, {self.commands} commands, {rej} rejected"
                f"{' ' + str(self.rejected) if rej else ''}, {self.cmd_timeouts} command timeouts, "
                f"{self.overruns} overruns, max late {self.max_late_us:.0f} us")


class PlantNode:
    """The simulated rig behind a python-can bus (socketcan vcan0, or the in-process virtual bus)."""

    def __init__(self, rig: RigConfig, bus: can.BusABC, system: System | None = None,
                 motion: GroundMotion | None = None, *, lockstep: bool = True, effects: EffectSet | None = None,
                 codec: RigCodec | None = None, lockstep_timeout_s: float = 2.0, max_cmd_timeouts: int = 3,
                 start_timeout_s: float = 60.0, wait_start: bool | None = None,
                 duration_s: float | None = None, phase_s: float | None = None,
                 fifo_priority: int | None = None) -> None:
        if motion is None:
            raise ConfigError("PlantNode needs a ground motion (sim_plant.ground_motion.load_record(...))")
        self.rig = rig
        self.bus = bus
        self.codec = codec or RigCodec(rig)
        nominal = system if system is not None else load_system(rig.system_path)
        if not np.isclose(nominal.dt_s * rig.rate_hz, 1.0):
            raise ConfigError(f"system {nominal.name} steps {nominal.dt_s} s but rig {rig.name} runs at "
                              f"{rig.rate_hz} Hz; they must agree")
        if nominal.damper_names != rig.damper_names:
            raise ConfigError(f"system {nominal.name} has dampers {nominal.damper_names}, rig {rig.name} drivers "
                              f"{rig.damper_names}; use the rig config of that system")
        self.effects = effects
        self.system = effects.apply_to_system(nominal) if effects is not None else nominal
        ag = motion.resampled(nominal.dt_s).accel_mps2
        n = len(ag) if duration_s is None else min(len(ag), int(round(duration_s * rig.rate_hz)) + 1)
        if n < 1:
            raise ConfigError(f"duration {duration_s} s leaves no samples of {motion.name}")
        self.motion = motion
        self._ag = ag[:n]
        self._ag_true = np.asarray(effects.ground_accel(self._ag), dtype=float) if effects is not None else self._ag
        self.lockstep = lockstep
        self.wait_start = lockstep if wait_start is None else wait_start
        self.lockstep_timeout_s = lockstep_timeout_s
        self.max_cmd_timeouts = max_cmd_timeouts
        self.start_timeout_s = start_timeout_s
        self.result = PlantRunResult(rejected={})
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._nd = rig.n_dampers
        self._nf = rig.n_floors
        self._load_cells = tuple(d for d, node in enumerate(rig.dampers) if node.force_can_id is not None)
        self._flags = PLANT_FLAG_LOCKSTEP if lockstep else 0
        period_s = 1.0 / rig.rate_hz
        #: real time: the plant samples this long after the runtime's start heartbeat arrived, every period
        #: (half a period by default): its frames land while the loop sleeps, not while it works, so the two
        #: never contend (for the GIL in one process, for a core in two) and the sensor-to-tick delay is steady
        self.phase_s = 0.5 * period_s if phase_s is None else float(phase_s)
        if not 0.0 <= self.phase_s < period_s:
            raise ConfigError(f"plant phase {self.phase_s} s must be in [0, {period_s}) (one period at "
                              f"{rig.rate_hz} Hz)")
        self.fifo_priority = fifo_priority
        self.realtime = ""

    @property
    def n_samples(self) -> int:
        return len(self._ag)

    # -- thread control ----------------------------------------------------------------------------
    def start_thread(self) -> threading.Thread:
        """Run in a daemon thread (in-process HIL on the virtual bus); join with stop() or wait()."""
        self._thread = threading.Thread(target=self.run, name="quakeloop-plant", daemon=True)
        self._thread.start()
        return self._thread

    def stop(self, timeout_s: float = 5.0) -> PlantRunResult:
        """Ask the run to end at the next tick and wait for the thread."""
        self._stop.set()
        return self.wait(timeout_s)

    def wait(self, timeout_s: float | None = None) -> PlantRunResult:
        if self._thread is not None:
            self._thread.join(timeout_s)
        return self.result

    # -- bus helpers -------------------------------------------------------------------------------
    def _send(self, msg: can.Message) -> None:
        try:
            self.bus.send(msg)
        except (can.CanError, OSError) as exc:
            raise BusError(f"plant: sending {msg.arbitration_id:#x} on {self.rig.can_channel} failed: {exc}") from exc

    def _recv(self, timeout_s: float) -> can.Message | None:
        try:
            return self.bus.recv(timeout=timeout_s)
        except (can.CanOperationError, OSError) as exc:
            raise BusError(f"plant: receive on {self.rig.can_channel} failed: {exc}") from exc

    def _decode(self, msg: can.Message) -> Frame | None:
        try:
            return self.codec.decode(msg)
        except FrameError as exc:
            reason = getattr(exc, "reason", "range")
            if reason != "unknown_id":  # the runtime may share the bus with anything in our id block
                self.result.rejected[reason] = self.result.rejected.get(reason, 0) + 1
            return None

    # -- the run -----------------------------------------------------------------------------------
    def run(self) -> PlantRunResult:
        """Wait for the start (if configured), play the whole motion, send the final status."""
        res = self.result
        t_start = time.monotonic()
        self._configure_realtime()
        try:
            plant = self._prepare()  # before announcing 'waiting': the first tick must not stall on numba
            self._start_ns = time.monotonic_ns()
            start = self._wait_for_start() if self.wait_start else 0
            if start is None:
                return self._finish("aborted" if not self._stop.is_set() else "stopped",
                                    "no runtime heartbeat" if not self._stop.is_set() else "stopped", 0)
            res.start_tick = start
            self._send(self.codec.encode_status(start, "running", self._flags))
            state, reason = self._play(start, plant)
            return self._finish(state, reason, start + max(res.samples - 1, 0))
        except BusError as exc:
            res.state, res.reason = "aborted", str(exc)
            log.error("%s", exc)
            return res
        finally:
            res.wall_s = time.monotonic() - t_start

    def _configure_realtime(self) -> None:
        """SCHED_FIFO for this thread when asked (in-process HIL under --rt: below the loop's priority, but
        above everything else, so the plant is never preempted by other work while it holds the GIL)."""
        if self.fifo_priority is None:
            self.realtime = "SCHED_OTHER (not requested)"
            return
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(self.fifo_priority))
            self.realtime = f"SCHED_FIFO priority {self.fifo_priority}"
        except (OSError, AttributeError) as exc:
            self.realtime = f"SCHED_OTHER (SCHED_FIFO refused: {exc})"

    def _finish(self, state: str, reason: str, tick: int) -> PlantRunResult:
        self.result.state, self.result.reason = state, reason
        flags = self._flags | (PLANT_FLAG_CMD_TIMEOUT if self.result.cmd_timeouts else 0)
        self._send(self.codec.encode_status(tick, "done" if state in ("done", "stopped") else "aborted", flags))
        return self.result

    def _wait_for_start(self) -> int | None:
        """Announce 'waiting' until a heartbeat arrives; its tick is the tick of sample 0."""
        deadline = time.monotonic() + self.start_timeout_s
        next_status = 0.0
        while not self._stop.is_set():
            now = time.monotonic()
            if now >= deadline:
                return None
            if now >= next_status:
                self._send(self.codec.encode_status(0, "waiting", self._flags))
                next_status = now + WAITING_STATUS_EVERY_S
            msg = self._recv(min(next_status, deadline) - now)
            frame = None if msg is None else self._decode(msg)
            if isinstance(frame, HeartbeatFrame) and frame.state != "stopped":
                self._start_ns = time.monotonic_ns()  # the runtime's tick `frame.tick` began just before
                return frame.tick
        return None

    def _prepare(self) -> SimulatedPlant:
        """The plant of this run, with numba's kernels compiled (or loaded) by a step on a scratch copy."""
        plant = SimulatedPlant(self.system)
        scratch = SimulatedPlant(self.system)
        scratch.outputs(np.zeros(self._nd))
        scratch.advance(0.0, 0.0, np.zeros((1, self._nd)))
        return plant

    def _play(self, start: int, plant: SimulatedPlant) -> tuple[str, str]:
        effects = self.effects
        codec, send = self.codec, self._send
        pending = np.zeros(self._nd)   # the command that acts over the next step (0 V before any arrives)
        ag, ag_true = self._ag, self._ag_true
        n_samples = len(ag)
        period_ns = round(1e9 / self.rig.rate_hz)
        t0 = self._start_ns + round(self.phase_s * 1e9)
        res = self.result
        for k in range(n_samples):
            if self._stop.is_set():
                return "stopped", "stop requested"
            tick = start + k
            if not self.lockstep:
                t0 += self._sleep_until(t0 + k * period_ns, period_ns)
                stop = self._drain_commands(pending)
                if stop:
                    return "stopped", "runtime heartbeat 'stopped'"
            # a copy: pending is overwritten by the command of this tick before the step uses `applied`
            applied = effects.commands(pending, k) if effects is not None else pending.copy()
            accel, drift, force = plant.outputs(applied)
            self._publish(codec, send, plant, tick, k, accel[0], drift[0], force[0])
            res.samples = k + 1
            if self.lockstep:
                status = self._await_commands(tick & 0xFF, pending)
                if status:
                    return status
            if k + 1 < n_samples:
                plant.advance(ag_true[k], ag_true[k + 1], np.asarray(applied)[None, :])
        res.last_cmd_V = [float(v) for v in pending]
        return "done", ""

    def _publish(self, codec: RigCodec, send: Callable[[can.Message], None], plant: SimulatedPlant, tick: int, k: int,
                 accel: np.ndarray, drift: np.ndarray, force: np.ndarray) -> None:
        """Truth and load cells first, then the accelerometers: a lockstep reader that has all floors has the
        tick's truth and measured forces too."""
        effects, nf = self.effects, self._nf
        ground = float(self._ag[k])
        if effects is not None:
            meas = effects.sensors(accel, k)
            disp = [effects.measure(f"disp_{j + 1}_m", float(plant.displacement_m[0, j]), k)
                    for j in range(nf)]
            drift = np.diff(np.asarray(disp), prepend=0.0)
            force = np.array([effects.measure(f"damper_{d}_force_N", float(force[j]), k)
                              for j, d in enumerate(self.rig.damper_names)])
            ground = float(effects.measure("ground_accel_mps2", ground, k))
        else:
            meas = accel
        for msg in codec.encode_truth(tick, drift[:nf], force, ground):
            send(msg)
        for d in self._load_cells:
            f = float(force[d])
            if f == f:
                send(codec.encode_force(d, f, tick))
            else:  # a collapsed model: the load cell reports saturation (the reader refuses it, reason range)
                send(codec.encode_force(d, 0.0, tick, STATUS_SATURATED))
        for i in range(nf):
            send(codec.encode_accel(i, float(meas[i]), tick))

    def _sleep_until(self, deadline_ns: int, period_ns: int) -> int:
        """Sleep to an absolute deadline; returns the shift (ns) to apply to the schedule.

        More than a period late (an overrun) the schedule is re-anchored by whole periods instead of
        bursting through the missed ticks: the plant's time must not run faster than the wall clock, and
        its phase to the runtime's ticks (``phase_s``) is kept.
        """
        now = time.monotonic_ns()
        if deadline_ns > now:
            time.sleep((deadline_ns - now) * 1e-9)  # clock_nanosleep on Linux; no spinning
            return 0
        late_ns = now - deadline_ns
        self.result.max_late_us = max(self.result.max_late_us, late_ns / 1e3)
        if late_ns > period_ns:
            self.result.overruns += 1
            return (late_ns // period_ns) * period_ns  # whole periods: the phase to the runtime's ticks stays
        return 0

    def _apply(self, frame: CommandFrame, pending: np.ndarray) -> None:
        pending[frame.damper_index] = frame.cmd_V
        self.result.commands += 1

    def _drain_commands(self, pending: np.ndarray) -> bool:
        """Real time: take every command that arrived (the latest per damper wins); True on 'stopped'."""
        msg = self._recv(0.0)
        while msg is not None:
            frame = self._decode(msg)
            if isinstance(frame, CommandFrame):
                self._apply(frame, pending)
            elif isinstance(frame, HeartbeatFrame) and frame.state == "stopped":
                return True
            msg = self._recv(0.0)
        return False

    def _await_commands(self, counter: int, pending: np.ndarray) -> tuple[str, str] | None:
        """Lockstep: block until every damper's command with this counter arrived (or time out)."""
        got = [False] * self._nd
        new = pending.copy()
        deadline = time.monotonic() + self.lockstep_timeout_s
        while not all(got):
            remaining = deadline - time.monotonic()
            msg = self._recv(max(remaining, 0.0)) if remaining > 0 else None
            if msg is None:
                self.result.cmd_timeouts += 1
                if self.result.cmd_timeouts >= self.max_cmd_timeouts:
                    return "aborted", (f"no command with counter {counter} within {self.lockstep_timeout_s} s "
                                       f"({self.result.cmd_timeouts} timeouts)")
                break  # hold the previous command for the missing dampers
            frame = self._decode(msg)
            if isinstance(frame, CommandFrame) and frame.counter == counter:
                new[frame.damper_index] = frame.cmd_V
                if not got[frame.damper_index]:
                    self.result.commands += 1
                got[frame.damper_index] = True
            elif isinstance(frame, HeartbeatFrame) and frame.state == "stopped":
                return "stopped", "runtime heartbeat 'stopped'"
            if self._stop.is_set():
                return "stopped", "stop requested"
        pending[:] = new
        return None
