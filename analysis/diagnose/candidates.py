"""The library of candidate model extensions, each fitted on the fitting part of the data.

A candidate is a cause id (``stiffness_change``, ``sensor_delay``, ...), a location, a few parameters
with bounds, and a function from those parameters to a model ``Variant``. Fitting minimizes the
whitened residual (each channel divided by its noise floor, ``noise.py``, so the statistic is ~1 per
channel when the model is right) with scipy's bounded least_squares, on a fast simulation (linear
state-space or a compiled coupled loop) over the whole record, counting only the fitting blocks.
Sensor candidates change only what a sensor reads, so they reuse the base simulation and cost
microseconds: they are screened on every channel first.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from scipy import signal
from scipy.optimize import least_squares, minimize_scalar

from analysis.diagnose.damper_fit import spencer_start
from analysis.diagnose.model import Context, SensorMap, Variant, peak_drifts_m, predict
from analysis.diagnose.noise import ABOVE_TOP_MODE, propagated_sigma, spectral_sigma, top_mode_hz
from analysis.diagnose.split import Split, leading
from analysis.diagnose.static_damper import ViscousCoulombDamper
from core.errors import UsageError
from sim_plant.effects import change_structure, n_main_floors
from sim_plant.mr_damper import BoucWenParams
from sim_plant.structure import ShearBuilding

#: points of the grid a one-parameter candidate starts from
GRID_POINTS = 9
#: Bouc-Wen parameters a damper_model extension rescales (hysteresis, viscous, voltage dependence)
DAMPER_PARAMS = ("alpha_a", "alpha_b", "c0a", "c0b", "c1a")


@dataclass
class Candidate:
    cause: str
    location: str | None
    names: tuple[str, ...]
    x0: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    # each called with x alone; `...`: the builders below bind their loop's values as lambda defaults
    build: Callable[..., Variant]
    report: Callable[[np.ndarray], dict]
    effects: Callable[..., list[str]]
    sensor_only: bool = False
    x: np.ndarray | None = None
    fit_cost: float = np.inf
    holdout_cost: float = np.inf
    holdout_nrmse: float = np.inf
    seconds: float = 0.0
    notes: str = ""
    extra: dict = field(default_factory=dict)

    @property
    def n_params(self) -> int:
        return len(self.names)

    @property
    def fitted(self) -> np.ndarray:
        """x once fitted (every winner and ranked candidate is)."""
        if self.x is None:
            raise UsageError(f"candidate {self.cause} at {self.location}: used before it was fitted")
        return self.x

    @property
    def frequency_hz(self) -> float | None:
        if self.x is None:
            return None
        return self.report(self.x).get("frequency_hz")


class Evaluator:
    """Whitened residuals of a variant against the measurements, with the base run cached.

    split: a Split, or an int n_fit for a leading split; channels: the channels judged (default all);
    nominal: the base variant (default the nominal model; a found effect when looking for a second);
    sigma: a noise floor to reuse (default: measured on this base).
    """

    def __init__(self, ctx: Context, split: Split | int, channels: list[str] | None = None,
                 nominal: Variant | None = None, sigma: dict[str, float] | None = None) -> None:
        self.ctx = ctx
        self.split = split if isinstance(split, Split) else leading(len(ctx.ground), split / len(ctx.ground))
        self.fit, self.held = self.split.fit, self.split.held
        self.n_fit = self.split.n_fit
        self.channels = list(channels) if channels is not None else list(ctx.channels)
        self.nominal = nominal if nominal is not None else ctx.nominal()
        measured = ctx.measured()
        self.meas = {c: measured[c] for c in self.channels}
        full = predict(ctx, self.nominal)
        self.base_full = {c: full[c] for c in self.channels}
        self.sigma = sigma if sigma is not None else self._noise_floor(full)

    def _noise_floor(self, full: dict[str, np.ndarray]) -> dict[str, float]:
        fs = 1.0 / self.ctx.dt_s
        f_lo = ABOVE_TOP_MODE * top_mode_hz(self.nominal.structure)
        prop = propagated_sigma(self.ctx, self.nominal, full, predict)
        sig = {}
        for c in self.channels:
            s_sensor = spectral_sigma(self.meas[c] - self.base_full[c], fs, f_lo)
            sd = float(np.std(self.meas[c]))
            sig[c] = max(float(np.hypot(s_sensor, prop.get(c, 0.0))), 1e-3 * sd, 1e-12)
        return sig

    def run(self, v: Variant, sensor_only: bool, n: int | None = None) -> dict[str, np.ndarray]:
        """A variant's prediction of the judged channels over the whole record."""
        if sensor_only:
            out = {}
            for c, x in self.base_full.items():
                sm = v.sensors.get(c)
                out[c] = x if sm is None or sm == self.nominal.sensors.get(c) else _sense(x, sm, self.ctx.dt_s)
            return out
        full = predict(self.ctx, v)
        return {c: full[c] for c in self.channels}

    def residuals(self, pred: dict[str, np.ndarray], mask: np.ndarray | slice) -> np.ndarray:
        w = 1.0 / np.sqrt(len(self.channels))
        parts = []
        for c in self.channels:
            r = self.meas[c][mask] - pred[c][mask]
            parts.append(r / self.sigma[c] * w / np.sqrt(max(len(r), 1)))
        # a variant that diverges (a softened story past its peak) scores badly instead of breaking the fit
        return np.clip(np.nan_to_num(np.concatenate(parts), nan=1e3, posinf=1e3, neginf=-1e3), -1e3, 1e3)

    def cost(self, pred: dict[str, np.ndarray], mask: np.ndarray | slice) -> float:
        """Mean over channels of the whitened mean square residual (1 per channel = noise only)."""
        r = self.residuals(pred, mask)
        return float(np.dot(r, r))

    def channel_costs(self, pred: dict[str, np.ndarray], mask: np.ndarray | slice) -> dict[str, float]:
        return {c: float(np.mean(((self.meas[c][mask] - pred[c][mask]) / self.sigma[c]) ** 2))
                for c in self.channels}


def _sense(x: np.ndarray, sm: SensorMap, dt_s: float) -> np.ndarray:
    if sm.delay_s > 0:
        t = np.arange(len(x)) * dt_s
        x = np.interp(t - sm.delay_s, t, x, left=x[0])
    return sm.gain * x + sm.bias


def _fun(ev: Evaluator, cand: Candidate) -> Callable[[np.ndarray], np.ndarray]:
    def fun(x: np.ndarray) -> np.ndarray:
        return ev.residuals(ev.run(cand.build(x), cand.sensor_only), ev.fit)

    return fun


def _grid_start(fun: Callable[[np.ndarray], np.ndarray], cand: Candidate) -> np.ndarray:
    """A one-parameter candidate starts from the best of a grid over its range (the cost is not convex
    there: a frame five times softer is out of reach of a local step from 1)."""
    lo, hi = float(cand.lo[0]), float(cand.hi[0])
    grid = np.geomspace(lo, hi, GRID_POINTS) if lo > 0 else np.linspace(lo, hi, GRID_POINTS)
    grid = np.append(grid, cand.x0[0])
    costs = [float(np.dot(r, r)) for r in (fun(np.array([g])) for g in grid)]
    return np.array([grid[int(np.argmin(costs))]])


def screen(ev: Evaluator, cand: Candidate) -> Candidate:
    """One Gauss-Newton step from x0 (finite-difference Jacobian): k + 2 simulations per candidate.

    Cheap enough for the whole library; only the best screened candidates get the full fit.
    """
    if cand.sensor_only:
        return fit_sensor(ev, cand)
    fun = _fun(ev, cand)
    if cand.n_params == 1 and cand.extra.get("grid", True):
        cand.x0 = _grid_start(fun, cand)
    r0 = fun(cand.x0)
    span = cand.hi - cand.lo
    J = np.empty((len(r0), len(cand.x0)))
    for i in range(len(cand.x0)):
        h = 1e-2 * span[i]
        x = cand.x0.copy()
        x[i] = x[i] + h if x[i] + h <= cand.hi[i] else x[i] - h
        J[:, i] = (fun(x) - r0) / (x[i] - cand.x0[i])
    step, *_ = np.linalg.lstsq(J, -r0, rcond=None)
    c0 = float(np.dot(r0, r0))
    cand.x, cand.fit_cost = cand.x0.copy(), c0
    for frac in (1.0, 0.5, 0.25):  # backtrack: a nonlinear candidate's full Gauss-Newton step may overshoot
        x1 = np.clip(cand.x0 + frac * step, cand.lo, cand.hi)
        r1 = fun(x1)
        c1 = float(np.dot(r1, r1))
        if c1 < c0:
            cand.x, cand.fit_cost = x1, c1
            break
    return cand


def refine(ev: Evaluator, cand: Candidate, max_nfev: int = 40) -> Candidate:
    """Bounded least squares from the screened point; a failed fit keeps the screened point."""
    if cand.sensor_only:
        return cand
    fun = _fun(ev, cand)
    span = cand.hi - cand.lo
    x_start = cand.x if cand.x is not None else cand.x0
    try:
        res = least_squares(fun, np.clip(x_start, cand.lo + 1e-9 * span, cand.hi - 1e-9 * span),
                            bounds=(cand.lo, cand.hi), x_scale=span / 10.0, diff_step=np.full(len(x_start), 1e-3),
                            max_nfev=max_nfev, xtol=1e-6, ftol=1e-6)
        if 2 * res.cost < cand.fit_cost:
            cand.x, cand.fit_cost = res.x, float(2 * res.cost)
    except (ValueError, np.linalg.LinAlgError, FloatingPointError) as exc:
        cand.notes = f"fit failed: {exc}"
    cand.extra["refined"] = True
    return cand


def fit_sensor(ev: Evaluator, cand: Candidate) -> Candidate:
    """Gain and bias in closed form, delay by a 1 ms grid then a bounded scalar search (one channel)."""
    c = str(cand.location)
    sl = ev.fit
    m, p = ev.meas[c][sl], ev.base_full[c][sl]
    if cand.cause == "sensor_gain":
        x = np.array([float(np.clip(np.dot(m, p) / max(np.dot(p, p), 1e-30), cand.lo[0], cand.hi[0]))])
    elif cand.cause == "sensor_bias":
        x = np.array([float(np.clip(np.mean(m - p), cand.lo[0], cand.hi[0]))])
    else:
        full = ev.base_full[c]
        t = np.arange(len(full)) * ev.ctx.dt_s

        def err(ms: float) -> float:
            return float(np.mean((m - np.interp(t - ms * 1e-3, t, full, left=full[0])[sl]) ** 2))

        grid = np.arange(cand.lo[0], cand.hi[0] + 1e-9, max(1.0, ev.ctx.dt_s * 1e3))
        g0 = float(grid[int(np.argmin([err(g) for g in grid]))])
        half = max(1.0, ev.ctx.dt_s * 1e3)
        res = minimize_scalar(err, bounds=(max(cand.lo[0], g0 - half), min(cand.hi[0], g0 + half)), method="bounded",
                              options={"xatol": 1e-3})
        x = np.array([float(res.x) if res.fun < err(g0) else g0])
    cand.x = x
    cand.fit_cost = ev.cost(ev.run(cand.build(x), True), sl)
    cand.extra["refined"] = True
    return cand


# ----------------------------------------------------------------------------------------------
# The library.


def _structure_candidates(ctx: Context, nom: Variant) -> list[Candidate]:
    s0 = nom.structure
    n = n_main_floors(s0)
    out = []
    for story in range(1, n + 1):
        out.append(_one_factor(nom, "stiffness_change", f"story {story}", "factor", 0.5, 1.6,
                               lambda f, st=story: nom.with_(structure=change_structure(
                                   s0, "stiffness_change", {"story": st, "factor": f})),
                               lambda f, st=story: [f"stiffness_change:story={st},factor={f:.5g}"]))
    out.append(_one_factor(nom, "stiffness_change", "all stories", "factor", 0.1, 3.0,
                           lambda f: nom.with_(structure=s0.with_changes(story_stiffness_N_per_m=tuple(
                               k * f if i < n else k for i, k in enumerate(s0.story_stiffness_N_per_m)))),
                           lambda f: [f"stiffness_change:story={st},factor={f:.5g}" for st in range(1, n + 1)]))
    if ctx.forced or not ctx.system.n_dampers:
        out += _softening_candidates(ctx, nom)
    for floor in range(1, n + 1):
        out.append(_one_factor(nom, "mass_change", f"floor {floor}", "factor", 0.6, 1.6,
                               lambda f, fl=floor: nom.with_(structure=change_structure(
                                   s0, "mass_change", {"floor": fl, "factor": f})),
                               lambda f, fl=floor: [f"mass_change:floor={fl},factor={f:.5g}"]))
    out.append(_one_factor(nom, "damping_change", None, "factor", 0.1, 5.0,
                           lambda f: nom.with_(structure=change_structure(s0, "damping_change", {"factor": f})),
                           lambda f: [f"damping_change:factor={f:.5g}"]))
    out.append(_one_factor(nom, "input_scale", "ground_accel_mps2", "factor", 0.5, 2.0,
                           lambda f: nom.with_(ground_scale=f), lambda f: [f"input_scale:factor={f:.5g}"]))
    return out


#: largest secant-stiffness loss at the peak drift a softening candidate may fit
MAX_SOFTENING_LOSS = 0.6


def _softening_candidates(ctx: Context, nom: Variant) -> list[Candidate]:
    """Amplitude-dependent stiffness: story force k d / sqrt(1 + b d^2), fitted as the secant loss at the peak drift.

    Only where the structure runs alone (forces measured, or no dampers): the nonlinear stories need
    their own loop. Not expressible as a plant effect, so it extends the model in the report only.
    """
    n = n_main_floors(nom.structure)
    peaks = np.maximum(peak_drifts_m(ctx, nom), 1e-9)
    out = []
    for label, idx in [*((f"story {s}", [s - 1]) for s in range(1, n + 1)), ("all stories", list(range(n)))]:
        def coef(loss: float, idx: list[int] = idx) -> tuple[float, ...]:
            b = 1.0 / (1.0 - loss) ** 2 - 1.0   # secant k / sqrt(1 + b d^2) = (1 - loss) k at the peak drift
            return tuple(b / peaks[i] ** 2 if i in idx else 0.0 for i in range(n))

        def report(x: np.ndarray, idx: list[int] = idx, coef: Callable[[float], tuple[float, ...]] = coef) -> dict:
            c = coef(float(x[0]))
            return {"loss_at_peak_drift": float(x[0]), "peak_drift_m": [float(peaks[i]) for i in idx],
                    "coefficient_per_m2": [float(c[i]) for i in idx]}

        cand = Candidate("softening_stiffness", label, ("loss_at_peak_drift",), np.array([0.0]), np.array([0.0]),
                         np.array([MAX_SOFTENING_LOSS]), lambda x, coef=coef: nom.with_(softening_per_m2=coef(
                             float(x[0]))), report, lambda x: [])
        out.append(cand)
    return out


def _one_factor(nom: Variant, cause: str, location: str | None, name: str, lo: float, hi: float,
                make: Callable[..., Variant], effects: Callable[..., list[str]]) -> Candidate:
    return Candidate(cause, location, (name,), np.array([1.0]), np.array([lo]), np.array([hi]),
                     lambda x: make(float(x[0])), lambda x: {name: float(x[0])}, lambda x: effects(float(x[0])))


def frame_identification(nom: Variant) -> Candidate:
    """Every story stiffness and the damping ratio at once (the thesis's system identification, Appendix C).

    Not a cause: its fitted frame gives the modes "identified from the measured data" for the report.
    """
    s0 = nom.structure
    n = n_main_floors(s0)

    def structure(x: np.ndarray) -> ShearBuilding:
        k = [ki * float(np.exp(xi)) for ki, xi in zip(s0.story_stiffness_N_per_m[:n], x[:n], strict=True)]
        return s0.with_changes(story_stiffness_N_per_m=(*k, *s0.story_stiffness_N_per_m[n:])).with_damping_scaled(
            float(np.exp(x[n])))

    def report(x: np.ndarray) -> dict:
        out = {f"k{i + 1}_factor": float(np.exp(x[i])) for i in range(n)}
        out["zeta_factor"] = float(np.exp(x[n]))
        return out

    return Candidate("frame_identification", None, (*(f"log_k{i + 1}" for i in range(n)), "log_zeta"),
                     np.zeros(n + 1), np.full(n + 1, np.log(0.3)), np.full(n + 1, np.log(3.0)),
                     lambda x: nom.with_(structure=structure(x)), report, lambda x: [])


#: a residual peak this far (relative) from every frame mode is seeded as a mode of its own
MODE_CLEARANCE = 0.2


def seed_mode_frequencies(ev: Evaluator, n_seeds: int = 3) -> list[float]:
    """The screening step: the most prominent peaks of the whitened residual spectrum of the floors.

    The whole band from 0.5 Hz is searched, the model's own modes included: an appendage tuned near a
    frame mode (7.5 Hz on a 5 Hz frame) is as common as one far above it.
    """
    ctx = ev.ctx
    fs = 1.0 / ctx.dt_s
    f_lo, f_hi = 0.5, min(80.0, 0.35 * fs)
    total = None
    for c in ev.channels:
        if not c.startswith("accel_"):
            continue
        r = (ev.meas[c] - ev.base_full[c]) / ev.sigma[c]
        r = np.where(ev.fit, r, 0.0)
        f, p = signal.welch(r, fs=fs, nperseg=int(min(len(r), 4 * fs)))
        total = p if total is None else total + p
    if total is None:
        return []
    band = np.flatnonzero((f >= f_lo) & (f <= f_hi))
    if len(band) < 3:
        return [0.5 * (f_lo + f_hi)]
    peaks, props = signal.find_peaks(total[band], prominence=0.0)
    if len(peaks) == 0:
        return [float(f[band][int(np.argmax(total[band]))])]
    order = np.argsort(props["prominences"])[::-1]
    hz = [float(f[band][peaks[k]]) for k in order]
    # a mass or stiffness error leaves its largest residual peaks at the frame's own modes: the strongest
    # peaks away from them are seeded too (an appendage far above the frame hides behind those)
    w, _ = ev.nominal.structure.undamped_modes()
    frame_hz = w / (2 * np.pi)
    away = [h for h in hz if np.all(np.abs(h / frame_hz - 1.0) > MODE_CLEARANCE)]
    seeds = hz[: n_seeds - 1] + [h for h in away if h not in hz[: n_seeds - 1]][:2]
    return seeds or hz[:n_seeds]


def _mode_candidate(nom: Variant, floor: int, hz: float) -> Candidate:
    s0 = nom.structure

    def build(x: np.ndarray) -> Variant:
        return nom.with_(structure=change_structure(s0, "unmodeled_mode", {
            "floor": floor, "hz": float(x[0]), "mass_ratio": float(np.exp(x[1])), "zeta": float(np.exp(x[2]))}))

    def report(x: np.ndarray) -> dict:
        return {"frequency_hz": float(x[0]), "mass_ratio": float(np.exp(x[1])), "zeta": float(np.exp(x[2]))}

    def effects(x: np.ndarray) -> list[str]:
        r = report(x)
        return [f"unmodeled_mode:floor={floor},hz={r['frequency_hz']:.5g},mass_ratio={r['mass_ratio']:.5g},"
                f"zeta={r['zeta']:.5g}"]

    return Candidate("unmodeled_mode", f"floor {floor}", ("frequency_hz", "log_mass_ratio", "log_zeta"),
                     np.array([hz, np.log(0.02), np.log(0.02)]),
                     np.array([0.85 * hz, np.log(1e-3), np.log(2e-3)]),
                     np.array([1.15 * hz, np.log(0.3), np.log(0.3)]), build, report, effects)


def _sensor_candidates(ctx: Context, nom: Variant, channels: list[str] | None = None) -> list[Candidate]:
    out = []
    for c in channels if channels is not None else ctx.channels:
        out.append(Candidate("sensor_gain", c, ("factor",), np.array([1.0]), np.array([0.3]), np.array([3.0]),
                             lambda x, c=c: nom.with_(sensors={**nom.sensors, c: SensorMap(gain=float(x[0]))}),
                             lambda x: {"factor": float(x[0])},
                             lambda x, c=c: [f"sensor_gain:column={c},factor={float(x[0]):.5g}"], sensor_only=True))
        sd = float(np.std(ctx.data.column(c)))
        out.append(Candidate("sensor_bias", c, ("value",), np.array([0.0]), np.array([-2 * sd]), np.array([2 * sd]),
                             lambda x, c=c: nom.with_(sensors={**nom.sensors, c: SensorMap(bias=float(x[0]))}),
                             lambda x: {"value": float(x[0])},
                             lambda x, c=c: [f"sensor_bias:column={c},value={float(x[0]):.5g}"], sensor_only=True))
        out.append(Candidate("sensor_delay", c, ("ms",), np.array([2.0]), np.array([0.0]), np.array([60.0]),
                             lambda x, c=c: nom.with_(sensors={**nom.sensors,
                                                               c: SensorMap(delay_s=float(x[0]) * 1e-3)}),
                             lambda x: {"ms": float(x[0])},
                             lambda x, c=c: [f"sensor_delay:column={c},ms={float(x[0]):.4g}"], sensor_only=True))
    return out


def _actuator_candidates(ctx: Context, nom: Variant) -> list[Candidate]:
    nd = ctx.system.n_dampers
    names = ctx.system.damper_names
    groups: list[tuple[str, list[int]]] = [("all", list(range(nd)))]
    if nd > 1:
        groups += [(names[j], [j]) for j in range(nd)]
    out = []
    for label, idx in groups:
        loc = "all dampers" if label == "all" else f"damper {label}"

        def delays(x: np.ndarray, idx: list[int] = idx) -> tuple[float, ...]:
            return tuple(float(x[0]) * 1e-3 if j in idx else 0.0 for j in range(nd))

        out.append(Candidate("actuator_delay", loc, ("ms",), np.array([5.0]), np.array([0.0]), np.array([150.0]),
                             lambda x, d=delays: nom.with_(actuator_delay_s=d(x)), lambda x: {"ms": float(x[0])},
                             lambda x, lb=label: [f"actuator_delay:damper={lb},ms={float(x[0]):.4g}"]))
        out.append(Candidate("actuator_lag", loc, ("ms",), np.array([10.0]), np.array([0.05]), np.array([300.0]),
                             lambda x, d=delays: nom.with_(actuator_lag_s=d(x)), lambda x: {"ms": float(x[0])},
                             lambda x, lb=label: [f"actuator_lag:damper={lb},ms={float(x[0]):.4g}"]))
    return out


def _damper_candidates(ctx: Context, nom: Variant) -> list[Candidate]:
    out = []
    for j, slot in enumerate(ctx.system.dampers):
        model = nom.dampers[j]
        if isinstance(model, BoucWenParams):
            out.append(_bouc_wen_rescale(nom, j, slot.name, model))
        else:
            if isinstance(model, ViscousCoulombDamper):
                out.append(_viscous_coulomb_refit(nom, j, slot.name, model))
            out.append(bouc_wen_replacement_candidate(ctx, nom, j, slot.name))
    return out


#: the static law's coefficients a damper_model refit rescales (log factors)
STATIC_PARAMS = ("c0_Ns_per_m", "c1_Ns_per_mV", "f0_N", "f1_N_per_V", "v0_mps")


def _viscous_coulomb_refit(nom: Variant, j: int, name: str, model: ViscousCoulombDamper) -> Candidate:
    """damper_model for a static viscous+Coulomb damper: its own law with every coefficient refitted."""

    def params(x: np.ndarray) -> ViscousCoulombDamper:
        return dataclasses.replace(model, name="fitted viscous+Coulomb", **{
            p: getattr(model, p) * float(np.exp(v)) for p, v in zip(STATIC_PARAMS, x, strict=True)})

    def build(x: np.ndarray) -> Variant:
        d = list(nom.dampers)
        d[j] = params(x)
        return nom.with_(dampers=tuple(d))

    def report(x: np.ndarray) -> dict:
        return {"model": "viscous_coulomb", **{f"{p}_factor": float(np.exp(v)) for p, v in zip(STATIC_PARAMS, x,
                                                                                            strict=True)}}

    k = len(STATIC_PARAMS)
    return Candidate("damper_model", f"damper {name}", tuple(f"log_{p}_factor" for p in STATIC_PARAMS),
                     np.zeros(k), np.full(k, np.log(0.2)), np.full(k, np.log(5.0)), build, report, lambda x: [])


#: Bouc-Wen parameters the replacement of a static damper fits (log scale around Spencer's values)
REPLACEMENT_PARAMS = ("force_scale", "alpha_a", "alpha_b", "c0a", "c0b", "c1a", "k0", "eta")


def bouc_wen_replacement_candidate(ctx: Context, nom: Variant, j: int, name: str) -> Candidate:
    """damper_model for a static damper: a fitted Bouc-Wen model (hysteresis + voltage dynamics)."""
    start = spencer_start(ctx, j) if ctx.forced else BoucWenParams(cmd_max_V=1.2, force_scale=10.0, name="fitted")
    params, build = _scaled_damper(nom, j, start, REPLACEMENT_PARAMS)

    def report(x: np.ndarray) -> dict:
        p = params(x)
        return {"model": "bouc_wen", **{k: float(getattr(p, k)) for k in REPLACEMENT_PARAMS}}

    k = len(REPLACEMENT_PARAMS)
    cand = Candidate("damper_model", f"damper {name}", tuple(f"log_{p}" for p in REPLACEMENT_PARAMS),
                     np.zeros(k), np.full(k, np.log(0.1)), np.full(k, np.log(10.0)), build, report,
                     lambda x: [])
    cand.extra["replacement"] = params
    return cand


def _scaled_damper(nom: Variant, j: int, model: BoucWenParams, names: tuple[str, ...]
                   ) -> tuple[Callable[[np.ndarray], BoucWenParams], Callable[[np.ndarray], Variant]]:
    """Damper j's parameters `names` scaled by exp(x), and the variant that uses them (x = 0: the model)."""

    def params(x: np.ndarray) -> BoucWenParams:
        return dataclasses.replace(model, **{p: getattr(model, p) * float(np.exp(v))
                                             for p, v in zip(names, x, strict=True)})

    def build(x: np.ndarray) -> Variant:
        d = list(nom.dampers)
        d[j] = params(x)
        return nom.with_(dampers=tuple(d))

    return params, build


def _bouc_wen_rescale(nom: Variant, j: int, name: str, model: BoucWenParams) -> Candidate:
    _, build = _scaled_damper(nom, j, model, DAMPER_PARAMS)

    def report(x: np.ndarray) -> dict:
        return {f"{p}_factor": float(np.exp(v)) for p, v in zip(DAMPER_PARAMS, x, strict=True)}

    def effects(x: np.ndarray) -> list[str]:
        return [f"damper_model:damper={name},param={p},factor={float(np.exp(v)):.5g}"
                for p, v in zip(DAMPER_PARAMS, x, strict=True) if abs(v) > 1e-4]

    k = len(DAMPER_PARAMS)
    return Candidate("damper_model", f"damper {name}", tuple(f"log_{p}_factor" for p in DAMPER_PARAMS),
                     np.zeros(k), np.full(k, np.log(0.25)), np.full(k, np.log(4.0)), build, report, effects)


#: which candidates each judgment uses: the structure alone (forces measured), the damper alone, or both
STAGES = ("structure", "damper", "joint")


def library(ev: Evaluator, stage: str = "joint") -> list[Candidate]:
    """Every candidate the data allow for this stage (no commands: no actuator or damper candidates).

    Sensor candidates come first: a gain, bias or delay on one column is a one-column fit that costs
    no simulation, and a model extension must beat them to be named.
    """
    ctx, nom = ev.ctx, ev.nominal
    cands: list[Candidate] = []
    if stage in ("structure", "joint"):
        cands += _sensor_candidates(ctx, nom, [c for c in ev.channels if not c.startswith("damper_")])
        cands += _structure_candidates(ctx, nom)
        for hz in seed_mode_frequencies(ev) if n_main_floors(nom.structure) == nom.structure.n_floors else ():
            cands += [_mode_candidate(nom, fl, hz) for fl in range(1, n_main_floors(nom.structure) + 1)]
    if stage in ("damper", "joint") and ctx.has_cmd and ctx.system.n_dampers:
        if np.ptp(ctx.cmd_sent) > 0:
            cands += _actuator_candidates(ctx, nom)
        cands += _damper_candidates(ctx, nom)
    return cands
