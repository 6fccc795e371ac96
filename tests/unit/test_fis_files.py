"""FIS files: native JSON and MATLAB .fis round trips, the exact readfis syntax, and errors naming the line."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

import fis as fis_files
from core.errors import FISFileError
from fis.json_format import dumps_json, from_dict, loads_json, to_dict
from fis.matlab_fis import dumps_fis, loads_fis
from fis.model import FIS, MF, Rule, Variable

CONTROLLERS = Path(__file__).resolve().parents[2] / "configs" / "controllers"


def _random_mf(rng: np.random.Generator, name: str) -> MF:
    kind = rng.choice(["gaussmf", "gbellmf", "trimf", "trapmf"])
    if kind == "gaussmf":
        return MF(name, "gaussmf", (rng.uniform(0.01, 0.5), rng.uniform(-1, 1)))
    if kind == "gbellmf":
        return MF(name, "gbellmf", (rng.uniform(0.05, 0.5), rng.uniform(0.5, 3), rng.uniform(-1, 1)))
    feet = np.sort(rng.uniform(-1.5, 1.5, 4 if kind == "trapmf" else 3))
    return MF(name, str(kind), tuple(feet))


def random_fis(rng: np.random.Generator, sugeno: bool = False) -> FIS:
    """Every feature the formats carry: all MF types, negation, don't care, weights, OR, odd floats."""
    n_in, n_out = int(rng.integers(1, 4)), int(rng.integers(1, 3))
    inputs = [Variable(f"in {i}'s", (-1.0, 1.0 + rng.random()), [_random_mf(rng, f"m{k}") for k in range(3)])
              for i in range(n_in)]
    if sugeno:
        outputs = [Variable(f"out{j}", (-5.0, 5.0), [MF("c", "constant", (rng.normal(),)),
                                                     MF("l", "linear", tuple(rng.normal(size=n_in + 1)))])
                   for j in range(n_out)]
    else:
        outputs = [Variable(f"out{j}", (0.0, 1.2), [_random_mf(rng, f"o{k}") for k in range(4)])
                   for j in range(n_out)]
    n_out_mf = 2 if sugeno else 4
    rules = []
    for _ in range(6):
        ante = tuple(int(rng.integers(-3, 4)) for _ in range(n_in))
        cons = tuple(int(rng.integers(0 if sugeno else -n_out_mf, n_out_mf + 1)) for _ in range(n_out))
        weight = float(rng.choice([1.0, rng.random()]))
        rules.append(Rule(ante, cons, weight=weight, connection=int(rng.integers(1, 3))))
    ops = {"and_method": str(rng.choice(["min", "prod"])), "or_method": str(rng.choice(["max", "probor"]))}
    if sugeno:
        return FIS("sug", "sugeno", inputs, outputs, rules, imp_method="prod", agg_method="sum",
                   defuzz_method=str(rng.choice(["wtaver", "wtsum"])), description="line one\n  indented two", **ops)
    return FIS("mam", "mamdani", inputs, outputs, rules, imp_method=str(rng.choice(["min", "prod"])),
               agg_method=str(rng.choice(["max", "sum"])),
               defuzz_method=str(rng.choice(["centroid", "bisector", "mom", "som", "lom"])),
               description="a description", **ops)


@pytest.mark.parametrize("sugeno", [False, True])
def test_json_and_fis_round_trip_exactly(sugeno: bool, tmp_path: Path) -> None:
    rng = np.random.default_rng(3 + sugeno)
    for n in range(20):
        fis = random_fis(rng, sugeno).validate()
        assert loads_json(dumps_json(fis)) == fis
        assert loads_fis(dumps_fis(fis)) == fis
        for ext in (".json", ".fis"):
            path = tmp_path / f"f{n}{ext}"
            fis_files.save(fis, path)
            assert fis_files.load(path) == fis


def test_written_fis_follows_readfis_syntax() -> None:
    fis = random_fis(np.random.default_rng(11))
    lines = dumps_fis(fis).splitlines()
    start = lines.index("[System]")
    assert all(line.startswith("%") for line in lines[:start])  # description: comments readfis skips
    assert lines[start + 1:start + 4] == [f"Name='{fis.name}'", "Type='mamdani'", "Version=2.0"]
    assert f"NumInputs={fis.n_inputs}" in lines and f"NumRules={fis.n_rules}" in lines
    for i, var in enumerate(fis.inputs, 1):
        k = lines.index(f"[Input{i}]")
        assert lines[k + 1] == "Name='" + var.name.replace("'", "''") + "'"  # quotes doubled
        assert re.fullmatch(r"Range=\[\S+ \S+\]", lines[k + 2])
        assert lines[k + 3] == f"NumMFs={len(var.mfs)}"
    mf_line = re.compile(r"MF\d+='[^':,]*':'(gaussmf|gbellmf|trimf|trapmf)',\[[-+0-9.e]+( [-+0-9.e]+)*\]")
    mf_lines = [line for line in lines if line.startswith("MF")]
    assert mf_lines and all(mf_line.fullmatch(line) for line in mf_lines)
    rule_lines = lines[lines.index("[Rules]") + 1:]
    assert len(rule_lines) == fis.n_rules
    assert all(re.fullmatch(r"-?\d+( -?\d+)*, -?\d+( -?\d+)* \([0-9.e-]+\) : [12]", line) for line in rule_lines)


MATLAB_TEXT = """[System]
Name='flcfis'
Type='mamdani'
Version=2.0
NumInputs=2
NumOutputs=1
NumRules=2
AndMethod='min'
OrMethod='max'
ImpMethod='min'
AggMethod='max'
DefuzzMethod='centroid'

[Input1]
Name='Acceleration 1'
Range=[-1 1]
NumMFs=2
MF1='mf1':'gaussmf',[0.2 -0.5]
MF2='mf2':'gaussmf',[0.2 0.5]

[Input2]
Name='Acceleration 2'
Range=[-1 1]
NumMFs=1
MF1='mf1':'trapmf',[-1.5 -1 0 0.5]

[Output1]
Name='Voltage1'
Range=[0 1.2]
NumMFs=2
MF1='mf1':'trimf',[0 0.2 0.4]
MF2='mf2':'gaussmf',[0.1 1]

[Rules]
1 1, 1 (1) : 1
-2 0, 2 (0.5) : 2
"""


def test_reads_a_matlab_written_file() -> None:
    fis = loads_fis(MATLAB_TEXT.replace("\n", "\r\n"))
    assert fis.name == "flcfis" and fis.inputs[0].name == "Acceleration 1"
    assert fis.inputs[1].mfs[0] == MF("mf1", "trapmf", (-1.5, -1.0, 0.0, 0.5))
    assert fis.rules[1] == Rule((-2, 0), (2,), 0.5, 2)
    assert fis.outputs[0].range == (0.0, 1.2)


def _line_of(text: str, needle: str) -> int:
    return next(n for n, line in enumerate(text.splitlines(), 1) if needle in line)


@pytest.mark.parametrize(("old", "new", "needle"), [
    ("MF1='mf1':'gaussmf',[0.2 -0.5]", "MF1='mf1':'gaussmf',[0 -0.5]", "sigma > 0"),
    ("MF1='mf1':'trimf',[0 0.2 0.4]", "MF1='mf1':'trimf',[0.3 0.2 0.4]", "a <= b <= c"),
    ("MF2='mf2':'gaussmf',[0.1 1]", "MF2='mf2':'gaussmf',[0.1 x]", "not a list of numbers"),
    ("MF2='mf2':'gaussmf',[0.1 1]", "MF2='mf2' 'gaussmf' [0.1 1]", "expected MFk='name':'type',[p1 p2 ...]"),
    ("-2 0, 2 (0.5) : 2", "-2 0, 3 (0.5) : 2", "output 1 refers to MF 3 but Output1 has 2 MFs"),
    ("-2 0, 2 (0.5) : 2", "-2 0 2 (0.5) : 2", "expected 'i1 ... in, o1 ... om (weight) : 1|2'"),
    ("-2 0, 2 (0.5) : 2", "-2 0 1, 2 (0.5) : 2", "has 3 input and 1 output indices"),
    ("NumRules=2", "NumRules=3", "NumRules=3 but [Rules] has 2 rule lines"),
    ("NumInputs=2", "NumInputs=3", "NumInputs=3 but the file has sections [Input1], [Input2]"),
    ("Range=[0 1.2]", "Range=[1.2 0]", "need lo < hi"),
    ("Range=[0 1.2]", "Range=[0]", "expected Range=[lo hi]"),
    ("NumMFs=1", "NumMFs=2", "NumMFs=2 but MF lines are numbered [1]"),
    ("Type='mamdani'", "Type=mamdani", "expected a quoted string"),
    ("AndMethod='min'", "AndMethod='avg'", "AndMethod='avg' is not supported"),
])
def test_broken_fis_names_the_line_and_the_fix(old: str, new: str, needle: str) -> None:
    assert old in MATLAB_TEXT
    text = MATLAB_TEXT.replace(old, new, 1)
    with pytest.raises(FISFileError) as err:
        loads_fis(text, source="broken.fis")
    message = str(err.value)
    assert needle in message
    assert message.startswith(f"broken.fis:{_line_of(MATLAB_TEXT, old)}:")


def test_fis_without_system_section_is_refused() -> None:
    with pytest.raises(FISFileError, match=r"no \[System\] section"):
        loads_fis("[Input1]\nName='a'\n")


@pytest.mark.parametrize(("mutate", "needle"), [
    (lambda d: d.update(format="other"), "\"format\" is 'other'"),
    (lambda d: d.update(version=2), "\"version\" 2 is not supported"),
    (lambda d: d["inputs"][0].pop("range"), "inputs[0].range: missing"),
    (lambda d: d["inputs"][0]["mfs"][0]["params"].__setitem__(0, "x"), "inputs[0].mfs[0].params[0]: must be a finite"),
    (lambda d: d["rules"][0].update(connection="xor"), "rules[0].connection"),
    (lambda d: d["rules"][0]["if"].__setitem__(0, 9), "rule 1: input 1 refers to MF 9"),
])
def test_broken_json_names_the_field(mutate, needle: str) -> None:
    doc = to_dict(loads_fis(MATLAB_TEXT))
    mutate(doc)
    with pytest.raises(FISFileError) as err:
        from_dict(doc, "broken.json")
    assert needle in str(err.value) and str(err.value).startswith("broken.json: ")


def test_invalid_json_names_line_and_column() -> None:
    with pytest.raises(FISFileError, match=r"x.json:2:\d+: invalid JSON"):
        loads_json('{"format": "quakeloop-fis",\n "version": 1,,}', source="x.json")


def test_unreadable_and_unknown_extension_are_file_errors(tmp_path: Path) -> None:
    with pytest.raises(FISFileError, match="cannot read"):
        fis_files.load(tmp_path / "missing.fis")
    with pytest.raises(FISFileError, match="unknown FIS file extension '.txt'"):
        fis_files.load(tmp_path / "f.txt")


def test_starter_controller_json_and_fis_copy_agree() -> None:
    from_json = fis_files.load(CONTROLLERS / "miso_starter.fis.json")
    from_fis = fis_files.load(CONTROLLERS / "miso_starter.fis")
    assert from_json == from_fis
    assert from_json.n_rules == 10 and from_json.n_inputs == 3 and from_json.n_outputs == 1
    assert all(len(v.mfs) == 10 and all(mf.type == "gaussmf" for mf in v.mfs) for v in from_json.inputs)
    assert from_json.inputs[0].range == (-1.0, 1.0) and from_json.outputs[0].range == (0.0, 1.2)
