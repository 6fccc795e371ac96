"""GA system identification of the frame (thesis section 5, Appendix C): story stiffnesses and zeta.

Masses are known (only mass-normalized quantities are identifiable from a ground-driven test);
each individual is (log k_1..k_n, log zeta) inside a box centred on the data's own modal estimate
(analysis/identify/modal.py), so the search starts where the record says the modes are, not in a
range fixed around one building. Damping is Rayleigh (zeta in two modes), as in the thesis and the
system configs. Objectives (calcpi.m's normalized errors, one per measured floor acceleration, and
the displacement error when LVDTs were recorded):

    J_j = rms(a_sim_j - a_meas_j) / rms(a_meas_j)     (absolute floor accelerations)
    J_d = max_j rms(d_sim_j - d_meas_j) / rms(d_meas_j)   (if disp_J_m columns are present)

The velocity objective of the thesis is left out: no lab measures velocity, and differentiating
LVDT data adds mostly noise. The response is computed in the frequency domain
(analysis/identify/frame_model.py), exact for anti-aliased sampled data at any rate.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from analysis.design.problem import Problem
from analysis.identify.frame_model import FrameInputs, modes, predict, rayleigh_zetas
from analysis.measured_data import MeasuredData
from core.errors import DataError

#: fewest samples an identification accepts (a few periods of the slowest mode at 100 Hz)
MIN_SAMPLES = 200


@dataclass(frozen=True)
class SysidData:
    """The channels the identification fits, de-meaned (sensor offsets carry no dynamics)."""

    dt_s: float
    ground_accel_mps2: np.ndarray
    accel_mps2: np.ndarray                 # (N, n)
    disp_m: np.ndarray | None              # (N, n) or None
    force_N: np.ndarray | None             # (N, nd) or None
    force_stories: tuple[int, ...] = ()

    @classmethod
    def from_measured(cls, data: MeasuredData, damper_stories: dict[str, int] | None = None) -> SysidData:
        src = data.source or "measured data"
        if data.n_samples < MIN_SAMPLES:
            raise DataError(f"{src}: only {data.n_samples} samples; identification needs at least {MIN_SAMPLES}")
        stories = damper_stories or {}
        names = sorted(data.force_N)
        unknown = [nm for nm in names if nm not in stories]
        if unknown:
            raise DataError(f"{src}: damper_{unknown[0]}_force_N names a damper the config does not have "
                            f"(it has {', '.join(sorted(stories)) or 'none'}); use a --config with that damper")
        if data.cmd_V and not data.force_N:
            raise DataError(f"{src}: damper commands but no damper_X_force_N columns: the frame cannot be told "
                            "from the damper; record the load cells or test the bare frame")

        def demean(x: np.ndarray) -> np.ndarray:
            x = np.asarray(x, float)
            return np.ascontiguousarray(x - x.mean(axis=0))

        accel = demean(data.accel_mps2)
        if not np.any(demean(data.ground_accel_mps2)):
            raise DataError(f"{src}: ground_accel_mps2 is constant: the record has no excitation to identify from")
        if np.any(np.sqrt(np.mean(accel**2, axis=0)) <= 0):
            raise DataError(f"{src}: a floor acceleration column is constant; check accel_J_mps2")
        force = np.column_stack([data.force_N[nm] for nm in names]) if names else None
        return cls(data.dt_s, demean(data.ground_accel_mps2), accel,
                   None if data.disp_m is None else demean(data.disp_m), force,
                   tuple(stories[nm] for nm in names))


def fit_residuals(data: SysidData, inputs: FrameInputs, masses_kg: np.ndarray, k_N_per_m: np.ndarray,
                  zeta_modes: np.ndarray) -> list[np.ndarray]:
    """Per measured channel kind (accel, then disp if measured): (N, n) errors over each channel's RMS."""
    accel, disp = predict(inputs, masses_kg, k_N_per_m, zeta_modes, with_disp=data.disp_m is not None)
    out = [((accel - accel.mean(axis=0)) - data.accel_mps2) / np.sqrt(np.mean(data.accel_mps2**2, axis=0))]
    if data.disp_m is not None and disp is not None:
        out.append(((disp - disp.mean(axis=0)) - data.disp_m) / np.sqrt(np.mean(data.disp_m**2, axis=0)))
    return out


class SysidProblem(Problem):
    """Minimize the normalized acceleration errors (and displacement error) over (log k, log zeta)."""

    name = "GA system identification (story stiffness, zeta)"

    def __init__(self, masses_kg: np.ndarray, data: SysidData, inputs: FrameInputs, k_center_N_per_m: np.ndarray,
                 k_factor: float = 2.0, zeta_range: tuple[float, float] = (0.002, 0.2),
                 rayleigh_modes: tuple[int, int] = (1, 3)) -> None:
        self.masses_kg = np.asarray(masses_kg, float)
        n = len(self.masses_kg)
        if data.accel_mps2.shape[1] != n:
            raise DataError(f"measured data have {data.accel_mps2.shape[1]} floors, the masses {n}")
        self.data, self.inputs, self.rayleigh_modes = data, inputs, rayleigh_modes
        logk = np.log(np.asarray(k_center_N_per_m, float))
        xl = np.append(logk - np.log(k_factor), np.log(zeta_range[0]))
        xu = np.append(logk + np.log(k_factor), np.log(zeta_range[1]))
        super().__init__(n + 1, n + (data.disp_m is not None), xl, xu)

    @property
    def objective_names(self) -> tuple[str, ...]:
        n = len(self.masses_kg)
        names = tuple(f"floor {j + 1} acceleration RMS error" for j in range(n))
        return names + (("displacement RMS error",) if self.data.disp_m is not None else ())

    def parameters(self, x: np.ndarray) -> tuple[np.ndarray, float]:
        """(story stiffness N/m, zeta) of one individual."""
        return np.exp(x[:-1]), float(np.exp(x[-1]))

    def _evaluate(self, X: np.ndarray) -> np.ndarray:
        F = np.empty((X.shape[0], self.n_obj))
        for p, x in enumerate(X):
            k, zeta = self.parameters(x)
            w, _ = modes(self.masses_kg, k)
            res = fit_residuals(self.data, self.inputs, self.masses_kg, k, rayleigh_zetas(w, zeta, self.rayleigh_modes))
            F[p, :len(self.masses_kg)] = np.sqrt(np.mean(res[0] ** 2, axis=0))
            if len(res) > 1:
                F[p, -1] = np.max(np.sqrt(np.mean(res[1] ** 2, axis=0)))
        return F
