"""Reading the accelerometer nodes (and the simulated plant's truth) off the bus, once per tick.

``poll(tick)`` drains what arrived since the last tick without blocking, validates every frame
(id, DLC, crc, range; counter continuity per node) and returns a ``SensorSnapshot``: the last valid
acceleration per floor, its age in ticks and whether it is new this tick. ``poll_lockstep`` waits
(a blocking recv with timeout, never a spin) for one given counter from every floor, which makes a
HIL run against the lockstep plant deterministic.

Counter rule (per node, 8-bit rolling): +1 is normal; a gap of up to ``max_counter_gap`` lost
frames is accepted and counted in ``lost_frames``; a repeat (same counter: a stuck node re-sending
its buffer) or a larger jump is rejected with reason "counter" and the node resynchronises on it.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import can
import numpy as np

from drivers.bus import receiver
from drivers.codec import AccelFrame, HeartbeatFrame, PlantStatusFrame, RigCodec, TruthFrame
from drivers.rig_config import RigConfig
from runtime.errors import BusError, FrameError

#: age of a floor that never delivered a valid frame (always stale)
NEVER = 1_000_000_000


@dataclass(frozen=True)
class SensorSnapshot:
    """What the controller may use at one tick. Arrays are copies (safe to keep in telemetry)."""

    tick: int
    accel_mps2: np.ndarray      # (n_floors,) last valid absolute acceleration per floor
    age_ticks: np.ndarray       # (n_floors,) int: ticks since that value arrived (NEVER if none yet)
    fresh: np.ndarray           # (n_floors,) bool: a new valid frame arrived this tick
    counters: np.ndarray        # (n_floors,) int: counter of the last valid frame (-1 if none)
    truth: TruthFrame | None    # latest complete plant truth (simulation only)
    plant_status: PlantStatusFrame | None = None  # latest simulated plant status (simulation only)

    @property
    def complete(self) -> bool:
        """Every floor delivered a new valid frame this tick (lockstep: the tick's frames all arrived)."""
        return bool(self.fresh.all())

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
        self._accel = np.zeros(n)
        self._last_tick = np.full(n, -NEVER, dtype=np.int64)
        self._counter = [-1] * n
        self._fresh = np.zeros(n, dtype=bool)
        self._max_step = rig.max_counter_gap + 1
        self.rejected: dict[str, int] = {r: 0 for r in ("unknown_id", "dlc", "checksum", "range", "error_frame",
                                                          "counter")}
        self.lost_frames = [0] * n
        self.frames = 0
        self.truth: TruthFrame | None = None
        self.plant_status: PlantStatusFrame | None = None
        self.heartbeat: HeartbeatFrame | None = None
        self.truth_seen = False
        self._drift_part: TruthFrame | None = None
        self._force_part: TruthFrame | None = None
        self._on_error_frame = on_error_frame
        self._on_failure = on_failure
        self._tick = 0

    def rebind(self, bus: can.BusABC) -> None:
        """Use a reopened bus (BusHealth.reopen); counters and last values are kept."""
        self.bus = bus
        self._pending = receiver(bus)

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
        self.truth_seen = True
        if part.drift_m is not None:
            self._drift_part = part
        else:
            self._force_part = part
        d, f = self._drift_part, self._force_part
        if d is not None and f is not None and d.counter == f.counter:
            self.truth = TruthFrame(d.counter, d.drift_m, f.force_N, f.ground_accel_mps2, f.timestamp)
            self._drift_part = self._force_part = None

    # -- per tick ----------------------------------------------------------------------------------
    def _snapshot(self, tick: int) -> SensorSnapshot:
        age = np.minimum(tick - self._last_tick, NEVER)
        counters = np.array(self._counter, dtype=np.int64)
        return SensorSnapshot(tick, self._accel.copy(), age, self._fresh.copy(), counters, self.truth,
                              self.plant_status)

    def poll(self, tick: int) -> SensorSnapshot:
        """Drain rx without blocking (drivers.bus.receiver) and snapshot the sensors at tick."""
        self._tick = tick
        self._fresh[:] = False
        handle = self._handle
        for msg in self._drain():
            handle(msg)
        return self._snapshot(tick)

    def poll_lockstep(self, tick: int, counter: int, timeout_s: float) -> SensorSnapshot:
        """Block until every floor's frame with this counter (and, once truth flows, its truth) arrived,
        the plant reported done/aborted, or timeout_s passed; ``snapshot.complete`` tells which."""
        self._tick = tick
        self._fresh[:] = False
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
        fresh = np.array(got, dtype=bool)
        self._fresh[:] = fresh
        return self._snapshot(tick)

    def _lockstep_done(self, got: list[bool], want: int) -> bool:
        status = self.plant_status
        if status is not None and status.state in ("done", "aborted"):
            return True
        if not all(got):
            return False
        return not self.truth_seen or (self.truth is not None and self.truth.counter == want)

    def stats(self) -> dict[str, object]:
        return {"frames": self.frames, "rejected": dict(self.rejected), "rejected_total": self.rejected_total,
                "lost_frames": list(self.lost_frames)}
