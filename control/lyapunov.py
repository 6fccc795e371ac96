"""Lyapunov control (McClamroch and Gavin 1995; Jansen and Dyke 2000): switch on what makes V fall fastest.

V = x^T P x with A^T P + P A = -Q on the linear frame. The damper forces enter dV/dt only through
2 x^T P B_j f_j, so damper j is switched on when x^T P B_j f_j < 0 (its force lowers V), using the
observer's x_hat and the measured f_j. Q is the frame's energy (K on displacements, M on velocities),
so V is a mechanical energy and needs no tuning weights.
"""

from __future__ import annotations

import numpy as np
from scipy.linalg import solve_continuous_lyapunov

from control.base import ObserverController
from control.observer import ObserverConfig
from sim_plant.plant import System


def lyapunov_matrix(system: System) -> np.ndarray:
    """P of A^T P + P A = -Q, Q = blockdiag(K, M)."""
    s = system.structure
    cm = s.continuous(system.stories)
    n = s.n_floors
    Q = np.zeros((2 * n, 2 * n))
    Q[:n, :n] = s.stiffness_matrix()
    Q[n:, n:] = s.mass_matrix()
    return solve_continuous_lyapunov(cm.A.T, -Q)


class Lyapunov(ObserverController):
    def __init__(self, system: System, v_max_V: float, observer: ObserverConfig | None = None) -> None:
        super().__init__(system, v_max_V, observer)
        cm = system.structure.continuous(system.stories)
        self.PB = lyapunov_matrix(system) @ cm.Bf
        self.name = "lyapunov"

    def switch_on(self, x_hat: np.ndarray, force_N: np.ndarray) -> np.ndarray:
        return (x_hat @ self.PB) * force_N < 0
