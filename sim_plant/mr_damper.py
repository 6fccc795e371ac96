"""MR damper truth model: Spencer et al. (1997) modified Bouc-Wen with a first-order current driver.

Spencer's parameters are in cgs-N units (cm, N, s) and the model's own voltage range (0-2.25 V for the
Dyke prototype). A 20 kN NCREE damper is made from it by scaling the force by ``force_scale`` and the
command 0..``cmd_max_V`` (1.2 V) onto 0..``model_voltage_max_V``. Damper A (one coil dead) keeps
``controllable_fraction`` = 0.5 of the voltage-dependent parts with a linear law; damper B uses the
full controllable part with a saturating law u_eff = u_max (1 - e^{-u/u_s}) / (1 - e^{-u_max/u_s}).

Model (x damper extension in cm, v = dx/dt, u the filtered voltage):
    ydot = (alpha z + c0 v + k0 (x - y)) / (c0 + c1)
    zdot = -gamma |v - ydot| z |z|^(n-1) - beta (v - ydot) |z|^n + A (v - ydot)
    udot = -eta (u - u_cmd)
    F    = c1 ydot + k1 x        (the accumulator preload k1 x0 is reacted by the brace at rest and
                                  dropped, so a structure at rest stays at rest)
The force returned is the force the damper applies to the floor above its story, -force_scale F (N):
it resists the extension.

Integration: z is stiff (|dzdot/dz| reaches 1e4-1e5 1/s at 20-50 cm/s), so each step is split into
``substeps``; in each, u follows its exact exponential, z takes an exponential Rosenbrock-Euler step
(exact for linear dynamics, L-stable, with the z -> ydot -> v - ydot coupling in the Jacobian)
projected onto |z| <= (A/(beta+gamma))^(1/n), a set the exact dynamics never leave (without it one
1 ms substep overshoots the yield surface and rings), and y a midpoint step; the motion inside the
step is the cubic Hermite through its end points. Measured against scipy's Radau (rtol 1e-10) on a
2 cm, 2.5 Hz sinusoid at 1 ms steps, relative RMS force error for 1/2/4/8/16 substeps:
damper B at 1.2 V 3.1e-3 / 8.0e-4 / 2.0e-4 / 5.1e-5 / 1.2e-5 (second order), at 0 V
7.6e-4 / 1.8e-4 / 3.4e-5 / 8.0e-6 / 2.0e-6; tests/unit/test_mr_damper.py keeps 4 substeps
below 5e-4 and checks the order; bench/bench_sim.py times the coupled plant against solve_ivp.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from numba import njit

from core.errors import ConfigError
from core.textfile import read_toml

# Index of each parameter in the packed float64 vector the kernels read.
P_C0A, P_C0B, P_K0, P_C1A, P_C1B, P_K1, P_ALPHA_A, P_ALPHA_B = range(8)
P_GAMMA, P_BETA, P_A, P_N, P_ETA, P_FSCALE, P_VSCALE, P_FRAC, P_LAW, P_SAT, P_VMAX = range(8, 19)
N_PARAMS = 19
N_STATE = 3  # y (cm), z (-), u (model V)
LAW_LINEAR, LAW_SATURATING = 0.0, 1.0


@dataclass(frozen=True)
class BoucWenParams:
    """Spencer et al. (1997) parameters (cgs-N) plus the scaling that makes an NCREE damper of them."""

    c0a: float = 21.0
    c0b: float = 3.50
    k0: float = 46.9
    c1a: float = 283.0
    c1b: float = 2.95
    k1: float = 5.00
    alpha_a: float = 140.0
    alpha_b: float = 695.0
    gamma: float = 363.0
    beta: float = 363.0
    A: float = 301.0
    n: float = 2.0
    eta: float = 190.0
    force_scale: float = 1.0
    cmd_max_V: float = 1.2
    model_voltage_max_V: float = 2.25
    controllable_fraction: float = 1.0
    voltage_law: str = "linear"
    saturation_V: float = 0.5
    substeps: int = 4
    name: str = "MR damper"

    def __post_init__(self) -> None:
        for key in ("c0a", "k0", "c1a", "alpha_a", "A", "n", "eta", "force_scale", "cmd_max_V",
                    "model_voltage_max_V", "saturation_V"):
            value = getattr(self, key)
            if not (math.isfinite(value) and value > 0):
                raise ConfigError(f"damper {self.name!r}: {key}={value} must be a positive number")
        for key in ("c0b", "c1b", "k1", "alpha_b", "gamma", "beta"):
            value = getattr(self, key)
            if not (math.isfinite(value) and value >= 0):
                raise ConfigError(f"damper {self.name!r}: {key}={value} must be >= 0")
        if not 0.0 <= self.controllable_fraction <= 1.0:
            raise ConfigError(f"damper {self.name!r}: controllable_fraction must be in [0, 1]")
        if self.voltage_law not in ("linear", "saturating"):
            raise ConfigError(f"damper {self.name!r}: voltage_law={self.voltage_law!r}; use 'linear' or"
                              " 'saturating'")
        if not (isinstance(self.substeps, int) and self.substeps >= 1):
            raise ConfigError(f"damper {self.name!r}: substeps must be a positive integer")

    def packed(self) -> np.ndarray:
        """The float64 vector the numba kernels read (order: the P_* indices)."""
        p = np.zeros(N_PARAMS)
        p[P_C0A], p[P_C0B], p[P_K0], p[P_C1A], p[P_C1B] = self.c0a, self.c0b, self.k0, self.c1a, self.c1b
        p[P_K1], p[P_ALPHA_A], p[P_ALPHA_B] = self.k1, self.alpha_a, self.alpha_b
        p[P_GAMMA], p[P_BETA], p[P_A], p[P_N], p[P_ETA] = self.gamma, self.beta, self.A, self.n, self.eta
        p[P_FSCALE] = self.force_scale
        p[P_VSCALE] = self.model_voltage_max_V / self.cmd_max_V
        p[P_FRAC] = self.controllable_fraction
        p[P_LAW] = LAW_LINEAR if self.voltage_law == "linear" else LAW_SATURATING
        p[P_SAT] = self.saturation_V * self.model_voltage_max_V / self.cmd_max_V
        p[P_VMAX] = self.model_voltage_max_V
        return p

    def to_dict(self) -> dict:
        return asdict(self)


def load_bouc_wen(path: str | Path) -> BoucWenParams:
    """Read configs/dampers/*.toml (``model = "bouc_wen"``); errors name the key."""
    path = Path(path)
    return bouc_wen_from_dict(read_toml(path, "damper file"), str(path))


def bouc_wen_from_dict(data: dict, where: str = "damper") -> BoucWenParams:
    data = dict(data)
    model = data.pop("model", "bouc_wen")
    if model != "bouc_wen":
        raise ConfigError(f"{where}: model={model!r} is not a Bouc-Wen damper file")
    flat: dict = {}
    for key, value in data.items():
        if isinstance(value, dict):  # [spencer] / [scaling] sections are only grouping
            flat.update(value)
        else:
            flat[key] = value
    known = set(BoucWenParams.__dataclass_fields__)
    unknown = set(flat) - known - {"description"}
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {sorted(unknown)}; known keys: {sorted(known)}")
    flat.pop("description", None)
    try:
        return BoucWenParams(**flat)
    except TypeError as exc:
        raise ConfigError(f"{where}: {exc}") from None


# ----------------------------------------------------------------------------------------------
# Kernels (hot path: the simulation step). Units inside: cm, cm/s, N (model force), model volts.


@njit(cache=True, inline="always")
def _voltage_terms(p: np.ndarray, u: float) -> tuple[float, float, float]:
    """alpha, c0, c1 at filtered model voltage u, with the dead-coil fraction and the voltage law."""
    if p[P_LAW] == LAW_SATURATING:
        us = p[P_SAT]
        ue = p[P_VMAX] * (1.0 - math.exp(-u / us)) / (1.0 - math.exp(-p[P_VMAX] / us))
    else:
        ue = u
    ue *= p[P_FRAC]
    return p[P_ALPHA_A] + p[P_ALPHA_B] * ue, p[P_C0A] + p[P_C0B] * ue, p[P_C1A] + p[P_C1B] * ue


@njit(cache=True)
def bw_force(st: np.ndarray, p: np.ndarray, x_cm: float, v_cms: float) -> float:
    """Force on the floor above (N) for state st = (y, z, u) at extension x and velocity v."""
    alpha, c0, c1 = _voltage_terms(p, st[2])
    ydot = (alpha * st[1] + c0 * v_cms + p[P_K0] * (x_cm - st[0])) / (c0 + c1)
    return -p[P_FSCALE] * (c1 * ydot + p[P_K1] * x_cm)


@njit(cache=True, inline="always")
def _z_rate(z: float, w: float, gamma: float, beta: float, A: float, n: float) -> tuple[float, float, float]:
    """zdot and its partials d/dz (w held) and d/dw; n == 2 (Spencer's value) avoids the pow calls."""
    az = abs(z)
    azn1 = az if n == 2.0 else az ** (n - 1.0)
    aw = abs(w)
    zdot = -gamma * aw * z * azn1 - beta * w * az * azn1 + A * w
    sw = 1.0 if w >= 0.0 else -1.0
    sz = 1.0 if z >= 0.0 else -1.0
    dfdz = -n * azn1 * (gamma * aw + beta * w * sz)
    dfdw = -gamma * sw * z * azn1 - beta * az * azn1 + A
    return zdot, dfdz, dfdw


@njit(cache=True)
def bw_advance(st: np.ndarray, p: np.ndarray, x0_cm: float, v0_cms: float, x1_cm: float,
               v1_cms: float, cmd_V: float, dt: float, nsub: int) -> None:
    """Advance st over one step dt; the motion is the cubic Hermite through (x0, v0) and (x1, v1).

    The plant steps the structure first (it needs only the force at the start of the step), so the
    end of the step is known here and the damper sees the motion to second order, not a held v.
    Once the filtered voltage has settled on the command (bit-exact, ~0.2 s after a change) the
    voltage terms are evaluated once per step instead of once per substep.
    """
    h = dt / nsub
    u_target = cmd_V * p[P_VSCALE]
    if u_target < 0.0:
        u_target = 0.0
    decay_half = math.exp(-p[P_ETA] * 0.5 * h)
    gamma, beta, A, n, k0 = p[P_GAMMA], p[P_BETA], p[P_A], p[P_N], p[P_K0]
    y, z, u = st[0], st[1], st[2]
    # Hermite cubic in normalized time s: x(s) = x0 + s (c1 + s (c2 + s c3)), v = dx/ds / dt.
    c1 = dt * v0_cms
    c2 = 3.0 * (x1_cm - x0_cm) - dt * (2.0 * v0_cms + v1_cms)
    c3 = 2.0 * (x0_cm - x1_cm) + dt * (v0_cms + v1_cms)
    inv_dt = 1.0 / dt
    # |z| <= (A / (beta + gamma))^(1/n) is invariant for the exact dynamics (zdot points inward there);
    # projecting onto it keeps a coarse substep from overshooting the yield surface and ringing.
    bg = beta + gamma
    z_max = (math.sqrt(A / bg) if n == 2.0 else (A / bg) ** (1.0 / n)) if bg > 0.0 else math.inf
    settled = u == u_target
    alpha, c0, c1v = _voltage_terms(p, u_target)
    inv_c = 1.0 / (c0 + c1v)
    for i in range(nsub):
        s = (i + 0.5) / nsub
        x_mid = x0_cm + s * (c1 + s * (c2 + s * c3))
        v = (c1 + s * (2.0 * c2 + 3.0 * s * c3)) * inv_dt
        if not settled:
            u_mid = u_target + (u - u_target) * decay_half
            alpha, c0, c1v = _voltage_terms(p, u_mid)
            inv_c = 1.0 / (c0 + c1v)
        ydot = (alpha * z + c0 * v + k0 * (x_mid - y)) * inv_c
        w = v - ydot
        zdot, dfdz, dfdw = _z_rate(z, w, gamma, beta, A, n)
        # d zdot / d z, including w's dependence on z through ydot (dw/dz = -alpha/(c0+c1)).
        hj = h * (dfdz - dfdw * alpha * inv_c)
        if hj > 0.0:  # growing direction (rare, |z| small): explicit, no exponential blow-up
            hj = 0.0
        phi1 = 1.0 + 0.5 * hj if hj > -1e-6 else math.expm1(hj) / hj
        z_new = z + h * phi1 * zdot
        if z_new > z_max:
            z_new = z_max
        elif z_new < -z_max:
            z_new = -z_max
        z_mid = 0.5 * (z + z_new)
        y += h * (alpha * z_mid + c0 * v + k0 * (x_mid - y)) * inv_c
        z = z_new
        if not settled:
            u = u_target + (u - u_target) * decay_half * decay_half
    st[0], st[1], st[2] = y, z, u


@njit(cache=True)
def bw_prescribed(p: np.ndarray, x_cm: np.ndarray, v_cms: np.ndarray, cmd_V: np.ndarray,
                  dt: float, nsub: int) -> np.ndarray:
    """Force history for a prescribed motion (a characterization test on the damper alone)."""
    st = np.zeros(N_STATE)
    n = x_cm.shape[0]
    out = np.empty(n)
    for k in range(n):
        out[k] = bw_force(st, p, x_cm[k], v_cms[k])
        if k + 1 < n:
            bw_advance(st, p, x_cm[k], v_cms[k], x_cm[k + 1], v_cms[k + 1], cmd_V[k], dt, nsub)
    return out


def bw_rhs(p: np.ndarray, x_fn: Callable[[float], float], v_fn: Callable[[float], float],
           cmd_fn: Callable[[float], float]) -> Callable[[float, np.ndarray], np.ndarray]:
    """Right-hand side for a reference solver (scipy solve_ivp), same model, for tests and bench."""

    def rhs(t: float, s: np.ndarray) -> np.ndarray:
        y, z, u = s
        x, v = x_fn(t), v_fn(t)
        alpha, c0, c1 = _voltage_terms_py(p, u)
        ydot = (alpha * z + c0 * v + p[P_K0] * (x - y)) / (c0 + c1)
        w = v - ydot
        az = abs(z)
        n = p[P_N]
        zdot = -p[P_GAMMA] * abs(w) * z * az ** (n - 1) - p[P_BETA] * w * az ** n + p[P_A] * w
        udot = -p[P_ETA] * (u - max(cmd_fn(t) * p[P_VSCALE], 0.0))
        return np.array([ydot, zdot, udot])

    return rhs


def bw_force_py(p: np.ndarray, s: np.ndarray, x_cm: float, v_cms: float) -> float:
    alpha, c0, c1 = _voltage_terms_py(p, s[2])
    ydot = (alpha * s[1] + c0 * v_cms + p[P_K0] * (x_cm - s[0])) / (c0 + c1)
    return -p[P_FSCALE] * (c1 * ydot + p[P_K1] * x_cm)


def _voltage_terms_py(p: np.ndarray, u: float) -> tuple[float, float, float]:
    return _voltage_terms.py_func(p, u)
