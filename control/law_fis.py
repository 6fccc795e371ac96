"""The observer-based switching laws written as FIS files (first-order Sugeno, switching outputs).

Lyapunov and clipped-optimal both switch damper j on when h_j f_j > 0, h_j linear in the frame's state
and the measured force (Lyapunov: h = -x^T P B_j; clipped-optimal: h = f_c - f = -K_j x - f). With the
state read as story drifts and drift velocities (the FIS's ``drift:N`` / ``drift_vel:N`` sources; floor
displacement u_k = d_1 + ... + d_k, so a coefficient on u_k spreads onto d_1..d_k) and the force as
``force:X``, three rules per damper give the same commands:

    f_j > 0  -> z_j =  g h_j        f_j < 0 -> z_j = -g h_j        f_j = 0 -> z_j = 0

with crisp membership functions (NOT "f <= 0", NOT "f >= 0", a sliver around 0) and the output switched
on at a threshold just above 0. A FIS-expressed law equal to the Python law checks the whole FIS path
(sources, observer, Sugeno engine, switch) against a law whose code shares none of it.
"""

from __future__ import annotations

import numpy as np

from control.clipped_optimal import LQRWeights, lqr_gain
from control.lyapunov import lyapunov_matrix
from fis.model import FIS, MF, Rule, Variable
from runtime.controllers import V_MAX_DEFAULT
from sim_plant.plant import System

#: wide universes: the compiled engine saturates inputs at their range, which would bend a linear output
DRIFT_RANGE_M = (-1.0, 1.0)
DRIFT_VEL_RANGE_MPS = (-10.0, 10.0)
FORCE_RANGE_N = (-1e6, 1e6)
#: "on" when z >= this; z = g h is far larger whenever h is not zero to rounding
THRESHOLD_V = 1e-9
_ZERO_FORCE_N = 1e-9


def _story_coefficients(coef_x: np.ndarray, n: int) -> np.ndarray:
    """Coefficients on [drift_1..n, drift_vel_1..n] of a linear form on x = [u_1..n, v_1..n].

    u_j = d_1 + ... + d_j, so the coefficient on d_k is the sum of those on u_j for j >= k.
    """
    return np.concatenate([np.cumsum(coef_x[:n][::-1])[::-1], np.cumsum(coef_x[n:][::-1])[::-1]])


def _anything(rng: tuple[float, float]) -> list[MF]:
    """One MF that is 1 on the whole universe: the input enters the linear outputs, not the rules."""
    return [MF("any", "trapmf", (2 * rng[0], 2 * rng[0], 2 * rng[1], 2 * rng[1]))]


def switching_law_fis(system: System, h_x: np.ndarray, h_f: np.ndarray, gain: float, name: str,
                      description: str, v_max_V: float = V_MAX_DEFAULT) -> FIS:
    """Damper j on when (h_x[j] . x + h_f[j] f_j) f_j > 0, as a FIS on drifts, drift velocities and forces."""
    n, names = system.n_floors, system.damper_names
    nd = len(names)
    inputs = [Variable(f"drift_{k + 1}_m", DRIFT_RANGE_M, _anything(DRIFT_RANGE_M), f"drift:{k + 1}")
              for k in range(n)]
    inputs += [Variable(f"drift_vel_{k + 1}_mps", DRIFT_VEL_RANGE_MPS, _anything(DRIFT_VEL_RANGE_MPS),
                        f"drift_vel:{k + 1}") for k in range(n)]
    force_mfs = [MF("nonpositive", "trapmf", (-2e6, -2e6, 0.0, 0.0)), MF("nonnegative", "trapmf", (0.0, 0.0, 2e6, 2e6)),
                 MF("zero", "trimf", (-_ZERO_FORCE_N, 0.0, _ZERO_FORCE_N))]
    inputs += [Variable(f"force_{d}_N", FORCE_RANGE_N, list(force_mfs), f"force:{d}") for d in names]
    outputs, rules = [], []
    n_in = len(inputs)
    for j, d in enumerate(names):
        coef = np.zeros(n_in + 1)
        coef[:2 * n] = gain * _story_coefficients(np.asarray(h_x[j], dtype=float), n)
        coef[2 * n + j] = gain * float(h_f[j])
        outputs.append(Variable(f"cmd_{d}_V", (0.0, v_max_V), [MF("up", "linear", tuple(coef)),
                                                              MF("down", "linear", tuple(-coef)),
                                                              MF("off", "constant", (0.0,))],
                                switch_threshold_V=THRESHOLD_V))
        for force_mf, out_mf in ((-1, 1), (-2, 2), (3, 3)):  # f > 0 (NOT f <= 0), f < 0 (NOT f >= 0), f = 0
            ante = [0] * n_in
            ante[2 * n + j] = force_mf
            cons = [0] * nd
            cons[j] = out_mf
            rules.append(Rule(tuple(ante), tuple(cons)))
    return FIS(name, "sugeno", inputs, outputs, rules, and_method="min", or_method="max", imp_method="prod",
               agg_method="sum", defuzz_method="wtaver", description=description).validate()


def lyapunov_fis(system: System, v_max_V: float = V_MAX_DEFAULT) -> FIS:
    """control.lyapunov.Lyapunov as a FIS: on when x^T P B_j f_j < 0."""
    PB = lyapunov_matrix(system) @ system.structure.continuous(system.stories).Bf
    return switching_law_fis(system, -PB.T, np.zeros(system.n_dampers), 1e3, f"{system.name}_lyapunov",
                             "Lyapunov control (control/lyapunov.py) as a first-order Sugeno FIS on the observer's "
                             "story drifts and drift velocities and the measured damper force; switching output.",
                             v_max_V)


def clipped_optimal_fis(system: System, weights: LQRWeights, v_max_V: float = V_MAX_DEFAULT) -> FIS:
    """control.clipped_optimal.ClippedOptimal as a FIS: on when (f_c - f) f > 0, f_c = -K x."""
    K = lqr_gain(system, weights)
    return switching_law_fis(system, -K, -np.ones(system.n_dampers), 1e-3, f"{system.name}_clipped_optimal",
                             "Clipped-optimal control (control/clipped_optimal.py) as a first-order Sugeno FIS on "
                             "the observer's story drifts and drift velocities and the measured damper force; "
                             "switching output.", v_max_V)
