"""Where a population is evaluated changes nothing: serial, processes and a Dask LocalCluster agree bit for bit."""

from __future__ import annotations

import numpy as np
import pytest

from analysis.design.controller_problem import ControllerDesignProblem
from analysis.design.engines import make_engine
from analysis.design.margin_problem import CaseRatioView, MarginDesignProblem, margin_wins, most_margin_wins
from analysis.design.population_fis import ControllerLayout
from analysis.evaluation import score
from analysis.simulation import simulate
from core.errors import UsageError
from runtime.controllers import Passive
from sim_plant.ground_motion import GroundMotion, artificial_earthquake
from sim_plant.plant import load_system


def _problem() -> ControllerDesignProblem:
    system = load_system("miso").replace(dt_s=0.005)
    motion = artificial_earthquake(dt_s=0.005, seed=3, duration_s=3.0).scaled_to(100)
    return ControllerDesignProblem(system, motion)


@pytest.mark.slow
def test_every_engine_gives_the_serial_objectives() -> None:
    problem = _problem()
    X = problem.xl + np.random.default_rng(4).random((6, problem.n_var)) * (problem.xu - problem.xl)
    reference = make_engine("serial").evaluate(problem, X)
    for name in ("processes", "dask"):
        engine = make_engine(name, 2)
        try:
            F = engine.evaluate(problem, X)
            if name == "dask":  # the embedded cluster listens on loopback only
                info = engine.client.scheduler_info()
                assert info["address"].startswith("tcp://127.0.0.1:")
                assert all(w.startswith("tcp://127.0.0.1:") for w in info["workers"])
        finally:
            engine.close()
        assert np.array_equal(F, reference), name


def test_engine_options_are_checked() -> None:
    with pytest.raises(UsageError, match="--engine"):
        make_engine("gpu")
    with pytest.raises(UsageError, match="--workers"):
        make_engine("processes", 0)


def test_margin_objectives_are_ratios_to_the_better_passive_case() -> None:
    """Passive-on genes are not expressible, so compare the denominators with simulate() + score()."""
    system = load_system("miso").replace(dt_s=0.005)
    motions = [GroundMotion(f"m{s}", 0.005, artificial_earthquake(dt_s=0.005, seed=s, duration_s=3.0)
                            .scaled_to(150).accel_mps2) for s in (1, 2)]
    layout = ControllerLayout(input_range=(-3.0, 3.0))
    problem = MarginDesignProblem(system, motions, layout)
    for i, m in enumerate(motions):
        off = simulate(system, Passive(1, 0.0), m)
        on = score(simulate(system, Passive(1, 1.2), m), off)
        J_on = np.array([on.J1, on.J2, on.J3, on.J4])
        raw_off = np.array([off.peak_drift_m().max(), off.peak_accel_mps2().max(), off.rms_drift_m().max(),
                            off.rms_accel_mps2().max()])
        assert problem.best[i] == pytest.approx(raw_off * np.minimum(1.0, J_on), rel=1e-12)
    X = problem.xl + np.random.default_rng(5).random((4, problem.n_var)) * (problem.xu - problem.xl)
    ratios = make_engine("serial").evaluate(CaseRatioView(problem), X)
    assert ratios.shape == (4, 8)
    assert np.allclose(problem.evaluate(X), ratios.reshape(4, 2, 4).mean(axis=1))
    assert layout.bounds()[1].reshape(10, 4, 2)[0, 0, 1] == pytest.approx(0.4 * 3.0)  # input sigma scaled


def test_the_pick_counts_wins_by_the_margin() -> None:
    ratios = np.array([[0.995, 0.995, 0.995, 0.995],   # four hair-wins: 0 margin wins
                       [0.98, 1.2, 1.2, 1.2],          # one real win
                       [0.98, 0.97, 1.3, 1.3],         # two real wins, worse mean
                       [0.98, 0.97, 1.0, 1.0]])        # two real wins, better mean
    assert margin_wins(ratios).tolist() == [0, 1, 2, 2]
    assert most_margin_wins(ratios) == 3
