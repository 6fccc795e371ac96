"""A population of thesis-shaped Mamdani controllers evaluated together, one tick at a time.

Chromosome (real-coded, thesis section 4.3 and fitfunc1_gauss.m): for each of the R rules, for each
variable (inputs first, then outputs), a Gaussian MF exp(-(x - c)^2 / (2 sigma^2)) given as
(center, sigma). Gene index = (rule * n_vars + var) * 2 + {0: center, 1: sigma}. Rule r uses MF r
of every variable, so every rule owns its MFs (MISO: 10 x 4 x 2 = 80 genes, MIMO 10 x 5 x 2 = 100).

Inference (MATLAB defaults, as the thesis): inputs saturated to their universes, AND = min,
implication = min, aggregation = max, centroid on a uniform output grid with trapezoid weights, the
middle of the output range when nothing fires. This is the semantics of ``fis.compiled``; the kernel
here is specialized for the GA: the output MFs are sampled on the grid once per individual (they do
not change during a simulation), so a tick is only exps for the antecedents and min/max on the grid.
The GA uses a coarser grid (101 points, MATLAB's default) than the deployed evaluator (1001); the
chosen controller is re-validated with ``fis.controller.FISController`` at its own grid.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from core.errors import ConfigError
from fis.compiled import trapezoid_weights

GA_GRID_POINTS = 101


@dataclass(frozen=True)
class ControllerLayout:
    """Shape and universes of the controllers the GA designs."""

    n_rules: int = 10
    n_inputs: int = 3
    n_outputs: int = 1
    input_range: tuple[float, float] = (-1.0, 1.0)     # m/s^2, absolute floor acceleration
    output_range: tuple[float, float] = (0.0, 1.2)     # V, command to the damper's current driver
    sigma_min: float = 0.02   # the seed code's sigma range is (0, 0.4]; 0 would be a degenerate MF
    sigma_max: float = 0.4

    def __post_init__(self) -> None:
        if self.n_rules < 1 or self.n_inputs < 1 or self.n_outputs < 1:
            raise ConfigError("controller layout: rules, inputs and outputs must all be >= 1")
        if not 0 < self.sigma_min < self.sigma_max:
            raise ConfigError(f"controller layout: need 0 < sigma_min={self.sigma_min} < sigma_max={self.sigma_max}")

    @property
    def n_vars(self) -> int:
        return self.n_inputs + self.n_outputs

    @property
    def n_genes(self) -> int:
        return self.n_rules * self.n_vars * 2

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(xl, xu) per gene: centers in the variable's universe, sigmas in [sigma_min, sigma_max]."""
        lo = np.zeros((self.n_rules, self.n_vars, 2))
        hi = np.zeros_like(lo)
        # input sigmas scale with the universe's half-width (1 on the thesis's +-1 m/s^2), so a universe
        # widened to the training PGA keeps the thesis's MF shapes relative to it
        half_width = (self.input_range[1] - self.input_range[0]) / 2
        for v in range(self.n_vars):
            a, b = self.input_range if v < self.n_inputs else self.output_range
            scale = half_width if v < self.n_inputs else 1.0
            lo[:, v, 0], hi[:, v, 0] = a, b
            lo[:, v, 1], hi[:, v, 1] = self.sigma_min * scale, self.sigma_max * scale
        return lo.ravel(), hi.ravel()

    def decode(self, X: np.ndarray) -> np.ndarray:
        """(P, n_genes) -> params (P, rules, vars, 2) with [..., 0] = center and [..., 1] = sigma."""
        X = np.atleast_2d(np.asarray(X, dtype=float))
        if X.shape[1] != self.n_genes:
            raise ConfigError(f"controller layout: {X.shape[1]} genes, expected {self.n_genes} "
                              f"({self.n_rules} rules x {self.n_vars} variables x 2)")
        return X.reshape(X.shape[0], self.n_rules, self.n_vars, 2).copy()


@njit(cache=True)
def sample_output_mfs(params: np.ndarray, n_inputs: int, grid: np.ndarray, table: np.ndarray) -> None:
    """table[p, o, r, g] = output MF of rule r for output o, individual p, at grid[o, g]."""
    P, R, V, _ = params.shape
    n_out = V - n_inputs
    G = grid.shape[1]
    for p in range(P):
        for o in range(n_out):
            for r in range(R):
                c = params[p, r, n_inputs + o, 0]
                s = params[p, r, n_inputs + o, 1]
                inv = 1.0 / (2.0 * s * s)
                for g in range(G):
                    d = grid[o, g] - c
                    table[p, o, r, g] = np.exp(-d * d * inv)


@njit(cache=True)
def population_fis_eval(params: np.ndarray, table: np.ndarray, grid: np.ndarray, wy: np.ndarray,
                        w: np.ndarray, in_lo: float, in_hi: float, out_mid: np.ndarray, x: np.ndarray,
                        out: np.ndarray) -> None:
    """out[p, o] = FIS p's output o at inputs x[p] (min AND, min implication, max aggregation, centroid).

    params (P, R, V, 2), table (P, n_out, R, G) from sample_output_mfs, grid/w/wy (n_out, G) with the
    trapezoid weights w and w * y, x (P, n_in) raw inputs (saturated here), out (P, n_out).
    """
    P, R, V, _ = params.shape
    n_in = x.shape[1]
    n_out = V - n_in
    G = grid.shape[1]
    fire = np.empty(R)
    for p in range(P):
        for r in range(R):
            f = 1.0
            for i in range(n_in):
                v = x[p, i]
                if v < in_lo:
                    v = in_lo
                elif v > in_hi:
                    v = in_hi
                d = v - params[p, r, i, 0]
                s = params[p, r, i, 1]
                m = np.exp(-d * d / (2.0 * s * s))
                if m < f:
                    f = m
            fire[r] = f
        for o in range(n_out):
            num = 0.0
            den = 0.0
            for g in range(G):
                agg = 0.0
                for r in range(R):
                    m = table[p, o, r, g]
                    if fire[r] < m:
                        m = fire[r]
                    if m > agg:
                        agg = m
                num += wy[o, g] * agg
                den += w[o, g] * agg
            out[p, o] = num / den if den > 0.0 else out_mid[o]


class PopulationFIS:
    """P controllers of one layout, ready to evaluate each tick: ``evaluate(accel (P, n_in)) -> (P, n_out)``."""

    def __init__(self, layout: ControllerLayout, X: np.ndarray, n_grid: int = GA_GRID_POINTS) -> None:
        if n_grid < 3:
            raise ConfigError(f"n_grid={n_grid}: use at least 3 output grid points")
        self.layout = layout
        self.params = np.ascontiguousarray(layout.decode(X))
        self.params[..., 1] = np.maximum(self.params[..., 1], 1e-9)  # a zero sigma would divide by zero
        lo, hi = layout.output_range
        y = np.linspace(lo, hi, n_grid)
        self.grid = np.ascontiguousarray(np.tile(y, (layout.n_outputs, 1)))
        self.w = np.ascontiguousarray(np.tile(trapezoid_weights(y), (layout.n_outputs, 1)))
        self.wy = self.w * self.grid
        self.out_mid = np.full(layout.n_outputs, 0.5 * (lo + hi))
        P = self.params.shape[0]
        self.table = np.zeros((P, layout.n_outputs, layout.n_rules, n_grid))
        sample_output_mfs(self.params, layout.n_inputs, self.grid, self.table)
        self.out = np.zeros((P, layout.n_outputs))

    @property
    def population(self) -> int:
        return self.params.shape[0]

    def evaluate(self, x: np.ndarray) -> np.ndarray:
        """Commands (P, n_out) for inputs (P, n_in); the returned buffer is reused by the next call."""
        lo, hi = self.layout.input_range
        population_fis_eval(self.params, self.table, self.grid, self.wy, self.w, lo, hi, self.out_mid,
                            np.ascontiguousarray(x, dtype=np.float64), self.out)
        return self.out


def individual_to_fis(layout: ControllerLayout, x: np.ndarray, name: str = "ga_designed",
                      description: str = "", damper_names: tuple[str, ...] = ()):  # noqa: ANN201 - fis.model.FIS
    """The fis.model FIS of one chromosome: every variable has one gaussmf [sigma c] per rule.

    Outputs are named after the dampers they drive (``cmd_A_V``) when damper_names are given.
    """
    from fis.model import FIS, MF, Rule, Variable

    n_out = layout.n_outputs
    labels = damper_names if len(damper_names) == n_out else tuple(str(o + 1) for o in range(n_out))

    params = layout.decode(x)[0]
    inputs = [Variable(f"accel_{i + 1}_mps2", layout.input_range,
                       [MF(f"r{r + 1}", "gaussmf", (params[r, i, 1], params[r, i, 0])) for r in range(layout.n_rules)])
              for i in range(layout.n_inputs)]
    n_in = layout.n_inputs
    outputs = [Variable(f"cmd_{labels[o]}_V", layout.output_range,
                        [MF(f"r{r + 1}", "gaussmf", (params[r, n_in + o, 1], params[r, n_in + o, 0]))
                         for r in range(layout.n_rules)])
               for o in range(layout.n_outputs)]
    rules = [Rule(tuple([r + 1] * layout.n_inputs), tuple([r + 1] * layout.n_outputs)) for r in range(layout.n_rules)]
    return FIS(name, "mamdani", inputs, outputs, rules, description=description).validate()
