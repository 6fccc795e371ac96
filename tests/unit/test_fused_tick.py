"""The loop's compiled tick (runtime.fused_tick) against its reference path, tick for tick.

Two real-time HILLoops on their own in-process buses, one with the compiled tick and one without, get the same
traffic before every deadline (fake clock): mostly clean plant ticks, some with random corruption, repeats,
foreign ids and error frames, a silent floor (stale: safe state and back), clock stalls (overrun streaks), a
deploy of a second FIS (one rule fewer than the ring records), a shadow candidate and a swap to a controller
the compiled tick does not run. Every ring row (but the two work-time columns), every frame the loop sent, and
every counter must be equal.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from traffic import mangled_tick

from drivers.bus import open_bus
from drivers.codec import RigCodec
from drivers.commands import CommandWriter
from drivers.sensors import SensorReader
from fis.controller import FISController
from runtime.controller_slot import ControllerSlot
from runtime.controllers import Passive
from runtime.fixed_rate import FixedRateScheduler
from runtime.guard import SafetyGuard, guard_config
from runtime.hil_loop import HILLoop, record_schema
from runtime.ring import TickRing

STARTER = "configs/controllers/miso_starter.fis.json"
N_TICKS = 3000
_names = itertools.count()


class TrafficClock:
    """Fake monotonic clock whose sleep to a deadline first has the plant send that tick's frames."""

    def __init__(self, send_tick: object) -> None:
        self.t = 0
        self.calls = 0
        self.send_tick = send_tick
        self.stalls = {k: 2_500_000 for k in range(1500, 1506)}  # six sleeps in a row 2.5 ms late: an overrun streak

    def now_ns(self) -> int:
        return self.t

    def sleep_until_ns(self, deadline_ns: int) -> None:
        self.calls += 1
        self.send_tick(deadline_ns // 1_000_000)
        self.t = max(self.t, deadline_ns) + self.stalls.pop(self.calls, 0)


def _traffic(codec: RigCodec, seed: int) -> dict[int, list]:
    """Each tick's frames: clean node frames (floor 2 silent over 600..640), corrupted ticks now and then."""
    rng = np.random.default_rng(seed)
    ticks: dict[int, list] = {}
    for tick in range(N_TICKS + 20):
        if rng.random() < 0.1:
            ticks[tick] = mangled_tick(rng, codec, tick)
            continue
        frames = [codec.encode_accel(i, float(rng.normal(0, 2.5)), tick) for i in range(3)
                  if not (i == 1 and 600 <= tick < 640)]
        frames += codec.encode_truth(tick, rng.normal(0, 0.01, 3), rng.normal(0, 2e4, 1), float(rng.normal(0, 3)))
        ticks[tick] = frames
    return ticks


def _run(rig, traffic: dict[int, list], fused: bool, second: FISController, first: FISController) -> dict:
    codec = RigCodec(rig)
    channel = f"virtual:test-fused-{next(_names)}"
    runtime_bus, node = open_bus(channel, rig), open_bus(channel)
    sent: dict[int, list] = {}
    state: dict[str, object] = {}

    def send_tick(tick: int) -> None:
        sent[tick - 1] = [(m.arbitration_id, bytes(m.data)) for m in node.drain()]  # what the last tick wrote
        loop_ = state.get("loop")
        if tick == 900:
            loop_.slot.request_swap(second, {"hash": "second"})
        elif tick == 1200:
            loop_.slot.request_shadow(first, {"hash": "shadow"})
        elif tick == 1300:
            loop_.slot.request_clear_shadow()
        elif tick == 2000:
            loop_.slot.request_swap(Passive(1, 0.7), {"hash": "passive"})
        elif tick == 2300:
            loop_.slot.request_rollback()
        for m in traffic.get(tick, []):
            node.send(m)

    clock = TrafficClock(send_tick)
    reader, writer = SensorReader(runtime_bus, codec, rig), CommandWriter(runtime_bus, codec, rig)
    ring = TickRing(record_schema(rig.n_floors, rig.n_dampers, len(first.firing)), capacity=N_TICKS + 100)
    first.reset()
    loop = HILLoop(reader, writer, ControllerSlot(first, {"hash": "first"}), SafetyGuard(guard_config(rig),
                   start_safe=True), ring, rate_hz=rig.rate_hz, n_floors=rig.n_floors, n_dampers=rig.n_dampers,
                   scheduler=FixedRateScheduler(1_000_000, clock), fused=fused,
                   heartbeat=lambda tick, safe, faults: runtime_bus.send(
                       codec.encode_heartbeat(tick, "safe" if safe else "ok", faults)))
    state["loop"] = loop
    try:
        loop.run(N_TICKS)
        send_tick(N_TICKS + 1)
    finally:
        runtime_bus.shutdown()
        node.shutdown()
    rows = ring.drain()
    return {"rows": rows, "sent": sent, "guard": loop.guard.counters(), "reader": reader.stats(),
            "events": list(loop.events), "counters": loop.counters, "swaps": loop.slot.swaps,
            "writer": (writer.sent, writer.send_errors), "compiled": loop.fused_ticks, "ticks": loop.ticks_run,
            "truth": reader.truth}


@pytest.fixture(scope="module")
def controllers():
    import fis as fis_files

    fis = fis_files.load(STARTER)
    other = fis_files.load(STARTER)
    other.rules = other.rules[::-1][:-1]  # other rules: another output, and one rule fewer than the ring's firing
    return FISController(fis, 1), FISController(other, 1)


def test_the_compiled_tick_matches_the_reference_tick_for_tick(rig, controllers) -> None:
    first, second = controllers
    traffic = _traffic(RigCodec(rig), seed=20261217)
    fast = _run(rig, traffic, True, second, first)
    ref = _run(rig, traffic, False, second, first)
    assert ref["compiled"] == 0
    # both paths ran: most ticks compiled, the faults, swaps, shadow and corrupted ticks on the reference path
    assert 0.6 * fast["ticks"] < fast["compiled"] < fast["ticks"] - 300, (fast["compiled"], fast["ticks"])
    assert fast["ticks"] == ref["ticks"]
    for name in ref["rows"]:
        if name in ("tick_us", "eval_us"):
            continue
        a, b = fast["rows"][name], ref["rows"][name]
        same = (a == b) | (np.isnan(a) & np.isnan(b))
        assert same.all(), (name, np.argwhere(~same)[:5].tolist())
    assert fast["sent"] == ref["sent"] and sum(len(v) for v in ref["sent"].values()) > N_TICKS
    for key in ("guard", "reader", "events", "swaps", "writer"):
        assert fast[key] == ref[key], key
    assert fast["counters"] == ref["counters"]
    assert fast["truth"].counter == ref["truth"].counter and np.array_equal(fast["truth"].drift_m,
                                                                            ref["truth"].drift_m)
    # the run went through what it was built to: safe state and back (stale floor, overruns), all three swaps
    reasons = fast["guard"]["entries_by_reason"]
    assert reasons["stale_sensor"] >= 1 and reasons["overrun_streak"] >= 1 and fast["guard"]["slew_limited_ticks"] > 0
    assert fast["swaps"] == 3 and fast["reader"]["rejected_total"] > 0


def test_an_array_table_refuses_what_compiled_code_could_not_view() -> None:
    from core.errors import UsageError
    from runtime.array_table import ROW, ArrayTable

    a, b = np.arange(6.0).reshape(2, 3), np.zeros(4, dtype=np.uint8)
    table = ArrayTable([a, b], ["a", "b"]).table
    assert table.tolist() == [a.ctypes.data, 2, 3, 0, 0, 0, b.ctypes.data, 4, 0, 0, 0, 0] and len(table) == 2 * ROW
    for bad, why in ((a[:, ::2], "C-contiguous"), (np.zeros(3, dtype=np.int32), "dtype"),
                     (np.zeros((1,) * 6), "dimensions")):
        with pytest.raises(UsageError, match="bad_one") as err:
            ArrayTable([a, bad], ["a", "bad_one"])
        assert why in str(err.value)
    frozen = np.zeros(3)
    frozen.flags.writeable = False
    with pytest.raises(UsageError, match="writeable"):
        ArrayTable([frozen])
