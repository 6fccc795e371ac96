"""The library of candidate model extensions, each fitted on the fitting part of the data.

A candidate is a cause id (``stiffness_change``, ``sensor_delay``, ...), a location, a few parameters
with bounds, and a function from those parameters to a model ``Variant``. Fitting minimizes the
whitened residual (each channel divided by the noise level of the nominal model's residual, so the
statistic is ~1 per channel when the model is right) with scipy's bounded least_squares, on a fast
simulation (linear state-space or the compiled coupled loop). Sensor candidates change only what a
sensor reads, so they reuse the nominal simulation and cost microseconds.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from scipy import signal
from scipy.optimize import least_squares, minimize_scalar

from analysis.diagnose.compare import noise_sigma
from analysis.diagnose.model import Context, SensorMap, Variant, predict
from sim_plant.effects import change_structure, n_main_floors
from sim_plant.mr_damper import BoucWenParams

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
    build: Callable[[np.ndarray], Variant]
    report: Callable[[np.ndarray], dict]
    effects: Callable[[np.ndarray], list[str]]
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
    def frequency_hz(self) -> float | None:
        if self.x is None:
            return None
        return self.report(self.x).get("frequency_hz")


class Evaluator:
    """Whitened residuals of a variant against the measurements, with the nominal run cached."""

    def __init__(self, ctx: Context, n_fit: int) -> None:
        self.ctx = ctx
        self.n_fit = n_fit
        self.nominal = ctx.nominal()
        self.meas = ctx.measured()
        self.base_full = predict(ctx, self.nominal)
        self.base_fit = {c: v[:n_fit] for c, v in self.base_full.items()}
        sig = {}
        for c in ctx.channels:
            r = self.meas[c][:n_fit] - self.base_fit[c]
            sd = float(np.std(self.meas[c]))
            sig[c] = max(noise_sigma(r), 1e-3 * sd, 1e-12)
        self.sigma = sig

    def run(self, v: Variant, sensor_only: bool, n: int | None) -> dict[str, np.ndarray]:
        full = n is None or n == len(self.ctx.ground)
        if sensor_only:
            base = self.base_full if full else self.base_fit
            out = {}
            for c, x in base.items():
                sm = v.sensors.get(c)
                out[c] = x if sm is None else _sense(x, sm, self.ctx.dt_s)
            return out
        return predict(self.ctx, v, None if full else n)

    def residuals(self, pred: dict[str, np.ndarray], sl: slice) -> np.ndarray:
        w = 1.0 / np.sqrt(len(pred))
        parts = [(self.meas[c][sl] - pred[c][sl]) / self.sigma[c] * w / np.sqrt(len(self.meas[c][sl]))
                 for c in self.ctx.channels]
        return np.concatenate(parts)

    def cost(self, pred: dict[str, np.ndarray], sl: slice) -> float:
        """Mean over channels of the whitened mean square residual (1 per channel = noise only)."""
        r = self.residuals(pred, sl)
        return float(np.dot(r, r))


def _sense(x: np.ndarray, sm: SensorMap, dt_s: float) -> np.ndarray:
    if sm.delay_s > 0:
        t = np.arange(len(x)) * dt_s
        x = np.interp(t - sm.delay_s, t, x, left=x[0])
    return sm.gain * x + sm.bias


def _fun(ev: Evaluator, cand: Candidate):
    sl = slice(0, ev.n_fit)

    def fun(x: np.ndarray) -> np.ndarray:
        return ev.residuals(ev.run(cand.build(x), cand.sensor_only, ev.n_fit), sl)

    return fun


def screen(ev: Evaluator, cand: Candidate) -> Candidate:
    """One Gauss-Newton step from x0 (finite-difference Jacobian): k + 2 simulations per candidate.

    Cheap enough for the whole library; only the best screened candidates get the full fit.
    """
    if cand.sensor_only:
        return fit_sensor(ev, cand)
    fun = _fun(ev, cand)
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
    sl = slice(0, ev.n_fit)
    m, p = ev.meas[c][sl], ev.base_fit[c]
    if cand.cause == "sensor_gain":
        x = np.array([float(np.clip(np.dot(m, p) / max(np.dot(p, p), 1e-30), cand.lo[0], cand.hi[0]))])
    elif cand.cause == "sensor_bias":
        x = np.array([float(np.clip(np.mean(m - p), cand.lo[0], cand.hi[0]))])
    else:
        t = np.arange(len(p)) * ev.ctx.dt_s

        def err(ms: float) -> float:
            return float(np.mean((m - np.interp(t - ms * 1e-3, t, p, left=p[0])) ** 2))

        grid = np.arange(cand.lo[0], cand.hi[0] + 1e-9, max(1.0, ev.ctx.dt_s * 1e3))
        g0 = float(grid[int(np.argmin([err(g) for g in grid]))])
        res = minimize_scalar(err, bounds=(max(cand.lo[0], g0 - 1.0), min(cand.hi[0], g0 + 1.0)), method="bounded",
                              options={"xatol": 1e-3})
        x = np.array([float(res.x) if res.fun < err(g0) else g0])
    cand.x = x
    cand.fit_cost = ev.cost(ev.run(cand.build(x), True, ev.n_fit), sl)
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


def _one_factor(nom: Variant, cause: str, location: str | None, name: str, lo: float, hi: float,
                make: Callable[[float], Variant], effects: Callable[[float], list[str]]) -> Candidate:
    return Candidate(cause, location, (name,), np.array([1.0]), np.array([lo]), np.array([hi]),
                     lambda x: make(float(x[0])), lambda x: {name: float(x[0])}, lambda x: effects(float(x[0])))


def frame_identification(nom: Variant) -> Candidate:
    """Every story stiffness and the damping ratio at once (the thesis's system identification, Appendix C).

    Not a cause: its fitted frame gives the modes "identified from the measured data" for the report.
    """
    s0 = nom.structure
    n = n_main_floors(s0)

    def structure(x: np.ndarray):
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


def seed_mode_frequencies(ev: Evaluator, n_seeds: int = 2) -> list[float]:
    """The screening step: the most prominent peaks of the residual spectrum above the model's modes.

    Sum of the floors' whitened residual PSDs; a band-edge maximum (leakage from the frame's modes) is
    not a peak, so local maxima are taken first and the band maximum only when there is none.
    """
    ctx = ev.ctx
    fs = 1.0 / ctx.dt_s
    w, _ = ctx.system.structure.undamped_modes()
    f_lo, f_hi = 1.3 * float(w.max()) / (2 * np.pi), min(80.0, 0.2 * fs)
    total = None
    for j in range(1, ctx.data.n_floors + 1):
        c = f"accel_{j}_mps2"
        r = (ev.meas[c][: ev.n_fit] - ev.base_fit[c]) / ev.sigma[c]
        f, p = signal.welch(r, fs=fs, nperseg=int(min(len(r), 4 * fs)))
        total = p if total is None else total + p
    band = np.flatnonzero((f >= f_lo) & (f <= f_hi))
    if len(band) < 3:
        return [0.5 * (f_lo + f_hi)]
    peaks, props = signal.find_peaks(total[band], prominence=0.0)
    if len(peaks) == 0:
        return [float(f[band][int(np.argmax(total[band]))])]
    order = np.argsort(props["prominences"])[::-1][:n_seeds]
    return [float(f[band][peaks[k]]) for k in order]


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


def _sensor_candidates(ctx: Context, nom: Variant) -> list[Candidate]:
    out = []
    for c in ctx.channels:
        out.append(Candidate("sensor_gain", c, ("factor",), np.array([1.0]), np.array([0.3]), np.array([3.0]),
                             lambda x, c=c: nom.with_(sensors={c: SensorMap(gain=float(x[0]))}),
                             lambda x: {"factor": float(x[0])},
                             lambda x, c=c: [f"sensor_gain:column={c},factor={float(x[0]):.5g}"], sensor_only=True))
        sd = float(np.std(ctx.data.column(c)))
        out.append(Candidate("sensor_bias", c, ("value",), np.array([0.0]), np.array([-2 * sd]), np.array([2 * sd]),
                             lambda x, c=c: nom.with_(sensors={c: SensorMap(bias=float(x[0]))}),
                             lambda x: {"value": float(x[0])},
                             lambda x, c=c: [f"sensor_bias:column={c},value={float(x[0]):.5g}"], sensor_only=True))
        out.append(Candidate("sensor_delay", c, ("ms",), np.array([2.0]), np.array([0.0]), np.array([60.0]),
                             lambda x, c=c: nom.with_(sensors={c: SensorMap(delay_s=float(x[0]) * 1e-3)}),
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

        def delays(x: np.ndarray, idx=idx) -> tuple[float, ...]:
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
            from analysis.diagnose.damper_fit import bouc_wen_replacement_candidate

            out.append(bouc_wen_replacement_candidate(ctx, nom, j, slot.name))
    return out


def _bouc_wen_rescale(nom: Variant, j: int, name: str, model: BoucWenParams) -> Candidate:
    def params(x: np.ndarray) -> BoucWenParams:
        return dataclasses.replace(model, **{p: getattr(model, p) * float(np.exp(v))
                                             for p, v in zip(DAMPER_PARAMS, x, strict=True)})

    def build(x: np.ndarray) -> Variant:
        d = list(nom.dampers)
        d[j] = params(x)
        return nom.with_(dampers=tuple(d))

    def report(x: np.ndarray) -> dict:
        return {f"{p}_factor": float(np.exp(v)) for p, v in zip(DAMPER_PARAMS, x, strict=True)}

    def effects(x: np.ndarray) -> list[str]:
        return [f"damper_model:damper={name},param={p},factor={float(np.exp(v)):.5g}"
                for p, v in zip(DAMPER_PARAMS, x, strict=True) if abs(v) > 1e-4]

    k = len(DAMPER_PARAMS)
    return Candidate("damper_model", f"damper {name}", tuple(f"log_{p}_factor" for p in DAMPER_PARAMS),
                     np.zeros(k), np.full(k, np.log(0.25)), np.full(k, np.log(4.0)), build, report, effects)


def library(ev: Evaluator) -> list[Candidate]:
    """Every candidate the data allow (no commands: no actuator or damper candidates)."""
    ctx, nom = ev.ctx, ev.nominal
    cands = _structure_candidates(ctx, nom)
    for hz in seed_mode_frequencies(ev):
        cands += [_mode_candidate(nom, fl, hz) for fl in range(1, n_main_floors(nom.structure) + 1)]
    cands += _sensor_candidates(ctx, nom)
    if ctx.has_cmd and ctx.system.n_dampers and np.ptp(ctx.cmd_sent) > 0:
        cands += _actuator_candidates(ctx, nom)
        cands += _damper_candidates(ctx, nom)
    elif ctx.has_cmd and ctx.system.n_dampers:
        cands += _damper_candidates(ctx, nom)
    return cands
