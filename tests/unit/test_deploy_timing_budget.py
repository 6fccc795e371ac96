"""Timing a controller stops early once it is confirmed over budget, and the whole check has a deadline."""

from __future__ import annotations

import time

import numpy as np
import pytest

from runtime.deploy.fisview import parse_fis
from runtime.deploy.standin import example_fis
from runtime.deploy.validation import RETIME_ROUNDS, OverBudget, RigFacts, measure_timing, validate


class SlowController:
    """Takes 1 ms per evaluation whatever the input: 5x the 200 us budget of a 1 kHz rig."""

    name = "slow"

    def __init__(self) -> None:
        self.calls = 0

    def evaluate(self, x: np.ndarray) -> np.ndarray:
        self.calls += 1
        time.sleep(0.001)
        return np.array([0.5])

    def reset(self) -> None:
        pass


def test_a_slow_controller_is_timed_on_one_input_only():
    ctl = SlowController()
    fis = parse_fis(example_fis())
    t0 = time.monotonic()
    rep = measure_timing(ctl, fis, RigFacts("r"))
    assert not rep.ok and rep.max_us > 900 and rep.n_inputs == 1
    assert ctl.calls == 3 * (1 + RETIME_ROUNDS)  # 3 repeats, then each re-timing round
    assert time.monotonic() - t0 < 1.0  # against ~6,000 calls (> 6 s) when every input is timed


def test_a_check_past_its_deadline_is_refused():
    with pytest.raises(OverBudget, match="time budget"):
        validate(example_fis(), RigFacts("r"), run_preflight=False, deadline=time.monotonic() - 1)
