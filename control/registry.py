"""Controller names and files -> objects: the baselines by name or TOML, everything else as before.

``clipped-optimal``, ``skyhook`` and ``lyapunov`` read ``configs/controllers/<law>_<system>.toml``
when it exists (e.g. ``clipped_optimal_miso.toml``, the weights picked on the training quake), else
the law's defaults; a ``.toml`` path names its law with ``law = "..."``. A FIS file whose inputs read
observer states or forces, or whose outputs switch, is a ``control.fis_observer.FISObserverController``
(it needs the system's model); any other spec (passive, a voltage, the thesis's accelerometer-only FIS)
goes to ``runtime.controllers.make_controller``.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, TypeVar

from control.base import ObserverController
from control.clipped_optimal import ClippedOptimal, LQRWeights
from control.lyapunov import Lyapunov
from control.observer import ObserverConfig
from control.skyhook import Skyhook
from core.errors import ConfigError
from core.textfile import read_toml
from runtime.controllers import V_MAX_DEFAULT, Controller, make_controller
from sim_plant.plant import CONFIG_DIR, System

if TYPE_CHECKING:
    from _typeshed import DataclassInstance

    from control.fis_observer import FISObserverController

#: a config section's dataclass (ObserverConfig, LQRWeights)
SectionT = TypeVar("SectionT", bound="DataclassInstance")

CONTROLLERS_DIR = CONFIG_DIR / "controllers"
LAWS = ("clipped-optimal", "skyhook", "lyapunov")
_SECTIONS = {"clipped-optimal": {"observer", "lqr"}, "skyhook": {"observer", "skyhook"}, "lyapunov": {"observer"}}


def law_config_path(law: str, system: System) -> Path | None:
    """The shipped config of a law for this system, if any."""
    path = CONTROLLERS_DIR / f"{law.replace('-', '_')}_{system.name}.toml"
    return path if path.is_file() else None


def _section(data: dict, key: str, cls: type[SectionT], where: str) -> SectionT:
    values = data.get(key, {})
    if not isinstance(values, dict):
        raise ConfigError(f"{where}: [{key}] must be a table")
    known = set(cls.__dataclass_fields__)
    unknown = set(values) - known
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {sorted(unknown)} in [{key}]; known: {sorted(known)}")
    try:
        numbers = {k: float(v) for k, v in values.items()}
    except (TypeError, ValueError):
        raise ConfigError(f"{where}: [{key}] values must be numbers") from None
    try:
        return cls(**numbers)
    except ConfigError as exc:
        raise ConfigError(f"{where}: {exc}") from None


def _read(path: Path) -> dict:
    return read_toml(path, "controller config")


def law_from_config(data: dict, system: System, where: str, law: str | None = None) -> ObserverController:
    """Build a baseline from a parsed config (keys: law, v_max_V, [observer], [lqr], [skyhook])."""
    law = law or data.get("law")
    if law not in LAWS:
        raise ConfigError(f"{where}: law={law!r}; choose one of {', '.join(LAWS)}")
    known = {"law", "v_max_V", "description", "system"} | _SECTIONS[law]
    unknown = set(data) - known
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {sorted(unknown)}; known keys for {law}: {sorted(known)}")
    v_max = float(data.get("v_max_V", V_MAX_DEFAULT))
    if not 0 < v_max <= V_MAX_DEFAULT:
        raise ConfigError(f"{where}: v_max_V={v_max} must be in (0, {V_MAX_DEFAULT}] V")
    observer = _section(data, "observer", ObserverConfig, where)
    if law == "clipped-optimal":
        weights = _section(data, "lqr", LQRWeights, where)
        return ClippedOptimal(system, v_max, weights, observer)
    if law == "skyhook":
        sky = data.get("skyhook", {})
        if set(sky) - {"leak_Hz"}:
            raise ConfigError(f"{where}: [skyhook] knows only leak_Hz")
        return Skyhook(system, v_max, float(sky.get("leak_Hz", 0.1)), observer)
    return Lyapunov(system, v_max, observer)


def build_controller(spec: str, system: System) -> Controller:
    """A controller for system from a law name, a law .toml, or anything make_controller knows."""
    if spec in LAWS:
        path = law_config_path(spec, system)
        data = _read(path) if path is not None else {}
        return law_from_config(data, system, str(path or spec), law=spec)
    if spec.endswith(".toml"):
        return law_from_config(_read(Path(spec)), system, spec)
    if spec.endswith((".json", ".fis")):
        fis_controller = sourced_fis_controller(spec, system)
        if fis_controller is not None:
            return fis_controller
    return make_controller(spec, system.n_dampers)


def sourced_fis_controller(path: str | Path, system: System) -> FISObserverController | None:
    """The FIS file's controller when it is not the thesis's accelerometer-only form, else None."""
    import fis as fis_files
    from control.fis_observer import FISObserverController

    model = fis_files.load(path)
    if model.is_accel_only:
        return None  # the compiled tick's FISController, as make_controller builds it
    return FISObserverController(model, system, source=str(path))
