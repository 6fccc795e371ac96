"""Reading the accelerometer nodes (and the simulated plant's truth) off the bus, once per tick.

``poll(tick)`` drains what arrived since the last tick without blocking, validates every frame
(id, DLC, crc, range; counter continuity per node) and returns a ``SensorSnapshot``: the last valid
acceleration per floor, its age in ticks and whether it is new this tick. ``poll_lockstep`` waits
(a blocking recv with timeout, never a spin) for one given counter from every floor, which makes a
HIL run against the lockstep plant deterministic.

Counter rule (per node, 8-bit rolling): +1 is normal; a gap of up to ``max_counter_gap`` lost
frames is accepted and counted in ``lost_frames``; a repeat (same counter: a stuck node re-sending
its buffer) or a larger jump is rejected with reason "counter" and the node resynchronises on it.

``poll`` takes the good accelerometer and truth frames on an inline path (the checks of ``RigCodec.decode``
from precomputed numbers, no frame objects, per-floor state in lists) and hands every other frame to
``_handle``, the reference path through ``RigCodec.decode``, which counts it by reason. A frame the inline path
would not accept as is goes there untouched, so what is accepted, rejected and counted is decided by the same
rules either way (tests/unit/test_drivers_sensors.py compares the two on random and corrupted frames).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property

import can
import numpy as np

from drivers.bus import receiver
from drivers.codec import (
    CRC8_TABLE,
    CRC_RESIDUE,
    STATUS_SATURATED,
    AccelFrame,
    HeartbeatFrame,
    PlantStatusFrame,
    RigCodec,
    TruthFrame,
)
from drivers.rig_config import RigConfig
from runtime.errors import BusError, FrameError

#: age of a floor that never delivered a valid frame (always stale)
NEVER = 1_000_000_000


class DecodedTruth:
    """One merged plant truth as the reader decoded it (drift per story and force per damper as lists of
    floats) and, built on first use and then kept, its ``TruthFrame``: the loop writes the lists into its
    record directly, and two arrays and a frame a tick that nobody else reads cost ~4 us with the caches cold."""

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
    that nobody reads cost ~8 us with the caches cold.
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
    """Drains the bus each tick, validates, and tracks per-floor last value, age and counters."""

    def __init__(self, bus: can.BusABC, codec: RigCodec, rig: RigConfig, *,
                 on_error_frame: Callable[[can.Message], None] | None = None,
                 on_failure: Callable[[BaseException], None] | None = None) -> None:
        self.bus = bus
        self._pending = receiver(bus)
        self.codec = codec
        self.rig = rig
        n = rig.n_floors
        self._n = n
        # per floor, in lists: a list store is ~4x cheaper than a NumPy scalar store, and _snapshot copies anyway
        self._accel = [0.0] * n
        self._last_tick = [-NEVER] * n
        self._counter = [-1] * n
        self._fresh = [False] * n
        self._max_step = rig.max_counter_gap + 1
        self._accel_wire = codec.accel_wire()  # by CAN id: poll's inline path
        self._truth_wire = codec.truth_wire()
        self.rejected: dict[str, int] = {r: 0 for r in ("unknown_id", "dlc", "checksum", "range", "error_frame",
                                                          "counter")}
        self.lost_frames = [0] * n
        self.frames = 0
        self._truth: DecodedTruth | None = None
        self.plant_status: PlantStatusFrame | None = None
        self.heartbeat: HeartbeatFrame | None = None
        self.truth_seen = False
        self._drift_part: tuple[int, list[float]] | None = None  # (counter, drift_m)
        self._force_part: tuple[int, list[float], float | None, float] | None = None  # (counter, force, ground, ts)
        self._on_error_frame = on_error_frame
        self._on_failure = on_failure
        self._tick = 0

    def rebind(self, bus: can.BusABC) -> None:
        """Use a reopened bus (BusHealth.reopen); counters and last values are kept."""
        self.bus = bus
        self._pending = receiver(bus)

    @property
    def truth(self) -> TruthFrame | None:
        """The latest complete plant truth (simulation only)."""
        decoded = self._truth
        return None if decoded is None else decoded.frame()

    @property
    def rejected_total(self) -> int:
        return sum(self.rejected.values())

    # -- per frame ---------------------------------------------------------------------------------
    def _recv(self, timeout: float) -> can.Message | None:
        try:
            return self.bus.recv(timeout=timeout)
        except (can.CanOperationError, OSError) as exc:
            if self._on_failure is not None:
                self._on_failure(exc)
            raise BusError(f"CAN receive on {self.rig.can_channel} failed: {exc}; the runtime goes safe until "
                           "the bus is back (BusHealth.try_reopen)") from exc

    def _drain(self) -> list[can.Message]:
        try:
            return self._pending()
        except (can.CanOperationError, OSError) as exc:
            if self._on_failure is not None:
                self._on_failure(exc)
            raise BusError(f"CAN receive on {self.rig.can_channel} failed: {exc}; the runtime goes safe until "
                           "the bus is back (BusHealth.try_reopen)") from exc

    def _reject(self, reason: str) -> None:
        self.rejected[reason] = self.rejected.get(reason, 0) + 1

    def _handle(self, msg: can.Message) -> AccelFrame | None:
        """Validate one frame and update state; returns the accel frame if one was accepted."""
        self.frames += 1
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
        if isinstance(frame, TruthFrame):
            self._merge_truth(frame)
        elif isinstance(frame, PlantStatusFrame):
            self.plant_status = frame
        elif isinstance(frame, HeartbeatFrame):
            self.heartbeat = frame
        return None

    def _accept_accel(self, frame: AccelFrame) -> AccelFrame | None:
        i = frame.floor_index
        last = self._counter[i]
        if last >= 0:
            step = (frame.counter - last) & 0xFF
            if step == 0 or step > self._max_step:
                self._counter[i] = frame.counter  # resynchronise on this node's sequence
                self._reject("counter")
                return None
            self.lost_frames[i] += step - 1
        self._counter[i] = frame.counter
        self._accel[i] = frame.accel_mps2
        self._last_tick[i] = self._tick
        self._fresh[i] = True
        return frame

    def _merge_truth(self, part: TruthFrame) -> None:
        """A decoded truth part (the reference path; its arrays' values as lists, the same floats)."""
        if part.drift_m is not None:
            self._truth_part(part.counter, part.drift_m.tolist(), None, None, part.timestamp)
        else:
            self._truth_part(part.counter, None, part.force_N.tolist(), part.ground_accel_mps2,  # type: ignore[union-attr]
                             part.timestamp)

    def _truth_part(self, counter: int, drift_m: list[float] | None, force_N: list[float] | None,
                    ground_accel_mps2: float | None, timestamp: float) -> None:
        """Keep the latest part of each kind (drift, or force + ground); both of one counter make ``truth``."""
        self.truth_seen = True
        if drift_m is not None:
            self._drift_part = (counter, drift_m)
        else:
            self._force_part = (counter, force_N, ground_accel_mps2, timestamp)  # type: ignore[assignment]
        d, f = self._drift_part, self._force_part
        if d is not None and f is not None and d[0] == f[0]:
            self._truth = DecodedTruth(d[0], d[1], f[1], f[2], f[3])
            self._drift_part = self._force_part = None

    def _accept_frames(self, frames: list[can.Message], tick: int, fresh: list[bool]) -> None:
        """Validate, decode and apply one tick's frames: the good accelerometer and truth frames inline, any
        other to ``_handle``. Every check is ``RigCodec.decode``'s (then the counter rule of _accept_accel), on
        numbers precomputed from the DBC; a frame failing any of them goes to ``_handle`` before any state
        changed, which rejects and counts it exactly as it always did."""
        accel_wire, truth_wire, handle = self._accel_wire, self._truth_wire, self._handle
        table, residue, max_step = CRC8_TABLE, CRC_RESIDUE, self._max_step
        accel, last_tick, counters, lost = self._accel, self._last_tick, self._counter, self.lost_frames
        for msg in frames:
            can_id = msg.arbitration_id
            spec = accel_wire.get(can_id)
            if spec is not None:
                i, length, crc, v_start, v_mask, v_sign, scale, c_start, s_start, range_raw, bytewise = spec
                data = msg.data
                if msg.is_extended_id or msg.is_error_frame or msg.is_remote_frame or msg.dlc != length or \
                        len(data) != length:
                    handle(msg)
                    continue
                if bytewise:  # the DBC's layout: six small ints, no big integer (~0.4 us a frame less)
                    b0, b1, b2, counter, status, b5 = data
                    raw = b0 | b1 << 8 | b2 << 16
                    if raw & 0x800000:
                        raw -= 0x1000000
                    # over the crc byte too: a good frame ends on CRC_RESIDUE
                    crc = table[table[table[table[table[table[crc ^ b0] ^ b1] ^ b2] ^ counter] ^ status] ^ b5]
                    if crc != residue or status & STATUS_SATURATED or raw > range_raw or raw < -range_raw:
                        handle(msg)
                        continue
                else:
                    for b in data:
                        crc = table[crc ^ b]
                    value = int.from_bytes(data, "little")
                    raw = (value >> v_start) & v_mask
                    raw -= (raw & v_sign) << 1  # two's complement: minus 2 ** length when the sign bit is set
                    if crc != residue or (value >> s_start) & STATUS_SATURATED or raw > range_raw or \
                            raw < -range_raw:
                        handle(msg)
                        continue
                    counter = (value >> c_start) & 0xFF
                last = counters[i]
                if last >= 0:
                    step = (counter - last) & 0xFF
                    if step == 0 or step > max_step:
                        handle(msg)  # rejected with reason "counter"; the node resynchronises on it
                        continue
                    lost[i] += step - 1
                self.frames += 1
                counters[i] = counter
                accel[i] = raw * scale
                last_tick[i] = tick
                fresh[i] = True
                continue
            wire = truth_wire.get(can_id)
            if wire is None or msg.is_extended_id or msg.is_error_frame or msg.is_remote_frame or \
                    msg.dlc != wire.length or len(msg.data) != wire.length:
                handle(msg)
                continue
            self.frames += 1
            value = int.from_bytes(msg.data, "little")
            values = []
            for start, mask, sign, scale in wire.fields:
                raw = (value >> start) & mask
                values.append((raw - ((raw & sign) << 1)) * scale)
            counter = (value >> wire.counter_start) & 0xFF
            if wire.is_drift:
                self._truth_part(counter, values, None, None, msg.timestamp)
            else:
                start, mask, sign, scale = wire.ground  # type: ignore[misc]
                raw = (value >> start) & mask
                self._truth_part(counter, None, values, (raw - ((raw & sign) << 1)) * scale, msg.timestamp)

    # -- per tick ----------------------------------------------------------------------------------
    def _snapshot(self, tick: int) -> SensorSnapshot:
        """A new accel array and tuples of the per-floor lists (nothing the next tick changes)."""
        return SensorSnapshot(tick, np.array(self._accel, dtype=np.float64),
                              tuple([age if (age := tick - t) < NEVER else NEVER for t in self._last_tick]),
                              tuple(self._fresh), tuple(self._counter), self._truth, self.plant_status)

    def poll(self, tick: int) -> SensorSnapshot:
        """Drain rx without blocking (drivers.bus.receiver) and snapshot the sensors at tick."""
        self._tick = tick
        fresh = self._fresh = [False] * self._n
        frames = self._drain()
        if frames:
            self._accept_frames(frames, tick, fresh)
        return self._snapshot(tick)

    def poll_lockstep(self, tick: int, counter: int, timeout_s: float) -> SensorSnapshot:
        """Block until every floor's frame with this counter (and, once truth flows, its truth) arrived,
        the plant reported done/aborted, or timeout_s passed; ``snapshot.complete`` tells which."""
        self._tick = tick
        self._fresh = [False] * self._n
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
        self._fresh = got
        return self._snapshot(tick)

    def _lockstep_done(self, got: list[bool], want: int) -> bool:
        status = self.plant_status
        if status is not None and status.state in ("done", "aborted"):
            return True
        if not all(got):
            return False
        return not self.truth_seen or (self._truth is not None and self._truth.counter == want)

    def stats(self) -> dict[str, object]:
        return {"frames": self.frames, "rejected": dict(self.rejected), "rejected_total": self.rejected_total,
                "lost_frames": list(self.lost_frames)}
