"""The centroid path of the compiled FIS (max aggregation, no grid pass) against the reference, branch by branch.

``_block_moments`` sums each 128-point block of the output grid in one of five ways: inside the run where
the strongest rule is clipped flat (summed at once), flat at another rule's clip level, following one
unclipped curve (precomputed block moments), one clipped curve crossing its level inside the block, or
several rules above the block's floor (the last two point by point). The cases below are built so that
every way occurs (``test_the_cases_reach_every_branch`` checks it on the compiled tables), and each output
must equal ``evaluate_reference`` on the same grid to float32 rounding: a wrong branch moves a centroid by
1e-4 V or more, the float32 samples by about 1e-8 V.

Rule j fires with exactly x_j: its only antecedent is input j with a ramp MF (trapmf 0, 1, 2, 3), so the
firing strengths are the test inputs.
"""

from __future__ import annotations

import numpy as np
import pytest

from fis import compiled as fc
from fis.compiled import CompiledFIS, evaluate_reference
from fis.model import FIS, MF, Rule, Variable

RAMP = MF("ramp", "trapmf", (0.0, 1.0, 2.0, 3.0))
TOL_V = 1e-6


def ramp_fis(curves: list[tuple[float, float]], imp: str = "min", negate: tuple[int, ...] = ()) -> FIS:
    """Rule j: if x_j is RAMP then y is gaussmf(sigma_j, c_j) (negated for j in ``negate``); firing = x_j."""
    n = len(curves)
    inputs = [Variable(f"x{j}", (0.0, 1.0), [RAMP]) for j in range(n)]
    output = Variable("y", (0.0, 1.2), [MF(f"b{j}", "gaussmf", (s, c)) for j, (s, c) in enumerate(curves)])
    rules = [Rule(tuple(1 if i == j else 0 for i in range(n)), (-(j + 1) if j in negate else j + 1,))
             for j in range(n)]
    return FIS("ramp", "mamdani", inputs, [output], rules, imp_method=imp)


# (curves (sigma, centre), firings, imp, negated rules)
CASES = {
    "one unclipped curve": ([(0.15, 0.6)], [1.0], "min", ()),
    "one wide clipped curve": ([(0.5, 0.6)], [0.05], "min", ()),
    "strong narrow rule, weak wide rule flat elsewhere": ([(0.03, 0.2), (0.4, 1.0)], [0.9, 0.3], "min", ()),
    "two rules crossing in one block": ([(0.05, 0.55), (0.05, 0.65)], [0.5, 0.45], "min", ()),
    "thesis-like ten rules": ([(0.06 + 0.015 * j, 0.11 * j + 0.05) for j in range(10)],
                              [0.02, 0.3, 0.0, 0.8, 0.05, 0.6, 1e-4, 0.25, 0.9, 0.4], "min", ()),
    "prod implication": ([(0.1, 0.3), (0.2, 0.8), (0.05, 1.1)], [0.7, 0.5, 0.9], "prod", ()),
    "prod, one unclipped curve": ([(0.15, 0.6)], [0.6], "prod", ()),
    "negated consequent": ([(0.1, 0.4), (0.2, 0.9)], [0.6, 0.3], "min", (1,)),
    "negated consequent, prod": ([(0.1, 0.4), (0.2, 0.9)], [0.6, 0.3], "prod", (0,)),
    "ties in firing": ([(0.1, 0.3), (0.1, 0.9), (0.3, 0.6)], [0.5, 0.5, 0.5], "min", ()),
    # a rule below 1e-8 of the strongest is left out unless the bound on its effect fails: here the strong
    # rule's area is so small that it fails, and the kernel sums again with every rule
    "left-out rule, bound fails": ([(0.0002, 0.3), (1.0, 0.9)], [1e-3, 9e-12], "min", ()),
    "left-out rule, bound holds": ([(0.2, 0.3), (0.4, 0.9)], [0.8, 1e-12], "min", ()),
}


def block_kinds(compiled: CompiledFIS, x: np.ndarray) -> set[str]:
    """How _block_moments sums each block for input x, recomputed from the compiled tables."""
    w = np.array([np.float32(v) for v in np.clip(x, 0.0, 1.0)], dtype=np.float64)
    active = np.flatnonzero(w > 0)
    if active.size == 0:
        return {"nothing fires"}
    active = active[w[active] >= w[active].max() * fc._SKIP_RELATIVE]
    prod = compiled.fis.imp_method == "prod"
    bounds = compiled.rule_bounds[0, 0].astype(np.float64)  # (blocks, rules, (min, max))
    strongest = active[np.argmax(w[active])]
    flat_run = set()
    if not prod:
        flat = np.flatnonzero(bounds[:, strongest, 0] >= w[strongest])
        if flat.size and flat[-1] - flat[0] + 1 == flat.size:
            flat_run = set(flat.tolist())
    kinds = set()
    for b in range(bounds.shape[0]):
        if b in flat_run:
            kinds.add("strongest flat")
            continue
        lo, hi = (w[active] * bounds[b, active, 0], w[active] * bounds[b, active, 1]) if prod else \
            (np.minimum(w[active], bounds[b, active, 0]), np.minimum(w[active], bounds[b, active, 1]))
        floor = lo.max()
        above = np.flatnonzero(hi > floor)
        if above.size == 0:
            kinds.add("flat")
        elif above.size > 1:
            kinds.add("several rules")
        elif lo[above[0]] >= floor and (prod or w[active[above[0]]] >= bounds[b, active[above[0]], 1]):
            kinds.add("follows one curve")
        else:
            kinds.add("one clipped curve")
    return kinds


def same_grid_reference(fis: FIS, x: np.ndarray) -> float:
    return float(evaluate_reference(fis, x, n_grid=fc.DEFAULT_GRID_POINTS)[0])


@pytest.mark.parametrize("name", list(CASES))
def test_centroid_path_matches_reference_on_the_same_grid(name: str) -> None:
    curves, firings, imp, negate = CASES[name]
    fis = ramp_fis(curves, imp, negate)
    compiled = CompiledFIS(fis)
    x = np.array(firings)
    got = compiled.evaluate(x)[0]
    want = same_grid_reference(fis, x)
    assert abs(got - want) < TOL_V, (name, got, want)
    np.testing.assert_allclose(compiled.firing, np.clip(x, 0, 1), rtol=0, atol=0)
    assert compiled.evaluate_batch(x[None])[0, 0] == got


def test_the_cases_reach_every_branch() -> None:
    seen = set()
    for curves, firings, imp, negate in CASES.values():
        seen |= block_kinds(CompiledFIS(ramp_fis(curves, imp, negate)), np.array(firings))
    assert seen == {"strongest flat", "flat", "follows one curve", "one clipped curve", "several rules"}


def test_random_firings_on_every_branch_match_reference() -> None:
    """Many random firing vectors on the ten-rule shape, with exact zeros and ties among them."""
    rng = np.random.default_rng(31)
    curves = [(float(s), float(c)) for s, c in zip(rng.uniform(0.02, 0.3, 10), rng.uniform(0, 1.2, 10),
                                                     strict=True)]
    for imp in ("min", "prod"):
        fis = ramp_fis(curves, imp, negate=(7,))
        compiled = CompiledFIS(fis)
        X = rng.uniform(-0.3, 1.0, (60, 10)) ** 3  # many firings of exactly 0 (clipped negatives), some tiny
        X[::7, 3] = X[::7, 5]  # ties
        got = compiled.evaluate_batch(X)[:, 0]
        seen = set()
        for n, x in enumerate(X):
            assert abs(got[n] - same_grid_reference(fis, x)) < TOL_V, (imp, n)
            seen |= block_kinds(compiled, x)
        assert {"flat", "follows one curve", "one clipped curve", "several rules"} <= seen


def test_no_rule_fires_gives_mid_range_and_nan_input_gives_nan() -> None:
    fis = ramp_fis([(0.1, 0.3), (0.2, 0.9)])
    compiled = CompiledFIS(fis)
    assert compiled.evaluate([0.0, -0.5])[0] == pytest.approx(0.6)  # every firing exactly 0
    assert same_grid_reference(fis, np.array([0.0, -0.5])) == pytest.approx(0.6)
    assert np.isnan(compiled.evaluate([np.nan, 0.5])[0])
    batch = compiled.evaluate_batch(np.array([[0.3, 0.6], [np.nan, 0.6], [0.0, 0.0], [0.3, 0.6]]))[:, 0]
    assert np.isnan(batch[1]) and batch[2] == pytest.approx(0.6) and batch[0] == batch[3]
    assert abs(batch[0] - same_grid_reference(fis, np.array([0.3, 0.6]))) < TOL_V


def test_a_population_uses_each_members_tables() -> None:
    two_rules = [case for case in CASES.values() if len(case[0]) == 2 and case[2] == "min"]
    members = [ramp_fis(curves, imp, negate) for curves, _, imp, negate in two_rules]
    population = CompiledFIS(members)
    X = np.array([firings for _, firings, _, _ in two_rules])
    got = population.evaluate_population(X)[:, 0]
    for p, member in enumerate(members):
        assert abs(got[p] - same_grid_reference(member, X[p])) < TOL_V


@pytest.mark.parametrize("n_grid", [3, 101, 128, 129, 257])
def test_grids_that_do_not_fill_the_last_block(n_grid: int) -> None:
    curves, firings, imp, negate = CASES["thesis-like ten rules"]
    fis = ramp_fis(curves, imp, negate)
    x = np.array(firings)
    got = CompiledFIS(fis, n_grid=n_grid).evaluate(x)[0]
    want = float(evaluate_reference(fis, x, n_grid=n_grid)[0])
    assert abs(got - want) < TOL_V
