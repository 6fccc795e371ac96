"""Damper models for the diagnosis: a static stand-in for the FIS model, and a Bouc-Wen replacement.

The thesis simulated with a static FIS damper model (force from displacement, velocity and voltage:
no current-driver dynamics, hysteresis only through the velocity input) trained on data from the
real, hysteretic damper. Until the project's FIS model lands, ``ViscousCoulombDamper`` stands in for
it: a static model of the same kind, fitted by linear least squares to characterization data from
the Bouc-Wen truth damper. The ``damper_model`` extension of a static model replaces it by a
Spencer-form Bouc-Wen model (hysteresis + first-order voltage dynamics) fitted to the measured force
(the candidate itself is built in ``candidates``; this module only knows damper models).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from analysis.diagnose.model import Context, damper_force, simulated_motion
from analysis.diagnose.static_damper import ViscousCoulombDamper
from core.errors import DataError
from sim_plant.mr_damper import BoucWenParams, bw_prescribed
from sim_plant.plant import DamperSlot, System


def characterization_data(model: BoucWenParams, dt_s: float = 0.001, seconds: float = 20.0,
                          seed: int = 3) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Random-displacement tests at constant commands 0, 0.2, ..., 1.2 V (the thesis's RD1 protocol)."""
    rng = np.random.default_rng(seed)
    xs, vs, us, fs = [], [], [], []
    n = int(seconds / dt_s)
    t = np.arange(n) * dt_s
    for volts in np.linspace(0.0, model.cmd_max_V, 7):
        x = np.zeros(n)
        for f_hz in rng.uniform(0.3, 6.0, 8):
            x += rng.uniform(0.5, 2.0) * np.sin(2 * np.pi * f_hz * t + rng.uniform(0, 2 * np.pi))
        x *= 0.02 / np.max(np.abs(x)) * np.minimum(1.0, t / 1.0)
        v = np.gradient(x, dt_s)
        u = np.full(n, volts)
        f = bw_prescribed(model.packed(), x * 100, v * 100, u, dt_s, model.substeps)
        keep = t > 2.0  # the voltage and hysteresis transients of the test start
        xs.append(x[keep])
        vs.append(v[keep])
        us.append(u[keep])
        fs.append(f[keep])
    return np.concatenate(xs), np.concatenate(vs), np.concatenate(us), np.concatenate(fs)


def fit_viscous_coulomb(model: BoucWenParams) -> ViscousCoulombDamper:
    """Least-squares static model of a Bouc-Wen damper (grid over v0, linear in the rest)."""
    x, v, u, f = characterization_data(model)
    best: tuple[float, np.ndarray, float] | None = None
    for v0 in (0.002, 0.005, 0.01, 0.02, 0.04):
        A = -np.column_stack([v, u * v, np.tanh(v / v0), u * np.tanh(v / v0), x])
        coef, *_ = np.linalg.lstsq(A, f, rcond=None)
        err = float(np.sum((A @ coef - f) ** 2))
        if best is None or err < best[0]:
            best = (err, coef, v0)
    if best is None:  # the loop above always runs
        raise DataError("viscous+Coulomb fit: no candidate v0 was tried")
    _, c, v0 = best
    c0, c1, f0, f1, k = (float(ci) for ci in c)
    return ViscousCoulombDamper(c0, c1, f0, f1, k, v0_mps=v0)


def standin_static_system(system: System) -> System:
    """system with every Bouc-Wen damper replaced by a fitted static model (the FIS stand-in)."""
    slots = tuple(DamperSlot(s.name, s.story, fit_viscous_coulomb(s.model), "fitted viscous+Coulomb (FIS stand-in)")
                  if isinstance(s.model, BoucWenParams) else s for s in system.dampers)
    return system.replace(dampers=slots, name=f"{system.name}_static")


# ----------------------------------------------------------------------------------------------

#: Bouc-Wen parameters the replacement fits (log scale around Spencer's values)
REPLACEMENT_PARAMS = ("force_scale", "alpha_a", "alpha_b", "c0a", "c0b", "c1a", "k0", "eta")


def spencer_start(ctx: Context, j: int) -> BoucWenParams:
    """Spencer's published shape, force scale matched to the measured force on the simulated motion."""
    base = BoucWenParams(cmd_max_V=1.2, model_voltage_max_V=2.25, controllable_fraction=1.0, name="fitted")
    drift, vel = simulated_motion(ctx, ctx.nominal(), None)[j]
    cmd = ctx.cmd_arriving[:, j]
    f_unit = damper_force(base, drift, vel, cmd, ctx.dt_s)
    f_meas = ctx.data.force_N[ctx.system.damper_names[j]]
    scale = float(np.dot(f_unit, f_meas) / max(np.dot(f_unit, f_unit), 1e-12))
    return dataclasses.replace(base, force_scale=max(scale, 1e-3))
