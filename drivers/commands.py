"""Writing the damper current-driver commands: one frame per damper per tick.

A failed send is counted and raised as BusError so the runtime goes to its safe state; the writer
never retries on the tick path (a retry would make the next tick late too).
"""

from __future__ import annotations

from collections.abc import Callable

import can
import numpy as np

from core.errors import BusError
from drivers.bus import data_frame
from drivers.codec import MODE_NORMAL, RigCodec
from drivers.frame_kernel import CommandTables
from drivers.rig_config import RigConfig


class CommandWriter:
    """Encodes cmd_V (one value per damper, already clamped by the guard) and sends it."""

    def __init__(self, bus: can.BusABC, codec: RigCodec, rig: RigConfig, *,
                 on_failure: Callable[[BaseException], None] | None = None) -> None:
        self._bind(bus)
        self.codec = codec
        self.rig = rig
        self._n = rig.n_dampers
        self.tables = CommandTables(codec)  # the layout the loop's compiled tick encodes into (send_encoded)
        self._frames = tuple(zip(self.tables.can_ids, [8 * d for d in range(self._n)],
                                 [8 * d + n for d, n in enumerate(self.tables.lengths)], strict=True))
        self.sent = 0
        self.send_errors = 0
        self.last_error = ""
        self._on_failure = on_failure

    def rebind(self, bus: can.BusABC) -> None:
        """Use a reopened bus (BusHealth.reopen); counters are kept."""
        self._bind(bus)

    def _bind(self, bus: can.BusABC) -> None:
        self.bus = bus
        send_data = getattr(bus, "send_data", None)  # InProcessBus: a data frame sent without its Message
        self._send_data = send_data if send_data is not None else \
            lambda can_id, data: self.bus.send(data_frame(can_id, data))

    def write(self, cmd_V: np.ndarray, counter: int, mode: int = MODE_NORMAL) -> None:
        """Send one command frame per damper with this counter (the tick whose sensors produced it)."""
        encode = self.codec.encode_command
        for i in range(self._n):
            self._send(i, encode(i, float(cmd_V[i]), counter, mode))

    def send_encoded(self) -> None:
        """Send the payloads the loop's compiled tick encoded into ``tables`` (one frame per damper)."""
        payload, send_data = self.tables.payload_bytes, self._send_data
        for i, (can_id, a, b) in enumerate(self._frames):
            try:
                send_data(can_id, payload[a:b])
            except (can.CanError, OSError) as exc:
                self._failed(i, exc)
            self.sent += 1

    def _send(self, i: int, msg: can.Message) -> None:
        try:
            self.bus.send(msg)
        except (can.CanError, OSError) as exc:
            self._failed(i, exc)
        self.sent += 1

    def _failed(self, i: int, exc: BaseException) -> None:
        self.send_errors += 1
        self.last_error = str(exc)
        if self._on_failure is not None:
            self._on_failure(exc)
        raise BusError(f"sending DAMPER_CMD_{self.rig.dampers[i].name} on {self.rig.can_channel} failed: "
                       f"{exc}; check `ip link show {self.rig.can_channel}` (the runtime goes safe)") from exc
