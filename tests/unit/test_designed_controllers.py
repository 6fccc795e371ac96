"""The shipped designed controllers load as the loop loads them, for the system they are named after."""

from __future__ import annotations

import numpy as np
import pytest

from control.registry import build_controller
from core.array_table import ArrayTable
from fis.controller import FISController
from fis.json_format import load_json
from sim_plant.plant import CONFIG_DIR, load_system

SHIPPED = [("miso", "designed"), ("mimo", "designed"), ("miso", "accel_only")]


@pytest.mark.parametrize(("config", "kind"), SHIPPED)
def test_designed_fis_fits_its_system_and_the_loop(config: str, kind: str) -> None:
    system = load_system(config)
    path = CONFIG_DIR / "controllers" / f"{config}_{kind}.fis.json"
    if kind == "accel_only":
        assert load_json(path).is_accel_only  # the thesis's form, documented as such
    controller = build_controller(str(path), system)
    if isinstance(controller, FISController):  # the compiled tick's form
        c = controller.compiled
        # every array the compiled tick reads through its table must be C-contiguous (a 2-output FIS was not)
        ArrayTable([c.rule_curve, c.rule_bounds, c.rule_mom], ["rule_curve", "rule_bounds", "rule_mom"])
    else:  # observer inputs or switching outputs: the loop's generic update stage, forces first
        controller.sense_force(np.full(system.n_dampers, 2.0e3))  # type: ignore[attr-defined]
    cmd = controller.evaluate(np.array([0.5, -1.0, 2.0]))
    assert cmd.shape == (system.n_dampers,) and ((cmd >= 0) & (cmd <= 1.2)).all()
