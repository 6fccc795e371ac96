"""GA system identification of the bare frame (thesis section 5, Appendix C): k1, k2, k3 and zeta.

Masses are known; each individual is (k1, k2, k3 in N/m, zeta) and gets its own exact
discretization (the plant's: ground acceleration with a first-order hold, Rayleigh damping from modes
1 and 3). One numba kernel steps every individual through the measured ground acceleration and
accumulates the squared errors against the measured response; the objectives are calcpi.m's (App. C):

    J1 = max_j rms(d_sim - d_meas) / rms(d_meas)   (floor displacement relative to the ground)
    J2 = max_j rms(v_sim - v_meas) / rms(v_meas)   (floor velocity)
    J3 = max_j rms(a_sim - a_meas) / rms(a_meas)   (absolute floor acceleration)

The measured-data contract has no velocity channel (labs measure displacement and acceleration), so
the measured velocity is the 4th-order backward difference of the displacement (thesis eq. 9) passed
through a zero-phase 4th-order Butterworth low-pass (default 20 Hz, four times the third mode): a
plain difference of noisy LVDT data is mostly differentiated noise (measured: 2 % displacement noise
at 5 ms gives a velocity "error" of 0.96 at the true parameters), and a zero-phase filter adds no lag.
The simulated velocity is the model's state. The first 4 samples (difference undefined) are skipped.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit
from scipy import signal

from analysis.design.problem import Problem
from analysis.measured_data import MeasuredData
from core.errors import DataError
from sim_plant.small_expm import small_expm
from sim_plant.structure import ShearBuilding

OBJECTIVE_NAMES = ("displacement RMS error", "velocity RMS error", "acceleration RMS error")
CLOSED_FORM_STIFFNESS_N_PER_M = 2.0e6   # 4 columns x ~500 kN/m per story, k = 12 EI / L^3
STIFFNESS_SPAN = 0.5                    # search +-50 % around the closed form
ZETA_RANGE = (0.01, 0.1)


def backward_difference_4(x: np.ndarray, dt_s: float) -> np.ndarray:
    """Thesis eq. 9 along axis 0; the first four rows are zero (undefined)."""
    v = np.zeros_like(x)
    v[4:] = (3 * x[:-4] - 16 * x[1:-3] + 36 * x[2:-2] - 48 * x[3:-1] + 25 * x[4:]) / (12 * dt_s)
    return v


@njit(cache=True)
def linear_population_errors(Ad: np.ndarray, Bg0: np.ndarray, Bg1: np.ndarray, Ca: np.ndarray, ag: np.ndarray,
                             d_meas: np.ndarray, v_meas: np.ndarray, a_meas: np.ndarray, first_vel: int,
                             sse: np.ndarray) -> None:
    """sse[p, c, j]: sum of squared errors of individual p, channel c (0 disp, 1 vel, 2 accel), floor j.

    Ad (P, ns, ns), Bg0/Bg1 (P, ns), Ca (P, n, ns); measured arrays (N, n); the velocity error is
    summed from sample first_vel on. Every individual starts at rest, as the structure before a test.
    """
    P, ns, _ = Ad.shape
    n = ns // 2
    N = ag.shape[0]
    x = np.zeros(ns)
    xn = np.zeros(ns)
    for p in range(P):
        x[:] = 0.0
        for k in range(N):
            for j in range(n):
                e = x[j] - d_meas[k, j]
                sse[p, 0, j] += e * e
                if k >= first_vel:
                    e = x[n + j] - v_meas[k, j]
                    sse[p, 1, j] += e * e
                acc = 0.0
                for c in range(ns):
                    acc += Ca[p, j, c] * x[c]
                e = acc - a_meas[k, j]
                sse[p, 2, j] += e * e
            if k + 1 < N:
                for r in range(ns):
                    acc = Bg0[p, r] * ag[k] + Bg1[p, r] * ag[k + 1]
                    for c in range(ns):
                        acc += Ad[p, r, c] * x[c]
                    xn[r] = acc
                x[:] = xn


def measured_velocity(disp_m: np.ndarray, dt_s: float, cutoff_Hz: float = 20.0) -> np.ndarray:
    """Eq. 9 difference of the displacements, zero-phase low-passed (rows 0..3 are zero)."""
    v = backward_difference_4(disp_m, dt_s)
    nyquist_Hz = 0.5 / dt_s
    if cutoff_Hz <= 0 or cutoff_Hz >= 0.9 * nyquist_Hz or len(v) < 40:
        return v
    b, a = signal.butter(4, cutoff_Hz / nyquist_Hz)
    v[4:] = signal.filtfilt(b, a, v[4:], axis=0)
    return v


def discretize_bare(structure: ShearBuilding, dt_s: float, ground_hold: str = "foh") -> tuple[np.ndarray, ...]:
    """(Ad, Bg0, Bg1, Ca) of the bare frame, the same Van Loan construction as sim_plant.structure."""
    cm = structure.continuous(())
    ns = cm.A.shape[0]
    big = np.zeros((ns + 2, ns + 2))
    big[:ns, :ns] = cm.A * dt_s
    big[:ns, ns] = cm.Bg[:, 0] * dt_s
    big[ns, ns + 1] = 1.0
    E = small_expm(big)
    G0, G1 = E[:ns, ns], E[:ns, ns + 1]
    if ground_hold == "foh":
        return E[:ns, :ns], G0 - G1, G1, cm.Ca
    return E[:ns, :ns], G0, np.zeros(ns), cm.Ca


@dataclass(frozen=True)
class SysidData:
    """The measured channels the identification needs, on one uniform step."""

    dt_s: float
    ground_accel_mps2: np.ndarray
    disp_m: np.ndarray
    vel_mps: np.ndarray
    accel_mps2: np.ndarray

    @classmethod
    def from_measured(cls, data: MeasuredData, velocity_cutoff_Hz: float = 20.0) -> SysidData:
        if data.disp_m is None:
            raise DataError(f"{data.source or 'measured data'}: system identification needs disp_1_m.. columns "
                            "(the thesis fits displacement, velocity and acceleration); record the LVDTs too")
        if data.n_samples < 50:
            raise DataError(f"{data.source or 'measured data'}: only {data.n_samples} samples; need a whole record")
        disp = np.ascontiguousarray(data.disp_m, dtype=float)
        return cls(data.dt_s, np.ascontiguousarray(data.ground_accel_mps2, dtype=float), disp,
                   np.ascontiguousarray(measured_velocity(disp, data.dt_s, velocity_cutoff_Hz)),
                   np.ascontiguousarray(data.accel_mps2, dtype=float))

    def rms_measured(self) -> np.ndarray:
        """(3, n) RMS of the measured displacement, velocity (from sample 4) and acceleration."""
        return np.stack([np.sqrt(np.mean(self.disp_m**2, axis=0)), np.sqrt(np.mean(self.vel_mps[4:]**2, axis=0)),
                         np.sqrt(np.mean(self.accel_mps2**2, axis=0))])


class SysidProblem(Problem):
    """Minimize the three normalized RMS errors over (k1, k2, k3 [N/m], zeta)."""

    name = "GA system identification (k1..k3, zeta)"

    def __init__(self, structure: ShearBuilding, data: SysidData, ground_hold: str = "foh",
                 k_center_N_per_m: float = CLOSED_FORM_STIFFNESS_N_PER_M, k_span: float = STIFFNESS_SPAN,
                 zeta_range: tuple[float, float] = ZETA_RANGE) -> None:
        n = structure.n_floors
        if data.accel_mps2.shape[1] != n or data.disp_m.shape[1] != n:
            raise DataError(f"measured data have {data.accel_mps2.shape[1]} floors, the structure has {n}")
        self.structure = structure
        self.data = data
        self.ground_hold = ground_hold
        self._rms = data.rms_measured()
        if np.any(self._rms <= 0):
            raise DataError("a measured channel is identically zero; check the columns")
        self._counts = np.array([len(data.disp_m), len(data.disp_m) - 4, len(data.disp_m)], dtype=float)
        xl = [k_center_N_per_m * (1 - k_span)] * n + [zeta_range[0]]
        xu = [k_center_N_per_m * (1 + k_span)] * n + [zeta_range[1]]
        super().__init__(n + 1, 3, np.array(xl), np.array(xu))

    @property
    def objective_names(self) -> tuple[str, ...]:
        return OBJECTIVE_NAMES

    def structure_of(self, x: np.ndarray) -> ShearBuilding:
        n = self.structure.n_floors
        return self.structure.with_changes(story_stiffness_N_per_m=tuple(float(k) for k in x[:n]),
                                           damping_ratio=float(x[n]))

    def _evaluate(self, X: np.ndarray) -> np.ndarray:
        P, n = X.shape[0], self.structure.n_floors
        ns = 2 * n
        Ad, Bg0, Bg1, Ca = np.zeros((P, ns, ns)), np.zeros((P, ns)), np.zeros((P, ns)), np.zeros((P, n, ns))
        for p in range(P):
            Ad[p], Bg0[p], Bg1[p], Ca[p] = discretize_bare(self.structure_of(X[p]), self.data.dt_s, self.ground_hold)
        sse = np.zeros((P, 3, n))
        d = self.data
        linear_population_errors(Ad, Bg0, Bg1, Ca, d.ground_accel_mps2, d.disp_m, d.vel_mps, d.accel_mps2, 4, sse)
        rel = np.sqrt(sse / self._counts[None, :, None]) / self._rms[None]
        return rel.max(axis=2)


def structure_toml(structure: ShearBuilding, comment: str = "") -> str:
    """A structure config (configs/structures/ layout) for the identified values."""
    def floats(v: tuple[float, ...]) -> str:
        return "[" + ", ".join(f"{x:.6g}" for x in v) + "]"

    lines = [f"# {line}" for line in comment.splitlines()] if comment else []
    lines += [f'name = "{structure.name}"',
              f"masses_kg = {floats(structure.masses_kg)}",
              f"story_stiffness_N_per_m = {floats(structure.story_stiffness_N_per_m)}",
              f"damping_ratio = {structure.damping_ratio:.6g}",
              f"rayleigh_modes = [{structure.rayleigh_modes[0]}, {structure.rayleigh_modes[1]}]",
              f"story_height_m = {structure.story_height_m:g}"]
    return "\n".join(lines) + "\n"
