"""An independent generator of shake-table data for the identification tests.

It shares no code with ``sim_plant`` or ``analysis``: its own shear-frame matrices, its own damping
(Rayleigh or per-mode), ``scipy.integrate.solve_ivp`` on a continuous ground motion (a sum of
sinusoids under an envelope, so the integrator sees a smooth input and no sample-and-hold), sensors
sampled on a fine grid, passed through a causal 8th-order Butterworth anti-alias filter (the same on
every channel, as one acquisition card), decimated to the target rate and given white noise of a
fraction of each channel's RMS. It writes the measured-data CSV layout (time_s, ground_accel_mps2,
accel_J_mps2, optionally disp_J_m) with its own CSV writer.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy import linalg, signal
from scipy.integrate import solve_ivp
from scipy.interpolate import CubicSpline


@dataclass(frozen=True)
class Frame:
    """A shear frame: masses and story stiffnesses from the ground up, damping per mode."""

    masses_kg: tuple[float, ...]
    stiffness_N_per_m: tuple[float, ...]
    zeta_modes: tuple[float, ...]          # damping ratio of each mode (ascending frequency)
    story1_damper_Ns_per_m: float = 0.0    # a viscous damper in story 1 whose force a load cell measures

    def matrices(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        m = np.asarray(self.masses_kg, float)
        k = np.asarray(self.stiffness_N_per_m, float)
        n = len(m)
        K = np.zeros((n, n))
        for i in range(n):
            K[i, i] = k[i] + (k[i + 1] if i + 1 < n else 0.0)
            if i + 1 < n:
                K[i, i + 1] = K[i + 1, i] = -k[i + 1]
        M = np.diag(m)
        w2, phi = linalg.eigh(K, M)
        w = np.sqrt(w2)
        # classical damping with the given modal ratios: C = M Phi diag(2 zeta w) Phi^T M
        C = M @ phi @ np.diag(2 * np.asarray(self.zeta_modes) * w) @ phi.T @ M
        return M, C, K

    def modes_hz(self) -> np.ndarray:
        M, _, K = self.matrices()
        return np.sqrt(linalg.eigh(K, M, eigvals_only=True)) / (2 * np.pi)


def rayleigh_zetas(frame_masses: tuple[float, ...], stiffness: tuple[float, ...], zeta: float,
                   modes: tuple[int, int] = (1, 3)) -> tuple[float, ...]:
    """Per-mode ratios of Rayleigh damping with `zeta` in the two given modes (1-based)."""
    w = 2 * np.pi * Frame(frame_masses, stiffness, (0.0,) * len(frame_masses)).modes_hz()
    wi, wj = w[modes[0] - 1], w[modes[1] - 1]
    a, b = 2 * zeta * wi * wj / (wi + wj), 2 * zeta / (wi + wj)
    return tuple(float(a / (2 * x) + b * x / 2) for x in w)


@dataclass(frozen=True)
class GroundMotion:
    """A smooth ground acceleration: random-phase sinusoids in a band, under a rise-hold-decay envelope."""

    band_hz: tuple[float, float]
    duration_s: float
    peak_mps2: float
    seed: int
    n_sines: int = 400

    def build(self):
        rng = np.random.default_rng(self.seed)
        f = np.sort(rng.uniform(*self.band_hz, self.n_sines))
        phase = rng.uniform(0, 2 * np.pi, self.n_sines)
        amp = 1.0 / np.sqrt(1.0 + (f / self.band_hz[1]) ** 2)
        T = self.duration_s
        rise, fall = 0.1 * T, 0.6 * T

        def envelope(t: np.ndarray) -> np.ndarray:
            up = np.clip(t / rise, 0, 1) ** 2
            down = np.where(t > fall, np.exp(-((t - fall) / (0.15 * T)) ** 2), 1.0)
            return up * down * (t <= T)

        # the sum is tabulated at 40 points per period of the top frequency and splined: the
        # integrator then sees a smooth input (spline error ~1e-5 of the signal) at a small cost per call
        t = np.arange(0.0, T + 1e-9, 1.0 / (40 * self.band_hz[1]))
        sines = np.zeros_like(t)
        for i0 in range(0, len(t), 4096):
            tt = t[i0:i0 + 4096, None]
            sines[i0:i0 + 4096] = (amp * np.sin(2 * np.pi * f * tt + phase)).sum(axis=1)
        x = envelope(t) * sines
        return CubicSpline(t, self.peak_mps2 * x / np.max(np.abs(x)), extrapolate=False)


def simulate(frame: Frame, motion: GroundMotion, rate_hz: float, noise: float = 0.01, seed: int = 0,
             with_disp: bool = False, oversample: int = 10) -> dict[str, np.ndarray]:
    """The measured channels at rate_hz (anti-aliased, noisy), keyed by the CSV column names."""
    M, C, K = frame.matrices()
    n = M.shape[0]
    Minv = np.linalg.inv(M)
    ag = motion.build()
    c_d = frame.story1_damper_Ns_per_m
    Cd = np.zeros((n, n))
    Cd[0, 0] = c_d
    A = np.block([[np.zeros((n, n)), np.eye(n)], [-Minv @ K, -Minv @ (C + Cd)]])

    def rhs(t: float, x: np.ndarray) -> np.ndarray:
        dx = A @ x
        dx[n:] -= ag(t)
        return dx

    fine_hz = rate_hz * oversample
    t_end = motion.duration_s
    t_fine = np.arange(0.0, t_end, 1.0 / fine_hz)
    w_max = 2 * np.pi * max(frame.modes_hz().max(), motion.band_hz[1])
    sol = solve_ivp(rhs, (0.0, t_end), np.zeros(2 * n), method="DOP853", rtol=1e-9, atol=1e-12,
                    max_step=0.25 / (w_max / (2 * np.pi)), dense_output=True)
    if not sol.success:
        raise RuntimeError(f"solve_ivp failed: {sol.message}")
    x = sol.sol(t_fine).T
    a_abs = x @ np.hstack([-Minv @ K, -Minv @ (C + Cd)]).T        # u'' + ag = -Minv (K u + C u' - f)
    channels = {"ground_accel_mps2": np.nan_to_num(ag(t_fine))}
    for j in range(n):
        channels[f"accel_{j + 1}_mps2"] = a_abs[:, j]
    if with_disp:
        for j in range(n):
            channels[f"disp_{j + 1}_m"] = x[:, j]
    if c_d > 0:
        channels["damper_A_force_N"] = -c_d * x[:, n]            # on floor 1, resisting its velocity
    sos = signal.butter(8, 0.4 * rate_hz, fs=fine_hz, output="sos")   # the card's anti-alias filter
    rng = np.random.default_rng(seed)
    out = {"time_s": t_fine[::oversample]}
    for name, v in channels.items():
        y = signal.sosfilt(sos, v)[::oversample]
        out[name] = y + noise * np.sqrt(np.mean(y**2)) * rng.standard_normal(len(y))
    if c_d > 0:
        out["damper_A_cmd_V"] = np.zeros(len(out["time_s"]))  # passive-off, as sent
    return out


def write_csv(path: Path, columns: dict[str, np.ndarray], comment: str = "") -> Path:
    """The measured-data layout: optional # comment, a header, one row per sample."""
    names = list(columns)
    table = np.column_stack([columns[c] for c in names])
    lines = ([f"# {comment}"] if comment else []) + [",".join(names)]
    lines += [",".join(f"{v:.10g}" for v in row) for row in table]
    path.write_text("\n".join(lines) + "\n")
    return path


NCREE_MASSES_KG = (5800.0, 5800.0, 6840.0)
NCREE_NOMINAL_K = (1000.0e3, 1750.2e3, 1998.3e3)


def ncree_like(k_factors: tuple[float, float, float], zeta: float = 0.0525) -> Frame:
    """The benchmark frame with its stiffnesses off nominal and Rayleigh damping (modes 1 and 3)."""
    k = tuple(f * k0 for f, k0 in zip(k_factors, NCREE_NOMINAL_K, strict=True))
    return Frame(NCREE_MASSES_KG, k, rayleigh_zetas(NCREE_MASSES_KG, k, zeta))


def small_frame(target_modes_hz: tuple[float, float, float], masses_kg: tuple[float, float, float],
                zetas: tuple[float, float, float]) -> Frame:
    """A light 3-story frame whose stiffnesses put its modes at target_modes_hz (found by least squares)."""
    from scipy.optimize import least_squares

    target = np.asarray(target_modes_hz)

    def resid(logk: np.ndarray) -> np.ndarray:
        return np.log(Frame(masses_kg, tuple(np.exp(logk)), zetas).modes_hz() / target)

    k0 = np.log(np.full(3, np.mean(masses_kg) * (2 * np.pi * target[0]) ** 2 * 5))
    best = min((least_squares(resid, k0 + d) for d in ([0, 0, 0], [0.5, 0, -0.5], [-0.5, 0, 0.5])),
               key=lambda r: r.cost)
    return Frame(masses_kg, tuple(float(v) for v in np.exp(best.x)), zetas)
