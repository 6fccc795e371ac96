"""MATLAB ``.fis`` files (the classic text format of readfis/writefis, Version=2.0).

Why care about the exact syntax: MATLAB's readfis ``eval``s most lines and splits MF lines at the
first ``=``, ``:`` and ``,`` characters, so a file it accepts has
``Name='x'`` quoting (quotes doubled inside), ``Range=[lo hi]`` and MF parameters separated by
spaces, ``MFk='name':'type',[p1 p2 ...]`` with no ``:`` or ``,`` in the names, the lines of each
[InputN]/[OutputN] section in the order Name, Range, NumMFs, MF1.., and rule lines
``i1 i2 i3, o1 (weight) : connection``. The writer emits exactly that; the reader accepts it (and is
lenient on blank lines, CRLF and extra spaces). The FIS description travels as ``%`` comment
lines before [System], which readfis skips.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import cast

from core.errors import FISFileError
from core.textfile import MAX_FIS_BYTES, read_bytes, short
from fis.model import FIS, MF, FISType, Rule, Variable, default_source

_SECTION = re.compile(r"^\[(System|Input(\d+)|Output(\d+)|Rules)\]$")
_KEYVAL = re.compile(r"^([A-Za-z][A-Za-z0-9]*)\s*=\s*(.*)$")
_MF = re.compile(r"^'((?:[^']|'')*)'\s*:\s*'((?:[^']|'')*)'\s*,\s*\[([^\]]*)\]$")
_RULE = re.compile(r"^([-+\d\s]+),([-+\d\s]+)\(\s*([^)]*)\)\s*:\s*(\d+)$")
_NAME_FORBIDDEN = re.compile(r"[:,\n\r]")


@dataclass
class _Section:
    kind: str
    line: int
    values: dict[str, tuple[str, int]] = field(default_factory=dict)
    mfs: list[tuple[int, str, int]] = field(default_factory=list)  # (MF number, text, line)
    order: list[str] = field(default_factory=list)


# ------------------------------------------------------------------------------------------------ writing

def _num(v: float) -> str:
    """Shortest round-trip text; integers without a decimal point, as MATLAB writes them."""
    v = float(v)
    return str(int(v)) if v.is_integer() and abs(v) < 1e15 else repr(v)


def _quote(text: str, where: str) -> str:
    if _NAME_FORBIDDEN.search(text):
        raise FISFileError(f"{where} {text!r} contains ':' ',' or a line break, which MATLAB's readfis cannot "
                           "parse; rename it")
    return "'" + text.replace("'", "''") + "'"


def _check_exportable(fis: FIS) -> None:
    """MATLAB's .fis has no place for an input's source or an output's switch; refuse rather than drop them."""
    for i, (var, src) in enumerate(zip(fis.inputs, fis.sources, strict=True)):
        if src != default_source(i):
            raise FISFileError(f"Input{i + 1} ({var.name!r}) reads {src!r}, which MATLAB's .fis format cannot "
                               "record; keep this FIS as .json (quakeloop-fis)")
    for j, var in enumerate(fis.outputs):
        if var.switch_threshold_V is not None:
            raise FISFileError(f"Output{j + 1} ({var.name!r}) switches at {var.switch_threshold_V:g} V, which "
                               "MATLAB's .fis format cannot record; keep this FIS as .json (quakeloop-fis)")


def dumps_fis(fis: FIS) -> str:
    """The .fis text of a validated FIS; FISFileError for one MATLAB's format cannot hold."""
    fis.validate()
    _check_exportable(fis)
    lines = [f"% {line}".rstrip() for line in fis.description.splitlines()]
    lines += [
        "[System]",
        f"Name={_quote(fis.name, 'FIS name')}",
        f"Type='{fis.type}'",
        "Version=2.0",
        f"NumInputs={fis.n_inputs}",
        f"NumOutputs={fis.n_outputs}",
        f"NumRules={fis.n_rules}",
        f"AndMethod='{fis.and_method}'",
        f"OrMethod='{fis.or_method}'",
        f"ImpMethod='{'prod' if fis.type == 'sugeno' else fis.imp_method}'",
        f"AggMethod='{'sum' if fis.type == 'sugeno' else fis.agg_method}'",
        f"DefuzzMethod='{fis.defuzz_method}'",
    ]
    for kind, variables in (("Input", fis.inputs), ("Output", fis.outputs)):
        for i, var in enumerate(variables, 1):
            lines += ["", f"[{kind}{i}]", f"Name={_quote(var.name, f'{kind}{i} name')}",
                      f"Range=[{_num(var.range[0])} {_num(var.range[1])}]", f"NumMFs={len(var.mfs)}"]
            for k, mf in enumerate(var.mfs, 1):
                params = " ".join(_num(p) for p in mf.params)
                lines.append(f"MF{k}={_quote(mf.name, f'{kind}{i} MF{k} name')}:'{mf.type}',[{params}]")
    lines += ["", "[Rules]"]
    for rule in fis.rules:
        ante = " ".join(str(k) for k in rule.antecedent)
        cons = " ".join(str(k) for k in rule.consequent)
        lines.append(f"{ante}, {cons} ({_num(rule.weight)}) : {rule.connection}")
    return "\n".join(lines) + "\n"


def save_fis(fis: FIS, path: str | Path) -> None:
    Path(path).write_text(dumps_fis(fis), encoding="utf-8")


# ------------------------------------------------------------------------------------------------ reading

def load_fis(path: str | Path) -> FIS:
    """Read and validate a MATLAB .fis file; errors name the file, line and field."""
    # MATLAB writes descriptions in the platform's code page: a non-UTF-8 byte there is not an error
    text = read_bytes(path, "FIS file", FISFileError, MAX_FIS_BYTES).decode("utf-8", errors="replace")
    return loads_fis(text, source=str(path))


def loads_fis(text: str, source: str = "<fis>") -> FIS:
    return _Parser(source).parse(text)


class _Parser:
    def __init__(self, source: str) -> None:
        self.source = source
        self.lines: dict[str, int] = {}  # "Input1", "Input1 MF2", "rule 3" -> line, for validation errors

    def fail(self, line: int, what: str) -> FISFileError:
        return FISFileError(f"{self.source}:{line}: {what}" if line else f"{self.source}: {what}")

    def parse(self, text: str) -> FIS:
        description, system, inputs, outputs, rules = self._sections(text)
        if system is None:
            raise self.fail(0, "no [System] section; a MATLAB .fis file starts with [System]")
        fis_type = self._string(system, "Type", "mamdani")
        n_in = self._int(system, "NumInputs", len(inputs))
        n_out = self._int(system, "NumOutputs", len(outputs))
        self._check_numbering("Input", inputs, n_in, system)
        self._check_numbering("Output", outputs, n_out, system)
        in_vars = [self._variable(inputs[i], f"Input{i}") for i in range(1, n_in + 1)]
        out_vars = [self._variable(outputs[j], f"Output{j}") for j in range(1, n_out + 1)]
        rule_list = self._rules(rules, n_in, n_out)
        if "NumRules" in system.values:
            n_rules = self._int(system, "NumRules", 0)
            if n_rules != len(rule_list):
                line = system.values["NumRules"][1]
                raise self.fail(line, f"NumRules={n_rules} but [Rules] has {len(rule_list)} rule lines; "
                                      "make them agree")
        sugeno = fis_type == "sugeno"
        self.lines.update({key: line for key, (_, line) in system.values.items()})
        fis = FIS(
            name=self._string(system, "Name", "Untitled"),
            type=cast(FISType, fis_type),  # FIS.validate checks it is one of them
            inputs=in_vars, outputs=out_vars, rules=rule_list,
            and_method=self._string(system, "AndMethod", "min"),
            or_method=self._string(system, "OrMethod", "max"),
            imp_method="prod" if sugeno else self._string(system, "ImpMethod", "min"),
            agg_method="sum" if sugeno else self._string(system, "AggMethod", "max"),
            defuzz_method=self._string(system, "DefuzzMethod", "wtaver" if sugeno else "centroid"),
            description="\n".join(description),
        )
        try:
            return fis.validate()
        except FISFileError as exc:
            where = re.match(r"(rule \d+|(?:In|Out)put\d+(?: MF\d+)?|[A-Za-z]+(?==))", str(exc))
            line = self.lines.get(where.group(1), 0) if where else 0
            raise self.fail(line, str(exc)) from None

    def _sections(self, text: str) -> tuple[list[str], _Section | None, dict[int, _Section], dict[int, _Section],
                                             _Section | None]:
        description: list[str] = []
        system: _Section | None = None
        rules: _Section | None = None
        inputs: dict[int, _Section] = {}
        outputs: dict[int, _Section] = {}
        current: _Section | None = None
        for lineno, raw in enumerate(text.splitlines(), 1):
            line = raw.strip()
            if line.startswith("%"):
                if system is None:
                    description.append(line[1:].removeprefix(" "))
                continue
            if not line:
                continue
            head = _SECTION.match(line)
            if head:
                current = _Section(head.group(1), lineno)
                if head.group(1) == "System":
                    system = current
                elif head.group(1) == "Rules":
                    rules = current
                else:
                    table, number = (inputs, head.group(2)) if head.group(2) else (outputs, head.group(3))
                    if int(number) in table:
                        raise self.fail(lineno, f"section [{head.group(1)}] appears twice; remove one")
                    table[int(number)] = current
                continue
            if line.startswith("["):
                raise self.fail(lineno, f"unknown section {short(line)}; use [System], [InputN], [OutputN] or [Rules]")
            if current is None:
                raise self.fail(lineno, f"{short(line)} is outside any section; put it under [System]")
            self._line(current, line, lineno)
        return description, system, inputs, outputs, rules

    def _line(self, section: _Section, line: str, lineno: int) -> None:
        if section.kind == "Rules":
            section.mfs.append((len(section.mfs) + 1, line, lineno))
            return
        kv = _KEYVAL.match(line)
        if not kv:
            raise self.fail(lineno, f"expected Key=value in [{section.kind}], got {short(line)}")
        key, value = kv.group(1), kv.group(2).strip()
        mf_key = re.fullmatch(r"MF(\d+)", key)
        if mf_key and section.kind != "System":
            section.mfs.append((int(mf_key.group(1)), value, lineno))
        elif key in section.values:
            raise self.fail(lineno, f"{key} is set twice in [{section.kind}]; keep one")
        else:
            section.values[key] = (value, lineno)
        section.order.append(key)

    def _check_numbering(self, kind: str, table: dict[int, _Section], count: int, system: _Section) -> None:
        # the count is compared before any range is built from it: Num...=100000000 must not allocate 1e8
        if count != len(table) or set(table) != set(range(1, count + 1)):
            line = system.values.get(f"Num{kind}s", ("", system.line))[1]
            found = ", ".join(f"[{kind}{k}]" for k in sorted(table)) or "none"
            raise self.fail(line, f"Num{kind}s={count} but the file has sections {found}; "
                                  f"give exactly [{kind}1]..[{kind}{count}]")

    def _string(self, section: _Section, key: str, default: str) -> str:
        if key not in section.values:
            return default
        value, line = section.values[key]
        m = re.fullmatch(r"'((?:[^']|'')*)'", value)
        if not m:
            raise self.fail(line, f"{key}={short(value)}: expected a quoted string like {key}='{default}'")
        return m.group(1).replace("''", "'")

    def _int(self, section: _Section, key: str, default: int) -> int:
        if key not in section.values:
            return default
        value, line = section.values[key]
        if not re.fullmatch(r"\d+", value):
            raise self.fail(line, f"{key}={short(value)}: expected a non-negative integer")
        return int(value)

    def _vector(self, text: str, line: int, where: str) -> list[float]:
        parts = [p for p in re.split(r"[\s,]+", text.strip()) if p]
        try:
            values = [float(p) for p in parts]
        except ValueError:
            raise self.fail(line, f"{where}: [{text}] is not a list of numbers; write e.g. [0.2 0.1]") from None
        if not all(math.isfinite(v) for v in values):
            raise self.fail(line, f"{where}: [{text}] must contain finite numbers only")
        return values

    def _variable(self, section: _Section, where: str) -> Variable:
        for key in ("Name", "Range", "NumMFs"):
            if key not in section.values:
                raise self.fail(section.line, f"[{where}] has no {key}= line; add it "
                                              "(order: Name, Range, NumMFs, MF1..)")
        range_text, range_line = section.values["Range"]
        m = re.fullmatch(r"\[([^\]]*)\]", range_text)
        rng = self._vector(m.group(1), range_line, f"[{where}] Range") if m else []
        if len(rng) != 2:
            raise self.fail(range_line, f"[{where}] Range={range_text}: expected Range=[lo hi]")
        if not rng[0] < rng[1]:
            raise self.fail(range_line, f"[{where}] Range=[{rng[0]:g} {rng[1]:g}]: need lo < hi")
        n_mf = self._int(section, "NumMFs", 0)
        numbers = [k for k, _, _ in section.mfs]
        if n_mf != len(numbers) or sorted(numbers) != list(range(1, n_mf + 1)):
            raise self.fail(section.values["NumMFs"][1], f"[{where}] NumMFs={n_mf} but MF lines are numbered "
                                                         f"{numbers}; give exactly MF1..MF{n_mf}")
        mfs = [self._mf(text, line, f"[{where}] MF{k}") for k, text, line in sorted(section.mfs)]
        self.lines[where] = section.line
        self.lines.update({f"{where} MF{k}": line for k, _, line in section.mfs})
        return Variable(self._string(section, "Name", where), (rng[0], rng[1]), mfs)

    def _mf(self, text: str, line: int, where: str) -> MF:
        m = _MF.fullmatch(text)
        if not m:
            raise self.fail(line, f"{where}={text}: expected MFk='name':'type',[p1 p2 ...]")
        name, mf_type = m.group(1).replace("''", "'"), m.group(2).replace("''", "'")
        params = self._vector(m.group(3), line, where)
        return MF(name, mf_type, tuple(params))

    def _rules(self, section: _Section | None, n_in: int, n_out: int) -> list[Rule]:
        if section is None:
            return []
        rules = []
        for r, text, line in section.mfs:
            self.lines[f"rule {r}"] = line
            m = _RULE.fullmatch(text)
            if not m:
                raise self.fail(line, f"rule line {short(text)}: expected 'i1 ... in, o1 ... om (weight) : 1|2'")
            ante = [int(t) for t in m.group(1).split()]
            cons = [int(t) for t in m.group(2).split()]
            if len(ante) != n_in or len(cons) != n_out:
                raise self.fail(line, f"rule line {short(text)} has {len(ante)} input and {len(cons)} output indices; "
                                      f"the FIS has {n_in} inputs and {n_out} outputs")
            try:
                weight = float(m.group(3))
            except ValueError:
                raise self.fail(line, f"rule weight ({m.group(3)}) is not a number") from None
            rules.append(Rule(tuple(ante), tuple(cons), weight, int(m.group(4))))
        return rules
