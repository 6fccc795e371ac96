"""The small interfaces the layers meet at: a controller, the loop's sensor reader and command writer, a clock.

They live at the bottom so that the controller packages (``fis``, ``runtime.controllers``), the drivers and
the simulations depend on these names and not on each other; ``runtime.hil_loop`` is typed against them, so
any reader or writer with these methods runs in the loop (the CAN drivers' ``SensorReader`` and
``CommandWriter``, or a test's in-process plant).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Protocol

import numpy as np


class Controller(ABC):
    """One voltage per damper from the floor accelerations of one tick.

    ``evaluate(accel_mps2) -> cmd_V``: absolute floor accelerations (m/s^2, floors 1..n) in, one voltage per
    damper out; ``reset()`` clears internal state before a run. The same object runs offline, in the GA and in
    the HIL loop, whose tick calls ``evaluate`` once (a compiled FIS is run inside the tick's compiled call)."""

    #: name shown in tables and telemetry
    name: str = "controller"
    #: True when the controller needs no dampers at all (the bare frame)
    bare_frame: bool = False

    def __init__(self, n_dampers: int) -> None:
        self.n_dampers = n_dampers
        self._out = np.zeros(n_dampers)

    def reset(self) -> None:  # noqa: B027 - optional hook, most controllers are stateless
        """Clear internal state before a run."""

    @abstractmethod
    def evaluate(self, accel_mps2: np.ndarray) -> np.ndarray:
        """Voltages (V), one per damper; the returned array may be reused by the next call."""

    def evaluate_batch(self, accel_mps2: np.ndarray) -> np.ndarray:
        """(P, n_floors) -> (P, n_dampers); default loops, fast controllers override."""
        return np.stack([self.evaluate(row).copy() for row in np.atleast_2d(accel_mps2)])

    @property
    def constant_command(self) -> np.ndarray | None:
        """The command when it never changes (lets simulations take the compiled passive path)."""
        return None


class SensorSnapshot(Protocol):
    """What the loop reads of one tick's sensors."""

    @property
    def accel_mps2(self) -> np.ndarray:
        """(n_floors,) last valid absolute acceleration per floor."""

    @property
    def oldest_age_ticks(self) -> int:
        """Ticks since the oldest floor's value arrived (what the guard's staleness check reads)."""

    @property
    def complete(self) -> bool:
        """Every floor delivered a new valid frame this tick."""

    @property
    def truth(self) -> object | None:
        """The plant's truth (simulation only): ``ground_accel_mps2``, ``drift_m``, ``force_N``; or None."""

    @property
    def plant_status(self) -> object | None:
        """The simulated plant's latest status frame (its ``state``: 'done'/'aborted' ends a run), or None."""


class SensorSource(Protocol):
    """The loop's reader: ``poll`` never blocks (real time), ``poll_lockstep`` waits, bounded, for one tick's
    frames (lockstep); both raise ``core.errors.BusError`` when the bus failed."""

    @property
    def frames(self) -> int:
        """Frames seen so far (accepted or rejected): a lockstep run that sees none gives up."""

    @property
    def rejected_total(self) -> int:
        """Frames refused so far, all reasons."""

    def poll(self, tick: int) -> SensorSnapshot:
        """What arrived since the last tick, and the sensors at tick."""

    def poll_lockstep(self, tick: int, counter: int, timeout_s: float) -> SensorSnapshot:
        """Wait up to timeout_s for every floor's frame with this counter; ``complete`` tells whether it came."""


class CommandSink(Protocol):
    """The loop's writer: one command per damper a tick, never retried; ``core.errors.BusError`` on a failed
    send, ``core.errors.FrameError`` on a value its encoder refuses."""

    def write(self, cmd_V: np.ndarray, counter: int, mode: int = 0) -> None:
        """Send cmd_V (one value per damper, already guarded) with the tick's counter and mode (0 normal, 1 safe)."""


class Clock(Protocol):
    """A monotonic clock with an absolute sleep (injected into the scheduler: a test passes a fake)."""

    def now_ns(self) -> int: ...

    def sleep_until_ns(self, deadline_ns: int) -> None: ...


__all__ = ["Clock", "CommandSink", "Controller", "SensorSnapshot", "SensorSource"]
