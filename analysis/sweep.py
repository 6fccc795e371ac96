"""The passive-voltage sweep: J1..J4 at every constant voltage, and the best voltage for each.

All voltages run as one population in the compiled kernel (``simulate_passive_population``), every
damper at the same voltage; J is against the 0 V member (passive-off), so J(0 V) = 1 exactly.
The thesis found 1.1 V best for drift and 1.0 V best for acceleration on the artificial quake.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from analysis.evaluation import raw_measures, score_population
from analysis.simulation import simulate_passive_population
from core.errors import UsageError
from sim_plant.ground_motion import GroundMotion
from sim_plant.plant import System

#: 0, 0.1, ..., 1.2 V (rounded so that the printed voltages are exact tenths)
DEFAULT_VOLTS_V = np.round(np.arange(0.0, 1.2 + 1e-9, 0.1), 10)
J_NAMES = ("J1", "J2", "J3", "J4")
RAW_NAMES = ("peak_drift_m", "peak_accel_mps2", "rms_drift_m", "rms_accel_mps2")


@dataclass(frozen=True)
class SweepResult:
    volts_V: np.ndarray          # (V,)
    J: np.ndarray                # (V, 4) J1..J4
    raw: np.ndarray              # (V, 4) peak drift, peak accel, rms drift, rms accel (max over floors)
    peak_force_N: np.ndarray     # (V, nd)
    damper_names: tuple[str, ...]
    record: str
    pga_gal: float

    def best_V(self, column: int) -> float:
        """The voltage minimizing J[:, column] (the lowest such voltage on a tie)."""
        return float(self.volts_V[int(np.argmin(self.J[:, column]))])

    @property
    def best_drift_V(self) -> float:
        return self.best_V(0)

    @property
    def best_accel_V(self) -> float:
        return self.best_V(1)

    def as_dict(self) -> dict:
        rows = []
        for i, v in enumerate(self.volts_V):
            row: dict[str, float | dict[str, float]] = {"volts_V": float(v)}
            row.update({name: float(self.J[i, c]) for c, name in enumerate(J_NAMES)})
            row.update({name: float(self.raw[i, c]) for c, name in enumerate(RAW_NAMES)})
            row["peak_damper_force_N"] = {d: float(self.peak_force_N[i, j]) for j, d in enumerate(self.damper_names)}
            rows.append(row)
        return {"record": self.record, "pga_gal": self.pga_gal, "sweep": rows,
                "best_drift_V": self.best_drift_V, "best_accel_V": self.best_accel_V}


def passive_sweep(system: System, motion: GroundMotion, volts_V: np.ndarray | None = None,
                  progress: bool = False) -> SweepResult:
    """Run every voltage (plus 0 V, the reference, if missing) in one compiled population run."""
    if system.n_dampers == 0:
        raise UsageError(f"config {system.name!r} has no dampers; a passive sweep needs at least one")
    volts = DEFAULT_VOLTS_V if volts_V is None else np.asarray(volts_V, dtype=float)
    if volts.ndim != 1 or volts.size == 0 or not np.all(np.isfinite(volts)) or np.any(volts < 0):
        raise UsageError("sweep voltages must be a non-empty list of numbers >= 0 V")
    has_off = bool(np.any(volts == 0.0))
    run_volts = volts if has_off else np.concatenate([[0.0], volts])
    stats = simulate_passive_population(system, run_volts, motion, progress=progress)
    off = raw_measures(stats, int(np.flatnonzero(run_volts == 0.0)[0]))
    keep = slice(None) if has_off else slice(1, None)
    with np.errstate(invalid="ignore", divide="ignore"):
        J = score_population(stats, off)[keep]
    raw = np.stack([stats.peak_drift_m.max(1), stats.peak_accel_mps2.max(1),
                    stats.rms_drift_m.max(1), stats.rms_accel_mps2.max(1)], axis=1)[keep]
    return SweepResult(run_volts[keep], J, raw, stats.peak_force_N[keep], system.damper_names,
                       motion.name, motion.pga_gal)
