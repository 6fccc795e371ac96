"""The safety guard between the controller and the bus: limits, NaN handling, safe states.

Every tick the guard turns the controller's request into the command written to the dampers:

* normal: clamp to 0..V_max per damper, then limit the change per tick to ``slew_V_per_s * dt``
  (a current driver and an MR coil cannot follow a step anyway, and a bad controller should not be
  able to bang the dampers);
* safe state, entered on any fault of this tick (a stale sensor: no valid frame for more than
  ``stale_ticks``; a bus fault; ``overrun_streak`` overruns in a row; a NaN/inf command; a controller
  that raised): ``passive-off`` (0 V, the fail-safe state of an MR damper), ``passive-on`` (V_max), or
  ``hold-ramp`` (hold the last command written, ramping it linearly to 0 V over ``hold_ramp_s``). The
  safe output is applied at once, without the slew limit: it is the state we trust;
* the guard leaves the safe state only after ``recover_ticks`` consecutive fault-free ticks, and then
  slews from the safe output to the controller's command (bumpless).

The clamp and slew limit is ``clamp_and_slew``, compiled: the guard calls it, and so does the loop's compiled
tick (runtime.fused_tick), so both paths limit commands with the same code.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numba as nb
import numpy as np

from core.errors import ConfigError

if TYPE_CHECKING:
    from drivers.rig_config import RigConfig

SAFE_STATES = ("passive-off", "passive-on", "hold-ramp")

# Fault bits: why the guard is (or went) safe this tick. Recorded per tick as a float column.
F_STALE = 1
F_BUS = 2
F_OVERRUN = 4
F_NAN = 8
F_CONTROLLER = 16
FAULT_NAMES = {F_STALE: "stale_sensor", F_BUS: "bus_fault", F_OVERRUN: "overrun_streak", F_NAN: "nan_command",
               F_CONTROLLER: "controller_error"}


@dataclass(frozen=True)
class GuardConfig:
    v_max_V: tuple[float, ...]
    dt_s: float = 0.001
    slew_V_per_s: float = math.inf
    safe_state: str = "passive-off"
    hold_ramp_s: float = 0.5
    stale_ticks: int = 10
    overrun_streak: int = 5
    recover_ticks: int = 50

    def __post_init__(self) -> None:
        if self.safe_state not in SAFE_STATES:
            raise ConfigError(f"safe_state {self.safe_state!r}: choose one of {', '.join(SAFE_STATES)}")
        if not self.v_max_V or any(not (v > 0 and math.isfinite(v)) for v in self.v_max_V):
            raise ConfigError(f"v_max_V {self.v_max_V}: need one positive finite limit per damper")
        if not self.slew_V_per_s > 0:
            raise ConfigError(f"slew_V_per_s {self.slew_V_per_s} must be > 0 (use inf for no slew limit)")
        if self.hold_ramp_s < 0 or self.stale_ticks < 1 or self.overrun_streak < 1 or self.recover_ticks < 1:
            raise ConfigError("hold_ramp_s must be >= 0; stale_ticks, overrun_streak, recover_ticks >= 1")


def guard_config(rig: RigConfig) -> GuardConfig:
    """The guard of a rig: its dampers' limits and its ``[runtime]`` table's safety keys."""
    rt = rig.runtime
    return GuardConfig(v_max_V=tuple(rig.v_max_V), dt_s=rig.dt_s, slew_V_per_s=rt.slew_V_per_s,
                       safe_state=rt.safe_state, hold_ramp_s=rt.hold_ramp_s, stale_ticks=rt.stale_ticks,
                       overrun_streak=rt.overrun_streak)


class SafetyGuard:
    """Stateful: remembers the last command written, whether it is safe, and fault counters."""

    def __init__(self, cfg: GuardConfig, start_safe: bool = False) -> None:
        """start_safe: begin in the safe state (not counted as an entry) and arm after recover_ticks healthy
        ticks; a real-time run starts before the first sensor frame, which would otherwise read as stale."""
        self.cfg = cfg
        self.n = len(cfg.v_max_V)
        self._vmax = [float(v) for v in cfg.v_max_V]
        self._vmax_V = np.array(self._vmax)  # clamp_and_slew's
        clamp_and_slew(np.zeros(self.n), np.zeros(self.n), self._vmax_V, 0.0)  # compiled now, not on a tick
        self._step = cfg.slew_V_per_s * cfg.dt_s
        self._ramp_ticks = max(1, round(cfg.hold_ramp_s / cfg.dt_s)) if cfg.hold_ramp_s > 0 else 0
        self.out = np.zeros(self.n)  # the command written last (reused every tick)
        self._hold = [0.0] * self.n
        self.safe = False
        self.faults = 0           # fault bits of the latest tick
        self.safe_reason = 0      # bits that caused the current/last safe-state entry
        self.entries = 0
        self.entries_by_reason = {name: 0 for name in FAULT_NAMES.values()}
        self.fault_ticks = 0
        self.nan_commands = 0
        self.clamped_ticks = 0
        self.slew_limited_ticks = 0
        self.safe_ticks = 0
        self._healthy = 0
        self._ramp_k = 0
        if start_safe:
            self.safe = True

    def fault_bits(self, age_ticks: int, bus_ok: bool, overrun_streak: int) -> int:
        """Faults from the tick's inputs (the NaN check happens in apply)."""
        bits = 0
        if age_ticks > self.cfg.stale_ticks:
            bits |= F_STALE
        if not bus_ok:
            bits |= F_BUS
        if overrun_streak >= self.cfg.overrun_streak:
            bits |= F_OVERRUN
        return bits

    def apply(self, cmd_V: np.ndarray | None, faults: int) -> np.ndarray:
        """The command to write this tick (``self.out``, reused); cmd_V None means the controller failed."""
        if cmd_V is None:
            faults |= F_CONTROLLER
        else:
            for j in range(self.n):
                if not math.isfinite(cmd_V[j]):
                    faults |= F_NAN
                    self.nan_commands += 1
                    break
        self.faults = faults
        if faults:
            self.fault_ticks += 1
            self._healthy = 0
            if not self.safe:
                self._enter(faults)
        elif self.safe:
            self._healthy += 1
            if self._healthy >= self.cfg.recover_ticks:
                self.safe = False
        if self.safe:
            self.safe_ticks += 1
            self._safe_output()
        else:
            self._limit(cmd_V)  # type: ignore[arg-type]
        return self.out

    def _enter(self, faults: int) -> None:
        self.safe = True
        self.entries += 1
        self.safe_reason = faults
        for bit, name in FAULT_NAMES.items():
            if faults & bit:
                self.entries_by_reason[name] += 1
        for j in range(self.n):
            self._hold[j] = float(self.out[j])
        self._ramp_k = 0

    def _safe_output(self) -> None:
        state = self.cfg.safe_state
        out = self.out
        if state == "passive-off":
            out[:] = 0.0
        elif state == "passive-on":
            for j in range(self.n):
                out[j] = self._vmax[j]
        else:  # hold-ramp: hold the last command, ramp to 0 V over hold_ramp_s
            self._ramp_k += 1
            frac = 0.0 if self._ramp_ticks == 0 else max(0.0, 1.0 - self._ramp_k / self._ramp_ticks)
            for j in range(self.n):
                out[j] = self._hold[j] * frac

    def _limit(self, cmd_V: np.ndarray) -> None:
        cmd = cmd_V
        if type(cmd) is not np.ndarray or cmd.dtype != np.float64 or cmd.ndim != 1 or not cmd.flags.c_contiguous \
                or not cmd.flags.writeable:  # any other array would be a new signature: a compile on the tick
            cmd = np.array(cmd_V, dtype=np.float64).reshape(-1)
        self.count_limits(clamp_and_slew(cmd, self.out, self._vmax_V, self._step))

    def count_limits(self, flags: int) -> None:
        """clamp_and_slew's flags into the counters (here, and after the loop's compiled tick limited a command)."""
        self.clamped_ticks += flags & CLAMPED
        self.slew_limited_ticks += flags >> 1

    def counters(self) -> dict:
        return {"safe": self.safe, "safe_state": self.cfg.safe_state, "safe_state_entries": self.entries,
                "entries_by_reason": dict(self.entries_by_reason), "fault_ticks": self.fault_ticks,
                "safe_ticks": self.safe_ticks, "nan_commands": self.nan_commands,
                "clamped_ticks": self.clamped_ticks, "slew_limited_ticks": self.slew_limited_ticks}


#: clamp_and_slew's flags
CLAMPED, SLEWED = 1, 2


@nb.njit(cache=True)
def clamp_and_slew(cmd_V: np.ndarray, out: np.ndarray, v_max_V: np.ndarray, step_V: float) -> int:
    """out[j] = cmd_V[j] clamped to 0..v_max_V[j], then moved at most step_V from the previous out[j];
    returns CLAMPED | SLEWED for what happened to any damper (cmd_V is finite: apply checked)."""
    clamped = slewed = 0
    for j in range(out.shape[0]):
        c = cmd_V[j]
        if c < 0.0:
            c, clamped = 0.0, CLAMPED
        elif c > v_max_V[j]:
            c, clamped = v_max_V[j], CLAMPED
        prev = out[j]
        if c - prev > step_V:
            c, slewed = prev + step_V, SLEWED
        elif prev - c > step_V:
            c, slewed = prev - step_V, SLEWED
        out[j] = c
    return clamped | slewed
