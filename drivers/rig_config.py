"""The rig config (``configs/rig.toml``): CAN channel, ids, scales, rates, limits, safe state.

One frozen ``RigConfig`` is what the runtime, the drivers and the software plant agree on. The DBC
(``configs/quakeloop.dbc``) is the wire format that standard tools read; the rig config repeats the
ids and scales a lab edits, and ``load_rig`` checks them against the DBC so the two cannot drift
apart silently. Every error names the file and the key, and says how to fix it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from core.errors import ConfigError
from core.paths import config_dir, find_config
from core.textfile import read_toml

SAFE_STATES = ("passive-off", "passive-on", "hold-ramp")
CONFIG_DIR = config_dir()  # the shipped configs as core.paths finds them (the one resolver)
DEFAULT_RIG = CONFIG_DIR / "rig.toml"

#: DBC message names the drivers rely on (floor i -> ACCEL_F{i}, damper X -> DAMPER_CMD_{X})
HEARTBEAT_MSG = "RUNTIME_HEARTBEAT"
STATUS_MSG = "SIM_PLANT_STATUS"
TRUTH_DRIFT_MSG = "SIM_TRUTH_DRIFT"
TRUTH_FORCE_MSG = "SIM_TRUTH_FORCE"


@dataclass(frozen=True)
class AccelNode:
    """One floor's accelerometer node: frame id, LSB size and the node's measuring range."""

    floor: int                  # 1-based floor number
    can_id: int
    scale_mps2_per_lsb: float
    range_mps2: float

    @property
    def message_name(self) -> str:
        return f"ACCEL_F{self.floor}"


@dataclass(frozen=True)
class DriverNode:
    """One damper current driver: frame id, voltage limit and LSB size."""

    name: str                   # damper name as in the system config ("A", "B")
    can_id: int
    v_max_V: float = 1.2
    scale_V_per_lsb: float = 0.0001
    #: the damper's load cell node (DAMPER_FORCE_<name>): frame id, LSB size, measuring range; None: no load cell
    force_can_id: int | None = None
    force_scale_N_per_lsb: float = 0.01
    force_range_N: float = 50_000.0

    @property
    def message_name(self) -> str:
        return f"DAMPER_CMD_{self.name}"

    @property
    def force_message_name(self) -> str:
        return f"DAMPER_FORCE_{self.name}"


@dataclass(frozen=True)
class RuntimeSettings:
    """The ``[runtime]`` section: what the loop and the guard do with stale data, slew and overruns."""

    stale_ticks: int = 10
    slew_V_per_s: float = 120.0
    safe_state: str = "hold-ramp"
    hold_ramp_s: float = 0.5
    overrun_streak: int = 5
    telemetry_queue: int = 4096
    recording_flush_s: float = 0.2
    #: where the recording and Rerun sinks run: "process" (a child draining shared memory: no GIL shared
    #: with the tick thread), "thread" (in the runtime's process), "auto" (process in real time, thread
    #: in lockstep, where timing does not matter and a child's start-up would only cost time)
    telemetry: str = "auto"
    #: keep idle CPUs polling during a run (runtime/idle_poll.py): the loop's wake-up no longer waits for a
    #: halted CPU (on a VM, for the host to schedule it again). Off by default: those CPUs show 100 % busy
    idle_poll: bool = False


TELEMETRY_MODES = ("auto", "process", "thread")
#: upper bounds of the [runtime] integers: a stale limit of many seconds of ticks is no guard at all (10,000
#: leaves room for an emulated machine), and the telemetry queue is allocated whole (a slot is a few hundred bytes)
RUNTIME_INT_LIMITS = {"stale_ticks": 10_000, "overrun_streak": 1_000_000, "telemetry_queue": 1 << 20}
MAX_HOLD_RAMP_S = 60.0


@dataclass(frozen=True)
class RigConfig:
    """A validated rig config. ``path`` is the file it came from (relative paths resolve against it)."""

    path: Path
    name: str
    system: str
    dbc_path: Path
    can_channel: str
    bitrate: int
    rate_hz: int
    id_base: int
    id_mask: int
    heartbeat_id: int
    heartbeat_every_ticks: int
    status_id: int
    truth_drift_id: int
    truth_force_id: int
    max_counter_gap: int
    floors: tuple[AccelNode, ...]
    dampers: tuple[DriverNode, ...]
    runtime: RuntimeSettings
    deploy: dict[str, Any] = field(default_factory=dict)
    #: CAN FD: frames are sent as FD frames, with bit-rate switch when data_bitrate is set (drivers/bus_load.py)
    fd: bool = False
    data_bitrate: int | None = None
    #: the worst-case bus load a rig config may have (drivers/bus_load.py), in percent of the bus time
    max_load_percent: float = 80.0

    @property
    def dt_s(self) -> float:
        return 1.0 / self.rate_hz

    @property
    def n_floors(self) -> int:
        return len(self.floors)

    @property
    def n_dampers(self) -> int:
        return len(self.dampers)

    @property
    def damper_names(self) -> tuple[str, ...]:
        return tuple(d.name for d in self.dampers)

    @property
    def v_max_V(self) -> tuple[float, ...]:
        return tuple(d.v_max_V for d in self.dampers)

    @property
    def load_cells(self) -> tuple[DriverNode, ...]:
        """The dampers whose load cell is on the bus (``force_can_id`` set), in damper order."""
        return tuple(d for d in self.dampers if d.force_can_id is not None)

    @property
    def brs(self) -> bool:
        """CAN FD frames are sent with bit-rate switch (a data bitrate above the nominal one)."""
        return self.fd and self.data_bitrate is not None and self.data_bitrate > self.bitrate

    @property
    def system_path(self) -> Path:
        """The system TOML: a name under configs/systems/ or a path relative to the rig file."""
        p = Path(self.system)
        if p.suffix == ".toml":
            return p if p.is_absolute() else (self.path.parent / p).resolve()
        return self.path.parent / "systems" / f"{self.system}.toml"


# ---------------------------------------------------------------------------------------------
# Reading helpers: each names the key path on failure.


def _get(section: dict, key: str, kind: type | tuple[type, ...], where: str, default: Any = ...) -> Any:
    if key not in section:
        if default is ...:
            raise ConfigError(f"{where}: missing key {key!r}")
        return default
    value = section[key]
    kinds = kind if isinstance(kind, tuple) else (kind,)
    if isinstance(value, bool) and bool not in kinds:
        raise ConfigError(f"{where}.{key}={value!r}: expected {'/'.join(k.__name__ for k in kinds)}")
    if float in kinds and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    if not isinstance(value, kinds):
        raise ConfigError(f"{where}.{key}={value!r}: expected {'/'.join(k.__name__ for k in kinds)}")
    return value


def _positive(value: float, where: str, allow_inf: bool = False) -> float:
    if not (value > 0 and (math.isfinite(value) or (allow_inf and value == math.inf))):
        what = "number (inf: no limit)" if allow_inf else "finite number"
        raise ConfigError(f"{where}={value!r} must be a positive {what}")
    return value


def _can_id(section: dict, key: str, where: str) -> int:
    value = _get(section, key, int, where)
    if not 0 <= value <= 0x7FF:
        raise ConfigError(f"{where}.{key}={value:#x}: an 11-bit standard CAN id 0x000-0x7FF is needed")
    return value


def _reject_unknown(section: dict, known: set[str], where: str) -> None:
    unknown = set(section) - known
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {sorted(unknown)}; known keys: {sorted(known)}")


def _floors(data: dict, where: str) -> tuple[AccelNode, ...]:
    entries = data.get("floors")
    if not isinstance(entries, list) or not entries:
        raise ConfigError(f"{where}: need one [[floors]] table per accelerometer node (floor, can_id, ...)")
    floors = []
    for i, entry in enumerate(entries):
        w = f"{where}: floors[{i}]"
        _reject_unknown(entry, {"floor", "can_id", "scale_mps2_per_lsb", "range_mps2"}, w)
        floor = _get(entry, "floor", int, w)
        if floor != i + 1:
            raise ConfigError(f"{w}.floor={floor}: list floors in order 1, 2, ... (expected {i + 1})")
        floors.append(AccelNode(floor, _can_id(entry, "can_id", w),
                                _positive(_get(entry, "scale_mps2_per_lsb", float, w), f"{w}.scale_mps2_per_lsb"),
                                _positive(_get(entry, "range_mps2", float, w), f"{w}.range_mps2")))
    return tuple(floors)


def _dampers(data: dict, where: str) -> tuple[DriverNode, ...]:
    entries = data.get("dampers")
    if not isinstance(entries, list) or not entries:
        raise ConfigError(f"{where}: need one [[dampers]] table per damper current driver (name, can_id, ...)")
    dampers = []
    for i, entry in enumerate(entries):
        w = f"{where}: dampers[{i}]"
        _reject_unknown(entry, {"name", "can_id", "v_max_V", "scale_V_per_lsb", "force_can_id",
                                "force_scale_N_per_lsb", "force_range_N"}, w)
        has_cell = "force_can_id" in entry
        if not has_cell and ("force_scale_N_per_lsb" in entry or "force_range_N" in entry):
            raise ConfigError(f"{w}: force_scale_N_per_lsb / force_range_N describe a load cell: give its frame "
                              "id too (force_can_id = 0x128 for DAMPER_FORCE_A) or remove them")
        dampers.append(DriverNode(
            _get(entry, "name", str, w), _can_id(entry, "can_id", w),
            _positive(_get(entry, "v_max_V", float, w, 1.2), f"{w}.v_max_V"),
            _positive(_get(entry, "scale_V_per_lsb", float, w, 0.0001), f"{w}.scale_V_per_lsb"),
            _can_id(entry, "force_can_id", w) if has_cell else None,
            _positive(_get(entry, "force_scale_N_per_lsb", float, w, 0.01), f"{w}.force_scale_N_per_lsb"),
            _positive(_get(entry, "force_range_N", float, w, 50_000.0), f"{w}.force_range_N")))
    return tuple(dampers)


def _runtime(section: dict, where: str) -> RuntimeSettings:
    w = f"{where}: [runtime]"
    defaults = RuntimeSettings()
    _reject_unknown(section, set(RuntimeSettings.__dataclass_fields__), w)
    safe = _get(section, "safe_state", str, w, defaults.safe_state)
    if safe not in SAFE_STATES:
        raise ConfigError(f"{w}.safe_state={safe!r}: choose one of {', '.join(SAFE_STATES)}")
    settings = RuntimeSettings(
        stale_ticks=_get(section, "stale_ticks", int, w, defaults.stale_ticks),
        slew_V_per_s=_positive(_get(section, "slew_V_per_s", float, w, defaults.slew_V_per_s), f"{w}.slew_V_per_s",
                               allow_inf=True),
        safe_state=safe,
        hold_ramp_s=_get(section, "hold_ramp_s", float, w, defaults.hold_ramp_s),
        overrun_streak=_get(section, "overrun_streak", int, w, defaults.overrun_streak),
        telemetry_queue=_get(section, "telemetry_queue", int, w, defaults.telemetry_queue),
        recording_flush_s=_positive(_get(section, "recording_flush_s", float, w, defaults.recording_flush_s),
                                    f"{w}.recording_flush_s"),
        telemetry=_get(section, "telemetry", str, w, defaults.telemetry),
        idle_poll=_get(section, "idle_poll", bool, w, defaults.idle_poll),
    )
    if settings.telemetry not in TELEMETRY_MODES:
        raise ConfigError(f"{w}.telemetry={settings.telemetry!r}: choose one of {', '.join(TELEMETRY_MODES)}")
    for key, most in RUNTIME_INT_LIMITS.items():
        if not 1 <= getattr(settings, key) <= most:
            raise ConfigError(f"{w}.{key}={getattr(settings, key)} must be in 1..{most}")
    if not 0 <= settings.hold_ramp_s <= MAX_HOLD_RAMP_S:  # also refuses nan and inf
        raise ConfigError(f"{w}.hold_ramp_s={settings.hold_ramp_s} must be a number of seconds in "
                          f"0..{MAX_HOLD_RAMP_S:g}")
    return settings


def _read_toml(path: Path) -> dict:
    if not path.exists():
        raise ConfigError(f"rig config {path} not found; pass --rig configs/rig.toml (or rig_mimo.toml)")
    return read_toml(path, "rig config")


def load_rig(path: str | Path = DEFAULT_RIG) -> RigConfig:
    """Read and validate a rig config; checks ids/scales against the DBC and dampers against the system."""
    path = find_config(path).resolve()
    data = _read_toml(path)
    where = str(path)
    _reject_unknown(data, {"name", "system", "dbc", "bus", "floors", "dampers", "runtime", "deploy"}, where)
    bus = data.get("bus")
    if not isinstance(bus, dict):
        raise ConfigError(f"{where}: missing [bus] section (channel, bitrate, rate_hz, ids)")
    wb = f"{where}: [bus]"
    _reject_unknown(bus, {"channel", "bitrate", "rate_hz", "id_base", "id_mask", "heartbeat_id",
                          "heartbeat_every_ticks", "status_id", "truth_drift_id", "truth_force_id",
                          "max_counter_gap", "fd", "data_bitrate", "max_load_percent"}, wb)
    deploy = data.get("deploy", {})
    if not isinstance(deploy, dict):
        raise ConfigError(f"{where}: [deploy] must be a table")
    rig = RigConfig(
        path=path, name=_get(data, "name", str, where, path.stem), system=_get(data, "system", str, where),
        dbc_path=(path.parent / _get(data, "dbc", str, where, "quakeloop.dbc")).resolve(),
        can_channel=_get(bus, "channel", str, wb), bitrate=_get(bus, "bitrate", int, wb),
        rate_hz=_get(bus, "rate_hz", int, wb), id_base=_can_id(bus, "id_base", wb),
        id_mask=_can_id(bus, "id_mask", wb), heartbeat_id=_can_id(bus, "heartbeat_id", wb),
        heartbeat_every_ticks=_get(bus, "heartbeat_every_ticks", int, wb, 10),
        status_id=_can_id(bus, "status_id", wb), truth_drift_id=_can_id(bus, "truth_drift_id", wb),
        truth_force_id=_can_id(bus, "truth_force_id", wb), max_counter_gap=_get(bus, "max_counter_gap", int, wb, 2),
        floors=_floors(data, where), dampers=_dampers(data, where),
        runtime=_runtime(data.get("runtime", {}), where), deploy=dict(deploy),
        fd=_get(bus, "fd", bool, wb, False), data_bitrate=_get(bus, "data_bitrate", int, wb, None),
        max_load_percent=_get(bus, "max_load_percent", float, wb, 80.0),
    )
    _check_bus(rig, wb)
    _check_against_dbc(rig, where)
    _check_against_system(rig, where)
    _check_bus_load(rig, where)
    return rig


def _check_bus(rig: RigConfig, wb: str) -> None:
    if not 10_000 <= rig.bitrate <= 1_000_000:
        raise ConfigError(f"{wb}.bitrate={rig.bitrate}: the (nominal) CAN bitrate is 10 kbit/s .. 1 Mbit/s")
    if rig.data_bitrate is not None and not rig.fd:
        raise ConfigError(f"{wb}.data_bitrate={rig.data_bitrate}: only CAN FD has a data bitrate; set fd = true "
                          "or remove data_bitrate")
    if rig.data_bitrate is not None and not rig.bitrate <= rig.data_bitrate <= 8_000_000:
        raise ConfigError(f"{wb}.data_bitrate={rig.data_bitrate}: the CAN FD data phase runs at bitrate "
                          f"({rig.bitrate}) .. 8 Mbit/s")
    if not (math.isfinite(rig.max_load_percent) and 0 < rig.max_load_percent <= 100):
        raise ConfigError(f"{wb}.max_load_percent={rig.max_load_percent}: a percentage in (0, 100]")
    if not 1 <= rig.rate_hz <= 10_000:
        raise ConfigError(f"{wb}.rate_hz={rig.rate_hz}: expected 1..10000 Hz (1000 for the NCREE rig)")
    if rig.heartbeat_every_ticks < 1 or not 0 <= rig.max_counter_gap <= 100:
        raise ConfigError(f"{wb}: heartbeat_every_ticks must be >= 1 and max_counter_gap 0..100")
    ids = [("heartbeat_id", rig.heartbeat_id), ("status_id", rig.status_id),
           ("truth_drift_id", rig.truth_drift_id), ("truth_force_id", rig.truth_force_id)]
    ids += [(f"floors[{i}].can_id", n.can_id) for i, n in enumerate(rig.floors)]
    ids += [(f"dampers[{i}].can_id", d.can_id) for i, d in enumerate(rig.dampers)]
    ids += [(f"dampers[{i}].force_can_id", d.force_can_id) for i, d in enumerate(rig.dampers)
            if d.force_can_id is not None]
    seen: dict[int, str] = {}
    for key, can_id in ids:
        if can_id in seen:
            raise ConfigError(f"{wb}: {key}={can_id:#x} is also used by {seen[can_id]}; every frame needs its own id")
        seen[can_id] = key
        if can_id & rig.id_mask != rig.id_base & rig.id_mask:
            raise ConfigError(f"{wb}: {key}={can_id:#x} lies outside the receive filter id_base={rig.id_base:#x} "
                              f"id_mask={rig.id_mask:#x}; move the id into the block or widen the mask")


def _check_against_dbc(rig: RigConfig, where: str) -> None:
    """Ids and scales in rig.toml must be what the DBC says, or candump decoding would lie."""
    from drivers.dbc import load_dbc  # cantools import kept out of module import time

    db = load_dbc(rig.dbc_path)
    expect: list[tuple[str, str, int, str | None, float | None]] = [
        ("heartbeat_id", HEARTBEAT_MSG, rig.heartbeat_id, None, None),
        ("status_id", STATUS_MSG, rig.status_id, None, None),
        ("truth_drift_id", TRUTH_DRIFT_MSG, rig.truth_drift_id, None, None),
        ("truth_force_id", TRUTH_FORCE_MSG, rig.truth_force_id, None, None),
    ]
    expect += [(f"floors[{i}]", n.message_name, n.can_id, "accel_mps2", n.scale_mps2_per_lsb)
               for i, n in enumerate(rig.floors)]
    expect += [(f"dampers[{i}]", d.message_name, d.can_id, "cmd_V", d.scale_V_per_lsb)
               for i, d in enumerate(rig.dampers)]
    expect += [(f"dampers[{i}].force_can_id", d.force_message_name, d.force_can_id, "force_N",
                d.force_scale_N_per_lsb) for i, d in enumerate(rig.dampers) if d.force_can_id is not None]
    for key, name, can_id, signal, scale in expect:
        try:
            msg = db.get_message_by_name(name)
        except KeyError:
            raise ConfigError(f"{where}: {key} needs message {name} in {rig.dbc_path}; add it to the DBC") from None
        if msg.frame_id != can_id:
            raise ConfigError(f"{where}: {key} can_id={can_id:#x} but {rig.dbc_path.name} defines {name} at "
                              f"{msg.frame_id:#x}; edit one of them so they match")
        if signal is not None and scale is not None \
                and not math.isclose(msg.get_signal_by_name(signal).scale, scale, rel_tol=1e-12):
            raise ConfigError(f"{where}: {key} scale {scale} but {rig.dbc_path.name} {name}.{signal} has factor "
                              f"{msg.get_signal_by_name(signal).scale}; edit one of them so they match")
    n_drift = sum(1 for s in db.get_message_by_name(TRUTH_DRIFT_MSG).signals if s.name.startswith("drift_s"))
    if n_drift < rig.n_floors:
        raise ConfigError(f"{where}: {rig.n_floors} floors but {TRUTH_DRIFT_MSG} carries {n_drift} drifts")
    for d in rig.dampers:
        if f"force_{d.name}_N" not in {s.name for s in db.get_message_by_name(TRUTH_FORCE_MSG).signals}:
            raise ConfigError(f"{where}: damper {d.name!r} has no force_{d.name}_N signal in {TRUTH_FORCE_MSG}")
    for i, d in enumerate(rig.dampers):  # the wire's range is the driver's rating: the rig may only stay below it
        rated = db.get_message_by_name(d.message_name).get_signal_by_name("cmd_V").maximum
        if rated is not None and d.v_max_V > rated + 1e-12:
            raise ConfigError(f"{where}: dampers[{i}].v_max_V={d.v_max_V:g} exceeds damper {d.name}'s rating: "
                              f"{rig.dbc_path.name} {d.message_name}.cmd_V is 0..{rated:g} V; the rig's limit may "
                              f"only be lower (set v_max_V <= {rated:g})")
        if d.force_can_id is not None:
            wire = db.get_message_by_name(d.force_message_name).get_signal_by_name("force_N").maximum
            if wire is not None and d.force_range_N > wire + 1e-9:
                raise ConfigError(f"{where}: dampers[{i}].force_range_N={d.force_range_N:g} exceeds what "
                                  f"{rig.dbc_path.name} {d.force_message_name}.force_N carries (+-{wire:g} N); "
                                  f"set force_range_N <= {wire:g}")


def damper_rating_V(model_path: Path) -> float | None:
    """A damper's command rating (``[scaling] cmd_max_V`` of its model TOML), None if its file gives none."""
    if model_path.suffix != ".toml" or not model_path.exists():
        return None
    value = _read_toml(model_path).get("scaling", {}).get("cmd_max_V")
    return float(value) if isinstance(value, int | float) and not isinstance(value, bool) else None


def _check_damper_ratings(rig: RigConfig, spath: Path, system: dict, where: str) -> None:
    """The damper's rating belongs to the damper (its model file): a rig limit above it is refused."""
    for i, (d, entry) in enumerate(zip(rig.dampers, system.get("dampers", []), strict=False)):
        model = entry.get("model") if isinstance(entry, dict) else None
        if not isinstance(model, str):
            continue
        rated = damper_rating_V((spath.parent / model).resolve())
        if rated is not None and d.v_max_V > rated + 1e-12:
            raise ConfigError(f"{where}: dampers[{i}].v_max_V={d.v_max_V:g} exceeds damper {d.name}'s rating "
                              f"cmd_max_V={rated:g} V ({model}); the rig's limit may only be lower "
                              f"(set v_max_V <= {rated:g})")


def _check_bus_load(rig: RigConfig, where: str) -> None:
    """The rig's worst-case bus load (from the DBC's frame lengths and cycle times) must fit its limit."""
    from drivers.bus_load import check_rig_bus_load

    check_rig_bus_load(rig, where)


def _check_against_system(rig: RigConfig, where: str) -> None:
    """Damper names and floor count must match the system the rig claims to be (read as plain TOML)."""
    spath = rig.system_path
    if not spath.exists():
        choices = sorted(p.stem for p in (rig.path.parent / "systems").glob("*.toml"))
        raise ConfigError(f"{where}: system={rig.system!r}: {spath} not found; choose one of {choices}")
    system = _read_toml(spath)
    names = tuple(str(d.get("name")) for d in system.get("dampers", []))
    if names != rig.damper_names:
        raise ConfigError(f"{where}: [[dampers]] {list(rig.damper_names)} but system {rig.system!r} has dampers "
                          f"{list(names)}; list one driver per damper, in the same order")
    structure_file = system.get("structure")
    if isinstance(structure_file, str):
        structure = _read_toml((spath.parent / structure_file).resolve())
        n = len(structure.get("masses_kg", []))
        if n and n != rig.n_floors:
            raise ConfigError(f"{where}: {rig.n_floors} [[floors]] but the structure of {rig.system!r} has {n}")
    _check_damper_ratings(rig, spath, system, where)
    dt = system.get("dt_s", 0.001)
    if isinstance(dt, int | float) and not math.isclose(dt * rig.rate_hz, 1.0, rel_tol=1e-9):
        raise ConfigError(f"{where}: rate_hz={rig.rate_hz} but system {rig.system!r} steps dt_s={dt}; "
                          "the plant step must equal the control period")
