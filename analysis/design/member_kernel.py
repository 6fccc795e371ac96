"""The GA's whole-member kernel: each controller of a population steps the entire record in compiled code.

Why: the per-tick path (``SimulatedPlant(population=P)`` + ``PopulationFIS`` per tick) pays a few Python
calls per tick, and its FIS kernel is one thread. Here one ``prange`` iteration is one member: the plant
(``sim_plant.plant.member_sense`` / ``member_advance``, the same inline steps the passive runs use, so
there is one structure integrator and one damper law), the command delay ring, the optional observer,
the FIS and the J statistics, tick after tick, with nothing crossing into Python until the record ends.
Members are independent, so the result does not depend on the thread count.

Inputs (``ControllerLayout.sources``, the FIS JSON's ``source`` keys): ``accel:N`` the absolute
acceleration of floor N; ``drift:N`` / ``drift_vel:N`` story N's drift and drift velocity as estimated by
the steady-state Kalman filter of ``control.observer.FloorAccelObserver`` (its gain and matrices, computed
once per design, stepped by the runtime's own ``observe_step``), fed with this tick's accelerations and
measured damper forces; ``force:X`` damper X's
measured force. Outputs: Mamdani (min AND, min implication, max aggregation, centroid on the output grid,
exactly ``population_fis_eval``'s arithmetic) or zero-order Sugeno (weighted average of one constant per
rule; the middle of the range when nothing fires), optionally switched: the range's upper end when the
output is >= the threshold, else its lower end.

The centroid is the cost of a tick: the aggregate is built rule by rule over the whole grid (a loop the
compiler vectorizes) instead of grid point by grid point, and the antecedents cost one exp per rule (the
min of Gaussians is the Gaussian of the largest exponent). Both give the same numbers as the reference.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass

import numpy as np
from numba import njit, prange

from analysis.design.population_fis import ControllerLayout
from control import observer as observer_module
from control.observer import ObserverConfig, observe_step
from core.errors import ConfigError
from core.numba_cache import tie_cache_to_sources
from fis.compiled import trapezoid_weights
from sim_plant import mr_damper
from sim_plant import plant as plant_module
from sim_plant.mr_damper import BoucWenParams
from sim_plant.plant import System, member_advance, member_sense, member_stats

SOURCE_KINDS = ("accel", "drift", "drift_vel", "force")
_ACCEL, _DRIFT, _DRIFT_VEL, _FORCE = range(4)


def parse_source(text: str, system: System, where: str = "source") -> tuple[int, int]:
    """``accel:N`` / ``drift:N`` / ``drift_vel:N`` / ``force:X`` -> (kind code, 0-based index) on this system."""
    kind, sep, arg = text.strip().partition(":")
    if not sep or kind not in SOURCE_KINDS:
        raise ConfigError(f"{where} {text!r}: use accel:N, drift:N, drift_vel:N (N = 1..{system.n_floors}) "
                          f"or force:X (X = {', '.join(system.damper_names) or 'no damper'})")
    if kind == "force":
        if arg not in system.damper_names:
            raise ConfigError(f"{where} {text!r}: {system.name} has no damper {arg!r}; "
                              f"its dampers are {', '.join(system.damper_names) or 'none'}")
        return _FORCE, system.damper_names.index(arg)
    if not arg.isdigit() or not 1 <= int(arg) <= system.n_floors:
        what = "floors" if kind == "accel" else "stories"
        raise ConfigError(f"{where} {text!r}: {system.name} has {what} 1..{system.n_floors}")
    return SOURCE_KINDS.index(kind), int(arg) - 1


@dataclass(frozen=True)
class KernelSetup:
    """Everything of a (system, layout) the kernel needs besides the genes and the record."""

    src_kind: np.ndarray
    src_index: np.ndarray
    in_lo: np.ndarray
    in_hi: np.ndarray
    grid: np.ndarray
    w: np.ndarray
    wy: np.ndarray
    out_lo: np.ndarray
    out_hi: np.ndarray
    sugeno: bool
    obs: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]  # gain, Ad, Bf, Ca, Da
    use_obs: bool
    # Ad, Bg0, Bg1, Bf, Ca, Da, dpar, story, nsub, dt, delay
    plant: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray,
                 np.ndarray, float, int]


def kernel_setup(system: System, layout: ControllerLayout, n_grid: int,
                 observer_config: ObserverConfig | None = None) -> KernelSetup:
    """Arrays of the system's plant, the layout's sources, universes and output grid, and the observer."""
    if not all(d.is_bouc_wen for d in system.dampers):
        raise ConfigError(f"{system.name}: the member kernel steps Bouc-Wen dampers only; "
                          "a FIS damper model runs on the per-tick path")
    if layout.n_outputs != system.n_dampers:
        raise ConfigError(f"layout has {layout.n_outputs} outputs, {system.name} has {system.n_dampers} dampers")
    if n_grid < 3:
        raise ConfigError(f"n_grid={n_grid}: use at least 3 output grid points")
    codes = [parse_source(s, system, f"input {i + 1} source") for i, s in enumerate(layout.input_sources)]
    ranges = np.array(layout.ranges, dtype=float)
    lo, hi = layout.output_range
    y = np.linspace(lo, hi, n_grid)
    use_obs = any(k in (_DRIFT, _DRIFT_VEL) for k, _ in codes)
    ns, ny = 2 * system.n_floors, system.n_floors
    obs = (np.zeros((ns, ny)), np.zeros((ns, ns)), np.zeros((ns, system.n_dampers)), np.zeros((ny, ns)),
           np.zeros((ny, system.n_dampers)))
    if use_obs:
        from control.observer import FloorAccelObserver  # analysis may import control (a layer below)

        o = FloorAccelObserver(system, observer_config)
        gain, Ad, Bf, Ca, Da = (np.ascontiguousarray(a, dtype=float) for a in (o.gain, o.Ad, o.Bf, o.Ca, o.Da))
        obs = (gain, Ad, Bf, Ca, Da)
    dm = system.discrete()
    dpar = np.zeros((system.n_dampers, 19))
    nsub = np.ones(system.n_dampers, dtype=np.int64)
    for j, slot in enumerate(system.dampers):
        if not isinstance(slot.model, BoucWenParams):
            raise ConfigError(f"damper {slot.name}: the design kernel steps Bouc-Wen dampers only; give a system "
                             "whose dampers are Bouc-Wen models")
        dpar[j] = slot.model.packed()
        nsub[j] = slot.model.substeps
    c = np.ascontiguousarray  # what the kernel reads (dpar, the stories and nsub are made contiguous)
    stories = np.array(system.stories, dtype=np.int64)
    plant = (c(dm.Ad), c(dm.Bg0), c(dm.Bg1), c(dm.Bf), c(dm.Ca), c(dm.Da), dpar, stories, nsub, float(dm.dt_s),
             int(system.command_delay_ticks))
    n_out = layout.n_outputs
    w = trapezoid_weights(y)
    return KernelSetup(np.array([k for k, _ in codes], dtype=np.int64), np.array([i for _, i in codes], dtype=np.int64),
                       np.ascontiguousarray(ranges[:, 0]), np.ascontiguousarray(ranges[:, 1]),
                       np.ascontiguousarray(np.tile(y, (n_out, 1))), np.ascontiguousarray(np.tile(w, (n_out, 1))),
                       np.ascontiguousarray(np.tile(w * y, (n_out, 1))), np.full(n_out, lo), np.full(n_out, hi),
                       layout.output_form == "sugeno", obs, use_obs, plant)


@njit(cache=True, inline="always")
def _fis_outputs(params: np.ndarray, thr: np.ndarray, n_in: int, xin: np.ndarray, in_lo: np.ndarray, in_hi: np.ndarray,
                 sugeno: bool, table: np.ndarray, w: np.ndarray, wy: np.ndarray, out_lo: np.ndarray, out_hi: np.ndarray,
                 fire: np.ndarray, agg: np.ndarray, y: np.ndarray) -> None:
    """y[o] = the member's command o for inputs xin (saturated here); table (n_out, R, G) its output MFs."""
    R = params.shape[0]
    n_out = y.shape[0]
    G = w.shape[1]
    for r in range(R):
        e = 0.0  # the largest exponent: min over inputs of exp(-e_i) = exp(-max e_i)
        for i in range(n_in):
            v = xin[i]
            if v < in_lo[i]:
                v = in_lo[i]
            elif v > in_hi[i]:
                v = in_hi[i]
            d = v - params[r, i, 0]
            s = params[r, i, 1]
            ei = d * d / (2.0 * s * s)
            if ei > e:
                e = ei
        fire[r] = np.exp(-e)
    for o in range(n_out):
        mid = 0.5 * (out_lo[o] + out_hi[o])
        if sugeno:
            num = 0.0
            den = 0.0
            for r in range(R):
                num += fire[r] * params[r, n_in + o, 0]
                den += fire[r]
            val = num / den if den > 0.0 else mid
        else:
            for g in range(G):
                agg[g] = 0.0
            for r in range(R):
                fr = fire[r]
                if fr > 0.0:
                    for g in range(G):
                        m = min(fr, table[o, r, g])
                        agg[g] = max(agg[g], m)
            num = 0.0
            den = 0.0
            for g in range(G):
                num += wy[o, g] * agg[g]
                den += w[o, g] * agg[g]
            val = num / den if den > 0.0 else mid
        t = thr[o]
        if t == t:  # a threshold (NaN = the output itself)
            val = out_hi[o] if val >= t else out_lo[o]
        y[o] = val


@njit(cache=True, inline="always")
def _features(src_kind: np.ndarray, src_index: np.ndarray, a: np.ndarray, f: np.ndarray, xh: np.ndarray, n: int,
              xin: np.ndarray) -> None:
    for i in range(src_kind.shape[0]):
        k = src_kind[i]
        s = src_index[i]
        if k == 0:
            xin[i] = a[s]
        elif k == 3:
            xin[i] = f[s]
        else:
            base = 0 if k == 1 else n
            xin[i] = xh[base + s] - xh[base + s - 1] if s >= 1 else xh[base]


@njit(cache=True)
def _run_member(params: np.ndarray, thr: np.ndarray, src_kind: np.ndarray, src_index: np.ndarray, in_lo: np.ndarray,
                in_hi: np.ndarray, sugeno: bool, grid: np.ndarray, w: np.ndarray, wy: np.ndarray, out_lo: np.ndarray,
                out_hi: np.ndarray, L: np.ndarray, oAd: np.ndarray, oBf: np.ndarray, oCa: np.ndarray, oDa: np.ndarray,
                use_obs: bool, Ad: np.ndarray, Bg0: np.ndarray, Bg1: np.ndarray, Bf: np.ndarray, Ca: np.ndarray,
                Da: np.ndarray, dpar: np.ndarray, story: np.ndarray, nsub: np.ndarray, dt: float, delay: int,
                ag: np.ndarray, raw: np.ndarray, trace: np.ndarray) -> None:
    """One member over the whole record: raw (4,) = max over floors of peak/RMS drift and acceleration.

    Tick order as ``controller_problem.simulate_fis_population``: sense, compute the command from this
    tick's sensors (it acts from tick k + delay on, 0 V before), accumulate, step with the command due now.
    trace (N, nd) receives the command computed at each tick when it has rows.
    """
    R, V, _ = params.shape
    n_out = V - src_kind.shape[0]
    n_in = src_kind.shape[0]
    ns = Ad.shape[0]
    n = ns // 2
    nd = story.shape[0]
    G = grid.shape[1]
    table = np.empty((n_out, R, G))
    for o in range(n_out):
        for r in range(R):
            c = params[r, n_in + o, 0]
            s = params[r, n_in + o, 1]
            inv = 1.0 / (2.0 * s * s)
            for g in range(G):
                d = grid[o, g] - c
                table[o, r, g] = np.exp(-d * d * inv)
    x = np.zeros(ns)
    dst = np.zeros((nd, 3))
    f = np.zeros(nd)
    a = np.zeros(n)
    dr = np.zeros(n)
    work = np.zeros(ns)
    ring = np.zeros((max(delay, 1), nd))
    cmd = np.zeros(nd)
    y = np.zeros(nd)
    xin = np.zeros(n_in)
    fire = np.zeros(R)
    agg = np.zeros(G)
    pred = np.zeros(ns)
    xh = np.zeros(ns)
    innov = np.zeros(n)
    pk_d = np.zeros(n)
    ss_d = np.zeros(n)
    pk_a = np.zeros(n)
    ss_a = np.zeros(n)
    N = ag.shape[0]
    record = trace.shape[0] > 0
    for k in range(N):
        slot = k % delay if delay > 0 else 0
        if delay > 0:
            for j in range(nd):
                cmd[j] = ring[slot, j]
        member_sense(x, dst, dpar, story, Ca, Da, f, a, dr)
        if use_obs:
            observe_step(oCa, oDa, L, oAd, oBf, a, f, pred, xh, innov)  # the runtime observer's own step
        _features(src_kind, src_index, a, f, xh, n, xin)
        _fis_outputs(params, thr, n_in, xin, in_lo, in_hi, sugeno, table, w, wy, out_lo, out_hi, fire, agg, y)
        for j in range(nd):
            if delay > 0:
                ring[slot, j] = y[j]
            else:
                cmd[j] = y[j]
            if record:
                trace[k, j] = y[j]
        member_stats(dr, a, pk_d, ss_d, pk_a, ss_a)
        if k + 1 < N:
            member_advance(x, dst, dpar, story, Ad, Bg0, Bg1, Bf, f, ag[k], ag[k + 1], cmd, dt, nsub, work)
    raw[:] = 0.0
    for i in range(n):
        raw[0] = max(raw[0], pk_d[i])
        raw[1] = max(raw[1], pk_a[i])
        raw[2] = max(raw[2], np.sqrt(ss_d[i] / N))
        raw[3] = max(raw[3], np.sqrt(ss_a[i] / N))


@njit(cache=True, parallel=True)
def run_members(params: np.ndarray, thr: np.ndarray, src_kind: np.ndarray, src_index: np.ndarray, in_lo: np.ndarray,
                in_hi: np.ndarray, sugeno: bool, grid: np.ndarray, w: np.ndarray, wy: np.ndarray, out_lo: np.ndarray,
                out_hi: np.ndarray, L: np.ndarray, oAd: np.ndarray, oBf: np.ndarray, oCa: np.ndarray, oDa: np.ndarray,
                use_obs: bool, Ad: np.ndarray, Bg0: np.ndarray, Bg1: np.ndarray, Bf: np.ndarray, Ca: np.ndarray,
                Da: np.ndarray, dpar: np.ndarray, story: np.ndarray, nsub: np.ndarray, dt: float, delay: int,
                ag: np.ndarray, raw: np.ndarray, trace: np.ndarray) -> None:
    """Every member (params (P, R, V, 2), thr (P, n_out)) over the record ag; raw (P, 4), trace (P, N, nd) or empty."""
    P = params.shape[0]
    record = trace.shape[0] > 0
    no_trace = np.zeros((0, 0))
    for p in prange(P):
        tr = trace[p] if record else no_trace
        _run_member(params[p], thr[p], src_kind, src_index, in_lo, in_hi, sugeno, grid, w, wy, out_lo, out_hi,
                    L, oAd, oBf, oCa, oDa, use_obs, Ad, Bg0, Bg1, Bf, Ca, Da, dpar, story, nsub, dt, delay, ag,
                    raw[p], tr)


KERNELS = (_run_member, run_members)
# the plant's steps and the observer's are inlined
tie_cache_to_sources(KERNELS, (sys.modules[__name__], plant_module, mr_damper, observer_module))


def simulate_members(setup: KernelSetup, layout: ControllerLayout, X: np.ndarray, ag_mps2: np.ndarray,
                     trace: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Raw measures (P, 4) of every chromosome of X on the record, and (P, N, nd) commands if trace."""
    params = np.ascontiguousarray(layout.decode(X))
    params[..., 1] = np.maximum(params[..., 1], 1e-9)  # a zero sigma would divide by zero
    thr = np.ascontiguousarray(layout.thresholds(X))
    P = params.shape[0]
    ag = np.ascontiguousarray(ag_mps2, dtype=float)
    raw = np.zeros((P, 4))
    nd = layout.n_outputs
    tr = np.zeros((P, len(ag), nd)) if trace else np.zeros((0, 0, nd))
    Ad, Bg0, Bg1, Bf, Ca, Da, dpar, story, nsub, dt, delay = setup.plant
    run_members(params, thr, setup.src_kind, setup.src_index, setup.in_lo, setup.in_hi, setup.sugeno, setup.grid,
                setup.w, setup.wy, setup.out_lo, setup.out_hi, *setup.obs, setup.use_obs,
                Ad, Bg0, Bg1, Bf, Ca, Da, dpar, story, nsub, dt, delay, ag, raw, tr)
    return raw, tr
