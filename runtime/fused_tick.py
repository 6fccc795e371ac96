"""The tick's update -> guard -> publish in one compiled call, for every tick and every controller.

``HILLoop._tick`` reads first (the reader's ``read``: its frames into its state arrays, ``drivers.frame_kernel``),
evaluates a Python controller and the shadow if there are any, then calls ``tick_kernel`` once, and sends the
frames it encoded. ``tick_kernel`` does, on arrays only:

* with a compiled FIS, the read (``read=True``: ``frame_kernel.read_records`` on the reader's ring, every frame;
  the loop only received), ending the tick there (``PLANT_ENDED``) when the plant said done or aborted,
* the staleness of the floors (from the reader's state),
* the FIS when the active controller is a compiled FIS (``fis.compiled.evaluate_kernel`` on its arrays): a FIS on
  the floor accelerations (``FISController``), or the whole tick of a ``control.fis_observer.FISObserverController``
  (its load cells' staleness, the observer's step, its inputs S @ [accel; x_hat; force], the FIS, the switches),
* the guard (``runtime.guard.guard_step``: faults, the safe state and its output, clamp and slew),
* the command frames (``frame_kernel.encode_commands`` into the writer's ``CommandTables`` payloads),
* the ring row (every field but the tick's and the controller's timings, which the loop adds after).

Python pays for every attribute and call it interprets, the more with the caches cold after the loop's sleep, so
a tick walked step by step in Python is slow; here the arrays are reached through address tables
(``core.array_table``: one argument instead of ~40), so the call costs the same whatever it carries, and one
call does the work of what were three (the decode, the tick, the frames' encoding). The pure-Python
twin the tests compare this with is ``tests/unit/oracle_tick.py`` (a whole tick of its own, never mixed in).
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

import numba as nb
import numpy as np

from control import fis_observer as fis_observer_module
from control import observer as observer_module
from control.fis_observer import FISObserverController, select_inputs
from control.observer import observe_step
from core import array_table
from core.array_table import (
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
from core.errors import UsageError
from core.interfaces import Controller, ReceiveRing
from core.numba_cache import tie_cache_to_sources
from drivers import frame_kernel, record_ring
from drivers.codec import MODE_NORMAL, MODE_SAFE
from drivers.frame_kernel import (
    NEVER,
    PLANT_ABORTED,
    PLANT_DONE,
    PLANT_STATE,
    T_ACCEL,
    T_FORCE,
    T_FORCE_LAST_TICK,
    T_FRESH,
    T_INTS,
    T_LAST_TICK,
    T_REJECTED,
    T_SCALARS,
    T_TRUTH_DRIFT,
    T_TRUTH_FORCE,
    TRUTH_GROUND,
    TRUTH_VERSION,
    CommandTables,
    encode_commands,
    read_records,
)
from drivers.record_ring import RECORD_SIZE
from fis import compiled as fis_compiled
from fis import switch as switch_module
from fis.compiled import KERNEL_ARRAYS, CompiledFIS, evaluate_kernel
from fis.controller import FISController
from fis.switch import switch_outputs
from runtime import guard as guard_module
from runtime.controller_slot import ControllerSlot
from runtime.guard import F_BUS, F_STALE, F_STALE_FORCE, G_SAFE, SafetyGuard, guard_step
from runtime.ring import TickRing

#: each FIS array the tick passes to evaluate_kernel: (CompiledFIS attribute, dtype, ndim), in its argument order
FIS_SPEC = (("ops", np.int64, 1), ("in_range", np.float64, 3), ("out_mid", np.float64, 2),
            ("mf_type", np.int64, 3), ("mf_params", np.float64, 4), ("rules", np.int64, 3),
            ("rule_w", np.float64, 2), ("rule_mu", np.int64, 3), ("out_mu", np.float32, 4),
            ("blocks", np.float64, 5), ("grid", np.float64, 4), ("sugeno", np.float64, 4),
            ("rule_curve", np.float32, 4), ("rule_bounds", np.float32, 5), ("rule_mom", np.float64, 5),
            ("_y1", np.float64, 2), ("_firing1", np.float64, 2), ("_mu", np.float64, 2), ("_xs", np.float64, 2),
            ("_fire", np.float64, 2), ("_agg", np.float32, 2), ("_cast", np.float32, 2), ("_act", np.float64, 3),
            ("_order", np.int64, 3), ("_x1", np.float64, 2))
_FIS_INDEX = {name: k for k, (name, _, _) in enumerate(FIS_SPEC)}
(F_OPS, F_IN_RANGE, F_OUT_MID, F_MF_TYPE, F_MF_PARAMS, F_RULES, F_RULE_W, F_RULE_MU, F_OUT_MU, F_BLOCKS, F_GRID,
 F_SUGENO, F_RULE_CURVE, F_RULE_BOUNDS, F_RULE_MOM, F_Y1, F_FIRING1, F_MU, F_XS, F_FIRE, F_AGG, F_CAST, F_ACT, F_ORDER,
 F_X1) = (_FIS_INDEX[name] for name, _, _ in FIS_SPEC)
if tuple(name for name, _, _ in FIS_SPEC[:-1]) != KERNEL_ARRAYS:  # pragma: no cover - fis.compiled changed
    raise ImportError("runtime.fused_tick.FIS_SPEC no longer matches fis.compiled.KERNEL_ARRAYS: update FIS_SPEC")

#: a FIS table's arrays after FIS_SPEC's: its kind (KIND_ACCEL or KIND_SOURCED, then 1 when it has an observer)
#: and a sourced FIS's arrays (FISObserverController.tick_arrays: the observer's matrices and state, S, [accel;
#: x_hat; force], its inputs, switches and output); a FIS on the accelerations has stand-ins there, never read
SOURCED_SPEC = (("kind", np.int64, 1), ("Ca", np.float64, 2), ("Da", np.float64, 2), ("gain", np.float64, 2),
                ("Ad", np.float64, 2), ("Bf", np.float64, 2), ("pred", np.float64, 1), ("x_hat", np.float64, 1),
                ("innovation", np.float64, 1), ("select", np.float64, 2), ("z", np.float64, 1),
                ("features", np.float64, 1), ("switches", np.float64, 2), ("out", np.float64, 1))
(S_KIND, S_CA, S_DA, S_GAIN, S_AD, S_BF, S_PRED, S_X_HAT, S_INNOVATION, S_SELECT, S_Z, S_FEATURES, S_SWITCHES,
 S_OUT) = range(len(FIS_SPEC), len(FIS_SPEC) + len(SOURCED_SPEC))
#: the FIS table's kind: the thesis's form (inputs = the floor accelerations, the output the command), or a FIS on
#: observer states, load-cell forces and accelerations with outputs that may switch (FISObserverController)
KIND_ACCEL, KIND_SOURCED = 0, 1

#: the loop table's arrays (TickTables): the guard's state, the row's columns, the Python side's inputs, the
#: command frames' layout and payloads (the writer's ``CommandTables``: the kernel encodes what the writer sends),
#: the dampers whose load cell is on the bus (1/0) and their oldest age this tick, and the reader's receive ring
(L_OUT, L_HOLD, L_VMAX, L_STATE, L_PARAMS, L_OFFSETS, L_CMD, L_SHADOW, L_FIRING, L_CMD_LAYOUT, L_CMD_SCALE, L_CMD_CRC,
 L_PAYLOAD, L_LOAD_CELLS, L_FORCE_AGE, L_RX_RECORDS, L_RX_CTR) = range(17)
#: tick_kernel's result: the command frames encoded into the writer's payloads, refused (a value outside
#: 0..v_max: nothing encoded), or not asked for (a writer without CommandTables encodes in its own write)
ENCODED, ENCODE_REFUSED, NOT_ENCODED = 1, -1, 0
#: tick_kernel's result when it read (read=True) the plant's done or aborted: the run ends before this tick (the
#: frames are applied, nothing else done)
PLANT_ENDED = 2
#: ring columns the kernel fills (the starts of record_schema's fields), in L_OFFSETS, then the firing width
ROW_FIELDS = ("tick", "time_s", "lateness_us", "accel_mps2", "age_ticks", "fresh", "cmd_raw_V", "cmd_V",
              "shadow_cmd_V", "faults", "safe", "overrun", "rejected_total", "controller_swaps",
              "truth_ground_accel_mps2", "truth_disp_m", "truth_drift_m", "truth_force_N", "force_N", "firing")
(O_TICK, O_TIME, O_LATENESS, O_ACCEL, O_AGE, O_FRESH, O_CMD_RAW, O_CMD, O_SHADOW, O_FAULTS, O_SAFE, O_OVERRUN,
 O_REJECTED, O_SWAPS, O_GROUND, O_DISP, O_DRIFT, O_FORCE, O_MEASURED_FORCE, O_FIRING,
 O_N_RULES) = range(len(ROW_FIELDS) + 1)


#: ring columns a ring may lack (a ring built before the load cells were on the bus has no force_N)
OPTIONAL_FIELDS = ("firing", "force_N")


def record_schema(n_floors: int, n_dampers: int, n_rules: int) -> dict[str, int]:
    """Fields of one tick record and their widths (fixed at deploy time; the ring is built from it)."""
    schema = {
        "tick": 1, "time_s": 1, "lateness_us": 1, "tick_us": 1, "eval_us": 1,
        "accel_mps2": n_floors, "age_ticks": 1, "fresh": 1,
        "cmd_raw_V": n_dampers, "cmd_V": n_dampers, "shadow_cmd_V": n_dampers,
        "faults": 1, "safe": 1, "overrun": 1, "rejected_total": 1, "controller_swaps": 1,
        "truth_ground_accel_mps2": 1, "truth_disp_m": n_floors, "truth_drift_m": n_floors,
        "truth_force_N": n_dampers,
        "force_N": n_dampers,  # measured: the load cells' last valid frame (NaN: none yet, or no load cell)
    }
    if n_rules:
        schema["firing"] = n_rules
    return schema


class FISTables:
    """A compiled FIS's arrays in one ArrayTable (its work buffers are the controller's own: its ``output`` and
    ``firing`` see every tick; a constant table that is not C-contiguous is viewed through a contiguous copy,
    kept here), then SOURCED_SPEC's: a sourced FIS's (``sourced``), else stand-ins. Built once per controller
    (``TickTables.program``)."""

    def __init__(self, compiled: CompiledFIS, sourced: dict[str, np.ndarray] | None = None,
                 observes: bool = False) -> None:
        arrays = []
        for name, dtype, ndim in FIS_SPEC:
            a = getattr(compiled, name)
            if not name.startswith("_") and not a.flags.c_contiguous:
                a = np.ascontiguousarray(a)
            if name in _CURVES and compiled.ops[0] == OP_SUGENO and a.dtype != dtype:
                a = np.zeros(a.shape, dtype=dtype)  # never read by a Sugeno FIS: a stand-in of the kernel's type
            arrays.append(_checked(f"compiled FIS array {name}", a, dtype, ndim))
        self.kind = KIND_ACCEL if sourced is None else KIND_SOURCED
        extra = _stand_ins() if sourced is None else dict(sourced)
        extra["kind"] = np.array([self.kind, int(observes)], dtype=np.int64)
        for name, dtype, ndim in SOURCED_SPEC:
            arrays.append(_checked(f"sourced FIS array {name}", extra[name], dtype, ndim))
        self.compiled = compiled
        self.arrays = ArrayTable(arrays, [name for name, _, _ in FIS_SPEC + SOURCED_SPEC])
        self.table = self.arrays.table


#: a Mamdani FIS's output curves and their work buffers: float32 for a centroid FIS (the types the kernel reads);
#: another defuzzifier keeps them float64 and runs through its evaluate; a Sugeno FIS never reads them
_CURVES = ("out_mu", "_agg", "_cast")
#: CompiledFIS.ops[0], the FIS's type (0: Mamdani)
OP_SUGENO = 1


def runs_in_tick(compiled: CompiledFIS) -> bool:
    """The tick kernel can evaluate this FIS (its curves have the types the kernel was compiled for)."""
    return compiled.ops[0] == OP_SUGENO or all(getattr(compiled, name).dtype == np.float32 for name in _CURVES)


def _checked(what: str, a: np.ndarray, dtype: type, ndim: int) -> np.ndarray:
    if a.dtype != dtype or a.ndim != ndim:
        raise UsageError(f"{what}: {a.dtype} with {a.ndim} dimensions, the tick kernel reads {np.dtype(dtype)} with "
                         f"{ndim}: update runtime.fused_tick's FIS_SPEC / SOURCED_SPEC")
    return a


def _stand_ins() -> dict[str, np.ndarray]:
    """SOURCED_SPEC's arrays for a FIS on the accelerations (never read: its kind is KIND_ACCEL)."""
    return {name: np.zeros((1,) * ndim, dtype=dtype) for name, dtype, ndim in SOURCED_SPEC}


class TickTables:
    """What one loop's ticks share: the guard's arrays, the ring's columns, the inputs the Python side fills
    (a Python controller's command, the shadow's, a firing vector), and each FIS controller's table."""

    def __init__(self, guard: SafetyGuard, offsets: dict[str, tuple[int, int]], n_floors: int,
                 commands: CommandTables | None = None, load_cells: Sequence[int] = ()) -> None:
        """load_cells: the dampers whose load cell is on the bus (the reader's ``force_rows``): a tick whose
        controller senses the forces raises the force-stale fault on their age (``force_age``)."""
        missing = [name for name in ROW_FIELDS if name not in OPTIONAL_FIELDS and name not in offsets]
        if missing:
            raise UsageError(f"tick ring: no column for {', '.join(missing)}; build it from record_schema")
        n_dampers = len(guard.out)
        self.n_floors, self.n_dampers = n_floors, n_dampers
        self.load_cells = np.zeros(n_dampers, dtype=np.int64)
        self.load_cells[list(load_cells)] = 1
        #: the oldest load cell's age at the last tick that sensed the forces (0 without a load cell)
        self.force_age = np.zeros(1, dtype=np.int64)
        self.n_rules = offsets["firing"][1] - offsets["firing"][0] if "firing" in offsets else 0
        self.offsets = np.array([*(offsets[name][0] if name in offsets else -1 for name in ROW_FIELDS), self.n_rules],
                                dtype=np.int64)
        self.cmd = np.zeros(n_dampers)
        self.shadow = np.full(n_dampers, np.nan)
        self.firing = np.full(max(1, self.n_rules), np.nan)
        #: the kernel encodes the command frames (into commands.payload) when the writer gave its tables
        self.encodes = False
        if commands is not None and commands.layout.shape[0] == n_dampers:
            self.encodes = True
            frames = (commands.layout, commands.scale, commands.crc, commands.payload)
        else:  # never read: the writer encodes in its write
            frames = (np.zeros((n_dampers, 4), dtype=np.int64), np.zeros((n_dampers, 2)), np.zeros(256, dtype=np.uint8),
                      np.zeros((n_dampers, 8), dtype=np.uint8))
        self._arrays = [guard.out, guard.hold, guard.vmax_V, guard.state, guard.params, self.offsets, self.cmd,
                        self.shadow, self.firing, *frames, self.load_cells, self.force_age]
        #: the reader's receive ring (a RecordRing) the kernel reads with read=True (set_receive_ring)
        self.rx_ring: ReceiveRing | None = None
        self._build_table((np.zeros(RECORD_SIZE, dtype=np.uint8), np.zeros(3, dtype=np.int64)))
        self.no_fis = np.zeros(1, dtype=np.int64)  # fis_on False: never read
        # id(controller) -> (controller, its FISTables or None); the entry keeps both alive
        self._programs: dict[int, tuple[object, FISTables | None]] = {}

    def set_receive_ring(self, ring: ReceiveRing) -> None:
        """The reader's RecordRing (its ``array`` and ``ctr``), read by the kernel when asked (read=True); set again
        when the reader's ring changes (a reopened bus)."""
        self._build_table((ring.array, ring.ctr))
        self.rx_ring = ring

    def _build_table(self, rx: tuple[np.ndarray, np.ndarray]) -> None:
        self.arrays = ArrayTable([*self._arrays, *rx],
                                 ["guard.out", "guard.hold", "guard.vmax_V", "guard.state", "guard.params", "offsets",
                                  "cmd", "shadow", "firing", "commands.layout", "commands.scale", "commands.crc",
                                  "commands.payload", "load_cells", "force_age", "rx.records", "rx.ctr"])
        self.table = self.arrays.table

    def program(self, controller: Controller) -> np.ndarray | None:
        """The FIS table of controller when the kernel evaluates it (a one-FIS compiled FIS with the rig's
        outputs: a FISController on the rig's floors, or a FISObserverController on the rig's system whose tick
        steps are its class's own), else None (the loop calls its ``evaluate``)."""
        entry = self._programs.get(id(controller))
        if entry is None or entry[0] is not controller:
            entry = (controller, self._build(controller))
            self._programs[id(controller)] = entry
        return None if entry[1] is None else entry[1].table

    def _build(self, controller: Controller) -> FISTables | None:
        compiled = getattr(controller, "compiled", None)
        if not isinstance(compiled, CompiledFIS) or compiled.n_population != 1 \
                or compiled.n_outputs != self.n_dampers or not runs_in_tick(compiled):
            return None
        if type(controller).evaluate is _FIS_EVALUATE:
            return FISTables(compiled) if compiled.n_inputs == self.n_floors else None
        if isinstance(controller, FISObserverController) and _runs_as_written(type(controller)) \
                and controller.system.n_floors == self.n_floors and controller.system.n_dampers == self.n_dampers:
            return FISTables(compiled, controller.tick_arrays(), controller.observer is not None)
        return None


#: a subclass that overrides evaluate is run through its evaluate, not the compiled FIS it holds
_FIS_EVALUATE = FISController.evaluate
#: nor one of FISObserverController's that overrides a step of its tick
_SOURCED_STEPS = ("evaluate", "evaluate_features", "sense_force")


def _runs_as_written(cls: type) -> bool:
    """cls computes its tick as FISObserverController does (what the kernel computes in its place)."""
    return all(getattr(cls, name) is getattr(FISObserverController, name) for name in _SOURCED_STEPS)


@nb.njit(cache=True)
def tick_kernel(tick: int, sensors: np.ndarray, loop: np.ndarray, fis: np.ndarray, fis_on: bool, has_cmd: bool,
                has_shadow: bool, have_sensors: bool, senses_force: bool, faults_in: int, stale_ticks: int,
                row_buf: np.ndarray, row_i: int, lateness_us: float, overrun: bool, swaps: int, dt_s: float,
                encode: bool, read: bool) -> int:
    """The read (read: the frames waiting in the reader's ring, ``read_records``), staleness, the FIS (fis_on: on
    the accelerations, or a sourced FIS's tick, by the kind in its table) or the command the Python side put in the
    loop table (has_cmd), the load cells' age (senses_force: the controller reads the forces; into the loop
    table's ``force_age``, F_STALE_FORCE past stale_ticks), the guard, the command frames (encode: the
    writer's payloads, mode safe while the guard is safe) and the ring row (row_i >= 0); returns ENCODED,
    ENCODE_REFUSED, NOT_ENCODED, or PLANT_ENDED (read: the plant said done or aborted; nothing after the read
    done). have_sensors False: the read failed this tick."""
    if read:
        read_records(u8_1(loop, L_RX_RECORDS), i64_1(loop, L_RX_CTR), tick, sensors)
        state = i64_1(sensors, T_INTS)[PLANT_STATE]
        if state == PLANT_DONE or state == PLANT_ABORTED:
            return PLANT_ENDED
    accel, last_tick, fresh = f64_1(sensors, T_ACCEL), i64_1(sensors, T_LAST_TICK), u8_1(sensors, T_FRESH)
    n_floors = accel.shape[0]
    faults = faults_in
    age = 0
    complete = True
    if have_sensors:
        for i in range(n_floors):
            a = tick - last_tick[i]
            if a >= NEVER:
                a = NEVER
            if a > age:
                age = a
            if fresh[i] == 0:
                complete = False
        if age > stale_ticks:
            faults |= F_STALE
        if senses_force:
            force_age = _load_cell_age(tick, i64_1(sensors, T_FORCE_LAST_TICK), i64_1(loop, L_LOAD_CELLS))
            i64_1(loop, L_FORCE_AGE)[0] = force_age
            if force_age > stale_ticks:
                faults |= F_STALE_FORCE
    else:
        faults |= F_STALE | F_BUS
    cmd, firing = f64_1(loop, L_CMD), f64_1(loop, L_FIRING)
    fis_firing = firing
    if fis_on:
        x1, y1 = f64_2(fis, F_X1), f64_2(fis, F_Y1)
        fis_firing = f64_2(fis, F_FIRING1)[0]
        if have_sensors:
            kind = i64_1(fis, S_KIND)
            sourced = kind[0] == KIND_SOURCED
            if sourced:  # the loop's sense_force + evaluate of a FISObserverController
                _sourced_inputs(accel, f64_1(sensors, T_FORCE), kind[1] != 0, fis, x1)
            else:
                for i in range(n_floors):
                    x1[0, i] = accel[i]
            _evaluate_fis(x1, fis)
            if sourced:
                out_c = f64_1(fis, S_OUT)
                switch_outputs(y1[0], f64_2(fis, S_SWITCHES), out_c)
                for d in range(cmd.shape[0]):
                    cmd[d] = out_c[d]
            else:
                for d in range(cmd.shape[0]):
                    cmd[d] = y1[0, d]
            has_cmd = True
    out = f64_1(loop, L_OUT)
    state = i64_1(loop, L_STATE)
    faults = guard_step(cmd, has_cmd, faults, out, f64_1(loop, L_HOLD), f64_1(loop, L_VMAX), state,
                        f64_1(loop, L_PARAMS))
    encoded = NOT_ENCODED
    if encode:
        encoded = ENCODED if encode_commands(out, tick, MODE_SAFE if state[G_SAFE] else MODE_NORMAL,
                                             i64_2(loop, L_CMD_LAYOUT), f64_2(loop, L_CMD_SCALE),
                                             u8_1(loop, L_CMD_CRC), u8_2(loop, L_PAYLOAD)) else ENCODE_REFUSED
    if row_i >= 0:
        _write_row(row_buf[row_i], i64_1(loop, L_OFFSETS), tick, tick * dt_s, lateness_us, have_sensors, accel, age,
                   complete, has_cmd, cmd, out, has_shadow, f64_1(loop, L_SHADOW), faults, state[0], overrun,
                   swaps, sensors, fis_firing)
    return encoded


@nb.njit(inline="always")
def _evaluate_fis(x1: np.ndarray, f: np.ndarray) -> None:
    """evaluate_kernel on one row, the FIS's arrays by name from its table."""
    evaluate_kernel(x1, False, i64_1(f, F_OPS), f64_3(f, F_IN_RANGE), f64_2(f, F_OUT_MID), i64_3(f, F_MF_TYPE),
                    f64_4(f, F_MF_PARAMS), i64_3(f, F_RULES), f64_2(f, F_RULE_W), i64_3(f, F_RULE_MU),
                    f32_4(f, F_OUT_MU), f64_5(f, F_BLOCKS), f64_4(f, F_GRID), f64_4(f, F_SUGENO),
                    f32_4(f, F_RULE_CURVE), f32_5(f, F_RULE_BOUNDS), f64_5(f, F_RULE_MOM), f64_2(f, F_Y1),
                    f64_2(f, F_FIRING1), f64_2(f, F_MU), f64_2(f, F_XS), f64_2(f, F_FIRE), f32_2(f, F_AGG),
                    f32_2(f, F_CAST), f64_3(f, F_ACT), i64_3(f, F_ORDER))


@nb.njit(inline="always")
def _load_cell_age(tick: int, last_tick: np.ndarray, load_cells: np.ndarray) -> int:
    """The oldest load cell's age in ticks (NEVER at most; 0 without a load cell)."""
    age = 0
    for d in range(load_cells.shape[0]):
        if load_cells[d] != 0 and tick - last_tick[d] > age:
            age = tick - last_tick[d]
    return NEVER if age >= NEVER else age


@nb.njit(inline="always")
def _sourced_inputs(accel: np.ndarray, force: np.ndarray, observes: bool, f: np.ndarray, x1: np.ndarray) -> None:
    """FISObserverController's sense_force and the start of its evaluate: z = [accel; x_hat; force] (the observer
    stepped first), its inputs S @ z into the FIS's input row x1."""
    z = f64_1(f, S_Z)
    n, nd = accel.shape[0], force.shape[0]
    for i in range(n):
        z[i] = accel[i]
    for d in range(nd):
        z[3 * n + d] = force[d]
    if observes:
        x_hat = f64_1(f, S_X_HAT)
        observe_step(f64_2(f, S_CA), f64_2(f, S_DA), f64_2(f, S_GAIN), f64_2(f, S_AD), f64_2(f, S_BF), accel, force,
                     f64_1(f, S_PRED), x_hat, f64_1(f, S_INNOVATION))
        for r in range(2 * n):
            z[n + r] = x_hat[r]
    features = f64_1(f, S_FEATURES)
    select_inputs(f64_2(f, S_SELECT), z, features)
    for i in range(features.shape[0]):
        x1[0, i] = features[i]


@nb.njit(inline="always")
def _write_row(row: np.ndarray, o: np.ndarray, tick: int, time_s: float, lateness_us: float, have_sensors: bool,
               accel: np.ndarray, age: int, complete: bool, has_cmd: bool, cmd: np.ndarray, out: np.ndarray,
               has_shadow: bool, shadow: np.ndarray, faults: int, safe: int, overrun: bool, swaps: int,
               sensors: np.ndarray, firing: np.ndarray) -> None:
    """record_schema's row (tick_us and eval_us are the caller's, measured after this call)."""
    n_floors, n_dampers = accel.shape[0], out.shape[0]
    row[o[O_TICK]] = tick
    row[o[O_TIME]] = time_s
    row[o[O_LATENESS]] = lateness_us
    for i in range(n_floors):
        row[o[O_ACCEL] + i] = accel[i] if have_sensors else np.nan
    row[o[O_AGE]] = age if have_sensors else np.nan
    row[o[O_FRESH]] = 1.0 if have_sensors and complete else 0.0
    for d in range(n_dampers):
        row[o[O_CMD_RAW] + d] = cmd[d] if has_cmd else np.nan
        row[o[O_CMD] + d] = out[d]
        row[o[O_SHADOW] + d] = shadow[d] if has_shadow else np.nan
    row[o[O_FAULTS]] = faults
    row[o[O_SAFE]] = safe
    row[o[O_OVERRUN]] = 1.0 if overrun else 0.0
    row[o[O_REJECTED]] = i64_1(sensors, T_REJECTED).sum()  # the reader's, all reasons, after this tick's read
    row[o[O_SWAPS]] = swaps
    ints, scalars = i64_1(sensors, T_INTS), f64_1(sensors, T_SCALARS)
    if not have_sensors or ints[TRUTH_VERSION] == 0:
        row[o[O_GROUND]] = np.nan
        for i in range(n_floors):
            row[o[O_DISP] + i] = np.nan
            row[o[O_DRIFT] + i] = np.nan
        for d in range(n_dampers):
            row[o[O_FORCE] + d] = np.nan
    else:
        drift, force = f64_1(sensors, T_TRUTH_DRIFT), f64_1(sensors, T_TRUTH_FORCE)
        row[o[O_GROUND]] = scalars[TRUTH_GROUND]
        disp = 0.0
        for i in range(n_floors):
            disp += drift[i]  # displacement = cumulative drift
            row[o[O_DISP] + i] = disp
            row[o[O_DRIFT] + i] = drift[i]
        for d in range(n_dampers):
            row[o[O_FORCE] + d] = force[d]
    if o[O_MEASURED_FORCE] >= 0:
        measured, measured_tick = f64_1(sensors, T_FORCE), i64_1(sensors, T_FORCE_LAST_TICK)
        for d in range(n_dampers):
            ok = have_sensors and tick - measured_tick[d] < NEVER
            row[o[O_MEASURED_FORCE] + d] = measured[d] if ok else np.nan
    if o[O_FIRING] >= 0:  # the ring's firing columns: the controller's firing if it has as many rules, else NaN
        same = firing.shape[0] == o[O_N_RULES]
        for r in range(o[O_N_RULES]):
            row[o[O_FIRING] + r] = firing[r] if same else np.nan


#: tick_kernel inlines the guard's step, the array viewers, the reader's table and ring layouts, the FIS kernel and
#: a sourced FIS's steps (the observer, the inputs' gather, the switches)
KERNEL_SOURCES = (sys.modules[__name__], guard_module, array_table, frame_kernel, record_ring, fis_compiled,
                  observer_module, fis_observer_module, switch_module)
tie_cache_to_sources((tick_kernel,), KERNEL_SOURCES)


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
    from runtime.controller_slot import ControllerSlot
    from runtime.guard import guard_config
    from runtime.ring import TickRing

    rig = load_rig(rig_path or Path(CONFIG_DIR) / "rig.toml")
    bus = open_bus("virtual:compile-kernels", rig)
    try:
        controller = FISController.from_file(Path(CONFIG_DIR) / "controllers" / "miso_starter.fis.json", 1)
        ring = TickRing(record_schema(rig.n_floors, rig.n_dampers, len(controller.firing)), capacity=4)
        reader = SensorReader(bus, RigCodec(rig), rig)
        CommandWriter(bus, RigCodec(rig), rig)
        warm(reader.tables.table, SafetyGuard(guard_config(rig)), ring, rig.n_floors, ControllerSlot(controller))
    finally:
        bus.shutdown()


def warm(sensors: np.ndarray, guard: SafetyGuard, ring: TickRing, n_floors: int, slot: ControllerSlot,
         commands: CommandTables | None = None, load_cells: Sequence[int] = ()) -> TickTables:
    """The loop's TickTables, with the kernel compiled (or loaded) for its argument types on copies of the state:
    nothing the run sees changes (the scratch tables encode into payloads of their own). load_cells: the dampers
    whose load cell is on the bus (TickTables)."""
    scratch = TickTables(SafetyGuard(guard.cfg), ring.offsets, n_floors)
    tick_kernel(0, sensors, scratch.table, scratch.no_fis, False, False, False, True, True, 0, 1,
                np.full((1, ring.width), np.nan), -1, 0.0, False, 0, 0.001, scratch.encodes, False)
    tables = TickTables(guard, ring.offsets, n_floors, commands, load_cells)
    tables.program(slot.active.controller)
    return tables
