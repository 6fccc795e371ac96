"""The FIS as plain data: variables, membership functions, rules and the inference operators.

Conventions follow MATLAB's Fuzzy Logic Toolbox so ``.fis`` files map one to one:

* MF parameter orders: gaussmf ``[sigma c]``, gbellmf ``[a b c]``, trimf ``[a b c]``,
  trapmf ``[a b c d]``; Sugeno outputs ``constant [c]`` and ``linear [a1 ... an c]``
  (``z = a1 x1 + ... + an xn + c``).
* Rule indices are 1-based MF numbers per input / output; ``0`` = don't care (input) or
  "rule does not act on this output"; a negative index ``-k`` means NOT MF k (``1 - mu``).
* ``connection`` 1 = AND, 2 = OR; ``weight`` in [0, 1] scales the rule's firing strength.

Beyond MATLAB's format (quakeloop-fis JSON only): an input's ``source`` says what it reads
(``accel:N``, ``drift:N``, ``drift_vel:N``, ``force:X``; absent = floor i+1's acceleration, the thesis's
accelerometer-only FLC), an output's ``switch_threshold_V`` turns it into an on/off command, and
``FIS.observer`` sets the Kalman filter's noise levels for the observer-state sources.

The data model never evaluates anything; ``fis.compiled.compile_fis`` turns it into arrays.
``FIS.validate()`` raises ``FISFileError`` naming the field at fault, so loaders call it last.
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal

from core.errors import FISFileError

FISType = Literal["mamdani", "sugeno"]

#: input-capable MF types and their parameter counts
INPUT_MF_TYPES: dict[str, int] = {"gaussmf": 2, "gbellmf": 3, "trimf": 3, "trapmf": 4}
#: Sugeno output MF types (linear takes n_inputs + 1 parameters)
SUGENO_MF_TYPES = ("constant", "linear")

AND_METHODS = ("min", "prod")
OR_METHODS = ("max", "probor")
IMP_METHODS = ("min", "prod")
AGG_METHODS = ("max", "sum")
MAMDANI_DEFUZZ = ("centroid", "bisector", "mom", "som", "lom")
SUGENO_DEFUZZ = ("wtaver", "wtsum")

#: what an input can read: floor N's absolute acceleration (m/s^2), story N's drift (m) or drift velocity (m/s)
#: as the observer estimates them, damper X's measured force (N)
SOURCE_KINDS = ("accel", "drift", "drift_vel", "force")
_SOURCE_RE = re.compile(r"^(accel|drift|drift_vel):([1-9][0-9]*)$|^force:([A-Z])$")
#: the observer's settings a FIS may carry (m/s^2; control.observer.ObserverConfig's fields)
OBSERVER_KEYS = ("ground_accel_std_mps2", "sensor_noise_std_mps2")


def default_source(i: int) -> str:
    """Input i (0-based) without a source reads floor i+1's acceleration: the thesis's FLC."""
    return f"accel:{i + 1}"


def parse_source(text: str) -> tuple[str, int | str]:
    """``"drift_vel:2"`` -> ``("drift_vel", 2)``, ``"force:A"`` -> ``("force", "A")``; FISFileError otherwise."""
    m = _SOURCE_RE.match(text) if isinstance(text, str) else None
    if m is None:
        raise FISFileError(f"source {text!r} is not known; use accel:N, drift:N, drift_vel:N (N = 1, 2, ...) "
                           "or force:X (X = a damper letter, e.g. force:A)")
    if m.group(3):
        return "force", m.group(3)
    return m.group(1), int(m.group(2))


@dataclass
class MF:
    """One membership function: ``type`` is a MATLAB name, ``params`` in MATLAB order."""

    name: str
    type: str
    params: tuple[float, ...]

    def __post_init__(self) -> None:
        self.params = tuple(float(p) for p in self.params)


@dataclass
class Variable:
    """An input or output variable: a universe ``range = (lo, hi)`` and its MFs.

    ``source`` (inputs only): what the input reads, see ``SOURCE_KINDS``; None = the default
    ``accel:<i+1>``. ``switch_threshold_V`` (outputs only): the command is the range's upper end when the
    FIS output is >= the threshold, else the lower end; None = the FIS output itself.
    """

    name: str
    range: tuple[float, float]
    mfs: list[MF] = field(default_factory=list)
    source: str | None = None
    switch_threshold_V: float | None = None

    def __post_init__(self) -> None:
        self.range = (float(self.range[0]), float(self.range[1]))
        if self.switch_threshold_V is not None:
            self.switch_threshold_V = float(self.switch_threshold_V)


@dataclass
class Rule:
    """``antecedent[i]`` / ``consequent[j]``: signed 1-based MF indices (0 = don't care)."""

    antecedent: tuple[int, ...]
    consequent: tuple[int, ...]
    weight: float = 1.0
    connection: int = 1  # 1 = AND, 2 = OR (MATLAB codes)

    def __post_init__(self) -> None:
        self.antecedent = tuple(int(k) for k in self.antecedent)
        self.consequent = tuple(int(k) for k in self.consequent)
        self.weight = float(self.weight)
        self.connection = int(self.connection)


@dataclass
class FIS:
    """A Mamdani or Sugeno fuzzy inference system (MATLAB defaults for every operator)."""

    name: str
    type: FISType
    inputs: list[Variable]
    outputs: list[Variable]
    rules: list[Rule]
    and_method: str = "min"
    or_method: str = "max"
    imp_method: str = "min"
    agg_method: str = "max"
    defuzz_method: str = "centroid"
    description: str = ""
    observer: dict[str, float] | None = None

    @property
    def sources(self) -> list[str]:
        """What each input reads, defaults filled in (``accel:<i+1>``)."""
        return [v.source if v.source is not None else default_source(i) for i, v in enumerate(self.inputs)]

    @property
    def switches(self) -> bool:
        """True when any output is an on/off command."""
        return any(v.switch_threshold_V is not None for v in self.outputs)

    @property
    def is_accel_only(self) -> bool:
        """The thesis's form: input i reads floor i+1's acceleration and every output is the FIS output itself."""
        return self.sources == [default_source(i) for i in range(self.n_inputs)] and not self.switches

    @property
    def needs_observer(self) -> bool:
        """True when an input reads a drift or a drift velocity (the Kalman filter's estimate)."""
        return any(parse_source(s)[0] in ("drift", "drift_vel") for s in self.sources)

    @property
    def n_inputs(self) -> int:
        return len(self.inputs)

    @property
    def n_outputs(self) -> int:
        return len(self.outputs)

    @property
    def n_rules(self) -> int:
        return len(self.rules)

    @property
    def sugeno_order(self) -> int | None:
        """0 when every output MF is constant, 1 when any is linear, None for Mamdani."""
        if self.type != "sugeno":
            return None
        return 1 if any(mf.type == "linear" for v in self.outputs for mf in v.mfs) else 0

    def validate(self) -> FIS:
        """Raise FISFileError naming the first inconsistent field; returns self for chaining."""
        if self.type not in ("mamdani", "sugeno"):
            raise FISFileError(f"Type={self.type!r}: use 'mamdani' or 'sugeno'")
        _check_choice("AndMethod", self.and_method, AND_METHODS)
        _check_choice("OrMethod", self.or_method, OR_METHODS)
        _check_choice("ImpMethod", self.imp_method, IMP_METHODS)
        _check_choice("AggMethod", self.agg_method, AGG_METHODS)
        defuzz = MAMDANI_DEFUZZ if self.type == "mamdani" else SUGENO_DEFUZZ
        _check_choice("DefuzzMethod", self.defuzz_method, defuzz)
        if not self.inputs:
            raise FISFileError("the FIS has no inputs; add at least one [Input1] section")
        if not self.outputs:
            raise FISFileError("the FIS has no outputs; add at least one [Output1] section")
        for i, var in enumerate(self.inputs, 1):
            _check_variable(f"Input{i}", var)
            _check_source(f"Input{i}", var)
            for k, mf in enumerate(var.mfs, 1):
                _check_input_mf(f"Input{i} MF{k} ({mf.name!r})", mf)
        for j, var in enumerate(self.outputs, 1):
            _check_variable(f"Output{j}", var)
            _check_switch(f"Output{j}", var)
            for k, mf in enumerate(var.mfs, 1):
                where = f"Output{j} MF{k} ({mf.name!r})"
                if self.type == "mamdani":
                    _check_input_mf(where, mf)
                else:
                    _check_sugeno_mf(where, mf, self.n_inputs)
        if not self.rules:
            raise FISFileError("the FIS has no rules; add lines to the [Rules] section")
        for r, rule in enumerate(self.rules, 1):
            self._check_rule(r, rule)
        _check_observer(self.observer)
        return self

    def _check_rule(self, r: int, rule: Rule) -> None:
        where = f"rule {r}"
        if len(rule.antecedent) != self.n_inputs:
            raise FISFileError(f"{where}: {len(rule.antecedent)} antecedent indices for {self.n_inputs} inputs; "
                               "give one MF index (0 = don't care) per input")
        if len(rule.consequent) != self.n_outputs:
            raise FISFileError(f"{where}: {len(rule.consequent)} consequent indices for {self.n_outputs} outputs; "
                               "give one MF index (0 = none) per output")
        for i, k in enumerate(rule.antecedent):
            n_mf = len(self.inputs[i].mfs)
            if abs(k) > n_mf:
                raise FISFileError(f"{where}: input {i + 1} refers to MF {k} but Input{i + 1} has {n_mf} MFs")
        for j, k in enumerate(rule.consequent):
            n_mf = len(self.outputs[j].mfs)
            if abs(k) > n_mf:
                raise FISFileError(f"{where}: output {j + 1} refers to MF {k} but Output{j + 1} has {n_mf} MFs")
            if k < 0 and self.type == "sugeno":
                raise FISFileError(f"{where}: negated consequent {k} is not allowed in a Sugeno FIS")
        if not (math.isfinite(rule.weight) and 0.0 <= rule.weight <= 1.0):
            raise FISFileError(f"{where}: weight {rule.weight} must be in [0, 1]")
        if rule.connection not in (1, 2):
            raise FISFileError(f"{where}: connection {rule.connection} must be 1 (AND) or 2 (OR)")


def _check_choice(field_name: str, value: str, allowed: tuple[str, ...]) -> None:
    if value not in allowed:
        raise FISFileError(f"{field_name}={value!r} is not supported; use one of {', '.join(allowed)}")


#: the largest universe bound accepted: far beyond any physical range in SI units, far below float overflow
MAX_UNIVERSE = 1e9


def _check_variable(where: str, var: Variable) -> None:
    lo, hi = var.range
    if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
        raise FISFileError(f"{where} ({var.name!r}) Range=[{lo:g} {hi:g}]: need finite lo < hi")
    if max(abs(lo), abs(hi)) > MAX_UNIVERSE:  # hi - lo, grid sums and centroids overflow to inf/NaN
        raise FISFileError(f"{where} ({var.name!r}) Range=[{lo:g} {hi:g}]: |lo| and |hi| must be <= "
                           f"{MAX_UNIVERSE:g} (a physical quantity's range in its unit)")
    if not var.mfs:
        raise FISFileError(f"{where} ({var.name!r}) has no membership functions; set NumMFs >= 1 and add MF1=...")


def _check_source(where: str, var: Variable) -> None:
    if var.switch_threshold_V is not None:
        raise FISFileError(f"{where} ({var.name!r}): an input cannot switch; put the threshold on an output")
    if var.source is None:
        return
    try:
        parse_source(var.source)
    except FISFileError as exc:
        raise FISFileError(f"{where} ({var.name!r}): {exc}") from None


def _check_switch(where: str, var: Variable) -> None:
    if var.source is not None:
        raise FISFileError(f"{where} ({var.name!r}): an output has no source; sources belong on inputs")
    t = var.switch_threshold_V
    if t is None:
        return
    lo, hi = var.range
    if not (math.isfinite(t) and lo <= t <= hi):
        raise FISFileError(f"{where} ({var.name!r}) switch threshold {t:g} V must be a finite number inside the "
                           f"output range [{lo:g}, {hi:g}] V")


def _check_observer(observer: dict[str, float] | None) -> None:
    if observer is None:
        return
    if not isinstance(observer, dict):
        raise FISFileError("observer must be an object with " + " and ".join(OBSERVER_KEYS))
    unknown = sorted(set(observer) - set(OBSERVER_KEYS))
    if unknown:
        raise FISFileError(f"observer: unknown key(s) {unknown}; known: {', '.join(OBSERVER_KEYS)}")
    for key, value in observer.items():
        ok = isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value) and value > 0
        if not ok:
            raise FISFileError(f"observer.{key}={value!r} must be a positive number (m/s^2)")


def _check_params(where: str, mf: MF, count: int) -> None:
    if len(mf.params) != count:
        raise FISFileError(f"{where}: {mf.type} takes {count} parameters, got {len(mf.params)}")
    if not all(math.isfinite(p) for p in mf.params):
        raise FISFileError(f"{where}: parameters {list(mf.params)} must all be finite")


def _check_input_mf(where: str, mf: MF) -> None:
    if mf.type not in INPUT_MF_TYPES:
        raise FISFileError(f"{where}: MF type {mf.type!r} is not supported here; use one of "
                           f"{', '.join(INPUT_MF_TYPES)}")
    _check_params(where, mf, INPUT_MF_TYPES[mf.type])
    p = mf.params
    if mf.type == "gaussmf" and p[0] <= 0:
        raise FISFileError(f"{where}: gaussmf [sigma c] needs sigma > 0, got sigma={p[0]:g}")
    if mf.type == "gbellmf" and (p[0] == 0 or p[1] <= 0):
        raise FISFileError(f"{where}: gbellmf [a b c] needs a != 0 and b > 0, got a={p[0]:g}, b={p[1]:g}")
    if mf.type == "trimf" and not p[0] <= p[1] <= p[2]:
        raise FISFileError(f"{where}: trimf [a b c] needs a <= b <= c, got {list(p)}")
    if mf.type == "trapmf" and not p[0] <= p[1] <= p[2] <= p[3]:
        raise FISFileError(f"{where}: trapmf [a b c d] needs a <= b <= c <= d, got {list(p)}")
    if mf.type in ("trimf", "trapmf") and p[0] == p[-1]:
        raise FISFileError(f"{where}: {mf.type} {list(p)} has zero width; spread its feet apart")


def _check_sugeno_mf(where: str, mf: MF, n_inputs: int) -> None:
    if mf.type == "constant":
        _check_params(where, mf, 1)
    elif mf.type == "linear":
        _check_params(where, mf, n_inputs + 1)
    else:
        raise FISFileError(f"{where}: Sugeno output MF type {mf.type!r} is not supported; use constant or linear")


def thesis_shape(in_centres: Sequence[Sequence[float]], in_sigmas: Sequence[Sequence[float]],
                 out_centres: Sequence[Sequence[float]], out_sigmas: Sequence[Sequence[float]],
                 in_range: tuple[float, float] = (-1.0, 1.0), out_range: tuple[float, float] = (0.0, 1.2),
                 name: str = "flc", in_names: Sequence[str] | None = None,
                 out_names: Sequence[str] | None = None) -> FIS:
    """The thesis controller's shape from its genes: rule r has its own Gaussian on every variable.

    ``in_centres[r][i]`` / ``in_sigmas[r][i]`` for input i of rule r, ``out_centres[r][j]`` / ``out_sigmas[r][j]``
    for output j; Mamdani, AND = min, implication = min, aggregation = max, centroid (MATLAB defaults).
    """
    n_rules, n_in, n_out = len(in_centres), len(in_centres[0]), len(out_centres[0])
    in_names = list(in_names) if in_names else [f"accel{i + 1}" for i in range(n_in)]
    out_names = list(out_names) if out_names else [f"volt{j + 1}" for j in range(n_out)]
    inputs = [Variable(in_names[i], in_range, [MF(f"mf{r + 1}", "gaussmf", (in_sigmas[r][i], in_centres[r][i]))
                                               for r in range(n_rules)]) for i in range(n_in)]
    outputs = [Variable(out_names[j], out_range, [MF(f"mf{r + 1}", "gaussmf", (out_sigmas[r][j], out_centres[r][j]))
                                                  for r in range(n_rules)]) for j in range(n_out)]
    rules = [Rule((r + 1,) * n_in, (r + 1,) * n_out) for r in range(n_rules)]
    return FIS(name, "mamdani", inputs, outputs, rules)
