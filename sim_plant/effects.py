"""Hidden effects for the software plant: what makes a real rig differ from the nominal model.

An ``EffectSet`` is parsed from spec strings (``quakeloop plant --effect SPEC``, tests):

=====================  =============================================  ======================================
spec kind              keys (defaults)                                what changes in the plant
=====================  =============================================  ======================================
stiffness_change       story, factor                                  story stiffness k_s *= factor
damping_change         factor                                         structural zeta *= factor
mass_change            floor, factor                                  floor mass *= factor
unmodeled_mode         floor, hz, mass_ratio (0.03), zeta (0.02)      a secondary oscillator on the floor
input_scale            factor                                         the table shakes factor x the record
sensor_gain            column, factor                                 column reads factor x truth
sensor_bias            column, value (column unit)                    column reads truth + value
sensor_delay           column, ms                                     column reads truth from ms earlier
sensor_noise           column, rms (column unit)                      extra white noise on the column
actuator_delay         damper (all), ms                               commands reach the driver ms later
actuator_lag           damper (all), ms                               first-order filter (tau = ms) on commands
damper_model           damper (all), param, factor                    a Bouc-Wen parameter of the truth damper
=====================  =============================================  ======================================

The plant uses ``apply_to_system(system)`` once (structure and damper changes), then per tick
``commands(cmd_V, tick)`` on the commands it receives, ``sensors(accel_mps2, tick)`` on what it
reports and ``ground_accel(ag)`` on the motion it plays. The unmodeled mode is a secondary
oscillator (mass ratio mu, frequency hz, damping zeta) attached at a floor: the System returned by
``apply_to_system`` then has one extra degree of freedom (the last one), which ``sensors`` drops, so
the plant still reports one acceleration per floor. ``analysis.synthetic_measured.generate_measured`` runs a
whole record through the truth plant and returns what a lab would record (the diagnosis's test data).
"""

from __future__ import annotations

import dataclasses
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from core.errors import ConfigError, UsageError
from core.textfile import read_toml
from sim_plant.mr_damper import BoucWenParams
from sim_plant.plant import DamperSlot, System
from sim_plant.structure import ShearBuilding

#: kind -> (required keys, optional keys with defaults)
KINDS: dict[str, tuple[tuple[str, ...], dict[str, object]]] = {
    "stiffness_change": (("story", "factor"), {}),
    "damping_change": (("factor",), {}),
    "mass_change": (("floor", "factor"), {}),
    "unmodeled_mode": (("floor", "hz"), {"mass_ratio": 0.03, "zeta": 0.02}),
    "input_scale": (("factor",), {}),
    "sensor_gain": (("column", "factor"), {}),
    "sensor_bias": (("column", "value"), {}),
    "sensor_delay": (("column", "ms"), {}),
    "sensor_noise": (("column", "rms"), {}),
    "actuator_delay": (("ms",), {"damper": "all"}),
    "actuator_lag": (("ms",), {"damper": "all"}),
    "damper_model": (("param", "factor"), {"damper": "all"}),
}
_TEXT_KEYS = {"column", "damper", "param"}
_INT_KEYS = {"story", "floor"}


@dataclass(frozen=True)
class Effect:
    kind: str
    params: dict

    def spec(self) -> str:
        return f"{self.kind}:" + ",".join(f"{k}={v}" for k, v in self.params.items())


def parse_effect(spec: str) -> Effect:
    """``kind:key=value,...`` -> Effect; UsageError names the unknown kind or key."""
    kind, _, rest = spec.strip().partition(":")
    if kind not in KINDS:
        raise UsageError(f"effect {spec!r}: unknown kind {kind!r}; choose one of: {', '.join(KINDS)}")
    required, optional = KINDS[kind]
    params: dict = dict(optional)
    for item in filter(None, (s.strip() for s in rest.split(","))):
        key, eq, value = item.partition("=")
        if not eq:
            raise UsageError(f"effect {spec!r}: {item!r} is not key=value")
        if key not in required and key not in optional:
            raise UsageError(f"effect {spec!r}: unknown key {key!r}; {kind} takes "
                             f"{', '.join([*required, *optional])}")
        params[key] = _convert(spec, key, value)
    missing = [k for k in required if k not in params]
    if missing:
        raise UsageError(f"effect {spec!r}: missing key(s) {', '.join(missing)}")
    return Effect(kind, params)


def _convert(spec: str, key: str, value: str) -> object:
    if key in _TEXT_KEYS:
        return value
    try:
        return int(value) if key in _INT_KEYS else float(value)
    except ValueError:
        raise UsageError(f"effect {spec!r}: {key}={value!r} must be a number") from None


def parse_effects(specs: list[str] | tuple[str, ...]) -> EffectSet:
    return EffectSet(tuple(parse_effect(s) for s in specs))


# ----------------------------------------------------------------------------------------------
# The secondary oscillator as an extra degree of freedom of the shear building.


@dataclass(frozen=True)
class AugmentedBuilding(ShearBuilding):
    """A shear building whose last DOF is a secondary oscillator hung on ``attach_floor``.

    masses_kg / story_stiffness_N_per_m carry the main floors and then the oscillator (its mass and
    spring); the oscillator's own damping is ``appendage_damping_Ns_per_m``. The main frame keeps its
    Rayleigh damping computed without the oscillator, so adding it changes nothing else.
    """

    attach_floor: int = 1
    appendage_damping_Ns_per_m: float = 0.0

    def _main(self) -> ShearBuilding:
        return ShearBuilding(self.masses_kg[:-1], self.story_stiffness_N_per_m[:-1], self.damping_ratio,
                             self.rayleigh_modes, self.story_height_m, self.name, self.damping_ratios)

    def _n_frame_modes(self) -> int:
        return self.n_floors - 1

    def stiffness_matrix(self) -> np.ndarray:
        n = self.n_floors
        K = np.zeros((n, n))
        K[:-1, :-1] = self._main().stiffness_matrix()
        return K + self._coupling(self.story_stiffness_N_per_m[-1])

    def damping_matrix(self) -> np.ndarray:
        n = self.n_floors
        C = np.zeros((n, n))
        C[:-1, :-1] = self._main().damping_matrix()
        return C + self._coupling(self.appendage_damping_Ns_per_m)

    def _coupling(self, value: float) -> np.ndarray:
        n, j = self.n_floors, self.attach_floor - 1
        E = np.zeros((n, n))
        E[j, j] = E[n - 1, n - 1] = value
        E[j, n - 1] = E[n - 1, j] = -value
        return E

    def rayleigh_coefficients(self) -> tuple[float, float]:
        return self._main().rayleigh_coefficients()

    def with_changes(self, **changes: Any) -> AugmentedBuilding:
        return dataclasses.replace(self, **changes)


def with_secondary_oscillator(building: ShearBuilding, floor: int, hz: float, mass_ratio: float,
                              zeta: float) -> AugmentedBuilding:
    """building + an oscillator of mass mass_ratio x m_floor tuned to hz, hung on floor."""
    if isinstance(building, AugmentedBuilding):
        raise UsageError("only one unmodeled_mode effect at a time is supported")
    if not 1 <= floor <= building.n_floors:
        raise UsageError(f"unmodeled_mode: floor={floor} must be in 1..{building.n_floors}")
    if not (hz > 0 and mass_ratio > 0 and zeta >= 0):
        raise UsageError("unmodeled_mode: hz and mass_ratio must be > 0 and zeta >= 0")
    m = mass_ratio * building.masses_kg[floor - 1]
    w = 2 * np.pi * hz
    return AugmentedBuilding(masses_kg=(*building.masses_kg, m),
                             story_stiffness_N_per_m=(*building.story_stiffness_N_per_m, m * w * w),
                             damping_ratio=building.damping_ratio, rayleigh_modes=building.rayleigh_modes,
                             damping_ratios=building.damping_ratios,
                             story_height_m=building.story_height_m, name=f"{building.name} + {hz:.3g} Hz mode",
                             attach_floor=floor, appendage_damping_Ns_per_m=2 * zeta * m * w)


def n_main_floors(building: ShearBuilding) -> int:
    return building.n_floors - 1 if isinstance(building, AugmentedBuilding) else building.n_floors


def change_structure(building: ShearBuilding, kind: str, params: dict) -> ShearBuilding:
    """One structural effect applied to a building (used by the plant and by the diagnosis's fits)."""
    if kind == "stiffness_change":
        k = list(building.story_stiffness_N_per_m)
        _check_index(params["story"], n_main_floors(building), "story")
        k[params["story"] - 1] *= float(params["factor"])
        return building.with_changes(story_stiffness_N_per_m=tuple(k))
    if kind == "mass_change":
        m = list(building.masses_kg)
        _check_index(params["floor"], n_main_floors(building), "floor")
        m[params["floor"] - 1] *= float(params["factor"])
        return building.with_changes(masses_kg=tuple(m))
    if kind == "damping_change":
        return building.with_damping_scaled(float(params["factor"]))
    if kind == "unmodeled_mode":
        return with_secondary_oscillator(building, int(params["floor"]), float(params["hz"]),
                                         float(params["mass_ratio"]), float(params["zeta"]))
    raise UsageError(f"{kind} is not a structural effect")


def _check_index(value: int, n: int, what: str) -> None:
    if not isinstance(value, int) or not 1 <= value <= n:
        raise UsageError(f"effect {what}={value!r} must be an integer 1..{n}")


STRUCTURAL = ("stiffness_change", "mass_change", "damping_change", "unmodeled_mode")
SENSOR = ("sensor_gain", "sensor_bias", "sensor_delay", "sensor_noise")
ACTUATOR = ("actuator_delay", "actuator_lag")


def change_damper(slot: DamperSlot, param: str, factor: float) -> DamperSlot:
    model = slot.model
    if not isinstance(model, BoucWenParams):
        raise UsageError(f"damper_model: damper {slot.name} is not a Bouc-Wen model; the effect scales a "
                         "Bouc-Wen parameter")
    numeric = [f.name for f in dataclasses.fields(model) if isinstance(getattr(model, f.name), float)]
    if param not in numeric:
        raise UsageError(f"damper_model: param={param!r}; choose one of {', '.join(numeric)}")
    new = dataclasses.replace(model, **{param: getattr(model, param) * factor})
    return DamperSlot(slot.name, slot.story, new, slot.source)


# ----------------------------------------------------------------------------------------------


@dataclass
class EffectSet:
    """Effects plus the per-tick state their hooks need (delay lines, filters, noise generator)."""

    effects: tuple[Effect, ...] = ()
    seed: int = 0
    _dt_s: float = 0.001
    _floors: int = 3
    _dampers: tuple[str, ...] = ()
    _state: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self._rng = np.random.default_rng(self.seed)

    @property
    def kinds(self) -> tuple[str, ...]:
        return tuple(e.kind for e in self.effects)

    def specs(self) -> list[str]:
        return [e.spec() for e in self.effects]

    def apply_to_system(self, system: System) -> System:
        """The truth system: structure and damper changes; binds the hooks to its step and channels."""
        structure = system.structure
        dampers = list(system.dampers)
        for e in self.effects:
            if e.kind in STRUCTURAL:
                structure = change_structure(structure, e.kind, e.params)
            elif e.kind == "damper_model":
                for i, slot in enumerate(dampers):
                    if e.params["damper"] in ("all", slot.name):
                        dampers[i] = change_damper(slot, str(e.params["param"]), float(e.params["factor"]))
        self._dt_s = system.dt_s
        self._floors = n_main_floors(system.structure)
        self._dampers = system.damper_names
        self._check_targets()
        self.reset()
        return system.replace(structure=structure, dampers=tuple(dampers),
                              name=f"{system.name}+{'+'.join(self.kinds)}" if self.effects else system.name)

    def _check_targets(self) -> None:
        columns = {"ground_accel_mps2", *(f"accel_{j}_mps2" for j in range(1, self._floors + 1)),
                   *(f"disp_{j}_m" for j in range(1, self._floors + 1)),
                   *(f"damper_{d}_force_N" for d in self._dampers)}
        for e in self.effects:
            if "column" in e.params and e.params["column"] not in columns:
                raise UsageError(f"effect {e.spec()!r}: column must be one of {', '.join(sorted(columns))}")
            if "damper" in e.params and e.params["damper"] not in ("all", *self._dampers):
                raise UsageError(f"effect {e.spec()!r}: damper must be 'all' or one of {', '.join(self._dampers)}")

    def reset(self) -> None:
        """Clear delay lines and filters (call before a run)."""
        self._state = {}
        self._rng = np.random.default_rng(self.seed)

    # -- per-tick hooks ------------------------------------------------------------------------
    def ground_accel(self, ag_mps2: np.ndarray | float) -> np.ndarray | float:
        """The acceleration the table really applies for the recorded/commanded motion ag."""
        for e in self.effects:
            if e.kind == "input_scale":
                ag_mps2 = ag_mps2 * float(e.params["factor"])
        return ag_mps2

    def commands(self, cmd_V: np.ndarray, tick: int) -> np.ndarray:
        """Commands as the current drivers see them (actuator delay and lag)."""
        out = np.array(cmd_V, dtype=float, copy=True)
        for idx, e in enumerate(self.effects):
            if e.kind not in ACTUATOR:
                continue
            for j, name in enumerate(self._dampers):
                if e.params["damper"] not in ("all", name):
                    continue
                key = (idx, j)
                if e.kind == "actuator_delay":
                    n = int(round(float(e.params["ms"]) * 1e-3 / self._dt_s))
                    line = self._state.setdefault(key, deque([0.0] * n))
                    line.append(out[j])
                    out[j] = line.popleft()
                else:
                    tau = float(e.params["ms"]) * 1e-3
                    a = np.exp(-self._dt_s / tau) if tau > 0 else 0.0
                    prev = self._state.get(key, 0.0)
                    out[j] = a * prev + (1 - a) * out[j]
                    self._state[key] = out[j]
        return out

    def sensors(self, accel_mps2: np.ndarray, tick: int) -> np.ndarray:
        """Floor accelerations as reported (drops the secondary oscillator's DOF; sensor effects)."""
        a = np.asarray(accel_mps2, dtype=float)[: self._floors]
        return np.array([self.measure(f"accel_{j + 1}_mps2", a[j], tick) for j in range(self._floors)])

    def measure(self, column: str, value: float, tick: int) -> float:
        """One channel's reading at a tick: gain, bias, delay and extra noise for that column."""
        for idx, e in enumerate(self.effects):
            if e.kind not in SENSOR or e.params["column"] != column:
                continue
            if e.kind == "sensor_gain":
                value = value * float(e.params["factor"])
            elif e.kind == "sensor_bias":
                value = value + float(e.params["value"])
            elif e.kind == "sensor_noise":
                value = value + float(e.params["rms"]) * self._rng.standard_normal()
            else:
                n = int(round(float(e.params["ms"]) * 1e-3 / self._dt_s))
                line = self._state.setdefault(idx, deque([value] * n))
                line.append(value)
                value = line.popleft()
        return value


# ----------------------------------------------------------------------------------------------
# Batch data for tests and for `quakeloop plant --effect ... --record ...` style offline runs.


def random_command_trace(n_samples: int, n_dampers: int, dt_s: float, seed: int = 0,
                         v_max: float = 1.2, dwell_s: tuple[float, float] = (0.1, 0.6)) -> np.ndarray:
    """Piecewise-constant random commands (like the random-voltage damper tests): steps excite the
    current driver and the damper's voltage dependence, which a constant command would hide."""
    rng = np.random.default_rng(seed)
    out = np.zeros((n_samples, n_dampers))
    for j in range(n_dampers):
        k = 0
        while k < n_samples:
            n = max(1, int(rng.uniform(*dwell_s) / dt_s))
            out[k:k + n, j] = rng.uniform(0.0, v_max)
            k += n
    return out


def load_extended_system(path: str | Path) -> tuple[System, EffectSet]:
    """Read an extended-model config (see analysis/diagnose/extend.py): (nominal system, its effects).

    Simulate the extended model with ``analysis.synthetic_measured.generate_measured`` or,
    in the plant, ``effects.apply_to_system(system)`` plus the per-tick hooks.
    """
    from sim_plant.plant import load_system

    path = Path(path)
    data = read_toml(path, "extended model")
    if "base" not in data:
        raise ConfigError(f"{path}: missing key 'base' (the nominal system: a name or a .toml path)")
    overrides = {k: str((path.parent / v).resolve()) for k, v in data.get("dampers", {}).items()}
    system = load_system(data["base"], damper_models=overrides or None)
    specs = data.get("effects", {}).get("specs", [])
    if not isinstance(specs, list):
        raise ConfigError(f"{path}: [effects].specs must be a list of effect strings")
    return system.replace(name=str(data.get("name", system.name))), parse_effects(specs)
