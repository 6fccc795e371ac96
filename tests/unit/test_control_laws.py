"""The observer and the baseline laws: the nonlinear plant is the oracle for the observer; the laws'
matrices are checked against their defining equations, their switching rules against hand cases."""

from __future__ import annotations

import numpy as np
import pytest

from analysis.simulation import simulate
from control.base import ForceSensing
from control.clipped_optimal import ClippedOptimal, LQRWeights, lqr_gain
from control.lyapunov import Lyapunov, lyapunov_matrix
from control.observer import FloorAccelObserver
from control.registry import build_controller
from control.skyhook import Skyhook
from core.errors import ConfigError
from runtime.controllers import Passive
from sim_plant.ground_motion import artificial_earthquake
from sim_plant.plant import load_system


def _rms_rel(est: np.ndarray, true: np.ndarray) -> np.ndarray:
    return np.sqrt(np.mean((est - true) ** 2, axis=0)) / np.sqrt(np.mean(true**2, axis=0))


@pytest.mark.parametrize("config", ["miso", "mimo"])
def test_observer_tracks_the_bouc_wen_plant_and_needs_the_force(config: str) -> None:
    """Fed the plant's accelerations and damper forces, the estimate follows the true (nonlinear) states."""
    system = load_system(config)
    motion = artificial_earthquake(dt_s=system.dt_s, seed=7, duration_s=10.0).scaled_to(150)
    r = simulate(system, Passive(system.n_dampers, 0.6), motion)
    n = system.n_floors

    def run(force_gain: float) -> np.ndarray:
        obs = FloorAccelObserver(system)
        return np.array([obs.update(r.accel_mps2[k], force_gain * r.force_N[k]).copy() for k in range(len(r.t_s))])

    X = run(1.0)
    assert np.all(_rms_rel(X[:, :n], r.disp_m) < 0.01)
    assert np.all(_rms_rel(X[:, n:], r.vel_mps) < 0.10)
    blind = run(0.0)  # without the load cells the damper force is an unmodelled disturbance
    assert np.all(_rms_rel(blind[:, n:], r.vel_mps) > 3 * _rms_rel(X[:, n:], r.vel_mps))


def test_lqr_gain_solves_the_riccati_equation_and_stabilizes() -> None:
    system = load_system("mimo")
    w = LQRWeights(drift_weight=10.0, accel_weight=1.0)
    K = lqr_gain(system, w)
    dm = system.discrete()
    assert K.shape == (2, 6)
    assert np.max(np.abs(np.linalg.eigvals(dm.Ad - dm.Bf @ K))) < np.max(np.abs(np.linalg.eigvals(dm.Ad)))
    # K minimizes the cost: perturbing it raises the closed-loop cost of a unit initial state
    n = system.n_floors
    drift = np.hstack([dm.T, np.zeros((n, n))]) / w.drift_ref_m

    def cost(Kx: np.ndarray) -> float:
        x, total = np.eye(6)[0] * 0.01, 0.0
        for _ in range(3000):
            f = -Kx @ x
            a = (dm.Ca @ x + dm.Da @ f) / w.accel_ref_mps2
            total += w.drift_weight * np.sum((drift @ x) ** 2) + w.accel_weight * a @ a
            total += np.sum((f / w.force_ref_N) ** 2)
            x = dm.Ad @ x + dm.Bf @ f
        return total

    base = cost(K)
    assert base < cost(K * 1.2) and base < cost(K * 0.8)


def test_clipped_optimal_switches_on_when_the_force_must_grow() -> None:
    system = load_system("miso")
    c = ClippedOptimal(system, 1.2)
    x = np.zeros(6)
    x[3] = 0.05  # floor 1 moving at +5 cm/s
    fc = -(c.K @ x)[0]
    assert c.switch_on(x, np.array([0.5 * fc]))[0]          # same sign, too small: on
    assert not c.switch_on(x, np.array([2.0 * fc]))[0]      # same sign, too large: off
    assert not c.switch_on(x, np.array([-0.5 * fc]))[0]     # opposite sign: off


def test_lyapunov_matrix_and_rule() -> None:
    system = load_system("miso")
    P = lyapunov_matrix(system)
    A = system.structure.continuous(system.stories).A
    n = system.n_floors
    Q = np.zeros((6, 6))
    Q[:n, :n], Q[n:, n:] = system.structure.stiffness_matrix(), system.structure.mass_matrix()
    assert np.allclose(A.T @ P + P @ A, -Q, atol=1e-6 * np.abs(Q).max())
    assert np.all(np.linalg.eigvalsh((P + P.T) / 2) > 0)
    law = Lyapunov(system, 1.2)
    x = np.zeros(6)
    x[3] = 0.1
    s = x @ law.PB
    assert law.switch_on(x, np.array([-np.sign(s[0]) * 1000.0]))[0]
    assert not law.switch_on(x, np.array([np.sign(s[0]) * 1000.0]))[0]


def test_skyhook_integrates_absolute_velocity_with_a_leak() -> None:
    system = load_system("miso")
    sky = Skyhook(system, 1.2, leak_Hz=0.1)
    for _ in range(1000):  # 1 s of 1 m/s^2 on every floor
        sky.evaluate(np.ones(3))
    keep = np.exp(-2 * np.pi * 0.1 * system.dt_s)
    expected = system.dt_s * (1 - keep**1000) / (1 - keep)
    assert sky.abs_velocity_mps == pytest.approx(np.full(3, expected))
    sky.reset()
    assert np.all(sky.abs_velocity_mps == 0)


@pytest.mark.parametrize("name", ["clipped-optimal", "skyhook", "lyapunov"])
def test_named_laws_switch_and_beat_passive_off_on_drift(name: str) -> None:
    """On a short quake each law switches (not stuck on or off) and reduces peak drift below passive-off."""
    system = load_system("miso")
    law = build_controller(name, system)
    assert isinstance(law, ForceSensing)
    motion = artificial_earthquake(dt_s=system.dt_s, seed=11, duration_s=8.0).scaled_to(100)
    r = simulate(system, law, motion)
    off = simulate(system, Passive(1, 0.0), motion)
    on_share = float(np.mean(r.cmd_V > 0))
    assert 0.05 < on_share < 0.95
    assert r.peak_drift_m().max() < off.peak_drift_m().max()


def test_law_config_errors_name_the_key(tmp_path) -> None:
    system = load_system("miso")
    bad = tmp_path / "c.toml"
    bad.write_text('law = "clipped-optimal"\n[lqr]\ndrift_wieght = 1.0\n')
    with pytest.raises(ConfigError, match="drift_wieght"):
        build_controller(str(bad), system)
    bad.write_text('law = "fuzzy"\n')
    with pytest.raises(ConfigError, match="fuzzy"):
        build_controller(str(bad), system)
    bad.write_text('law = "clipped-optimal"\n[lqr]\ndrift_weight = -1\n')
    with pytest.raises(ConfigError, match="drift_weight"):
        build_controller(str(bad), system)
