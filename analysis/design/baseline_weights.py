"""Pick the clipped-optimal controller's LQR weights on the training set (never the evaluation records).

A small grid over the drift and acceleration weights; the pick wins the most training cases by the
1 % margin against both passive cases, ties broken by the smaller mean J / min(J_off, J_on). Run as
``python -m analysis.design.baseline_weights --config miso`` to print the grid and the config TOML.
"""

from __future__ import annotations

import argparse
import itertools

import numpy as np

from analysis.design.training_set import TRAINING_PGAS_GAL, load_training_motion, training_records
from analysis.evaluation import MARGIN, EvaluationTable, evaluate_controller
from control.clipped_optimal import ClippedOptimal, LQRWeights
from runtime.controllers import V_MAX_DEFAULT
from sim_plant.plant import System, load_system

DRIFT_WEIGHTS = (10.0, 100.0, 1000.0, 10000.0)
ACCEL_WEIGHTS = (0.0, 0.1, 1.0)


def margin_score(table: EvaluationTable) -> tuple[int, float]:
    """(cases won by >= 1 % against both passive cases, -mean J / best passive): larger is better."""
    wins = sum(c.beats_both(MARGIN) for c in table.cases)
    return wins, -float(np.mean([c.controller / c.best_passive for c in table.cases]))


def search(system: System, seeds: tuple[int, ...], pgas: tuple[float, ...] = TRAINING_PGAS_GAL,
           drift_weights: tuple[float, ...] = DRIFT_WEIGHTS,
           accel_weights: tuple[float, ...] = ACCEL_WEIGHTS) -> list[tuple[LQRWeights, tuple[int, float]]]:
    """Every grid point with its training score, best first."""
    out = []
    for qd, qa in itertools.product(drift_weights, accel_weights):
        w = LQRWeights(drift_weight=qd, accel_weight=qa)
        table = evaluate_controller(system, ClippedOptimal(system, V_MAX_DEFAULT, w), training_records(seeds), pgas,
                                    motions=load_training_motion)
        out.append((w, margin_score(table)))
    return sorted(out, key=lambda item: item[1], reverse=True)


def config_toml(w: LQRWeights, system: System, seeds: tuple[int, ...], score: tuple[int, float], n: int) -> str:
    return "\n".join([
        f"# clipped-optimal for {system.name}: weights picked on the artificial training quakes (seeds "
        f"{', '.join(map(str, seeds))}, 100 and 200 gal) only,",
        f"# by analysis.design.baseline_weights: {score[0]} of {n} training cases won by >= 1 % against both passive.",
        'law = "clipped-optimal"', "v_max_V = 1.2", "", "[lqr]",
        f"drift_weight = {w.drift_weight:g}", f"accel_weight = {w.accel_weight:g}",
        f"drift_ref_m = {w.drift_ref_m:g}", f"accel_ref_mps2 = {w.accel_ref_mps2:g}",
        f"force_ref_N = {w.force_ref_N:g}",
        "", "[observer]", "ground_accel_std_mps2 = 1.0", "sensor_noise_std_mps2 = 0.02", ""])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--config", default="miso")
    p.add_argument("--seeds", default="2006,2007,2008")
    args = p.parse_args()
    system = load_system(args.config)
    seeds = tuple(int(s) for s in args.seeds.split(","))
    ranked = search(system, seeds)
    for w, (wins, neg_mean) in ranked:
        print(f"drift {w.drift_weight:g} accel {w.accel_weight:g}: wins {wins}, mean ratio {-neg_mean:.4f}")
    best, score = ranked[0]
    print(config_toml(best, system, seeds, score, 4 * len(seeds) * len(TRAINING_PGAS_GAL)))


if __name__ == "__main__":
    main()
