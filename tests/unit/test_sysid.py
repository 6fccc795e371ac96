"""Identification building blocks: the frequency-domain frame response, modal peaks, the polish, the CLI's
argument checks, and system configs with an inline structure. Oracles are independent: scipy's
continuous-time ``lsim`` and the frame matrices written out here."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy import signal

from analysis.design.sysid_problem import SysidData
from analysis.identify.frame_model import frame_inputs, predict, rayleigh_zetas
from analysis.identify.modal import modal_peaks, stiffness_from_modes
from analysis.identify.polish import polish
from analysis.measured_data import MeasuredData
from core.errors import ConfigError, DataError
from runtime.cli import dispatch
from sim_plant.plant import load_system

MASSES = np.array([2.0, 1.5, 1.0])
K = np.array([9000.0, 7000.0, 5000.0])
ZETAS = np.array([0.02, 0.015, 0.01])


def _state_space(masses: np.ndarray, k: np.ndarray, zetas: np.ndarray) -> signal.StateSpace:
    """Ground acceleration -> absolute floor accelerations, the frame written out by hand."""
    n = len(masses)
    Kmat = np.array([[k[0] + k[1], -k[1], 0], [-k[1], k[1] + k[2], -k[2]], [0, -k[2], k[2]]])[:n, :n]
    M = np.diag(masses)
    w2, phi = np.linalg.eig(np.linalg.solve(M, Kmat))
    order = np.argsort(w2)
    w, phi = np.sqrt(w2[order]), phi[:, order]
    phi = phi / np.sqrt(np.diag(phi.T @ M @ phi))
    C = M @ phi @ np.diag(2 * zetas * w) @ phi.T @ M
    Minv = np.linalg.inv(M)
    A = np.block([[np.zeros((n, n)), np.eye(n)], [-Minv @ Kmat, -Minv @ C]])
    B = np.concatenate([np.zeros(n), -np.ones(n)])[:, None]
    Cout = np.hstack([-Minv @ Kmat, -Minv @ C])
    return signal.StateSpace(A, B, Cout, np.zeros((n, 1)))


def _band_limited_ground(n: int, dt: float, seed: int = 1) -> np.ndarray:
    rng = np.random.default_rng(seed)
    x = signal.sosfiltfilt(signal.butter(6, 30.0, fs=1 / dt, output="sos"), rng.standard_normal(n))
    x[: n // 20] *= np.linspace(0, 1, n // 20)
    x[-n // 4:] = 0.0  # quiet tail: the frame rings down inside the record
    return x


def test_frequency_domain_response_matches_a_continuous_time_simulation() -> None:
    dt = 0.002
    ag = _band_limited_ground(8000, dt)
    t = np.arange(len(ag)) * dt
    _, ref, _ = signal.lsim(_state_space(MASSES, K, ZETAS), ag, t, interp=True)
    accel, _ = predict(frame_inputs(ag, dt, 5.0), MASSES, K, ZETAS)
    ref = ref - ref.mean(axis=0)
    err = np.sqrt(np.mean((accel - accel.mean(axis=0) - ref) ** 2, axis=0) / np.mean(ref**2, axis=0))
    # lsim interpolates the input linearly between samples, off by ~(pi f dt)^2 / 6 (0.6 % at 30 Hz)
    assert np.all(err < 5e-3), err


def test_rayleigh_zetas_hold_the_ratio_in_both_chosen_modes() -> None:
    w = np.array([10.0, 30.0, 50.0])
    z = rayleigh_zetas(w, 0.04, (1, 3))
    assert z[0] == pytest.approx(0.04) and z[2] == pytest.approx(0.04) and z[1] < 0.04


def _measured(noise: float = 0.01, seed: int = 2) -> MeasuredData:
    dt = 0.002
    ag = _band_limited_ground(15000, dt, seed)
    t = np.arange(len(ag)) * dt
    _, acc, _ = signal.lsim(_state_space(MASSES, K, ZETAS), ag, t, interp=True)
    rng = np.random.default_rng(seed)
    acc = acc + noise * acc.std(axis=0) * rng.standard_normal(acc.shape)
    return MeasuredData(t, ag, acc, source="lsim")


def test_modal_peaks_find_the_frames_modes_and_stiffness_matches_them() -> None:
    data = SysidData.from_measured(_measured())
    est = modal_peaks(data.ground_accel_mps2, data.accel_mps2, data.dt_s, 3)
    w_true = np.sqrt(np.sort(np.linalg.eigvals(np.linalg.solve(np.diag(MASSES), np.array(
        [[K[0] + K[1], -K[1], 0], [-K[1], K[1] + K[2], -K[2]], [0, -K[2], K[2]]]))).real))
    np.testing.assert_allclose(est.freqs_hz, w_true / (2 * np.pi), rtol=0.03)
    k0 = stiffness_from_modes(MASSES, est)
    np.testing.assert_allclose(k0, K, rtol=0.1)


def test_polish_reaches_the_truth_and_reports_a_bound_it_is_held_at() -> None:
    data = SysidData.from_measured(_measured())
    inputs = frame_inputs(data.ground_accel_mps2, data.dt_s, 10.0)
    free = polish(data, inputs, MASSES, K * 1.1, ZETAS * 1.5, (K / 3, K * 3), (1e-4, 0.5), None)
    np.testing.assert_allclose(free.k_N_per_m, K, rtol=3e-3)
    np.testing.assert_allclose(free.zeta_modes, ZETAS, rtol=0.05)
    assert free.at_bounds == []
    held = polish(data, inputs, MASSES, K * 1.1, ZETAS, (K * 1.05, K * 3), (1e-4, 0.5), None)
    assert "k1" in held.at_bounds


def test_damper_commands_without_forces_are_refused() -> None:
    d = _measured()
    d.cmd_V["A"] = np.zeros(d.n_samples)
    with pytest.raises(DataError, match="damper_X_force_N"):
        SysidData.from_measured(d, {"A": 1})


def test_a_record_without_ground_motion_is_refused() -> None:
    d = _measured()
    d.ground_accel_mps2 = np.full(d.n_samples, 0.3)
    with pytest.raises(DataError, match="no excitation"):
        SysidData.from_measured(d)


def test_a_system_config_may_hold_its_structure_inline(tmp_path: Path) -> None:
    path = tmp_path / "bare.toml"
    path.write_text('name = "bare"\ndt_s = 0.001\n[structure]\nmasses_kg = [1.0, 1.0, 1.0]\n'
                    "story_stiffness_N_per_m = [3000.0, 2000.0, 1000.0]\ndamping_ratio = 0.02\n")
    system = load_system(path)
    assert system.n_dampers == 0 and system.structure.story_stiffness_N_per_m == (3000.0, 2000.0, 1000.0)
    path.write_text('name = "bad"\nstructure = 3\n')
    with pytest.raises(ConfigError, match="structure must be a path"):
        load_system(path)


@pytest.mark.parametrize("args", [["--pop", "100000000"], ["--pop", "7"], ["--gen", "0"], ["--masses", "1,abc,2"],
                                  ["--masses", "1,-2,3"], ["--out", "x.txt"]])
def test_identify_cli_refuses_bad_arguments_in_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                        args: list[str]) -> None:
    assert dispatch(["identify", str(tmp_path / "missing.csv"), *args, "--json"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("quakeloop identify: error:")


@pytest.mark.parametrize("ratios", [None, (0.02, 0.015, 0.01)])
def test_system_toml_round_trips_either_damping_form(tmp_path: Path, ratios: tuple[float, ...] | None) -> None:
    from analysis.identify.system_toml import system_toml
    from sim_plant.structure import ShearBuilding

    structure = ShearBuilding(tuple(MASSES), tuple(K), 0.0 if ratios else 0.03, (1, 2), 2.5, "frame",
                              ratios)
    base = load_system("miso")
    path = tmp_path / "frame.toml"
    path.write_text(system_toml("frame", structure, base, (), tmp_path))
    back = load_system(path).structure
    assert back.damping_form == ("modal" if ratios else "rayleigh")
    assert back.damping_ratios == ratios and back.damping_ratio == structure.damping_ratio
    np.testing.assert_allclose(back.damping_matrix(), structure.damping_matrix(), rtol=1e-7)


def test_identification_writes_per_mode_damping_only_for_a_clear_gain() -> None:
    from analysis.identify.polish import Fit
    from analysis.identify.run import PER_MODE_GAIN, damping_form

    def fit(nrmse: float, at_bounds: list[str] | None = None) -> Fit:
        return Fit(K, ZETAS, None, np.full(3, nrmse), None, at_bounds or [], 1)

    assert damping_form(fit(0.15), fit(0.011)) == "modal"
    assert damping_form(fit(0.0105), fit(0.0100)) == "rayleigh"  # one more parameter fitting the noise
    assert damping_form(fit(0.1), fit(0.1 * PER_MODE_GAIN * 1.01)) == "rayleigh"
    assert damping_form(fit(0.15), fit(0.011, ["zeta3"])) == "rayleigh"  # a ratio at its bound is not known
