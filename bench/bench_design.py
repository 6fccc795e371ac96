"""GA population evaluations per second: the member kernel beside the per-tick path, on every engine, one run.

Problem: the thesis's controller design (10-rule Mamdani FIS, MISO) on the artificial training quake
at 100 gal, the system's own 1 kHz step. Peers in the same run: the per-tick path
(``simulate_fis_population``: the population stepped tick by tick through ``SimulatedPlant``, the FIS kernel
once per tick) and the whole-member kernel (``member_kernel``) on one numba thread, on every core (numba
threads, ``--engine serial``), on processes and on a Dask LocalCluster. Each first evaluates one warm-up
population (worker start, numba cache load), then ``--repeats`` populations of ``--pop``; evaluations/s =
individuals / wall time. The kernel's objectives must equal the per-tick path's (rtol 1e-12) and be
identical on every engine.

``--tune-gen G`` (G > 0) also runs ``quakeloop tune --pop 200 --gen G`` on the full 30 s record (one
training record, the thesis's objective, default engine) in a subprocess and reports its measured wall
time; G = 200 is the thesis's scale, a smaller G is extrapolated linearly and says so. Target: under
15 min on this 2-core machine. Run as a script; the last line is the summary bench/run_all.py collects.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numba
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from analysis.design.controller_problem import ControllerDesignProblem, simulate_fis_population  # noqa: E402
from analysis.design.engines import default_workers, make_engine  # noqa: E402
from analysis.design.population_fis import PopulationFIS  # noqa: E402
from bench.figures import figure  # noqa: E402
from sim_plant.ground_motion import GroundMotion, load_record  # noqa: E402
from sim_plant.plant import load_system  # noqa: E402

TARGET_MIN = 15.0
FULL_RECORD_S = 30.0


def thesis_evaluations(pop: int, gen: int) -> int:
    return pop * (gen + 1)  # initial population + gen generations of pop children


def measure(engine_name: str, problem: ControllerDesignProblem, X: np.ndarray, repeats: int,
            workers: int) -> tuple[float, np.ndarray]:
    engine = make_engine(engine_name, workers)
    try:
        engine.evaluate(problem, X[: max(2, workers)])  # warm-up: start workers, load numba caches
        t0 = time.perf_counter()
        for _ in range(repeats):
            F = engine.evaluate(problem, X)
        wall = time.perf_counter() - t0
    finally:
        engine.close()
    return repeats * len(X) / wall, F


def per_tick_rate(problem: ControllerDesignProblem, X: np.ndarray) -> tuple[float, np.ndarray]:
    """The per-tick path, one population (its FIS kernel is one thread)."""
    ag = problem.motion.accel_mps2
    simulate_fis_population(problem.system, PopulationFIS(problem.layout, X[:2]), ag[:50])  # compile / load
    t0 = time.perf_counter()
    raw = simulate_fis_population(problem.system, PopulationFIS(problem.layout, X), ag)
    return len(X) / (time.perf_counter() - t0), raw / np.asarray(problem.passive_off)[None, :]


def tune_wall_s(gen: int) -> tuple[float, dict]:
    """Wall time of `quakeloop tune --pop 200 --gen gen` on the full training record (a fresh process)."""
    cmd = [sys.executable, "-c", "import sys; from runtime.cli import dispatch; sys.exit(dispatch(sys.argv[1:]))",
           "tune", "--pop", "200", "--gen", str(gen), "--seed", "1",
           "--no-validate", "--json", "--out", "/tmp/bench_design_tune.fis.json"]
    t0 = time.perf_counter()
    # stderr (the progress bar) passes through: a long run shows how far it is
    out = subprocess.run(cmd, cwd=ROOT, stdout=subprocess.PIPE, text=True, check=True)
    return time.perf_counter() - t0, json.loads(out.stdout)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--pop", type=int, default=16)
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--record-s", type=float, default=5.0)
    p.add_argument("--workers", type=int, default=default_workers())
    p.add_argument("--tune-gen", type=int, default=0, help="also time `quakeloop tune --pop 200 --gen G` (0: skip)")
    args = p.parse_args()
    system = load_system("miso")
    full = load_record("artificial", system.dt_s, 100.0)
    n = int(round(args.record_s / full.dt_s)) + 1
    motion = GroundMotion(full.name, full.dt_s, full.accel_mps2[:n].copy(), full.source)
    problem = ControllerDesignProblem(system, motion)
    rng = np.random.default_rng(1)
    X = problem.xl + rng.random((args.pop, problem.n_var)) * (problem.xu - problem.xl)
    rates, objectives = {}, {}
    all_threads = numba.get_num_threads()
    # the one-thread peers alternate, best of three each: the shared machine's load drifts within a run
    for _ in range(3):
        rate, objectives["per-tick"] = per_tick_rate(problem, X)
        rates["per-tick"] = max(rates.get("per-tick", 0.0), rate)
        numba.set_num_threads(1)
        rate, objectives["kernel 1 thread"] = measure("serial", problem, X, args.repeats, 1)
        rates["kernel 1 thread"] = max(rates.get("kernel 1 thread", 0.0), rate)
        numba.set_num_threads(all_threads)
    rates[f"kernel {all_threads} threads"], objectives[f"kernel {all_threads} threads"] = measure(
        "serial", problem, X, args.repeats, 1)
    for name in ("processes", "dask"):
        rates[f"kernel {name}"], objectives[f"kernel {name}"] = measure(name, problem, X, args.repeats, args.workers)
    # the centroid's cost: the same genes as a zero-order Sugeno (no output grid), one thread, same run
    sugeno = ControllerDesignProblem(system, motion, replace(problem.layout, output_form="sugeno"))
    numba.set_num_threads(1)
    rates["kernel 1 thread, Sugeno"], _ = measure("serial", sugeno, X, args.repeats, 1)
    numba.set_num_threads(all_threads)
    for name, rate in rates.items():
        print(f"{name:<18} {rate:9.2f} evaluations/s ({args.record_s:g} s record, pop {args.pop})", flush=True)
    kernel_F = objectives["kernel 1 thread"]
    same = all(np.array_equal(kernel_F, F) for k, F in objectives.items() if k.startswith("kernel"))
    close = bool(np.allclose(kernel_F, objectives["per-tick"], rtol=1e-12, atol=0))
    print(f"kernel objectives identical across engines: {same}; equal to the per-tick path (rtol 1e-12): {close}")
    figure("member kernel, one thread", rates["kernel 1 thread"], "evaluations/s", "per-tick path, one thread",
           rates["per-tick"], better="higher", note=f"{args.record_s:g} s record at 1 kHz, pop {args.pop}")
    best = max((k for k in rates if k.startswith("kernel") and "Sugeno" not in k), key=rates.get)
    figure(f"member kernel, {best}", rates[best], "evaluations/s", "member kernel, one thread",
           rates["kernel 1 thread"], better="higher", note=f"{args.workers} cores")
    tick_us = {k: 1e6 / (rates[k] * args.record_s / full.dt_s) for k in ("kernel 1 thread", "kernel 1 thread, Sugeno")}
    print(f"one thread: {tick_us['kernel 1 thread']:.2f} us per member-tick with the 101-point centroid, "
          f"{tick_us['kernel 1 thread, Sugeno']:.2f} us as Sugeno (the centroid's share: "
          f"{1 - tick_us['kernel 1 thread, Sugeno'] / tick_us['kernel 1 thread']:.0%})")
    us = 1e6 / (rates[best] * args.record_s / full.dt_s)
    extrapolated = thesis_evaluations(200, 200) / (rates[best] * args.record_s / FULL_RECORD_S) / 60
    line = (f"bench_design: per-tick {rates['per-tick']:.1f}/s, kernel 1 thread {rates['kernel 1 thread']:.1f}/s "
            f"(x{rates['kernel 1 thread'] / rates['per-tick']:.1f}), best {best} {rates[best]:.1f}/s "
            f"({us:.2f} us wall per member-tick); 200x200 extrapolated {extrapolated:.1f} min")
    if args.tune_gen > 0:
        wall, summary = tune_wall_s(args.tune_gen)
        minutes = wall / 60 * (200 / args.tune_gen)
        how = "measured" if args.tune_gen == 200 else f"extrapolated from gen {args.tune_gen}"
        print(f"quakeloop tune --pop 200 --gen {args.tune_gen}: {wall:.1f} s wall (GA loop "
              f"{summary['seconds_total']:.1f} s, engine {summary['engine']}, {summary['workers']} workers)")
        figure("tune pop 200 x gen 200, one 30 s record", minutes, "min", "target", TARGET_MIN, better="lower",
               target=f"< {TARGET_MIN:g} min", note=how)
        line += f"; tune 200x{args.tune_gen} {wall / 60:.1f} min wall -> 200x200 {minutes:.1f} min ({how}) " \
                f"[{'met' if minutes < TARGET_MIN else 'MISSED'} < {TARGET_MIN:g}]"
    print(line + f"; identical {same}, equal to per-tick {close}")
    return 0 if same and close else 1


if __name__ == "__main__":
    sys.exit(main())
