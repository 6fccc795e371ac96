"""The loop's tick (runtime.hil_loop + runtime.fused_tick) against a pure-Python oracle, tick for tick.

A real-time HILLoop and the oracle (tests/unit/oracle_tick.py: its own decode rules, guard, row and encoding)
run on their own in-process buses and get the same traffic before every deadline (fake clock): mostly clean
plant ticks, some with random corruption, repeats, foreign ids and error frames, a silent floor (stale: safe
state and back), clock stalls (an overrun streak, then a lost deadline), a deploy of a second FIS (one rule
fewer than the ring records), a shadow candidate, a swap to a Python controller that returns NaN and raises,
and a rollback; on the MISO and the two-damper (MIMO) rig, several seeds. Every ring row (but the two
work-time columns), every frame the loop sent, and every counter must be equal.
"""

from __future__ import annotations

import copy
import itertools

import numpy as np
import pytest
from oracle_tick import OracleLoop
from traffic import mangled_tick

import fis as fis_files
from core.interfaces import Controller
from drivers.bus import open_bus
from drivers.codec import RigCodec
from drivers.commands import CommandWriter
from drivers.rig_config import CONFIG_DIR, load_rig
from drivers.sensors import SensorReader
from fis.controller import FISController
from runtime.controller_slot import ControllerSlot
from runtime.fixed_rate import FixedRateScheduler
from runtime.guard import SafetyGuard, guard_config
from runtime.hil_loop import HILLoop, record_schema
from runtime.ring import TickRing

STARTER = CONFIG_DIR / "controllers" / "miso_starter.fis.json"
N_TICKS = 3000
_names = itertools.count()


class TrafficClock:
    """Fake monotonic clock whose sleep to a deadline first has the plant send that tick's frames."""

    def __init__(self, send_tick: object) -> None:
        self.t = 0
        self.calls = 0
        self.send_tick = send_tick
        self.stalls = {k: 2_500_000 for k in range(1500, 1506)}  # six sleeps in a row 2.5 ms late: an overrun streak
        self.stalls[2600] = 40_000_000  # 40 ms without a tick (a stopped process): a lost deadline

    def now_ns(self) -> int:
        return self.t

    def sleep_until_ns(self, deadline_ns: int) -> None:
        self.calls += 1
        self.send_tick(deadline_ns // 1_000_000)
        self.t = max(self.t, deadline_ns) + self.stalls.pop(self.calls, 0)


class Flaky(Controller):
    """A Python controller: 0.3 |a1| + 0.1 per damper, NaN on some calls, raising on others."""

    name = "flaky"

    def __init__(self, n_dampers: int) -> None:
        super().__init__(n_dampers)
        self.calls = 0

    def reset(self) -> None:
        self.calls = 0

    def evaluate(self, accel_mps2: np.ndarray) -> np.ndarray:
        self.calls += 1
        if self.calls % 97 == 0:
            raise ZeroDivisionError("flaky")
        self._out[:] = 0.3 * abs(float(accel_mps2[0])) + 0.1 * np.arange(self.n_dampers)
        if self.calls % 89 == 0:
            self._out[0] = np.nan
        return self._out


def _traffic(codec: RigCodec, n_dampers: int, seed: int) -> dict[int, list]:
    """Each tick's frames: clean node frames (floor 2 silent over 600..640, load cell A over 1500..1540), corrupted
    ticks now and then."""
    rng = np.random.default_rng(seed)
    ticks: dict[int, list] = {}
    for tick in range(N_TICKS + 60):
        if rng.random() < 0.1:
            ticks[tick] = mangled_tick(rng, codec, tick, n_dampers)
            continue
        frames = [codec.encode_accel(i, float(rng.normal(0, 2.5)), tick) for i in range(3)
                  if not (i == 1 and 600 <= tick < 640)]
        frames += [codec.encode_force(d, float(rng.normal(0, 1e4)), tick) for d in range(n_dampers)
                   if not (d == 0 and 1500 <= tick < 1540)]  # a silent load cell: its last good value stays
        frames += codec.encode_truth(tick, rng.normal(0, 0.01, 3), rng.normal(0, 2e4, n_dampers),
                                     float(rng.normal(0, 3)))
        ticks[tick] = frames
    return ticks


#: the deploy engineer's requests before a tick's deadline: (what, which controller, its hash)
SCHEDULE = {900: ("swap", "second", "second"), 1200: ("shadow", "first", "shadow"), 1300: ("clear_shadow", "", ""),
            2000: ("swap", "flaky", "flaky"), 2300: ("rollback", "", "")}


def request(slot: ControllerSlot, tick: int, plan: dict[int, tuple[str, str, str]],
            controllers: dict[str, Controller]) -> None:
    """The request plan gives for tick, if any, as the deploy service makes it."""
    what, which, tag = plan.get(tick, ("", "", ""))
    if what == "swap":
        slot.request_swap(controllers[which], {"hash": tag})
    elif what == "shadow":
        slot.request_shadow(controllers[which], {"hash": tag})
    elif what == "clear_shadow":
        slot.request_clear_shadow()
    elif what == "rollback":
        slot.request_rollback()
    elif what:
        raise ValueError(f"schedule at tick {tick}: no request {what!r}")


def _run(rig, traffic: dict[int, list], controllers: tuple, oracle: bool,
         schedule: dict[int, tuple[str, str, str]] = SCHEDULE) -> dict:
    """One run, the loop's or the oracle's; schedule: the requests before a tick's deadline (``request``)."""
    first, second, flaky = controllers
    named = {"first": first, "second": second, "flaky": flaky}
    codec = RigCodec(rig)
    channel = f"virtual:test-tick-{next(_names)}"
    runtime_bus, node = open_bus(channel, rig), open_bus(channel)
    sent: dict[int, list] = {}
    state: dict[str, object] = {}

    def send_tick(tick: int) -> None:
        sent[tick - 1] = [(m.arbitration_id, bytes(m.data)) for m in node.drain()]  # what the last tick wrote
        request(state["slot"], tick, schedule, named)  # type: ignore[arg-type]
        for m in traffic.get(tick, []):
            node.send(m)

    def heartbeat(tick: int, safe: bool, faults: int) -> None:
        runtime_bus.send(codec.encode_heartbeat(tick, "safe" if safe else "ok", faults))

    sched = FixedRateScheduler(1_000_000, TrafficClock(send_tick))
    schema = record_schema(rig.n_floors, rig.n_dampers, len(first.firing))
    for c in controllers:
        c.reset()
    slot = ControllerSlot(first, {"hash": "first"})
    state["slot"] = slot
    try:
        if oracle:
            loop = OracleLoop(runtime_bus, codec, rig, slot, guard_config(rig), sched, schema, heartbeat)
            loop.run(N_TICKS)
        else:
            reader, writer = SensorReader(runtime_bus, codec, rig), CommandWriter(runtime_bus, codec, rig)
            ring = TickRing(schema, capacity=N_TICKS + 100)
            loop = HILLoop(reader, writer, slot, SafetyGuard(guard_config(rig), start_safe=True), ring,
                           rate_hz=rig.rate_hz, n_floors=rig.n_floors, n_dampers=rig.n_dampers, scheduler=sched,
                           heartbeat=heartbeat, heartbeat_every_ticks=rig.heartbeat_every_ticks)
            paths = _count_read_paths(loop, reader)
            loop.run(N_TICKS)
        send_tick(N_TICKS + 1)
    finally:
        runtime_bus.shutdown()
        node.shutdown()
    if oracle:
        rows = np.array(loop.rows)
        columns = {name: rows[:, a:b] for name, (a, b) in TickRing(schema, 2).offsets.items()}
        stats = loop.reader.stats()
        return {"rows": columns, "sent": sent, "guard": loop.guard.counters(), "reader": stats,
                "events": loop.events, "swaps": slot.swaps, "writes": loop.sent, "ticks": len(loop.rows),
                "force_stale_ticks": loop.force_stale_ticks}
    stats = reader.stats()
    stats.pop("rx_dropped")
    return {"rows": ring.drain(), "sent": sent, "guard": loop.guard.counters(), "reader": stats,
            "events": list(loop.events), "swaps": slot.swaps, "writes": writer.sent, "ticks": loop.ticks_run,
            "counters": loop.counters, "read_paths": paths}


def _count_read_paths(loop: HILLoop, reader: SensorReader) -> dict[str, int]:
    """How the run's ticks read: inside the compiled call (the loop's receive), or the reader's own read, counted
    by wrapping them."""
    counts = {"receive": 0, "read": 0}
    for owner, name in ((loop, "_receive"), (loop, "_read")):
        inner = getattr(owner, name)

        def counted(*args: object, _inner: object = inner, _name: str = name) -> object:
            counts[_name.lstrip("_")] += 1
            return _inner(*args)  # type: ignore[operator]

        setattr(owner, name, counted)
    return counts


def _mimo_fis(fis: object) -> object:
    """The starter FIS with a second output: the first one's MFs, each rule's consequent mirrored."""
    mimo = copy.deepcopy(fis)
    out = copy.deepcopy(fis.outputs[0])
    out.name = "v_B"
    mimo.outputs = [fis.outputs[0], out]
    n_mf = len(out.mfs)
    for r in mimo.rules:
        k = r.consequent[0]
        r.consequent = (k, 0 if k == 0 else (n_mf + 1 - abs(k)) * (1 if k > 0 else -1))
    return mimo


def _controllers(n_dampers: int) -> tuple:
    fis = fis_files.load(STARTER)
    if n_dampers == 2:
        fis = _mimo_fis(fis)
    other = copy.deepcopy(fis)
    other.rules = other.rules[::-1][:-1]  # other rules: another output, and one rule fewer than the ring's firing
    return FISController(fis, n_dampers), FISController(other, n_dampers), Flaky(n_dampers)


@pytest.mark.parametrize(("rig_file", "seed"), [("rig.toml", 20261217), ("rig.toml", 7), ("rig.toml", 123),
                                                ("rig_mimo.toml", 20261217), ("rig_mimo.toml", 99)])
def test_the_tick_matches_the_oracle_tick_for_tick(rig_file: str, seed: int) -> None:
    rig = load_rig(CONFIG_DIR / rig_file)
    controllers = _controllers(rig.n_dampers)
    traffic = _traffic(RigCodec(rig), rig.n_dampers, seed)
    got = _run(rig, traffic, controllers, oracle=False)
    want = _run(rig, traffic, controllers, oracle=True)
    assert got["ticks"] == want["ticks"]
    for name in want["rows"]:
        if name in ("tick_us", "eval_us"):
            continue
        a, b = got["rows"][name], want["rows"][name]
        same = (a == b) | (np.isnan(a) & np.isnan(b))
        assert same.all(), (name, np.argwhere(~same)[:5].tolist(), a[~same][:5], b[~same][:5])
    assert got["sent"] == want["sent"] and sum(len(v) for v in want["sent"].values()) > N_TICKS
    for key in ("guard", "reader", "swaps", "writes"):
        assert got[key] == want[key], key
    assert [(t, k) for t, k, _ in got["events"]] == [(t, k) for t, k, _ in want["events"]]
    safe_events = [e for e in want["events"] if e[1] in ("safe_enter", "safe_leave", "armed")]
    assert [e for e in got["events"] if e[1] in ("safe_enter", "safe_leave", "armed")] == safe_events
    # the run went through what it was built to: every fault kind, safe state and back, swaps and rollback
    reasons = got["guard"]["entries_by_reason"]
    for reason in ("stale_sensor", "overrun_streak", "deadline_lost", "nan_command"):
        assert reasons[reason] >= 1, (reason, reasons)
    assert got["guard"]["slew_limited_ticks"] > 0 and got["swaps"] == 3 and got["reader"]["rejected_total"] > 0
    assert got["counters"].deadlines_lost == 1 and got["counters"].controller_errors > 0
    # both reads ran: the FIS's ticks read inside the compiled call, the Python controller's and the shadow's
    # ticks through the reader's read (the same compiled read_records)
    paths = got["read_paths"]
    assert paths["receive"] > N_TICKS // 2 and paths["read"] > 100, paths
    ticks, shadow = got["rows"]["tick"][:, 0], got["rows"]["shadow_cmd_V"]
    on = (ticks >= 1199) & (ticks < 1299)  # requested while the loop slept to tick 1199's and 1299's deadlines
    assert on.sum() > 50 and np.isfinite(shadow[on]).all() and np.isnan(shadow[~on]).all()


def test_an_array_table_refuses_what_compiled_code_could_not_view() -> None:
    from core.array_table import ROW, ArrayTable
    from core.errors import UsageError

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
