"""An independent generator of measured data for the diagnosis suite: it shares no code with ``sim_plant`` or
``analysis``.

Own shear-building model (3 floors, or 4 DOF with an appendage oscillator), own integrator
(``scipy.integrate.solve_ivp``), damper laws other than Bouc-Wen (viscous + tanh friction, Bingham, Dahl),
commands piecewise-constant or from a bang-bang law, an anti-alias filter on every analog channel (the command
is read back through the same DAQ, as labs do), 1 % white noise added after the filter. Output: the columns of
the measured-data CSV contract (``time_s``, ``ground_accel_mps2``, ``accel_j_mps2``, ``disp_j_m``,
``damper_A_force_N``, ``damper_A_cmd_V``), as a dict of arrays.
"""

from __future__ import annotations

import bisect
import tomllib
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
from scipy import linalg, signal
from scipy.integrate import solve_ivp

STRUCTURE_TOML = Path(__file__).resolve().parents[2] / "configs" / "structures" / "ncree_3dof.toml"
#: the nominal damper both this generator's "viscous_tanh" law and the suite's nominal model use
NOMINAL_DAMPER = {"c0": 20.0e3, "c1": 30.0e3, "f0": 1.5e3, "f1": 8.0e3, "v0": 0.02}
CMD_MAX_V = 1.2
FINE_RATE_HZ = 4000.0
#: longest integrator step: the ground motion is band-limited to ~25 Hz, so 2 ms resolves it
MAX_STEP_S = 0.002


@dataclass(frozen=True)
class Frame:
    """Shear frame: floor masses (kg), story stiffness (N/m), Rayleigh damping on modes 1 and 3."""

    masses_kg: tuple[float, ...]
    k_N_per_m: tuple[float, ...]
    zeta: float
    appendage: tuple[int, float, float, float] | None = None   # (floor, mass kg, hz, zeta)
    softening_d0_m: tuple[float, ...] | None = None            # story force k d0 tanh(d / d0)


def ncree_frame() -> Frame:
    """The NCREE benchmark frame, numbers read straight from the structure TOML."""
    data = tomllib.loads(STRUCTURE_TOML.read_text())
    return Frame(tuple(data["masses_kg"]), tuple(data["story_stiffness_N_per_m"]), float(data["damping_ratio"]))


def small_frame(softer: bool = False) -> Frame:
    """A light lab frame (a few kg per floor): modes near 8/25/40 Hz, or 3.7/11/17 Hz when softer."""
    m = (3.0, 3.0, 2.5)
    k = np.array([30.32e3, 39.98e3, 73.10e3])   # modes 8.0 / 25.0 / 40.0 Hz on these masses
    if softer:
        k = k * 0.214
    return Frame(m, tuple(float(x) for x in k), 0.02)


def _matrices(fr: Frame) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    n = len(fr.masses_kg)
    M = np.diag(fr.masses_kg).astype(float)
    K = np.zeros((n, n))
    for s, ks in enumerate(fr.k_N_per_m):
        K[s, s] += ks
        if s > 0:
            K[s - 1, s - 1] += ks
            K[s - 1, s] -= ks
            K[s, s - 1] -= ks
    w2 = linalg.eigh(K, M, eigvals_only=True)
    w1, w3 = np.sqrt(w2[0]), np.sqrt(w2[min(2, n - 1)])
    a = 2 * fr.zeta * w1 * w3 / (w1 + w3)
    b = 2 * fr.zeta / (w1 + w3)
    return M, K, a * M + b * K


# ----------------------------------------------------------------------------------------------
# Damper laws (force the damper resists with, N; the floor above gets minus this).


def damper_law(kind: str, p: dict, vel_mps: float, u_V: float, z: float) -> float:
    if kind == "viscous_tanh":
        return (p["c0"] + p["c1"] * u_V) * vel_mps + (p["f0"] + p["f1"] * u_V) * np.tanh(vel_mps / p["v0"])
    if kind == "bingham":  # yield force with a smoothed sign, post-yield viscosity independent of the command
        return 1.6 * p["c0"] * vel_mps + (1.3 * p["f0"] + 1.4 * p["f1"] * u_V) * vel_mps / np.hypot(vel_mps, 2e-3)
    if kind == "dahl":    # hysteretic: friction through the Dahl state z (depends on displacement)
        return (p["c0"] + p["c1"] * u_V) * vel_mps + (p["f0"] + p["f1"] * u_V) * 1.2 * z
    raise ValueError(kind)


DAHL_SIGMA_PER_M = 400.0


@dataclass
class Case:
    """Everything that defines one generated record."""

    name: str
    frame: Frame = field(default_factory=ncree_frame)
    damper: str | None = "viscous_tanh"
    damper_story: int = 1
    command: str = "piecewise"          # piecewise | bang_bang | none
    rate_hz: float = 500.0
    seconds: float = 4.0
    envelope: str = "throughout"        # early | late | throughout
    pga_mps2: float = 1.5
    noise: float = 0.01
    seed: int = 0
    sensor: tuple[str, str, float] | None = None    # (gain|bias|delay, column, value; delay in s)
    actuator_lag_s: float = 0.0
    actuator_delay_s: float = 0.0
    columns: str = "all"                # all | no_force | accel (+ ground only)
    band_hz: float = 25.0               # upper edge of the ground motion's band


def ground_motion(case: Case, t: np.ndarray) -> np.ndarray:
    """Filtered white noise (Kanai-Tajimi-like, 2.5 Hz site) under an envelope placing the strong part."""
    rng = np.random.default_rng(case.seed + 7919)
    fs = 1.0 / (t[1] - t[0])
    w = rng.standard_normal(len(t))
    wg, zg = 2 * np.pi * rng.uniform(1.5, 4.0), 0.6
    b, a = signal.bilinear([2 * zg * wg, wg ** 2], [1.0, 2 * zg * wg, wg ** 2], fs)
    x = signal.lfilter(b, a, w)
    x = signal.sosfilt(signal.butter(2, [0.3, case.band_hz], btype="band", fs=fs, output="sos"), x)
    T = t[-1]
    if case.envelope == "early":
        env = np.clip(t / (0.05 * T), 0, 1) * np.exp(-np.clip(t - 0.3 * T, 0, None) / (0.08 * T))
    elif case.envelope == "late":
        env = np.clip((t - 0.55 * T) / (0.1 * T), 0, 1) ** 2
        env = np.maximum(env, 0.02)
    else:
        env = np.clip(t / (0.05 * T), 0, 1)
    x *= env
    return x * case.pga_mps2 / np.max(np.abs(x))


class _Command:
    """The command sent (piecewise-constant) and the one reaching the damper after delay."""

    def __init__(self, case: Case, rng: np.random.Generator) -> None:
        self.case = case
        self.rng = rng
        self.times: list[float] = [0.0]
        self.values: list[float] = [0.0]

    def sent_at(self, t: float) -> float:
        i = bisect.bisect_right(self.times, t) - 1
        return self.values[max(i, 0)]

    def applied_at(self, t: float) -> float:
        return self.sent_at(t - self.case.actuator_delay_s) if t >= self.case.actuator_delay_s else 0.0


def _chunk_edges(case: Case, rng: np.random.Generator, n_out: int, m: int) -> np.ndarray:
    """Command-change instants as fine-grid sample indices (on output samples, where a DAQ would act)."""
    if case.command == "bang_bang":
        step = max(1, round(0.02 * case.rate_hz))
        edges = list(range(0, n_out, step))
    else:
        edges = [0]
        while edges[-1] < n_out:
            edges.append(edges[-1] + max(1, round(rng.uniform(0.1, 0.4) * case.rate_hz)))
        edges = edges[:-1]
    return np.array([*edges, n_out]) * m


def simulate(case: Case) -> dict[str, np.ndarray]:
    """Integrate the case on a fine grid, filter, decimate to the output rate, add noise."""
    rng = np.random.default_rng(case.seed)
    fr = case.frame
    M, K, C = _matrices(fr)
    n = len(fr.masses_kg)
    app = fr.appendage
    if app is not None:
        fl, ma, hz, za = app
        ka, ca = ma * (2 * np.pi * hz) ** 2, 2 * za * ma * 2 * np.pi * hz
        M = np.pad(M, ((0, 1), (0, 1)))
        M[n, n] = ma
        K, C = np.pad(K, ((0, 1), (0, 1))), np.pad(C, ((0, 1), (0, 1)))
        for X, v in ((K, ka), (C, ca)):
            X[fl - 1, fl - 1] += v
            X[n, n] += v
            X[fl - 1, n] -= v
            X[n, fl - 1] -= v
    nd = M.shape[0]
    Minv = np.linalg.inv(M)
    Klin = K.copy()
    if fr.softening_d0_m is not None:  # the frame's stories go through story_forces; the appendage stays linear
        Klin = K - np.pad(_matrices(replace(fr, appendage=None))[1], ((0, nd - n), (0, nd - n)))
    m = max(1, int(round(FINE_RATE_HZ / case.rate_hz)))
    fine_hz = case.rate_hz * m
    n_out = int(round(case.seconds * case.rate_hz))
    t_f = np.arange(n_out * m) / fine_hz
    ag = ground_motion(case, t_f)
    cmd = _Command(case, rng)
    p = NOMINAL_DAMPER
    s = case.damper_story
    n_state = 2 * nd + 2

    def story_forces(u: np.ndarray) -> np.ndarray:
        """Restoring force vector of the main frame's stories (softening when asked)."""
        d = u[:n] - np.concatenate([[0.0], u[: n - 1]])
        k = np.asarray(fr.k_N_per_m)
        fs_ = k * d if fr.softening_d0_m is None else k * np.asarray(fr.softening_d0_m) * np.tanh(
            d / np.asarray(fr.softening_d0_m))
        out = np.zeros(nd)
        out[:n] += fs_
        out[: n - 1] -= fs_[1:]
        return out

    def parts(t: float, y: np.ndarray, u_cmd: float) -> tuple[np.ndarray, float, float, float]:
        """Relative floor accelerations, damper force, ground acceleration, applied command."""
        u, v, z, ue = y[:nd], y[nd:2 * nd], y[2 * nd], y[2 * nd + 1]
        x = min(max(t * fine_hz, 0.0), len(ag) - 1.000001)
        i = int(x)
        g = float(ag[i] + (ag[i + 1] - ag[i]) * (x - i))
        u_eff = ue if case.actuator_lag_s > 0 else u_cmd
        f = 0.0
        if case.damper is not None:
            dv = v[s - 1] - (v[s - 2] if s >= 2 else 0.0)
            f = -damper_law(case.damper, p, dv, u_eff, z)
        load = np.zeros(nd)
        load[s - 1] += f
        if s >= 2:
            load[s - 2] -= f
        rest = (Klin @ u if fr.softening_d0_m is None else story_forces(u) + Klin @ u)
        acc_rel = Minv @ (load - rest - C @ v) - g
        return acc_rel, f, g, u_cmd

    def rhs(t: float, y: np.ndarray) -> np.ndarray:
        u_cmd = cmd.applied_at(t) if case.actuator_delay_s > 0 else cmd.values[-1]  # constant over a chunk
        acc_rel, _, _, _ = parts(t, y, u_cmd)
        v = y[nd:2 * nd]
        dv = v[s - 1] - (v[s - 2] if s >= 2 else 0.0)
        z = y[2 * nd]
        dz = DAHL_SIGMA_PER_M * (dv - abs(dv) * z) if case.damper == "dahl" else 0.0
        due = (u_cmd - y[2 * nd + 1]) / case.actuator_lag_s if case.actuator_lag_s > 0 else 0.0
        return np.concatenate([v, acc_rel, [dz, due]])

    edges = _chunk_edges(case, rng, n_out, m)
    y = np.zeros(n_state)
    Y = np.zeros((len(t_f), n_state))
    for i0, i1 in zip(edges[:-1], edges[1:], strict=True):
        _set_command(case, cmd, float(t_f[i0]), y, nd, s, rng)
        t_eval = t_f[i0:i1 + 1] if i1 < len(t_f) else np.append(t_f[i0:], t_f[-1] + 1.0 / fine_hz)
        sol = solve_ivp(rhs, (t_eval[0], t_eval[-1]), y, t_eval=t_eval, method="RK45", rtol=1e-7, atol=1e-10,
                        max_step=MAX_STEP_S)
        Y[i0:i1] = sol.y.T[:-1]
        y = sol.y[:, -1]
    return _sensors(case, t_f, Y, parts, cmd, m, n, nd)


def _set_command(case: Case, cmd: _Command, t: float, y: np.ndarray, nd: int, s: int,
                 rng: np.random.Generator) -> None:
    if case.command == "none" or case.damper is None:
        value = 0.0
    elif case.command == "bang_bang":  # full command while the damper's story moves fast, none otherwise
        v = y[nd:2 * nd]
        dv = v[s - 1] - (v[s - 2] if s >= 2 else 0.0)
        value = CMD_MAX_V if abs(dv) > 0.02 else 0.0
    else:
        value = float(rng.choice([0.0, 0.3, 0.6, 0.9, CMD_MAX_V]))
    cmd.times.append(t)
    cmd.values.append(value)


def _sensors(case: Case, t_f: np.ndarray, Y: np.ndarray, parts, cmd: _Command, m: int, n: int,
             nd: int) -> dict[str, np.ndarray]:
    acc = np.zeros((len(t_f), n))
    force = np.zeros(len(t_f))
    ground = np.zeros(len(t_f))
    sent = np.zeros(len(t_f))
    for i, t in enumerate(t_f):
        a_rel, f, g, _ = parts(float(t), Y[i], cmd.applied_at(float(t)))
        acc[i] = a_rel[:n] + g
        force[i], ground[i] = f, g
        sent[i] = cmd.sent_at(float(t))
    fine_hz = case.rate_hz * m
    raw = {"ground_accel_mps2": ground}
    for j in range(n):
        raw[f"accel_{j + 1}_mps2"] = acc[:, j]
    if case.columns == "all":
        for j in range(n):
            raw[f"disp_{j + 1}_m"] = Y[:, j]
    if case.damper is not None and case.columns in ("all", "no_force"):
        if case.columns == "all":
            raw["damper_A_force_N"] = force
        raw["damper_A_cmd_V"] = sent
    if case.sensor is not None:
        kind, col, value = case.sensor
        x = raw[col]
        if kind == "gain":
            raw[col] = x * value
        elif kind == "bias":
            raw[col] = x + value
        else:
            raw[col] = np.interp(t_f - value, t_f, x, left=x[0])
    aa = signal.butter(4, 0.4 * case.rate_hz, fs=fine_hz, output="sos")
    rng = np.random.default_rng(case.seed + 104729)
    out = {"time_s": t_f[::m].copy()}
    for c, x in raw.items():
        y = signal.sosfilt(aa, x)[::m] if m > 1 else x.copy()
        if case.noise > 0:
            y = y + case.noise * float(np.std(y)) * rng.standard_normal(len(y))
        out[c] = y
    return out
