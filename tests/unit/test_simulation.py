"""Closed-loop simulation: passive-off J = 1, passive-on helps, zero in gives zero out, paths agree."""

from __future__ import annotations

import numpy as np
import pytest

from analysis.evaluation import score
from analysis.simulation import simulate, simulate_passive_population
from analysis.sweep import DEFAULT_VOLTS_V, passive_sweep
from core.errors import UsageError
from runtime.controllers import Controller, Passive, Replay, make_controller
from sim_plant.ground_motion import GroundMotion, load_record
from sim_plant.plant import SimulatedPlant, System, load_system


@pytest.fixture(scope="module")
def miso() -> System:
    return load_system("miso")


@pytest.fixture(scope="module")
def mimo() -> System:
    return load_system("mimo")


@pytest.fixture(scope="module")
def quake() -> GroundMotion:
    """The first 8 s of El Centro at 100 gal: its strong part, short enough for unit tests."""
    m = load_record("el_centro", 0.001, 100.0)
    return GroundMotion(m.name, m.dt_s, m.accel_mps2[:8001], m.source)


def test_passive_off_scores_exactly_one(miso: System, quake: GroundMotion) -> None:
    off = simulate(miso, make_controller("passive-off", 1), quake)
    s = score(off, off)
    assert (s.J1, s.J2, s.J3, s.J4) == (1.0, 1.0, 1.0, 1.0)


def test_passive_on_reduces_peak_drift(miso: System, mimo: System, quake: GroundMotion) -> None:
    for system in (miso, mimo):
        off = simulate(system, make_controller("passive-off", system.n_dampers), quake)
        on = simulate(system, make_controller("passive-on", system.n_dampers), quake)
        s = score(on, off)
        assert s.J1 < 0.8
        assert on.peak_drift_m()[0] < off.peak_drift_m()[0]


def test_dampers_reduce_drift_against_the_bare_frame(miso: System, quake: GroundMotion) -> None:
    bare = simulate(miso, make_controller("uncontrolled", 1), quake)
    off = simulate(miso, make_controller("passive-off", 1), quake)
    assert bare.force_N.shape[1] == 0
    assert off.peak_drift_m().max() < bare.peak_drift_m().max()


@pytest.mark.parametrize("spec", ["uncontrolled", "passive-off", "passive-on"])
def test_zero_excitation_gives_exactly_zero_response(mimo: System, spec: str) -> None:
    still = GroundMotion("still", 0.001, np.zeros(2001))
    for compiled in (True, False):
        r = simulate(mimo, make_controller(spec, 2), still, compiled=compiled)
        for history in (r.disp_m, r.vel_mps, r.drift_m, r.accel_mps2, r.force_N):
            assert np.all(history == 0.0)
    stats = simulate_passive_population(mimo, np.array([0.0, 0.6, 1.2]), still)
    for value in (stats.peak_drift_m, stats.rms_drift_m, stats.peak_accel_mps2, stats.rms_accel_mps2,
                  stats.peak_force_N):
        assert np.all(value == 0.0)


def test_compiled_population_matches_the_per_tick_loop_bit_for_bit(mimo: System, quake: GroundMotion) -> None:
    volts = np.array([[0.3, 1.2], [1.0, 0.0]])
    stats = simulate_passive_population(mimo, volts, quake, progress=True)
    for i, row in enumerate(volts):
        c = Passive(2, 0.0)
        c._out[:] = row  # a per-damper constant command
        r = simulate(mimo, c, quake, compiled=False)
        np.testing.assert_array_equal(stats.peak_drift_m[i], r.peak_drift_m())
        np.testing.assert_array_equal(stats.peak_accel_mps2[i], r.peak_accel_mps2())
        np.testing.assert_allclose(stats.rms_drift_m[i], r.rms_drift_m(), rtol=1e-12)
        np.testing.assert_allclose(stats.rms_accel_mps2[i], r.rms_accel_mps2(), rtol=1e-12)
        np.testing.assert_array_equal(stats.peak_force_N[i], list(r.peak_force_N().values()))


@pytest.mark.parametrize("spec", ["uncontrolled", "passive-off", "0.7"])
def test_compiled_histories_match_the_per_tick_loop_bit_for_bit(mimo: System, quake: GroundMotion,
                                                                spec: str) -> None:
    fast = simulate(mimo, make_controller(spec, 2), quake)
    slow = simulate(mimo, make_controller(spec, 2), quake, compiled=False)
    for name in ("t_s", "ground_accel_mps2", "disp_m", "vel_mps", "drift_m", "accel_mps2", "force_N", "cmd_V"):
        np.testing.assert_array_equal(getattr(fast, name), getattr(slow, name), err_msg=name)
    assert fast.damper_names == slow.damper_names and fast.controller == slow.controller


def test_population_members_do_not_interact(miso: System, quake: GroundMotion) -> None:
    together = simulate_passive_population(miso, np.array([0.0, 1.2, 0.0, 0.5]), quake)
    alone = simulate_passive_population(miso, np.array([0.5]), quake)
    np.testing.assert_array_equal(together.peak_drift_m[0], together.peak_drift_m[2])
    np.testing.assert_array_equal(together.peak_drift_m[3], alone.peak_drift_m[0])


def test_population_rejects_a_wrong_command_shape(mimo: System, quake: GroundMotion) -> None:
    with pytest.raises(UsageError, match="dampers"):
        simulate_passive_population(mimo, np.zeros((2, 3)), quake)


def test_command_acts_one_tick_after_the_sensors_it_came_from(miso: System) -> None:
    """The HIL loop's one-tick delay: a command computed at tick k is applied from tick k + 1."""

    class Echo(Controller):
        name = "echo"

        def __init__(self) -> None:
            super().__init__(1)
            self.k = 0

        def reset(self) -> None:
            self.k = 0

        def evaluate(self, accel_mps2: np.ndarray) -> np.ndarray:
            self._out[0] = 0.001 * self.k
            self.k += 1
            return self._out

    still = GroundMotion("still", 0.001, np.zeros(50))
    r = simulate(miso, Echo(), still)
    np.testing.assert_allclose(r.cmd_V[1:, 0], 0.001 * np.arange(49))
    assert r.cmd_V[0, 0] == 0.0


def test_replay_of_a_constant_trace_equals_passive(miso: System, quake: GroundMotion) -> None:
    """A Replay of 0.8 V everywhere takes the per-tick path; after the first tick it is the passive run."""
    n = len(quake.accel_mps2)
    replay = simulate(miso, Replay(np.full((n, 1), 0.8)), quake)
    passive = simulate(miso, make_controller("0.8", 1), quake)
    assert replay.peak_drift_m()[0] == pytest.approx(passive.peak_drift_m()[0], rel=1e-3)


def test_mimo_damper_b_force_pushes_floor_3_and_reacts_on_floor_2(mimo: System) -> None:
    """Extend story 3 (floor 3 moving away from floor 2): B resists, pulling 3 back and 2 forward."""
    plant = SimulatedPlant(mimo)
    plant.x[0, 5] = 0.2  # floor 3 velocity, m/s: story 3 extends, story 1 at rest
    accel, _, force = plant.outputs()
    assert force[0, 0] == 0.0
    assert force[0, 1] < 0.0
    bare = SimulatedPlant(mimo.without_dampers())
    bare.x[0, 5] = 0.2
    a_bare, _, _ = bare.outputs()
    assert accel[0, 2] < a_bare[0, 2]
    assert accel[0, 1] > a_bare[0, 1]
    assert accel[0, 0] == a_bare[0, 0]


def test_sweep_covers_0_to_1_2_volts_and_picks_the_minima(miso: System, quake: GroundMotion) -> None:
    result = passive_sweep(miso, quake)
    np.testing.assert_allclose(result.volts_V, np.arange(13) * 0.1, atol=1e-12)
    assert result.J.shape == (13, 4)
    np.testing.assert_array_equal(result.J[0], 1.0)
    assert result.best_drift_V == result.volts_V[np.argmin(result.J[:, 0])]
    assert result.best_accel_V == result.volts_V[np.argmin(result.J[:, 1])]
    assert result.J[-1, 0] < 1.0
    d = result.as_dict()
    assert [row["volts_V"] for row in d["sweep"]] == pytest.approx(list(DEFAULT_VOLTS_V))


def test_sweep_without_zero_still_scores_against_passive_off(miso: System, quake: GroundMotion) -> None:
    full = passive_sweep(miso, quake)
    part = passive_sweep(miso, quake, np.array([0.5, 1.2]))
    np.testing.assert_allclose(part.J, full.J[[5, 12]], rtol=1e-12)
    with pytest.raises(UsageError):
        passive_sweep(miso, quake, np.array([-0.1]))


def test_plant_kernels_step_the_damper_exactly_like_bw_prescribed(miso: System, quake: GroundMotion) -> None:
    """The plant's compiled damper step is mr_damper's: also catches a stale numba cache in plant.py
    after mr_damper.py changed (numba's cache does not track edits to functions in other modules)."""
    from sim_plant.mr_damper import bw_prescribed

    p = miso.dampers[0].model.packed()
    for compiled in (True, False):
        r = simulate(miso, make_controller("passive-on", 1), quake, compiled=compiled)
        f = bw_prescribed(p, r.drift_m[:, 0] * 100.0, r.vel_mps[:, 0] * 100.0, r.cmd_V[:, 0], miso.dt_s, 4)
        np.testing.assert_array_equal(f, r.force_N[:, 0])


