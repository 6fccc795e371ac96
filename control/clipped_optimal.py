"""Clipped-optimal control (Dyke, Spencer, Sain and Carlson 1996).

An LQR designed on the linear frame with the damper forces as the control input gives the force each
damper should produce, f_c = -K x_hat, from the observer's estimate. An MR damper cannot be commanded
a force, only a voltage, so each damper is switched: full voltage when the measured force f must grow
toward f_c in magnitude ((f_c - f) f > 0), zero otherwise. The LQR cost weighs inter-story drift and
absolute floor acceleration against force, each normalized by a reference size so that the weights are
plain numbers:

    J = sum_k  q_d |T u / d_ref|^2 + q_a |a_abs / a_ref|^2 + |f / f_ref|^2,   a_abs = Ca x + Da f.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import solve_discrete_are

from control.base import ObserverController
from control.observer import ObserverConfig
from core.errors import ConfigError
from sim_plant.plant import System


@dataclass(frozen=True)
class LQRWeights:
    drift_weight: float = 1.0
    accel_weight: float = 0.0
    drift_ref_m: float = 0.01
    accel_ref_mps2: float = 1.0
    force_ref_N: float = 10_000.0

    def __post_init__(self) -> None:
        for key in ("drift_weight", "accel_weight"):
            if not np.isfinite(getattr(self, key)) or getattr(self, key) < 0:
                raise ConfigError(f"lqr.{key}={getattr(self, key)} must be a number >= 0")
        for key in ("drift_ref_m", "accel_ref_mps2", "force_ref_N"):
            if not np.isfinite(getattr(self, key)) or getattr(self, key) <= 0:
                raise ConfigError(f"lqr.{key}={getattr(self, key)} must be a positive number")
        if self.drift_weight == 0 and self.accel_weight == 0:
            raise ConfigError("lqr: drift_weight and accel_weight are both 0; weigh at least one response")


def lqr_gain(system: System, w: LQRWeights) -> np.ndarray:
    """K (n_dampers x 2n) of the discrete LQR on the frame at the control step (forces held per step)."""
    dm = system.discrete()
    n = system.n_floors
    drift_rows = np.hstack([dm.T, np.zeros((n, n))]) / w.drift_ref_m
    Ca, Da = dm.Ca / w.accel_ref_mps2, dm.Da / w.accel_ref_mps2
    Q = w.drift_weight * drift_rows.T @ drift_rows + w.accel_weight * Ca.T @ Ca
    R = np.eye(system.n_dampers) / w.force_ref_N**2 + w.accel_weight * Da.T @ Da
    S = w.accel_weight * Ca.T @ Da
    P = solve_discrete_are(dm.Ad, dm.Bf, Q, R, s=S)
    return np.linalg.solve(R + dm.Bf.T @ P @ dm.Bf, dm.Bf.T @ P @ dm.Ad + S.T)


class ClippedOptimal(ObserverController):
    """Bang-bang on (f_c - f) f > 0, f_c the LQR force from the Kalman estimate."""

    def __init__(self, system: System, v_max_V: float, weights: LQRWeights | None = None,
                 observer: ObserverConfig | None = None) -> None:
        super().__init__(system, v_max_V, observer)
        self.weights = weights or LQRWeights()
        self.K = lqr_gain(system, self.weights)
        self.name = "clipped-optimal"
        self.desired_force_N = np.zeros(system.n_dampers)

    def switch_on(self, x_hat: np.ndarray, force_N: np.ndarray) -> np.ndarray:
        self.desired_force_N[:] = -(self.K @ x_hat)
        return (self.desired_force_N - force_N) * force_N > 0
