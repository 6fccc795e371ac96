"""The thesis's evaluation criteria J1-J4 (eqs. 16-19, and calcpi.m in Appendix B).

Each J divides the controlled response by the passive-off (0 V) response to the same excitation,
with the maximum over floors taken *before* dividing, as the thesis's calcpi.m does:
J1 = max_j max_t |d_j| / max_j max_t |d_j,off|   (peak inter-story drift)
J2 = max_j max_t |a_j| / max_j max_t |a_j,off|   (peak absolute acceleration)
J3 = max_j rms(d_j)    / max_j rms(d_j,off)      (RMS drift)
J4 = max_j rms(a_j)    / max_j rms(a_j,off)      (RMS absolute acceleration)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from analysis.simulation import PeakStats, Response


@dataclass(frozen=True)
class Scores:
    J1: float
    J2: float
    J3: float
    J4: float
    peak_drift_m: float
    peak_accel_mps2: float
    rms_drift_m: float
    rms_accel_mps2: float
    peak_damper_force_N: dict[str, float]

    def as_dict(self) -> dict:
        return {"J1": self.J1, "J2": self.J2, "J3": self.J3, "J4": self.J4,
                "peak_drift_m": self.peak_drift_m, "peak_accel_mps2": self.peak_accel_mps2,
                "rms_drift_m": self.rms_drift_m, "rms_accel_mps2": self.rms_accel_mps2,
                "peak_damper_force_N": self.peak_damper_force_N}


def raw_measures(r: Response | PeakStats, index: int = 0) -> tuple[float, float, float, float]:
    """(peak drift, peak accel, rms drift, rms accel), each the max over floors."""
    if isinstance(r, Response):
        return (float(r.peak_drift_m().max()), float(r.peak_accel_mps2().max()),
                float(r.rms_drift_m().max()), float(r.rms_accel_mps2().max()))
    return (float(r.peak_drift_m[index].max()), float(r.peak_accel_mps2[index].max()),
            float(r.rms_drift_m[index].max()), float(r.rms_accel_mps2[index].max()))


def score(controlled: Response, passive_off: Response) -> Scores:
    c, o = raw_measures(controlled), raw_measures(passive_off)
    J = [ci / oi if oi > 0 else float("nan") for ci, oi in zip(c, o, strict=True)]
    return Scores(*J, *c, controlled.peak_force_N())


def score_population(stats: PeakStats, passive_off: tuple[float, float, float, float]) -> np.ndarray:
    """(P, 4) J1..J4 for a population against the passive-off raw measures."""
    raw = np.stack([stats.peak_drift_m.max(1), stats.peak_accel_mps2.max(1),
                    stats.rms_drift_m.max(1), stats.rms_accel_mps2.max(1)], axis=1)
    return raw / np.asarray(passive_off)[None, :]
