"""ANFIS (Jang 1993) for first-order Sugeno FISs with grid-partitioned gbell MFs, plus the thesis's "seat".

The model works on its own parameter arrays (it needs its own forward pass and gradients); ``to_fis``
exports the trained model as a ``fis.model.FIS`` (first-order Sugeno, gbellmf, prod AND, wtaver) that the
FIS engine evaluates to the same numbers.

Forward pass (N samples, n inputs, R = prod(m_i) rules, rule r uses MF j_ri of input i):
    mu_ij = 1 / (1 + |(x_i - c_ij) / a_ij|^(2 b_ij))          gbell
    w_r   = prod_i mu_{i, j_ri}                              prod AND
    core  = sum_r w_r f_r / sum_r w_r,  f_r = p_r . x + q_r    wtaver, linear consequents
    y     = (1 - s) core,  s = prod_{i in seat inputs} seat_i(x_i)      (no seat: s = 0)

The seat. The thesis (section 3, Fig. 41) adds one narrow MF at zero to displacement and velocity, an
all-one MF to voltage and one rule with output 0. Inside a wtaver FIS that rule only dilutes the others:
at the origin y = sum w_r f_r / (sum w_r + 1), which is smaller but not zero, so a structure at rest
still feels a force. Here the seat rule's output 0 is instead *blended* with the other rules by the
seat's firing s: y = s * 0 + (1 - s) * core. The seat MFs are gbells centred exactly at 0, so at zero
displacement and velocity s == 1.0 exactly (0**(2b) = 0), 1 - s == 0.0 and y == 0.0 exactly in floating
point, whatever the voltage; a few seat widths away s ~ 0 and the model is the plain FIS. The seat
is included while training (the least squares step sees the (1 - s) factor), so the rules compensate
for it. A plain wtaver FIS cannot express the product (1 - s) * core (a rule has one MF per input), so
``to_fis`` exports the core rules and the seat is stored next to it (see ``fis.damper_model``).

Training is MATLAB ``anfis``'s hybrid learning: each epoch solves the consequents by least squares
with the premise parameters fixed, records the training RMSE, then takes one gradient step on the
premise parameters (a, b, c) of length ``step_size`` (Jang's eta = k / ||dE/dp||). The step size grows
by ``ss_inc_rate`` after 4 consecutive error decreases and shrinks by ``ss_dec_rate`` after two
consecutive oscillations (up-down-up-down), as MATLAB does. The model with the lowest checking RMSE is
returned (the training-best one when no checking data are given).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from core.errors import DataError, UsageError

if TYPE_CHECKING:
    from fis.model import FIS

#: smallest allowed gbell width a and shape b (keeps the gradient step from inverting an MF)
MIN_A = 1e-6
MIN_B = 0.05


def gbell(x: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Generalized bell 1 / (1 + |(x - c)/a|^(2b)); broadcasting x (N, 1) against (m,) parameters."""
    t = ((x - c) / a) ** 2
    return 1.0 / (1.0 + t**b)


@dataclass
class Seat:
    """The seat: a narrow gbell at 0 on some inputs (``widths[i]`` = a, 0 = not seated); output 0."""

    widths: tuple[float, ...]
    shape_b: float = 2.0

    def firing(self, X: np.ndarray) -> np.ndarray:
        """s(x) in [0, 1]; exactly 1.0 where every seated input is exactly 0 (0 everywhere if none is seated)."""
        if not any(a > 0 for a in self.widths):
            return np.zeros(X.shape[0])
        s = np.ones(X.shape[0])
        for i, a in enumerate(self.widths):
            if a > 0:
                t = (X[:, i] / a) ** 2
                s /= 1.0 + t**self.shape_b  # gbell centred at 0: 1 / (1 + |x/a|^(2b))
        return s

    def to_dict(self) -> dict:
        return {"widths": list(self.widths), "shape_b": self.shape_b}


@dataclass
class AnfisModel:
    """A grid-partitioned first-order Sugeno FIS with gbell MFs, as arrays (+ an optional seat)."""

    a: list[np.ndarray]
    b: list[np.ndarray]
    c: list[np.ndarray]
    theta: np.ndarray  # (R, n + 1): rule r's output p_r . x + q_r, coefficients then constant
    input_names: tuple[str, ...]
    input_ranges: tuple[tuple[float, float], ...]
    output_name: str = "y"
    seat: Seat | None = None

    def __post_init__(self) -> None:
        self.rules = np.array(list(itertools.product(*[range(len(ai)) for ai in self.a])), dtype=np.int64)

    @property
    def n_inputs(self) -> int:
        return len(self.a)

    @property
    def n_rules(self) -> int:
        return self.rules.shape[0]

    @property
    def structure(self) -> tuple[int, ...]:
        return tuple(len(ai) for ai in self.a)

    def copy(self) -> AnfisModel:
        return AnfisModel([x.copy() for x in self.a], [x.copy() for x in self.b], [x.copy() for x in self.c],
                          self.theta.copy(), self.input_names, self.input_ranges, self.output_name, self.seat)

    # -- forward pass --------------------------------------------------------------------------------

    def memberships(self, X: np.ndarray) -> list[np.ndarray]:
        return [gbell(X[:, i:i + 1], self.a[i], self.b[i], self.c[i]) for i in range(self.n_inputs)]

    def firing(self, mus: list[np.ndarray]) -> np.ndarray:
        """(N, R) rule firing strengths (prod AND)."""
        w = np.ones((mus[0].shape[0], self.n_rules))
        for i, mu in enumerate(mus):
            w *= mu[:, self.rules[:, i]]
        return w

    def seat_factor(self, X: np.ndarray) -> np.ndarray:
        """1 - s: the share of the output the non-seat rules keep (1 everywhere without a seat)."""
        if self.seat is None:
            return np.ones(X.shape[0])
        return 1.0 - self.seat.firing(X)

    def saturated(self, X: np.ndarray) -> np.ndarray:
        """X clipped to the input universes, as the FIS engine (and the thesis's damper code) does."""
        lo = np.array([r[0] for r in self.input_ranges])
        hi = np.array([r[1] for r in self.input_ranges])
        return np.clip(X, lo, hi)

    def evaluate_core(self, X: np.ndarray, saturate: bool = True) -> np.ndarray:
        """The plain wtaver FIS (no seat), what ``to_fis`` exports; inputs clipped to their universes."""
        X = _as_inputs(X, self.n_inputs)
        if saturate:
            X = self.saturated(X)
        w = self.firing(self.memberships(X))
        f = X @ self.theta[:, :-1].T + self.theta[:, -1]
        return np.sum(w * f, axis=1) / np.sum(w, axis=1)

    def evaluate(self, X: np.ndarray, saturate: bool = True) -> np.ndarray:
        """Model output y = (1 - s) * core for X (N, n_inputs)."""
        X = _as_inputs(X, self.n_inputs)
        return self.seat_factor(X) * self.evaluate_core(X, saturate)

    # -- export --------------------------------------------------------------------------------------

    def to_fis(self, name: str = "anfis") -> FIS:
        """The core rules as a ``fis.model.FIS``: first-order Sugeno, gbellmf, prod AND, wtaver."""
        from fis.model import FIS, MF, Rule, Variable

        inputs = []
        for i in range(self.n_inputs):
            mfs = [MF(f"mf{j + 1}", "gbellmf", (float(self.a[i][j]), float(self.b[i][j]), float(self.c[i][j])))
                   for j in range(len(self.a[i]))]
            inputs.append(Variable(self.input_names[i], self.input_ranges[i], mfs))
        out_mfs = [MF(f"rule{r + 1}", "linear", tuple(float(v) for v in self.theta[r]))
                   for r in range(self.n_rules)]
        lo, hi = self.output_range()
        outputs = [Variable(self.output_name, (lo, hi), out_mfs)]
        rules = [Rule(tuple(int(j) + 1 for j in self.rules[r]), (r + 1,), 1.0, 1) for r in range(self.n_rules)]
        return FIS(name, "sugeno", inputs, outputs, rules, and_method="prod", or_method="probor",
                   imp_method="prod", agg_method="sum", defuzz_method="wtaver",
                   description="trained by quakeloop fis.anfis (hybrid learning)").validate()

    def output_range(self) -> tuple[float, float]:
        """A universe for the output variable: the rule outputs over the corners of the input box."""
        corners = np.array(list(itertools.product(*self.input_ranges)))
        f = corners @ self.theta[:, :-1].T + self.theta[:, -1]
        lo, hi = float(np.min(f)), float(np.max(f))
        if not hi > lo:
            lo, hi = lo - 1.0, hi + 1.0
        return lo, hi

    def to_dict(self) -> dict:
        return {"structure": list(self.structure), "input_names": list(self.input_names),
                "input_ranges": [list(r) for r in self.input_ranges], "output_name": self.output_name,
                "a": [x.tolist() for x in self.a], "b": [x.tolist() for x in self.b],
                "c": [x.tolist() for x in self.c], "theta": self.theta.tolist(),
                "seat": None if self.seat is None else self.seat.to_dict()}

    @classmethod
    def from_dict(cls, d: dict) -> AnfisModel:
        seat = None if d.get("seat") is None else Seat(tuple(d["seat"]["widths"]), float(d["seat"]["shape_b"]))
        return cls([np.array(x, float) for x in d["a"]], [np.array(x, float) for x in d["b"]],
                   [np.array(x, float) for x in d["c"]], np.array(d["theta"], float), tuple(d["input_names"]),
                   tuple(tuple(r) for r in d["input_ranges"]), d.get("output_name", "y"), seat)


def grid_init(X: np.ndarray, n_mfs: Sequence[int], input_names: Sequence[str] | None = None,
              input_ranges: Sequence[tuple[float, float]] | None = None, seat: Seat | None = None,
              output_name: str = "y") -> AnfisModel:
    """genfis1-style start: m_i gbells per input, centres evenly over the range, a = half the spacing, b = 2."""
    X = _as_inputs(X, len(n_mfs))
    if input_ranges is None:
        input_ranges = [(float(np.min(X[:, i])), float(np.max(X[:, i]))) for i in range(X.shape[1])]
    names = tuple(input_names) if input_names is not None else tuple(f"in{i + 1}" for i in range(X.shape[1]))
    a, b, c = [], [], []
    for i, m in enumerate(n_mfs):
        if int(m) < 1:
            raise UsageError(f"input {names[i]!r}: {m} membership functions; give at least 1")
        lo, hi = input_ranges[i]
        if not hi > lo:
            raise DataError(f"input {names[i]!r} has no spread (range [{lo:g}, {hi:g}]); it cannot be partitioned")
        width = (hi - lo) / (2.0 * (m - 1)) if m > 1 else (hi - lo) / 2.0
        a.append(np.full(m, width))
        b.append(np.full(m, 2.0))
        c.append(np.linspace(lo, hi, m) if m > 1 else np.array([(lo + hi) / 2.0]))
    R = int(np.prod(n_mfs))
    return AnfisModel(a, b, c, np.zeros((R, X.shape[1] + 1)), names,
                      tuple((float(lo), float(hi)) for lo, hi in input_ranges), output_name, seat)


# ----------------------------------------------------------------------------------------------------
# Training


@dataclass
class TrainingHistory:
    """Per-epoch RMSE (training, checking) and the step size used; which epoch's model was kept."""

    train_rmse: list[float] = field(default_factory=list)
    check_rmse: list[float] = field(default_factory=list)
    step_size: list[float] = field(default_factory=list)
    best_epoch: int = 0

    def to_dict(self) -> dict:
        return {"train_rmse": self.train_rmse, "check_rmse": self.check_rmse, "step_size": self.step_size,
                "best_epoch": self.best_epoch}


def _as_inputs(X: np.ndarray, n: int) -> np.ndarray:
    X = np.asarray(X, dtype=float)
    if X.ndim == 1 and n == 1:
        X = X[:, None]
    if X.ndim != 2 or X.shape[1] != n:
        raise DataError(f"inputs have shape {X.shape}; expected (N, {n})")
    return X


def _design(model: AnfisModel, X: np.ndarray, wbar: np.ndarray, keep: np.ndarray) -> np.ndarray:
    """Least squares regressors: y = sum_r (1 - s) wbar_r [x, 1] . theta_r, one column block per rule."""
    X1 = np.hstack([X, np.ones((X.shape[0], 1))])
    return ((keep[:, None] * wbar)[:, :, None] * X1[:, None, :]).reshape(X.shape[0], -1)


def solve_consequents(model: AnfisModel, X: np.ndarray, y: np.ndarray, ridge: float = 1e-9) -> None:
    """Least squares for theta with the premise fixed (the forward half of an epoch); updates model."""
    w = model.firing(model.memberships(X))
    wbar = w / np.sum(w, axis=1, keepdims=True)
    A = _design(model, X, wbar, model.seat_factor(X))
    # Column scaling + a tiny ridge: rules that barely fire in the data stay finite instead of exploding.
    scale = np.sqrt(np.sum(A * A, axis=0)) + 1e-300
    As = A / scale
    n_col = As.shape[1]
    lhs = As.T @ As + ridge * np.eye(n_col)
    sol = np.linalg.solve(lhs, As.T @ y) / scale
    model.theta = sol.reshape(model.n_rules, X.shape[1] + 1)


def premise_gradient(model: AnfisModel, X: np.ndarray, y: np.ndarray) -> tuple[list, list, list]:
    """dE/da, dE/db, dE/dc of E = 1/2 sum (y_model - y)^2 with theta fixed (Jang's backward pass)."""
    mus = model.memberships(X)
    w = model.firing(mus)
    W = np.sum(w, axis=1)
    f = X @ model.theta[:, :-1].T + model.theta[:, -1]
    core = np.sum(w * f, axis=1) / W
    keep = model.seat_factor(X)
    err = keep * core - y
    # dE/dw_r = err * (1 - s) * (f_r - core) / W
    dEdw = (err * keep / W)[:, None] * (f - core[:, None])
    ga, gb, gc = [], [], []
    for i, mu in enumerate(mus):
        others = np.ones_like(w)
        for k, mu_k in enumerate(mus):
            if k != i:
                others *= mu_k[:, model.rules[:, k]]
        m_i = mu.shape[1]
        # dE/dmu_ij = sum over rules using MF j of input i of dE/dw_r * prod of the other inputs' mu
        contrib = dEdw * others
        dEdmu = np.zeros((X.shape[0], m_i))
        for j in range(m_i):
            dEdmu[:, j] = np.sum(contrib[:, model.rules[:, i] == j], axis=1)
        xi = X[:, i:i + 1]
        a, b, c = model.a[i], model.b[i], model.c[i]
        d = (xi - c) / a
        mm = mu * (1.0 - mu)
        with np.errstate(divide="ignore", invalid="ignore"):
            dmu_dc = np.where(d != 0.0, 2.0 * b * mm / (xi - c), 0.0)
            dmu_db = np.where(d != 0.0, -2.0 * np.log(np.abs(d)) * mm, 0.0)
        dmu_da = 2.0 * b * mm / a
        ga.append(np.sum(dEdmu * dmu_da, axis=0))
        gb.append(np.sum(dEdmu * dmu_db, axis=0))
        gc.append(np.sum(dEdmu * dmu_dc, axis=0))
    return ga, gb, gc


def _rmse(model: AnfisModel, X: np.ndarray, y: np.ndarray) -> float:
    return float(np.sqrt(np.mean((model.evaluate(X) - y) ** 2)))


def _should_increase(errors: list[float], last_change: int) -> bool:
    """4 consecutive decreases since the last step-size change (MATLAB anfis rule 1)."""
    i = len(errors) - 1
    if i < 4 or i - last_change < 4:
        return False
    return all(errors[k] < errors[k - 1] for k in range(i - 3, i + 1))


def _should_decrease(errors: list[float], last_change: int) -> bool:
    """Two consecutive combinations of one increase and one decrease (MATLAB anfis rule 2)."""
    i = len(errors) - 1
    if i < 4 or i - last_change < 4:
        return False
    e = errors
    return e[i] < e[i - 1] and e[i - 1] > e[i - 2] and e[i - 2] < e[i - 3] and e[i - 3] > e[i - 4]


def train(model: AnfisModel, X: np.ndarray, y: np.ndarray, epochs: int = 100, step_size: float = 0.01,
          ss_dec_rate: float = 0.9, ss_inc_rate: float = 1.1, X_check: np.ndarray | None = None,
          y_check: np.ndarray | None = None, error_goal: float = 0.0,
          progress: Callable[[int, float, float | None], None] | None = None,
          ) -> tuple[AnfisModel, TrainingHistory]:
    """Hybrid learning; returns (the best model, its history). ``model`` is trained in place too.

    ``progress(epoch, train_rmse, check_rmse)`` is called after each epoch (the CLI hangs tqdm on it).
    """
    X = _as_inputs(X, model.n_inputs)
    y = np.asarray(y, dtype=float).ravel()
    if y.shape[0] != X.shape[0]:
        raise DataError(f"{X.shape[0]} input rows but {y.shape[0]} outputs")
    if not (np.all(np.isfinite(X)) and np.all(np.isfinite(y))):
        raise DataError("training data contain NaN or inf; drop or repair those rows first")
    if epochs < 1 or not step_size > 0 or not 0 < ss_dec_rate < 1 or not ss_inc_rate > 1:
        raise UsageError(f"epochs={epochs}, step_size={step_size}, ss_dec_rate={ss_dec_rate}, "
                         f"ss_inc_rate={ss_inc_rate}: need epochs >= 1, step > 0, 0 < dec < 1 < inc")
    check: tuple[np.ndarray, np.ndarray] | None = None  # the checking data, as the training data
    if X_check is not None and y_check is not None:
        check = _as_inputs(X_check, model.n_inputs), np.asarray(y_check, dtype=float).ravel()
    hist = TrainingHistory()
    best, best_err = model.copy(), math.inf
    ss, last_change = step_size, 0
    for epoch in range(epochs):
        solve_consequents(model, X, y)
        trn = _rmse(model, X, y)
        chk = _rmse(model, *check) if check is not None else None
        hist.train_rmse.append(trn)
        hist.step_size.append(ss)
        if chk is not None:
            hist.check_rmse.append(chk)
        score = chk if chk is not None else trn
        if score < best_err:
            best, best_err, hist.best_epoch = model.copy(), score, epoch
        if progress is not None:
            progress(epoch, trn, chk)
        if trn <= error_goal or epoch == epochs - 1:
            break
        _premise_step(model, X, y, ss)
        if _should_increase(hist.train_rmse, last_change):
            ss, last_change = ss * ss_inc_rate, epoch
        elif _should_decrease(hist.train_rmse, last_change):
            ss, last_change = ss * ss_dec_rate, epoch
    return best, hist


def _premise_step(model: AnfisModel, X: np.ndarray, y: np.ndarray, step: float) -> None:
    """One steepest-descent step of length ``step`` in (a, b, c) space (eta = k / ||grad||)."""
    ga, gb, gc = premise_gradient(model, X, y)
    norm = math.sqrt(sum(float(np.sum(g * g)) for g in (*ga, *gb, *gc)))
    if not norm > 0 or not math.isfinite(norm):
        return
    eta = step / norm
    for i in range(model.n_inputs):
        model.a[i] = np.maximum(model.a[i] - eta * ga[i], MIN_A)
        model.b[i] = np.maximum(model.b[i] - eta * gb[i], MIN_B)
        model.c[i] = model.c[i] - eta * gc[i]
