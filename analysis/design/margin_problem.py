"""The generalizing design problem: FIS controllers judged on a training set by their margin over both passives.

Objectives (four, one per J): the mean over the training excitations of J_i / min(J_i,off, J_i,on),
i.e. the controller's raw measure over the better passive case's. Below 1 means beating both; a
near-passive-on controller scores about 1 instead of "winning" by a hair. The excitations are the
training set's (seeded artificial quakes at 100 and 200 gal), never the evaluation records. The pick
(``most_margin_wins``) takes the member of the final population that wins the most training cases by
>= 1 % (ratio < 0.99), ties broken by the smaller mean ratio.
"""

from __future__ import annotations

import numpy as np

from analysis.design.controller_problem import MemberSimulator
from analysis.design.nsga2 import Population
from analysis.design.population_fis import GA_GRID_POINTS, ControllerLayout
from analysis.design.problem import Problem
from analysis.evaluation import MARGIN, raw_measures
from analysis.simulation import simulate_passive_population
from core.errors import ConfigError
from runtime.controllers import V_MAX_DEFAULT
from sim_plant.ground_motion import GroundMotion
from sim_plant.plant import System

OBJECTIVE_NAMES = ("J1 / best passive", "J2 / best passive", "J3 / best passive", "J4 / best passive")


def best_passive_measures(system: System, motion: GroundMotion) -> np.ndarray:
    """(4,) the smaller of passive-off's and passive-on's raw measures, per J."""
    stats = simulate_passive_population(system, np.array([0.0, V_MAX_DEFAULT]), motion)
    return np.minimum(np.asarray(raw_measures(stats, 0)), np.asarray(raw_measures(stats, 1)))


class MarginDesignProblem(Problem):
    """Minimize the mean ratio to the better passive case, per J, over several excitations."""

    name = "FIS controller design (margin over both passives, training set)"

    def __init__(self, system: System, motions: list[GroundMotion], layout: ControllerLayout,
                 n_grid: int = GA_GRID_POINTS) -> None:
        if not motions:
            raise ConfigError("margin design: the training set is empty")
        self.system, self.layout, self.n_grid = system, layout, n_grid
        self.simulator = MemberSimulator(system, layout, n_grid)
        self.motions = [m.resampled(system.dt_s) for m in motions]
        self.best = np.stack([best_passive_measures(system, m) for m in self.motions])  # (M, 4)
        xl, xu = layout.bounds()
        super().__init__(layout.n_genes, 4, xl, xu)

    @property
    def objective_names(self) -> tuple[str, ...]:
        return OBJECTIVE_NAMES

    def case_ratios(self, X: np.ndarray) -> np.ndarray:
        """(P, M, 4) J_i / min(J_i,off, J_i,on) of every member on every training excitation."""
        return np.stack([self.simulator.raw(X, m.accel_mps2) / self.best[i][None, :]
                         for i, m in enumerate(self.motions)], axis=1)

    def _evaluate(self, X: np.ndarray) -> np.ndarray:
        return self.case_ratios(X).mean(axis=1)


class CaseRatioView(Problem):
    """The same problem with every case's ratio as its 'objectives' (so any engine can evaluate them)."""

    def __init__(self, problem: MarginDesignProblem) -> None:
        self.inner = problem
        super().__init__(problem.n_var, 4 * len(problem.motions), problem.xl, problem.xu)

    def _evaluate(self, X: np.ndarray) -> np.ndarray:
        return self.inner.case_ratios(X).reshape(len(X), -1)


def margin_wins(ratios: np.ndarray) -> np.ndarray:
    """Cases won by >= 1 % per member: ratios (P, n_cases)."""
    return (ratios < 1.0 - MARGIN).sum(axis=1)


def most_margin_wins(ratios: np.ndarray) -> int:
    """Index of the member with the most margin wins, ties broken by the smaller mean ratio."""
    wins = margin_wins(ratios)
    key = -wins.astype(float) + 1e-3 * np.tanh(ratios.mean(axis=1))
    return int(np.argmin(key))


def pick_by_margin_wins(pop: Population, ratios: np.ndarray) -> int:
    """most_margin_wins over the final population (ratios evaluated for pop.X)."""
    if ratios.shape[0] != len(pop):
        raise ConfigError("pick: one row of case ratios per member is needed")
    return most_margin_wins(ratios)
