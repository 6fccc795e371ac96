"""The GA's population FIS kernel against the FIS engine's evaluator and scikit-fuzzy; lockstep sim vs simulate()."""

from __future__ import annotations

import numpy as np
import pytest

from analysis.design.controller_problem import ControllerDesignProblem
from analysis.design.population_fis import ControllerLayout, PopulationFIS, individual_to_fis
from analysis.design.tuning import ChromosomeController
from analysis.evaluation import score
from analysis.simulation import simulate
from core.errors import ConfigError
from fis.compiled import CompiledFIS
from runtime.controllers import Passive
from sim_plant.ground_motion import GroundMotion, load_record
from sim_plant.plant import load_system


def random_population(layout: ControllerLayout, n: int, seed: int) -> np.ndarray:
    xl, xu = layout.bounds()
    return xl + np.random.default_rng(seed).random((n, layout.n_genes)) * (xu - xl)


def test_gene_counts_and_bounds() -> None:
    miso, mimo = ControllerLayout(n_outputs=1), ControllerLayout(n_outputs=2)
    assert (miso.n_genes, mimo.n_genes) == (80, 100)
    xl, xu = miso.bounds()
    params_lo, params_hi = miso.decode(xl)[0], miso.decode(xu)[0]
    assert np.all(params_lo[:, :3, 0] == -1.0) and np.all(params_hi[:, :3, 0] == 1.0)  # input centers, m/s^2
    assert np.all(params_lo[:, 3, 0] == 0.0) and np.all(params_hi[:, 3, 0] == 1.2)      # output centers, V
    assert np.all(params_lo[..., 1] > 0) and np.all(params_hi[..., 1] == 0.4)          # sigmas
    with pytest.raises(ConfigError):
        miso.decode(np.zeros(79))


@pytest.mark.parametrize("n_outputs", [1, 2])
def test_matches_the_fis_engine_population_evaluator(n_outputs: int) -> None:
    layout = ControllerLayout(n_outputs=n_outputs)
    X = random_population(layout, 12, seed=n_outputs)
    X[:, 1::2] = np.maximum(X[:, 1::2], 0.25)  # wide MFs so that rules really overlap and fire
    # (the engine may skip rules whose firing cannot move the centroid by more than its tolerance)
    rng = np.random.default_rng(10)
    engine = CompiledFIS([individual_to_fis(layout, x) for x in X], n_grid=101)
    ours = PopulationFIS(layout, X, n_grid=101)
    for _ in range(20):
        acc = rng.normal(0.0, 0.7, size=(12, 3))
        np.testing.assert_allclose(ours.evaluate(acc), engine.evaluate_population(acc), rtol=0, atol=1e-6)


def test_matches_scikit_fuzzy_on_one_controller() -> None:
    skfuzzy = pytest.importorskip("skfuzzy")
    layout = ControllerLayout(n_outputs=1)
    x = random_population(layout, 1, seed=3)[0]
    x[1::2] = np.maximum(x[1::2], 0.3)
    params = layout.decode(x)[0]
    y = np.linspace(0.0, 1.2, 2001)
    ours = PopulationFIS(layout, x[None, :], n_grid=2001)
    for acc in ([0.1, -0.2, 0.3], [-0.8, 0.5, 0.0], [2.0, -3.0, 0.4]):
        xs = np.clip(acc, -1.0, 1.0)
        agg = np.zeros_like(y)
        for r in range(layout.n_rules):
            fire = min(float(skfuzzy.gaussmf(np.array([xs[i]]), params[r, i, 0], params[r, i, 1])[0]) for i in range(3))
            agg = np.fmax(agg, np.fmin(fire, skfuzzy.gaussmf(y, params[r, 3, 0], params[r, 3, 1])))
        expected = skfuzzy.defuzz(y, agg, "centroid")
        assert ours.evaluate(np.array([acc]))[0, 0] == pytest.approx(expected, abs=1e-4)


def test_inputs_saturate_and_silence_gives_mid_range() -> None:
    layout = ControllerLayout(n_outputs=1)
    X = random_population(layout, 3, seed=5)
    pf = PopulationFIS(layout, X)
    a = pf.evaluate(np.full((3, 3), 1.0)).copy()
    np.testing.assert_array_equal(pf.evaluate(np.full((3, 3), 7.5)), a)
    # narrow MFs far from the input: no rule fires (exp underflows), MATLAB returns the middle of the range
    narrow = np.zeros((1, layout.n_genes))
    p = narrow.reshape(10, 4, 2)
    p[:, :3, 0], p[:, :3, 1], p[:, 3, 0], p[:, 3, 1] = 1.0, 0.02, 1.0, 0.1
    out = PopulationFIS(layout, narrow).evaluate(np.full((1, 3), -1.0))
    assert out[0, 0] == pytest.approx(0.6)


def test_lockstep_population_matches_simulate_of_each_controller() -> None:
    system = load_system("miso")
    full = load_record("artificial", system.dt_s, 100.0)
    motion = GroundMotion(full.name, full.dt_s, full.accel_mps2[:3001].copy(), full.source)  # 3 s
    problem = ControllerDesignProblem(system, motion)
    X = random_population(problem.layout, 4, seed=8)
    F = problem.evaluate(X)
    off = simulate(system, Passive(1, 0.0), motion)
    for p in range(4):
        s = score(simulate(system, ChromosomeController(problem.layout, X[p], problem.n_grid), motion), off)
        np.testing.assert_allclose(F[p], [s.J1, s.J2, s.J3, s.J4], rtol=1e-10)
