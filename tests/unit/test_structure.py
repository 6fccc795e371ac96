"""Structure model: modes against independent eigen-solutions, free decay, exact discretization."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from core.errors import ConfigError
from sim_plant.plant import load_system
from sim_plant.structure import ShearBuilding, load_structure, structure_from_dict

STRUCTURE_TOML = "configs/structures/ncree_3dof.toml"


@pytest.fixture(scope="module")
def building() -> ShearBuilding:
    return load_structure(STRUCTURE_TOML)


def test_default_modes_match_the_decoded_thesis(building: ShearBuilding) -> None:
    w, _ = building.undamped_modes()
    np.testing.assert_allclose(w / (2 * np.pi), [1.00, 3.18, 4.97], atol=0.01)


def test_modes_match_eigenvalues_of_the_state_matrix(building: ShearBuilding) -> None:
    """|lambda| of A = [[0, I], [-M^-1 K, -M^-1 C]] is w_n and -Re(lambda)/|lambda| is zeta."""
    A = building.continuous().A
    lam = np.linalg.eig(A).eigenvalues
    lam = lam[lam.imag > 0]
    order = np.argsort(np.abs(lam))
    wn = np.abs(lam[order])
    zeta = -lam[order].real / wn
    w, _ = building.undamped_modes()
    np.testing.assert_allclose(wn, w, rtol=1e-9)
    np.testing.assert_allclose(zeta, building.modal_damping_ratios(), rtol=1e-9)
    np.testing.assert_allclose(zeta[[0, 2]], building.damping_ratio, rtol=1e-9)


def test_modes_match_the_characteristic_polynomial(building: ShearBuilding) -> None:
    """Roots of det(K - w^2 M) = 0 from numpy's polynomial of M^-1 K, independent of scipy's eigh."""
    D = np.linalg.inv(building.mass_matrix()) @ building.stiffness_matrix()
    w2 = np.sort(np.roots(np.poly(D)).real)
    w, _ = building.undamped_modes()
    np.testing.assert_allclose(np.sqrt(w2), w, rtol=1e-9)


def _free_decay_zeta(building: ShearBuilding, mode: int, dt_s: float = 0.001, periods: int = 8) -> float:
    """Release the building from a mode shape, step it with the discrete model, fit the log decrement."""
    w, phi = building.undamped_modes()
    dm = building.discretize(dt_s)
    n = building.n_floors
    x = np.concatenate([phi[:, mode - 1] * 0.01, np.zeros(n)])
    steps = int(periods * 2 * np.pi / w[mode - 1] / dt_s)
    top = np.empty(steps)
    for k in range(steps):
        top[k] = x[n - 1]
        x = dm.Ad @ x
    peaks = [k for k in range(1, steps - 1) if top[k - 1] < top[k] >= top[k + 1] and top[k] > 0]
    delta = np.log(top[peaks[0]] / top[peaks[-1]]) / (len(peaks) - 1)
    return float(delta / np.sqrt(4 * np.pi**2 + delta**2))


@pytest.mark.parametrize("mode", [1, 3])
def test_free_decay_gives_zeta_in_the_rayleigh_modes(building: ShearBuilding, mode: int) -> None:
    assert _free_decay_zeta(building, mode) == pytest.approx(building.damping_ratio, rel=1e-3)


def test_free_decay_mode_2_is_less_damped_as_rayleigh_predicts(building: ShearBuilding) -> None:
    z2 = _free_decay_zeta(building, 2)
    assert z2 == pytest.approx(building.modal_damping_ratios()[1], rel=1e-3)
    assert z2 < building.damping_ratio


@pytest.mark.parametrize("hold", ["foh", "zoh"])
def test_discretization_matches_a_fine_reference_integration(building: ShearBuilding, hold: str) -> None:
    """Van Loan ZOH/FOH against DOP853 at rtol 1e-11 with the same held force and ground input."""
    dt = 0.01
    rng = np.random.default_rng(7)
    N = 101
    ag = rng.standard_normal(N)
    f = rng.standard_normal((N, 1)) * 5e3
    cm = building.continuous((1,))
    dm = cm.discretize(dt, hold)
    x = np.zeros(6)
    xs = [x]
    for k in range(N - 1):
        x = dm.Ad @ x + dm.Bg0 * ag[k] + dm.Bg1 * ag[k + 1] + dm.Bf @ f[k]
        xs.append(x)
    ref = [np.zeros(6)]
    for k in range(N - 1):
        t0 = k * dt

        def rhs(t: float, s: np.ndarray, k: int = k, t0: float = t0) -> np.ndarray:
            g = ag[k] + (ag[k + 1] - ag[k]) * (t - t0) / dt if hold == "foh" else ag[k]
            return cm.A @ s + cm.Bg[:, 0] * g + cm.Bf @ f[k]

        sol = solve_ivp(rhs, (t0, t0 + dt), ref[-1], method="DOP853", rtol=1e-11, atol=1e-14)
        ref.append(sol.y[:, -1])
    xs, ref = np.array(xs), np.array(ref)
    err = np.max(np.abs(xs - ref), axis=0) / np.max(np.abs(ref), axis=0)
    assert np.all(err < 1e-9), err  # measured ~2e-12


def test_absolute_acceleration_output_is_the_equation_of_motion(building: ShearBuilding) -> None:
    """a_abs = u'' + ag, with u'' from the continuous model, for any state and force."""
    cm = building.continuous((1, 3))
    rng = np.random.default_rng(3)
    x, f, ag = rng.standard_normal(6), rng.standard_normal(2) * 1e3, 0.7
    xdot = cm.A @ x + cm.Bg[:, 0] * ag + cm.Bf @ f
    np.testing.assert_allclose(cm.Ca @ x + cm.Da @ f, xdot[3:] + ag, rtol=1e-12)


def test_mimo_places_damper_b_in_story_3_with_the_right_signs() -> None:
    system = load_system("mimo")
    assert system.stories == (1, 3)
    L = system.structure.influence(system.stories)
    np.testing.assert_array_equal(L[:, 0], [1.0, 0.0, 0.0])   # A: ground reacts, floor 1 pushed
    np.testing.assert_array_equal(L[:, 1], [0.0, -1.0, 1.0])  # B: floor 3 pushed, floor 2 reacts
    m = np.asarray(system.structure.masses_kg)
    np.testing.assert_allclose(system.structure.continuous(system.stories).Da[:, 1], [0, -1 / m[1], 1 / m[2]])


def test_drift_matrix_gives_story_drifts(building: ShearBuilding) -> None:
    u = np.array([1.0, 3.0, 6.0])
    np.testing.assert_array_equal(building.drift_matrix() @ u, [1.0, 2.0, 3.0])


@pytest.mark.parametrize("change, key", [
    ({"masses_kg": [1.0, 2.0]}, "masses_kg"),
    ({"damping_ratio": 1.5}, "damping_ratio"),
    ({"story_stiffness_N_per_m": [1.0, -2.0, 3.0]}, "story_stiffness_N_per_m"),
    ({"rayleigh_modes": [1, 1]}, "rayleigh_modes"),
    ({"colour": "red"}, "colour"),
])
def test_bad_structure_config_names_the_key(change: dict, key: str) -> None:
    data = {"masses_kg": [1.0, 1.0, 1.0], "story_stiffness_N_per_m": [1.0, 1.0, 1.0], "damping_ratio": 0.05}
    data.update(change)
    with pytest.raises(ConfigError, match=key):
        structure_from_dict(data)


def test_bad_discretization_arguments_are_config_errors(building: ShearBuilding) -> None:
    with pytest.raises(ConfigError, match="dt_s"):
        building.discretize(0.0)
    with pytest.raises(ConfigError, match="ground_hold"):
        building.discretize(0.001, ground_hold="cubic")
    with pytest.raises(ConfigError, match="story 4"):
        building.influence((4,))


# ----------------------------------------------------------------------------------------------
# Modal damping (one ratio per mode) and the Rayleigh form kept as it was.

MODAL_RATIOS = (0.02, 0.01, 0.015)


def _modal(building: ShearBuilding, ratios: tuple[float, ...] = MODAL_RATIOS) -> ShearBuilding:
    return building.with_changes(damping_ratio=0.0, damping_ratios=ratios)


def _state_matrix_zetas(A: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(|lambda|, -Re(lambda)/|lambda|) of the oscillatory poles, ascending: numpy's eig, not scipy's eigh."""
    lam = np.linalg.eig(A).eigenvalues
    lam = lam[lam.imag > 0]
    lam = lam[np.argsort(np.abs(lam))]
    return np.abs(lam), -lam.real / np.abs(lam)


def test_modal_damping_gives_the_requested_ratio_in_every_mode(building: ShearBuilding) -> None:
    modal = _modal(building)
    wn, zeta = _state_matrix_zetas(modal.continuous().A)
    np.testing.assert_allclose(zeta, MODAL_RATIOS, rtol=1e-9)
    # classical damping leaves the undamped frequencies where K and M put them
    np.testing.assert_allclose(wn, building.undamped_modes()[0], rtol=1e-9)
    assert modal.damping_form == "modal" and building.damping_form == "rayleigh"


def test_the_discretized_plant_holds_the_modal_damping(tmp_path) -> None:
    """A system config with damping_ratios: the plant's discrete Ad, mapped back by log, has the ratios."""
    path = tmp_path / "modal.toml"
    path.write_text('name = "modal"\ndt_s = 0.002\n[structure]\nmasses_kg = [5800.0, 5800.0, 6840.0]\n'
                    "story_stiffness_N_per_m = [1.0e6, 1.75e6, 2.0e6]\ndamping_ratios = [0.02, 0.01, 0.015]\n")
    system = load_system(path)
    assert system.structure.damping_ratios == MODAL_RATIOS
    lam = np.log(np.linalg.eigvals(system.discrete().Ad).astype(complex)) / system.dt_s
    lam = lam[lam.imag > 0]
    lam = lam[np.argsort(np.abs(lam))]
    np.testing.assert_allclose(-lam.real / np.abs(lam), MODAL_RATIOS, rtol=1e-9)
    assert _free_decay_zeta(system.structure, 2) == pytest.approx(MODAL_RATIOS[1], rel=1e-3)


@pytest.mark.parametrize("config", ["miso", "mimo"])
def test_rayleigh_configs_keep_their_damping_matrix(config: str) -> None:
    """C = a M + b K with zeta in modes 1 and 3, from numpy's eig of M^-1 K (not the structure's eigh)."""
    s = load_system(config).structure
    M, K = np.diag(s.masses_kg), s.stiffness_matrix()
    w = np.sqrt(np.sort(np.linalg.eigvals(np.linalg.inv(M) @ K).real))
    wi, wj = w[s.rayleigh_modes[0] - 1], w[s.rayleigh_modes[1] - 1]
    a, b = 2 * s.damping_ratio * wi * wj / (wi + wj), 2 * s.damping_ratio / (wi + wj)
    C = s.damping_matrix()
    np.testing.assert_allclose(C, a * M + b * K, rtol=1e-12, atol=1e-12 * np.max(np.abs(C)))
    # and the modal form given Rayleigh's own ratios is the same matrix (Rayleigh damping is classical)
    C_modal = _modal(s, tuple(s.modal_damping_ratios())).damping_matrix()
    np.testing.assert_allclose(C_modal, C, rtol=1e-9, atol=1e-9 * np.max(np.abs(C)))


def test_damping_change_and_an_appended_mode_keep_the_modal_form(building: ShearBuilding) -> None:
    from sim_plant.effects import change_structure

    modal = _modal(building)
    scaled = change_structure(modal, "damping_change", {"factor": 2.0})
    np.testing.assert_allclose(scaled.modal_damping_ratios(), 2 * np.array(MODAL_RATIOS), rtol=1e-12)
    aug = change_structure(modal, "unmodeled_mode", {"floor": 3, "hz": 9.0, "mass_ratio": 1e-4, "zeta": 0.02})
    frame_C = aug.damping_matrix()[:3, :3].copy()
    frame_C[2, 2] -= aug.appendage_damping_Ns_per_m  # the oscillator's dashpot acts on floor 3
    np.testing.assert_allclose(frame_C, modal.damping_matrix(), rtol=1e-12)


@pytest.mark.parametrize("change, key", [
    ({"damping_ratios": [0.02, 0.01]}, "damping_ratios"),
    ({"damping_ratios": [0.02, 0.0, 0.01]}, "damping_ratios"),
    ({"damping_ratios": [0.02, 1.0, 0.01]}, "damping_ratios"),
    ({"damping_ratios": 0.02}, "damping_ratios"),
    ({"damping_ratios": [0.02, 0.01, 0.01], "damping_ratio": 0.05}, "not both"),
    ({"damping_ratios": [0.02, 0.01, 0.01], "rayleigh_modes": [1, 3]}, "rayleigh_modes"),
])
def test_bad_modal_damping_names_the_key(change: dict, key: str) -> None:
    data = {"masses_kg": [1.0, 1.0, 1.0], "story_stiffness_N_per_m": [1.0, 1.0, 1.0]}
    data.update(change)
    with pytest.raises(ConfigError, match=key):
        structure_from_dict(data)


def test_a_structure_without_damping_names_both_keys() -> None:
    with pytest.raises(ConfigError, match="damping_ratio.*damping_ratios"):
        structure_from_dict({"masses_kg": [1.0, 1.0], "story_stiffness_N_per_m": [1.0, 1.0]})
