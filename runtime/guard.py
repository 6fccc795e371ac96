"""The safety guard between the controller and the bus: limits, NaN handling, safe states.

Every tick the guard turns the controller's request into the command written to the dampers:

* normal: clamp to 0..V_max per damper, then limit the change per tick to ``slew_V_per_s * dt``
  (a current driver and an MR coil cannot follow a step anyway, and a bad controller should not be
  able to bang the dampers);
* safe state, entered on any fault of this tick (a stale sensor: no valid frame for more than
  ``stale_ticks``; a bus fault; ``overrun_streak`` overruns in a row; a NaN/inf command; a controller
  that raised; a lost deadline: more than ``stale_ticks`` periods passed without a tick, e.g. the process
  was stopped, so whatever arrives next was not watched over): ``passive-off`` (0 V, the fail-safe state
  of an MR damper), ``passive-on`` (V_max), or ``hold-ramp`` (hold the last command written, ramping it
  linearly to 0 V over ``hold_ramp_s``). The safe output is applied at once, without the slew limit: it is
  the state we trust;
* the guard leaves the safe state only after ``recover_ticks`` consecutive fault-free ticks, and then
  slews from the safe output to the controller's command (bumpless).

One implementation, compiled: ``guard_step`` (with ``clamp_and_slew``), on the guard's state arrays, called by
``SafetyGuard.apply`` and from inside the loop's compiled tick (runtime.fused_tick).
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
F_DEADLINE = 32
#: a controller that reads the damper forces on a load cell older than stale_ticks (the accelerometers may be fine)
F_STALE_FORCE = 64
FAULT_NAMES = {F_STALE: "stale_sensor", F_BUS: "bus_fault", F_OVERRUN: "overrun_streak", F_NAN: "nan_command",
               F_CONTROLLER: "controller_error", F_DEADLINE: "deadline_lost", F_STALE_FORCE: "stale_force"}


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
    """Stateful: remembers the last command written, whether it is safe, and fault counters.

    The state is in arrays (``out``, ``hold``, ``state``, ``params``) stepped by ``guard_step``, compiled: the
    loop's tick kernel (runtime.fused_tick) calls it inside its one compiled call, and ``apply`` calls the same
    function from Python (simulations, tests), so the guard has one implementation."""

    def __init__(self, cfg: GuardConfig, start_safe: bool = False) -> None:
        """start_safe: begin in the safe state (not counted as an entry) and arm after recover_ticks healthy
        ticks; a real-time run starts before the first sensor frame, which would otherwise read as stale."""
        self.cfg = cfg
        self.n = len(cfg.v_max_V)
        self._vmax = [float(v) for v in cfg.v_max_V]
        self.vmax_V = np.array(self._vmax)
        self.out = np.zeros(self.n)  # the command written last (reused every tick)
        self.hold = np.zeros(self.n)  # the output when the safe state was entered (hold-ramp)
        self.state = np.zeros(G_N, dtype=np.int64)
        self._s = self.state.data  # Python ints from the same memory (no NumPy scalar boxed per read)
        ramp_ticks = max(1, round(cfg.hold_ramp_s / cfg.dt_s)) if cfg.hold_ramp_s > 0 else 0
        self.params = np.array([cfg.slew_V_per_s * cfg.dt_s, ramp_ticks, cfg.recover_ticks,
                                SAFE_STATES.index(cfg.safe_state)], dtype=np.float64)
        self._no_cmd = np.zeros(self.n)
        if start_safe:
            self.state[G_SAFE] = 1
        guard_step(self._no_cmd, True, 0, self.out.copy(), self.hold.copy(), self.vmax_V, self.state.copy(),
                   self.params)  # compiled (or loaded from numba's cache) now, not on a tick

    # the counters, read from the state array
    @property
    def safe(self) -> bool:
        return self._s[G_SAFE] != 0

    @property
    def faults(self) -> int:
        """Fault bits of the latest tick."""
        return self._s[G_FAULTS]

    @property
    def safe_reason(self) -> int:
        """Bits that caused the current/last safe-state entry."""
        return self._s[G_SAFE_REASON]

    @property
    def entries(self) -> int:
        return self._s[G_ENTRIES]

    @property
    def entries_by_reason(self) -> dict[str, int]:
        return {name: self._s[G_BY_REASON + k] for k, name in enumerate(FAULT_NAMES.values())}

    @property
    def fault_ticks(self) -> int:
        return self._s[G_FAULT_TICKS]

    @property
    def nan_commands(self) -> int:
        return self._s[G_NAN]

    @property
    def clamped_ticks(self) -> int:
        return self._s[G_CLAMPED]

    @property
    def slew_limited_ticks(self) -> int:
        return self._s[G_SLEWED]

    @property
    def safe_ticks(self) -> int:
        return self._s[G_SAFE_TICKS]

    def fault_bits(self, age_ticks: int, bus_ok: bool, overrun_streak: int, missed_slots: int = 0) -> int:
        """Faults from the tick's inputs (staleness by age; the NaN check happens in the step).

        missed_slots: deadlines this tick's start passed without a tick (the process was stopped or starved);
        more than stale_ticks of them is a lost deadline, a fault however fresh the frames look afterwards."""
        bits = 0
        if age_ticks > self.cfg.stale_ticks:
            bits |= F_STALE
        if not bus_ok:
            bits |= F_BUS
        if overrun_streak >= self.cfg.overrun_streak:
            bits |= F_OVERRUN
        if missed_slots > self.cfg.stale_ticks:
            bits |= F_DEADLINE
        return bits

    def apply(self, cmd_V: np.ndarray | None, faults: int) -> np.ndarray:
        """The command to write this tick (``self.out``, reused); cmd_V None means the controller failed."""
        if cmd_V is None:
            guard_step(self._no_cmd, False, faults, self.out, self.hold, self.vmax_V, self.state, self.params)
            return self.out
        cmd = cmd_V
        if type(cmd) is not np.ndarray or cmd.dtype != np.float64 or cmd.ndim != 1 or not cmd.flags.c_contiguous \
                or not cmd.flags.writeable:  # any other array would be a new signature: a compile on the tick
            cmd = np.array(cmd_V, dtype=np.float64).reshape(-1)
        guard_step(cmd, True, faults, self.out, self.hold, self.vmax_V, self.state, self.params)
        return self.out

    def counters(self) -> dict:
        return {"safe": self.safe, "safe_state": self.cfg.safe_state, "safe_state_entries": self.entries,
                "entries_by_reason": self.entries_by_reason, "fault_ticks": self.fault_ticks,
                "safe_ticks": self.safe_ticks, "nan_commands": self.nan_commands,
                "clamped_ticks": self.clamped_ticks, "slew_limited_ticks": self.slew_limited_ticks}


#: clamp_and_slew's flags
CLAMPED, SLEWED = 1, 2
#: SafetyGuard.state: safe flag, latest faults, entry reason, counters, healthy streak, ramp step, entries by reason
(G_SAFE, G_FAULTS, G_SAFE_REASON, G_ENTRIES, G_FAULT_TICKS, G_NAN, G_CLAMPED, G_SLEWED, G_SAFE_TICKS, G_HEALTHY,
 G_RAMP_K, G_BY_REASON) = range(12)
G_N = G_BY_REASON + len(FAULT_NAMES)
#: SafetyGuard.params: slew step (V per tick), hold-ramp ticks, recover ticks, safe state (index in SAFE_STATES)
P_STEP, P_RAMP_TICKS, P_RECOVER, P_SAFE_STATE = range(4)
SAFE_PASSIVE_OFF, SAFE_PASSIVE_ON, SAFE_HOLD_RAMP = range(3)


@nb.njit(cache=True)
def guard_step(cmd_V: np.ndarray, has_cmd: bool, faults: int, out: np.ndarray, hold: np.ndarray,
               v_max_V: np.ndarray, state: np.ndarray, params: np.ndarray) -> int:
    """One tick of the guard: cmd_V (ignored when has_cmd is False: the controller failed) and the tick's input
    faults into out; returns the tick's faults (with F_NAN / F_CONTROLLER)."""
    n = out.shape[0]
    if not has_cmd:
        faults |= F_CONTROLLER
    else:
        for j in range(n):
            if not np.isfinite(cmd_V[j]):
                faults |= F_NAN
                state[G_NAN] += 1
                break
    state[G_FAULTS] = faults
    if faults:
        state[G_FAULT_TICKS] += 1
        state[G_HEALTHY] = 0
        if state[G_SAFE] == 0:  # entering: remember why and what was written
            state[G_SAFE] = 1
            state[G_ENTRIES] += 1
            state[G_SAFE_REASON] = faults
            for b in range(G_N - G_BY_REASON):
                if faults & (1 << b):
                    state[G_BY_REASON + b] += 1
            for j in range(n):
                hold[j] = out[j]
            state[G_RAMP_K] = 0
    elif state[G_SAFE]:
        state[G_HEALTHY] += 1
        if state[G_HEALTHY] >= params[P_RECOVER]:
            state[G_SAFE] = 0
    if state[G_SAFE]:
        state[G_SAFE_TICKS] += 1
        mode = int(params[P_SAFE_STATE])
        if mode == SAFE_PASSIVE_OFF:
            for j in range(n):
                out[j] = 0.0
        elif mode == SAFE_PASSIVE_ON:
            for j in range(n):
                out[j] = v_max_V[j]
        else:  # hold-ramp: hold the last command, ramp to 0 V over hold_ramp_s
            state[G_RAMP_K] += 1
            ramp = params[P_RAMP_TICKS]
            frac = 0.0 if ramp == 0 else max(0.0, 1.0 - state[G_RAMP_K] / ramp)
            for j in range(n):
                out[j] = hold[j] * frac
    else:
        flags = clamp_and_slew(cmd_V, out, v_max_V, params[P_STEP])
        state[G_CLAMPED] += flags & CLAMPED
        state[G_SLEWED] += flags >> 1
    return faults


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
