"""The same FIS built as a scikit-fuzzy ControlSystem: the reference semantics ours is checked against.

Used by tests/unit/test_fis_skfuzzy.py (agreement on random FISs) and bench/bench_fis.py (the naive peer),
so both measure against one build. Single-output Mamdani only (skfuzzy fixes implication min and
aggregation max); AND/OR methods, negation, don't-care and rule weights are carried over.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from fis.membership import evaluate_mf
from fis.model import FIS


def _probor(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return a + b - a * b


def skfuzzy_simulation(fis: FIS, in_grid: int = 201, out_grid: int = 1001, cache: bool = True) -> Any:
    """A ``skfuzzy.control.ControlSystemSimulation`` of fis with MFs sampled on the given grids."""
    from skfuzzy import control as ctrl  # optional heavy import: only the reference needs it

    ants = []
    for var in fis.inputs:
        x = np.linspace(var.range[0], var.range[1], in_grid)
        ant = ctrl.Antecedent(x, var.name)
        for mf in var.mfs:
            ant[mf.name] = evaluate_mf(mf.type, mf.params, x)
        ants.append(ant)
    out = fis.outputs[0]
    y = np.linspace(out.range[0], out.range[1], out_grid)
    con = ctrl.Consequent(y, out.name)
    for mf in out.mfs:
        con[mf.name] = evaluate_mf(mf.type, mf.params, y)
    and_func = np.fmin if fis.and_method == "min" else np.multiply
    or_func = np.fmax if fis.or_method == "max" else _probor
    rules = []
    for r, rule in enumerate(fis.rules):
        terms = []
        for i, k in enumerate(rule.antecedent):
            if k == 0:
                continue
            term = ants[i][fis.inputs[i].mfs[abs(k) - 1].name]
            terms.append(~term if k < 0 else term)
        antecedent = terms[0]
        for term in terms[1:]:
            antecedent = (antecedent & term) if rule.connection == 1 else (antecedent | term)
        consequent = con[out.mfs[rule.consequent[0] - 1].name] % rule.weight
        rules.append(ctrl.Rule(antecedent, consequent, label=f"r{r}", and_func=and_func, or_func=or_func))
    return ctrl.ControlSystemSimulation(ctrl.ControlSystem(rules), cache=cache)
