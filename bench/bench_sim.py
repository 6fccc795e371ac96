"""Simulation speed: our compiled plant against scipy's solve_ivp at the same accuracy, same run.

1. Accuracy. The continuous coupled model (structure + Bouc-Wen + current driver, ground
   acceleration interpolated linearly, damper force continuous) is integrated tightly by a compiled
   classical RK4 at dt/64 (15.6 us; steps align with the ground samples, so each step is smooth),
   itself checked against solve_ivp DOP853 at rtol 1e-9 on the first seconds and against RK4 at
   dt/128 on the whole record. Errors are relative RMS errors of the story-1 drift and the damper
   force against it: ours (exact FOH/ZOH structure step at 1 ms with the force held over the step,
   Bouc-Wen substepped) and solve_ivp (RK45, the default method; RHS in plain Python/NumPy as a
   user writes it) from loose to tight tolerance; the loosest tolerance whose drift AND force errors
   are both at most ours is the peer.
2. Speed. Ours (the compiled passive path) and that peer each simulate the same passive-on record;
   the ratio is printed (target >= 20). For reference, the same peer with a numba-compiled RHS too.
3. Population. 200 passive runs of El Centro (31 s) stepped together (prange over 2 cores), against
   runs one at a time through the same kernel (20 timed, scaled to 200); target < 2 s for the 200.
4. Compile time. numba's first call in a fresh process with an empty cache, then with that cache.

Lines starting with ``SUMMARY`` are what bench/run_all.py collects.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
from numba import get_num_threads, njit
from scipy.integrate import solve_ivp

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from analysis.simulation import simulate, simulate_passive_population  # noqa: E402
from runtime.controllers import Passive  # noqa: E402
from sim_plant import mr_damper  # noqa: E402
from sim_plant.ground_motion import GroundMotion, load_record  # noqa: E402
from sim_plant.mr_damper import (  # noqa: E402
    P_A,
    P_BETA,
    P_ETA,
    P_FSCALE,
    P_GAMMA,
    P_K0,
    P_K1,
    P_N,
    P_VSCALE,
    _voltage_terms,
    _voltage_terms_py,
)
from sim_plant.plant import System, load_system, tie_cache_to_sources  # noqa: E402

TARGET_RATIO = 20.0
TARGET_POPULATION_S = 2.0
RTOL_SCAN = (1e-2, 5e-3, 2e-3, 1e-3, 7e-4, 5e-4, 3e-4, 2e-4, 1e-4, 5e-5, 2e-5, 1e-5)


class Coupled:
    """The continuous coupled model's arrays: x = [u (m), u' (m/s), then (y cm, z, u_V) per damper]."""

    def __init__(self, system: System, motion: GroundMotion, volts: float) -> None:
        cm = system.structure.continuous(system.stories)
        self.A, self.Bg, self.Bf = cm.A, np.ascontiguousarray(cm.Bg[:, 0]), np.ascontiguousarray(cm.Bf)
        self.p = np.stack([d.model.packed() for d in system.dampers])  # type: ignore[union-attr]
        self.story = np.array(system.stories, dtype=np.int64)
        self.u_target = np.maximum(volts * self.p[:, P_VSCALE], 0.0)
        self.ag, self.dt = motion.accel_mps2, motion.dt_s
        self.n, self.nd = system.n_floors, system.n_dampers
        self.x0 = np.zeros(2 * self.n + 3 * self.nd)


def python_rhs(c: Coupled) -> Callable[[float, np.ndarray], np.ndarray]:
    """The peer's right-hand side in plain Python/NumPy (what a solve_ivp user writes)."""
    n, ns, ag, dt, N = c.n, 2 * c.n, c.ag, c.dt, len(c.ag)

    def rhs(t: float, s: np.ndarray) -> np.ndarray:
        k = min(int(t / dt), N - 2)
        a = ag[k] + (ag[k + 1] - ag[k]) * (t / dt - k)
        out = np.empty_like(s)
        f = np.empty(c.nd)
        for j in range(c.nd):
            st, p = c.story[j], c.p[j]
            lo, lov = (s[st - 2], s[n + st - 2]) if st >= 2 else (0.0, 0.0)
            x, v = (s[st - 1] - lo) * 100.0, (s[n + st - 1] - lov) * 100.0
            y, z, u = s[ns + 3 * j: ns + 3 * j + 3]
            alpha, c0, c1 = _voltage_terms_py(p, u)
            ydot = (alpha * z + c0 * v + p[P_K0] * (x - y)) / (c0 + c1)
            w = v - ydot
            az = abs(z)
            zdot = -p[P_GAMMA] * abs(w) * z * az ** (p[P_N] - 1) - p[P_BETA] * w * az ** p[P_N] + p[P_A] * w
            out[ns + 3 * j: ns + 3 * j + 3] = ydot, zdot, -p[P_ETA] * (u - c.u_target[j])
            f[j] = -p[P_FSCALE] * (c1 * ydot + p[P_K1] * x)
        out[:ns] = c.A @ s[:ns] + c.Bg * a + c.Bf @ f
        return out

    return rhs


@njit(cache=True)
def _rhs_into(t, s, out, ag, dt, A, Bg, Bf, p, story, u_target, n, f_out):
    """The coupled model's derivative into out (and the damper forces into f_out), allocation-free."""
    N = ag.shape[0]
    k = min(int(t / dt), N - 2)
    a = ag[k] + (ag[k + 1] - ag[k]) * (t / dt - k)
    ns = 2 * n
    nd = story.shape[0]
    for j in range(nd):
        st = story[j]
        x = (s[st - 1] - (s[st - 2] if st >= 2 else 0.0)) * 100.0
        v = (s[n + st - 1] - (s[n + st - 2] if st >= 2 else 0.0)) * 100.0
        y, z, u = s[ns + 3 * j], s[ns + 3 * j + 1], s[ns + 3 * j + 2]
        alpha, c0, c1 = _voltage_terms(p[j], u)
        ydot = (alpha * z + c0 * v + p[j, P_K0] * (x - y)) / (c0 + c1)
        w = v - ydot
        az = abs(z)
        nn = p[j, P_N]
        zdot = -p[j, P_GAMMA] * abs(w) * z * az ** (nn - 1) - p[j, P_BETA] * w * az ** nn + p[j, P_A] * w
        out[ns + 3 * j], out[ns + 3 * j + 1] = ydot, zdot
        out[ns + 3 * j + 2] = -p[j, P_ETA] * (u - u_target[j])
        f_out[j] = -p[j, P_FSCALE] * (c1 * ydot + p[j, P_K1] * x)
    for r in range(ns):
        acc = Bg[r] * a
        for q in range(ns):
            acc += A[r, q] * s[q]
        for j in range(nd):
            acc += Bf[r, j] * f_out[j]
        out[r] = acc


@njit(cache=True)
def _rhs_nb(t, s, ag, dt, A, Bg, Bf, p, story, u_target, n, f_out):
    out = np.empty(s.shape[0])
    _rhs_into(t, s, out, ag, dt, A, Bg, Bf, p, story, u_target, n, f_out)
    return out


@njit(cache=True)
def _rk4(x0, ag, dt, A, Bg, Bf, p, story, u_target, n, m_sub, states):
    """Classical RK4, m_sub steps per sample interval; states[k] is the state at tick k."""
    f = np.zeros(story.shape[0])
    h = dt / m_sub
    m = x0.shape[0]
    s, tmp = x0.copy(), np.empty(m)
    k1, k2, k3, k4 = np.empty(m), np.empty(m), np.empty(m), np.empty(m)
    states[0] = s
    for k in range(ag.shape[0] - 1):
        for i in range(m_sub):
            t = (k + i / m_sub) * dt
            _rhs_into(t, s, k1, ag, dt, A, Bg, Bf, p, story, u_target, n, f)
            for q in range(m):
                tmp[q] = s[q] + 0.5 * h * k1[q]
            _rhs_into(t + 0.5 * h, tmp, k2, ag, dt, A, Bg, Bf, p, story, u_target, n, f)
            for q in range(m):
                tmp[q] = s[q] + 0.5 * h * k2[q]
            _rhs_into(t + 0.5 * h, tmp, k3, ag, dt, A, Bg, Bf, p, story, u_target, n, f)
            for q in range(m):
                tmp[q] = s[q] + h * k3[q]
            _rhs_into(t + h, tmp, k4, ag, dt, A, Bg, Bf, p, story, u_target, n, f)
            for q in range(m):
                s[q] += (h / 6.0) * (k1[q] + 2.0 * k2[q] + 2.0 * k3[q] + k4[q])
        states[k + 1] = s


def numba_rhs(c: Coupled) -> Callable[[float, np.ndarray], np.ndarray]:
    f = np.zeros(c.nd)
    return lambda t, s: _rhs_nb(t, s, c.ag, c.dt, c.A, c.Bg, c.Bf, c.p, c.story, c.u_target, c.n, f)


def damper_forces(c: Coupled, y: np.ndarray) -> np.ndarray:
    """(N, nd) damper forces along a solve_ivp solution (columns of y are states)."""
    f = np.zeros(c.nd)
    out = np.empty((y.shape[1], c.nd))
    for i in range(y.shape[1]):
        _rhs_nb(i * c.dt, y[:, i], c.ag, c.dt, c.A, c.Bg, c.Bf, c.p, c.story, c.u_target, c.n, f)
        out[i] = f
    return out


tie_cache_to_sources((_rhs_into, _rhs_nb, _rk4), (sys.modules[__name__], mr_damper))


def rk4_reference(c: Coupled, m_sub: int) -> np.ndarray:
    """(n_states, N) like solve_ivp's sol.y."""
    states = np.empty((len(c.ag), c.x0.size))
    _rk4(c.x0, c.ag, c.dt, c.A, c.Bg, c.Bf, c.p, c.story, c.u_target, c.n, m_sub, states)
    return states.T


def solve(c: Coupled, rhs: Callable, method: str, rtol: float) -> tuple[float, object]:
    t_eval = np.arange(len(c.ag)) * c.dt
    t0 = time.perf_counter()
    sol = solve_ivp(rhs, (0.0, t_eval[-1]), c.x0, method=method, rtol=rtol, atol=rtol * 1e-3, t_eval=t_eval)
    elapsed = time.perf_counter() - t0
    if not sol.success:
        raise RuntimeError(f"solve_ivp {method} rtol={rtol} failed: {sol.message}")
    return elapsed, sol


def rel_rms(a: np.ndarray, ref: np.ndarray) -> float:
    return float(np.sqrt(np.mean((a - ref) ** 2) / np.mean(ref**2)))


def time_ours(system: System, motion: GroundMotion, volts: float, repeats: int = 5) -> float:
    simulate_passive_population(system, np.array([volts]), motion)  # compile / load from cache
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        simulate_passive_population(system, np.array([volts]), motion)
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def accuracy_and_speed(duration_s: float, check_s: float) -> None:
    system = load_system("miso")
    full = load_record("artificial", system.dt_s, 100.0)
    n_ticks = int(round(duration_s / system.dt_s)) + 1
    motion = GroundMotion(full.name, full.dt_s, full.accel_mps2[:n_ticks], full.source)
    volts = 1.2
    c = Coupled(system, motion, volts)
    print(f"model: miso (structure + damper A, Bouc-Wen), passive-on {volts} V, artificial quake 100 gal, "
          f"{motion.duration_s:.0f} s at {system.dt_s * 1e3:g} ms")
    t0 = time.perf_counter()
    ref = rk4_reference(c, 64)
    t_ref = time.perf_counter() - t0
    d_ref, f_ref = ref[0], damper_forces(c, ref)[:, 0]
    fine = rk4_reference(c, 128)
    e_self = (rel_rms(fine[0], d_ref), rel_rms(damper_forces(c, fine)[:, 0], f_ref))
    n_check = min(len(c.ag), int(round(check_s / c.dt)) + 1)
    short = Coupled(system, GroundMotion("check", c.dt, c.ag[:n_check]), volts)
    _, dop = solve(short, numba_rhs(short), "DOP853", 1e-9)
    e_dop = (rel_rms(d_ref[:n_check], dop.y[0]),
             rel_rms(f_ref[:n_check], damper_forces(short, dop.y)[:, 0]))
    print(f"reference: RK4 at dt/64 in {t_ref:.1f} s; vs RK4 dt/128 drift {e_self[0]:.1e}, force {e_self[1]:.1e}; "
          f"vs DOP853 rtol 1e-9 over the first {check_s:g} s drift {e_dop[0]:.1e}, force {e_dop[1]:.1e}")
    ours = simulate(system, Passive(1, volts), motion)
    err_d, err_f = rel_rms(ours.drift_m[:, 0], d_ref), rel_rms(ours.force_N[:, 0], f_ref)
    t_ours = time_ours(system, motion, volts)
    print(f"ours: compiled path {t_ours * 1e3:.2f} ms; error vs reference: drift {err_d:.2e}, force {err_f:.2e}")
    rhs = python_rhs(c)
    chosen = None
    for rtol in RTOL_SCAN:
        t_peer, sol = solve(c, rhs, "RK45", rtol)
        e_d, e_f = rel_rms(sol.y[0], d_ref), rel_rms(damper_forces(c, sol.y)[:, 0], f_ref)
        print(f"  solve_ivp RK45 rtol {rtol:.0e}: {t_peer:.2f} s, {sol.nfev} RHS calls, "
              f"error drift {e_d:.2e}, force {e_f:.2e}")
        if e_d <= err_d and e_f <= err_f:
            chosen = (rtol, t_peer, e_d, e_f)
            break
    if chosen is None:
        print("SUMMARY bench_sim: no solve_ivp tolerance in the scan matched our accuracy")
        return
    rtol, t_peer, e_d, e_f = chosen
    t_nb, _ = solve(c, numba_rhs(c), "RK45", rtol)
    ratio = t_peer / t_ours
    print(f"peer: solve_ivp RK45 rtol {rtol:.0e} (errors drift {e_d:.2e}, force {e_f:.2e} <= ours): "
          f"python RHS {t_peer:.2f} s, numba RHS {t_nb:.2f} s")
    verdict = "PASS" if ratio >= TARGET_RATIO else "FAIL"
    print(f"SUMMARY bench_sim speed: ours {t_ours * 1e3:.1f} ms vs solve_ivp RK45 rtol {rtol:.0e} {t_peer:.2f} s "
          f"= {ratio:.0f}x faster (numba-RHS solve_ivp: {t_nb / t_ours:.0f}x) at drift/force errors "
          f"{err_d:.1e}/{err_f:.1e} vs {e_d:.1e}/{e_f:.1e}; target >= {TARGET_RATIO:.0f}x: {verdict}")


def population(size: int) -> None:
    system = load_system("miso")
    motion = load_record("el_centro", system.dt_s, 100.0)
    volts = np.linspace(0.0, 1.2, size)
    simulate_passive_population(system, volts[:2], motion)  # compile / load
    together, cpu = [], []
    for _ in range(3):
        t0, c0 = time.perf_counter(), time.process_time()
        simulate_passive_population(system, volts, motion)
        together.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    t_together, t_cpu = min(together), min(cpu)
    sample = volts[:: max(1, size // 20)]  # 20 of them one at a time, scaled to the population
    t0 = time.perf_counter()
    for v in sample:
        simulate_passive_population(system, np.array([v]), motion)
    t_alone = (time.perf_counter() - t0) * size / len(sample)
    verdict = "PASS" if t_together < TARGET_POPULATION_S else "FAIL"
    load = os.getloadavg()[0]
    print(f"SUMMARY bench_sim population: {size} x {motion.duration_s:.0f} s El Centro in {t_together:.2f} s "
          f"({get_num_threads()} threads, {t_cpu:.2f} s CPU; one at a time ~{t_alone:.2f} s = "
          f"{t_alone / t_together:.1f}x slower); "
          f"target < {TARGET_POPULATION_S:.0f} s: {verdict} (load average {load:.1f} on {os.cpu_count()} cores"
          f"{'; the machine is shared, rerun when it is quiet' if load > os.cpu_count() else ''})")


_COMPILE_PROBE = """
import time
t0 = time.perf_counter()
import numpy as np
from analysis.simulation import simulate, simulate_passive_population
from runtime.controllers import Passive
from sim_plant.ground_motion import GroundMotion
from sim_plant.plant import load_system
t1 = time.perf_counter()
s = load_system("mimo")
m = GroundMotion("probe", 0.001, np.sin(np.arange(200) * 0.01))
simulate_passive_population(s, np.array([0.0, 1.2]), m)
simulate(s, Passive(2, 1.2), m)
print(t1 - t0, time.perf_counter() - t1)
"""


def compile_time() -> None:
    """First call in a fresh process: with an empty numba cache, then reusing that cache."""
    with tempfile.TemporaryDirectory() as cache:
        env = dict(os.environ, NUMBA_CACHE_DIR=cache)
        results = []
        for _ in range(2):
            out = subprocess.run([sys.executable, "-c", _COMPILE_PROBE], cwd=ROOT, env=env, capture_output=True,
                                 text=True, check=True).stdout.split()
            results.append((float(out[0]), float(out[1])))
        n_files = sum(1 for _ in Path(cache).rglob("*.nbc"))
    (imp0, cold), (imp1, warm) = results
    print(f"SUMMARY bench_sim compile: first calls {cold:.2f} s with an empty cache, {warm:.2f} s in a new "
          f"process reusing it ({n_files} cached kernels; imports {imp0:.2f} / {imp1:.2f} s)")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--duration-s", type=float, default=30.0, help="length of the speed/accuracy run")
    parser.add_argument("--check-s", type=float, default=2.0, help="span checked against DOP853 rtol 1e-9")
    parser.add_argument("--population", type=int, default=200)
    parser.add_argument("--skip-compile", action="store_true", help="skip the compile-time probe")
    args = parser.parse_args()
    accuracy_and_speed(args.duration_s, args.check_s)
    population(args.population)
    if not args.skip_compile:
        compile_time()
    return 0


if __name__ == "__main__":
    sys.exit(main())
