"""The optimization problem interface: box bounds, a batched objective evaluation, minimization.

Modeled on pymoo's ``Problem``: subclasses set ``n_var``, ``n_obj`` and the bounds, and implement
``_evaluate(X) -> F`` for a whole population at once, because every problem here is a lockstep
population simulation and evaluating one individual at a time would waste the batch.
"""

from __future__ import annotations

from abc import ABC, abstractmethod

import numpy as np

from core.errors import ConfigError

#: objective value given to an individual whose evaluation produced NaN/inf (diverged simulation);
#: the thesis's calcpi.m sets 2 for a run that did not complete; we use a larger, unmistakable number
PENALTY_OBJECTIVE = 1.0e6


class Problem(ABC):
    """Minimize n_obj objectives over the box xl <= x <= xu (all arrays of length n_var)."""

    name: str = "problem"

    def __init__(self, n_var: int, n_obj: int, xl: np.ndarray | float, xu: np.ndarray | float) -> None:
        if n_var < 1 or n_obj < 1:
            raise ConfigError(f"{self.name}: n_var={n_var} and n_obj={n_obj} must both be >= 1")
        self.n_var = int(n_var)
        self.n_obj = int(n_obj)
        self.xl = np.broadcast_to(np.asarray(xl, dtype=float), (n_var,)).copy()
        self.xu = np.broadcast_to(np.asarray(xu, dtype=float), (n_var,)).copy()
        if not np.all(np.isfinite(self.xl)) or not np.all(np.isfinite(self.xu)) or np.any(self.xu <= self.xl):
            raise ConfigError(f"{self.name}: every bound needs finite xl < xu")

    @property
    def objective_names(self) -> tuple[str, ...]:
        return tuple(f"f{i + 1}" for i in range(self.n_obj))

    def evaluate(self, X: np.ndarray) -> np.ndarray:
        """(P, n_var) -> (P, n_obj); non-finite objectives become PENALTY_OBJECTIVE (dominated by all)."""
        X = np.atleast_2d(np.asarray(X, dtype=float))
        if X.shape[1] != self.n_var:
            raise ConfigError(f"{self.name}: got {X.shape[1]} variables per individual, expected {self.n_var}")
        F = np.asarray(self._evaluate(X), dtype=float)
        if F.shape != (X.shape[0], self.n_obj):
            raise ConfigError(f"{self.name}: _evaluate returned shape {F.shape}, expected {(X.shape[0], self.n_obj)}")
        return np.where(np.isfinite(F), F, PENALTY_OBJECTIVE)

    @abstractmethod
    def _evaluate(self, X: np.ndarray) -> np.ndarray:
        """Objectives of a population (P, n_var) -> (P, n_obj); may return NaN for a failed individual."""


class ZDT(Problem):
    """Zitzler-Deb-Thiele test problems ZDT1 (convex front) and ZDT2 (concave front), x in [0, 1]^n.

    True Pareto front: x2..xn = 0, f1 = x1 in [0, 1], f2 = 1 - sqrt(f1) (ZDT1) or 1 - f1^2 (ZDT2).
    """

    def __init__(self, which: int = 1, n_var: int = 30) -> None:
        if which not in (1, 2):
            raise ConfigError(f"ZDT{which}: only ZDT1 and ZDT2 are implemented")
        self.which = which
        self.name = f"ZDT{which}"
        super().__init__(n_var, 2, 0.0, 1.0)

    def _evaluate(self, X: np.ndarray) -> np.ndarray:
        f1 = X[:, 0]
        g = 1.0 + 9.0 * X[:, 1:].sum(axis=1) / (self.n_var - 1)
        ratio = f1 / g
        h = 1.0 - (np.sqrt(ratio) if self.which == 1 else ratio**2)
        return np.column_stack([f1, g * h])

    def pareto_front(self, n_points: int = 200) -> np.ndarray:
        f1 = np.linspace(0.0, 1.0, n_points)
        f2 = 1.0 - (np.sqrt(f1) if self.which == 1 else f1**2)
        return np.column_stack([f1, f2])
