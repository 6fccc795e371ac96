"""The safety guard: limits, slew, NaN, every safe state, entry reasons, recovery after healthy ticks."""

from __future__ import annotations

import math

import numpy as np
import pytest

from core.errors import ConfigError
from runtime.guard import F_BUS, F_CONTROLLER, F_NAN, F_OVERRUN, F_STALE, GuardConfig, SafetyGuard


def _guard(**kw) -> SafetyGuard:
    base = {"v_max_V": (1.2, 1.0), "dt_s": 0.001, "slew_V_per_s": math.inf, "safe_state": "passive-off",
            "hold_ramp_s": 0.01, "stale_ticks": 10, "overrun_streak": 3, "recover_ticks": 5}
    base.update(kw)
    return SafetyGuard(GuardConfig(**base))


def test_clamps_each_damper_to_its_range() -> None:
    g = _guard()
    out = g.apply(np.array([2.0, -0.3]), 0)
    assert out.tolist() == [1.2, 0.0]
    assert g.clamped_ticks == 1 and not g.safe
    assert g.apply(np.array([0.5, 0.7]), 0).tolist() == [0.5, 0.7]


def test_slew_limit_per_tick() -> None:
    g = _guard(slew_V_per_s=100.0)  # 0.1 V per 1 ms tick
    seq = [g.apply(np.array([1.2, 1.0]), 0).copy() for _ in range(3)]
    assert np.allclose([s[0] for s in seq], [0.1, 0.2, 0.3])
    down = g.apply(np.array([0.0, 0.0]), 0)
    assert np.allclose(down, [0.2, 0.2])
    assert g.slew_limited_ticks == 4


def test_nan_command_goes_safe_and_is_counted() -> None:
    g = _guard()
    g.apply(np.array([0.8, 0.8]), 0)
    out = g.apply(np.array([np.nan, 0.5]), 0)
    assert g.safe and out.tolist() == [0.0, 0.0]
    assert g.nan_commands == 1 and g.entries == 1 and g.entries_by_reason["nan_command"] == 1
    assert g.faults & F_NAN
    g.apply(np.array([np.inf, 0.5]), 0)
    assert g.nan_commands == 2 and g.entries == 1  # still the same safe-state episode


def test_controller_failure_is_a_fault() -> None:
    g = _guard()
    g.apply(None, 0)
    assert g.safe and g.faults & F_CONTROLLER


@pytest.mark.parametrize("state,expected", [("passive-off", [0.0, 0.0]), ("passive-on", [1.2, 1.0])])
def test_passive_safe_states(state: str, expected: list[float]) -> None:
    g = _guard(safe_state=state, slew_V_per_s=1.0)  # safe output ignores the slew limit
    out = g.apply(np.array([0.0, 0.0]), F_STALE)
    assert g.safe and out.tolist() == expected


def test_hold_ramp_holds_last_command_and_ramps_to_zero() -> None:
    g = _guard(safe_state="hold-ramp", hold_ramp_s=0.004)  # 4 ticks
    g.apply(np.array([0.8, 0.4]), 0)
    outs = [g.apply(np.array([0.0, 0.0]), F_BUS)[0] for _ in range(6)]
    assert np.allclose(outs, [0.6, 0.4, 0.2, 0.0, 0.0, 0.0])


def test_fault_bits_from_inputs() -> None:
    g = _guard()
    assert g.fault_bits(10, True, 2) == 0
    assert g.fault_bits(11, True, 0) == F_STALE
    assert g.fault_bits(0, False, 0) == F_BUS
    assert g.fault_bits(0, True, 3) == F_OVERRUN


def test_leaves_safe_state_only_after_healthy_ticks_then_slews() -> None:
    g = _guard(recover_ticks=5, slew_V_per_s=200.0)  # 0.2 V per tick on recovery
    g.apply(np.array([1.0, 1.0]), F_STALE)
    assert g.safe
    for _ in range(4):
        out = g.apply(np.array([1.0, 1.0]), 0)
        assert g.safe and out.tolist() == [0.0, 0.0]
    g.apply(np.array([1.0, 1.0]), F_STALE)  # a fault during recovery restarts the count
    for _ in range(4):
        g.apply(np.array([1.0, 1.0]), 0)
    assert g.safe
    out = g.apply(np.array([1.0, 1.0]), 0)
    assert not g.safe and np.allclose(out, [0.2, 0.2])  # bumpless: slews up from the safe output
    assert g.entries == 1 and g.entries_by_reason["stale_sensor"] == 1


def test_config_checks() -> None:
    with pytest.raises(ConfigError):
        GuardConfig(v_max_V=(1.2,), safe_state="explode")
    with pytest.raises(ConfigError):
        GuardConfig(v_max_V=(0.0,))
    with pytest.raises(ConfigError):
        GuardConfig(v_max_V=(1.2,), slew_V_per_s=0.0)
