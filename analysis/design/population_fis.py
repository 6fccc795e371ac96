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
from typing import TYPE_CHECKING, Any

import numpy as np
from numba import njit

from core.errors import ConfigError
from fis.compiled import trapezoid_weights

if TYPE_CHECKING:
    from fis.model import FIS

GA_GRID_POINTS = 101
OUTPUT_FORMS = ("mamdani", "sugeno")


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
    #: what each input reads (``accel:N``, ``drift:N``, ``drift_vel:N``, ``force:X``); () = accel:1..n_inputs
    sources: tuple[str, ...] = ()
    #: each input's universe; () = input_range for every input
    input_ranges: tuple[tuple[float, float], ...] = ()
    output_form: str = "mamdani"    # "mamdani" (centroid) or "sugeno" (zero order: one constant per rule)
    switch: bool = False            # one more gene per output: the threshold of an on/off command

    def __post_init__(self) -> None:
        if self.n_rules < 1 or self.n_inputs < 1 or self.n_outputs < 1:
            raise ConfigError("controller layout: rules, inputs and outputs must all be >= 1")
        if not 0 < self.sigma_min < self.sigma_max:
            raise ConfigError(f"controller layout: need 0 < sigma_min={self.sigma_min} < sigma_max={self.sigma_max}")
        if self.sources and len(self.sources) != self.n_inputs:
            raise ConfigError(f"controller layout: {len(self.sources)} sources for {self.n_inputs} inputs")
        if self.input_ranges and len(self.input_ranges) != self.n_inputs:
            raise ConfigError(f"controller layout: {len(self.input_ranges)} input ranges for {self.n_inputs} inputs")
        if any(not lo < hi for lo, hi in self.input_ranges):
            raise ConfigError(f"controller layout: input ranges {self.input_ranges} need lower < upper")
        if self.output_form not in OUTPUT_FORMS:
            raise ConfigError(f"controller layout: output form {self.output_form!r}; use one of {OUTPUT_FORMS}")

    @property
    def n_vars(self) -> int:
        return self.n_inputs + self.n_outputs

    @property
    def n_mf_genes(self) -> int:
        return self.n_rules * self.n_vars * 2

    @property
    def n_genes(self) -> int:
        return self.n_mf_genes + (self.n_outputs if self.switch else 0)

    @property
    def input_sources(self) -> tuple[str, ...]:
        return self.sources or tuple(f"accel:{i + 1}" for i in range(self.n_inputs))

    @property
    def ranges(self) -> tuple[tuple[float, float], ...]:
        """Each input's universe."""
        return self.input_ranges or tuple(self.input_range for _ in range(self.n_inputs))

    @property
    def is_accel_mamdani(self) -> bool:
        """The thesis's form: floor accelerations in order, centroid outputs, no switch."""
        return (self.input_sources == tuple(f"accel:{i + 1}" for i in range(self.n_inputs))
                and self.output_form == "mamdani" and not self.switch)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(xl, xu) per gene: centers in the variable's universe, sigmas in [sigma_min, sigma_max]."""
        lo = np.zeros((self.n_rules, self.n_vars, 2))
        hi = np.zeros_like(lo)
        ranges = self.ranges
        for v in range(self.n_vars):
            a, b = ranges[v] if v < self.n_inputs else self.output_range
            # input sigmas scale with the universe's half-width (1 on the thesis's +-1 m/s^2), so a universe
            # widened to the training PGA keeps the thesis's MF shapes relative to it
            scale = (b - a) / 2 if v < self.n_inputs else 1.0
            lo[:, v, 0], hi[:, v, 0] = a, b
            lo[:, v, 1], hi[:, v, 1] = self.sigma_min * scale, self.sigma_max * scale
        xl, xu = lo.ravel(), hi.ravel()
        if self.switch:  # thresholds strictly inside the output range, so both states stay reachable
            a, b = self.output_range
            margin = 0.02 * (b - a)
            xl = np.concatenate([xl, np.full(self.n_outputs, a + margin)])
            xu = np.concatenate([xu, np.full(self.n_outputs, b - margin)])
        return xl, xu

    def decode(self, X: np.ndarray) -> np.ndarray:
        """(P, n_genes) -> params (P, rules, vars, 2) with [..., 0] = center and [..., 1] = sigma."""
        X = self._genes(X)
        return X[:, : self.n_mf_genes].reshape(X.shape[0], self.n_rules, self.n_vars, 2).copy()

    def thresholds(self, X: np.ndarray) -> np.ndarray:
        """(P, n_outputs) switch thresholds in V; NaN where the output does not switch."""
        X = self._genes(X)
        if not self.switch:
            return np.full((X.shape[0], self.n_outputs), np.nan)
        return X[:, self.n_mf_genes:].copy()

    def _genes(self, X: np.ndarray) -> np.ndarray:
        X = np.atleast_2d(np.asarray(X, dtype=float))
        if X.shape[1] != self.n_genes:
            raise ConfigError(f"controller layout: {X.shape[1]} genes, expected {self.n_genes} "
                              f"({self.n_rules} rules x {self.n_vars} variables x 2"
                              + (f" + {self.n_outputs} thresholds)" if self.switch else ")"))
        return X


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
                      description: str = "", damper_names: tuple[str, ...] = ()) -> FIS:
    """The fis.model FIS of one chromosome: every variable has one MF per rule (gaussmf [sigma c], or a
    Sugeno constant [c]); inputs carry their source and outputs their switch threshold unless the layout is
    the thesis's accelerometer-only Mamdani form (whose file is the thesis's, unchanged).

    Outputs are named after the dampers they drive (``cmd_A_V``) when damper_names are given.
    """
    from fis.model import FIS, MF, Rule, Variable

    n_out = layout.n_outputs
    labels = damper_names if len(damper_names) == n_out else tuple(str(o + 1) for o in range(n_out))
    params = layout.decode(x)[0]
    thresholds = layout.thresholds(x)[0]
    plain = layout.is_accel_mamdani
    inputs = []
    for i, (src, rng) in enumerate(zip(layout.input_sources, layout.ranges, strict=True)):
        extra: dict[str, Any] = {} if plain else {"source": src}
        inputs.append(Variable(source_variable_name(src), rng,
                               [MF(f"r{r + 1}", "gaussmf", (params[r, i, 1], params[r, i, 0]))
                                for r in range(layout.n_rules)], **extra))
    n_in = layout.n_inputs
    sugeno = layout.output_form == "sugeno"
    outputs = []
    for o in range(n_out):
        mfs = [MF(f"r{r + 1}", "constant", (params[r, n_in + o, 0],)) if sugeno
               else MF(f"r{r + 1}", "gaussmf", (params[r, n_in + o, 1], params[r, n_in + o, 0]))
               for r in range(layout.n_rules)]
        extra = {"switch_threshold_V": float(thresholds[o])} if layout.switch else {}
        outputs.append(Variable(f"cmd_{labels[o]}_V", layout.output_range, mfs, **extra))
    rules = [Rule(tuple([r + 1] * layout.n_inputs), tuple([r + 1] * layout.n_outputs)) for r in range(layout.n_rules)]
    ops: dict[str, Any] = {"defuzz_method": "wtaver"} if sugeno else {}
    return FIS(name, "sugeno" if sugeno else "mamdani", inputs, outputs, rules, description=description,
               **ops).validate()


#: the unit each source kind's variable name carries
_SOURCE_UNITS = {"accel": "mps2", "drift": "m", "drift_vel": "mps", "force": "N"}


def source_variable_name(source: str) -> str:
    """``accel:1`` -> ``accel_1_mps2``, ``drift_vel:2`` -> ``drift_vel_2_mps``, ``force:A`` -> ``force_A_N``."""
    kind, _, arg = source.partition(":")
    return f"{kind}_{arg}_{_SOURCE_UNITS.get(kind, '')}".rstrip("_")
