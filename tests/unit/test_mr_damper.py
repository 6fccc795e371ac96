"""Bouc-Wen truth model: accuracy against Radau, hysteresis shape, signs, A vs B, config errors."""

from __future__ import annotations

from functools import lru_cache

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from core.errors import ConfigError
from sim_plant.mr_damper import (
    BoucWenParams,
    bouc_wen_from_dict,
    bw_force_py,
    bw_prescribed,
    bw_rhs,
    load_bouc_wen,
)

DT_S = 0.001
AMP_CM, FREQ_HZ = 2.0, 2.5  # within the thesis's +-35 mm, +-30 cm/s operating range


@pytest.fixture(scope="module")
def dampers() -> dict[str, BoucWenParams]:
    return {name: load_bouc_wen(f"configs/dampers/damper_{name}.toml") for name in "AB"}


def _sine(duration_s: float = 1.2) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    t = np.arange(0.0, duration_s + 1e-12, DT_S)
    w = 2 * np.pi * FREQ_HZ
    return t, AMP_CM * np.sin(w * t), AMP_CM * w * np.cos(w * t)


def _forces(p: BoucWenParams, volts: float, nsub: int = 4, duration_s: float = 1.2):
    t, x, v = _sine(duration_s)
    return t, x, v, bw_prescribed(p.packed(), x, v, np.full_like(t, volts), DT_S, nsub)


@lru_cache(maxsize=8)
def _radau_forces(p: BoucWenParams, volts: float, duration_s: float) -> np.ndarray:
    t, x, v = _sine(duration_s)
    w = 2 * np.pi * FREQ_HZ
    pk = p.packed()
    rhs = bw_rhs(pk, lambda s: AMP_CM * np.sin(w * s), lambda s: AMP_CM * w * np.cos(w * s), lambda s: volts)
    sol = solve_ivp(rhs, (0.0, t[-1]), np.zeros(3), method="Radau", rtol=1e-9, atol=1e-12, t_eval=t)
    return np.array([bw_force_py(pk, sol.y[:, i], x[i], v[i]) for i in range(len(t))])


def _rel_rms(a: np.ndarray, ref: np.ndarray) -> float:
    return float(np.sqrt(np.mean((a - ref) ** 2) / np.mean(ref**2)))


@pytest.mark.parametrize("name, volts", [("A", 0.0), ("A", 1.2), ("B", 1.2)])
def test_matches_radau_reference(dampers: dict, name: str, volts: float) -> None:
    """4 substeps at 1 ms: relative RMS force error ~2e-4 at 1.2 V (measured); halves with 2x substeps."""
    ref = _radau_forces(dampers[name], volts, 1.0)
    err4 = _rel_rms(_forces(dampers[name], volts, 4, 1.0)[3], ref)
    err8 = _rel_rms(_forces(dampers[name], volts, 8, 1.0)[3], ref)
    assert err4 < 5e-4
    assert err8 < err4 / 2


def test_zero_motion_gives_exactly_zero_force(dampers: dict) -> None:
    t = np.arange(0.0, 0.5, DT_S)
    for p in dampers.values():
        f = bw_prescribed(p.packed(), np.zeros_like(t), np.zeros_like(t), np.full_like(t, 1.2), DT_S, 4)
        assert np.all(f == 0.0)


def test_force_resists_extension(dampers: dict) -> None:
    """The returned force acts on the floor above: opposite to the extension velocity (post-yield)."""
    for p in dampers.values():
        for volts in (0.0, 1.2):
            _, _, v, f = _forces(p, volts)
            fast = np.abs(v) > 5.0
            assert np.all(f[fast] * v[fast] < 0.0)
            assert np.mean(f * v > 0.0) < 0.02


def _branch_slope(t: np.ndarray, v: np.ndarray, f: np.ndarray, lo: float, hi: float) -> float:
    """dF/dv on the decelerating branch of the last cycle, for v in (lo, hi) (N per cm/s)."""
    last = (t > 0.8) & (t < 1.2) & (np.gradient(v) < 0) & (v > lo) & (v < hi)
    return float(np.polyfit(v[last], f[last], 1)[0])


@pytest.mark.parametrize("volts", [0.0, 1.2])
def test_force_velocity_loop_has_pre_and_post_yield_slopes(dampers: dict, volts: float) -> None:
    """Pre-yield (|v| small) much stiffer than post-yield; post-yield slope ~ c0 (x force_scale)."""
    for p in dampers.values():
        t, _, v, f = _forces(p, volts)
        pre = -_branch_slope(t, v, f, -1.5, 1.5)
        post = -_branch_slope(t, v, f, 12.0, 30.0)
        u_model = volts * p.model_voltage_max_V / p.cmd_max_V
        if p.voltage_law == "saturating":
            us = p.saturation_V * p.model_voltage_max_V / p.cmd_max_V
            u_model = p.model_voltage_max_V * (1 - np.exp(-u_model / us)) / (1 - np.exp(-p.model_voltage_max_V / us))
        c0_scaled = p.force_scale * (p.c0a + p.c0b * p.controllable_fraction * u_model)
        assert 0.7 * c0_scaled < post < 1.0 * c0_scaled
        assert pre > 3.0 * post


def test_loop_area_grows_with_voltage(dampers: dict) -> None:
    for p in dampers.values():
        areas = []
        for volts in (0.0, 0.4, 0.8, 1.2):
            t, x, _, f = _forces(p, volts)
            last = t >= 0.8  # one full cycle at 2.5 Hz, after the start-up transient
            areas.append(abs(np.trapezoid(f[last], x[last])))
        assert np.all(np.diff(areas) > 0), areas


def _controllable_increments(p: BoucWenParams) -> np.ndarray:
    peaks = []
    for volts in (0.0, 0.6, 1.2):
        t, _, _, f = _forces(p, volts)
        peaks.append(np.abs(f[t >= 0.8]).max())
    return np.array(peaks) - peaks[0]


def test_damper_a_is_weaker_and_more_linear_than_b(dampers: dict) -> None:
    inc_a, inc_b = _controllable_increments(dampers["A"]), _controllable_increments(dampers["B"])
    assert inc_a[2] < 0.6 * inc_b[2]                      # dead coil: much less controllable force
    assert inc_a[1] / inc_a[2] == pytest.approx(0.5, abs=0.05)  # linear law: half the voltage, half the force
    assert inc_b[1] / inc_b[2] > 0.75                     # saturating law: most of it by 0.6 V


def test_peak_force_is_that_of_a_20kN_device(dampers: dict) -> None:
    t, _, _, f = _forces(dampers["B"], 1.2)
    assert 15e3 < np.abs(f[t >= 0.8]).max() < 30e3


def test_voltage_filter_reaches_the_command_exponentially(dampers: dict) -> None:
    """The current driver: u(t) = u_cmd (1 - e^{-eta t}); a step's force rises over ~3/eta."""
    p = dampers["A"]
    t, x, v = _sine(1.2)
    step = np.where(t >= 0.6, 1.2, 0.0)
    f_step = bw_prescribed(p.packed(), x, v, step, DT_S, 4)
    f_on = _forces(p, 1.2)[3]
    late = t >= 0.6 + 5.0 / p.eta + 0.2
    np.testing.assert_allclose(f_step[late], f_on[late], rtol=0.02, atol=50.0)
    assert not np.allclose(f_step[(t > 0.6) & (t < 0.605)], f_on[(t > 0.6) & (t < 0.605)], rtol=0.02)


@pytest.mark.parametrize("key, value", [("c0a", -1.0), ("eta", 0.0), ("controllable_fraction", 2.0),
                                        ("voltage_law", "cubic"), ("substeps", 0)])
def test_bad_parameters_are_config_errors_naming_the_key(key: str, value: object) -> None:
    with pytest.raises(ConfigError, match=key):
        BoucWenParams(**{key: value})


def test_unknown_key_and_wrong_model_in_damper_file() -> None:
    with pytest.raises(ConfigError, match="colour"):
        bouc_wen_from_dict({"model": "bouc_wen", "spencer": {"colour": 1.0}})
    with pytest.raises(ConfigError, match="fis"):
        bouc_wen_from_dict({"model": "fis"})


def test_coarse_substeps_stay_stable_and_converge_at_second_order(dampers: dict) -> None:
    """Even one 1 ms substep stays on the yield surface (|z| projection); halving h quarters the error."""
    ref = _radau_forces(dampers["B"], 1.2, 1.0)
    errs = [_rel_rms(_forces(dampers["B"], 1.2, nsub, 1.0)[3], ref) for nsub in (1, 2, 4)]
    assert errs[0] < 1e-2
    assert errs[0] / errs[1] > 3.0 and errs[1] / errs[2] > 3.0
