"""The compiled evaluator against scikit-fuzzy (the reference semantics) on 1,000 random (FIS, input) pairs.

What differs and why the tolerance is what it is: skfuzzy samples every MF on the universe arrays it is
given, interpolates input memberships linearly, and before its (exact piecewise-linear) centroid inserts
the points where each sampled output MF crosses its cut level. Ours samples output MFs on the same grid,
clips at the grid points only and uses trapezoid weights. Inputs are drawn on the input grid nodes (and
beyond the universe, where both saturate), so input memberships agree to rounding; the only gap is the
output-side discretisation. On smooth MFs (the thesis's Gaussians) that is O(dx^2 * slope jumps): below
2e-5 V on the 1001-point 0-1.2 V grid (dx = 1.2 mV). An MF side narrower than dx (a near-vertical trapmf
edge) is resolved differently by the two (skfuzzy interpolates the sampled edge, we clip samples): up to
~dx/10 there, so the random-MF bound is 2.5e-4 V, with the median (< 2e-6 V) and the 99th percentile
(< 5e-5 V) checked tighter.
"""

from __future__ import annotations

import numpy as np
import pytest

from fis.compiled import CompiledFIS
from fis.model import FIS, MF, Rule, Variable, thesis_shape
from fis.skfuzzy_reference import skfuzzy_simulation

ctrl = pytest.importorskip("skfuzzy.control")
# skfuzzy 0.5 calls np.maximum with a positional out argument, deprecated in NumPy 2.4: its warning, not ours
pytestmark = pytest.mark.filterwarnings("ignore:Passing more than 2 positional arguments:DeprecationWarning")

N_FIS = 100
N_INPUTS_PER_FIS = 10
IN_GRID = 201  # input universe nodes over [-1, 1]
OUT_GRID = 1001  # output universe nodes over [0, 1.2] (our default grid)
TOLERANCE_SMOOTH_V = 2e-5  # Gaussian MFs, the thesis shape
TOLERANCE_ANY_V = 2.5e-4  # random MF types incl. sides narrower than one grid step


def _random_mf(rng: np.random.Generator, lo: float, hi: float, name: str) -> MF:
    span = hi - lo
    kind = rng.choice(["gaussmf", "gaussmf", "gbellmf", "trimf", "trapmf"])
    c = rng.uniform(lo, hi)
    if kind == "gaussmf":
        return MF(name, "gaussmf", (rng.uniform(0.05, 0.4) * span / 2, c))
    if kind == "gbellmf":
        return MF(name, "gbellmf", (rng.uniform(0.05, 0.3) * span, rng.uniform(1, 3), c))
    feet = np.sort(rng.uniform(lo - 0.2 * span, hi + 0.2 * span, 4))
    if kind == "trimf":
        return MF(name, "trimf", (feet[0], c if feet[0] < c < feet[3] else (feet[0] + feet[3]) / 2, feet[3]))
    return MF(name, "trapmf", tuple(feet))


def random_fis(rng: np.random.Generator) -> FIS:
    """A thesis-sized Mamdani FIS with the features skfuzzy can express (min implication, max aggregation)."""
    n_rules = 10
    inputs = [Variable(f"a{i + 1}", (-1.0, 1.0), [_random_mf(rng, -1.0, 1.0, f"in{i}mf{k}") for k in range(6)])
              for i in range(3)]
    outputs = [Variable("v", (0.0, 1.2), [_random_mf(rng, 0.0, 1.2, f"outmf{k}") for k in range(8)])]
    rules = []
    for _ in range(n_rules):
        ante = [int(k) for k in rng.integers(1, 7, 3)]
        ante = [0 if rng.random() < 0.15 else (-k if rng.random() < 0.15 else k) for k in ante]
        if not any(ante):
            ante[0] = 1
        rules.append(Rule(tuple(ante), (int(rng.integers(1, 9)),), weight=float(rng.choice([1.0, rng.uniform(0.2, 1)])),
                          connection=2 if rng.random() < 0.25 else 1))
    and_method = str(rng.choice(["min", "prod"]))
    or_method = str(rng.choice(["max", "probor"]))
    return FIS("random", "mamdani", inputs, outputs, rules, and_method=and_method, or_method=or_method)


def skfuzzy_system(fis: FIS) -> ctrl.ControlSystemSimulation:
    """The same FIS as a skfuzzy ControlSystem on the test grids."""
    return skfuzzy_simulation(fis, in_grid=IN_GRID, out_grid=OUT_GRID)


def _differences(make_fis, rng: np.random.Generator, n_fis: int) -> np.ndarray:
    """|skfuzzy - ours| over n_fis random FISs x N_INPUTS_PER_FIS inputs."""
    nodes = np.linspace(-1.0, 1.0, IN_GRID)
    diffs = []
    for _ in range(n_fis):
        fis = make_fis(rng)
        ours = CompiledFIS(fis, n_grid=OUT_GRID)
        sim = skfuzzy_system(fis)
        X = rng.choice(nodes, size=(N_INPUTS_PER_FIS, 3))
        X[0] = rng.choice([-1.7, 1.4], 3)  # beyond the universe: both saturate
        for x in X:
            for var, value in zip(fis.inputs, x, strict=True):
                sim.input[var.name] = value
            try:
                sim.compute()
            except (ValueError, AssertionError):  # skfuzzy refuses an all-zero aggregate; ours returns mid-range
                continue
            diffs.append(abs(sim.output[fis.outputs[0].name] - ours.evaluate(x)[0]))
    return np.array(diffs)


def test_compiled_matches_skfuzzy_on_1000_random_pairs() -> None:
    diffs = _differences(random_fis, np.random.default_rng(20061), N_FIS)
    assert len(diffs) >= 0.95 * N_FIS * N_INPUTS_PER_FIS
    print(f"skfuzzy vs compiled, random MFs: {len(diffs)} pairs, max {diffs.max():.3g} V, "
          f"p99 {np.quantile(diffs, 0.99):.3g} V, median {np.median(diffs):.3g} V")
    assert diffs.max() < TOLERANCE_ANY_V
    assert np.quantile(diffs, 0.99) < 2.5 * TOLERANCE_SMOOTH_V
    assert np.median(diffs) < TOLERANCE_SMOOTH_V / 10


def thesis_fis(rng: np.random.Generator) -> FIS:
    """The thesis's controller shape with random genes (sigma bounds as in the seed's code)."""
    return thesis_shape(rng.uniform(-1, 1, (10, 3)), rng.uniform(0.03, 0.4, (10, 3)),
                        rng.uniform(0, 1.2, (10, 1)), rng.uniform(0.03, 0.24, (10, 1)))


def test_compiled_matches_skfuzzy_on_thesis_shape() -> None:
    diffs = _differences(thesis_fis, np.random.default_rng(7), 10)
    assert len(diffs) >= 0.95 * 10 * N_INPUTS_PER_FIS
    print(f"skfuzzy vs compiled, thesis shape: {len(diffs)} pairs, max {diffs.max():.3g} V")
    assert diffs.max() < TOLERANCE_SMOOTH_V


def test_switching_mamdani_controller_on_observer_sources_matches_skfuzzy() -> None:
    """A thesis-shaped Mamdani FIS on drift_vel:1, force:A and drift:2 with a 0.6 V switch: the controller's
    command (FISObserverController.evaluate_features) is skfuzzy's centroid, thresholded."""
    from control.fis_observer import FISObserverController
    from sim_plant.plant import load_system

    rng = np.random.default_rng(31)
    ranges = [(-0.3, 0.3), (-2e4, 2e4), (-0.01, 0.01)]
    fis = thesis_fis(rng)
    for var, src, (lo, hi) in zip(fis.inputs, ("drift_vel:1", "force:A", "drift:2"), ranges, strict=True):
        half = 0.5 * (hi - lo)
        var.source, var.range = src, (lo, hi)
        for mf in var.mfs:
            mf.params = (mf.params[0] * half, mf.params[1] * half)  # the [-1, 1] genes on this universe
    fis.outputs[0].switch_threshold_V = 0.6
    controller = FISObserverController(fis.validate(), load_system("miso"))
    sim = skfuzzy_system(fis)
    nodes = [np.linspace(lo, hi, IN_GRID) for lo, hi in ranges]
    commands = []
    for _ in range(200):
        x = np.array([rng.choice(n) for n in nodes])
        for var, value in zip(fis.inputs, x, strict=True):
            sim.input[var.name] = value
        try:
            sim.compute()
        except (ValueError, AssertionError):  # nothing fires: skfuzzy refuses, ours gives mid-range
            continue
        y = sim.output[fis.outputs[0].name]
        if abs(y - 0.6) <= TOLERANCE_SMOOTH_V:  # within the engines' difference of the threshold: either way
            continue
        cmd = float(controller.evaluate_features(x)[0])
        assert cmd == (1.2 if y >= 0.6 else 0.0), (x, y, cmd)
        commands.append(cmd)
    print(f"switching Mamdani vs skfuzzy: {len(commands)} rows, {commands.count(1.2)} on, all equal")
    assert len(commands) >= 150 and min(commands.count(0.0), commands.count(1.2)) >= 20
