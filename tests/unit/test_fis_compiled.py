"""The compiled numba evaluator against the independent NumPy reference in fis.compiled.

Two kinds of reference: on the same output grid (checks the kernel's logic for every operator and
defuzzification, tolerances from float32 output samples), and a 200,001-point grid (~the continuous
integral: checks the default 1001-point grid is accurate enough for the thesis controller).
"""

from __future__ import annotations

import tracemalloc

import numpy as np
import pytest

from core.errors import UsageError
from fis.compiled import CompiledFIS, evaluate_reference, reference_firing
from fis.membership import evaluate_mf
from fis.model import FIS, MF, Rule, Variable, thesis_shape

GRID = 1001
DX_V = 1.2 / (GRID - 1)


def thesis_fis(rng: np.random.Generator, n_out: int = 1) -> FIS:
    return thesis_shape(rng.uniform(-1, 1, (10, 3)), rng.uniform(0.02, 0.4, (10, 3)),
                        rng.uniform(0, 1.2, (10, n_out)), rng.uniform(0.02, 0.24, (10, n_out)))


def _mf(rng: np.random.Generator, lo: float, hi: float) -> MF:
    kind = rng.choice(["gaussmf", "gbellmf", "trimf", "trapmf"])
    span, c = hi - lo, rng.uniform(lo, hi)
    if kind == "gaussmf":
        return MF("g", "gaussmf", (rng.uniform(0.03, 0.3) * span, c))
    if kind == "gbellmf":
        return MF("b", "gbellmf", (rng.uniform(0.05, 0.3) * span, rng.uniform(0.5, 3), c))
    feet = np.sort(rng.uniform(lo - 0.3 * span, hi + 0.3 * span, 4 if kind == "trapmf" else 3))
    return MF("t", str(kind), tuple(feet))


def general_fis(rng: np.random.Generator, **ops: str) -> FIS:
    inputs = [Variable(f"x{i}", (-1.0, 1.0), [_mf(rng, -1, 1) for _ in range(4)]) for i in range(3)]
    outputs = [Variable(f"y{j}", (0.0, 1.2), [_mf(rng, 0, 1.2) for _ in range(5)]) for j in range(2)]
    rules = []
    for _ in range(8):
        ante = [int(k) for k in rng.integers(-4, 5, 3)]
        cons = [int(k) for k in rng.integers(-5, 6, 2)]
        rules.append(Rule(tuple(ante), tuple(cons), float(rng.uniform(0.3, 1)), int(rng.integers(1, 3))))
    return FIS("g", "mamdani", inputs, outputs, rules, **ops)


OPS = [dict(and_method=a, or_method=o, imp_method=i, agg_method=g, defuzz_method=d)
       for a, o, i, g in [("min", "max", "min", "max"), ("prod", "probor", "prod", "sum"),
                          ("min", "probor", "prod", "max"), ("prod", "max", "min", "sum")]
       for d in ("centroid", "bisector", "mom", "som", "lom")]


@pytest.mark.parametrize("ops", OPS, ids=lambda o: "-".join(o.values()))
def test_every_operator_and_defuzzifier_matches_reference_on_same_grid(ops: dict) -> None:
    rng = np.random.default_rng(abs(hash(tuple(ops.values()))) % 2**32)
    tol = 1e-5 if ops["defuzz_method"] in ("centroid", "bisector") else DX_V + 1e-9
    for _ in range(4):
        fis = general_fis(rng, **ops)
        compiled = CompiledFIS(fis, n_grid=GRID)
        X = rng.uniform(-1.3, 1.3, (10, 3))
        got = compiled.evaluate_batch(X)
        want = np.array([evaluate_reference(fis, x, n_grid=GRID) for x in X])
        np.testing.assert_allclose(got, want, rtol=0, atol=tol)


def test_default_grid_centroid_is_within_1e4_volt_of_continuous_on_thesis_shape() -> None:
    rng = np.random.default_rng(2006)
    errors = []
    for _ in range(10):
        fis = thesis_fis(rng)
        compiled = CompiledFIS(fis)
        for x in rng.uniform(-1, 1, (5, 3)):
            errors.append(abs(compiled.evaluate(x)[0] - evaluate_reference(fis, x, n_grid=200_001)[0]))
    assert max(errors) < 1e-4
    assert np.median(errors) < 1e-5


def test_firing_strengths_match_reference_and_batch_matches_single() -> None:
    rng = np.random.default_rng(5)
    fis = general_fis(rng)
    compiled = CompiledFIS(fis)
    X = rng.uniform(-1.5, 1.5, (50, 3))
    firing = np.zeros((50, fis.n_rules))
    batch = compiled.evaluate_batch(X, firing_out=firing)
    for n, x in enumerate(X):
        np.testing.assert_array_equal(compiled.evaluate(x), batch[n])
        np.testing.assert_allclose(compiled.firing, reference_firing(fis, x)[1], rtol=1e-12, atol=1e-15)
        np.testing.assert_array_equal(compiled.firing, firing[n])


def test_kernel_membership_curves_match_numpy_at_edges() -> None:
    """Sugeno wtsum with z = 1 and one rule returns mu(x) itself: a direct probe of the kernel's MFs."""
    cases = [("gaussmf", (0.2, 0.1)), ("gbellmf", (0.3, 2.0, -0.2)), ("trimf", (-0.5, 0.0, 0.5)),
             ("trimf", (-0.5, -0.5, 0.5)), ("trimf", (-0.5, 0.5, 0.5)), ("trapmf", (-0.6, -0.2, 0.1, 0.7)),
             ("trapmf", (-0.6, -0.6, 0.7, 0.7)), ("trapmf", (-2.0, -1.5, 1.5, 2.0))]
    x = np.concatenate([np.linspace(-1, 1, 401), [-0.6, -0.5, -0.2, 0.0, 0.1, 0.5, 0.7]])
    for mf_type, params in cases:
        fis = FIS("p", "sugeno", [Variable("x", (-1, 1), [MF("m", mf_type, params)])],
                  [Variable("z", (0, 1), [MF("one", "constant", (1.0,))])], [Rule((1,), (1,))],
                  imp_method="prod", agg_method="sum", defuzz_method="wtsum")
        got = CompiledFIS(fis).evaluate_batch(x[:, None])[:, 0]
        np.testing.assert_allclose(got, evaluate_mf(mf_type, params, x), rtol=1e-12, atol=1e-15, err_msg=mf_type)


@pytest.mark.parametrize("defuzz", ["wtaver", "wtsum"])
def test_sugeno_order_0_and_1_batch(defuzz: str) -> None:
    rng = np.random.default_rng(8)
    bells = [MF("a", "gbellmf", (1.0, 2.0, -1.0)), MF("b", "gbellmf", (1.0, 2.0, 1.0))]
    inputs = [Variable(f"x{i}", (-2.0, 2.0), bells) for i in range(3)]
    mfs = [MF(f"c{k}", "constant", (rng.normal(),)) if k % 2 else MF(f"l{k}", "linear", tuple(rng.normal(size=4)))
           for k in range(8)]
    corners = [(a, b, c) for a in (1, 2) for b in (1, 2) for c in (1, 2)]
    rules = [Rule(abc, (k + 1,)) for k, abc in enumerate(corners)]
    fis = FIS("s", "sugeno", inputs, [Variable("F", (-10.0, 10.0), mfs)], rules, and_method="prod",
              imp_method="prod", agg_method="sum", defuzz_method=defuzz)
    assert fis.validate().sugeno_order == 1
    X = rng.uniform(-2.5, 2.5, (200, 3))
    got = CompiledFIS(fis).evaluate_batch(X)
    want = np.array([evaluate_reference(fis, x) for x in X])
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)
    unsat = CompiledFIS(fis, saturate_inputs=False).evaluate_batch(X)
    want_unsat = np.array([evaluate_reference(fis, x, saturate_inputs=False) for x in X])
    np.testing.assert_allclose(unsat, want_unsat, rtol=1e-12, atol=1e-12)
    assert np.abs(unsat - got).max() > 1e-3  # linear consequents see the unclipped inputs


def test_inputs_saturate_at_universe_limits() -> None:
    compiled = CompiledFIS(thesis_fis(np.random.default_rng(1)))
    inside = compiled.evaluate_batch(np.array([[1.0, -1.0, 0.3]]))
    outside = compiled.evaluate_batch(np.array([[7.0, -3.0, 0.3]]))
    np.testing.assert_array_equal(inside, outside)


def test_population_rows_use_their_own_fis() -> None:
    rng = np.random.default_rng(9)
    members = [thesis_fis(rng, n_out=2) for _ in range(6)]
    members[2].rules = members[2].rules[:7]  # fewer rules: padded with weight-0 rules
    population = CompiledFIS(members)
    X = rng.uniform(-1, 1, (6, 3))
    got = population.evaluate_population(X)
    for p, member in enumerate(members):
        np.testing.assert_array_equal(got[p], CompiledFIS(member).evaluate(X[p]))
    with pytest.raises(UsageError, match="population of 6"):
        population.evaluate_population(X[:5])


def test_nothing_fires_gives_mid_range_and_nan_propagates() -> None:
    fis = FIS("z", "mamdani", [Variable("x", (-1, 1), [MF("m", "trimf", (0.5, 0.7, 0.9))])],
              [Variable("v", (0, 1.2), [MF("o", "gaussmf", (0.1, 1.0))])], [Rule((1,), (1,))])
    compiled = CompiledFIS(fis)
    assert compiled.evaluate([0.0])[0] == pytest.approx(0.6)
    assert np.isnan(compiled.evaluate([np.nan])[0])


def test_single_call_reuses_buffers_and_allocates_nothing() -> None:
    compiled = CompiledFIS(thesis_fis(np.random.default_rng(4)))
    x = np.array([0.1, 0.2, 0.3])
    first = compiled.evaluate(x)
    out = np.empty((64, 1))
    X = np.random.default_rng(0).uniform(-1, 1, (64, 3))
    compiled.evaluate_batch(X, out=out)
    tracemalloc.start()
    try:
        for _ in range(2000):  # the first calls under tracemalloc retain bookkeeping of the dispatcher's
            compiled.evaluate(x)
        before = tracemalloc.get_traced_memory()[0]
        for _ in range(2000):
            assert compiled.evaluate(x) is first
            compiled.evaluate_batch(X, out=out)
        growth = tracemalloc.get_traced_memory()[0] - before
    finally:
        tracemalloc.stop()
    assert growth < 1024


def test_wrong_shapes_are_usage_errors() -> None:
    compiled = CompiledFIS(thesis_fis(np.random.default_rng(4)))
    with pytest.raises(UsageError, match=r"shape \(N, 3\)"):
        compiled.evaluate_batch(np.zeros((4, 2)))
    with pytest.raises(UsageError, match="out must be"):
        compiled.evaluate_batch(np.zeros((4, 3)), out=np.zeros((3, 1)))


def test_threaded_batch_equals_serial_batch() -> None:
    rng = np.random.default_rng(12)
    fis = thesis_fis(rng, n_out=2)
    X = rng.uniform(-1.2, 1.2, (1000, 3))
    serial, threaded = CompiledFIS(fis), CompiledFIS(fis, threads=2)
    f1, f2 = np.zeros((1000, 10)), np.zeros((1000, 10))
    np.testing.assert_array_equal(serial.evaluate_batch(X, firing_out=f1), threaded.evaluate_batch(X, firing_out=f2))
    np.testing.assert_array_equal(f1, f2)
    threaded.evaluate_batch(X)
    np.testing.assert_array_equal(threaded.firing, f1[-1])  # without firing_out: the last row's firing
