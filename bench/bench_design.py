"""GA population evaluations per second: one core, every core (processes) and a Dask LocalCluster, one run.

Problem: the thesis's controller design (10-rule Mamdani FIS, MISO) on the artificial training quake
at 100 gal, the system's own 1 kHz step. Each engine first evaluates one warm-up population (worker
start, numba cache load), then ``--repeats`` populations of ``--pop``; evaluations/s = individuals /
wall time. The objectives of every engine are compared bit for bit (the engines must not change a run).
The pop 200 x gen 200 design (40,200 evaluations on the full 30 s record) is extrapolated from the
fastest engine's rate measured on the first ``--record-s`` seconds (evaluation cost is linear in the
record's length); ``--record-s 30`` measures on the full record. Target: under 15 min on this 2-core
machine. Run as a script; the last line is the summary bench/run_all.py collects.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from analysis.design.controller_problem import ControllerDesignProblem  # noqa: E402
from analysis.design.engines import default_workers, make_engine  # noqa: E402
from sim_plant.ground_motion import GroundMotion, load_record  # noqa: E402
from sim_plant.plant import load_system  # noqa: E402

TARGET_MIN = 15.0
THESIS_EVALS = 200 * 201   # initial population + 200 generations of 200 children
FULL_RECORD_S = 30.0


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


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--pop", type=int, default=16)
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--record-s", type=float, default=5.0)
    p.add_argument("--workers", type=int, default=default_workers())
    args = p.parse_args()
    system = load_system("miso")
    full = load_record("artificial", system.dt_s, 100.0)
    n = int(round(args.record_s / full.dt_s)) + 1
    motion = GroundMotion(full.name, full.dt_s, full.accel_mps2[:n].copy(), full.source)
    problem = ControllerDesignProblem(system, motion)
    rng = np.random.default_rng(1)
    X = problem.xl + rng.random((args.pop, problem.n_var)) * (problem.xu - problem.xl)
    rates, objectives = {}, {}
    for name in ("serial", "processes", "dask"):
        rates[name], objectives[name] = measure(name, problem, X, args.repeats, args.workers)
        print(f"{name:<10} {rates[name]:8.2f} evaluations/s ({args.record_s:g} s record, pop {args.pop}, "
              f"workers {1 if name == 'serial' else args.workers})", flush=True)
    same = all(np.array_equal(objectives["serial"], F) for F in objectives.values())
    best = max(rates, key=rates.get)
    full_rate = rates[best] * args.record_s / FULL_RECORD_S
    minutes = THESIS_EVALS / full_rate / 60
    print(f"identical objectives across engines: {same}")
    how = f"extrapolated from {args.record_s:g} s" if args.record_s < FULL_RECORD_S else "measured rate"
    print(f"pop 200 x gen 200 on the full {FULL_RECORD_S:g} s record with {best}: {minutes:.1f} min "
          f"({how}; target < {TARGET_MIN:g} min)")
    print(f"bench_design: serial {rates['serial']:.1f}/s, processes {rates['processes']:.1f}/s "
          f"(x{rates['processes'] / rates['serial']:.2f}), dask {rates['dask']:.1f}/s "
          f"(x{rates['dask'] / rates['serial']:.2f}) on {args.workers} workers; 200x200 design {minutes:.1f} min "
          f"[{'met' if minutes < TARGET_MIN else 'MISSED'} < {TARGET_MIN:g}]; identical {same}")
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
