"""Rig-fit validation of controller FIS documents, worst-case timing and the pre-flight simulation."""

from __future__ import annotations

import copy
import json
import re
from pathlib import Path

import pytest

from core.errors import ConfigError, DeployRejected
from runtime.deploy.standin import example_fis
from runtime.deploy.validation import RigFacts, rig_facts, timing_inputs, validate, validate_structure

RIG = RigFacts("lab")
MIMO = RigFacts("lab2", dampers=("A", "B"))


def test_a_thesis_shaped_controller_fits():
    model = validate_structure(example_fis(), RIG)
    assert model.n_inputs == 3 and model.n_outputs == 1
    validate_structure(example_fis(n_outputs=2), MIMO)


def _edit(fn):
    doc = copy.deepcopy(example_fis())
    fn(doc)
    return doc


@pytest.mark.parametrize("doc,message", [
    (example_fis(input_names=("a1", "a2")), "2 inputs but rig 'lab' has 3 sensor channels"),
    (example_fis(input_names=("a2", "a1", "a3")), "names floor 2 but position 1"),
    (_edit(lambda d: d["inputs"][0].update(unit="mm")), "unit 'mm'"),
    (example_fis(n_outputs=2), "2 outputs but rig 'lab' has 1 dampers"),
    (example_fis(v_hi=1.5), "universe [0, 1.5] V leaves the damper's range 0..1.2 V"),
    (_edit(lambda d: d["outputs"][0].update(range=[-0.2, 1.2])), "leaves the damper's range"),
    (_edit(lambda d: d["outputs"][0].update(unit="A")), "commands are in V"),
    (_edit(lambda d: d["inputs"][2]["mfs"][0]["params"].__setitem__(0, float("nan"))),
     "NaN/inf parameters at inputs[2].mfs[0].params[0]"),
    (_edit(lambda d: d["rules"][3]["then"].__setitem__(0, 11)), "refers to MF 11"),
    (_edit(lambda d: d["inputs"][0]["mfs"][0]["params"].__setitem__(0, -0.1)), "sigma > 0"),
    (_edit(lambda d: d.pop("rules")), "rules"),
])
def test_misfits_are_rejected_naming_the_field(doc, message):
    with pytest.raises(DeployRejected) as err:
        validate_structure(doc, RIG)
    assert message in str(err.value)


def test_all_problems_are_reported_at_once():
    doc = example_fis(n_outputs=2, v_hi=2.0)
    with pytest.raises(DeployRejected) as err:
        validate_structure(doc, RIG)
    assert "2 outputs" in str(err.value) and "leaves the damper's range" in str(err.value)


@pytest.mark.parametrize("names", [("accel_1_mps2", "accel_2_mps2", "accel_3_mps2"), ("acc1", "acc2", "acc3"),
                                   ("accel_floor1", "accel_floor2", "accel_floor3"), ("x", "y", "z")])
def test_input_names_map_to_floors_by_their_number(names):
    validate_structure(example_fis(input_names=names), RIG)


def test_timing_inputs_cover_corners_and_edges():
    xs = timing_inputs(validate_structure(example_fis(), RIG), n_random=10)
    assert len(xs) == 10 + 8 + 4
    assert (xs.min(axis=0) < -1).all() and (xs.max(axis=0) > 1).all()


def test_timing_is_measured_against_the_tick_budget():
    verdict = validate(example_fis(), RIG, run_preflight=False)
    t = verdict.timing
    assert t.budget_us == pytest.approx(200.0) and 0 < t.p99_us <= t.max_us <= t.budget_us
    with pytest.raises(DeployRejected, match="over the .* us budget"):
        validate(example_fis(), RigFacts("fast", rate_hz=1e6, budget_fraction=0.01), run_preflight=False)


@pytest.mark.slow
def test_preflight_reports_j1_to_j4_on_el_centro():
    pre = validate(example_fis(level_V=1.0), RIG).preflight
    assert pre["record"] == "el_centro" and pre["pga_gal"] == 100
    assert all(0 < pre[j] < 1.5 for j in ("J1", "J2", "J3", "J4"))
    assert pre["peak_drift_m"] < pre["drift_limit_m"]


def test_rig_facts_from_a_rig_object_and_the_deploy_section():
    class Damper:
        def __init__(self, name):
            self.name, self.v_max_V = name, 1.0

    class Rig:
        name = "ncree"
        dampers = [Damper("A"), Damper("B")]
        rate_hz = 500

    f = rig_facts(Rig(), {})
    assert (f.name, f.dampers, f.v_max_V, f.rate_hz, f.system_name) == ("ncree", ("A", "B"), 1.0, 500.0, "mimo")
    assert f.budget_us == pytest.approx(400.0)
    assert rig_facts({"name": "x"}, {"rig_name": "y", "v_max_V": 1.2}).name == "y"
    with pytest.raises(ConfigError, match="rig name"):
        rig_facts({"name": "bad name/with slash"}, {})


CELLS = RigFacts("lab", load_cells=("A",))
SHIPPED = Path(__file__).resolve().parents[2] / "configs" / "controllers"


@pytest.mark.parametrize("edit,rig", [
    (lambda d: d["inputs"][0].update(source="drift_vel:1"), RIG),  # observer states: the accelerometers suffice
    (lambda d: d["outputs"][0].update(switch={"threshold_V": 0.6}), RIG),
    (lambda d: d["inputs"][1].update(source="force:A"), CELLS),
])
def test_fis_on_observer_states_forces_or_switching_fits_a_rig_that_supplies_them(edit, rig):
    assert not validate_structure(_edit(edit), rig).is_accel_only


@pytest.mark.parametrize("edit,rig,message", [
    (lambda d: d["inputs"][1].update(source="force:A"), RIG,
     "input 2 'a2' reads force:A but rig 'lab' has load cells on the bus for no damper; add damper A's force "
     "frame"),
    (lambda d: d["inputs"][1].update(source="force:B"), CELLS, "reads force:B but rig 'lab' has load cells on the "
                                                               "bus for A"),
    (lambda d: d["inputs"][0].update(source="accel:4"), RIG, "reads accel:4 but rig 'lab' has 3 accelerometer"),
])
def test_a_source_the_rig_does_not_supply_is_refused_by_name(edit, rig, message):
    with pytest.raises(DeployRejected, match=re.escape(message)) as exc:
        validate_structure(_edit(edit), rig)
    assert "\n" not in str(exc.value)


def test_a_story_the_system_lacks_is_refused_when_compiling():
    doc = _edit(lambda d: d["inputs"][0].update(source="drift:4"))
    with pytest.raises(DeployRejected, match=re.escape("inputs[0].source='drift:4': system 'miso' has 3 stories")):
        validate(doc, RIG, run_preflight=False)


def test_shipped_switching_fis_passes_every_check_on_a_rig_with_its_load_cell():
    """Structure, the observer controller on the rig's system, timing on accelerations and forces, pre-flight."""
    from control.fis_observer import FISObserverController
    from runtime.deploy.validation import measure_timing

    doc = json.loads((SHIPPED / "miso_observer_switch.fis.json").read_text())
    verdict = validate(doc, CELLS, run_preflight=True)
    assert isinstance(verdict.controller, FISObserverController)
    assert verdict.timing.ok and verdict.timing.n_inputs > 2000
    assert 0 < verdict.preflight["J1"] < 1
    report = measure_timing(verdict.controller, verdict.fis, CELLS)
    assert report.max_us < CELLS.budget_us and not report.out_of_range
    with pytest.raises(DeployRejected, match="reads force:A"):
        validate(doc, RIG, run_preflight=False)


def test_rig_facts_list_the_load_cells():
    from drivers.rig_config import CONFIG_DIR, load_rig

    assert rig_facts(load_rig(CONFIG_DIR / "rig_mimo.toml"), {}).load_cells == ("A", "B")
    assert rig_facts({"name": "x"}, {"load_cells": ["B"]}).load_cells == ("B",)
    assert rig_facts({"name": "x"}, {}).load_cells == ()


def test_explicit_accelerometer_sources_in_order_still_deploy():
    doc = _edit(lambda d: [v.update(source=f"accel:{i + 1}") for i, v in enumerate(d["inputs"])])
    assert validate_structure(doc, RIG).is_accel_only
