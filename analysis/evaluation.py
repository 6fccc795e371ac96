"""The thesis's evaluation criteria J1-J4 (eqs. 16-19, and calcpi.m in Appendix B).

Each J divides the controlled response by the passive-off (0 V) response to the same excitation,
with the maximum over floors taken *before* dividing, as the thesis's calcpi.m does:
J1 = max_j max_t |d_j| / max_j max_t |d_j,off|   (peak inter-story drift)
J2 = max_j max_t |a_j| / max_j max_t |a_j,off|   (peak absolute acceleration)
J3 = max_j rms(d_j)    / max_j rms(d_j,off)      (RMS drift)
J4 = max_j rms(a_j)    / max_j rms(a_j,off)      (RMS absolute acceleration)
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from analysis.simulation import PeakStats, Response, simulate
from runtime.controllers import V_MAX_DEFAULT, Controller, Passive
from sim_plant.ground_motion import GroundMotion, load_record
from sim_plant.plant import System

#: (record, dt_s, pga_gal) -> ground motion; the hook for records other than the built-in names
MotionLoader = Callable[[str, float, float], GroundMotion]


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
    J1, J2, J3, J4 = (ci / oi if oi > 0 else float("nan") for ci, oi in zip(c, o, strict=True))
    return Scores(J1, J2, J3, J4, *c, controlled.peak_force_N())


def score_population(stats: PeakStats, passive_off: tuple[float, float, float, float]) -> np.ndarray:
    """(P, 4) J1..J4 for a population against the passive-off raw measures."""
    raw = np.stack([stats.peak_drift_m.max(1), stats.peak_accel_mps2.max(1),
                    stats.rms_drift_m.max(1), stats.rms_accel_mps2.max(1)], axis=1)
    return raw / np.asarray(passive_off)[None, :]


# ----------------------------------------------------------------------------------------------
# The thesis's evaluation table (Tables 8 and 10): a controller against both passive cases.

#: the thesis's evaluation set: four records, each at two peak ground accelerations
EVALUATION_RECORDS = ("el_centro", "kobe", "tcu076", "tcu082")
EVALUATION_PGAS_GAL = (100.0, 200.0)
J_NAMES = ("J1", "J2", "J3", "J4")
#: a "win by a margin": J below 99 % of the better passive case
MARGIN = 0.01


@dataclass(frozen=True)
class Case:
    """One J of one excitation: the controller's value beside both passive cases' (passive-off is 1)."""

    record: str
    pga_gal: float
    J: str
    controller: float
    passive_on: float
    passive_off: float = 1.0

    @property
    def best_passive(self) -> float:
        return min(self.passive_off, self.passive_on)

    def beats_off(self, margin: float = 0.0) -> bool:
        return self.controller < (1 - margin) * self.passive_off

    def beats_on(self, margin: float = 0.0) -> bool:
        return self.controller < (1 - margin) * self.passive_on

    def beats_both(self, margin: float = 0.0) -> bool:
        return self.controller < (1 - margin) * self.best_passive

    def as_dict(self) -> dict:
        return {"record": self.record, "pga_gal": self.pga_gal, "J": self.J, "controller": self.controller,
                "passive_on": self.passive_on, "passive_off": self.passive_off,
                "beats_passive_off": self.beats_off(), "beats_passive_on": self.beats_on(),
                "beats_both_passive": self.beats_both(), "beats_both_passive_1pct": self.beats_both(MARGIN)}


def cases_of(record: str, pga_gal: float, controller: Scores, passive_on: Scores) -> list[Case]:
    """The four cases (J1..J4) of one excitation."""
    return [Case(record, float(pga_gal), j, float(getattr(controller, j)), float(getattr(passive_on, j)))
            for j in J_NAMES]


def _share(flags: list[bool]) -> float:
    return float(sum(flags)) / len(flags) if flags else float("nan")


def shares(cases: list[Case]) -> dict[str, float]:
    """The table's bottom line: shares of cases beating passive-off, passive-on and both (strict, 1 %)."""
    return {"beats_passive_off_share": _share([c.beats_off() for c in cases]),
            "beats_passive_on_share": _share([c.beats_on() for c in cases]),
            "beats_both_passive_share": _share([c.beats_both() for c in cases]),
            "beats_passive_off_share_1pct": _share([c.beats_off(MARGIN) for c in cases]),
            "beats_passive_on_share_1pct": _share([c.beats_on(MARGIN) for c in cases]),
            "beats_both_passive_share_1pct": _share([c.beats_both(MARGIN) for c in cases])}


@dataclass
class EvaluationTable:
    """A controller's cases on an evaluation set, with the shares the thesis reports."""

    system: str
    controller: str
    cases: list[Case]

    def shares(self) -> dict[str, float]:
        return shares(self.cases)

    def as_dict(self) -> dict:
        return {"system": self.system, "controller": self.controller,
                "n_cases": len(self.cases), "cases": [c.as_dict() for c in self.cases], **self.shares()}


def evaluate_controller(system: System, controller: Controller, records: tuple[str, ...] = EVALUATION_RECORDS,
                        pgas_gal: tuple[float, ...] = EVALUATION_PGAS_GAL, motions: MotionLoader | None = None,
                        progress: Callable[[str], None] | None = None) -> EvaluationTable:
    """Simulate controller, passive-on and passive-off on every record at every PGA; J's against passive-off.

    motions(record, dt_s, pga_gal) gives the ground motion (default: sim_plant.ground_motion.load_record).
    """
    load = motions or load_record
    off_ctrl, on_ctrl = Passive(system.n_dampers, 0.0), Passive(system.n_dampers, V_MAX_DEFAULT)
    # every motion is loaded before the first simulation, so a bad record name fails at once
    excitations = [(record, pga, load(record, system.dt_s, pga)) for record in records for pga in pgas_gal]
    cases: list[Case] = []
    for record, pga, motion in excitations:
        if progress is not None:
            progress(f"{record} {pga:g} gal")
        off = simulate(system, off_ctrl, motion)
        on = simulate(system, on_ctrl, motion)
        ctrl = simulate(system, controller, motion)
        cases += cases_of(record, pga, score(ctrl, off), score(on, off))
    return EvaluationTable(system.name, controller.name, cases)
