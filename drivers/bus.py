"""Opening the CAN bus: SocketCAN on rigs and vcan, python-can's virtual bus for in-process tests.

``open_bus('vcan0', rig)`` is what the runtime and the plant use; ``'virtual'`` / ``'virtual:NAME'``
is an in-process bus only (``InProcessBus``: threads of one Python process, unit tests, hosts whose kernel has
no CAN). Never anything that leaves the machine (python-can's udp_multicast is deliberately refused).
"""

from __future__ import annotations

import socket
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from pathlib import Path

import can
from can.typechecking import CanFilter

from core.errors import BusError, ConfigError
from drivers.record_ring import RecordRing, flag_bits, id_word
from drivers.rig_config import RigConfig

VIRTUAL_DEFAULT_CHANNEL = "quakeloop"
ARPHRD_CAN = 280
NET_DIR = Path("/sys/class/net")

_FIX_NO_IF = ("create it: sudo modprobe vcan && sudo ip link add dev {ch} type vcan && sudo ip link set up {ch}, "
              "or pass --bus virtual for an in-process bus")
_FIX_NO_CAN = ("SocketCAN needs a kernel with CONFIG_CAN (a lab machine); here run the vcan tests through "
               "scripts/run_vcan_tests.sh (it boots a VM), or pass --bus virtual for an in-process bus")


#: can.Message's leading parameters in the order its documentation gives them (and _deliver passes them)
MESSAGE_PARAMETERS = ("timestamp", "arbitration_id", "is_extended_id", "is_remote_frame", "is_error_frame", "channel",
                      "dlc", "data", "is_fd", "is_rx", "bitrate_switch", "error_state_indicator")


def data_frame(can_id: int, data: bytearray, fd: bool = False, brs: bool = False) -> can.Message:
    """An 11-bit data frame owning data (no copy): classic, or CAN FD (with bit-rate switch if brs) when fd."""
    if fd:
        return can.Message(arbitration_id=can_id, data=data, is_extended_id=False, is_fd=True, bitrate_switch=brs)
    return can.Message(arbitration_id=can_id, data=data, is_extended_id=False)


def _compile_filters(filters: Sequence[CanFilter] | None) -> tuple[tuple[bool | None, int, int], ...] | None:
    """python-can filter dicts as (extended or None, can_id, can_mask) tuples: BusABC's matching rule (an id
    matches when ``id & can_mask == can_id & can_mask``), applied when a frame is sent, as a kernel filter is."""
    if filters is None:
        return None
    return tuple((f["extended"] if "extended" in f else None, f["can_id"], f["can_mask"]) for f in filters)


def _id_matches(compiled: tuple[tuple[bool | None, int, int], ...], can_id: int, ext: bool) -> bool:
    return any((e is None or e == ext) and not (i ^ can_id) & k for e, i, k in compiled)


#: frames a receiver holds before it drops new ones (a SocketCAN socket's receive queue is bounded too): ~800
#: ticks of the rig's traffic unread
RECEIVE_RING_FRAMES = 4096
#: the same bound for a receiver that takes Messages (a plant node, a test's peer)
RECEIVE_QUEUE_FRAMES = 1 << 16

#: ids whose filter decision a receiver remembers before it starts over (random traffic cannot grow it unbounded)
MAX_REMEMBERED_IDS = 4096
#: the open in-process buses of each channel name (a tuple, replaced on open/close: a send reads it unlocked)
_channels: dict[str, tuple[InProcessBus, ...]] = {}
_channels_lock = threading.Lock()


class InProcessBus(can.BusABC):
    """An in-process CAN bus for the threads of one Python process (unit tests, hosts whose kernel has no CAN),
    written on python-can's documented backend hooks (``send``, ``_recv_internal``, ``_apply_filters``,
    ``shutdown``) with nothing of another backend's internals.

    Every bus on a channel receives what the others send (its own frames only with ``receive_own_messages``),
    filtered when sent, as SocketCAN's kernel filters apply before a frame is queued. A receiver takes Messages
    (``recv``, ``drain``), or, once asked for records (``keep_records``: the sensor reader), each frame's record
    packed by the sender into a ``RecordRing`` that the reader's compiled code reads in place, with no Message
    built at all. ``send_data`` sends a data frame without building its Message (the command writer). A blocked
    ``recv`` waits on a condition, notified only when a receiver waits.
    """

    def __init__(self, channel: str = VIRTUAL_DEFAULT_CHANNEL, can_filters: Sequence[CanFilter] | None = None,
                 receive_own_messages: bool = False, preserve_timestamps: bool = False, **kwargs: object) -> None:
        self.channel_id = channel
        self.channel_info = f"in-process channel {channel!r}"
        self.receive_own_messages = receive_own_messages
        self.preserve_timestamps = preserve_timestamps
        # a plain Lock under the condition (nothing here takes it twice): a sender enters it directly, as C code,
        # instead of through Condition.__enter__
        self._lock = threading.Lock()
        self._cond = threading.Condition(self._lock)
        self._messages: deque[can.Message] = deque()
        self._ring: RecordRing | None = None
        self._waiting = 0  # receivers blocked in recv (a send notifies only then)
        self._compiled: tuple[tuple[bool | None, int, int], ...] | None = None
        self._takes_id: dict[int, bool] = {}  # (ext << 29 | id) -> whether the filters take it, filled as frames come
        self.rx_dropped = 0  # Messages dropped on a full receive queue
        self._open = True
        super().__init__(channel=channel, can_filters=can_filters, **kwargs)
        with _channels_lock:
            _channels[channel] = (*_channels.get(channel, ()), self)

    # -- the backend hooks -----------------------------------------------------------------------------------
    def _apply_filters(self, filters: Sequence[CanFilter] | None) -> None:
        """set_filters(): applied to frames sent from now on (the sender matches them)."""
        self._compiled = _compile_filters(filters)
        self._takes_id = {}

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        """The oldest frame (filtered when sent), waiting up to timeout (None: forever) on the condition."""
        with self._cond:
            if not self._pending():
                self.check_open()
                if timeout is not None and timeout <= 0:
                    return None, True
                if not self._wait_locked(timeout):
                    return None, True
            ring = self._ring
            return (ring.pop() if ring is not None and len(ring) else self._messages.popleft()), True

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.check_open()
        self._deliver(msg.timestamp if self.preserve_timestamps else time.time(), msg.arbitration_id,
                      msg.is_extended_id, msg.is_remote_frame, msg.is_error_frame, msg.dlc, msg.data, msg.is_fd,
                      msg.bitrate_switch, msg.error_state_indicator)

    def shutdown(self) -> None:
        with _channels_lock:
            others = tuple(b for b in _channels.get(self.channel_id, ()) if b is not self)
            if others:
                _channels[self.channel_id] = others
            else:
                _channels.pop(self.channel_id, None)
        with self._cond:
            self._open = False
            self._cond.notify_all()
        super().shutdown()

    # -- what the drivers use beyond BusABC -------------------------------------------------------------------
    def send_data(self, can_id: int, data: bytearray, fd: bool = False, brs: bool = False) -> None:
        """send(data_frame(can_id, data, fd, brs)) without building that frame: each receiver gets its record, or
        a Message built for it (the loop's command writer sends its encoded payloads this way)."""
        if not self._open:
            self.check_open()
        self._deliver(0.0 if self.preserve_timestamps else time.time(), can_id, False, False, False, len(data), data,
                      fd, brs, False)

    def drain(self) -> list[can.Message]:
        """Every frame received since the last call (never blocks)."""
        self.check_open()
        with self._cond:
            frames = list(self._messages)
            self._messages.clear()
            if self._ring is not None:
                frames = self._ring.take() + frames
        return frames

    def keep_records(self) -> RecordRing:
        """From now on receive into a ``RecordRing`` (SensorReader asks for it) and return it: each frame's
        record is packed by the sender, where the frame is hot, and the reader's compiled code takes a tick's
        frames from the ring in place. Frames already queued move into it; recv() and drain() keep working."""
        with self._cond:
            if self._ring is None:
                ring = RecordRing(RECEIVE_RING_FRAMES, channel=self.channel_id)
                while self._messages:
                    ring.push(self._messages.popleft())
                self._ring = ring
            return self._ring

    def wait_for_frames(self, timeout: float) -> bool:
        """Block until a frame waits for this bus (without taking it) or timeout seconds passed; whether one waits
        (a lockstep reader waits here, then reads the records ring in compiled code)."""
        with self._cond:
            if not self._pending() and timeout > 0:
                self.check_open()
                return self._wait_locked(timeout)
            self.check_open()
            return self._pending()

    def _wait_locked(self, timeout: float | None) -> bool:
        """With the condition held: wait until a frame is pending or the bus is shut down (a sender notifies only
        while someone waits), then check it is open; whether a frame is pending."""
        self._waiting += 1
        try:
            self._cond.wait_for(lambda: self._pending() or not self._open, timeout)
        finally:
            self._waiting -= 1
        self.check_open()
        return self._pending()

    def check_open(self) -> None:
        """Raise CanOperationError if this bus was shut down (a records receiver takes its frames from the ring
        without calling the bus: it checks this instead)."""
        if not self._open:
            raise can.CanOperationError(f"in-process bus {self.channel_id!r} is shut down")

    def _pending(self) -> bool:
        ring = self._ring
        return bool(self._messages) or (ring is not None and len(ring) > 0)

    def _deliver(self, timestamp: float, can_id: int, ext: bool, rtr: bool, err: bool, dlc: int,
                 data: bytes | bytearray, fd: bool, brs: bool, esi: bool) -> None:
        """The frame to every other open bus of the channel whose filters take it (and to this one if it
        receives its own): a record into a records ring, else a Message of its own."""
        word = -1
        for rx in _channels.get(self.channel_id, ()):
            own = rx is self
            if own and not self.receive_own_messages:
                continue
            if rx._compiled is not None and not err and not rx._takes(can_id, ext):  # noqa: SLF001 - the same class
                continue  # the receiver's id filters, as a kernel filter: never queued (an error frame passes them)
            with rx._lock:  # noqa: SLF001
                ring = rx._ring  # noqa: SLF001
                if ring is not None and len(data) <= 8:
                    if word < 0:
                        word = id_word(can_id, ext, rtr, err)
                    ring.push_fields(word, dlc & 0xFF, b"" if rtr else data, flag_bits(fd, brs, esi, not own),
                                     timestamp)  # a full ring drops and counts the frame (RecordRing.dropped)
                elif ring is None and len(rx._messages) >= RECEIVE_QUEUE_FRAMES:  # noqa: SLF001
                    rx.rx_dropped += 1
                    continue
                else:
                    # by position, in can.Message's documented parameter order (cheaper than keywords on the
                    # frame path; tests/unit/test_drivers_sensors.py checks the order against the pinned python-can)
                    msg = can.Message(timestamp, can_id, ext, rtr, err, self.channel_id, dlc, bytearray(data), fd,
                                      not own, brs, esi)
                    if ring is not None:
                        ring.push(msg)  # more than a record holds (FD data): the Message kept in the ring
                    else:
                        rx._messages.append(msg)  # noqa: SLF001
                if rx._waiting:  # noqa: SLF001
                    rx._cond.notify()  # noqa: SLF001


    def _takes(self, can_id: int, ext: bool) -> bool:
        """Whether this bus's filters take the id: matched once per id, then remembered (until set_filters)."""
        key = can_id | ext << 29
        takes = self._takes_id.get(key)
        if takes is None:
            compiled = self._compiled
            takes = compiled is None or _id_matches(compiled, can_id, ext)
            if len(self._takes_id) >= MAX_REMEMBERED_IDS:
                self._takes_id = {}
            self._takes_id[key] = takes
        return takes


def receiver(bus: can.BusABC) -> Callable[[], list[can.Message]]:
    """A function returning the frames received since its last call, without blocking: the bus's drain()
    where it has one (InProcessBus), else recv(0) until nothing is left (socketcan: one read per frame)."""
    drain = getattr(bus, "drain", None)
    if drain is not None:
        return drain

    def recv_all() -> list[can.Message]:
        frames = []
        msg = bus.recv(0.0)
        while msg is not None:
            frames.append(msg)
            msg = bus.recv(0.0)
        return frames

    return recv_all


def is_virtual(spec: str) -> bool:
    return spec == "virtual" or spec.startswith("virtual:")


def kernel_has_can() -> bool:
    """Whether this kernel can open a raw CAN socket at all (CONFIG_CAN)."""
    if not hasattr(socket, "AF_CAN"):
        return False
    try:
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
    except OSError:
        return False
    return True


def socketcan_available(channel: str) -> bool:
    """True when channel is an existing CAN interface (vcan or real) and raw CAN sockets work."""
    dev = NET_DIR / channel
    try:
        if int((dev / "type").read_text().strip()) != ARPHRD_CAN:
            return False
    except (OSError, ValueError):
        return False
    return kernel_has_can()


def rig_filters(rig: RigConfig | None, ids: Sequence[int] | None = None) -> list[CanFilter] | None:
    """Kernel receive filters: exact ids if given, else the rig's whole id block (so unknown ids of the
    block still reach the reader and are counted, while foreign traffic never wakes us up)."""
    if ids is not None:
        return [{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in ids]
    if rig is None:
        return None
    return [{"can_id": rig.id_base & rig.id_mask, "can_mask": rig.id_mask, "extended": False}]


def open_bus(spec: str, rig: RigConfig | None = None, *, ids: Sequence[int] | None = None,
             receive_own_messages: bool = False) -> can.BusABC:
    """A python-can bus for spec: an interface name (socketcan) or 'virtual[:NAME]' (in-process)."""
    filters = rig_filters(rig, ids)
    if not spec:
        raise ConfigError("empty bus spec; use an interface name (vcan0, can0) or 'virtual'")
    if spec.startswith("udp") or ":" in spec and not is_virtual(spec):
        raise ConfigError(f"bus {spec!r}: only socketcan interfaces and 'virtual[:NAME]' are supported "
                          "(network transports such as udp_multicast would leave this machine)")
    if is_virtual(spec):
        channel = spec.partition(":")[2] or VIRTUAL_DEFAULT_CHANNEL
        return InProcessBus(channel=channel, receive_own_messages=receive_own_messages, can_filters=filters)
    if not socketcan_available(spec):
        if not kernel_has_can():
            raise BusError(f"cannot open CAN bus {spec!r}: this kernel has no CAN support; {_FIX_NO_CAN}")
        raise BusError(f"cannot open CAN bus {spec!r}: no CAN interface of that name; {_FIX_NO_IF.format(ch=spec)}")
    fd = bool(rig is not None and rig.fd)
    if fd:
        check_fd_mtu(spec)
    try:
        return can.Bus(interface="socketcan", channel=spec, receive_own_messages=receive_own_messages,
                       can_filters=filters, fd=fd)
    except (OSError, can.CanError) as exc:
        raise BusError(f"cannot open CAN bus {spec!r}: {exc}; check `ip link show {spec}`") from exc


#: the MTU of a CAN interface that carries CAN FD frames (struct canfd_frame); 16 is classic only
CANFD_MTU_BYTES = 72


def check_fd_mtu(channel: str) -> None:
    """A rig config with fd = true needs an FD-capable interface: a classic one (MTU 16) refuses every FD frame
    with EINVAL at the first send, so say it before the run, with the fix."""
    try:
        mtu = int((NET_DIR / channel / "mtu").read_text().strip())
    except (OSError, ValueError):
        return  # no sysfs entry to read: the interface checks above have spoken
    if mtu < CANFD_MTU_BYTES:
        raise BusError(f"CAN bus {channel!r}: the rig config says [bus] fd = true but the interface's MTU is {mtu} "
                       f"(classic CAN only); for vcan: ip link set {channel} down && ip link set {channel} mtu 72 && "
                       f"ip link set {channel} up; for a controller: ip link set {channel} type can bitrate 1000000 "
                       f"dbitrate 5000000 fd on (or set fd = false in the rig config)")


def interface_up(channel: str) -> bool | None:
    """Administrative + operational state of a network interface; None if it does not exist.

    vcan reports operstate 'unknown' while up, so the IFF_UP flag decides; a real CAN controller
    in bus-off loses its carrier (operstate 'down') with IFF_UP still set, which counts as down here.
    """
    dev = NET_DIR / channel
    try:
        flags = int((dev / "flags").read_text().strip(), 16)
        oper = (dev / "operstate").read_text().strip()
    except (OSError, ValueError):
        return None
    return bool(flags & 0x1) and oper in ("up", "unknown")
