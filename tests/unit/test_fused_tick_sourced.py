"""A FIS on observer states and load-cell forces with switching outputs, run inside the loop's compiled tick.

``runtime.fused_tick.tick_kernel`` runs a ``control.fis_observer.FISObserverController``'s whole tick (the
observer's step, S @ [accel; x_hat; force], the FIS, the switches, the load cells' staleness) on the controller's
own arrays. Two checks against the controller's Python ``sense_force`` + ``evaluate`` (numpy products, the
engine's ``evaluate``, ``apply_switches``):

* the kernel alone, one tick after another, on random accelerations and forces, for every sourced FIS in
  configs/controllers and one without an observer: outputs, firing, estimate and inputs to rounding, and the
  controller's own view of its state afterwards (``reset`` included);
* the whole loop against the pure-Python oracle tick (tests/unit/oracle_tick.py: its own decode, guard, force
  staleness, row and encoding; the controller through its Python path) on test_fused_tick's corrupted traffic:
  a swap from the accelerometer-only FIS to the sourced one and back, a shadow, a silent load cell (force-stale
  fault, counted once per streak), faults and a rollback, on the MISO and the MIMO rig, several seeds.
"""

from __future__ import annotations

import copy

import numpy as np
import pytest
from test_fused_tick import STARTER, Flaky, _mimo_fis, _run, _traffic

import fis as fis_files
from control.fis_observer import FISObserverController
from control.registry import build_controller
from drivers.codec import RigCodec
from drivers.rig_config import CONFIG_DIR, load_rig
from fis.controller import FISController
from runtime.fused_tick import TickTables, record_schema, tick_kernel
from runtime.guard import F_STALE, F_STALE_FORCE, SafetyGuard, guard_config
from runtime.ring import TickRing
from sim_plant.plant import load_system

CONTROLLERS = CONFIG_DIR / "controllers"
SOURCED = {"miso": ("miso_designed", "miso_lyapunov", "miso_observer_switch", "miso_clipped_optimal"),
           "mimo": ("mimo_lyapunov", "mimo_clipped_optimal")}
#: what the kernel's loops and numpy's BLAS products may differ by (the observer's sums, summed in another order)
RTOL, ATOL = 1e-9, 1e-12


def _sourced(system_name: str, name: str) -> FISObserverController:
    controller = build_controller(str(CONTROLLERS / f"{name}.fis.json"), load_system(system_name))
    assert isinstance(controller, FISObserverController), name
    return controller


def _without_observer(system_name: str) -> FISObserverController:
    """miso_observer_switch on accel:1 and force:A: no drift source, so no observer (x_hat stays 0)."""
    model = fis_files.load(CONTROLLERS / "miso_observer_switch.fis.json")
    model.inputs[0].source = "accel:1"
    model.inputs[0].range = [-5.0, 5.0]
    controller = FISObserverController(model, load_system(system_name))
    assert controller.observer is None
    return controller


class _Bench:
    """A TickTables on a scratch sensor table: the kernel's FIS stage and guard, one tick per call."""

    def __init__(self, rig_file: str) -> None:
        from drivers.frame_kernel import SensorTables

        self.rig = rig = load_rig(CONFIG_DIR / rig_file)
        self.sensors = SensorTables(RigCodec(rig), rig.n_floors, rig.n_dampers, rig.max_counter_gap)
        self.guard = SafetyGuard(guard_config(rig))
        ring = TickRing(record_schema(rig.n_floors, rig.n_dampers, 0), capacity=2)
        self.tables = TickTables(self.guard, ring.offsets, rig.n_floors, load_cells=range(rig.n_dampers))
        self.row = np.zeros((1, ring.width))

    def tick(self, tick: int, program: np.ndarray, stale_ticks: int = 10, fresh: bool = True,
             senses_force: bool = True) -> tuple[np.ndarray, int]:
        """The kernel's command and the guard's faults for this tick's sensors (fresh: the load cells' too;
        senses_force: the controller reads the forces, as the loop tells the kernel)."""
        self.sensors.last_tick[:] = tick
        if fresh:
            self.sensors.force_last_tick[:] = tick
        tick_kernel(tick, self.sensors.table, self.tables.table, program, True, False, False, True, senses_force, 0,
                    stale_ticks, self.row, -1, 0.0, False, 0, 0.001, False, False)
        return self.tables.cmd.copy(), int(self.guard.faults)


def _sequence(rng: np.random.Generator, n: int, n_floors: int, n_dampers: int) -> tuple[np.ndarray, np.ndarray]:
    """Accelerations and forces like an earthquake's: a few m/s^2 and tens of kN, smooth enough for the observer
    to follow (a random walk), so that the switches go both ways."""
    accel = np.cumsum(rng.normal(0, 0.3, (n, n_floors)), axis=0)
    force = np.cumsum(rng.normal(0, 800.0, (n, n_dampers)), axis=0)
    return accel, force


CASES = [("rig.toml", "miso", name) for name in SOURCED["miso"]] + \
        [("rig_mimo.toml", "mimo", name) for name in SOURCED["mimo"]] + [("rig.toml", "miso", "no observer")]


@pytest.mark.parametrize(("rig_file", "system_name", "name"), CASES)
def test_the_kernel_steps_a_sourced_fis_as_its_python_evaluate(rig_file: str, system_name: str, name: str) -> None:
    compiled_one = _without_observer(system_name) if name == "no observer" else _sourced(system_name, name)
    python_one = copy.deepcopy(compiled_one)  # the same controller, stepped in Python
    bench = _Bench(rig_file)
    program = bench.tables.program(compiled_one)
    assert program is not None
    rng = np.random.default_rng(len(name))
    accel, force = _sequence(rng, 400, bench.rig.n_floors, bench.rig.n_dampers)
    levels = set()
    for k in range(len(accel)):
        bench.sensors.accel[:], bench.sensors.force[:] = accel[k], force[k]
        got, faults = bench.tick(k, program)
        python_one.sense_force(force[k].copy())
        want = python_one.evaluate(accel[k].copy())
        np.testing.assert_allclose(got, want, rtol=RTOL, atol=ATOL, err_msg=f"tick {k}")
        np.testing.assert_allclose(compiled_one.firing, python_one.firing, rtol=RTOL, atol=ATOL)
        assert faults & (F_STALE | F_STALE_FORCE) == 0
        levels.update(np.round(want, 9).tolist())
    # the controller's own state is what the kernel left in it: inputs, [accel; x_hat; force], estimate, output
    np.testing.assert_allclose(compiled_one.features, python_one.features, rtol=RTOL, atol=ATOL)
    np.testing.assert_allclose(compiled_one._z, python_one._z, rtol=RTOL, atol=ATOL)
    np.testing.assert_array_equal(compiled_one._out, got)
    if compiled_one.observer is not None:
        np.testing.assert_allclose(compiled_one.observer.x_hat, python_one.observer.x_hat, rtol=RTOL, atol=ATOL)
        assert np.abs(compiled_one.observer.x_hat).max() > 0
    if compiled_one._switches:  # both sides of every threshold were crossed
        assert len(levels) >= 2, levels
    # reset() zeroes the arrays the kernel steps: the next tick is a first tick again
    compiled_one.reset()
    python_one.reset()
    bench.sensors.accel[:], bench.sensors.force[:] = accel[0], force[0]
    got, _ = bench.tick(len(accel), program)
    python_one.sense_force(force[0].copy())
    np.testing.assert_allclose(got, python_one.evaluate(accel[0].copy()), rtol=RTOL, atol=ATOL)


def test_a_stale_load_cell_is_a_fault_of_a_controller_that_senses_the_forces_only() -> None:
    bench = _Bench("rig.toml")
    sourced, plain = _sourced("miso", "miso_designed"), FISController.from_file(STARTER, 1)
    assert sourced.sense_force is not None and getattr(plain, "sense_force", None) is None  # what the loop asks
    sourced_program, plain_program = bench.tables.program(sourced), bench.tables.program(plain)
    assert sourced_program is not None and plain_program is not None
    bench.sensors.force_last_tick[:] = 100
    for tick, stale in ((105, False), (110, False), (111, True)):  # stale_ticks = 10: older than 10 ticks
        faults = bench.tick(tick, sourced_program, fresh=False)[1]
        assert bool(faults & F_STALE_FORCE) is stale and not faults & F_STALE, tick  # the accelerometers are fresh
        assert bench.tables.force_age[0] == tick - 100  # the age the loop counts the stale ticks by
        assert bench.tick(tick, plain_program, fresh=False, senses_force=False)[1] & F_STALE_FORCE == 0
    # without a load cell on the bus the age is 0: never stale
    no_cells = TickTables(bench.guard, TickRing(record_schema(3, 1, 0), 2).offsets, 3)
    tick_kernel(111, bench.sensors.table, no_cells.table, no_cells.program(sourced), True, False, False, True, True,
                0, 10, bench.row, -1, 0.0, False, 0, 0.001, False, False)
    assert bench.guard.faults & F_STALE_FORCE == 0 and no_cells.force_age[0] == 0


def test_a_subclass_or_another_rig_keeps_the_python_path() -> None:
    tables = _Bench("rig.toml").tables

    class Tweaked(FISObserverController):
        def evaluate(self, accel_mps2: np.ndarray) -> np.ndarray:
            return super().evaluate(accel_mps2) * 0.5

    class Sensing(FISObserverController):
        def sense_force(self, force_N: np.ndarray) -> None:
            super().sense_force(force_N * 2)

    model = fis_files.load(CONTROLLERS / "miso_designed.fis.json")
    system = load_system("miso")
    assert tables.program(FISObserverController(model, system)) is not None
    assert tables.program(Tweaked(model, system)) is None and tables.program(Sensing(model, system)) is None
    assert tables.program(_sourced("mimo", "mimo_lyapunov")) is None  # two dampers on a one-damper rig
    bisector = fis_files.load(STARTER)
    bisector.defuzz_method = "bisector"  # its curves stay float64: not the types the tick kernel reads
    assert tables.program(FISController(bisector, 1)) is None
    assert tables.program(FISController(fis_files.load(STARTER), 1)) is not None


#: the accelerometer-only FIS first, the sourced one ("second") from tick 300 (a shadow of the first over
#: 1200..1300, its load cell A silent over 1500..1540: force-stale), back to the first at 1800, the Python
#: controller at 2000, a rollback to the first at 2300 and the sourced one again at 2450
SCHEDULE_SOURCED = {300: ("swap", "second", "sourced"), 1200: ("shadow", "first", "shadow"),
                    1300: ("clear_shadow", "", ""), 1800: ("swap", "first", "first-again"),
                    2000: ("swap", "flaky", "flaky"), 2300: ("rollback", "", ""),
                    2450: ("swap", "second", "sourced-again")}


def _controllers(rig_file: str) -> tuple:
    if rig_file == "rig.toml":
        return FISController.from_file(STARTER, 1), _sourced("miso", "miso_designed"), Flaky(1)
    return FISController(_mimo_fis(fis_files.load(STARTER)), 2), _sourced("mimo", "mimo_lyapunov"), Flaky(2)


def _same(a: np.ndarray, b: np.ndarray, rtol: float = 0.0, atol: float = 0.0) -> np.ndarray:
    return (np.abs(a - b) <= atol + rtol * np.abs(b)) | (np.isnan(a) & np.isnan(b))


@pytest.mark.parametrize(("rig_file", "seed"), [("rig.toml", 20261218), ("rig.toml", 5), ("rig.toml", 77),
                                                ("rig_mimo.toml", 20261218), ("rig_mimo.toml", 31)])
def test_the_loop_runs_the_sourced_fis_as_the_oracle_tick_for_tick(rig_file: str, seed: int) -> None:
    rig = load_rig(CONFIG_DIR / rig_file)
    controllers = _controllers(rig_file)
    sourced = controllers[1]
    traffic = _traffic(RigCodec(rig), rig.n_dampers, seed)
    python_calls = []
    sourced.evaluate = lambda accel, _inner=sourced.evaluate: python_calls.append(1) or _inner(accel)
    got = _run(rig, traffic, controllers, oracle=False, schedule=SCHEDULE_SOURCED)
    del sourced.evaluate
    want = _run(rig, traffic, controllers, oracle=True, schedule=SCHEDULE_SOURCED)
    # the sourced FIS ran in the kernel: never through its Python evaluate in the loop
    assert python_calls == []
    assert got["ticks"] == want["ticks"]
    for name in want["rows"]:
        if name in ("tick_us", "eval_us"):
            continue
        a, b = got["rows"][name], want["rows"][name]
        tol = {"rtol": RTOL, "atol": ATOL} if name in ("cmd_raw_V", "cmd_V", "shadow_cmd_V", "firing") else {}
        same = _same(a, b, **tol)
        assert same.all(), (name, np.argwhere(~same)[:5].tolist(), a[~same][:5], b[~same][:5])
    for key in ("guard", "reader", "swaps", "writes"):
        assert got[key] == want[key], key
    assert [(t, k) for t, k, _ in got["events"]] == [(t, k) for t, k, _ in want["events"]]
    assert got["sent"] == want["sent"]
    # the run went through what it was built for: the sourced FIS commanded, its silent load cell was a fault
    ticks, cmd = got["rows"]["tick"][:, 0], got["rows"]["cmd_raw_V"]
    on = (ticks >= 400) & (ticks < 1500)
    assert np.isfinite(cmd[on]).all() and len(np.unique(np.round(cmd[on], 9))) >= 2
    # (a corrupted tick's frames may hold a good force frame, and after the lost deadline at ~2650 every sensor is
    # old: more streaks)
    stale = [t for t, k, _ in got["events"] if k == "force_stale"]
    assert 1 <= len(stale) <= 3 and got["counters"].force_stale_ticks == want["force_stale_ticks"] >= 10
    stale_at = stale[0]
    assert 1500 + rig.runtime.stale_ticks <= stale_at < 1540, stale_at  # the silence, after stale_ticks
    assert got["swaps"] == 5 and got["guard"]["entries_by_reason"]["stale_force"] >= 1  # its own reason

