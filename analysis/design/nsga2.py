"""NSGA-II with controlled elitism (NSGA-II CE; Deb and Goel 2001), as the thesis uses it (section 4, App. B).

One generation: every parent is paired for crossover (the thesis: "all individuals in the parent
population are subjected to a crossover"), a fraction ``mutation_rate`` of the children get one gene
moved by the dynamic (non-uniform) mutation, parents and children are pooled (2N), sorted into
non-dominated fronts, and N survivors are chosen with the controlled-elitism front sizes
n_i = N (1 - r) / (1 - r^K) r^(i-1) (K = 4, r = 0.5): each front gives at most n_i individuals (the
most isolated ones by crowding distance) and a front with fewer than n_i hands its unused places to
the next front. Forcing dominated fronts to survive keeps lateral diversity (thesis 4.6-4.7).

Choices where the thesis is ambiguous or where we deviate (all are constructor options):

* Crossover: ``"blend"`` (BLX-0.5: each child gene uniform in the parents' interval widened by half
  its width on each side; default), ``"sbx"`` (simulated binary crossover, eta 15) or
  ``"single_point"`` (the thesis's simplexovernsga2.m: swap the tails after a random cut). Blend is
  the default because, with the thesis's light mutation (one gene in 30 % of the children) and no
  mating selection, it is the one that reaches the ZDT1/ZDT2 fronts in 100 x 100 evaluations
  (measured: hypervolume 0.96 / 0.93 of the true front; single-point 0.89 / 0.61, SBX far less).
* Mutation rate 0.3 of the children, one gene each (runopt_gauss.m: ``mutrate = .3``,
  ``mutnum = mutrate*popsize``; nonunifmutatensga2.m mutates one gene). The text's "2%" (a dropped
  zero of 20 %) refers to the F6/ZDT4 examples; NCREE_BENCHMARK.md also reads 0.3.
* Mutation step Delta = y (1 - g^((1 - a/m)^b)), y the distance to the bound in the random direction,
  g ~ U(0, 1), a the generation, m the mutation horizon. The shape b = 1 (the text: "a shape factor of
  1 is selected"; the code comment says "usually use 3" and runopt passes 3). m defaults to 1.5 x the
  number of generations, as runopt's mutgennum 30 against gennum 20, so the step never vanishes.
* Crowding distance: summed over objectives (eq. 22) with each objective's gap normalized by its
  range in the front (Deb et al. 2002; the thesis's calccrowddist.m sums raw gaps, ``normalize=False``)
  and infinite at the extremes (calccrowddist.m uses 99999).
* A front larger than its quota keeps its most isolated members (Deb and Goel); the thesis's
  NSGA2.m "Case 2" draws them by binary tournament instead (``front_fill="tournament"``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from analysis.design.problem import Problem
from core.errors import ConfigError

CROSSOVERS = ("sbx", "blend", "single_point")
FRONT_FILLS = ("crowding", "tournament")


# ----------------------------------------------------------------------------------------------
# Sorting and crowding


def dominance_matrix(F: np.ndarray) -> np.ndarray:
    """D[i, j] = True when i dominates j (no worse in every objective, better in at least one)."""
    le = np.all(F[:, None, :] <= F[None, :, :], axis=2)
    lt = np.any(F[:, None, :] < F[None, :, :], axis=2)
    return le & lt


def fast_non_dominated_sort(F: np.ndarray) -> list[np.ndarray]:
    """Fronts (arrays of indices into F), best first, by Deb's counting sort on the dominance matrix."""
    F = np.asarray(F, dtype=float)
    n = F.shape[0]
    if n == 0:
        return []
    D = dominance_matrix(F)
    dominated_by = D.sum(axis=0)  # how many dominate each individual
    fronts: list[np.ndarray] = []
    current = np.flatnonzero(dominated_by == 0)
    remaining = dominated_by.copy()
    while current.size:
        fronts.append(current)
        remaining[current] = -1
        remaining -= D[current].sum(axis=0)
        current = np.flatnonzero(remaining == 0)
    return fronts


def ranks_from_fronts(fronts: list[np.ndarray], n: int) -> np.ndarray:
    """Rank per individual, 0 for the first (non-dominated) front."""
    rank = np.full(n, -1, dtype=int)
    for i, front in enumerate(fronts):
        rank[front] = i
    return rank


def crowding_distance(F: np.ndarray, normalize: bool = True) -> np.ndarray:
    """Crowding distance of each member of one front, summed over objectives (thesis eqs. 21-22).

    The extremes of every objective get inf, so the spread of the front is never lost.
    """
    F = np.asarray(F, dtype=float)
    n, m = F.shape
    dist = np.zeros(n)
    if n <= 2:
        dist[:] = np.inf
        return dist
    for j in range(m):
        order = np.argsort(F[:, j], kind="stable")
        f = F[order, j]
        span = f[-1] - f[0]
        dist[order[0]] = dist[order[-1]] = np.inf
        if normalize and span <= 0:
            continue
        gaps = (f[2:] - f[:-2]) / (span if normalize else 1.0)
        dist[order[1:-1]] += gaps
    return dist


def controlled_elitism_sizes(n_pop: int, n_fronts: int = 4, r: float = 0.5) -> np.ndarray:
    """Integer front quotas n_i = N (1-r)/(1-r^K) r^(i-1), i = 1..K (eq. 23), summing exactly to N.

    Largest-remainder rounding keeps the total at N (the geometric values are rarely integers).
    """
    if n_pop < 1 or n_fronts < 1:
        raise ConfigError(f"controlled elitism: N={n_pop} and K={n_fronts} must be >= 1")
    if not 0.0 < r < 1.0:
        raise ConfigError(f"controlled elitism: r={r} must be in (0, 1) (the thesis uses 0.5)")
    exact = n_pop * (1 - r) / (1 - r**n_fronts) * r ** np.arange(n_fronts)
    sizes = np.floor(exact).astype(int)
    short = n_pop - int(sizes.sum())
    order = np.argsort(-(exact - sizes), kind="stable")
    sizes[order[:short]] += 1
    return sizes


def crowded_order(rank: np.ndarray, crowd: np.ndarray) -> np.ndarray:
    """Indices best-first by the crowded comparison: lower rank, then larger crowding distance."""
    return np.lexsort((-crowd, rank))


def _tournament_pick(idx: np.ndarray, crowd: np.ndarray, k: int, rng: np.random.Generator) -> np.ndarray:
    """k of idx (one front) by repeated binary tournaments on crowding distance, without replacement."""
    pool = list(idx)
    chosen: list[int] = []
    while len(chosen) < k:
        if len(pool) == 1:
            chosen.append(pool.pop())
            continue
        a, b = rng.choice(len(pool), size=2, replace=False)
        win = a if crowd[pool[a]] >= crowd[pool[b]] else b
        chosen.append(pool.pop(win))
    return np.asarray(chosen, dtype=int)


def controlled_elitism_select(F: np.ndarray, n_select: int, n_fronts: int = 4, r: float = 0.5,
                              front_fill: str = "crowding", rng: np.random.Generator | None = None,
                              normalize_crowding: bool = True) -> np.ndarray:
    """Indices of n_select survivors of the pool F by controlled elitism (Deb and Goel 2001).

    Front i (i < K) may give up to its quota; unused places pass to the next front; fronts past K get
    only what is carried over. If the fronts cannot fill N (large early fronts, few later ones), the
    rest come from the unchosen individuals in crowded-comparison order.
    """
    if front_fill not in FRONT_FILLS:
        raise ConfigError(f"front_fill={front_fill!r}; choose one of {FRONT_FILLS}")
    n = F.shape[0]
    if n_select > n:
        raise ConfigError(f"cannot select {n_select} survivors from a pool of {n}")
    rng = rng or np.random.default_rng()
    fronts = fast_non_dominated_sort(F)
    rank = ranks_from_fronts(fronts, n)
    crowd = np.zeros(n)
    for front in fronts:
        crowd[front] = crowding_distance(F[front], normalize_crowding)
    quotas = controlled_elitism_sizes(n_select, n_fronts, r)
    chosen: list[int] = []
    carry = 0
    for i, front in enumerate(fronts):
        quota = (int(quotas[i]) if i < n_fronts else 0) + carry
        take = min(quota, front.size)
        if take == front.size:
            picked = front
        elif front_fill == "tournament":
            picked = _tournament_pick(front, crowd, take, rng)
        else:
            picked = front[np.argsort(-crowd[front], kind="stable")[:take]]
        chosen.extend(int(j) for j in picked)
        carry = quota - take
    if len(chosen) < n_select:
        taken = np.zeros(n, dtype=bool)
        taken[chosen] = True
        rest = [int(j) for j in crowded_order(rank, crowd) if not taken[j]]
        chosen.extend(rest[: n_select - len(chosen)])
    return np.asarray(chosen[:n_select], dtype=int)


# ----------------------------------------------------------------------------------------------
# Variation


def sbx_crossover(p1: np.ndarray, p2: np.ndarray, xl: np.ndarray, xu: np.ndarray, rng: np.random.Generator,
                  eta: float = 15.0, prob_var: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """Simulated binary crossover (Deb and Agrawal 1995) for pairs of rows, bounded by clipping."""
    u = rng.random(p1.shape)
    beta = np.where(u <= 0.5, (2 * u) ** (1 / (eta + 1)), (1 / (2 * (1 - u))) ** (1 / (eta + 1)))
    swap = rng.random(p1.shape) < prob_var
    beta = np.where(swap, beta, 1.0)
    c1 = 0.5 * ((1 + beta) * p1 + (1 - beta) * p2)
    c2 = 0.5 * ((1 - beta) * p1 + (1 + beta) * p2)
    return np.clip(c1, xl, xu), np.clip(c2, xl, xu)


def blend_crossover(p1: np.ndarray, p2: np.ndarray, xl: np.ndarray, xu: np.ndarray, rng: np.random.Generator,
                    alpha: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """BLX-alpha: each child gene uniform in the parents' interval widened by alpha on each side."""
    lo, hi = np.minimum(p1, p2), np.maximum(p1, p2)
    width = hi - lo
    a, b = lo - alpha * width, hi + alpha * width
    c1 = a + rng.random(p1.shape) * (b - a)
    c2 = a + rng.random(p1.shape) * (b - a)
    return np.clip(c1, xl, xu), np.clip(c2, xl, xu)


def single_point_crossover(p1: np.ndarray, p2: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """The thesis's simplexovernsga2.m: cut after a random gene 1..n-1 and swap the tails."""
    n_pairs, n_var = p1.shape
    cut = rng.integers(1, max(n_var, 2), size=n_pairs)
    tail = np.arange(n_var)[None, :] >= cut[:, None]
    return np.where(tail, p2, p1), np.where(tail, p1, p2)


def nonuniform_delta(y: np.ndarray, generation: int, horizon: float, shape_b: float,
                     rng: np.random.Generator) -> np.ndarray:
    """Delta = y (1 - g^((1 - a/m)^b)) (thesis eq. 20): large early, shrinking as a approaches m."""
    g = rng.random(np.shape(y))
    frac = min(max(generation / horizon, 0.0), 1.0)
    return y * (1.0 - g ** ((1.0 - frac) ** shape_b))


def nonuniform_mutation(X: np.ndarray, xl: np.ndarray, xu: np.ndarray, n_mutants: int, generation: int,
                        horizon: float, shape_b: float, rng: np.random.Generator) -> np.ndarray:
    """nonunifmutatensga2.m: n_mutants random children each get one random gene moved toward a bound."""
    X = X.copy()
    if n_mutants <= 0 or X.shape[0] == 0:
        return X
    rows = rng.integers(0, X.shape[0], size=n_mutants)
    genes = rng.integers(0, X.shape[1], size=n_mutants)
    up = rng.random(n_mutants) < 0.5
    for row, gene, to_upper in zip(rows, genes, up, strict=True):
        x = X[row, gene]
        y = (xu[gene] - x) if to_upper else (x - xl[gene])
        d = float(nonuniform_delta(np.asarray(y), generation, horizon, shape_b, rng))
        X[row, gene] = x + d if to_upper else x - d
    return np.clip(X, xl, xu)


# ----------------------------------------------------------------------------------------------
# The algorithm


@dataclass
class Population:
    """Decision variables, objectives, rank (0 = non-dominated) and crowding distance per individual."""

    X: np.ndarray
    F: np.ndarray
    rank: np.ndarray
    crowding: np.ndarray

    def __len__(self) -> int:
        return self.X.shape[0]

    def pareto(self) -> Population:
        keep = self.rank == 0
        return Population(self.X[keep], self.F[keep], self.rank[keep], self.crowding[keep])


def ranked(X: np.ndarray, F: np.ndarray, normalize_crowding: bool = True) -> Population:
    """A Population with ranks and crowding distances filled in."""
    fronts = fast_non_dominated_sort(F)
    rank = ranks_from_fronts(fronts, F.shape[0])
    crowd = np.zeros(F.shape[0])
    for front in fronts:
        crowd[front] = crowding_distance(F[front], normalize_crowding)
    return Population(X, F, rank, crowd)


@dataclass
class NSGA2CE:
    """NSGA-II with controlled elitism, driven by ask/tell (pymoo style) or by ``run``.

    ``ask()`` returns the individuals to evaluate (the random initial population first, then each
    generation's children); ``tell(F)`` gives their objectives and does the survival step.
    """

    problem: Problem
    pop_size: int = 20
    n_gen: int = 20
    seed: int | None = None
    n_fronts: int = 4
    r: float = 0.5
    crossover: str = "blend"
    sbx_eta: float = 15.0
    blend_alpha: float = 0.5
    mutation_rate: float = 0.3
    mutation_shape_b: float = 1.0
    mutation_horizon: float | None = None
    front_fill: str = "crowding"
    normalize_crowding: bool = True
    initial_X: np.ndarray | None = None
    history: list[np.ndarray] = field(default_factory=list)

    def __post_init__(self) -> None:
        if self.pop_size < 4 or self.pop_size % 2:
            raise ConfigError(f"pop_size={self.pop_size}: use an even number >= 4 (parents are paired)")
        if self.n_gen < 1:
            raise ConfigError(f"n_gen={self.n_gen} must be >= 1")
        if self.crossover not in CROSSOVERS:
            raise ConfigError(f"crossover={self.crossover!r}; choose one of {CROSSOVERS}")
        if not 0.0 <= self.mutation_rate <= 1.0:
            raise ConfigError(f"mutation_rate={self.mutation_rate} must be in [0, 1]")
        if self.mutation_shape_b <= 0:
            raise ConfigError(f"mutation_shape_b={self.mutation_shape_b} must be > 0")
        controlled_elitism_sizes(self.pop_size, self.n_fronts, self.r)  # validates K and r
        self.rng = np.random.default_rng(self.seed)
        self.generation = 0  # 0 = initial population not yet evaluated
        self.pop: Population | None = None
        self._asked: np.ndarray | None = None

    @property
    def horizon(self) -> float:
        return self.mutation_horizon if self.mutation_horizon is not None else 1.5 * self.n_gen

    @property
    def done(self) -> bool:
        return self.generation > self.n_gen

    def _initial(self) -> np.ndarray:
        p = self.problem
        if self.initial_X is not None:
            X0 = np.clip(np.atleast_2d(np.asarray(self.initial_X, dtype=float)), p.xl, p.xu)
            if X0.shape != (self.pop_size, p.n_var):
                raise ConfigError(f"initial_X has shape {X0.shape}, expected {(self.pop_size, p.n_var)}")
            return X0
        return p.xl + self.rng.random((self.pop_size, p.n_var)) * (p.xu - p.xl)

    def _offspring(self) -> np.ndarray:
        """Children of the current parents: every parent crossed once (random pairs), then mutation."""
        if self.pop is None:
            raise ConfigError("no parents yet: tell() the initial population first")
        p = self.problem
        order = self.rng.permutation(self.pop_size)
        a, b = self.pop.X[order[0::2]], self.pop.X[order[1::2]]
        if self.crossover == "sbx":
            c1, c2 = sbx_crossover(a, b, p.xl, p.xu, self.rng, self.sbx_eta)
        elif self.crossover == "blend":
            c1, c2 = blend_crossover(a, b, p.xl, p.xu, self.rng, self.blend_alpha)
        else:
            c1, c2 = single_point_crossover(a, b, self.rng)
        children = np.vstack([c1, c2])
        n_mut = int(round(self.mutation_rate * self.pop_size))
        return nonuniform_mutation(children, p.xl, p.xu, n_mut, self.generation, self.horizon,
                                   self.mutation_shape_b, self.rng)

    def ask(self) -> np.ndarray:
        """The next batch to evaluate: (pop_size, n_var)."""
        if self.done:
            raise ConfigError(f"the run is complete ({self.n_gen} generations); start a new NSGA2CE")
        self._asked = self._initial() if self.pop is None else self._offspring()
        return self._asked.copy()

    def tell(self, F: np.ndarray) -> Population:
        """Objectives of the last ask(); survivors become the new parents. Returns them."""
        if self._asked is None:
            raise ConfigError("tell() without a matching ask()")
        F = np.asarray(F, dtype=float)
        if F.shape != (self._asked.shape[0], self.problem.n_obj):
            raise ConfigError(f"tell: F has shape {F.shape}, expected {(self._asked.shape[0], self.problem.n_obj)}")
        if self.pop is None:
            X_all, F_all = self._asked, F
        else:
            X_all, F_all = np.vstack([self.pop.X, self._asked]), np.vstack([self.pop.F, F])
        keep = controlled_elitism_select(F_all, self.pop_size, self.n_fronts, self.r, self.front_fill, self.rng,
                                         self.normalize_crowding) if self.pop is not None else np.arange(len(F))
        self.pop = ranked(X_all[keep], F_all[keep], self.normalize_crowding)
        self.history.append(self.pop.F.copy())
        self._asked = None
        self.generation += 1
        return self.pop

    def run(self, callback: Callable[[NSGA2CE], None] | None = None) -> Population:
        """Initial population plus n_gen generations; callback after each (e.g. a progress bar)."""
        while not self.done:
            self.tell(self.problem.evaluate(self.ask()))
            if callback is not None:
                callback(self)
        if self.pop is None:
            raise ConfigError("the run produced no population")
        return self.pop


def hypervolume_2d(F: np.ndarray, ref: tuple[float, float]) -> float:
    """Area dominated by the points F (minimization) and bounded by ref; for 2-objective tests."""
    F = np.asarray(F, dtype=float)
    F = F[np.all(F < np.asarray(ref), axis=1)]
    if F.size == 0:
        return 0.0
    F = F[np.argsort(F[:, 0])]
    area, best_f2 = 0.0, ref[1]
    for f1, f2 in F:
        if f2 < best_f2:
            area += (ref[0] - f1) * (best_f2 - f2)
            best_f2 = f2
    return float(area)


def compromise_index(F: np.ndarray, how: str = "minmax") -> int:
    """The compromise pick from a set: ``minmax`` minimizes max_j F_j, ``sum`` minimizes sum_j F_j.

    The J's and the sysid errors are already normalized (ratios), so no further scaling is applied.
    """
    F = np.asarray(F, dtype=float)
    if how == "minmax":
        key = F.max(axis=1) + 1e-9 * F.sum(axis=1)  # ties broken by the sum
    elif how == "sum":
        key = F.sum(axis=1)
    else:
        raise ConfigError(f"compromise {how!r}: use 'minmax' or 'sum'")
    return int(np.argmin(key))
