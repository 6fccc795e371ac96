"""FISController: a FIS file as a runtime controller (3 floor accelerations in, one voltage per damper out)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import fis as fis_files
from core.errors import ConfigError
from fis.compiled import evaluate_reference
from fis.controller import FISController
from fis.model import thesis_shape
from runtime.controllers import make_controller

STARTER = Path(__file__).resolve().parents[2] / "configs" / "controllers" / "miso_starter.fis.json"


def test_make_controller_loads_json_and_fis_and_they_agree() -> None:
    from_json = make_controller(str(STARTER), 1)
    from_fis = make_controller(str(STARTER.with_suffix("")), 1)  # miso_starter.fis
    assert isinstance(from_json, FISController) and isinstance(from_fis, FISController)
    X = np.random.default_rng(0).uniform(-1.2, 1.2, (100, 3))
    np.testing.assert_array_equal(from_json.evaluate_batch(X), from_fis.evaluate_batch(X))


def test_starter_voltages_stay_in_range_and_grow_with_first_mode_motion() -> None:
    ctrl = FISController.from_file(STARTER, 1)
    X = np.random.default_rng(1).uniform(-1.5, 1.5, (500, 3))
    volts = ctrl.evaluate_batch(X)
    assert volts.shape == (500, 1) and volts.min() >= 0.0 and volts.max() <= 1.2
    quiet = ctrl.evaluate(np.zeros(3))[0]
    moderate = ctrl.evaluate(np.array([0.2, 0.35, 0.45]))[0]
    strong = ctrl.evaluate(np.array([0.5, 0.8, 1.0]))[0]
    assert quiet < 0.35 and quiet < moderate < strong and strong > 1.0  # a centroid never reaches 0 V exactly


def test_evaluate_exposes_firing_and_matches_reference() -> None:
    ctrl = FISController.from_file(STARTER, 1)
    x = np.array([0.3, -0.2, 0.5])
    out = ctrl.evaluate(x)
    assert out.shape == (1,) and ctrl.firing.shape == (10,)
    assert out[0] == pytest.approx(evaluate_reference(ctrl.fis, x, n_grid=200_001)[0], abs=1e-4)
    assert ctrl.compiled.n_rules == 10 and ctrl.name == "FIS miso_starter"


def test_output_count_must_match_dampers_and_inputs_must_be_three(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="1 outputs but the system has 2 dampers"):
        FISController.from_file(STARTER, 2)
    two_inputs = thesis_shape([[0.0, 0.0]] * 3, [[0.2, 0.2]] * 3, [[0.5]] * 3, [[0.1]] * 3)
    path = tmp_path / "two.json"
    fis_files.save(two_inputs, path)
    with pytest.raises(ConfigError, match="2 inputs; a controller FIS needs 3"):
        FISController.from_file(path, 1)


def test_a_pickled_controller_evaluates_like_the_original_and_updates_its_firing() -> None:
    """The deploy verifier process compiles and pickles the controller the runtime then swaps in."""
    import pickle

    ctrl = FISController.from_file(STARTER, 1)
    ctrl.evaluate(np.zeros(3))  # the pickled state carries this call's output and firing
    copy = pickle.loads(pickle.dumps(ctrl, protocol=pickle.HIGHEST_PROTOCOL))
    for x in np.random.default_rng(4).uniform(-1.2, 1.2, (20, 3)):
        expected = ctrl.evaluate(x).copy()
        np.testing.assert_array_equal(copy.evaluate(x), expected)
        np.testing.assert_array_equal(copy.firing, ctrl.firing)
    assert copy.evaluate(np.array([0.5, 0.8, 1.0])) is copy.compiled.output  # still the reused buffer
