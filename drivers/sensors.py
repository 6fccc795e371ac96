"""Reading the accelerometer nodes (and the simulated plant's truth) off the bus, once per tick.

``read(tick)`` (the loop's, every tick) drains what arrived since the last tick without blocking into the
reader's state arrays (``tables``); ``poll(tick)`` does the same and returns a snapshot. Every frame is validated
(id, DLC, crc, range; counter continuity per node); a ``SensorSnapshot`` holds the last valid acceleration
per floor, its age in ticks and whether it is new this tick. ``poll_lockstep`` waits (on the socket's or the
in-process bus's readiness, with a timeout, never a spin) for one given counter from every floor, which makes a
HIL run against the lockstep plant deterministic.

Counter rule (per node, 8-bit rolling): +1 is normal; a gap of up to ``max_counter_gap`` lost
frames is accepted and counted in ``lost_frames``; a repeat (same counter: a stuck node re-sending
its buffer) or a larger jump is rejected with reason "counter" and the node resynchronises on it.

Load cells (``DAMPER_FORCE_<X>``, one per damper that has ``force_can_id`` in the rig config) are read and
checked exactly like the accelerometers (DLC, crc, range and status, counter rule), into their own arrays
(``tables.force``, ``force_last_tick``): a missing or refused force never holds up the accelerometers; whoever
needs the force reads the last good value; the loop's compiled tick ages them (``force_last_tick``).

``read`` takes every frame in one compiled call (``drivers.frame_kernel.read_records``: the checks of
``RigCodec.decode`` from precomputed numbers, the state in arrays), the loop's compiled tick the same call;
lockstep (``read_lockstep``) waits for frames and applies them with the same compiled code. The frames are
never decoded in Python here: ``OracleReader`` in tests/unit/oracle_tick.py is a reader of its own on
``RigCodec.decode`` that tests/unit/test_drivers_sensors.py compares with this one on random and corrupted
traffic, in real time and in lockstep.
"""

from __future__ import annotations

import os
import select
import socket
import struct
import time
from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property

import can
import numpy as np

from core.errors import BusError
from drivers.bus import receiver
from drivers.codec import (
    HEARTBEAT_STATES,
    PLANT_STATES,
    REASONS,
    HeartbeatFrame,
    PlantStatusFrame,
    RigCodec,
    TruthFrame,
)
from drivers.frame_kernel import (
    ERR_FRAMES,
    ERR_KEEP,
    FRAMES,
    HB_FAULTS,
    HB_STATE,
    HB_TICK,
    HB_TS,
    HB_VERSION,
    NEVER,
    PLANT_ABORTED,
    PLANT_DONE,
    PLANT_FLAGS,
    PLANT_STATE,
    PLANT_TICK,
    PLANT_TS,
    PLANT_VERSION,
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

    The per-floor and truth state lives in arrays (``tables``, a ``drivers.frame_kernel.SensorTables``) that the
    compiled read writes and the loop's compiled tick (runtime.fused_tick) reads. ``on_error_frame`` gets the
    class bits (``can_id`` of a ``CAN_ERR_FLAG`` frame) of each error frame, up to ERR_KEEP a read."""

    def __init__(self, bus: can.BusABC, codec: RigCodec, rig: RigConfig, *,
                 on_error_frame: Callable[[int], None] | None = None,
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
        self._rejected = tables.rejected
        #: the dampers whose load cell is on the bus (rows of tables.force)
        self.force_rows = tuple(d for d, node in enumerate(rig.dampers) if node.force_can_id is not None)
        self._truth_cache: DecodedTruth | None = None  # the DecodedTruth of _truth_version, built when read
        self._truth_version = 0
        self._status_cache: tuple[int, PlantStatusFrame | None] = (0, None)
        self._heartbeat_cache: tuple[int, HeartbeatFrame | None] = (0, None)
        self._on_error_frame = on_error_frame
        self._on_failure = on_failure
        probe = RecordRing(1)
        read_records(probe.array, probe.ctr, 0, SensorTables(codec, n, rig.n_dampers, 1).table)  # compiled now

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
        self._check_open: Callable[[], None] | None = getattr(bus, "check_open", None)
        self._wait_frames = getattr(bus, "wait_for_frames", None)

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
    def plant_status(self) -> PlantStatusFrame | None:
        """The simulated plant's last status frame (None before one came); one object per frame."""
        ints = self._ints
        version = int(ints[PLANT_VERSION])
        if version != self._status_cache[0]:
            frame = PlantStatusFrame(int(ints[PLANT_TICK]), PLANT_STATES[int(ints[PLANT_STATE])],
                                     int(ints[PLANT_FLAGS]), float(self._scalars[PLANT_TS]))
            self._status_cache = (version, frame)
        return self._status_cache[1]

    @property
    def plant_ended(self) -> bool:
        """The plant said done or aborted (what ends a run against it)."""
        return int(self._ints[PLANT_STATE]) in (PLANT_DONE, PLANT_ABORTED)

    @property
    def heartbeat(self) -> HeartbeatFrame | None:
        """The last heartbeat frame of another runtime on the bus (None before one came)."""
        ints = self._ints
        version = int(ints[HB_VERSION])
        if version != self._heartbeat_cache[0]:
            frame = HeartbeatFrame(int(ints[HB_TICK]), HEARTBEAT_STATES[int(ints[HB_STATE])], int(ints[HB_FAULTS]),
                                   float(self._scalars[HB_TS]))
            self._heartbeat_cache = (version, frame)
        return self._heartbeat_cache[1]

    @property
    def rejected(self) -> dict[str, int]:
        """Frames rejected, by reason (drivers.codec.REASONS)."""
        return dict(zip(REASONS, self._rejected.tolist(), strict=True))

    @property
    def rejected_total(self) -> int:
        """Frames rejected, all reasons."""
        return int(self._rejected.sum())

    # -- receiving ---------------------------------------------------------------------------------
    def _bus_failed(self, exc: BaseException) -> BusError:
        if self._on_failure is not None:
            self._on_failure(exc)
        return BusError(f"CAN receive on {self.rig.can_channel} failed: {exc}; the runtime goes safe until "
                        "the bus is back (BusHealth.try_reopen)")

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
            elif self._check_open is not None:  # a bus that keeps records (InProcessBus) always has it
                self._check_open()
        except (can.CanOperationError, OSError) as exc:
            raise self._bus_failed(exc) from exc

    def _wait(self, timeout_s: float) -> None:
        """Block until a frame arrived (or timeout_s passed), without taking it: the socket's readiness, the
        records bus's own wait, or a recv whose frame goes into our ring."""
        try:
            if self._sock is not None:
                select.select([self._sock], [], [], max(0.0, timeout_s))
            elif self._wait_frames is not None:
                self._wait_frames(max(0.0, timeout_s))
            else:
                msg = self.bus.recv(timeout=max(0.0, timeout_s))
                if msg is not None:
                    self.ring.push(msg)
        except (can.CanOperationError, OSError) as exc:
            raise self._bus_failed(exc) from exc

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

    # -- per tick ----------------------------------------------------------------------------------
    def read(self, tick: int) -> None:
        """The loop's read: what arrived since the last tick into the state arrays (``tables``), never blocking;
        no snapshot is built (the loop's compiled tick reads the arrays)."""
        self.receive()
        ring = self.ring
        read_records(ring.array, ring.ctr, tick, self._table)
        if self._ints[ERR_FRAMES]:
            self.report_error_frames()

    def report_error_frames(self) -> None:
        """The error frames of the last read to ``on_error_frame`` (their class bits), then forgotten."""
        ints = self._ints
        n = int(ints[ERR_FRAMES])
        ints[ERR_FRAMES] = 0
        if self._on_error_frame is not None:
            for cls in self.tables.err_class[:min(n, ERR_KEEP)].tolist():
                self._on_error_frame(cls)

    def read_lockstep(self, tick: int, counter: int, timeout_s: float) -> bool:
        """``poll_lockstep`` into the state arrays without a snapshot; True when every floor's frame came."""
        return self._wait_lockstep(tick, counter, timeout_s)

    def snapshot(self, tick: int) -> SensorSnapshot:
        """A new accel array and tuples of the per-floor state (nothing the next tick changes)."""
        return SensorSnapshot(tick, self._accel.copy(),
                              tuple([age if (age := tick - t) < NEVER else NEVER for t in self._last_tick.tolist()]),
                              tuple([f == 1 for f in self._fresh.tolist()]), tuple(self._counter.tolist()),
                              self._truth, self.plant_status)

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
        """Apply what arrives (the compiled read, batch by batch) until every floor's frame of this counter came
        (and, once truth flows, its truth), the plant said done or aborted, or timeout_s passed; fresh is then
        the floors whose frame of this counter came."""
        want = counter & 0xFF
        ring, table = self.ring, self._table
        self._fresh[:] = 0
        deadline = time.monotonic() + timeout_s
        while True:
            self.receive()
            head = int(ring.ctr[HEAD])
            accept_records(ring.array, int(ring.ctr[TAIL]), head, tick, table)
            ring.consume_to(head)
            if self._ints[ERR_FRAMES]:
                self.report_error_frames()
            got = (self._fresh == 1) & (self._counter == want)
            if self._lockstep_done(bool(got.all()), want):
                break
            left = deadline - time.monotonic()
            if left <= 0:
                break
            self._wait(left)
        self._fresh[:] = got
        return bool(got.all())

    def _lockstep_done(self, all_floors: bool, want: int) -> bool:
        if self.plant_ended:
            return True
        if not all_floors:
            return False
        return not self.truth_seen or (self._truth is not None and self._truth.counter == want)

    def stats(self) -> dict[str, object]:
        return {"frames": self.frames, "rejected": self.rejected, "rejected_total": self.rejected_total,
                "lost_frames": self.lost_frames, "lost_force_frames": self.lost_force_frames,
                "rx_dropped": self.ring.dropped}
