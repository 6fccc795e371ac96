"""Bus health: error frames, bus-off, interface down, and reopening the bus when it comes back.

The tick path never blocks on this: the reader and the writer report what they saw
(``note_error_frame``, ``note_failure``), and the runtime calls ``check()`` every few ticks (a
sysfs read) and ``try_reopen()`` while the bus is not ok. After a reopen the attached
reader and writer are rebound to the new bus object, so they keep their counters.

python-can reports a down interface as ``can.CanOperationError`` (errno ENETDOWN) on send and
recv; a raw socket bound to an interface that went down stays in error, hence the reopen.
"""

from __future__ import annotations

import logging
import time
from typing import Protocol

import can

from core.errors import BusError
from drivers.bus import interface_up, is_virtual, open_bus
from drivers.rig_config import RigConfig

log = logging.getLogger("quakeloop.drivers")

# SocketCAN error-frame classes (linux/can/error.h), in the error frame's id
CAN_ERR_TX_TIMEOUT = 0x001
CAN_ERR_CRTL = 0x004
CAN_ERR_PROT = 0x008
CAN_ERR_BUSOFF = 0x040
CAN_ERR_BUSERROR = 0x080
CAN_ERR_RESTARTED = 0x100

STATES = ("ok", "error", "bus-off", "down")


class Rebindable(Protocol):
    def rebind(self, bus: can.BusABC) -> None: ...


class BusHealth:
    """Tracks one bus: error frames by class, failures, state ok / error / bus-off / down; reopens it."""

    def __init__(self, spec: str, rig: RigConfig, bus: can.BusABC | None = None, *,
                 reopen_min_interval_s: float = 0.2) -> None:
        self.spec = spec
        self.rig = rig
        self.bus = bus if bus is not None else open_bus(spec, rig)
        self.state = "ok"
        self.error_frames = 0
        self.bus_off_events = 0
        self.failures = 0
        self.reopens = 0
        self.last_error = ""
        self._users: list[Rebindable] = []
        self._min_interval_s = reopen_min_interval_s
        self._last_attempt = -float("inf")

    def attach(self, *users: Rebindable) -> None:
        """Readers/writers to rebind to the new bus object after a reopen."""
        self._users.extend(users)

    # -- reports from the reader / writer ----------------------------------------------------------
    def note_error_frame(self, cls: int) -> None:
        """An error frame's class bits (its can_id without CAN_ERR_FLAG: bus-off, restarted, controller, ...)."""
        self.error_frames += 1
        if cls & CAN_ERR_BUSOFF:
            self.bus_off_events += 1
            self._set("bus-off", "controller reported bus-off")
        elif cls & CAN_ERR_RESTARTED:
            self._set("ok", "controller restarted")
        elif cls & (CAN_ERR_CRTL | CAN_ERR_PROT | CAN_ERR_BUSERROR | CAN_ERR_TX_TIMEOUT) and self.state == "ok":
            self._set("error", f"error frame class {cls:#x}")

    def note_failure(self, exc: BaseException) -> None:
        """A send or recv failed (python-can CanOperationError / OSError)."""
        self.failures += 1
        self.last_error = str(exc)
        up = self.interface_up()
        self._set("down" if up is False else "error", str(exc))

    def _set(self, state: str, why: str) -> None:
        if state != self.state:
            log.warning("bus %s: %s -> %s (%s)", self.spec, self.state, state, why)
        self.state = state

    # -- polling from the runtime ------------------------------------------------------------------
    def interface_up(self) -> bool | None:
        """sysfs view of the interface (None for the virtual bus, which cannot go down)."""
        return None if is_virtual(self.spec) else interface_up(self.spec)

    def check(self) -> str:
        """Re-read the interface state; an interface found down marks the bus down."""
        up = self.interface_up()
        if up is False:
            self._set("down", "interface down")
        return self.state

    @property
    def ok(self) -> bool:
        return self.state == "ok"

    def reopen(self) -> can.BusABC:
        """Close the bus and open it again (BusError while the interface is still down)."""
        if self.interface_up() is False:
            raise BusError(f"CAN interface {self.spec} is down; bring it up (ip link set {self.spec} up) "
                           "or wait for the controller's automatic restart")
        try:
            self.bus.shutdown()
        except (OSError, can.CanError) as exc:
            log.debug("bus %s: shutdown of the old bus failed: %s", self.spec, exc)
        self.bus = open_bus(self.spec, self.rig)
        for user in self._users:
            user.rebind(self.bus)
        self.reopens += 1
        self._set("ok", "reopened")
        return self.bus

    def try_reopen(self) -> bool:
        """Reopen if the bus is not ok and the interface is back; rate-limited, never raises."""
        if self.state == "ok":
            return True
        now = time.monotonic()
        if now - self._last_attempt < self._min_interval_s:
            return False
        self._last_attempt = now
        try:
            self.reopen()
        except BusError as exc:
            self.last_error = str(exc)
            return False
        return True

    def stats(self) -> dict[str, int | str]:
        return {"state": self.state, "error_frames": self.error_frames, "bus_off_events": self.bus_off_events,
                "failures": self.failures, "reopens": self.reopens, "last_error": self.last_error}
