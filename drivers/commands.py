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
from drivers.codec import MODE_NORMAL, RigCodec, rejected
from drivers.frame_kernel import CommandTables, encode_commands
from drivers.rig_config import RigConfig


class CommandWriter:
    """Encodes cmd_V (one value per damper, already clamped by the guard) and sends it."""

    def __init__(self, bus: can.BusABC, codec: RigCodec, rig: RigConfig, *,
                 on_failure: Callable[[BaseException], None] | None = None) -> None:
        self._fd, self._brs = codec.fd, codec.brs  # a CAN FD rig: the commands are FD frames too
        self._bind(bus)
        self.codec = codec
        self.rig = rig
        self._n = rig.n_dampers
        self.tables = t = CommandTables(codec)  # the frames' layout, encoded in compiled code (encode_commands)
        self._encode_args = (t.layout, t.scale, t.crc, t.payload)
        self._v_max = [w[2] for w in codec.command_wire()]
        encode_commands(np.zeros(self._n), 0, MODE_NORMAL, *self._encode_args)  # compiled (or loaded) now
        self._frames = tuple(zip(self.tables.can_ids, [8 * d for d in range(self._n)],
                                 [8 * d + n for d, n in enumerate(self.tables.lengths)], strict=True))
        self._checked: np.ndarray | None = None  # the last array found to be the encoder's float64 (n,) vector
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
            lambda can_id, data, fd, brs: self.bus.send(data_frame(can_id, data, fd, brs))

    def write(self, cmd_V: np.ndarray, counter: int, mode: int = MODE_NORMAL) -> None:
        """Send one command frame per damper with this counter (the tick whose sensors produced it); a value
        outside 0..v_max (the guard clamps: a bug) is a FrameError and nothing is sent."""
        if cmd_V is not self._checked:  # the loop passes the guard's own array every tick: checked once
            if type(cmd_V) is not np.ndarray or cmd_V.dtype != np.float64 or cmd_V.shape != (self._n,):
                cmd_V = np.array(cmd_V, dtype=np.float64).reshape(self._n)  # the compiled encoder's one signature
            else:
                self._checked = cmd_V
        if not encode_commands(cmd_V, counter, mode, *self._encode_args):
            self._refuse(cmd_V)
        self._send_payloads()

    def send_encoded(self, cmd_V: np.ndarray, encoded: bool) -> None:
        """Send the frames already encoded into ``tables.payload`` (the loop's compiled tick calls the same
        ``encode_commands`` on these tables); encoded False: it refused cmd_V, raised here as ``write`` does."""
        if not encoded:
            self._refuse(cmd_V)
        self._send_payloads()

    def _refuse(self, cmd_V: np.ndarray) -> None:
        """The FrameError of a command the encoder refused (the first value outside 0..v_max, or NaN)."""
        bad = next(i for i in range(self._n) if not 0.0 <= float(cmd_V[i]) <= self._v_max[i])
        raise rejected("range", f"DAMPER_CMD_{self.rig.dampers[bad].name}: cmd_V={float(cmd_V[bad])} outside "
                                f"0..{self._v_max[bad]} V; clamp it in the guard before encoding")

    def _send_payloads(self) -> None:
        """One frame per damper from the encoded payloads in ``tables``."""
        payload, send_data, fd, brs = self.tables.payload_bytes, self._send_data, self._fd, self._brs
        for i, (can_id, a, b) in enumerate(self._frames):
            try:
                send_data(can_id, payload[a:b], fd, brs)
            except (can.CanError, OSError) as exc:
                self._failed(f"DAMPER_CMD_{self.rig.dampers[i].name}", exc)
            self.sent += 1

    def send_heartbeat(self, tick: int, state: str, faults: int) -> None:
        """The runtime's heartbeat on the commands' bus, failing as a command does: python-can raises
        CanOperationError (not an OSError) on a down interface, and the loop must see a BusError to go safe
        rather than die."""
        msg = self.codec.encode_heartbeat(tick, state, faults)
        try:
            self.bus.send(msg)
        except (can.CanError, OSError) as exc:
            self._failed("HEARTBEAT", exc)

    def _failed(self, frame: str, exc: BaseException) -> None:
        self.send_errors += 1
        self.last_error = str(exc)
        if self._on_failure is not None:
            self._on_failure(exc)
        raise BusError(f"sending {frame} on {self.rig.can_channel} failed: "
                       f"{exc}; check `ip link show {self.rig.can_channel}` (the runtime goes safe)") from exc
