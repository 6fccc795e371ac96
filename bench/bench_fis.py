"""FIS evaluation: the compiled numba kernel against scikit-fuzzy in the same run.

Controller: the thesis's shape (10-rule Mamdani, 3 inputs on [-1, 1] m/s^2, one output on [0, 1.2] V,
a Gaussian per rule on every variable, min/min/max/centroid), random genes with a fixed seed.
Peer: ``skfuzzy.control.ControlSystemSimulation`` (cache on, its default) on a 1001-point output
universe and 201-point input universes. Targets: single call <= 5 us, a batch of 10,000 rows < 5 ms,
centroid within 1e-4 V of a continuous reference (1e6-point grid); the time targets are also checked
scaled by this run's skfuzzy time over 6 ms (the middle of the 4-8 ms where they were set). Times are the
best of several runs of this thread's CPU time (the machine is shared); the threaded batch is wall time.
Run as a script; the last line is the summary bench/run_all.py collects.
"""

from __future__ import annotations

import sys
import time
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fis.compiled import CompiledFIS, evaluate_reference  # noqa: E402
from fis.model import FIS, thesis_shape  # noqa: E402
from fis.skfuzzy_reference import skfuzzy_simulation  # noqa: E402

SINGLE_TARGET_US = 5.0
BATCH_ROWS = 10_000
BATCH_TARGET_MS = 5.0
ACCURACY_TARGET_V = 1e-4
#: scikit-fuzzy's time per call on the machine the targets were set for (4-8 ms a call); the targets
#: are also checked scaled by this run's skfuzzy time over it, so a slower day on a shared host reads as such
SKFUZZY_REFERENCE_MS = 6.0
SKFUZZY_CALLS = 200
REPEATS = 7


def thesis_controller(seed: int = 2006) -> FIS:
    rng = np.random.default_rng(seed)
    return thesis_shape(rng.uniform(-1, 1, (10, 3)), rng.uniform(0.05, 0.4, (10, 3)),
                        rng.uniform(0, 1.2, (10, 1)), rng.uniform(0.05, 0.24, (10, 1)))


def best_of(fn, repeats: int = REPEATS, clock=time.thread_time) -> float:
    """Best of ``repeats`` runs (s). Default clock: this thread's CPU time, so other engineers' jobs on the
    shared cores inflate it far less than wall time; the threaded batch needs the wall clock."""
    times = []
    for _ in range(repeats):
        t0 = clock()
        fn()
        times.append(clock() - t0)
    return min(times)


def time_skfuzzy(fis: FIS, X: np.ndarray, repeats: int = 3) -> float:
    """Seconds per call; each repeat gets fresh inputs, so the result cache (on) never answers from memory."""
    sim = skfuzzy_simulation(fis)
    names = [v.name for v in fis.inputs]
    chunks = iter(np.array_split(X, repeats))

    def run() -> None:
        for x in next(chunks):
            for name, value in zip(names, x, strict=True):
                sim.input[name] = value
            sim.compute()

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        return best_of(run, repeats) / (len(X) // repeats)


def main() -> int:
    fis = thesis_controller()
    rng = np.random.default_rng(0)
    X = rng.uniform(-1.1, 1.1, (BATCH_ROWS, 3))
    compiled = CompiledFIS(fis)
    threaded = CompiledFIS(fis, threads=2)
    out = np.empty((BATCH_ROWS, 1))
    compiled.evaluate(X[0])
    compiled.evaluate_batch(X, out=out)
    threaded.evaluate_batch(X, out=out)

    x = X[1].copy()
    n_single = 20_000
    single_s = best_of(lambda: [compiled.evaluate(x) for _ in range(n_single)]) / n_single
    batch_s = best_of(lambda: compiled.evaluate_batch(X, out=out))
    batch2_s = best_of(lambda: threaded.evaluate_batch(X, out=out), clock=time.perf_counter)
    sk_s = time_skfuzzy(fis, X[:3 * SKFUZZY_CALLS])

    errors = [abs(compiled.evaluate(row)[0] - evaluate_reference(fis, row, n_grid=1_000_001)[0]) for row in X[:40]]
    max_err = max(errors)

    print(f"controller: thesis shape, {fis.n_rules} rules, {fis.n_inputs} inputs, grid {compiled.n_grid} points")
    print(f"scikit-fuzzy ControlSystemSimulation (cache on): {sk_s * 1e3:9.3f} ms / call")
    print(f"compiled single call:                            {single_s * 1e6:9.3f} us / call"
          f"  ({sk_s / single_s:,.0f}x scikit-fuzzy)")
    print(f"compiled batch of {BATCH_ROWS}, 1 thread:            {batch_s * 1e3:9.3f} ms"
          f"  ({batch_s / BATCH_ROWS * 1e9:.0f} ns / row, {sk_s * BATCH_ROWS / batch_s:,.0f}x scikit-fuzzy)")
    print(f"compiled batch of {BATCH_ROWS}, 2 threads (wall):    {batch2_s * 1e3:9.3f} ms")
    print(f"centroid vs continuous reference (1e6 points, 40 inputs): max {max_err:.2e} V")
    ok_single = single_s * 1e6 <= SINGLE_TARGET_US
    ok_batch = min(batch_s, batch2_s) * 1e3 < BATCH_TARGET_MS
    ok_acc = max_err < ACCURACY_TARGET_V
    scale = sk_s * 1e3 / SKFUZZY_REFERENCE_MS
    ok_single_scaled = single_s * 1e6 <= SINGLE_TARGET_US * scale
    ok_batch_scaled = min(batch_s, batch2_s) * 1e3 < BATCH_TARGET_MS * scale
    print(f"machine speed: skfuzzy {sk_s * 1e3:.2f} ms here vs {SKFUZZY_REFERENCE_MS:g} ms where the targets were set "
          f"(x{scale:.2f}): scaled targets single <= {SINGLE_TARGET_US * scale:.1f} us, batch < "
          f"{BATCH_TARGET_MS * scale:.1f} ms")
    verdict = " ".join(f"{name}={'PASS' if ok else 'MISS'}" for name, ok in
                       (("single", ok_single), ("batch", ok_batch), ("accuracy", ok_acc),
                        ("single_scaled", ok_single_scaled), ("batch_scaled", ok_batch_scaled)))
    print(f"bench_fis: single {single_s * 1e6:.2f} us ({sk_s / single_s:,.0f}x skfuzzy {sk_s * 1e3:.2f} ms), "
          f"batch10k {batch_s * 1e3:.2f} ms (2 threads {batch2_s * 1e3:.2f} ms), max err {max_err:.1e} V; {verdict}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
