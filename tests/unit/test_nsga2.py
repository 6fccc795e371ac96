"""NSGA-II CE: sorting and crowding against brute force, front quotas, operators, ZDT1/ZDT2 convergence."""

from __future__ import annotations

import numpy as np
import pytest

from analysis.design.nsga2 import (
    NSGA2CE,
    controlled_elitism_select,
    controlled_elitism_sizes,
    crowding_distance,
    fast_non_dominated_sort,
    hypervolume_2d,
    nonuniform_delta,
    nonuniform_mutation,
    ranks_from_fronts,
)
from analysis.design.problem import ZDT, Problem
from core.errors import ConfigError


def brute_force_ranks(F: np.ndarray) -> np.ndarray:
    """Peel fronts by checking every pair directly (the definition, no bookkeeping)."""
    n = len(F)
    rank = np.full(n, -1)
    level = 0
    while (rank < 0).any():
        left = np.flatnonzero(rank < 0)
        current = [i for i in left
                   if not any(np.all(F[j] <= F[i]) and np.any(F[j] < F[i]) for j in left if j != i)]
        rank[current] = level
        level += 1
    return rank


def brute_force_crowding(F: np.ndarray) -> np.ndarray:
    """Eq. 21-22 written per individual: sum over objectives of the normalized neighbour gap."""
    n, m = F.shape
    d = np.zeros(n)
    for j in range(m):
        order = sorted(range(n), key=lambda i: (F[i, j], i))
        span = F[order[-1], j] - F[order[0], j]
        for pos, i in enumerate(order):
            if pos in (0, n - 1):
                d[i] = np.inf
            elif np.isfinite(d[i]) and span > 0:
                d[i] += (F[order[pos + 1], j] - F[order[pos - 1], j]) / span
    return d


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_non_dominated_sort_matches_brute_force(seed: int) -> None:
    rng = np.random.default_rng(seed)
    F = rng.integers(0, 6, size=(60, 3)).astype(float)  # small integers: many ties and duplicates
    fronts = fast_non_dominated_sort(F)
    np.testing.assert_array_equal(ranks_from_fronts(fronts, len(F)), brute_force_ranks(F))
    assert sorted(np.concatenate(fronts).tolist()) == list(range(len(F)))


def test_crowding_distance_matches_brute_force() -> None:
    rng = np.random.default_rng(4)
    F = rng.random((25, 4))
    np.testing.assert_allclose(crowding_distance(F), brute_force_crowding(F))
    assert np.isinf(crowding_distance(F[:2])).all()


def test_front_sizes_follow_the_geometric_formula() -> None:
    for N in (20, 40, 100, 37):
        sizes = controlled_elitism_sizes(N, 4, 0.5)
        exact = N * (1 - 0.5) / (1 - 0.5**4) * 0.5 ** np.arange(4)
        assert sizes.sum() == N
        assert np.all(np.abs(sizes - exact) < 1.0)
        assert np.all(np.diff(sizes) <= 0)
    with pytest.raises(ConfigError):
        controlled_elitism_sizes(20, 4, 1.0)


def test_controlled_elitism_caps_fronts_and_carries_leftovers() -> None:
    # a pool of 4 fronts, 12 points each: front c is the segment (t + c, 1 - t + c), t in [0, 1], every
    # point of which is dominated by every point of front c - 1; select 20 (quotas 11/5/3/1)
    t = np.linspace(0, 1, 12)
    F = np.vstack([np.column_stack([t + c, 1 - t + c]) for c in (0.0, 1.0, 2.0, 3.0)])
    keep = controlled_elitism_select(F, 20, 4, 0.5)
    ranks = ranks_from_fronts(fast_non_dominated_sort(F), len(F))[keep]
    assert np.bincount(ranks, minlength=4).tolist() == controlled_elitism_sizes(20, 4, 0.5).tolist()
    # a first front with only 3 members hands its unused places to the second front, and so on
    small = np.vstack([F[:3], F[12:48]])
    keep = controlled_elitism_select(small, 20, 4, 0.5)
    counts = np.bincount(ranks_from_fronts(fast_non_dominated_sort(small), len(small))[keep], minlength=4)
    quotas = controlled_elitism_sizes(20, 4, 0.5)
    carried = quotas[0] - 3
    assert counts[0] == 3 and counts[1] == min(12, quotas[1] + carried)
    assert counts[2] == min(12, quotas[2] + quotas[1] + carried - counts[1])
    assert counts.sum() == 20


def test_selection_keeps_the_extremes_of_a_capped_front() -> None:
    F = np.column_stack([np.linspace(0, 1, 30), 1 - np.linspace(0, 1, 30)])
    keep = controlled_elitism_select(F, 10, 4, 0.5)
    assert {0, 29} <= set(keep.tolist())


def test_dynamic_mutation_shrinks_with_generation() -> None:
    rng = np.random.default_rng(0)
    y = np.full(20000, 1.0)
    early = nonuniform_delta(y, 0, 20, 1.0, rng)
    late = nonuniform_delta(y, 18, 20, 1.0, rng)
    assert np.all((early >= 0) & (early <= 1)) and np.all(late <= 1)
    assert late.mean() < 0.5 * early.mean()
    assert np.all(nonuniform_delta(y, 20, 20, 1.0, rng) == 0.0)  # a = m: no change left
    X = np.full((10, 5), 0.5)
    Xm = nonuniform_mutation(X, np.zeros(5), np.ones(5), 3, 0, 20, 1.0, rng)
    assert (Xm != X).sum() <= 3 and np.all((Xm >= 0) & (Xm <= 1))


@pytest.mark.parametrize(("which", "min_hv_ratio"), [(1, 0.9), (2, 0.85)])
def test_converges_on_zdt(which: int, min_hv_ratio: float) -> None:
    problem = ZDT(which, 30)
    pop = NSGA2CE(problem, pop_size=100, n_gen=100, seed=7).run()
    front = pop.pareto().F
    ref = (1.1, 1.1)
    ratio = hypervolume_2d(front, ref) / hypervolume_2d(problem.pareto_front(5000), ref)
    assert ratio >= min_hv_ratio
    # distance to the true front: f2 - (1 - sqrt(f1)) = (g - 1) h, small near convergence
    g = 1 + 9 * pop.pareto().X[:, 1:].mean(axis=1)
    assert np.median(g - 1) < 0.1


def test_ask_tell_is_reproducible_with_a_seed() -> None:
    problem = ZDT(1, 10)

    def run() -> np.ndarray:
        algo = NSGA2CE(problem, pop_size=12, n_gen=5, seed=3)
        while not algo.done:
            X = algo.ask()
            algo.tell(problem.evaluate(X))
        return algo.pop.X

    np.testing.assert_array_equal(run(), run())


def test_ask_tell_misuse_is_reported() -> None:
    algo = NSGA2CE(ZDT(1, 5), pop_size=8, n_gen=1, seed=0)
    with pytest.raises(ConfigError):
        algo.tell(np.zeros((8, 2)))
    algo.ask()
    with pytest.raises(ConfigError):
        algo.tell(np.zeros((7, 2)))
    with pytest.raises(ConfigError):
        NSGA2CE(ZDT(1, 5), pop_size=7)


class _Diverging(Problem):
    name = "diverging"

    def __init__(self) -> None:
        super().__init__(2, 2, 0.0, 1.0)

    def _evaluate(self, X: np.ndarray) -> np.ndarray:
        F = X.copy()
        F[0] = np.nan
        return F


def test_failed_evaluations_are_penalized_not_propagated() -> None:
    F = _Diverging().evaluate(np.full((3, 2), 0.5))
    assert np.all(np.isfinite(F)) and F[0, 0] > 1e3
