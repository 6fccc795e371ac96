"""The model a diagnosis simulates: the nominal system plus optional extensions, run fast on measured inputs.

When every damper's force is measured, the structure is driven by those forces (a linear state-space
run), so structure errors show in the accelerations and damper errors only in the force channels
(the damper model is then run on the simulated motion and the measured commands). Otherwise the
structure and the Bouc-Wen dampers are stepped together on the measured commands, in one compiled
loop built from the plant's own kernels, so the model cannot differ from the plant by construction.

Holds: the ground acceleration is a sampled continuous signal, interpolated linearly (FOH) as in
the plant; measured damper forces are held over a step (ZOH) by default because the plant and the
HIL runtime compute the force once per tick; ``force_hold="foh"`` suits a continuous load cell
sampled coarsely (a ZOH there would add half a step of delay that a diagnosis would then "find").
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from numba import njit

import sim_plant.mr_damper as _damper_module
import sim_plant.plant as _plant_module
from analysis.diagnose.static_damper import ViscousCoulombDamper
from analysis.measured_data import MeasuredData
from core.errors import DataError
from sim_plant.effects import n_main_floors
from sim_plant.mr_damper import BoucWenParams, bw_prescribed
from sim_plant.plant import (
    StatelessDamper,
    System,
    linear_output,
    linear_step,
    plant_advance,
    plant_outputs,
    tie_cache_to_sources,
)
from sim_plant.small_expm import small_expm
from sim_plant.structure import ShearBuilding


@dataclass(frozen=True)
class SensorMap:
    """What a sensor reads given the truth: gain x truth(t - delay) + bias."""

    gain: float = 1.0
    bias: float = 0.0
    delay_s: float = 0.0


@dataclass(frozen=True)
class Variant:
    """The nominal model with extensions; every field at its default is the nominal model itself."""

    structure: ShearBuilding
    dampers: tuple[BoucWenParams | StatelessDamper, ...]
    ground_scale: float = 1.0
    actuator_delay_s: tuple[float, ...] = ()
    actuator_lag_s: tuple[float, ...] = ()
    sensors: dict[str, SensorMap] = field(default_factory=dict)
    #: softening per main story, story force k d / sqrt(1 + b d^2), b in 1/m^2 (empty: linear stories)
    softening_per_m2: tuple[float, ...] = ()

    def with_(self, **changes: Any) -> Variant:
        return replace(self, **changes)


@dataclass
class Context:
    """Measured data with the system they are diagnosed against, and what each run needs."""

    system: System
    data: MeasuredData
    force_hold: str = "zoh"

    def __post_init__(self) -> None:
        names = self.system.damper_names
        self.forced = bool(names) and all(n in self.data.force_N for n in names)
        self.has_cmd = bool(names) and all(n in self.data.cmd_V for n in names)
        if names and not self.forced and not self.has_cmd:
            lacking = [n for n in names if n not in self.data.force_N and n not in self.data.cmd_V] or [
                n for n in names if n not in self.data.cmd_V]
            raise DataError(f"system {self.system.name} has dampers {', '.join(names)} but the data lack "
                            + ", ".join(f"damper_{n}_force_N and damper_{n}_cmd_V" for n in lacking)
                            + "; give every damper's measured force or the commands sent, or diagnose against "
                            "a system with the dampers the rig had")
        self.dt_s = self.data.dt_s
        if abs(self.dt_s - self.system.dt_s) > 1e-9:
            self.system = self.system.replace(dt_s=self.dt_s)
        self.ground = self.data.ground_accel_mps2
        self.force = np.column_stack([self.data.force_N[n] for n in names]) if self.forced else None
        n = len(self.ground)
        sent = (np.column_stack([self.data.cmd_V[nm] for nm in names]) if self.has_cmd
                else np.zeros((n, len(names))))
        d = self.system.command_delay_ticks
        self.cmd_sent = sent
        self.cmd_arriving = np.vstack([np.zeros((d, sent.shape[1])), sent[: n - d]]) if d else sent.copy()
        self.channels = channel_names(self)

    def nominal(self) -> Variant:
        return Variant(self.system.structure, tuple(s.model for s in self.system.dampers),
                       actuator_delay_s=(0.0,) * self.system.n_dampers,
                       actuator_lag_s=(0.0,) * self.system.n_dampers)

    def measured(self, n: int | None = None) -> dict[str, np.ndarray]:
        cols = self.data.columns()
        return {c: cols[c][:n] for c in self.channels}


def channel_names(ctx: Context) -> list[str]:
    """The response channels compared: floor accelerations, displacements, damper forces."""
    n = ctx.data.n_floors
    names = [f"accel_{j}_mps2" for j in range(1, n + 1)]
    if ctx.data.disp_m is not None:
        names += [f"disp_{j}_m" for j in range(1, n + 1)]
    if ctx.forced and ctx.has_cmd:
        names += [f"damper_{d}_force_N" for d in ctx.system.damper_names]
    return names


# ----------------------------------------------------------------------------------------------
# Discretization with first-order hold on every input (or ZOH on the forces).


#: discretize's (Ad, Bg0, Bg1, Bf0, Bf1, Ca, Da)
DiscreteModel = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]


def discretize(structure: ShearBuilding, stories: tuple[int, ...], dt_s: float, force_hold: str) -> DiscreteModel:
    """(Ad, Bg0, Bg1, Bf0, Bf1, Ca, Da): x[k+1] = Ad x + Bg0 g[k] + Bg1 g[k+1] + Bf0 f[k] + Bf1 f[k+1]."""
    cm = structure.continuous(stories)
    ns = cm.A.shape[0]
    B = np.hstack([cm.Bg, cm.Bf])
    nu = B.shape[1]
    big = np.zeros((ns + 2 * nu, ns + 2 * nu))
    big[:ns, :ns] = cm.A * dt_s
    big[:ns, ns:ns + nu] = B * dt_s
    big[ns:ns + nu, ns + nu:] = np.eye(nu)
    E = small_expm(big)
    Ad, G0, G1 = E[:ns, :ns], E[:ns, ns:ns + nu], E[:ns, ns + nu:]
    B0, B1 = G0 - G1, G1
    if force_hold == "zoh":
        B0 = np.hstack([B0[:, :1], G0[:, 1:]])
        B1 = np.hstack([B1[:, :1], np.zeros((ns, nu - 1))])
    return (np.ascontiguousarray(Ad), B0[:, 0].copy(), B1[:, 0].copy(), np.ascontiguousarray(B0[:, 1:]),
            np.ascontiguousarray(B1[:, 1:]), np.ascontiguousarray(cm.Ca), np.ascontiguousarray(cm.Da))


@njit(cache=True)
def _linear_run(Ad: np.ndarray, Bg0: np.ndarray, Bg1: np.ndarray, Bf0: np.ndarray, Bf1: np.ndarray, Ca: np.ndarray,
                Da: np.ndarray, ag: np.ndarray, f: np.ndarray, acc: np.ndarray, xs: np.ndarray) -> None:
    N = ag.shape[0]
    ns = Ad.shape[0]
    nd = f.shape[1]
    na = Ca.shape[0]
    x = np.zeros(ns)
    nx = np.zeros(ns)
    for k in range(N):
        for i in range(na):
            s = 0.0
            for c in range(ns):
                s += Ca[i, c] * x[c]
            for j in range(nd):
                s += Da[i, j] * f[k, j]
            acc[k, i] = s
        for c in range(ns):
            xs[k, c] = x[c]
        if k + 1 < N:
            for r in range(ns):
                s = Bg0[r] * ag[k] + Bg1[r] * ag[k + 1]
                for c in range(ns):
                    s += Ad[r, c] * x[c]
                for j in range(nd):
                    s += Bf0[r, j] * f[k, j] + Bf1[r, j] * f[k + 1, j]
                nx[r] = s
            for r in range(ns):
                x[r] = nx[r]


@njit(cache=True)
def _coupled_run(Ad: np.ndarray, Bg0: np.ndarray, Bg1: np.ndarray, Bf: np.ndarray, Ca: np.ndarray, Da: np.ndarray,
                 dpar: np.ndarray, story: np.ndarray, nsub: np.ndarray, ag: np.ndarray, cmd: np.ndarray, dt: float,
                 acc: np.ndarray, xs: np.ndarray, force: np.ndarray) -> None:
    """The plant's own kernels stepped over a whole record (one rig, Bouc-Wen dampers only)."""
    N = ag.shape[0]
    ns = Ad.shape[0]
    nd = story.shape[0]
    na = Ca.shape[0]
    x = np.zeros((1, ns))
    dst = np.zeros((1, nd, 3))
    mask = np.ones(nd, dtype=np.uint8)
    fext = np.zeros((1, nd))
    f = np.zeros((1, nd))
    a = np.zeros((1, na))
    d = np.zeros((1, na))
    c = np.zeros((1, nd))
    work = np.zeros(ns)
    for k in range(N):
        plant_outputs(x, dst, dpar, story, mask, fext, Ca, Da, f, a, d)
        for i in range(na):
            acc[k, i] = a[0, i]
        for r in range(ns):
            xs[k, r] = x[0, r]
        for j in range(nd):
            force[k, j] = f[0, j]
            c[0, j] = cmd[k, j]
        if k + 1 < N:
            plant_advance(x, dst, dpar, story, mask, f, Ad, Bg0, Bg1, Bf, ag[k], ag[k + 1], c, dt, nsub, work)


# ----------------------------------------------------------------------------------------------


def applied_commands(ctx: Context, v: Variant, n: int) -> np.ndarray:
    """Commands at the drivers: sent, delayed by the loop (command_delay_ticks), then actuator delay/lag."""
    cmd = ctx.cmd_arriving[:n].copy()
    for j in range(cmd.shape[1]):
        dly = v.actuator_delay_s[j] if j < len(v.actuator_delay_s) else 0.0
        if dly > 0:
            t = np.arange(n) * ctx.dt_s
            cmd[:, j] = np.interp(t - dly, t, cmd[:, j], left=0.0)
        tau = v.actuator_lag_s[j] if j < len(v.actuator_lag_s) else 0.0
        if tau > 0:
            cmd[:, j] = _first_order(cmd[:, j], float(np.exp(-ctx.dt_s / tau)))
    return cmd


@njit(cache=True)
def _first_order(u: np.ndarray, a: float) -> np.ndarray:
    y = np.empty_like(u)
    prev = 0.0
    for k in range(u.shape[0]):
        prev = a * prev + (1.0 - a) * u[k]
        y[k] = prev
    return y


def damper_force(model: BoucWenParams | StatelessDamper, drift_m: np.ndarray, vel_mps: np.ndarray,
                 cmd_V: np.ndarray, dt_s: float) -> np.ndarray:
    """A damper model's force (on the floor above, N) for a prescribed motion and applied command."""
    if isinstance(model, BoucWenParams):
        return bw_prescribed(model.packed(), np.ascontiguousarray(drift_m * 100.0),
                             np.ascontiguousarray(vel_mps * 100.0), np.ascontiguousarray(cmd_V), dt_s,
                             model.substeps)
    return np.asarray(model.force_N(drift_m, vel_mps, cmd_V), dtype=float)


def predict(ctx: Context, v: Variant, n: int | None = None) -> dict[str, np.ndarray]:
    """What the sensors would read under variant v, for the first n samples of the record."""
    n = len(ctx.ground) if n is None else n
    ag = np.ascontiguousarray(ctx.ground[:n] * v.ground_scale)
    stories = ctx.system.stories
    cmd = applied_commands(ctx, v, n) if stories else np.zeros((n, 0))
    n_all = v.structure.n_floors
    acc = np.zeros((n, n_all))
    xs = np.zeros((n, 2 * n_all))
    out: dict[str, np.ndarray] = {}
    if ctx.forced or not stories:
        f = ctx.force[:n] if ctx.force is not None else np.zeros((n, 0))
        if any(a > 0 for a in v.softening_per_m2):
            _softening_loop(ctx, v, ag, np.ascontiguousarray(f), acc, xs)
        else:
            mats = discretize(v.structure, stories, ctx.dt_s, ctx.force_hold)
            _linear_run(*mats, ag, np.ascontiguousarray(f), acc, xs)
        for j, name in enumerate(ctx.system.damper_names):
            drift, vel = _story_motion(xs, stories[j], n_all)
            out[f"damper_{name}_force_N"] = damper_force(v.dampers[j], drift, vel, cmd[:, j], ctx.dt_s)
    elif len(bouc_wen := [m for m in v.dampers if isinstance(m, BoucWenParams)]) == len(v.dampers):
        Ad, Bg0, Bg1, Bf0, _, Ca, Da = discretize(v.structure, stories, ctx.dt_s, "zoh")
        dpar = np.stack([m.packed() for m in bouc_wen])
        nsub = np.array([m.substeps for m in bouc_wen], dtype=np.int64)
        force = np.zeros((n, len(stories)))
        _coupled_run(Ad, Bg0, Bg1, Bf0, Ca, Da, dpar, np.array(stories, dtype=np.int64),
                     nsub, ag, np.ascontiguousarray(cmd), ctx.dt_s, acc, xs, force)
    elif len(static := [m for m in v.dampers if isinstance(m, ViscousCoulombDamper)]) == len(v.dampers):
        _viscous_coulomb_loop(ctx, v, static, ag, cmd, acc, xs)
    else:
        _stateless_loop(ctx, v, ag, cmd, acc, xs)
    nf = n_main_floors(v.structure)
    for j in range(nf):
        out[f"accel_{j + 1}_mps2"] = acc[:, j]
        out[f"disp_{j + 1}_m"] = xs[:, j]
    return {c: _sense(out[c], v.sensors.get(c), ctx.dt_s) for c in ctx.channels if c in out}


def simulated_motion(ctx: Context, v: Variant, n: int | None) -> list[tuple[np.ndarray, np.ndarray]]:
    """(drift m, drift velocity m/s) at each damper from the structure driven by the measured forces."""
    n = len(ctx.ground) if n is None else n
    n_all = v.structure.n_floors
    acc, xs = np.zeros((n, n_all)), np.zeros((n, 2 * n_all))
    f = ctx.force[:n] if ctx.force is not None else np.zeros((n, len(ctx.system.stories)))
    mats = discretize(v.structure, ctx.system.stories, ctx.dt_s, ctx.force_hold)
    _linear_run(*mats, np.ascontiguousarray(ctx.ground[:n] * v.ground_scale), np.ascontiguousarray(f), acc, xs)
    return [_story_motion(xs, s, n_all) for s in ctx.system.stories]


def _story_motion(xs: np.ndarray, story: int, n_all: int) -> tuple[np.ndarray, np.ndarray]:
    lo = xs[:, story - 2] if story >= 2 else 0.0
    lov = xs[:, n_all + story - 2] if story >= 2 else 0.0
    return xs[:, story - 1] - lo, xs[:, n_all + story - 1] - lov


#: substep of the static-damper loop: the damper force is held over a substep, so it must be short
STATIC_SUBSTEP_S = 2.5e-4


def _viscous_coulomb_loop(ctx: Context, v: Variant, dampers: list[ViscousCoulombDamper], ag: np.ndarray,
                          cmd: np.ndarray, acc: np.ndarray, xs: np.ndarray) -> None:
    """Static viscous+Coulomb dampers stepped with the structure in one compiled loop (substeps, force held)."""
    nsub = max(1, int(np.ceil(ctx.dt_s / STATIC_SUBSTEP_S - 1e-9)))
    Ad, Bg0, Bg1, Bf0, _, Ca, Da = discretize(v.structure, ctx.system.stories, ctx.dt_s / nsub, "zoh")
    par = np.array([[m.c0_Ns_per_m, m.c1_Ns_per_mV, m.f0_N, m.f1_N_per_V, m.k_N_per_m, m.v0_mps]
                    for m in dampers])
    _static_run(Ad, Bg0, Bg1, Bf0, Ca, Da, par, np.array(ctx.system.stories, dtype=np.int64), nsub, ag,
                np.ascontiguousarray(cmd), acc, xs)


@njit(cache=True)
def _static_forces(x: np.ndarray, par: np.ndarray, story: np.ndarray, cmd_row: np.ndarray, n_all: int,
                   f: np.ndarray) -> None:
    for j in range(story.shape[0]):
        s = story[j]
        d = x[s - 1] - (x[s - 2] if s >= 2 else 0.0)
        vv = x[n_all + s - 1] - (x[n_all + s - 2] if s >= 2 else 0.0)
        u = max(cmd_row[j], 0.0)
        f[j] = -((par[j, 0] + par[j, 1] * u) * vv + (par[j, 2] + par[j, 3] * u) * np.tanh(vv / par[j, 5])
                 + par[j, 4] * d)


@njit(cache=True)
def _static_run(Ad: np.ndarray, Bg0: np.ndarray, Bg1: np.ndarray, Bf: np.ndarray, Ca: np.ndarray, Da: np.ndarray,
                par: np.ndarray, story: np.ndarray, nsub: int, ag: np.ndarray, cmd: np.ndarray, acc: np.ndarray,
                xs: np.ndarray) -> None:
    N = ag.shape[0]
    ns = Ad.shape[0]
    n_all = ns // 2
    nd = story.shape[0]
    na = Ca.shape[0]
    x = np.zeros(ns)
    nx = np.zeros(ns)
    f = np.zeros(nd)
    for k in range(N):
        _static_forces(x, par, story, cmd[k], n_all, f)
        for i in range(na):
            acc[k, i] = linear_output(Ca, Da, x, f, i)
        for c in range(ns):
            xs[k, c] = x[c]
        if k + 1 == N:
            break
        for q in range(nsub):
            g0 = ag[k] + (ag[k + 1] - ag[k]) * q / nsub
            g1 = ag[k] + (ag[k + 1] - ag[k]) * (q + 1) / nsub
            if q > 0:
                _static_forces(x, par, story, cmd[k], n_all, f)
            linear_step(Ad, Bg0, Bg1, Bf, x, g0, g1, f, nx)
            for r in range(ns):
                x[r] = nx[r]


def _softening_loop(ctx: Context, v: Variant, ag: np.ndarray, f: np.ndarray, acc: np.ndarray,
                    xs: np.ndarray) -> None:
    """Structure with softening stories, driven by the ground and the measured forces (substeps)."""
    nsub = max(1, int(np.ceil(ctx.dt_s / STATIC_SUBSTEP_S - 1e-9)))
    n = n_main_floors(v.structure)
    stories = tuple(ctx.system.stories) + tuple(range(1, n + 1))
    Ad, Bg0, Bg1, Bf0, _, Ca, Da = discretize(v.structure, stories, ctx.dt_s / nsub, "zoh")
    k = np.asarray(v.structure.story_stiffness_N_per_m[:n], dtype=float)
    a = np.zeros(n)
    a[: len(v.softening_per_m2)] = v.softening_per_m2[:n]
    _softening_run(Ad, Bg0, Bg1, Bf0, Ca, Da, np.column_stack([k, a]), nsub, ag, f, acc, xs)


@njit(cache=True)
def _softening_run(Ad: np.ndarray, Bg0: np.ndarray, Bg1: np.ndarray, Bf: np.ndarray, Ca: np.ndarray, Da: np.ndarray,
                   kb: np.ndarray, nsub: int, ag: np.ndarray, f: np.ndarray, acc: np.ndarray, xs: np.ndarray) -> None:
    N = ag.shape[0]
    ns = Ad.shape[0]
    nd = f.shape[1]
    n = kb.shape[0]
    na = Ca.shape[0]
    x = np.zeros(ns)
    nx = np.zeros(ns)
    u = np.zeros(nd + n)
    for k in range(N):
        for q in range(nsub):
            for j in range(nd):
                f1 = f[k + 1, j] if k + 1 < N else f[k, j]
                u[j] = f[k, j] + (f1 - f[k, j]) * q / nsub
            for s in range(n):
                d = x[s] - (x[s - 1] if s >= 1 else 0.0)
                # the story resists k d / sqrt(1 + b d^2), less than k d: the difference pushes along the drift
                u[nd + s] = kb[s, 0] * d * (1.0 - 1.0 / np.sqrt(1.0 + kb[s, 1] * d * d))
            if q == 0:
                for i in range(na):
                    acc[k, i] = linear_output(Ca, Da, x, u, i)
                for c in range(ns):
                    xs[k, c] = x[c]
            if k + 1 == N:
                break
            g0 = ag[k] + (ag[k + 1] - ag[k]) * q / nsub
            g1 = ag[k] + (ag[k + 1] - ag[k]) * (q + 1) / nsub
            linear_step(Ad, Bg0, Bg1, Bf, x, g0, g1, u, nx)
            for r in range(ns):
                x[r] = nx[r]


def peak_drifts_m(ctx: Context, v: Variant) -> np.ndarray:
    """Peak story drift of each main story under variant v (linear structure on the measured inputs)."""
    n = len(ctx.ground)
    n_all = v.structure.n_floors
    acc, xs = np.zeros((n, n_all)), np.zeros((n, 2 * n_all))
    f = ctx.force if ctx.forced else np.zeros((n, 0))
    stories = ctx.system.stories if ctx.forced else ()
    _linear_run(*discretize(v.structure, stories, ctx.dt_s, ctx.force_hold),
                np.ascontiguousarray(ctx.ground * v.ground_scale), np.ascontiguousarray(f), acc, xs)
    nm = n_main_floors(v.structure)
    u = xs[:, :nm]
    d = u - np.hstack([np.zeros((n, 1)), u[:, :-1]])
    return np.max(np.abs(d), axis=0)


def _stateless_loop(ctx: Context, v: Variant, ag: np.ndarray, cmd: np.ndarray, acc: np.ndarray,
                    xs: np.ndarray) -> None:
    """Static (FIS) dampers without measured forces: a per-tick loop (slow, but rarely needed)."""
    from sim_plant.plant import DamperSlot, SimulatedPlant

    slots = tuple(DamperSlot(s.name, s.story, m, s.source) for s, m in zip(ctx.system.dampers, v.dampers,
                                                                           strict=True))
    plant = SimulatedPlant(ctx.system.replace(structure=v.structure, dampers=slots))
    for k in range(len(ag)):
        a, _, _ = plant.outputs(cmd[k][None, :])
        acc[k] = a[0]
        xs[k] = plant.x[0]
        if k + 1 < len(ag):
            plant.advance(ag[k], ag[k + 1], cmd[k][None, :])


def _sense(x: np.ndarray, sm: SensorMap | None, dt_s: float) -> np.ndarray:
    if sm is None:
        return x
    if sm.delay_s > 0:
        t = np.arange(len(x)) * dt_s
        x = np.interp(t - sm.delay_s, t, x, left=x[0])
    return sm.gain * x + sm.bias




# these kernels inline the plant's steps: key their numba cache on its sources too, or an edit to
# plant.py / mr_damper.py would leave them running the old compiled step.
tie_cache_to_sources((_coupled_run, _static_run, _softening_run),
                     (sys.modules[__name__], _plant_module, _damper_module))
