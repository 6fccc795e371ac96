"""The small interfaces the layers meet at: a controller, the loop's sensor reader and command writer, a clock.

They live at the bottom so that the controller packages (``fis``, ``runtime.controllers``), the drivers and
the simulations depend on these names and not on each other; ``runtime.hil_loop`` is typed against them, so
any reader or writer with these methods runs in the loop (the CAN drivers' ``SensorReader`` and
``CommandWriter``, or a test's in-process plant).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Protocol, runtime_checkable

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


@runtime_checkable
class ForceSensing(Protocol):
    """A controller that also reads the dampers' measured forces (N, one per damper, the load cells) each tick:
    ``sense_force`` is called with the tick's forces right before ``evaluate`` (by ``analysis.simulation.simulate``
    and by the HIL loop's update stage); the array is only valid during the call (copy what you keep)."""

    def sense_force(self, force_N: np.ndarray) -> None: ...


class SensorState(Protocol):
    """A reader's per-floor and truth state as arrays (``drivers.frame_kernel.SensorTables``): the loop's compiled
    tick reads them through ``table`` (addresses and shapes, ``core.array_table``)."""

    table: np.ndarray
    accel: np.ndarray  # (n_floors,) last valid absolute acceleration per floor, m/s^2
    force: np.ndarray  # (n_dampers,) last valid measured damper force (load cell), N; 0 before any
    ints: np.ndarray  # int64 counters and flags, indexed by drivers.frame_kernel's FRAMES .. ERR_FRAMES


class SensorSource(Protocol):
    """The loop's reader: ``read`` never blocks (real time), ``read_lockstep`` waits, bounded, for one tick's
    frames (lockstep); both leave what they took in ``tables`` and raise ``core.errors.BusError`` when the bus
    failed."""

    @property
    def tables(self) -> SensorState:
        """The reader's state arrays (read-only here: a reader keeps its own)."""

    @property
    def plant_status(self) -> object | None:
        """The simulated plant's latest status (its ``state``: 'done' / 'aborted' ends a run), or None."""

    @property
    def frames(self) -> int:
        """Frames seen so far (accepted or rejected): a lockstep run that sees none gives up."""

    @property
    def rejected_total(self) -> int:
        """Frames refused so far, all reasons."""

    def read(self, tick: int) -> None:
        """What arrived since the last tick into ``tables``, the sensors as of tick."""

    def read_lockstep(self, tick: int, counter: int, timeout_s: float) -> bool:
        """Wait up to timeout_s for every floor's frame with this counter; True when they all came."""


class CommandSink(Protocol):
    """The loop's writer: one command per damper a tick, never retried; ``core.errors.BusError`` on a failed
    send, ``core.errors.FrameError`` on a value its encoder refuses."""

    def write(self, cmd_V: np.ndarray, counter: int, mode: int = 0) -> None:
        """Send cmd_V (one value per damper, already guarded) with the tick's counter and mode (0 normal, 1 safe)."""


class Clock(Protocol):
    """A monotonic clock with an absolute sleep (injected into the scheduler: a test passes a fake)."""

    def now_ns(self) -> int: ...

    def sleep_until_ns(self, deadline_ns: int) -> None: ...


__all__ = ["Clock", "CommandSink", "Controller", "SensorSource", "SensorState"]


class ReceiveRing(Protocol):
    """A ring of frame records that compiled code decodes (``drivers.record_ring.RecordRing``)."""

    array: np.ndarray  # uint8, the records
    ctr: np.ndarray  # int64, head / tail / dropped


@runtime_checkable
class RecordReader(SensorSource, Protocol):
    """A reader whose frames wait in a ring of ``struct can_frame``-like records (``ring``: its ``array`` and
    ``ctr``, a ``drivers.record_ring.RecordRing``) that compiled code decodes (``drivers.sensors.SensorReader``).
    The loop then splits ``read`` on a tick whose controller runs compiled: ``receive`` (into the ring), and the
    read itself (``drivers.frame_kernel.read_records``, the one ``read`` calls) inside the tick's compiled
    call."""

    @property
    def ring(self) -> ReceiveRing:
        """The receive ring (``array``, ``ctr``); a reopened bus may give a new one."""

    def receive(self) -> None:
        """What arrived since the last call into ``ring``, never blocking; BusError when the bus failed."""

    def report_error_frames(self) -> None:
        """The error frames the last compiled read kept, to whoever watches the bus's health."""
