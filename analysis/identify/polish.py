"""Least-squares finish of the GA's pick: the GA finds the basin, Gauss-Newton finds the bottom.

A GA's population resolves parameters to about its spread (percent level); the sample-by-sample
residual has an exact minimum that noise-level data place far more tightly, so
``scipy.optimize.least_squares`` (trust-region reflective, in log parameters) finishes from the
GA's compromise. Two parametrizations: Rayleigh damping (one zeta, what a system config holds) and
classical damping with one ratio per mode (what the data show when the frame is not Rayleigh).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from analysis.design.sysid_problem import SysidData, fit_residuals
from analysis.identify.frame_model import FrameInputs, modes, rayleigh_zetas

#: a parameter this close (in log) to its bound is reported as at the bound
AT_BOUND_LOG = 0.01


@dataclass
class Fit:
    k_N_per_m: np.ndarray
    zeta_modes: np.ndarray               # per mode
    zeta: float | None                   # the Rayleigh zeta (None for the per-mode fit)
    nrmse: np.ndarray                    # per floor acceleration
    disp_nrmse: np.ndarray | None
    at_bounds: list[str]
    n_evaluations: int


def polish(data: SysidData, inputs: FrameInputs, masses_kg: np.ndarray, k_start: np.ndarray,
           zeta_start: np.ndarray, k_bounds: tuple[np.ndarray, np.ndarray], zeta_bounds: tuple[float, float],
           rayleigh_modes: tuple[int, int] | None) -> Fit:
    """Fit k and zeta: one Rayleigh zeta when rayleigh_modes is given, else one zeta per mode."""
    m = np.asarray(masses_kg, float)
    n = len(m)
    n_z = 1 if rayleigh_modes is not None else n

    def zetas(theta: np.ndarray) -> np.ndarray:
        z = np.exp(theta[n:])
        if rayleigh_modes is None:
            return z
        return rayleigh_zetas(modes(m, np.exp(theta[:n]))[0], float(z[0]), rayleigh_modes)

    def resid(theta: np.ndarray) -> np.ndarray:
        return np.concatenate([r.ravel() for r in fit_residuals(data, inputs, m, np.exp(theta[:n]), zetas(theta))])

    lo = np.concatenate([np.log(k_bounds[0]), np.full(n_z, np.log(zeta_bounds[0]))])
    hi = np.concatenate([np.log(k_bounds[1]), np.full(n_z, np.log(zeta_bounds[1]))])
    z0 = np.clip(np.broadcast_to(np.asarray(zeta_start, float), (n_z,)), *zeta_bounds)
    theta0 = np.clip(np.concatenate([np.log(k_start), np.log(z0)]), lo + 1e-9, hi - 1e-9)
    sol = least_squares(resid, theta0, bounds=(lo, hi), x_scale=1.0, diff_step=1e-6, xtol=1e-10, ftol=1e-12)
    theta = sol.x
    res = fit_residuals(data, inputs, m, np.exp(theta[:n]), zetas(theta))
    names = [f"k{j + 1}" for j in range(n)] + (["zeta"] if n_z == 1 else [f"zeta{r + 1}" for r in range(n)])
    at = [nm for nm, t, a, b in zip(names, theta, lo, hi, strict=True) if min(t - a, b - t) < AT_BOUND_LOG]
    return Fit(np.exp(theta[:n]), zetas(theta), float(np.exp(theta[n])) if n_z == 1 else None,
               np.sqrt(np.mean(res[0] ** 2, axis=0)), np.sqrt(np.mean(res[1] ** 2, axis=0)) if len(res) > 1 else None,
               at, int(sol.nfev))
