"""Is this controller fit for this rig? Structure, units and ranges, worst-case timing, pre-flight.

The same checks run on the deploying machine (``quakeloop deploy``, before anything is sent) and on
the rig (deploy service, before the swap is requested), because the rig must not trust the laptop.
Every problem is collected and reported at once, each naming the field and the fix.
"""

from __future__ import annotations

import re
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from core.errors import ConfigError, DeployRejected
from fis.model import FIS
from runtime.controllers import Controller, Passive
from runtime.deploy.fisview import all_numbers_finite, build_controller, parse_fis, units

ACCEL_UNITS = {"m/s^2", "m/s2", "m s^-2", "mps2", "m/s/s"}
VOLT_UNITS = {"v", "volt", "volts"}
DEFAULT_SENSORS = (("a1", "m/s^2"), ("a2", "m/s^2"), ("a3", "m/s^2"))


@dataclass(frozen=True)
class RigFacts:
    """What a controller must fit: the rig's sensor channels, dampers, voltage limit and tick rate."""

    name: str
    sensors: tuple[tuple[str, str], ...] = DEFAULT_SENSORS
    dampers: tuple[str, ...] = ("A",)
    v_max_V: float = 1.2
    rate_hz: float = 1000.0
    budget_fraction: float = 0.2
    system: str = ""  # software-plant config for the pre-flight ("" = miso for 1 damper, mimo for 2)
    preflight_record: str = "el_centro"
    preflight_pga_gal: float = 100.0
    drift_limit_m: float = 0.03  # the frame's linear range (NCREE: 30 mm)
    load_cells: tuple[str, ...] = ()  # dampers whose measured force is on the bus (force:X sources need it)

    @property
    def budget_us(self) -> float:
        return self.budget_fraction * 1e6 / self.rate_hz

    @property
    def system_name(self) -> str:
        """A system config name or path for the pre-flight: the rig's own, else by damper count."""
        return self.system or ("mimo" if len(self.dampers) == 2 else "miso")

    def as_dict(self) -> dict:
        return {"rig": self.name, "sensors": [list(s) for s in self.sensors], "dampers": list(self.dampers),
                "v_max_V": self.v_max_V, "rate_hz": self.rate_hz}


def _get(obj: object, *names: str, default: object = None) -> Any:
    """The first of names in a rig (a RigConfig's attribute or a plain dict's key): whatever the config holds."""
    for n in names:
        if isinstance(obj, dict) and n in obj:
            return obj[n]
        if not isinstance(obj, dict) and hasattr(obj, n):
            return getattr(obj, n)
    return default


def _item_name(item: object) -> str:
    return item if isinstance(item, str) else str(_get(item, "name", default=""))


def _sensors(rig: object, deploy: dict) -> tuple[tuple[str, str], ...]:
    raw = deploy.get("sensors") or _get(rig, "sensors", "sensor_channels")
    if raw:
        return tuple((_item_name(x), "m/s^2" if isinstance(x, str) else str(_get(x, "unit", default="m/s^2")))
                     for x in raw)
    floors = _get(rig, "floors")  # drivers.rig_config: one accelerometer node per floor, m/s^2
    if floors:
        return tuple((f"a{int(_get(f, 'floor', default=i + 1))}", "m/s^2") for i, f in enumerate(floors))
    return DEFAULT_SENSORS


def _rig_v_max(rig: object, dampers_raw: list) -> float:
    value = _get(rig, "v_max_V", "v_max")
    if isinstance(value, list | tuple) and value:
        return float(min(value))
    if isinstance(value, int | float) and not isinstance(value, bool):
        return float(value)
    per_damper = [float(v) for d in dampers_raw if not isinstance(d, str)
                  for v in [_get(d, "v_max_V", "v_max", "cmd_max_V")] if v is not None]
    return min(per_damper or [1.2])


def _v_max(rig: object, deploy: dict, dampers_raw: list) -> float:
    """The lowest damper voltage limit: an output universe must fit every damper it may drive.

    ``[deploy] v_max_V`` may only tighten the rig's own limit (itself checked against the dampers' rating
    when the rig config loads): a deploy check looser than what the rig's guard and dampers allow would
    admit controllers the rig then clips.
    """
    limit = _rig_v_max(rig, dampers_raw)
    override = deploy.get("v_max_V")
    if override is None:
        return limit
    if isinstance(override, bool) or not isinstance(override, int | float) or not 0 < override <= limit + 1e-12:
        raise ConfigError(f"[deploy] v_max_V = {override!r}: may only lower the rig's limit of {limit:g} V "
                          f"(the dampers' rating); set it in 0 < v_max_V <= {limit:g} or remove it")
    return float(override)


def _system(rig: object, deploy: dict) -> str:
    if deploy.get("preflight_system"):
        return str(deploy["preflight_system"])
    path = getattr(rig, "system_path", None)
    if path is not None and Path(path).exists():
        return str(path)
    return str(_get(rig, "system", default="") or "")


def rig_facts(rig: object, deploy: dict) -> RigFacts:
    """RigFacts from drivers.rig_config's RigConfig (or a plain dict), overridden by [deploy] keys."""
    name = str(deploy.get("rig_name") or _get(rig, "name", default="") or "")
    if not name or not re.fullmatch(r"[A-Za-z0-9_-]+", name):
        raise ConfigError(f"rig name {name!r} must be letters, digits, '-' or '_' (it is part of the Zenoh key "
                          "quakeloop/rig/<name>/...); set `name` in the rig config or [deploy] rig_name")
    dampers_raw = list(deploy.get("dampers") or _get(rig, "dampers", "damper_names") or ["A"])
    rate = float(deploy.get("rate_hz") or _get(rig, "rate_hz", "tick_hz", default=None) or 1000.0)
    return RigFacts(name, _sensors(rig, deploy), tuple(_item_name(d) for d in dampers_raw),
                    _v_max(rig, deploy, dampers_raw), rate, float(deploy.get("tick_budget_fraction", 0.2)),
                    _system(rig, deploy), str(deploy.get("preflight_record", "el_centro")),
                    float(deploy.get("preflight_pga_gal", 100.0)), load_cells=_load_cells(rig, deploy))


def _load_cells(rig: object, deploy: dict) -> tuple[str, ...]:
    """The dampers with a load cell on the bus: drivers.rig_config's ``load_cells``, or [deploy] load_cells."""
    raw = deploy.get("load_cells")
    if raw is None:
        raw = _get(rig, "load_cells", default=()) or ()
    return tuple(_item_name(d) for d in raw)


# -- structure -------------------------------------------------------------------------------------

def _trailing_int(name: str) -> int | None:
    """The floor number in a channel or input name: a1, acc3, accel_floor2, accel_1_mps2 (the 2 of mps2
    and s^2 is a unit exponent, not a floor)."""
    numbers = re.findall(r"(?<![s^\d])(\d+)", name)
    return int(numbers[-1]) if numbers else None


def _check_inputs(fis: FIS, in_units: list[str], rig: RigFacts) -> list[str]:
    problems = []
    if fis.n_inputs != len(rig.sensors):
        problems.append(f"FIS has {fis.n_inputs} inputs but rig {rig.name!r} has {len(rig.sensors)} sensor "
                        f"channels {[s[0] for s in rig.sensors]}; the controller must take one input per channel")
    for i, (var, (ch, ch_unit)) in enumerate(zip(fis.inputs, rig.sensors, strict=False)):
        unit = in_units[i] if i < len(in_units) else ""
        if unit and unit.strip().lower() not in ACCEL_UNITS:
            problems.append(f"input {i + 1} {var.name!r} has unit {unit!r} but channel {ch!r} measures "
                            f"{ch_unit} (absolute floor acceleration)")
        floor, ch_floor = _trailing_int(var.name), _trailing_int(ch)
        if var.name != ch and floor is not None and ch_floor is not None and floor != ch_floor:
            problems.append(f"input {i + 1} {var.name!r} names floor {floor} but position {i + 1} is channel {ch!r}; "
                            "reorder the FIS inputs to the rig's channel order")
    return problems


def _check_outputs(fis: FIS, out_units: list[str], rig: RigFacts) -> list[str]:
    problems = []
    if fis.n_outputs != len(rig.dampers):
        problems.append(f"FIS has {fis.n_outputs} outputs but rig {rig.name!r} has {len(rig.dampers)} dampers "
                        f"{list(rig.dampers)}; the controller must give one voltage per damper")
    for o, var in enumerate(fis.outputs):
        unit = out_units[o] if o < len(out_units) else ""
        if unit and unit.strip().lower() not in VOLT_UNITS:
            problems.append(f"output {o + 1} {var.name!r} has unit {unit!r}; damper commands are in V")
        lo, hi = var.range
        if lo < 0 or hi > rig.v_max_V + 1e-9:
            problems.append(f"output {o + 1} {var.name!r}: universe [{lo:g}, {hi:g}] V leaves the damper's range "
                            f"0..{rig.v_max_V:g} V; rescale the output universe (max {rig.v_max_V:g} V)")
    return problems


def _check_sourced(fis: FIS, rig: RigFacts) -> list[str]:
    """What a FIS on observer states, forces or accelerations in another order needs from the rig.

    It runs as ``control.fis_observer.FISObserverController`` in the loop's compiled tick (the observer on the
    floor accelerations and the measured forces); a ``force:X`` input needs damper X's load cell on the bus.
    """
    problems = []
    for i, (var, src) in enumerate(zip(fis.inputs, fis.sources, strict=True)):
        kind, _, arg = src.partition(":")
        if kind == "force" and arg not in rig.load_cells:
            have = ", ".join(rig.load_cells) or "no damper"
            problems.append(f"input {i + 1} {var.name!r} reads {src} but rig {rig.name!r} has load cells on the bus "
                            f"for {have}; add damper {arg}'s force frame (force_can_id) or drop this input")
        elif kind == "accel" and int(arg) > len(rig.sensors):
            problems.append(f"input {i + 1} {var.name!r} reads {src} but rig {rig.name!r} has {len(rig.sensors)} "
                            "accelerometer channels")
    return problems


def validate_structure(doc: dict, rig: RigFacts) -> FIS:
    """The engine's validated model of doc, checked against rig; one DeployRejected lists every problem."""
    bad = all_numbers_finite(doc)
    if bad:
        raise DeployRejected(f"FIS has NaN/inf parameters at {', '.join(bad[:8])}{' ...' if len(bad) > 8 else ''}; "
                             "every centre, width and range must be a finite number")
    fis = parse_fis(doc)  # schema, MF types/params, rules referring to existing MFs (the engine's checks)
    inputs = _check_inputs(fis, units(doc, "inputs"), rig) if fis.is_accel_only else _check_sourced(fis, rig)
    problems = inputs + _check_outputs(fis, units(doc, "outputs"), rig)
    if problems:
        raise DeployRejected(f"controller {fis.name!r} does not fit rig {rig.name!r}: " + "; ".join(problems))
    return fis


# -- timing ----------------------------------------------------------------------------------------

def timing_inputs(fis: FIS, n_random: int = 2000, seed: int = 0) -> np.ndarray:
    """Random inputs inside the universe, every corner, the centre and values past the edges."""
    lo = np.array([v.range[0] for v in fis.inputs])
    hi = np.array([v.range[1] for v in fis.inputs])
    rng = np.random.default_rng(seed)
    n = len(lo)
    corners = np.array([[hi[i] if (k >> i) & 1 else lo[i] for i in range(n)] for k in range(2 ** n)])
    span = hi - lo
    extra = np.stack([(lo + hi) / 2, lo - span, hi + span, np.zeros(n)])
    return np.vstack([rng.uniform(lo, hi, size=(n_random, n)), corners, extra])


def timing_accels(n_floors: int, n_random: int = 2000, seed: int = 0) -> np.ndarray:
    """Floor accelerations for a controller that reads them through an observer: up to 2 g, zero, and past it."""
    rng = np.random.default_rng(seed)
    g = 9.81
    return np.vstack([rng.uniform(-2 * g, 2 * g, size=(n_random, n_floors)), np.zeros((1, n_floors)),
                      np.full((1, n_floors), 10 * g), np.full((1, n_floors), -10 * g)])


@dataclass
class TimingReport:
    max_us: float
    p99_us: float
    mean_us: float
    budget_us: float
    n_inputs: int
    out_of_range: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return self.max_us <= self.budget_us and not self.out_of_range

    def as_dict(self) -> dict:
        return {"max_us": round(self.max_us, 2), "p99_us": round(self.p99_us, 2), "mean_us": round(self.mean_us, 2),
                "budget_us": self.budget_us, "n_inputs": self.n_inputs, "ok": self.ok}


#: rounds of re-timing an input that came out over budget (5 ms apart)
RETIME_ROUNDS = 3
#: inputs timed between two looks at the validation deadline
DEADLINE_EVERY = 32


class OverBudget(DeployRejected):
    """The checks on an artifact ran out of their time budget (``[deploy] validation_budget_s``)."""


def check_deadline(deadline: float | None, stage: str) -> None:
    """Refuse once the validation's time budget (a ``time.monotonic`` instant) has passed."""
    if deadline is not None and time.monotonic() > deadline:
        raise OverBudget(f"validation ran out of its time budget during {stage}; the rig refuses controllers it "
                         "cannot check in time (validation_budget_s): use fewer rules or inputs")


def _best_us(controller: Controller, x: np.ndarray, repeats: int) -> tuple[float, np.ndarray]:
    best, y = float("inf"), np.empty(0)
    for _ in range(repeats):
        t0 = time.perf_counter_ns()
        y = controller.evaluate(x)
        best = min(best, time.perf_counter_ns() - t0)
    return best / 1e3, y


def _confirmed_slow(controller: Controller, x: np.ndarray, us: float, budget_us: float, repeats: int) -> float:
    """Re-time an input that came out over budget, RETIME_ROUNDS times 5 ms apart; its best time."""
    for _ in range(RETIME_ROUNDS):
        if us <= budget_us:
            break
        time.sleep(0.005)
        us = min(us, _best_us(controller, x, repeats)[0])
    return us


def measure_timing(controller: Controller, fis: FIS, rig: RigFacts, repeats: int = 3,
                   deadline: float | None = None) -> TimingReport:
    """Worst-case evaluation time over inputs; each input's time is the min of `repeats` calls.

    The min removes preemption by other processes (a shared machine), so max/p99 describe the
    controller's input-dependent cost, which is what can make the loop miss its deadline. An input over
    budget is timed again in up to RETIME_ROUNDS later rounds: a preemption that covered all `repeats`
    calls (seen at load 3.6 on 2 cores: 365 us for a 10 us FIS) does not last, a real cost does. One
    input still over budget after that ends the measurement (early exit: the controller is refused, and a
    slow one cannot keep the rig busy timing the other inputs). Outputs are checked too: finite and inside
    0..v_max for every input. deadline: a ``time.monotonic`` instant; past it the measurement is refused.
    """
    sense = getattr(controller, "sense_force", None)
    xs = timing_inputs(fis) if sense is None else timing_accels(len(rig.sensors))
    forces = np.random.default_rng(1).uniform(-2e4, 2e4, (len(xs), len(rig.dampers)))
    times = np.zeros(len(xs))
    bad: list[str] = []
    for k, x in enumerate(xs):
        if k % DEADLINE_EVERY == 0:
            check_deadline(deadline, f"timing (input {k} of {len(xs)})")
        if sense is not None:
            sense(forces[k])
        us, y = _best_us(controller, x, repeats)
        if us > rig.budget_us:
            us = _confirmed_slow(controller, x, us, rig.budget_us, repeats)
        times[k] = us
        if len(bad) < 3 and (not np.all(np.isfinite(y)) or np.any(y < -1e-9) or np.any(y > rig.v_max_V + 1e-9)):
            bad.append(f"input {np.round(x, 3).tolist()} -> {np.round(y, 4).tolist()} V")
        if us > rig.budget_us:  # confirmed: stop here, the report says which input and how slow
            times = times[:k + 1]
            break
    return TimingReport(float(times.max()), float(np.percentile(times, 99)), float(times.mean()), rig.budget_us,
                        len(times), bad)


def check_timing(controller: Controller, fis: FIS, rig: RigFacts, deadline: float | None = None) -> TimingReport:
    rep = measure_timing(controller, fis, rig, deadline=deadline)
    if rep.out_of_range:
        raise DeployRejected(f"controller {fis.name!r} commands outside 0..{rig.v_max_V} V or NaN: "
                             + "; ".join(rep.out_of_range))
    if not rep.ok:
        raise DeployRejected(f"controller {fis.name!r} takes up to {rep.max_us:.0f} us per evaluation "
                             f"(p99 {rep.p99_us:.0f} us), over the {rep.budget_us:.0f} us budget "
                             f"({rig.budget_fraction:.0%} of a {1e3 / rig.rate_hz:.2f} ms tick); "
                             "use fewer rules or a coarser output grid")
    return rep


# -- pre-flight ------------------------------------------------------------------------------------

def preflight(controller: Controller, rig: RigFacts) -> dict:
    """Simulate on the software plant; J1-J4 vs passive-off; DeployRejected if the response is unbounded."""
    from analysis.evaluation import score
    from analysis.simulation import simulate
    from sim_plant.ground_motion import load_record
    from sim_plant.plant import load_system

    system = load_system(rig.system_name)
    if system.n_dampers != len(rig.dampers):
        raise ConfigError(f"pre-flight system {rig.system_name!r} has {system.n_dampers} dampers, rig {rig.name!r} "
                          f"{len(rig.dampers)}; set [deploy] preflight_system")
    motion = load_record(rig.preflight_record, system.dt_s, rig.preflight_pga_gal)
    t0 = time.perf_counter()
    controlled = simulate(system, controller, motion)
    off = simulate(system, Passive(system.n_dampers, 0.0), motion)
    scores = score(controlled, off)
    peak = float(np.max(np.abs(controlled.drift_m))) if controlled.drift_m.size else 0.0
    finite = bool(np.all(np.isfinite(controlled.drift_m)) and np.all(np.isfinite(controlled.cmd_V)))
    result = {"system": system.name, "record": rig.preflight_record, "pga_gal": rig.preflight_pga_gal,
              "J1": scores.J1, "J2": scores.J2, "J3": scores.J3, "J4": scores.J4, "peak_drift_m": peak,
              "drift_limit_m": rig.drift_limit_m, "sim_s": round(time.perf_counter() - t0, 2)}
    if not finite or peak > rig.drift_limit_m:
        raise DeployRejected(f"pre-flight on {system.name} / {rig.preflight_record} {rig.preflight_pga_gal:g} gal: "
                             f"response unbounded (peak drift {peak * 1e3:.1f} mm, limit "
                             f"{rig.drift_limit_m * 1e3:.0f} mm, finite={finite}); do not deploy this controller")
    controller.reset()
    return result


@dataclass
class Verdict:
    """Everything the checks found: what goes into the artifact's compat facts and the report."""

    fis: FIS
    controller: Controller
    timing: TimingReport
    preflight: dict | None

    def compat(self, rig: RigFacts) -> dict:
        return {**rig.as_dict(), "inputs": [v.name for v in self.fis.inputs],
                "outputs": [v.name for v in self.fis.outputs], "timing": self.timing.as_dict(),
                "preflight": self.preflight}


def validate(fis: dict, rig: RigFacts, run_preflight: bool = True, deadline: float | None = None) -> Verdict:
    """All checks in order (structure, compile, timing, pre-flight); the first failing stage raises.

    deadline: a ``time.monotonic`` instant (the rig's validation budget); each stage starts only before it.
    """
    model = validate_structure(fis, rig)
    check_deadline(deadline, "parsing")
    controller = build_controller(fis, len(rig.dampers), rig.system_name)
    check_deadline(deadline, "compiling")
    width = model.n_inputs if model.is_accel_only else len(rig.sensors)
    controller.evaluate(np.zeros(width))  # first call: numba dispatch warm-up, not timed
    timing = check_timing(controller, model, rig, deadline)
    check_deadline(deadline, "timing")
    pre = preflight(controller, rig) if run_preflight else None
    controller.reset()
    return Verdict(model, controller, timing, pre)
