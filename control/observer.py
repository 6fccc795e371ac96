"""A steady-state Kalman filter of the linear frame from floor accelerations, driven by the damper forces.

Model (the structure's exact discretization at the control step, forces held over a step):
    x[k+1] = Ad x[k] + Bf f[k] + Bg w[k]      w: the unmeasured ground acceleration (process noise)
    y[k]   = Ca x[k] + Da f[k] + v[k]         y: absolute floor accelerations, v: sensor noise
x = [floor displacements relative to the ground; their velocities]. The measured damper force f
enters as a known input, so the filter needs no damper model at all (Dyke et al. 1996). The gain is
the steady-state one (solved once), so a tick is two small matrix-vector products.

``FloorAccelObserver.update`` is the Python step; ``observe_step`` the same step on its arrays for compiled
callers (the HIL loop's tick, ``runtime.fused_tick``), its sums grouped as ``update`` groups them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba as nb
import numpy as np
from scipy.linalg import solve_discrete_are

from core.errors import ConfigError
from sim_plant.plant import System


@dataclass(frozen=True)
class ObserverConfig:
    """Noise levels that set the filter's bandwidth (only their ratio matters)."""

    ground_accel_std_mps2: float = 1.0    # the excitation the filter must track (order of a 100 gal PGA)
    sensor_noise_std_mps2: float = 0.02   # accelerometer noise and the model's error, per floor

    def __post_init__(self) -> None:
        for key in ("ground_accel_std_mps2", "sensor_noise_std_mps2"):
            value = getattr(self, key)
            if not np.isfinite(value) or value <= 0:
                raise ConfigError(f"observer.{key}={value} must be a positive number (m/s^2)")


class FloorAccelObserver:
    """x_hat of the frame from one tick's floor accelerations and damper forces (filtered estimate)."""

    def __init__(self, system: System, config: ObserverConfig | None = None) -> None:
        cfg = config or ObserverConfig()
        dm = system.discrete()
        self.Ad, self.Bf, self.Ca, self.Da = dm.Ad, dm.Bf, dm.Ca, dm.Da
        bg = (dm.Bg0 + dm.Bg1)[:, None]
        n_y = self.Ca.shape[0]
        Q = bg @ bg.T * cfg.ground_accel_std_mps2**2
        R = np.eye(n_y) * cfg.sensor_noise_std_mps2**2
        P = solve_discrete_are(self.Ad.T, self.Ca.T, Q + 1e-12 * np.eye(len(bg)), R)
        self.gain = P @ self.Ca.T @ np.linalg.inv(self.Ca @ P @ self.Ca.T + R)
        self.n_floors = system.n_floors
        self._pred = np.zeros(self.Ad.shape[0])
        self.x_hat = np.zeros_like(self._pred)

    def reset(self) -> None:
        """The structure at rest, as before a test."""
        self._pred[:] = 0.0
        self.x_hat[:] = 0.0

    def update(self, accel_mps2: np.ndarray, force_N: np.ndarray) -> np.ndarray:
        """Correct with this tick's measurement, predict the next tick; returns the filtered estimate."""
        innovation = accel_mps2 - self.Ca @ self._pred - self.Da @ force_N
        self.x_hat[:] = self._pred + self.gain @ innovation
        self._pred[:] = self.Ad @ self.x_hat + self.Bf @ force_N
        return self.x_hat

    @property
    def prediction(self) -> np.ndarray:
        """The state predicted for the next tick (the array update corrects; reset zeroes it in place)."""
        return self._pred

    @property
    def displacement_m(self) -> np.ndarray:
        return self.x_hat[: self.n_floors]

    @property
    def velocity_mps(self) -> np.ndarray:
        return self.x_hat[self.n_floors:]


@nb.njit(inline="always")
def dot_row(M: np.ndarray, r: int, v: np.ndarray) -> float:
    """Row r of M @ v, summed in index order (numpy's BLAS may sum in another: the two agree to rounding)."""
    acc = 0.0
    for c in range(v.shape[0]):
        acc += M[r, c] * v[c]
    return acc


@nb.njit(inline="always")
def observe_step(Ca: np.ndarray, Da: np.ndarray, gain: np.ndarray, Ad: np.ndarray, Bf: np.ndarray,
                 accel_mps2: np.ndarray, force_N: np.ndarray, pred: np.ndarray, x_hat: np.ndarray,
                 innovation: np.ndarray) -> None:
    """FloorAccelObserver.update on its arrays: x_hat corrected with this tick's measurement, pred the next tick's
    prediction (innovation: a scratch vector of one entry per floor)."""
    for i in range(innovation.shape[0]):
        innovation[i] = (accel_mps2[i] - dot_row(Ca, i, pred)) - dot_row(Da, i, force_N)
    for r in range(x_hat.shape[0]):
        x_hat[r] = pred[r] + dot_row(gain, r, innovation)
    for r in range(pred.shape[0]):
        pred[r] = dot_row(Ad, r, x_hat) + dot_row(Bf, r, force_N)
