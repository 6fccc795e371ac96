"""The healthy real-time tick in one compiled call: frames -> state -> FIS -> guard -> command payloads -> row.

On this host a tick done step by step in Python (drain, decode, snapshot, evaluate, guard, encode, write the
ring row) is ~55 us back to back and 80-95 us with the caches cold after the loop's sleep, most of it the
interpreter walking objects. ``fused_tick`` does the same steps on arrays: the reader's tables and state
(``drivers.frame_kernel``), the active FIS's compiled arrays, the guard's last output and limits, the command
layout, and the ring row, all reached through two address tables (``runtime.array_table``) so the call's
own cost stays ~1 us.

It is the fast path of ``HILLoop``, never a second behaviour: every decision that is not the common one is
left to the loop's reference path (``HILLoop._tick``), with nothing changed that the reference path would
change differently. That is any frame ``accept_records`` does not take inline (it and the rest of the tick's
frames are then handled as ``SensorReader.poll`` does, and the tick continues on the reference path), any
fault (stale floor, bus, overrun streak), the guard in its safe state, a command that is not finite, a swap
pending at this tick boundary, a shadow controller, and any controller that is not a plain ``FISController``.
tests/unit/test_fused_tick.py runs the fused and the reference loop on the same random and corrupted traffic
and compares every ring row, command frame and counter.
"""

from __future__ import annotations

import numba as nb
import numpy as np

from drivers.frame_kernel import (
    NEVER,
    T_ACCEL,
    T_FRESH,
    T_INTS,
    T_LAST_TICK,
    T_SCALARS,
    T_TRUTH_DRIFT,
    T_TRUTH_FORCE,
    TRUTH_GROUND,
    TRUTH_VERSION,
    CommandTables,
    accept_records,
    encode_commands,
)
from drivers.record_ring import HEAD, TAIL, RecordRing
from fis.compiled import CompiledFIS, _kernel
from runtime.array_table import (
    ArrayTable,
    f32_2,
    f32_4,
    f32_5,
    f64_1,
    f64_2,
    f64_3,
    f64_4,
    f64_5,
    i64_1,
    i64_2,
    i64_3,
    u8_1,
    u8_2,
)
from runtime.guard import F_STALE, clamp_and_slew

#: the FIS arrays in CompiledFIS._run's argument order (the control table's first entries)
FIS_ARRAYS = ("ops", "in_range", "out_mid", "mf_type", "mf_params", "rules", "rule_w", "rule_mu", "out_mu",
              "blocks", "grid", "sugeno", "rule_curve", "rule_bounds", "rule_mom", "_y1", "_firing1", "_mu", "_xs",
              "_fire", "_agg", "_cast", "_act", "_order", "_x1")
# then: the guard's output and limits, the command layout, scale, crc table and payload rows, the row offsets
C_OUT, C_VMAX, C_LAYOUT, C_SCALE, C_CRC, C_PAYLOAD, C_OFFSETS, C_PARAMS = range(25, 33)
#: ring columns the kernel fills (the starts of record_schema's fields) in C_OFFSETS
ROW_FIELDS = ("tick", "time_s", "lateness_us", "accel_mps2", "age_ticks", "fresh", "cmd_raw_V", "cmd_V",
              "shadow_cmd_V", "faults", "safe", "overrun", "rejected_total", "controller_swaps",
              "truth_ground_accel_mps2", "truth_disp_m", "truth_drift_m", "truth_force_N", "firing")
#: C_PARAMS: the slew step (V per tick) and the tick period (s)
P_STEP, P_DT = range(2)
#: what fused_tick returns: REFER (a frame for the reference path: the ring's tail is at it), SENSORS_ONLY (the
#: frames are in; the reference path takes the tick from the snapshot on), or DONE + guard flags (1 clamped,
#: 2 slew-limited)
REFER, SENSORS_ONLY, DONE = -1, 0, 1


class ControlTables:
    """One FIS controller's arrays with the guard's, the command layout and the ring's columns, in one table.

    Built once per controller (``FusedTick.control_for``); the FIS and guard arrays are the objects
    themselves, so the controller's ``output``/``firing`` and ``guard.out`` see every compiled tick."""

    def __init__(self, compiled: CompiledFIS, guard: object, commands: CommandTables, offsets: np.ndarray,
                 dt_s: float) -> None:
        arrays = [getattr(compiled, name) for name in FIS_ARRAYS]
        params = np.array([guard._step, dt_s], dtype=np.float64)  # noqa: SLF001
        arrays += [guard.out, guard._vmax_V, commands.layout, commands.scale, commands.crc, commands.payload, offsets,
                   params]
        self.compiled = compiled
        # the ArrayTable is what keeps params alive: its address is only an int in the table
        self.arrays = ArrayTable(arrays, [*FIS_ARRAYS, "guard.out", "vmax", "layout", "scale", "crc", "payload",
                                          "offsets", "params"])
        self.table = self.arrays.table


@nb.njit(cache=True)
def fused_tick(rec: np.ndarray, ring_ctr: np.ndarray, tick: int, sensors: np.ndarray, control: np.ndarray,
               control_on: bool, stale_ticks: int, faults_in: int, mode: int, row_buf: np.ndarray, row_i: int,
               lateness_us: float, overrun: bool, rejected_total: int, swaps: int) -> int:
    """The frames waiting in the reader's ring (rec, ring_ctr: a RecordRing) into its state, then (control_on, no
    fault) the FIS, the guard's clamp and slew, the command payloads and the ring row. Returns REFER (the ring's
    tail left at the frame the reference path must see), SENSORS_ONLY, or DONE + guard flags."""
    accel, last_tick, fresh = f64_1(sensors, T_ACCEL), i64_1(sensors, T_LAST_TICK), u8_1(sensors, T_FRESH)
    n_floors = accel.shape[0]
    for i in range(n_floors):  # SensorReader.begin_tick
        fresh[i] = 0
    n = ring_ctr[HEAD]
    k = accept_records(rec, ring_ctr[TAIL], n, tick, sensors)
    ring_ctr[TAIL] = k  # consumed up to the frame the reference path takes (all of them: k == n)
    if k < n:
        return REFER
    if not control_on:
        return SENSORS_ONLY
    age = 0
    complete = True
    for i in range(n_floors):
        a = tick - last_tick[i]
        if a >= NEVER:
            a = NEVER
        if a > age:
            age = a
        if fresh[i] == 0:
            complete = False
    faults = faults_in
    if age > stale_ticks:
        faults |= F_STALE
    if faults:
        return SENSORS_ONLY
    c = control
    x1, y1, firing1 = f64_2(c, 24), f64_2(c, 15), f64_2(c, 16)
    for i in range(n_floors):
        x1[0, i] = accel[i]
    _kernel(x1, False, i64_1(c, 0), f64_3(c, 1), f64_2(c, 2), i64_3(c, 3), f64_4(c, 4), i64_3(c, 5), f64_2(c, 6),
            i64_3(c, 7), f32_4(c, 8), f64_5(c, 9), f64_4(c, 10), f64_4(c, 11), f32_4(c, 12), f32_5(c, 13),
            f64_5(c, 14), y1, firing1, f64_2(c, 17), f64_2(c, 18), f64_2(c, 19), f32_2(c, 20), f32_2(c, 21),
            f64_3(c, 22), i64_3(c, 23))
    cmd = y1[0]
    for d in range(cmd.shape[0]):
        if not np.isfinite(cmd[d]):
            return SENSORS_ONLY  # the guard's NaN handling: the reference path evaluates again and goes safe
    out = f64_1(c, C_OUT)
    params = f64_1(c, C_PARAMS)
    flags = clamp_and_slew(cmd, out, f64_1(c, C_VMAX), params[P_STEP])
    encode_commands(out, tick, mode, i64_2(c, C_LAYOUT), f64_2(c, C_SCALE), u8_1(c, C_CRC), u8_2(c, C_PAYLOAD))
    if row_i >= 0:
        _write_row(row_buf[row_i], i64_1(c, C_OFFSETS), tick, tick * params[P_DT], lateness_us, accel, age,
                   complete, cmd, out, overrun, rejected_total, swaps, sensors, firing1[0])
    return DONE + flags


@nb.njit(inline="always")
def _write_row(row: np.ndarray, o: np.ndarray, tick: int, time_s: float, lateness_us: float, accel: np.ndarray,
               age: int, complete: bool, cmd: np.ndarray, out: np.ndarray, overrun: bool, rejected_total: int,
               swaps: int, sensors: np.ndarray, firing: np.ndarray) -> None:
    """HILLoop._row_values' row of a healthy tick (no faults, not safe, no shadow); tick_us and eval_us are
    the caller's (measured after this call)."""
    n_floors, n_dampers = accel.shape[0], out.shape[0]
    row[o[0]] = tick
    row[o[1]] = time_s
    row[o[2]] = lateness_us
    for i in range(n_floors):
        row[o[3] + i] = accel[i]
    row[o[4]] = age
    row[o[5]] = 1.0 if complete else 0.0
    for d in range(n_dampers):
        row[o[6] + d] = cmd[d]
        row[o[7] + d] = out[d]
        row[o[8] + d] = np.nan
    row[o[9]] = 0.0
    row[o[10]] = 0.0
    row[o[11]] = 1.0 if overrun else 0.0
    row[o[12]] = rejected_total
    row[o[13]] = swaps
    ints, scalars = i64_1(sensors, T_INTS), f64_1(sensors, T_SCALARS)
    if ints[TRUTH_VERSION] == 0:
        row[o[14]] = np.nan
        for i in range(n_floors):
            row[o[15] + i] = np.nan
            row[o[16] + i] = np.nan
        for d in range(n_dampers):
            row[o[17] + d] = np.nan
    else:
        drift, force = f64_1(sensors, T_TRUTH_DRIFT), f64_1(sensors, T_TRUTH_FORCE)
        row[o[14]] = scalars[TRUTH_GROUND]
        disp = 0.0
        for i in range(n_floors):
            disp += drift[i]
            row[o[15] + i] = disp
            row[o[16] + i] = drift[i]
        for d in range(n_dampers):
            row[o[17] + d] = force[d]
    if o[18] >= 0:  # the ring's firing columns: this controller's firing if it has as many rules, else NaN
        same = firing.shape[0] == o[19]
        for r in range(o[19]):
            row[o[18] + r] = firing[r] if same else np.nan


class FusedPath:
    """What ``HILLoop`` needs to run its healthy real-time ticks through ``fused_tick``: the reader's table, the
    row's columns, and the control table of each FIS controller it has run (built on first use, or ahead by
    ``prepare`` in the thread that requests a swap)."""

    kernel = staticmethod(fused_tick)
    REFER, DONE = REFER, DONE

    def __init__(self, reader: object, writer: object, guard: object, offsets: dict[str, tuple[int, int]],
                 dt_s: float) -> None:
        self.sensors: np.ndarray = reader.tables.table  # type: ignore[attr-defined]
        self.commands: CommandTables = writer.tables  # type: ignore[attr-defined]
        self.guard = guard
        self.dt_s = dt_s
        self.n_inputs = len(reader.tables.accel)  # type: ignore[attr-defined]
        self.n_dampers = len(guard.out)  # type: ignore[attr-defined]
        self.n_rules = offsets["firing"][1] - offsets["firing"][0] if "firing" in offsets else 0
        # the fields' first columns, then the ring's firing width (a controller with another rule count: NaN there)
        self.offsets = np.array([*(offsets[name][0] if name in offsets else -1 for name in ROW_FIELDS), self.n_rules],
                                dtype=np.int64)
        self.no_control = np.zeros(1, dtype=np.int64)  # control_on is False: never read
        # id(controller) -> (controller, its ControlTables or None); the entry keeps both alive
        self._tables: dict[int, tuple[object, ControlTables | None]] = {}

    @classmethod
    def build(cls, reader: object, writer: object, guard: object, ring: object, dt_s: float) -> FusedPath | None:
        """A FusedPath where this reader, writer, guard and ring are the ones fused_tick works on, else None
        (then every tick takes the reference path)."""
        from drivers.commands import CommandWriter
        from drivers.sensors import SensorReader
        from runtime.guard import SafetyGuard

        if type(reader) is not SensorReader or type(writer) is not CommandWriter or type(guard) is not SafetyGuard:
            return None
        v_max = [w[2] for w in writer.codec.command_wire()]  # type: ignore[attr-defined]
        if len(v_max) != len(guard.out) or any(g > c for g, c in zip(guard._vmax, v_max, strict=True)):  # noqa: SLF001
            return None  # the reference writer refuses what the guard allows: its FrameError path decides
        if not all(name in ring.offsets for name in ROW_FIELDS if name != "firing"):  # type: ignore[attr-defined]
            return None
        path = cls(reader, writer, guard, ring.offsets, dt_s)  # type: ignore[attr-defined]
        # compiled (or loaded from numba's cache) now, with the argument types of the loop's calls, not on a tick
        probe = RecordRing(1)
        fused_tick(probe.array, probe.ctr, 0, path.sensors, path.no_control, False, 1, 0, 0, ring.buffer, -1,
                   0.0, False, 0, 0)  # type: ignore[attr-defined]
        return path

    def control_for(self, controller: object) -> np.ndarray | None:
        """The control table of controller, or None when fused_tick cannot run it (the reference path does)."""
        entry = self._tables.get(id(controller))
        if entry is None or entry[0] is not controller:
            entry = (controller, self._build(controller))
            self._tables[id(controller)] = entry
        return None if entry[1] is None else entry[1].table

    prepare = control_for

    def _build(self, controller: object) -> ControlTables | None:
        from fis.controller import FISController

        if type(controller) is not FISController:
            return None
        compiled = controller.compiled
        if type(compiled) is not CompiledFIS or compiled.n_population != 1 or compiled.n_inputs != self.n_inputs \
                or compiled.n_outputs != self.n_dampers:
            return None
        return ControlTables(compiled, self.guard, self.commands, self.offsets, self.dt_s)


def compile_kernels(rig_path: str | None = None) -> None:
    """Compile (or load from numba's cache) the tick's kernels with the argument types the loop uses: a loop on
    an in-process bus with the starter FIS is built and dropped. scripts/run_vcan_tests.sh calls this on the
    host, so the VM (15x slower) does not compile them inside a test."""
    from pathlib import Path

    from drivers.bus import open_bus
    from drivers.codec import RigCodec
    from drivers.commands import CommandWriter
    from drivers.rig_config import CONFIG_DIR, load_rig
    from drivers.sensors import SensorReader
    from fis.controller import FISController
    from runtime.guard import guard_config
    from runtime.controller_slot import ControllerSlot
    from runtime.guard import SafetyGuard
    from runtime.hil_loop import HILLoop, record_schema
    from runtime.ring import TickRing

    rig = load_rig(rig_path or Path(CONFIG_DIR) / "rig.toml")
    bus = open_bus("virtual:compile-kernels", rig)
    try:
        controller = FISController.from_file(Path(CONFIG_DIR) / "controllers" / "miso_starter.fis.json", 1)
        ring = TickRing(record_schema(rig.n_floors, rig.n_dampers, len(controller.firing)), capacity=4)
        HILLoop(SensorReader(bus, RigCodec(rig), rig), CommandWriter(bus, RigCodec(rig), rig),
                ControllerSlot(controller), SafetyGuard(guard_config(rig)), ring, rate_hz=rig.rate_hz,
                n_floors=rig.n_floors, n_dampers=rig.n_dampers)
    finally:
        bus.shutdown()
