"""Opening the CAN bus: SocketCAN on rigs and vcan, python-can's virtual bus for in-process tests.

``open_bus('vcan0', rig)`` is what the runtime and the plant use; ``'virtual'`` / ``'virtual:NAME'``
is an in-process bus only (threads of one Python process: unit tests, hosts whose kernel has no
CAN). Never anything that leaves the machine (python-can's udp_multicast is deliberately refused).
"""

from __future__ import annotations

import inspect
import queue
import socket
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from pathlib import Path

import can
from can.interfaces.virtual import VirtualBus, channels_lock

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


#: can.Message's leading parameters, in order. python-can documents keywords, and binding twelve keywords costs
#: ~0.7 us a frame more than passing them by position (measured here), so where this order holds (python-can
#: 4.x) frames are built positionally; if a release ever reorders them, the keyword form is used instead.
_MESSAGE_PARAMS = ("timestamp", "arbitration_id", "is_extended_id", "is_remote_frame", "is_error_frame", "channel",
                   "dlc", "data", "is_fd", "is_rx", "bitrate_switch", "error_state_indicator")
MESSAGE_POSITIONAL = tuple(inspect.signature(can.Message).parameters)[:len(_MESSAGE_PARAMS)] == _MESSAGE_PARAMS

if MESSAGE_POSITIONAL:
    def data_frame(can_id: int, data: bytearray) -> can.Message:
        """A classic 11-bit data frame owning data (no copy), as can.Message(arbitration_id=..., data=...,
        is_extended_id=False) builds it."""
        return can.Message(0.0, can_id, False, False, False, None, len(data), data)
else:  # pragma: no cover - a python-can whose Message takes its arguments in another order
    def data_frame(can_id: int, data: bytearray) -> can.Message:
        """A classic 11-bit data frame owning data (no copy)."""
        return can.Message(arbitration_id=can_id, data=data, is_extended_id=False)


def _compile_filters(filters: Sequence[dict] | None) -> tuple[tuple[bool | None, int, int], ...] | None:
    """python-can filter dicts as (extended or None, can_id, can_mask) tuples, for BusABC._matches_filters'
    rule without its per-frame dict look-ups."""
    if filters is None:
        return None
    return tuple((f["extended"] if "extended" in f else None, f["can_id"], f["can_mask"]) for f in filters)


if isinstance(getattr(threading.Condition(), "_waiters", None), deque):
    def _waiting(q: queue.Queue) -> bool:
        """Whether a receiver waits in get() (a blocking recv): Queue.put notifies every time, and notify() is
        ~1-2 us of Python on the loop's tick with the caches cold; with nobody waiting it does nothing."""
        return bool(q.not_empty._waiters)  # noqa: SLF001 - CPython's Condition keeps its waiters here
else:  # pragma: no cover - a Python whose Condition keeps its waiters elsewhere: always notify
    def _waiting(q: queue.Queue) -> bool:
        return True


def _matches(compiled: tuple[tuple[bool | None, int, int], ...], msg: can.Message) -> bool:
    return _id_matches(compiled, msg.arbitration_id, msg.is_extended_id)


def _id_matches(compiled: tuple[tuple[bool | None, int, int], ...], can_id: int, ext: bool) -> bool:
    return any((e is None or e == ext) and not (i ^ can_id) & k for e, i, k in compiled)


#: frames a records receive queue holds before it drops new ones (a SocketCAN socket's receive queue is bounded
#: too): ~800 ticks of the rig's traffic unread
RECEIVE_RING_FRAMES = 4096


class _RecordQueue(queue.Queue):
    """An InProcessBus receive queue whose frames sit in a ``RecordRing`` (``InProcessBus.keep_records``):
    each frame's RECORD packed by the sender, where the frame is hot, and read in place by the reader's compiled
    code. Its bus's filters apply when a frame is sent, as SocketCAN's kernel filters apply before a frame is
    queued, so the receiver never looks at a frame to drop it. Queue's get/put (recv with a timeout, a python-can
    VirtualBus sender's put) work on the ring through _qsize/_put/_get."""

    filters: tuple[tuple[bool | None, int, int], ...] | None = None

    def _init(self, maxsize: int) -> None:
        self.ring = RecordRing(RECEIVE_RING_FRAMES)  # its channel: set by keep_records

    def _qsize(self) -> int:
        return len(self.ring)

    def _put(self, item: can.Message) -> None:
        """Queue.put's store (a python-can VirtualBus sender, or a bounded queue): filtered here."""
        if self.filters is not None and not _matches(self.filters, item):
            return
        self.ring.push(item)

    def _get(self) -> can.Message:
        return self.ring.pop()


class InProcessBus(VirtualBus):
    """python-can's virtual bus with a drain for the 1 kHz tick and a send without deepcopy.

    The per-frame path of ``recv(0)`` here is a locked queue get, the software filter, a log call and,
    after the last frame, a ``queue.Empty`` raised and caught: about 4 us a frame hot and three times that
    with the caches cold after the loop's sleep. (It also returns None at the first frame the software
    filter drops, leaving the frames behind it for the next tick.) ``drain()`` takes everything under one
    lock (measured on five frames: 21 -> 10 us hot, 63 -> 34 us cold, decoding included). ``send`` builds
    one new Message per receiver (what python-can's deepcopy does, without the copy machinery). Same
    channels, filters and semantics: a python-can VirtualBus on the same channel sees the same traffic.

    The filters are matched from tuples compiled when they change (BusABC's rule, without its dict look-ups:
    ~0.6 us a frame here; recompiled when ``_filters`` is another object, so a list mutated in place after
    set_filters is not seen, as with socketcan's kernel filters), and a frame for an unbounded receive queue
    (python-can's default) is appended under the queue's lock directly: Queue.put's body when it cannot block.

    A receiver that asked for records (``keep_records``: the sensor reader) receives into a ``RecordRing``: each
    frame's RECORD packed by the sender, read in place by the reader's compiled code.
    """

    _compiled_from: object = None  # the filter list _compiled was built from
    _compiled: tuple[tuple[bool | None, int, int], ...] = ()

    def drain(self) -> list[can.Message]:
        """Every frame received since the last call that passes the bus filters (never blocks)."""
        self._check_if_open()
        q = self.queue
        if type(q) is _RecordQueue:  # (keep_records) filtered when sent
            with q.mutex:
                frames = q.ring.take()
                if q.maxsize > 0:
                    q.not_full.notify_all()
            return frames
        with q.mutex:
            if not q.queue:
                return []
            frames = list(q.queue)
            q.queue.clear()
            if q.maxsize > 0:  # only a bounded queue has senders waiting for room (Queue.get's notify)
                q.not_full.notify_all()
        filters = self._filters
        if filters is None:
            return frames
        if filters is not self._compiled_from:  # set_filters() or a direct assignment
            self._compiled = _compile_filters(filters)
            self._compiled_from = filters
        compiled = self._compiled
        if len(compiled) == 1:  # the rig's id block: one filter
            ext, can_id, mask = compiled[0]
            if ext is None:
                return [m for m in frames if not (can_id ^ m.arbitration_id) & mask]
            return [m for m in frames if m.is_extended_id == ext and not (can_id ^ m.arbitration_id) & mask]
        return [m for m in frames if _matches(compiled, m)]

    def keep_records(self) -> RecordRing:
        """From now on receive into a ``RecordRing`` (SensorReader asks for it) and return it: each frame's
        RECORD is packed by the sender, where the frame is hot, and the reader's compiled code takes a tick's
        frames from the ring in place (measured in session 7: drain and pack of five frames 16 -> ~4 us in a
        run, as a list of records; in place, no Python at all). This bus's filters then apply when a frame is
        sent (frames already queued are filtered now). recv() and drain() keep working on the same ring."""
        old = self.queue
        if type(old) is _RecordQueue:
            return old.ring
        new = _RecordQueue(old.maxsize)
        new.ring.channel = self.channel_id  # every frame on this channel carries its name (VirtualBus.send)
        new.filters = _compile_filters(self._filters)
        with channels_lock, old.mutex:
            for msg in old.queue:
                new._put(msg)  # noqa: SLF001 - filling the new queue before anyone can see it
            self.channel[next(k for k, q in enumerate(self.channel) if q is old)] = new
            self.queue = new
        return new.ring

    def check_open(self) -> None:
        """Raise CanOperationError if this bus was shut down (what a drain would raise; a records receiver
        takes its frames from the ring without calling the bus)."""
        self._check_if_open()

    def _apply_filters(self, filters: Sequence[dict] | None) -> None:
        """set_filters(): a records queue applies the new filters to frames sent from now on."""
        q = getattr(self, "queue", None)
        if type(q) is _RecordQueue:
            q.filters = _compile_filters(filters)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._check_if_open()
        self._deliver(msg.timestamp if self.preserve_timestamps else time.time(), msg.arbitration_id,
                      msg.is_extended_id, msg.is_remote_frame, msg.is_error_frame, msg.dlc, msg.data, msg.is_fd,
                      msg.bitrate_switch, msg.error_state_indicator, timeout)

    def send_data(self, can_id: int, data: bytearray) -> None:
        """send(data_frame(can_id, data)) without building that frame: each receiver's Message is built
        directly (the loop's compiled tick sends its encoded command payloads this way)."""
        self._check_if_open()
        self._deliver(0.0 if self.preserve_timestamps else time.time(), can_id, False, False, False, len(data), data,
                      False, False, False, None)

    def _deliver(self, timestamp: float, can_id: int, ext: bool, rtr: bool, err: bool, dlc: int, data: bytearray,
                 fd: bool, brs: bool, esi: bool, timeout: float | None) -> None:
        """A new Message per receiver (what python-can's deepcopy does, without the copy machinery); a receiver
        that keeps records (the sensor reader) gets the frame's record only (RecordRing.push_fields)."""
        all_sent = True
        own = self.queue
        channel_id = self.channel_id
        for bus_queue in self.channel:
            if bus_queue is own and not self.receive_own_messages:
                continue
            kind = type(bus_queue)
            if kind is _RecordQueue and bus_queue.maxsize <= 0 and len(data) <= 8:
                filters = bus_queue.filters
                if filters is not None and not _id_matches(filters, can_id, ext):
                    continue  # the receiver's filters, as a kernel filter: never queued
                word, flags = id_word(can_id, ext, rtr, err), flag_bits(fd, brs, esi, bus_queue is not own)
                with bus_queue.mutex:  # a full ring drops and counts the frame (RecordRing.dropped)
                    bus_queue.ring.push_fields(word, dlc & 0xFF, b"" if rtr else data, flags, timestamp)
                    bus_queue.unfinished_tasks += 1
                    if _waiting(bus_queue):
                        bus_queue.not_empty.notify()
                continue
            if MESSAGE_POSITIONAL:
                copy = can.Message(timestamp, can_id, ext, rtr, err, channel_id, dlc, bytearray(data), fd,
                                   bus_queue is not own, brs, esi)
            else:  # pragma: no cover - see MESSAGE_POSITIONAL
                copy = can.Message(timestamp=timestamp, arbitration_id=can_id, is_extended_id=ext,
                                   is_remote_frame=rtr, is_error_frame=err, channel=channel_id, dlc=dlc,
                                   data=bytearray(data), is_fd=fd, is_rx=bus_queue is not own, bitrate_switch=brs,
                                   error_state_indicator=esi)
            if kind is queue.Queue and bus_queue.maxsize <= 0:  # unbounded: Queue.put's body, it never waits
                with bus_queue.mutex:
                    bus_queue.queue.append(copy)
                    bus_queue.unfinished_tasks += 1
                    if _waiting(bus_queue):
                        bus_queue.not_empty.notify()
                continue
            try:
                bus_queue.put(copy, block=True, timeout=timeout)  # a records queue filters in _put
            except queue.Full:
                all_sent = False
        if not all_sent:
            raise can.CanOperationError("Could not send message to one or more recipients")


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


def rig_filters(rig: RigConfig | None, ids: Sequence[int] | None = None) -> list[dict] | None:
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
    try:
        return can.Bus(interface="socketcan", channel=spec, receive_own_messages=receive_own_messages,
                       can_filters=filters)
    except (OSError, can.CanError) as exc:
        raise BusError(f"cannot open CAN bus {spec!r}: {exc}; check `ip link show {spec}`") from exc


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
