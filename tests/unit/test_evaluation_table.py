"""The evaluation table's counting (strict and 1 % margin) and its passive extremes on real simulations."""

from __future__ import annotations

import pytest

from analysis.evaluation import Case, evaluate_controller, shares
from runtime.controllers import Passive
from sim_plant.ground_motion import GroundMotion, artificial_earthquake
from sim_plant.plant import load_system


def _short_quake(record: str, dt_s: float, pga_gal: float) -> GroundMotion:
    """A 6 s seeded quake per record name, so the table runs in a second (seed from the name's length)."""
    m = artificial_earthquake(dt_s=dt_s, seed=len(record), duration_s=6.0).scaled_to(pga_gal)
    return GroundMotion(record, m.dt_s, m.accel_mps2, m.source)


def test_a_case_counts_strictly_and_with_the_margin() -> None:
    tie_on = Case("r", 100.0, "J1", controller=0.80, passive_on=0.80)
    hair = Case("r", 100.0, "J2", controller=0.795, passive_on=0.80)
    real = Case("r", 100.0, "J3", controller=0.70, passive_on=0.80)
    worse_than_off = Case("r", 100.0, "J4", controller=1.02, passive_on=1.10)
    assert not tie_on.beats_both() and tie_on.beats_off()
    assert hair.beats_both() and not hair.beats_both(0.01)
    assert real.beats_both(0.01)
    assert worse_than_off.beats_on() and not worse_than_off.beats_off() and not worse_than_off.beats_both()
    s = shares([tie_on, hair, real, worse_than_off])
    assert s["beats_both_passive_share"] == 0.5
    assert s["beats_both_passive_share_1pct"] == 0.25
    assert s["beats_passive_on_share"] == 0.75
    assert s["beats_passive_off_share"] == 0.75


@pytest.mark.parametrize("config", ["miso", "mimo"])
def test_passive_on_scores_zero_and_passive_off_is_one(config: str) -> None:
    system = load_system(config)
    records, pgas = ("a", "bb"), (100.0, 200.0)
    on = evaluate_controller(system, Passive(system.n_dampers, 1.2), records, pgas, motions=_short_quake)
    assert len(on.cases) == 16
    assert on.shares()["beats_both_passive_share"] == 0.0
    assert on.shares()["beats_both_passive_share_1pct"] == 0.0
    assert all(c.controller == c.passive_on for c in on.cases)
    off = evaluate_controller(system, Passive(system.n_dampers, 0.0), records, pgas, motions=_short_quake)
    assert all(c.controller == 1.0 and c.passive_off == 1.0 for c in off.cases)
    assert off.shares()["beats_passive_off_share"] == 0.0
    d = off.as_dict()
    assert {"cases", "beats_both_passive_share", "beats_both_passive_share_1pct", "beats_passive_on_share",
            "beats_passive_off_share"} <= set(d)
