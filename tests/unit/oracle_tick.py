"""A pure-Python HIL tick, written on its own, as the oracle of the loop's tick (runtime.hil_loop + fused_tick).

It shares no code with what it checks: frames are decoded by ``RigCodec.decode`` (not the compiled
``accept_records``), the per-floor counter rule, the truth merge, the staleness check, the guard (limits, slew,
every safe state, recovery), the ring row and the command encoding (``RigCodec.encode_command``) are written
here again from their documented rules. It uses the scheduler and the controller slot as the loop does (they
are not what is compared), and the controllers themselves (a FIS through its ``evaluate``; a force-sensing one,
such as a FIS on observer states and load-cell forces, given the measured forces first with ``sense_force``,
and its load cells' age checked against stale_ticks here).
"""

from __future__ import annotations

import math

import numpy as np

from core.errors import FrameError
from drivers.codec import AccelFrame, ForceFrame, HeartbeatFrame, PlantStatusFrame, RigCodec, TruthFrame

FAULTS = {1: "stale_sensor", 2: "bus_fault", 4: "overrun_streak", 8: "nan_command", 16: "controller_error",
          32: "deadline_lost", 64: "stale_force"}
NEVER = 1_000_000_000


class OracleReader:
    """Drain, decode, counter rule (+1 normal, gaps up to max_counter_gap counted, repeat or jump rejected and
    resynchronised), last value and tick per floor, truth parts merged by counter."""

    def __init__(self, bus: object, codec: RigCodec, rig: object) -> None:
        self.bus, self.codec = bus, codec
        n = rig.n_floors
        self.max_step = rig.max_counter_gap + 1
        self.accel = [0.0] * n
        self.last_tick = [-NEVER] * n
        self.counter = [-1] * n
        self.fresh = [False] * n
        self.lost = [0] * n
        nd = rig.n_dampers  # the load cells: the accelerometers' rule, a row per damper
        self.force, self.force_tick, self.force_counter, self.force_lost = [0.0] * nd, [-NEVER] * nd, [-1] * nd, \
            [0] * nd
        self.frames = 0
        self.rejected: dict[str, int] = {r: 0 for r in ("unknown_id", "dlc", "checksum", "range", "error_frame",
                                                          "counter")}
        self.parts: dict[str, tuple[int, object]] = {}
        #: the merged truth: (counter, drift per story, force per damper, ground acceleration, force part's time)
        self.truth: tuple[int, list[float], list[float], float, float] | None = None
        self.plant_status: PlantStatusFrame | None = None
        self.heartbeat: HeartbeatFrame | None = None
        self.error_classes: list[int] = []  # each error frame's class bits, in order

    def read(self, tick: int) -> None:
        self.fresh = [False] * len(self.fresh)
        for msg in self.bus.drain():  # type: ignore[attr-defined]
            self.frames += 1
            try:
                frame = self.codec.decode(msg)
            except FrameError as exc:
                reason = getattr(exc, "reason", "range")
                self.rejected[reason] += 1
                if reason == "error_frame":
                    self.error_classes.append(msg.arbitration_id & 0x1FFFFFFF)
                continue
            if isinstance(frame, AccelFrame):
                self._accel(frame, tick)
            elif isinstance(frame, ForceFrame):
                self._force(frame, tick)
            elif isinstance(frame, TruthFrame):
                self._truth(frame)
            elif isinstance(frame, PlantStatusFrame):
                self.plant_status = frame
            elif isinstance(frame, HeartbeatFrame):
                self.heartbeat = frame

    def _accel(self, frame: AccelFrame, tick: int) -> None:
        i = frame.floor_index
        if self.counter[i] >= 0:
            step = (frame.counter - self.counter[i]) % 256
            if step == 0 or step > self.max_step:
                self.counter[i] = frame.counter
                self.rejected["counter"] += 1
                return
            self.lost[i] += step - 1
        self.counter[i] = frame.counter
        self.accel[i] = frame.accel_mps2
        self.last_tick[i] = tick
        self.fresh[i] = True

    def _force(self, frame: ForceFrame, tick: int) -> None:
        d = frame.damper_index
        if self.force_counter[d] >= 0:
            step = (frame.counter - self.force_counter[d]) % 256
            if step == 0 or step > self.max_step:
                self.force_counter[d] = frame.counter
                self.rejected["counter"] += 1
                return
            self.force_lost[d] += step - 1
        self.force_counter[d] = frame.counter
        self.force[d] = frame.force_N
        self.force_tick[d] = tick

    def _truth(self, part: TruthFrame) -> None:
        kind = "drift" if part.drift_m is not None else "force"
        self.parts[kind] = (part.counter, part)
        if "drift" in self.parts and "force" in self.parts and self.parts["drift"][0] == self.parts["force"][0]:
            drift, force = self.parts.pop("drift")[1], self.parts.pop("force")[1]
            ground = force.ground_accel_mps2  # type: ignore[attr-defined]
            self.truth = (part.counter, [float(v) for v in drift.drift_m],  # type: ignore[attr-defined]
                          [float(v) for v in force.force_N],  # type: ignore[attr-defined]
                          math.nan if ground is None else float(ground), float(force.timestamp))  # type: ignore[attr-defined]

    def age(self, tick: int) -> int:
        return max(min(tick - t, NEVER) for t in self.last_tick)

    def load_cell_age(self, tick: int, load_cells: list[int]) -> int:
        """The oldest load cell's age (0 when there is none on the bus)."""
        return max((min(tick - self.force_tick[d], NEVER) for d in load_cells), default=0)

    def stats(self) -> dict:
        return {"frames": self.frames, "rejected": dict(self.rejected),
                "rejected_total": sum(self.rejected.values()), "lost_frames": list(self.lost),
                "lost_force_frames": list(self.force_lost)}


class OracleGuard:
    """Clamp to 0..v_max, slew per tick; safe on any fault (passive-off / passive-on / hold-ramp), left after
    recover_ticks fault-free ticks."""

    def __init__(self, cfg: object, start_safe: bool) -> None:
        self.cfg = cfg
        self.vmax = [float(v) for v in cfg.v_max_V]
        self.step = cfg.slew_V_per_s * cfg.dt_s
        self.ramp = max(1, round(cfg.hold_ramp_s / cfg.dt_s)) if cfg.hold_ramp_s > 0 else 0
        self.out = [0.0] * len(self.vmax)
        self.hold = list(self.out)
        self.safe, self.faults, self.reason, self.entries = start_safe, 0, 0, 0
        self.by_reason = {name: 0 for name in FAULTS.values()}
        self.fault_ticks = self.safe_ticks = self.nan = self.clamped = self.slewed = self.healthy = self.k = 0

    def apply(self, cmd: list[float] | None, faults: int) -> list[float]:
        if cmd is None:
            faults |= 16
        elif not all(math.isfinite(c) for c in cmd):
            faults |= 8
            self.nan += 1
        self.faults = faults
        if faults:
            self.fault_ticks += 1
            self.healthy = 0
            if not self.safe:
                self.safe, self.reason, self.entries = True, faults, self.entries + 1
                for bit, name in FAULTS.items():
                    self.by_reason[name] += bool(faults & bit)
                self.hold, self.k = list(self.out), 0
        elif self.safe:
            self.healthy += 1
            self.safe = self.healthy < self.cfg.recover_ticks
        if self.safe:
            self.safe_ticks += 1
            if self.cfg.safe_state == "passive-off":
                self.out = [0.0] * len(self.out)
            elif self.cfg.safe_state == "passive-on":
                self.out = list(self.vmax)
            else:
                self.k += 1
                frac = 0.0 if self.ramp == 0 else max(0.0, 1.0 - self.k / self.ramp)
                self.out = [h * frac for h in self.hold]
            return self.out
        clamped = slewed = False
        for j, c in enumerate(cmd):  # type: ignore[arg-type]
            v = min(max(c, 0.0), self.vmax[j])
            clamped |= v != c
            if v - self.out[j] > self.step:
                v, slewed = self.out[j] + self.step, True
            elif self.out[j] - v > self.step:
                v, slewed = self.out[j] - self.step, True
            self.out[j] = v
        self.clamped += clamped
        self.slewed += slewed
        return self.out

    def counters(self) -> dict:
        return {"safe": self.safe, "safe_state": self.cfg.safe_state, "safe_state_entries": self.entries,
                "entries_by_reason": dict(self.by_reason), "fault_ticks": self.fault_ticks,
                "safe_ticks": self.safe_ticks, "nan_commands": self.nan, "clamped_ticks": self.clamped,
                "slew_limited_ticks": self.slewed}


class OracleLoop:
    """The real-time loop's tick in plain Python: read, swap, evaluate, guard, row, write, heartbeat."""

    def __init__(self, bus: object, codec: RigCodec, rig: object, slot: object, guard_cfg: object, sched: object,
                 schema: dict[str, int], heartbeat: object) -> None:
        self.bus, self.codec, self.rig, self.slot, self.sched = bus, codec, rig, slot, sched
        self.reader = OracleReader(bus, codec, rig)
        self.guard = OracleGuard(guard_cfg, start_safe=True)
        self.schema, self.heartbeat = schema, heartbeat
        self.rows: list[list[float]] = []
        self.events: list[tuple[int, str, str]] = []
        self.sent = 0
        self.bus_ok = True
        self.was_safe = True
        self.failing = False
        self.force_stale = False
        self.force_stale_ticks = 0
        self.load_cells = [d for d, node in enumerate(rig.dampers) if node.force_can_id is not None]
        self.dt_s = 1.0 / rig.rate_hz

    def run(self, n_ticks: int) -> None:
        self.sched.start()  # type: ignore[attr-defined]
        last = -1
        while last + 1 < n_ticks:
            timing = self.sched.wait_next()  # type: ignore[attr-defined]
            if timing.tick >= n_ticks:
                return
            self.tick(timing.tick, timing.lateness_ns, timing.overrun, timing.missed_slots)
            last = timing.tick

    def tick(self, tick: int, lateness_ns: int, overrun: bool, missed: int) -> None:
        r, g, slot, cfg = self.reader, self.guard, self.slot, self.guard.cfg
        r.read(tick)
        kind = slot.at_tick_boundary(tick)  # type: ignore[attr-defined]
        if kind is not None:
            self.events.append((tick, kind, slot.active.hash or slot.active.controller.name))  # type: ignore[attr-defined]
        age = r.age(tick)
        faults = (1 if age > cfg.stale_ticks else 0) | (0 if self.bus_ok else 2) \
            | (4 if self.sched.overrun_streak >= cfg.overrun_streak else 0) | (32 if missed > cfg.stale_ticks else 0)  # type: ignore[attr-defined]
        if missed > cfg.stale_ticks:
            self.events.append((tick, "deadline_lost", ""))
        accel = np.array(r.accel)
        controller = slot.active.controller  # type: ignore[attr-defined]
        faults |= self.force_check(tick, controller)
        try:
            if hasattr(controller, "sense_force"):
                controller.sense_force(np.array(r.force))
            cmd = [float(v) for v in controller.evaluate(accel.copy())]
            self.failing = False
        except Exception as exc:  # noqa: BLE001 - the loop's rule: any controller failure is a fault
            cmd = None
            if not self.failing:  # one event per failing streak
                self.events.append((tick, "controller_error", f"{type(exc).__name__}: {exc}"))
            self.failing = True
        shadow = None
        if slot.shadow is not None:  # type: ignore[attr-defined]
            candidate = slot.shadow.controller  # type: ignore[attr-defined]
            if hasattr(candidate, "sense_force"):
                candidate.sense_force(np.array(r.force))
            shadow = [float(v) for v in candidate.evaluate(accel.copy())]
        out = list(g.apply(cmd, faults))
        self.write(tick, out)
        if g.safe != self.was_safe:
            self.was_safe = g.safe
            reasons = ",".join(n for b, n in FAULTS.items() if g.reason & b)
            self.events.append((tick, "safe_enter" if g.safe else ("safe_leave" if g.entries else "armed"), reasons))
        self.rows.append(self.row(tick, lateness_ns, overrun, age, cmd, out, shadow, controller))

    def force_check(self, tick: int, controller: object) -> int:
        """A force-sensing controller on a load cell older than stale_ticks: the stale-force fault (64), counted,
        one event per streak; 0 for any other controller or fresh load cells."""
        if not hasattr(controller, "sense_force"):
            return 0
        stale = self.reader.load_cell_age(tick, self.load_cells) > self.guard.cfg.stale_ticks
        if stale:
            self.force_stale_ticks += 1
            if not self.force_stale:
                self.events.append((tick, "force_stale", ""))
        self.force_stale = stale
        return 64 if stale else 0

    def write(self, tick: int, out: list[float]) -> None:
        mode = 1 if self.guard.safe else 0
        for d, v in enumerate(out):
            self.bus.send(self.codec.encode_command(d, v, tick, mode))  # type: ignore[attr-defined]
            self.sent += 1
        if tick % self.rig.heartbeat_every_ticks == 0:  # type: ignore[attr-defined]
            self.heartbeat(tick, self.guard.safe, self.guard.faults)  # type: ignore[operator]

    def row(self, tick: int, lateness_ns: int, overrun: bool, age: int, cmd: list[float] | None, out: list[float],
            shadow: list[float] | None, controller: object) -> list[float]:
        r, nan = self.reader, math.nan
        nd, nf = len(out), len(r.accel)
        truth = r.truth
        if truth is None:
            ground, disp, drift, force = nan, [nan] * nf, [nan] * nf, [nan] * nd
        else:
            ground, drift, force = truth[3], truth[1], truth[2]
            disp = list(np.cumsum(drift))
        values = {"tick": [tick], "time_s": [tick * self.dt_s], "lateness_us": [lateness_ns * 1e-3],
                  "tick_us": [nan], "eval_us": [nan], "accel_mps2": list(r.accel), "age_ticks": [age],
                  "fresh": [float(all(r.fresh))], "cmd_raw_V": cmd if cmd is not None else [nan] * nd,
                  "cmd_V": out, "shadow_cmd_V": shadow if shadow is not None else [nan] * nd,
                  "faults": [self.guard.faults], "safe": [float(self.guard.safe)], "overrun": [float(overrun)],
                  "rejected_total": [r.stats()["rejected_total"]], "controller_swaps": [self.slot.swaps],  # type: ignore[attr-defined]
                  "truth_ground_accel_mps2": [ground], "truth_disp_m": disp, "truth_drift_m": drift,
                  "truth_force_N": force,
                  "force_N": [f if t > -NEVER else nan for f, t in zip(r.force, r.force_tick, strict=True)]}
        if "firing" in self.schema:
            firing = getattr(controller, "firing", None)
            width = self.schema["firing"]
            values["firing"] = list(firing) if firing is not None and len(firing) == width else [nan] * width
        return [float(v) for name in self.schema for v in values[name]]
