"""The HIL loop's tick logic against an in-process plant with no bus (the bus runs are in integration).

``DirectPlant`` is a reader and a writer backed by ``SimulatedPlant``, with the lockstep semantics of the
CAN plant node and of ``simulate()`` (command_delay_ticks=1): the command written with counter k acts
from tick k+1, i.e. over the step k+1 -> k+2; polling tick k advances the plant over k-1 -> k first.
With no quantization the loop must reproduce ``simulate()`` exactly.
"""

from __future__ import annotations

import math

import can
import numpy as np
import pytest

from analysis.simulation import simulate
from core.errors import BusError
from drivers.codec import RigCodec
from drivers.commands import CommandWriter
from drivers.frame_kernel import TRUTH_GROUND, TRUTH_VERSION, SensorTables
from drivers.rig_config import load_rig
from runtime.controller_slot import ControllerSlot
from runtime.controllers import Controller, Passive
from runtime.guard import GuardConfig, SafetyGuard
from runtime.hil_loop import HILLoop, record_schema
from runtime.ring import TickRing
from sim_plant.ground_motion import load_record
from sim_plant.plant import SimulatedPlant, load_system


class DirectPlant:
    """A reader (its state arrays filled directly, no frames) and a writer over a SimulatedPlant."""

    def __init__(self, system, motion) -> None:
        self.plant = SimulatedPlant(system)
        self.ag = motion.resampled(system.dt_s).accel_mps2
        self.cmd = np.zeros(system.n_dampers)        # latest command written
        self.in_effect = np.zeros(system.n_dampers)  # command held over the step that starts at the plant tick
        self.silent: set[int] = set()
        self.bus_down: set[int] = set()
        self.written: list[tuple[int, np.ndarray]] = []
        self.tables = SensorTables(None, system.n_floors, system.n_dampers, 3)
        self.plant_status = None
        self.frames = 0
        self.rejected_total = 0

    def read_lockstep(self, tick: int, counter: int, timeout_s: float) -> bool:
        if tick > 0:
            self.plant.advance(self.ag[tick - 1], self.ag[tick], self.in_effect[None, :])
            self.in_effect[:] = self.cmd  # written at tick-1: acts from this tick on
        accel, drift, force = self.plant.outputs(self.in_effect)
        t = self.tables
        t.fresh[:] = 0
        if tick not in self.silent:
            t.accel[:] = accel[0]
            t.last_tick[:] = tick
            t.fresh[:] = 1
        t.truth_drift[:] = drift[0]
        t.truth_force[:] = force[0]
        t.scalars[TRUTH_GROUND] = self.ag[tick]
        t.ints[TRUTH_VERSION] += 1
        self.frames += 1
        return tick not in self.silent

    def read(self, tick: int) -> None:
        self.read_lockstep(tick, tick, 0.0)

    def write(self, cmd_V: np.ndarray, counter: int, mode: int = 0) -> None:
        if counter in self.bus_down:
            raise BusError("vcan0 is down (test)")
        self.cmd[:] = cmd_V
        self.written.append((counter, cmd_V.copy()))


class Proportional(Controller):
    """Voltage proportional to |floor-1 acceleration|: sensitive to every input sample."""

    name = "proportional"

    def __init__(self, n_dampers: int, gain: float = 0.6) -> None:
        super().__init__(n_dampers)
        self.gain = gain

    def evaluate(self, accel_mps2: np.ndarray) -> np.ndarray:
        self._out[:] = self.gain * abs(float(accel_mps2[0]))
        return self._out


class Faulty(Proportional):
    """NaN on some ticks, an exception on others."""

    def __init__(self, n_dampers: int, nan_at: set[int], raise_at: set[int]) -> None:
        super().__init__(n_dampers)
        self.k = -1
        self.nan_at, self.raise_at = nan_at, raise_at

    def evaluate(self, accel_mps2: np.ndarray) -> np.ndarray:
        self.k += 1
        if self.k in self.raise_at:
            raise ZeroDivisionError("boom")
        out = super().evaluate(accel_mps2)
        if self.k in self.nan_at:
            out[:] = np.nan
        return out


@pytest.fixture(scope="module")
def system():
    return load_system("miso")


@pytest.fixture(scope="module")
def motion(system):
    return load_record("el_centro", system.dt_s, 100.0)


def _loop(system, plant, controller, n_ticks: int, **guard_kw) -> HILLoop:
    cfg = {"v_max_V": (1.2,), "dt_s": system.dt_s, "slew_V_per_s": math.inf, "safe_state": "passive-off",
           "stale_ticks": 10, "overrun_streak": 5, "recover_ticks": 20}
    cfg.update(guard_kw)
    ring = TickRing(record_schema(system.n_floors, system.n_dampers, 0), capacity=n_ticks + 10)
    return HILLoop(plant, plant, ControllerSlot(controller, {"hash": "abc"}), SafetyGuard(GuardConfig(**cfg)), ring,
                   rate_hz=1.0 / system.dt_s, n_floors=system.n_floors, n_dampers=system.n_dampers, lockstep=True)


def test_lockstep_loop_equals_offline_simulation(system, motion) -> None:
    n = 3000
    short = motion.__class__(motion.name, motion.dt_s, motion.resampled(system.dt_s).accel_mps2[:n], motion.source)
    ref = simulate(system, Proportional(1), short)
    plant = DirectPlant(system, short)
    loop = _loop(system, plant, Proportional(1), n)
    loop.run(n)
    rec = loop.ring.drain()
    assert loop.ticks_run == n and rec["tick"][:, 0].tolist() == list(range(n))
    # command written at tick k == command simulate() applies over step k -> k+1
    np.testing.assert_array_equal(rec["cmd_V"][:-1], ref.cmd_V[1:])
    np.testing.assert_array_equal(rec["truth_drift_m"], ref.drift_m)
    np.testing.assert_array_equal(rec["accel_mps2"], ref.accel_mps2)
    np.testing.assert_allclose(rec["truth_disp_m"], ref.disp_m, atol=1e-15)
    assert loop.guard.entries == 0 and ref.cmd_V.max() > 0.1


def test_silent_sensor_goes_safe_and_comes_back(system, motion) -> None:
    plant = DirectPlant(system, motion)
    plant.silent = set(range(500, 600))
    loop = _loop(system, plant, Passive(1, 1.0), 1000, safe_state="passive-off", stale_ticks=10, recover_ticks=20)
    loop.run(1000)
    rec = loop.ring.drain()
    safe = rec["safe"][:, 0]
    assert len(safe) == 1000
    # lockstep: a tick whose frames did not all arrive waited the full timeout, so it is stale at once
    assert safe[:500].sum() == 0
    assert safe[500:619].all()  # the node is back at 600; 20 healthy ticks (600..619) later the controller is
    assert not safe[619:].any()
    assert (rec["cmd_V"][500:619] == 0).all() and (rec["cmd_V"][619:] == 1.0).all()
    assert loop.guard.entries == 1 and loop.guard.entries_by_reason["stale_sensor"] == 1
    kinds = [e[1] for e in loop.events]
    assert kinds == ["safe_enter", "safe_leave"]


def test_nan_and_exceptions_are_counted_and_the_loop_keeps_running(system, motion) -> None:
    plant = DirectPlant(system, motion)
    loop = _loop(system, plant, Faulty(1, nan_at={100}, raise_at={300, 301}), 600, recover_ticks=10)
    loop.run(600)
    assert loop.ticks_run == 600
    assert loop.guard.nan_commands == 1 and loop.counters.controller_errors == 2
    assert loop.guard.entries == 2
    assert loop.counters.errors_by_type == {"controller:ZeroDivisionError": 2}
    rec = loop.ring.drain()
    assert rec["safe"][100:110, 0].all() and not rec["safe"][110, 0]
    assert np.isnan(rec["cmd_raw_V"][300]).all()


def test_bus_fault_goes_safe_until_writes_succeed(system, motion) -> None:
    plant = DirectPlant(system, motion)
    plant.bus_down = set(range(200, 250))
    loop = _loop(system, plant, Passive(1, 1.2), 400, recover_ticks=10)
    loop.run(400)
    assert loop.counters.write_errors == 50
    rec = loop.ring.drain()
    # the failed write at tick 200 is seen at tick 201: safe from 201 to 250 + 10 healthy ticks
    assert not rec["safe"][200, 0] and rec["safe"][201:260, 0].all() and not rec["safe"][261:, 0].any()
    assert loop.guard.entries_by_reason["bus_fault"] == 1
    assert "bus_fault" in [e[1] for e in loop.events]


def test_swap_applies_at_a_tick_boundary_and_shadow_is_recorded_not_applied(system, motion) -> None:
    plant = DirectPlant(system, motion)
    loop = _loop(system, plant, Passive(1, 0.3), 300)
    fut = loop.slot.request_shadow(Passive(1, 0.9), {"hash": "shadow"})
    calls = {"n": 0}

    def on_tick(tick: int) -> None:
        calls["n"] += 1
        if tick == 99:
            loop.slot.request_swap(Passive(1, 0.6), {"hash": "new"})

    loop._on_tick_done = on_tick
    loop.run(300)
    rec = loop.ring.drain()
    assert fut.result()["tick"] == 0
    assert (rec["cmd_V"][:100] == 0.3).all() and (rec["cmd_V"][100:] == 0.6).all()
    assert (rec["shadow_cmd_V"] == 0.9).all()
    assert loop.slot.last_swap_tick == 100
    st = loop.status()
    assert st["controller"]["hash"] == "new" and st["shadow"]["hash"] == "shadow" and st["swaps"] == 1


def test_the_swap_ack_is_resolved_after_the_swap_ticks_write(system, motion) -> None:
    """The deploy service's waiter must not wake in the middle of the swap tick (it would compete for the
    GIL with the rest of that tick): the future is unresolved while the tick writes, resolved after."""
    plant = DirectPlant(system, motion)
    loop = _loop(system, plant, Passive(1, 0.3), 50)
    seen: dict = {}
    fut = loop.slot.request_swap(Passive(1, 0.6), {"hash": "new"})
    write = loop.writer.write

    def spy(cmd, tick, mode=0):  # noqa: ANN001, ANN202
        if float(cmd[0]) == 0.6 and "at_write" not in seen:
            seen["at_write"] = fut.done()
        return write(cmd, tick, mode)

    loop.writer.write = spy
    loop.run(50)
    assert seen == {"at_write": False} and fut.result()["tick"] == 0
    back = loop.slot.request_rollback()  # the swap left a previous: a rollback, deferred the same way
    loop.slot.at_tick_boundary(60, defer=True)
    assert not back.done()
    loop.slot.resolve_deferred()
    assert back.result()["kind"] == "rollback"


def test_lockstep_gives_up_when_the_plant_is_silent(system, motion) -> None:
    class Dead(DirectPlant):
        def read_lockstep(self, tick, counter, timeout_s):
            if tick >= 50:
                raise TimeoutError("no frames")
            return super().read_lockstep(tick, counter, timeout_s)

    plant = Dead(system, motion)
    loop = _loop(system, plant, Passive(1, 1.0), 1000)
    loop.lockstep_give_up_s = 0.0
    loop.run(1000)
    assert loop.stop_reason.startswith("lockstep") and loop.counters.lockstep_timeouts == 2
    assert loop.guard.safe  # the ticks without frames went to the safe state


class _Clock:
    """Fake monotonic clock: sleeping jumps to the deadline; `stall_at` adds a delay after a given tick."""

    def __init__(self) -> None:
        self.t = 0
        self.stalls: dict[int, int] = {}
        self.calls = 0

    def now_ns(self) -> int:
        return self.t

    def sleep_until_ns(self, deadline_ns: int) -> None:
        self.calls += 1
        self.t = max(self.t, deadline_ns) + self.stalls.pop(self.calls, 0)


class AgeReader:
    """Real-time reader semantics: the last value and its age in ticks; silent between given ticks."""

    def __init__(self, silent: range, n_floors: int = 3, n_dampers: int = 1) -> None:
        self.silent = silent
        self.tables = SensorTables(None, n_floors, n_dampers, 3)
        self.plant_status = None
        self.frames = 0
        self.rejected_total = 0
        self.written: list[tuple[int, int, list[float]]] = []

    def read(self, tick: int) -> None:
        t = self.tables
        t.fresh[:] = 0
        if tick not in self.silent:
            t.accel[:] = np.linspace(0.1, 0.3, len(t.accel))
            t.last_tick[:] = tick
            t.fresh[:] = 1
            self.frames += 1

    def read_lockstep(self, tick: int, counter: int, timeout_s: float) -> bool:
        self.read(tick)
        return tick not in self.silent

    def write(self, cmd_V: np.ndarray, counter: int, mode: int = 0) -> None:
        self.written.append((counter, mode, cmd_V.tolist()))


def test_real_time_loop_with_a_fake_clock_stale_by_age_and_overrun_streak() -> None:
    from runtime.fixed_rate import FixedRateScheduler

    clock = _Clock()
    clock.stalls = {700 + k: 2_500_000 for k in range(5)}  # five 2.5 ms stalls in a row around tick ~700
    sched = FixedRateScheduler(1_000_000, clock)
    reader = AgeReader(silent=range(300, 400))
    cfg = GuardConfig(v_max_V=(1.2,), stale_ticks=10, overrun_streak=5, recover_ticks=20)
    ring = TickRing(record_schema(3, 1, 0), capacity=5000)
    loop = HILLoop(reader, reader, ControllerSlot(Passive(1, 1.0)), SafetyGuard(cfg), ring, rate_hz=1000.0,
                   n_floors=3, n_dampers=1, scheduler=sched)
    loop.run(1500)
    rec = ring.drain()
    ticks = rec["tick"][:, 0].astype(int)
    safe = dict(zip(ticks, rec["safe"][:, 0].astype(bool), strict=True))
    # last frame at 299: age 10 at 309 is tolerated, 11 at 310 is stale; back at 400, 20 healthy ticks to 419
    assert not safe[309] and safe[310] and safe[399] and safe[418] and not safe[419]
    assert sched.overruns == 5 and sched.max_overrun_streak == 5 and sched.skipped_slots == 10
    assert loop.guard.entries_by_reason == {"stale_sensor": 1, "bus_fault": 0, "overrun_streak": 1,
                                            "nan_command": 0, "controller_error": 0, "deadline_lost": 0,
                                            "stale_force": 0}
    assert ticks[-1] == 1499 and len(ticks) == 1500 - 10  # skipped slots are not ticks
    assert loop.stop_reason == "done"


def test_slot_warms_requested_controllers_up_in_the_requesting_thread() -> None:
    class Counting(Passive):
        def __init__(self) -> None:
            super().__init__(1, 0.5)
            self.calls, self.resets = 0, 0

        def evaluate(self, accel_mps2: np.ndarray) -> np.ndarray:
            self.calls += 1
            assert accel_mps2.shape == (3,)
            return super().evaluate(accel_mps2)

        def reset(self) -> None:
            self.resets += 1

    slot = ControllerSlot(Passive(1, 0.1), {"hash": "a"}, n_inputs=3)
    new = Counting()
    fut = slot.request_swap(new, {"hash": "b"})
    assert new.calls == 3 and new.resets == 1 and not fut.done()  # compiled/warmed before it is queued
    assert slot.at_tick_boundary(42) == "swap" and fut.result()["tick"] == 42 and new.resets == 2
    plain = ControllerSlot(Passive(1, 0.1))  # without n_inputs: the original behaviour, no warm-up
    other = Counting()
    plain.request_shadow(other, {})
    assert other.calls == 0


def test_wait_idle_sleeps_to_just_after_the_next_deadline(monkeypatch: pytest.MonkeyPatch) -> None:
    """A deploy step waits for the loop's quiet part of the period: IDLE_AFTER_NS past a deadline."""
    import runtime.hil_loop as hl
    from runtime.fixed_rate import FixedRateScheduler

    sched = FixedRateScheduler(1_000_000)
    ring = TickRing(record_schema(3, 1, 0), capacity=16)
    idle = AgeReader(range(0))
    loop = HILLoop(idle, idle, ControllerSlot(Passive(1, 1.0)), SafetyGuard(GuardConfig(v_max_V=(1.2,))), ring,
                   rate_hz=1000.0, n_floors=3, n_dampers=1, scheduler=sched)
    slept: list[float] = []
    monkeypatch.setattr(hl.time, "sleep", slept.append)
    loop.wait_idle()
    assert slept == []  # not running: nothing to wait for
    sched.start(t0_ns=5_000_000_000)
    loop.running = True
    for now_ns, want_s in ((5_000_000_000, 300e-6), (5_000_100_000, 200e-6), (5_000_300_000, 1e-3),
                           (5_000_900_000, 400e-6), (5_007_350_000, 950e-6)):
        monkeypatch.setattr(hl.time, "monotonic_ns", lambda now=now_ns: now)
        loop.wait_idle()
        assert slept.pop() == pytest.approx(want_s, abs=1e-12)
        assert (now_ns + round(want_s * 1e9) - sched.t0_ns) % 1_000_000 == hl.IDLE_AFTER_NS
    loop.lockstep = True
    loop.wait_idle()
    assert slept == []


def test_a_shared_memory_ring_closes_after_the_loop_published() -> None:
    """The loop keeps no view of the ring's block: release() then close() succeeds (BufferError else)."""
    from multiprocessing.shared_memory import SharedMemory

    from runtime.ring import shared_size_bytes

    schema = record_schema(3, 1, 0)
    shm = SharedMemory(create=True, size=shared_size_bytes(schema, 16))
    try:
        ring = TickRing(schema, 16, shared=shm, fresh=True)
        idle = AgeReader(range(0))
        loop = HILLoop(idle, idle, ControllerSlot(Passive(1, 1.0)), SafetyGuard(GuardConfig(v_max_V=(1.2,))), ring,
                       rate_hz=1000.0, n_floors=3, n_dampers=1)
        loop.reader.read(1)
        loop._tick(1, True, 0, False, 0, 0)
        other = TickRing(schema, 16, shared=shm, fresh=False)  # the consumer's side of the block
        assert other.drain()["tick"][0, 0] == 1.0 and ring.pushed == 1
        other.release()
        ring.release()
        shm.close()
    finally:
        shm.unlink()


def test_a_lost_deadline_goes_safe_and_says_so() -> None:
    """A process stopped for 2 s (SIGSTOP; here a fake clock jump) resumes with fresh frames at once: without its
    own check the loop would carry on as if nothing happened. More than stale_ticks periods without a tick is a
    fault: safe state (reason deadline_lost), counted, an event, and back only after recover_ticks healthy ticks."""
    from runtime.fixed_rate import FixedRateScheduler

    clock = _Clock()
    clock.stalls = {500: 2_000_000_000}  # the sleep to tick ~499 ends 2 s late
    sched = FixedRateScheduler(1_000_000, clock)
    reader = AgeReader(silent=range(0))
    cfg = GuardConfig(v_max_V=(1.2,), stale_ticks=10, overrun_streak=5, recover_ticks=20)
    ring = TickRing(record_schema(3, 1, 0), capacity=5000)
    loop = HILLoop(reader, reader, ControllerSlot(Passive(1, 1.0)), SafetyGuard(cfg), ring, rate_hz=1000.0,
                   n_floors=3, n_dampers=1, scheduler=sched)
    loop.run(3000)
    rec = ring.drain()
    ticks = rec["tick"][:, 0].astype(int)
    jump = int(np.argmax(np.diff(ticks) > 1)) + 1  # the first tick after the pause
    assert ticks[jump] - ticks[jump - 1] == 2001 and sched.skipped_slots == 2000
    safe, faults = rec["safe"][:, 0].astype(bool), rec["faults"][:, 0].astype(int)
    assert not safe[:jump].any() and safe[jump:jump + 20].all() and not safe[jump + 20:].any()
    assert faults[jump] == 32 and not faults[jump + 1:].any()  # F_DEADLINE on the resumed tick only
    assert loop.counters.deadlines_lost == 1 and loop.guard.entries_by_reason["deadline_lost"] == 1
    events = [(t, k) for t, k, _ in loop.events]
    assert events == [(ticks[jump], "deadline_lost"), (ticks[jump], "safe_enter"), (ticks[jump + 20], "safe_leave")]
    assert loop.status()["faults"]["deadlines_lost"] == 1
    # what reached the dampers: passive-off (0 V, mode safe) from the resumed tick for 20 ticks
    written = {counter: (mode, cmd) for counter, mode, cmd in reader.written}
    assert written[ticks[jump]] == (1, [0.0]) and written[ticks[jump + 20]] == (0, [1.0])
    # a late tick inside the limit is an overrun, not a lost deadline
    assert cfg.stale_ticks == 10 and loop.guard.fault_bits(0, True, 0, missed_slots=10) == 0
    assert loop.guard.fault_bits(0, True, 0, missed_slots=11) == 32


class _DownForMessages(can.BusABC):
    """A bus on which every send fails as python-can's SocketCAN send fails on a down interface."""

    def __init__(self) -> None:
        super().__init__(channel="down0")

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        raise can.CanOperationError("Failed to transmit: Network is down [Error Code 100]", 100)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return None, False


def test_a_heartbeat_that_fails_after_the_commands_went_out_is_a_bus_fault_not_the_end(system, motion) -> None:
    # the interface can go down between a tick's command frames and its heartbeat; python-can then raises
    # CanOperationError, which is neither an OSError nor ours: the writer turns it into a BusError
    rig = load_rig()
    bus = _DownForMessages()
    writer = CommandWriter(bus, RigCodec(rig), rig)
    with pytest.raises(BusError, match="HEARTBEAT.*ip link show"):
        writer.send_heartbeat(0, "ok", 0)
    plant = DirectPlant(system, motion)
    loop = _loop(system, plant, Passive(1, 1.2), 300, recover_ticks=10)
    loop.heartbeat = lambda tick, safe, faults: writer.send_heartbeat(tick, "safe" if safe else "ok", faults)
    loop.heartbeat_every_ticks = 100
    loop.run(300)
    bus.shutdown()
    assert loop.ticks_run == 300  # the loop ran on
    assert loop.heartbeat_errors == 3 and loop.counters.errors_by_type == {"heartbeat:BusError": 3}
    assert writer.send_errors == 4
    rec = loop.ring.drain()
    assert rec["safe"][101:111, 0].all()  # the failed heartbeat at tick 100 is a bus fault from tick 101
    assert "bus_fault" in [e[1] for e in loop.events]
