"""Received CAN frames as fixed-size records in a ring the reader's compiled code reads in place.

One producer side (a bus's senders, serialised by the receive queue's lock, or the reader filling its own
ring from a SocketCAN recv) and one consumer (the reader's tick). The records (``RECORD``, 24 bytes: id word,
DLC, length, flags, timestamp, 8 data bytes) sit in a power-of-two buffer; the head and tail are absolute
frame counts in an int64 array, so ``drivers.frame_kernel.accept_records`` and the loop's compiled tick take
a tick's frames without any Python: they read head and tail, decode records ``tail..head-1`` and advance the
tail. A frame's Message (the sender's, or one built from the record when the sender gave none) is there for
``recv``/``drain`` callers (``frame(k)``).

Publishing: a producer writes the record (and the Message, if any) first and moves the head last, in one
store. A Python producer may lose the GIL between those statements, but a consumer only reads slots below
the head, and every hand-over of the GIL orders memory; the compiled consumers hold the GIL while they run
(they are not ``nogil``), so no producer runs during them. A full ring drops the new frame and counts it
(``dropped``), as a SocketCAN socket whose receive queue is full drops and counts; it is never silently
unbounded.
"""

from __future__ import annotations

import struct

import can
import numpy as np

#: a frame as the reader's compiled decode takes it (drivers.frame_kernel): the id word with the EXT, RTR, ERR
#: flags in bits 31, 30, 29 as in struct can_frame, the DLC, the data's length, the Message's other flags
#: (FLAG_*), a pad byte, the timestamp (float64), 8 data bytes
RECORD = struct.Struct("=IBBBxd8s")
#: the flags byte: is_fd, bitrate_switch, error_state_indicator, and sent by this bus itself (is_rx False)
FLAG_FD, FLAG_BRS, FLAG_ESI, FLAG_TX = 1, 2, 4, 8


def id_word(can_id: int, ext: bool, rtr: bool, err: bool) -> int:
    """A record's id word: the id with the EXT, RTR, ERR flags in bits 31, 30, 29 (as struct can_frame)."""
    return can_id & 0x1FFFFFFF | ext << 31 | rtr << 30 | err << 29


def flag_bits(fd: bool, brs: bool, esi: bool, is_rx: bool) -> int:
    """A record's flags byte (FLAG_*)."""
    return fd | brs << 1 | esi << 2 | (not is_rx) << 3


def _id_word(msg: can.Message) -> int:
    return id_word(msg.arbitration_id, msg.is_extended_id, msg.is_remote_frame, msg.is_error_frame)


def _flags(msg: can.Message) -> int:
    return flag_bits(msg.is_fd, msg.bitrate_switch, msg.error_state_indicator, msg.is_rx)


def frame_record(msg: can.Message) -> bytes:
    """msg as a RECORD (data beyond 8 bytes cut; its length kept, so such a frame fails any DLC check)."""
    data = msg.data
    return RECORD.pack(_id_word(msg), msg.dlc & 0xFF, min(len(data), 255), _flags(msg), msg.timestamp, data)


def pack_record_into(buffer: bytearray, offset: int, msg: can.Message) -> None:
    """frame_record(msg) written into buffer at offset."""
    data = msg.data
    RECORD.pack_into(buffer, offset, _id_word(msg), msg.dlc & 0xFF, min(len(data), 255), _flags(msg),
                     msg.timestamp, data)


#: ctr indices: frames pushed (head), frames consumed (tail), frames dropped because the ring was full
HEAD, TAIL, DROPPED = range(3)
RECORD_SIZE = RECORD.size


class RecordRing:
    """``capacity`` (a power of two) frames as records, head/tail/dropped in ``ctr``.

    A frame pushed as a Message keeps it (``push``: a python-can sender's frame, or one a record cannot hold
    whole); a frame pushed as fields (``push_fields``: an InProcessBus sender) has only its record, and its
    Message is built from the record if someone asks for it (``frame``/``pop``/``take``): the reader's compiled
    tick never does, so the in-process traffic creates no Message for it at all (and none is kept alive here
    for the garbage collector to scan)."""

    def __init__(self, capacity: int = 4096, channel: str | int | None = None) -> None:
        if capacity < 1 or capacity & (capacity - 1):
            raise ValueError(f"RecordRing capacity {capacity} must be a power of two (the kernel masks indices)")
        self.capacity = capacity
        self.mask = capacity - 1
        self.buffer = bytearray(capacity * RECORD_SIZE)
        self.array = np.frombuffer(self.buffer, dtype=np.uint8)  # what the compiled code reads
        self.ctr = np.zeros(3, dtype=np.int64)
        self._c = self.ctr_view = self.ctr.data  # Python ints from the same memory (no NumPy scalars)
        self._frames: list[can.Message | None] = [None] * capacity
        self.channel = channel  # the Message.channel of frames built from records

    def __len__(self) -> int:
        c = self._c
        return c[HEAD] - c[TAIL]

    @property
    def dropped(self) -> int:
        return self._c[DROPPED]

    # -- producer ------------------------------------------------------------------------------------------
    def push(self, msg: can.Message) -> bool:
        """Add msg (its record packed now); False when the ring is full (msg dropped and counted)."""
        head = self._free_slot()
        if head < 0:
            return False
        i = head & self.mask
        pack_record_into(self.buffer, i * RECORD_SIZE, msg)
        self._frames[i] = msg
        self._c[HEAD] = head + 1  # last: publishes the frame
        return True

    def push_fields(self, id_word: int, dlc: int, data: bytes | bytearray, flags: int, timestamp: float) -> bool:
        """Add a frame given as its record's fields (data at most 8 bytes: else push a Message); False when
        the ring is full (dropped and counted)."""
        c = self._c
        head = c[HEAD]
        if head - c[TAIL] >= self.capacity:  # _free_slot, inline: this is every frame's path
            c[DROPPED] += 1
            return False
        i = head & self.mask
        RECORD.pack_into(self.buffer, i * RECORD_SIZE, id_word, dlc, len(data), flags, timestamp, data)
        self._frames[i] = None
        c[HEAD] = head + 1  # last: publishes the frame
        return True

    def _free_slot(self) -> int:
        """The head (the frame index to write), or -1 when the ring is full (the new frame counted as dropped)."""
        c = self._c
        head = c[HEAD]
        if head - c[TAIL] >= self.capacity:
            c[DROPPED] += 1
            return -1
        return head

    def _message(self, i: int) -> can.Message:
        """The Message of slot i: the one pushed, or one built from the record."""
        msg = self._frames[i]
        if msg is not None:
            return msg
        word, dlc, length, flags, timestamp, data = RECORD.unpack_from(self.buffer, i * RECORD_SIZE)
        return can.Message(timestamp=timestamp, arbitration_id=word & 0x1FFFFFFF, is_extended_id=bool(word >> 31),
                           is_remote_frame=bool(word >> 30 & 1), is_error_frame=bool(word >> 29 & 1),
                           channel=self.channel, dlc=dlc, data=bytearray(data[:length]), is_fd=bool(flags & FLAG_FD),
                           is_rx=not flags & FLAG_TX, bitrate_switch=bool(flags & FLAG_BRS),
                           error_state_indicator=bool(flags & FLAG_ESI))

    # -- consumer ------------------------------------------------------------------------------------------
    def frame(self, k: int) -> can.Message:
        """The Message of frame k (absolute index, tail <= k < head)."""
        return self._message(k & self.mask)

    def pop(self) -> can.Message:
        """The oldest frame, consumed (the caller checked len(self) > 0)."""
        c = self._c
        tail = c[TAIL]
        msg = self._message(tail & self.mask)
        c[TAIL] = tail + 1
        return msg

    def take(self) -> list[can.Message]:
        """Every frame not consumed yet, consumed, oldest first."""
        c = self._c
        tail, head = c[TAIL], c[HEAD]
        if tail == head:
            return []
        message, mask = self._message, self.mask
        out = [message(k & mask) for k in range(tail, head)]
        c[TAIL] = head
        return out

    def consume_to(self, k: int) -> None:
        """Frames before k are done with (k <= head)."""
        self._c[TAIL] = k


__all__ = ["DROPPED", "FLAG_BRS", "FLAG_ESI", "FLAG_FD", "FLAG_TX", "HEAD", "RECORD", "RECORD_SIZE", "TAIL",
           "RecordRing", "flag_bits", "frame_record", "id_word", "pack_record_into"]
