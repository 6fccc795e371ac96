"""The deploy side's view of a FIS: the engine's model for checks, the engine's compiled controller.

This module is the one place the deploy path touches the FIS engine (``fis.json_format`` for the
``quakeloop-fis`` JSON, ``fis.controller.FISController`` for the compiled evaluator,
``control.fis_observer.FISObserverController`` for a FIS on observer states or forces), so a change of
the engine's API is a change here only. Artifacts carry the FIS as that JSON document; the optional
``"unit"`` key on a variable (not read by the engine) is checked against the rig when present.
"""

from __future__ import annotations

import math

from core.errors import ConfigError, DeployRejected, FISFileError
from fis.model import FIS
from runtime.controllers import Controller


def all_numbers_finite(obj: object) -> list[str]:
    """JSON paths of every NaN/inf number in obj (a FIS must have none)."""
    bad: list[str] = []

    def walk(node: object, path: str) -> None:
        if isinstance(node, float) and not math.isfinite(node):
            bad.append(path or "$")
        elif isinstance(node, dict):
            for k, v in node.items():
                walk(v, f"{path}.{k}" if path else str(k))
        elif isinstance(node, list):
            for i, v in enumerate(node):
                walk(v, f"{path}[{i}]")

    walk(obj, "")
    return bad


def parse_fis(doc: object) -> FIS:
    """The engine's validated FIS model of a JSON document; DeployRejected names the field at fault."""
    from fis.json_format import from_dict

    try:
        return from_dict(doc, source="artifact FIS")
    except FISFileError as exc:
        raise DeployRejected(f"{exc}") from None


def units(doc: dict, side: str) -> list[str]:
    """The optional ``unit`` of each input or output variable ('' when absent)."""
    return [str(v.get("unit", "")) if isinstance(v, dict) else "" for v in doc.get(side, [])]


def build_controller(doc: dict, n_dampers: int, system_name: str = "") -> Controller:
    """The FIS compiled into the engine's controller; called off the tick thread, never inside the loop."""
    return compile_controller(parse_fis(doc), n_dampers, system_name)


def compile_controller(model: FIS, n_dampers: int, system_name: str = "") -> Controller:
    """The engine's controller for a parsed FIS (the second half of build_controller).

    The thesis's accelerometer-only FIS is a ``fis.controller.FISController`` (the compiled tick runs it); any
    other (inputs on observer states or forces, switching outputs) a ``control.fis_observer.FISObserverController``
    on the rig's system model (``system_name``: a system config name or path; "" = by damper count).
    """
    try:
        if model.is_accel_only:
            from fis.controller import FISController

            return FISController(model, n_dampers, source=f"FIS {model.name!r}")
        from control.fis_observer import FISObserverController
        from sim_plant.plant import load_system

        system = load_system(system_name or ("mimo" if n_dampers == 2 else "miso"))
        return FISObserverController(model, system, source=f"FIS {model.name!r}")
    except ConfigError as exc:
        raise DeployRejected(str(exc)) from None


def warm_up(n_dampers: int) -> None:
    """Load the engine's numba kernels once (about a second of GIL-holding work on a fresh process).

    The deploy service does this at start, so the first deploy compiles nothing while the loop runs.
    """
    import numpy as np

    from runtime.deploy.standin import example_fis

    controller = build_controller(example_fis(n_outputs=n_dampers), n_dampers)
    controller.evaluate(np.zeros(3))
    controller.evaluate_batch(np.zeros((2, 3)))
