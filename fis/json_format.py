"""The native FIS file: versioned JSON (``{"format": "quakeloop-fis", "version": 1, ...}``).

Why a native format next to MATLAB's: JSON carries a description, is diffable and needs no custom
parser. The fields mirror ``fis.model`` one to one (rule indices keep MATLAB's signed 1-based
convention, 0 = don't care); every error names the JSON path at fault.

Optional keys (absent = the thesis's accelerometer-only FLC): an input's ``"source"`` (``"accel:N"``,
``"drift:N"``, ``"drift_vel:N"``, ``"force:X"``), an output's ``"switch": {"threshold_V": t}`` and the
top-level ``"observer": {"ground_accel_std_mps2": .., "sensor_noise_std_mps2": ..}``.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any, Literal, cast, overload

from core.errors import FISFileError
from core.textfile import MAX_FIS_BYTES, read_text, short
from fis.model import FIS, MF, OBSERVER_KEYS, FISType, Rule, Variable, parse_source

FORMAT_NAME = "quakeloop-fis"
FORMAT_VERSION = 1
_CONNECTIONS = {"and": 1, "or": 2}


def to_dict(fis: FIS) -> dict[str, Any]:
    """The JSON document of a FIS (plain lists and numbers)."""
    doc: dict[str, Any] = {
        "format": FORMAT_NAME,
        "version": FORMAT_VERSION,
        "name": fis.name,
        "type": fis.type,
        "description": fis.description,
        "and_method": fis.and_method,
        "or_method": fis.or_method,
        "imp_method": fis.imp_method,
        "agg_method": fis.agg_method,
        "defuzz_method": fis.defuzz_method,
        "inputs": [_variable_dict(v) for v in fis.inputs],
        "outputs": [_variable_dict(v) for v in fis.outputs],
        "rules": [{"if": list(r.antecedent), "then": list(r.consequent), "weight": r.weight,
                   "connection": "and" if r.connection == 1 else "or"} for r in fis.rules],
    }
    if fis.observer is not None:
        doc["observer"] = dict(fis.observer)
    return doc


def _variable_dict(var: Variable) -> dict[str, Any]:
    doc: dict[str, Any] = {"name": var.name, "range": list(var.range)}
    if var.source is not None:
        doc["source"] = var.source
    if var.switch_threshold_V is not None:
        doc["switch"] = {"threshold_V": var.switch_threshold_V}
    doc["mfs"] = [{"name": mf.name, "type": mf.type, "params": list(mf.params)} for mf in var.mfs]
    return doc


def dumps_json(fis: FIS) -> str:
    """JSON text, one rule per line kept readable by a 2-space indent."""
    return json.dumps(to_dict(fis), indent=2) + "\n"


def save_json(fis: FIS, path: str | Path) -> None:
    fis.validate()
    Path(path).write_text(dumps_json(fis), encoding="utf-8")


def load_json(path: str | Path) -> FIS:
    """Read and validate a quakeloop-fis JSON file."""
    text = read_text(path, "FIS file", FISFileError, MAX_FIS_BYTES)
    return loads_json(text, source=str(path))


def loads_json(text: str, source: str = "<json>") -> FIS:
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        raise FISFileError(f"{source}:{exc.lineno}:{exc.colno}: invalid JSON ({exc.msg})") from exc
    except RecursionError:
        raise FISFileError(f"{source}: JSON nested too deeply; a FIS file is a few levels deep") from None
    except ValueError as exc:  # e.g. an integer of more digits than Python converts (sys.get_int_max_str_digits)
        raise FISFileError(f"{source}: invalid JSON number ({str(exc)[:80]}); use ordinary numbers") from None
    return from_dict(doc, source)


def from_dict(doc: Any, source: str = "<json>") -> FIS:
    """Build and validate a FIS from a parsed JSON document; errors name the JSON path."""
    if not isinstance(doc, dict):
        raise FISFileError(f"{source}: top level must be an object with \"format\": \"{FORMAT_NAME}\"")
    if doc.get("format") != FORMAT_NAME:
        raise FISFileError(f"{source}: \"format\" is {short(doc.get('format'))}; expected \"{FORMAT_NAME}\" "
                           "(MATLAB files use the .fis extension)")
    if doc.get("version") != FORMAT_VERSION:
        raise FISFileError(f"{source}: \"version\" {short(doc.get('version'))} is not supported; this reader knows "
                           f"version {FORMAT_VERSION}")
    reader = _Reader(source)
    fis = FIS(
        name=reader.string(doc, "name", "fis"),
        type=cast(FISType, reader.string(doc, "type")),  # FIS.validate checks it is one of them
        inputs=[reader.variable(v, f"inputs[{i}]", "input") for i, v in enumerate(reader.array(doc, "inputs"))],
        outputs=[reader.variable(v, f"outputs[{i}]", "output") for i, v in enumerate(reader.array(doc, "outputs"))],
        rules=[reader.rule(r, f"rules[{i}]") for i, r in enumerate(reader.array(doc, "rules"))],
        and_method=reader.string(doc, "and_method", "min"),
        or_method=reader.string(doc, "or_method", "max"),
        imp_method=reader.string(doc, "imp_method", "min"),
        agg_method=reader.string(doc, "agg_method", "max"),
        defuzz_method=reader.string(doc, "defuzz_method", "centroid" if doc.get("type") == "mamdani" else "wtaver"),
        description=reader.string(doc, "description", ""),
        observer=reader.observer(doc),
    )
    try:
        return fis.validate()
    except FISFileError as exc:
        raise FISFileError(f"{source}: {exc}") from None


class _Reader:
    """Typed field access that names the JSON path on error."""

    def __init__(self, source: str) -> None:
        self.source = source

    def fail(self, where: str, what: str) -> FISFileError:
        return FISFileError(f"{self.source}: {where}: {what}")

    def field(self, obj: Any, key: str, where: str) -> Any:
        if not isinstance(obj, dict):
            raise self.fail(where, "must be an object")
        if key not in obj:
            raise self.fail(f"{where}.{key}" if where else key, "missing; add it")
        return obj[key]

    def string(self, obj: dict[str, Any], key: str, default: str | None = None, where: str = "") -> str:
        if default is not None and key not in obj:
            return default
        value = self.field(obj, key, where)
        if not isinstance(value, str):
            raise self.fail(f"{where}.{key}" if where else key, f"must be a string, got {short(value)}")
        return value

    def array(self, obj: dict[str, Any], key: str, where: str = "") -> list[Any]:
        value = self.field(obj, key, where)
        if not isinstance(value, list):
            raise self.fail(f"{where}.{key}" if where else key, "must be a list")
        return value

    @overload
    def numbers(self, obj: dict[str, Any], key: str, where: str, integer: Literal[True]) -> list[int]: ...

    @overload
    def numbers(self, obj: dict[str, Any], key: str, where: str, integer: Literal[False] = False) -> list[float]: ...

    def numbers(self, obj: dict[str, Any], key: str, where: str, integer: bool = False) -> list[int] | list[float]:
        values = self.array(obj, key, where)
        for j, v in enumerate(values):
            ok = isinstance(v, int) if integer else isinstance(v, int | float)
            if isinstance(v, bool) or not ok or (not integer and not math.isfinite(v)):
                kind = "an integer" if integer else "a finite number"
                raise self.fail(f"{where}.{key}[{j}]", f"must be {kind}, got {short(v)}")
        return values

    def number(self, value: Any, where: str, what: str) -> float:
        if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
            raise self.fail(where, f"must be {what}, got {short(value)}")
        return float(value)

    def variable(self, obj: Any, where: str, side: str) -> Variable:
        rng = self.numbers(obj, "range", where)
        if len(rng) != 2:
            raise self.fail(f"{where}.range", f"must be [lo, hi], got {rng}")
        mfs = []
        for k, m in enumerate(self.array(obj, "mfs", where)):
            w = f"{where}.mfs[{k}]"
            mfs.append(MF(self.string(m, "name", f"mf{k + 1}", w) if isinstance(m, dict) else "",
                          self.string(m, "type", where=w), tuple(self.numbers(m, "params", w))))
        var = Variable(self.string(obj, "name", where=where), (rng[0], rng[1]), mfs)
        if side == "input":
            if "switch" in obj:
                raise self.fail(f"{where}.switch", "an input cannot switch; put \"switch\" on an output")
            var.source = self.input_source(obj, where)
        else:
            if "source" in obj:
                raise self.fail(f"{where}.source", "an output has no source; \"source\" belongs on inputs")
            var.switch_threshold_V = self.switch(obj, where, var.range)
        return var

    def input_source(self, obj: dict[str, Any], where: str) -> str | None:
        if "source" not in obj:
            return None
        value = obj["source"]
        if not isinstance(value, str):
            raise self.fail(f"{where}.source", f"must be a string like \"drift_vel:1\", got {short(value)}")
        try:
            parse_source(value)
        except FISFileError as exc:
            raise self.fail(f"{where}.source", str(exc)) from None
        return value

    def switch(self, obj: dict[str, Any], where: str, rng: tuple[float, float]) -> float | None:
        if "switch" not in obj:
            return None
        w = f"{where}.switch"
        spec = obj["switch"]
        if not isinstance(spec, dict) or set(spec) != {"threshold_V"}:
            raise self.fail(w, f"must be {{\"threshold_V\": t}}, got {short(spec)}")
        t = self.number(spec["threshold_V"], f"{w}.threshold_V", "a finite number of volts")
        if not rng[0] <= t <= rng[1]:
            raise self.fail(f"{w}.threshold_V", f"{t:g} V is outside the output range [{rng[0]:g}, {rng[1]:g}] V; "
                                                "pick a threshold inside it")
        return t

    def observer(self, doc: dict[str, Any]) -> dict[str, float] | None:
        if "observer" not in doc:
            return None
        obs = doc["observer"]
        if not isinstance(obs, dict):
            raise self.fail("observer", f"must be an object with keys {', '.join(OBSERVER_KEYS)}")
        unknown = sorted(set(obs) - set(OBSERVER_KEYS))
        if unknown:
            raise self.fail("observer", f"unknown key(s) {unknown}; known: {', '.join(OBSERVER_KEYS)}")
        values = {k: self.number(v, f"observer.{k}", "a positive number (m/s^2)") for k, v in obs.items()}
        for k, v in values.items():
            if v <= 0:
                raise self.fail(f"observer.{k}", f"must be a positive number (m/s^2), got {v:g}")
        return values

    def rule(self, obj: Any, where: str) -> Rule:
        antecedent = self.numbers(obj, "if", where, integer=True)
        consequent = self.numbers(obj, "then", where, integer=True)
        weight = obj.get("weight", 1.0)
        if isinstance(weight, bool) or not isinstance(weight, int | float):
            raise self.fail(f"{where}.weight", f"must be a number in [0, 1], got {short(weight)}")
        connection = obj.get("connection", "and")
        if not isinstance(connection, str) or connection not in _CONNECTIONS:
            raise self.fail(f"{where}.connection", f"must be \"and\" or \"or\", got {short(connection)}")
        return Rule(tuple(antecedent), tuple(consequent), float(weight), _CONNECTIONS[connection])
