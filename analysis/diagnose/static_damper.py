"""A static damper law: force from the drift, its velocity and the command, no internal state.

The thesis simulated with a static FIS damper model; this viscous + Coulomb (tanh) law is the simplest
model of that kind, used as the FIS stand-in and as a nominal damper a lab can write down by hand.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class ViscousCoulombDamper:
    """F = -[(c0 + c1 u) v + (f0 + f1 u) tanh(v / v0) + k x]  (on the floor above, N; u the command, V)."""

    c0_Ns_per_m: float
    c1_Ns_per_mV: float
    f0_N: float
    f1_N_per_V: float
    k_N_per_m: float
    v0_mps: float
    name: str = "viscous+Coulomb (static)"

    def force_N(self, drift_m: np.ndarray, vel_mps: np.ndarray, cmd_V: np.ndarray) -> np.ndarray:
        u = np.clip(cmd_V, 0.0, None)
        return -((self.c0_Ns_per_m + self.c1_Ns_per_mV * u) * vel_mps
                 + (self.f0_N + self.f1_N_per_V * u) * np.tanh(vel_mps / self.v0_mps) + self.k_N_per_m * drift_m)
