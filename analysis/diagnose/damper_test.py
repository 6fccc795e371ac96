"""The damper part of the diagnosis on a damper test alone (prescribed motion, measured command and force).

The nominal model is Spencer's modified Bouc-Wen with the command applied directly to the damper
(no current-driver dynamics, eta -> infinity), its parameters fitted on the first part of the test.
Candidate extensions, each refitted from there and judged on the held-out rest:
``actuator_lag`` (the first-order filter du/dt = -eta (u - v) of Spencer et al. 1997, eta fitted) and
``actuator_delay`` (a pure delay on the command). The same decision rule as the structure diagnosis:
the whitened held-out residual must drop by at least MIN_IMPROVEMENT (noise variance units).

Input: the Dyke/NEES CSV (columns t s, A, D cm, Y V, fs, V cm/s, F N; rows end with a comma).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.optimize import least_squares

from analysis.diagnose.compare import noise_sigma
from analysis.diagnose.run import MIN_IMPROVEMENT
from core.errors import DataError
from core.textfile import MAX_CSV_BYTES, read_text
from sim_plant.mr_damper import BoucWenParams, bw_prescribed

FIT_PARAMS = ("c0a", "c0b", "k0", "c1a", "c1b", "k1", "alpha_a", "alpha_b", "gamma", "A")
ETA_DIRECT = 1e6  # 1/s: the command reaches the damper within a microsecond (no driver dynamics)
REPO_DATA = Path(__file__).resolve().parents[1] / "data" / "dyke_ranran_50_first12s.csv"
SHARED_DATA = Path("/work/shared/data/mr_damper_dyke/ranran_50_first12s.csv")


@dataclass
class DamperTest:
    t_s: np.ndarray
    x_cm: np.ndarray
    v_cms: np.ndarray
    cmd_V: np.ndarray
    force_N: np.ndarray
    source: str

    @property
    def dt_s(self) -> float:
        return float((self.t_s[-1] - self.t_s[0]) / (len(self.t_s) - 1))


def default_damper_test_path() -> Path:
    """analysis/data/ copy (with provenance) when present, else the shared original."""
    return REPO_DATA if REPO_DATA.exists() else SHARED_DATA


def load_damper_test(path: str | Path) -> DamperTest:
    path = Path(path)
    try:
        text = read_text(path, "damper test", DataError, MAX_CSV_BYTES)
        lines = [ln for ln in text.splitlines() if ln.strip() and not ln.startswith("#")]
    except FileNotFoundError:
        raise DataError(f"damper test {path} not found") from None
    header = [h.strip().strip('"') for h in lines[0].rstrip(",").split(",")]
    need = {"t": "time s", "D": "displacement cm", "Y": "command V", "F": "force N"}
    missing = [f"{k} ({v})" for k, v in need.items() if k not in header]
    if missing:
        raise DataError(f"{path}: missing column(s) {', '.join(missing)}; found {', '.join(header)}")
    idx = {h: i for i, h in enumerate(header)}
    rows = [ln.rstrip().rstrip(",").split(",") for ln in lines[1:]]
    try:
        cols = {k: np.array([float(r[idx[k]]) if idx[k] < len(r) and r[idx[k]] != "" else np.nan for r in rows])
                for k in ("t", "D", "Y", "F", *(["V"] if "V" in idx else []))}
    except ValueError as exc:
        raise DataError(f"{path}: a value is not a number ({exc})") from None
    for k, arr in cols.items():
        if np.isnan(arr).any():
            raise DataError(f"{path}: column {k} has {int(np.isnan(arr).sum())} empty/NaN values")
    if np.any(np.diff(cols["t"]) <= 0):
        raise DataError(f"{path}: column t is not increasing")
    dt = float(np.median(np.diff(cols["t"])))
    v = cols["V"] if "V" in cols else np.gradient(cols["D"], dt)
    return DamperTest(cols["t"], cols["D"], v, cols["Y"], cols["F"], str(path))


def _base_params(test: DamperTest) -> BoucWenParams:
    vmax = max(float(np.max(test.cmd_V)), 1e-3)
    return BoucWenParams(eta=ETA_DIRECT, cmd_max_V=vmax, model_voltage_max_V=vmax, controllable_fraction=1.0,
                         substeps=2, name="Spencer, direct voltage")


@dataclass
class DamperModelFit:
    name: str
    params: BoucWenParams
    offset_N: float
    delay_s: float
    fit_J: float
    heldout_J: float
    heldout_nrmse: float
    heldout_Et: float


def _simulate(p: BoucWenParams, test: DamperTest, n: int, delay_s: float, offset: float) -> np.ndarray:
    cmd = test.cmd_V[:n]
    if delay_s > 0:
        t = test.t_s[:n] - test.t_s[0]
        cmd = np.interp(t - delay_s, t, cmd, left=cmd[0])
    # bw_prescribed returns the force on the structure (-F); a test rig measures the damper force F.
    return -bw_prescribed(p.packed(), np.ascontiguousarray(test.x_cm[:n]), np.ascontiguousarray(test.v_cms[:n]),
                          np.ascontiguousarray(cmd), test.dt_s, p.substeps) + offset


def _unpack(base: BoucWenParams, x: np.ndarray, extra: str | None) -> tuple[BoucWenParams, float, float]:
    scales = {k: float(np.exp(v)) for k, v in zip(FIT_PARAMS, x[: len(FIT_PARAMS)], strict=True)}
    changes = {k: getattr(base, k) * s for k, s in scales.items()}
    changes["beta"] = changes["gamma"]
    offset = float(x[len(FIT_PARAMS)])
    delay = 0.0
    if extra == "actuator_lag":
        changes["eta"] = float(np.exp(x[-1]))
    elif extra == "actuator_delay":
        delay = float(x[-1]) * 1e-3
    return dataclasses.replace(base, **changes), offset, delay


def fit_damper_model(test: DamperTest, extra: str | None, x_start: np.ndarray | None = None,
                     fit_fraction: float = 0.6, max_nfev: int = 300) -> tuple[DamperModelFit, np.ndarray]:
    """Fit the direct-voltage model (extra None) or one extension; returns the fit and its parameter vector."""
    base = _base_params(test)
    n = len(test.t_s)
    n_fit = int(fit_fraction * n)
    sigma = max(noise_sigma(test.force_N), 1e-6 * float(np.std(test.force_N)))
    k = len(FIT_PARAMS)
    lo = [np.log(0.05)] * k + [-np.inf]
    hi = [np.log(20.0)] * k + [np.inf]
    start = list(np.zeros(k)) + [float(np.mean(test.force_N))]
    if extra == "actuator_lag":
        lo, hi, start = lo + [np.log(5.0)], hi + [np.log(5e4)], start + [np.log(190.0)]
    elif extra == "actuator_delay":
        lo, hi, start = lo + [0.0], hi + [60.0], start + [5.0]
    x0 = np.array(start)
    if x_start is not None:
        x0[: len(x_start)] = x_start[: len(x0)]
    f_fit = test.force_N[:n_fit]

    def fun(x: np.ndarray) -> np.ndarray:
        p, off, dly = _unpack(base, x, extra)
        return (_simulate(p, test, n_fit, dly, off) - f_fit) / sigma / np.sqrt(n_fit)

    res = least_squares(fun, np.clip(x0, np.array(lo) + 1e-9, np.array(hi) - 1e-9), bounds=(lo, hi),
                        diff_step=1e-3, max_nfev=max_nfev, xtol=1e-8, ftol=1e-8)
    p, off, dly = _unpack(base, res.x, extra)
    pred = _simulate(p, test, n, dly, off)
    held = slice(n_fit, n)
    r = test.force_N[held] - pred[held]
    fm = test.force_N[held]
    Et = float(np.sqrt(np.sum(r**2)) / np.sqrt(np.sum((fm - fm.mean()) ** 2)))
    fit = DamperModelFit(extra or "none", p, off, dly, float(2 * res.cost), float(np.mean(r**2) / sigma**2),
                         float(np.sqrt(np.mean(r**2)) / np.std(fm)), Et)
    return fit, res.x


def _at_bounds(p: BoucWenParams, base: BoucWenParams) -> list[str]:
    """Parameters the fit pushed to a bound (x0.05 or x20 of Spencer's): poorly identified by this test."""
    return [k for k in FIT_PARAMS if any(np.isclose(getattr(p, k), f * getattr(base, k)) for f in (0.05, 20.0))]


def diagnose_damper_test(test: DamperTest) -> dict:
    """Nominal direct-voltage Bouc-Wen vs its extensions; the JSON-able result."""
    none, x_none = fit_damper_model(test, None)
    fits = [none]
    for extra in ("actuator_lag", "actuator_delay"):
        f, _ = fit_damper_model(test, extra, x_start=x_none, max_nfev=200)
        fits.append(f)
    best = min(fits[1:], key=lambda f: f.heldout_J)
    named = best if none.heldout_J - best.heldout_J >= MIN_IMPROVEMENT and best.heldout_nrmse < none.heldout_nrmse \
        else None
    params = {"eta_per_s": named.params.eta} if named and named.name == "actuator_lag" else (
        {"ms": named.delay_s * 1e3} if named else {})
    if named and named.name == "actuator_lag":
        params["time_constant_ms"] = 1e3 / named.params.eta
    after = named.heldout_nrmse if named else none.heldout_nrmse
    return {
        "cause": named.name if named else "none",
        "location": "damper (current driver)" if named else None,
        "frequency_hz": None,
        "parameters": params,
        "evidence": (f"direct-voltage Bouc-Wen fitted on {0.6 * (test.t_s[-1] - test.t_s[0]):.1f} s: held-out "
                     f"whitened J={none.heldout_J:.4g}, E_t={none.heldout_Et:.4g}; "
                     + "; ".join(f"{f.name}: J={f.heldout_J:.4g}, E_t={f.heldout_Et:.4g}" for f in fits[1:])),
        "ranked": sorted([{"cause": f.name, "score": round(f.heldout_J, 4)} for f in fits], key=lambda r: r["score"]),
        "gain": {"metric": "nrmse", "before": round(none.heldout_nrmse, 5), "after": round(after, 5),
                 "improvement": round(1 - after / none.heldout_nrmse, 4)},
        "fitted_direct_voltage": {k: round(float(getattr(none.params, k)), 4) for k in FIT_PARAMS},
        "fitted_extended": ({k: round(float(getattr(named.params, k)), 4) for k in (*FIT_PARAMS, "eta")}
                            if named else None),
        "at_bounds": _at_bounds(none.params, _base_params(test)),
        "source": test.source,
    }
