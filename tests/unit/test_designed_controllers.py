"""The shipped designed controllers load as the loop loads them, for the system they are named after."""

from __future__ import annotations

import numpy as np
import pytest

from core.array_table import ArrayTable
from fis.controller import FISController
from sim_plant.plant import CONFIG_DIR, load_system


@pytest.mark.parametrize("config", ["miso", "mimo"])
def test_designed_fis_fits_its_system_and_the_loop_array_table(config: str) -> None:
    system = load_system(config)
    path = CONFIG_DIR / "controllers" / f"{config}_designed.fis.json"
    controller = FISController.from_file(path, system.n_dampers)
    assert controller.fis.n_outputs == system.n_dampers
    c = controller.compiled
    # every array the compiled tick reads through its table must be C-contiguous (a 2-output FIS was not)
    ArrayTable([c.rule_curve, c.rule_bounds, c.rule_mom], ["rule_curve", "rule_bounds", "rule_mom"])
    cmd = controller.evaluate(np.array([0.5, -1.0, 2.0]))
    assert cmd.shape == (system.n_dampers,) and ((cmd >= 0) & (cmd <= 1.2)).all()
