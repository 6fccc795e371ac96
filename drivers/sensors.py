"""Reading the accelerometer nodes (and the simulated plant's truth) off the bus, once per tick.

``read(tick)`` (the loop's, every tick) drains what arrived since the last tick without blocking into the
reader's state arrays (``tables``); ``poll(tick)`` does the same and returns a snapshot. Every frame is validated
(id, DLC, crc, range; counter continuity per node); a ``SensorSnapshot`` holds the last valid acceleration
per floor, its age in ticks and whether it is new this tick. ``poll_lockstep`` waits
(a blocking recv with timeout, never a spin) for one given counter from every floor, which makes a
HIL run against the lockstep plant deterministic.

Counter rule (per node, 8-bit rolling): +1 is normal; a gap of up to ``max_counter_gap`` lost
frames is accepted and counted in ``lost_frames``; a repeat (same counter: a stuck node re-sending
its buffer) or a larger jump is rejected with reason "counter" and the node resynchronises on it.

Load cells (``DAMPER_FORCE_<X>``, one per damper that has ``force_can_id`` in the rig config) are read and
checked exactly like the accelerometers (DLC, crc, range and status, counter rule), into their own arrays
(``tables.force``, ``force_last_tick``): a missing or refused force never holds up the accelerometers; whoever
needs the force reads the last good value and its age (``force_age_ticks``).

``read`` takes the good accelerometer, load-cell and truth frames on a compiled inline path
(``drivers.frame_kernel.accept_records``: the checks of ``RigCodec.decode`` from precomputed numbers, the state
in arrays) and hands every other frame to ``_handle``, the reference path through ``RigCodec.decode``, which
counts it by reason. A frame the inline path would not accept as is goes there untouched, so what is accepted,
rejected and counted is decided by the same rules either way (tests/unit/test_drivers_sensors.py compares the
two on random and corrupted frames).
"""

from __future__ import annotations

import os
import socket
import struct
import time
from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property

import can
import numpy as np

from core.errors import BusError, FrameError
from drivers.bus import receiver
from drivers.codec import (
    AccelFrame,
    ForceFrame,
    HeartbeatFrame,
    PlantStatusFrame,
    RigCodec,
    TruthFrame,
)
from drivers.frame_kernel import (
    DRIFT_CTR,
    FORCE_CTR,
    FORCE_GROUND,
    FORCE_TS,
    FRAMES,
    MAX_STEP,
    NEVER,
    TRUTH_CTR,
    TRUTH_GROUND,
    TRUTH_SEEN,
    TRUTH_TS,
    TRUTH_VERSION,
    SensorTables,
    accept_records,
    read_records,
)
from drivers.record_ring import FLAG_BRS, FLAG_FD, HEAD, TAIL, RecordRing
from drivers.rig_config import RigConfig

#: struct can_frame (linux/can.h): can_id with the EFF/RTR/ERR flag bits, the DLC, 3 pad bytes, 8 data bytes
CAN_FRAME = struct.Struct("=IB3x8s")
CAN_MTU, CANFD_MTU = 16, 72


def _raw_socket(bus: can.BusABC) -> socket.socket | None:
    """A duplicate of a SocketCAN bus's raw socket (``BusABC.fileno``: its kernel filters and error-frame mask
    apply), or None for any other bus."""
    if not hasattr(socket, "AF_CAN") or hasattr(bus, "keep_records"):
        return None
    try:
        fd = bus.fileno()
    except (NotImplementedError, OSError, ValueError, AttributeError):
        return None
    if not isinstance(fd, int) or fd < 0:
        return None
    try:
        sock = socket.socket(fileno=os.dup(fd))
    except OSError:
        return None
    if sock.family != socket.AF_CAN or sock.type != socket.SOCK_RAW:
        sock.close()
        return None
    return sock


def _receive_ring(bus: can.BusABC) -> RecordRing | None:
    """The ring an InProcessBus receives into once asked to keep records (``keep_records``); None for any other
    bus (the reader then fills a ring of its own from recv)."""
    keep = getattr(bus, "keep_records", None)
    return None if keep is None else keep()


class DecodedTruth:
    """One merged plant truth as the reader decoded it (drift per story and force per damper as lists of
    floats) and, built on first use and then kept, its ``TruthFrame``: the loop writes the lists into its
    record directly, and two arrays and a frame a tick that nobody else reads are tick work for nothing."""

    __slots__ = ("counter", "drift_m", "force_N", "ground_accel_mps2", "timestamp", "_frame")

    def __init__(self, counter: int, drift_m: list[float], force_N: list[float], ground_accel_mps2: float | None,
                 timestamp: float) -> None:
        self.counter = counter
        self.drift_m = drift_m
        self.force_N = force_N
        self.ground_accel_mps2 = ground_accel_mps2
        self.timestamp = timestamp
        self._frame: TruthFrame | None = None

    def frame(self) -> TruthFrame:
        """The TruthFrame (arrays of its own), the same object every call."""
        frame = self._frame
        if frame is None:
            frame = self._frame = TruthFrame(self.counter, np.array(self.drift_m, dtype=np.float64),
                                             np.array(self.force_N, dtype=np.float64), self.ground_accel_mps2,
                                             self.timestamp)
        return frame


@dataclass(frozen=True)
class SensorSnapshot:
    """What the controller may use at one tick. Arrays are copies (safe to keep in telemetry).

    Ages, fresh flags and counters are kept as tuples and become arrays (``age_ticks``, ``fresh``,
    ``counters``, built once, on first access), and the truth's arrays likewise (``truth``): the loop itself
    needs only ``oldest_age_ticks``, ``complete`` and the decoded truth's lists, and five small arrays a tick
    that nobody reads are tick work for nothing.
    """

    tick: int
    accel_mps2: np.ndarray      # (n_floors,) last valid absolute acceleration per floor
    age_ticks_by_floor: tuple[int, ...]   # ticks since that value arrived (NEVER if none yet)
    fresh_by_floor: tuple[bool, ...]      # a new valid frame arrived this tick
    counter_by_floor: tuple[int, ...]     # counter of the last valid frame (-1 if none)
    decoded_truth: DecodedTruth | None    # latest complete plant truth (simulation only), as decoded
    plant_status: PlantStatusFrame | None = None  # latest simulated plant status (simulation only)

    def __init__(self, tick: int, accel_mps2: np.ndarray, age_ticks_by_floor: tuple[int, ...],
                 fresh_by_floor: tuple[bool, ...], counter_by_floor: tuple[int, ...],
                 decoded_truth: DecodedTruth | None, plant_status: PlantStatusFrame | None = None) -> None:
        """The fields straight into the instance dict: what the frozen dataclass __init__ does through seven
        object.__setattr__ calls (about half of this constructor's time), once a tick."""
        d = self.__dict__
        d["tick"] = tick
        d["accel_mps2"] = accel_mps2
        d["age_ticks_by_floor"] = age_ticks_by_floor
        d["fresh_by_floor"] = fresh_by_floor
        d["counter_by_floor"] = counter_by_floor
        d["decoded_truth"] = decoded_truth
        d["plant_status"] = plant_status

    @property
    def truth(self) -> TruthFrame | None:
        """The latest complete plant truth (simulation only)."""
        decoded = self.decoded_truth
        return None if decoded is None else decoded.frame()

    @cached_property
    def age_ticks(self) -> np.ndarray:
        """(n_floors,) int64: ticks since each floor's value arrived (NEVER if none yet)."""
        return np.array(self.age_ticks_by_floor, dtype=np.int64)

    @cached_property
    def fresh(self) -> np.ndarray:
        """(n_floors,) bool: a new valid frame arrived this tick."""
        return np.array(self.fresh_by_floor, dtype=bool)

    @cached_property
    def counters(self) -> np.ndarray:
        """(n_floors,) int64: counter of each floor's last valid frame (-1 if none)."""
        return np.array(self.counter_by_floor, dtype=np.int64)

    @property
    def oldest_age_ticks(self) -> int:
        """The oldest floor's age in ticks (0 without floors): what the guard's staleness check reads."""
        return max(self.age_ticks_by_floor, default=0)

    @property
    def complete(self) -> bool:
        """Every floor delivered a new valid frame this tick (lockstep: the tick's frames all arrived)."""
        return all(self.fresh_by_floor)

    def stale(self, stale_ticks: int) -> np.ndarray:
        return self.age_ticks > stale_ticks


class SensorReader:
    """Drains the bus each tick, validates, and tracks per-floor last value, age and counters.

    The per-floor and truth state lives in arrays (``tables``, a ``drivers.frame_kernel.SensorTables``), shared
    by the compiled inline path (``accept_records``, also called from the loop's compiled tick) and the
    reference path here (``_handle``), which the loop's compiled tick (runtime.fused_tick) reads."""

    def __init__(self, bus: can.BusABC, codec: RigCodec, rig: RigConfig, *,
                 on_error_frame: Callable[[can.Message], None] | None = None,
                 on_failure: Callable[[BaseException], None] | None = None) -> None:
        self.bus = bus
        self._own_ring = RecordRing()  # the frames of a bus that does not keep records (SocketCAN), from recv
        self._bind(bus)
        self.codec = codec
        self.rig = rig
        n = rig.n_floors
        self._n = n
        self.tables = tables = SensorTables(codec, n, rig.n_dampers, rig.max_counter_gap)
        self._table = tables.table
        self._accel, self._last_tick, self._counter = tables.accel, tables.last_tick, tables.counter
        self._fresh, self._lost, self._ints, self._scalars = tables.fresh, tables.lost, tables.ints, tables.scalars
        #: the dampers whose load cell is on the bus (rows of tables.force)
        self.force_rows = tuple(d for d, node in enumerate(rig.dampers) if node.force_can_id is not None)
        self.rejected: dict[str, int] = {r: 0 for r in ("unknown_id", "dlc", "checksum", "range", "error_frame",
                                                          "counter")}
        self._rejected_total = 0
        self._truth_cache: DecodedTruth | None = None  # the DecodedTruth of _truth_version, built when read
        self._truth_version = 0
        self.plant_status: PlantStatusFrame | None = None
        self.heartbeat: HeartbeatFrame | None = None
        self._on_error_frame = on_error_frame
        self._on_failure = on_failure
        self._tick = 0
        accept_records(self.ring.array, 0, 0, 0, tables.table)  # compiled (or loaded) now, not at a first poll
        probe = RecordRing(1)
        read_records(probe.array, probe.ctr, 0, SensorTables(codec, n, rig.n_dampers, 1).table)

    def rebind(self, bus: can.BusABC) -> None:
        """Use a reopened bus (BusHealth.reopen); counters and last values are kept."""
        self.bus = bus
        self._bind(bus)

    def _bind(self, bus: can.BusABC) -> None:
        """Receive from bus: into its ring (an InProcessBus keeping records), else into ours, from its raw socket
        (SocketCAN) or recv. Frames left unread in our ring from the bus before are dropped (a reopened bus is a
        new socket)."""
        self._pending = receiver(bus)
        old = getattr(self, "_sock", None)
        if old is not None:
            old.close()
        self._sock = _raw_socket(bus)
        self._frame_buf = bytearray(CANFD_MTU)
        ring = _receive_ring(bus)
        self._fill = ring is None
        if ring is None:
            ring = self._own_ring
            ring.consume_to(int(ring.ctr[HEAD]))
        self.ring = ring
        self._check_open = getattr(bus, "check_open", None)

    @property
    def frames(self) -> int:
        """Frames seen (accepted or rejected), error frames included."""
        return int(self._ints[FRAMES])

    @property
    def lost_frames(self) -> list[int]:
        """Per floor: frames the counter says were lost (gaps up to max_counter_gap)."""
        return self._lost.tolist()

    @property
    def lost_force_frames(self) -> list[int]:
        """Per damper: load-cell frames the counter says were lost."""
        return self.tables.force_lost.tolist()

    @property
    def truth_seen(self) -> bool:
        return bool(self._ints[TRUTH_SEEN])

    @property
    def _truth(self) -> DecodedTruth | None:
        """The latest merged truth (one object per merged truth, built from the tables when first read)."""
        version = int(self._ints[TRUTH_VERSION])
        if version == 0:
            return None
        if version != self._truth_version:
            t = self.tables
            self._truth_cache = DecodedTruth(int(self._ints[TRUTH_CTR]), t.truth_drift.tolist(),
                                             t.truth_force.tolist(), float(self._scalars[TRUTH_GROUND]),
                                             float(self._scalars[TRUTH_TS]))
            self._truth_version = version
        return self._truth_cache

    @property
    def truth(self) -> TruthFrame | None:
        """The latest complete plant truth (simulation only)."""
        decoded = self._truth
        return None if decoded is None else decoded.frame()

    @property
    def rejected_total(self) -> int:
        """Frames rejected, all reasons (kept as a count: the loop's every tick reads it)."""
        return self._rejected_total

    # -- per frame ---------------------------------------------------------------------------------
    def _recv(self, timeout: float) -> can.Message | None:
        try:
            return self.bus.recv(timeout=timeout)
        except (can.CanOperationError, OSError) as exc:
            if self._on_failure is not None:
                self._on_failure(exc)
            raise BusError(f"CAN receive on {self.rig.can_channel} failed: {exc}; the runtime goes safe until "
                           "the bus is back (BusHealth.try_reopen)") from exc

    def receive(self) -> None:
        """Everything received since the last call into ``ring`` (never blocks): a bus that keeps records put it
        there already (its shutdown is checked); any other is drained (drivers.bus.receiver) into our ring."""
        try:
            if self._sock is not None:
                self._receive_socket()
            elif self._fill:
                push = self.ring.push  # a full ring drops and counts (RecordRing.dropped)
                for msg in self._pending():
                    push(msg)
            else:
                self._check_open()  # type: ignore[misc]
        except (can.CanOperationError, OSError) as exc:
            if self._on_failure is not None:
                self._on_failure(exc)
            raise BusError(f"CAN receive on {self.rig.can_channel} failed: {exc}; the runtime goes safe until "
                           "the bus is back (BusHealth.try_reopen)") from exc

    def _receive_socket(self) -> None:
        """Every struct can_frame waiting on the socket into our ring as records (no can.Message), one
        non-blocking recv_into each, until the socket is empty."""
        sock, buf, ring = self._sock, self._frame_buf, self.ring
        if sock is None:
            return
        unpack, push_fields, recv_into = CAN_FRAME.unpack_from, ring.push_fields, sock.recv_into
        while True:
            try:
                n = recv_into(buf, CANFD_MTU, socket.MSG_DONTWAIT)
            except BlockingIOError:
                return
            can_id, dlc, data = unpack(buf)
            if n == CAN_MTU:  # a classic frame (remote: no data)
                push_fields(can_id, dlc, b"" if can_id & 0x40000000 else data[:min(dlc, 8)], 0, time.time())
            elif n == CANFD_MTU:  # an FD frame: the length byte, its flags; more than 8 bytes: a Message
                length = buf[4]
                if length <= 8:  # buf[5]: the FD flags, bit0 bit-rate switch (CANFD_BRS)
                    push_fields(can_id, length, bytes(buf[8:8 + length]), FLAG_FD | (FLAG_BRS if buf[5] & 1 else 0),
                                time.time())
                else:
                    ring.push(can.Message(arbitration_id=can_id & 0x1FFFFFFF, is_extended_id=bool(can_id >> 31),
                                          data=bytes(buf[8:8 + length]), is_fd=True, timestamp=time.time(),
                                          channel=self.rig.can_channel))

    def _reject(self, reason: str) -> None:
        self.rejected[reason] = self.rejected.get(reason, 0) + 1
        self._rejected_total += 1

    def _handle(self, msg: can.Message) -> AccelFrame | None:
        """Validate one frame and update state (the reference path); returns the accel frame if accepted."""
        self._ints[FRAMES] += 1
        try:
            frame = self.codec.decode(msg)
        except FrameError as exc:
            reason = getattr(exc, "reason", "range")
            self._reject(reason)
            if reason == "error_frame" and self._on_error_frame is not None:
                self._on_error_frame(msg)
            return None
        if isinstance(frame, AccelFrame):
            return self._accept_accel(frame)
        if isinstance(frame, ForceFrame):
            self._accept_force(frame)
            return None
        if isinstance(frame, TruthFrame):
            self._merge_truth(frame)
        elif isinstance(frame, PlantStatusFrame):
            self.plant_status = frame
        elif isinstance(frame, HeartbeatFrame):
            self.heartbeat = frame
        return None

    def _accept_accel(self, frame: AccelFrame) -> AccelFrame | None:
        i = frame.floor_index
        last = int(self._counter[i])
        if last >= 0:
            step = (frame.counter - last) & 0xFF
            if step == 0 or step > self._ints[MAX_STEP]:
                self._counter[i] = frame.counter  # resynchronise on this node's sequence
                self._reject("counter")
                return None
            self._lost[i] += step - 1
        self._counter[i] = frame.counter
        self._accel[i] = frame.accel_mps2
        self._last_tick[i] = self._tick
        self._fresh[i] = 1
        return frame

    def _accept_force(self, frame: ForceFrame) -> None:
        """A load cell's frame, by the accelerometers' counter rule (frame_kernel._node_raw, the same steps)."""
        t, d = self.tables, frame.damper_index
        last = int(t.force_counter[d])
        if last >= 0:
            step = (frame.counter - last) & 0xFF
            if step == 0 or step > self._ints[MAX_STEP]:
                t.force_counter[d] = frame.counter
                self._reject("counter")
                return
            t.force_lost[d] += step - 1
        t.force_counter[d] = frame.counter
        t.force[d] = frame.force_N
        t.force_last_tick[d] = self._tick

    def force_age_ticks(self, tick: int) -> int:
        """The oldest load cell's age in ticks at tick (NEVER for one that never delivered; 0 without any)."""
        last = self.tables.force_last_tick
        return min(max([tick - int(last[d]) for d in self.force_rows], default=0), NEVER)

    def _merge_truth(self, part: TruthFrame) -> None:
        """A decoded truth part: keep the latest part of each kind (drift, or force + ground); both of one
        counter make ``truth`` (frame_kernel._truth_part, the same steps on the same arrays)."""
        t, ints, scalars = self.tables, self._ints, self._scalars
        ints[TRUTH_SEEN] = 1
        if part.drift_m is not None:
            t.drift_part[:] = part.drift_m
            ints[DRIFT_CTR] = part.counter
        else:
            t.force_part[:] = part.force_N
            scalars[FORCE_GROUND] = np.nan if part.ground_accel_mps2 is None else part.ground_accel_mps2
            scalars[FORCE_TS] = part.timestamp
            ints[FORCE_CTR] = part.counter
        if ints[DRIFT_CTR] >= 0 and ints[DRIFT_CTR] == ints[FORCE_CTR]:
            t.truth_drift[:] = t.drift_part
            t.truth_force[:] = t.force_part
            scalars[TRUTH_GROUND], scalars[TRUTH_TS] = scalars[FORCE_GROUND], scalars[FORCE_TS]
            ints[TRUTH_CTR] = ints[DRIFT_CTR]
            ints[TRUTH_VERSION] += 1
            ints[DRIFT_CTR] = ints[FORCE_CTR] = -1

    def accept_pending(self, tick: int) -> None:
        """The ring's frames from its tail on, consumed: the good accelerometer and truth frames in compiled code
        (accept_records), any other through ``_handle``, in arrival order."""
        self._tick = tick
        ring, table, handle = self.ring, self.tables.table, self._handle
        rec, c = ring.array, ring.ctr
        k, stop = int(c[TAIL]), int(c[HEAD])
        try:
            k = accept_records(rec, k, stop, tick, table)
            while k < stop:
                handle(ring.frame(k))
                k = accept_records(rec, k + 1, stop, tick, table)
        finally:
            ring.consume_to(stop)

    # -- per tick ----------------------------------------------------------------------------------
    def read(self, tick: int) -> None:
        """The loop's read: what arrived since the last tick into the state arrays (``tables``), never blocking;
        no snapshot is built (the loop's compiled tick reads the arrays). The good frames in one compiled call
        (read_records); from the first frame it leaves, the rest as accept_pending takes them."""
        self._tick = tick
        self.receive()
        ring = self.ring
        if read_records(ring.array, ring.ctr, tick, self._table) < ring.ctr_view[HEAD]:
            self.accept_pending(tick)

    def read_lockstep(self, tick: int, counter: int, timeout_s: float) -> bool:
        """``poll_lockstep`` into the state arrays without a snapshot; True when every floor's frame came."""
        return self._wait_lockstep(tick, counter, timeout_s)

    def snapshot(self, tick: int) -> SensorSnapshot:
        """A new accel array and tuples of the per-floor state (nothing the next tick changes)."""
        return SensorSnapshot(tick, self._accel.copy(),
                              tuple([age if (age := tick - t) < NEVER else NEVER for t in self._last_tick.tolist()]),
                              tuple([f == 1 for f in self._fresh.tolist()]), tuple(self._counter.tolist()),
                              self._truth, self.plant_status)

    def begin_tick(self, tick: int) -> None:
        """No floor fresh yet at this tick (the loop's compiled tick does the same in its kernel)."""
        self._tick = tick
        self._fresh[:] = 0

    def poll(self, tick: int) -> SensorSnapshot:
        """What arrived since the last tick (never blocks) and a snapshot of the sensors at tick."""
        self.read(tick)
        return self.snapshot(tick)

    def poll_lockstep(self, tick: int, counter: int, timeout_s: float) -> SensorSnapshot:
        """Block until every floor's frame with this counter (and, once truth flows, its truth) arrived,
        the plant reported done/aborted, or timeout_s passed; ``snapshot.complete`` tells which."""
        self._wait_lockstep(tick, counter, timeout_s)
        return self.snapshot(tick)

    def _wait_lockstep(self, tick: int, counter: int, timeout_s: float) -> bool:
        self.begin_tick(tick)
        want = counter & 0xFF
        got = [False] * self._n
        deadline = time.monotonic() + timeout_s
        timeout = 0.0
        while True:
            msg = self._recv(timeout)
            if msg is None:
                if self._lockstep_done(got, want):
                    break
                timeout = deadline - time.monotonic()
                if timeout <= 0:
                    break
                continue
            timeout = 0.0
            frame = self._handle(msg)
            if frame is not None and frame.counter == want:
                got[frame.floor_index] = True
        self._fresh[:] = got
        return all(got)

    def _lockstep_done(self, got: list[bool], want: int) -> bool:
        status = self.plant_status
        if status is not None and status.state in ("done", "aborted"):
            return True
        if not all(got):
            return False
        return not self.truth_seen or (self._truth is not None and self._truth.counter == want)

    def stats(self) -> dict[str, object]:
        return {"frames": self.frames, "rejected": dict(self.rejected), "rejected_total": self.rejected_total,
                "lost_frames": self.lost_frames, "lost_force_frames": self.lost_force_frames,
                "rx_dropped": self.ring.dropped}
