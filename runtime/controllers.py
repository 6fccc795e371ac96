"""Controllers behind one interface, so one object runs offline, in the GA and in the HIL loop.

The interface is ``core.interfaces.Controller`` (re-exported here): ``evaluate(accel_mps2) -> cmd_V``, absolute
floor accelerations (m/s^2, floors 1..n) in, one voltage per damper out; ``reset()`` clears any internal state
before a run. Implementations here are the simple ones; the compiled FIS controller lives in
``fis.controller`` and plugs in the same way.
"""

from __future__ import annotations

import numpy as np

from core.errors import UsageError
from core.interfaces import Controller

V_MAX_DEFAULT = 1.2


class Uncontrolled(Controller):
    """No damper force at all: the bare frame, braces and dampers removed."""

    name = "uncontrolled"
    bare_frame = True

    def evaluate(self, accel_mps2: np.ndarray) -> np.ndarray:
        return self._out


class Passive(Controller):
    """A constant voltage on every damper (passive-off = 0 V, passive-on = V_max)."""

    def __init__(self, n_dampers: int, volts: float) -> None:
        super().__init__(n_dampers)
        if not np.isfinite(volts) or volts < 0:
            raise UsageError(f"passive voltage {volts} V must be a number >= 0")
        self.volts = float(volts)
        self._out[:] = self.volts
        self.name = f"passive {self.volts:.2f} V"

    def evaluate(self, accel_mps2: np.ndarray) -> np.ndarray:
        return self._out

    @property
    def constant_command(self) -> np.ndarray:
        return self._out


class Replay(Controller):
    """Plays back a recorded command trace, one row per tick (holds the last row at the end)."""

    name = "replay"

    def __init__(self, cmd_V: np.ndarray) -> None:
        cmd = np.atleast_2d(np.asarray(cmd_V, dtype=float))
        if cmd.shape[0] == 1 and cmd.shape[1] > 1:
            cmd = cmd.T
        super().__init__(cmd.shape[1])
        if not np.all(np.isfinite(cmd)):
            raise UsageError("replay trace contains NaN or inf; clean the recording first")
        self._trace = cmd
        self._k = 0

    def reset(self) -> None:
        self._k = 0

    def evaluate(self, accel_mps2: np.ndarray) -> np.ndarray:
        row = self._trace[min(self._k, len(self._trace) - 1)]
        self._k += 1
        return row


__all__ = ["V_MAX_DEFAULT", "Controller", "Passive", "Replay", "Uncontrolled", "make_controller"]


def make_controller(spec: str, n_dampers: int, v_max: float = V_MAX_DEFAULT) -> Controller:
    """``uncontrolled``, ``passive-off``, ``passive-on``, a voltage like ``0.8``, or a FIS file."""
    if spec == "uncontrolled":
        return Uncontrolled(n_dampers)
    if spec == "passive-off":
        return Passive(n_dampers, 0.0)
    if spec == "passive-on":
        return Passive(n_dampers, v_max)
    try:
        volts = float(spec)
    except ValueError:
        volts = None
    if volts is not None:
        if not 0 <= volts <= v_max:
            raise UsageError(f"controller voltage {spec} V is outside 0..{v_max} V")
        return Passive(n_dampers, volts)
    if spec.endswith((".json", ".fis")):
        from fis.controller import FISController  # the FIS engine only when a FIS is asked for

        return FISController.from_file(spec, n_dampers)
    raise UsageError(f"unknown controller {spec!r}; use uncontrolled, passive-off, passive-on, a voltage "
                     "(e.g. 0.8) or a FIS file (.json/.fis)")
