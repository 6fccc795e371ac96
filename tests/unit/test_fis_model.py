"""FIS data-model validation: every inconsistency is a FISFileError naming the field and the fix."""

from __future__ import annotations

import pytest

from core.errors import FISFileError
from fis.model import FIS, MF, Rule, Variable, thesis_shape


def _fis(**changes) -> FIS:
    inputs = [Variable("a", (-1, 1), [MF("lo", "gaussmf", (0.3, -0.5)), MF("hi", "trimf", (-0.2, 0.5, 1.0))])]
    outputs = [Variable("v", (0, 1.2), [MF("z", "gaussmf", (0.2, 0.1)), MF("t", "trapmf", (0.5, 0.8, 1.0, 1.2))])]
    rules = [Rule((1,), (1,)), Rule((-2,), (2,), weight=0.5)]
    fis = FIS("t", "mamdani", inputs, outputs, rules)
    for key, value in changes.items():
        setattr(fis, key, value)
    return fis


def test_valid_fis_passes_and_reports_its_shape() -> None:
    fis = _fis().validate()
    assert (fis.n_inputs, fis.n_outputs, fis.n_rules, fis.sugeno_order) == (1, 1, 2, None)


@pytest.mark.parametrize(("mf", "needle"), [
    (MF("m", "gaussmf", (0.0, 0.1)), "sigma > 0"),
    (MF("m", "gaussmf", (0.1,)), "takes 2 parameters"),
    (MF("m", "trimf", (0.5, 0.2, 0.9)), "a <= b <= c"),
    (MF("m", "trapmf", (0.1, 0.3, 0.2, 0.9)), "a <= b <= c <= d"),
    (MF("m", "gbellmf", (0.2, -1.0, 0.0)), "b > 0"),
    (MF("m", "gaussmf", (float("nan"), 0.0)), "finite"),
    (MF("m", "sigmf", (1.0, 0.0)), "not supported"),
])
def test_bad_input_mf_names_input_mf_and_rule(mf: MF, needle: str) -> None:
    fis = _fis()
    fis.inputs[0].mfs[0] = mf
    with pytest.raises(FISFileError, match="Input1 MF1") as err:
        fis.validate()
    assert needle in str(err.value)


@pytest.mark.parametrize(("changes", "needle"), [
    ({"rules": [Rule((3,), (1,))]}, "rule 1: input 1 refers to MF 3 but Input1 has 2 MFs"),
    ({"rules": [Rule((1, 1), (1,))]}, "2 antecedent indices for 1 inputs"),
    ({"rules": [Rule((1,), (1,), weight=1.5)]}, "weight 1.5 must be in [0, 1]"),
    ({"rules": [Rule((1,), (1,), connection=3)]}, "connection 3"),
    ({"rules": []}, "no rules"),
    ({"and_method": "avg"}, "AndMethod='avg'"),
    ({"defuzz_method": "wtaver"}, "DefuzzMethod='wtaver'"),
    ({"type": "tsk"}, "Type='tsk'"),
])
def test_bad_system_fields_are_named(changes: dict, needle: str) -> None:
    with pytest.raises(FISFileError) as err:
        _fis(**changes).validate()
    assert needle in str(err.value)


def test_bad_range_is_named() -> None:
    fis = _fis()
    fis.outputs[0].range = (1.2, 0.0)
    with pytest.raises(FISFileError, match=r"Output1 \('v'\) Range=\[1.2 0\]: need finite lo < hi"):
        fis.validate()


def test_sugeno_rules_out_negated_consequent_and_checks_linear_length() -> None:
    inputs = [Variable("x", (0, 1), [MF("m", "gaussmf", (0.2, 0.5))]),
              Variable("y", (0, 1), [MF("m", "trimf", (0, 0.5, 1))])]
    outputs = [Variable("z", (0, 1), [MF("c", "constant", (0.3,)), MF("l", "linear", (1.0, 2.0, 0.5))])]
    fis = FIS("s", "sugeno", inputs, outputs, [Rule((1, 1), (2,))], defuzz_method="wtaver").validate()
    assert fis.sugeno_order == 1
    fis.rules = [Rule((1, 1), (-1,))]
    with pytest.raises(FISFileError, match="negated consequent"):
        fis.validate()
    fis.rules = [Rule((1, 1), (1,))]
    fis.outputs[0].mfs[1] = MF("l", "linear", (1.0, 0.5))
    with pytest.raises(FISFileError, match="linear takes 3 parameters"):
        fis.validate()


def test_thesis_shape_builds_one_gaussian_per_rule_and_variable() -> None:
    fis = thesis_shape([[0.1 * r, 0.0, -0.1 * r] for r in range(10)], [[0.2] * 3] * 10,
                       [[0.1 * r] for r in range(10)], [[0.1]] * 10).validate()
    assert fis.n_rules == 10 and all(len(v.mfs) == 10 for v in fis.inputs + fis.outputs)
    assert fis.rules[3].antecedent == (4, 4, 4) and fis.inputs[2].mfs[3].params == pytest.approx((0.2, -0.3))
