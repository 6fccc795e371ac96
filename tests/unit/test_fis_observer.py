"""The FIS controller on observer states and forces: its features against a Kalman filter written here,
its switch, the FIS-written laws against the Python laws command for command, and its bad inputs.

The oracle filter below shares no code with control/observer.py: its steady-state gain comes from iterating
the Riccati recursion (not scipy's solver), and drifts are taken from the estimate by explicit indexing.
It uses the plant's discrete model (the frame the observer models), the same noise levels and the same
process-noise model, Q = g g^T sigma_g^2 + 1e-12 I (the small identity is part of the filter's definition:
g g^T alone is rank one, and without it the gain differs by a few percent).
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import fis as fis_files
from analysis.simulation import Response, simulate
from control.base import ForceSensing
from control.fis_observer import FISObserverController
from control.registry import build_controller
from core.errors import ConfigError
from fis.compiled import CompiledFIS
from fis.controller import FISController
from fis.model import FIS, MF, Rule, Variable
from runtime.controllers import Passive
from sim_plant.ground_motion import artificial_earthquake, load_record
from sim_plant.plant import System, load_system

ROOT = Path(__file__).resolve().parents[2]
CONTROLLERS = ROOT / "configs" / "controllers"


def oracle_estimates(system: System, accel: np.ndarray, force: np.ndarray, ground_std: float = 1.0,
                     sensor_std: float = 0.02) -> np.ndarray:
    """x_hat per tick from a plain steady-state Kalman filter (Riccati recursion iterated to convergence)."""
    dm = system.discrete()
    A, B, C, D = dm.Ad, dm.Bf, dm.Ca, dm.Da
    g = (dm.Bg0 + dm.Bg1).reshape(-1, 1)
    Q = g @ g.T * ground_std**2 + 1e-12 * np.eye(A.shape[0])
    R = np.eye(C.shape[0]) * sensor_std**2
    P = np.eye(A.shape[0]) * 1e-6
    for _ in range(200_000):
        S = C @ P @ C.T + R
        P_next = A @ (P - P @ C.T @ np.linalg.solve(S, C @ P)) @ A.T + Q
        if np.max(np.abs(P_next - P)) <= 1e-14 * np.max(np.abs(P)):
            P = P_next
            break
        P = P_next
    else:
        raise RuntimeError("the oracle's Riccati recursion did not converge")
    G = P @ C.T @ np.linalg.inv(C @ P @ C.T + R)
    x_pred = np.zeros(A.shape[0])
    out = np.zeros((len(accel), A.shape[0]))
    for k in range(len(accel)):
        x = x_pred + G @ (accel[k] - C @ x_pred - D @ force[k])
        out[k] = x
        x_pred = A @ x + B @ force[k]
    return out


def oracle_feature(system: System, x: np.ndarray, accel: np.ndarray, force: np.ndarray, source: str) -> np.ndarray:
    """One source's time history, written out case by case."""
    n = system.n_floors
    kind, _, arg = source.partition(":")
    if kind == "accel":
        return accel[:, int(arg) - 1]
    if kind == "force":
        return force[:, system.damper_names.index(arg)]
    s = int(arg) - 1
    col = s if kind == "drift" else n + s
    below = x[:, col - 1] if s > 0 else 0.0
    return x[:, col] - below


def _any(lo: float, hi: float) -> list[MF]:
    return [MF("any", "trapmf", (2 * lo, 2 * lo, 2 * hi, 2 * hi))]


def probe_fis(sources: list[str], n_out: int) -> FIS:
    """A Sugeno FIS whose inputs are the given sources; its outputs do not matter here."""
    inputs = [Variable(f"in{i}", (-1e6, 1e6), _any(-1e6, 1e6), src) for i, src in enumerate(sources)]
    outputs = [Variable(f"cmd{j}_V", (0.0, 1.2), [MF("c", "constant", (0.6,))]) for j in range(n_out)]
    return FIS("probe", "sugeno", inputs, outputs, [Rule((1,) * len(sources), (1,) * n_out)],
               defuzz_method="wtaver").validate()


def passive_response(system: System, seconds: float = 8.0) -> Response:
    motion = artificial_earthquake(dt_s=system.dt_s, seed=11, duration_s=seconds).scaled_to(150)
    return simulate(system, Passive(system.n_dampers, 0.6), motion)


def drive(controller: FISObserverController, r: Response) -> tuple[np.ndarray, np.ndarray]:
    """Features and commands tick by tick on a recorded response (open loop)."""
    controller.reset()
    feats = np.zeros((len(r.t_s), controller.fis.n_inputs))
    cmds = np.zeros((len(r.t_s), controller.n_dampers))
    for k in range(len(r.t_s)):
        controller.sense_force(r.force_N[k])
        cmds[k] = controller.evaluate(r.accel_mps2[k])
        feats[k] = controller.features
    return feats, cmds


@pytest.mark.parametrize("config", ["miso", "mimo"])
def test_features_match_a_kalman_filter_written_here(config: str) -> None:
    system = load_system(config)
    r = passive_response(system)
    sources = ["drift_vel:2", "force:A", "accel:3", "drift:1", "drift:3", "drift_vel:1", "drift_vel:3", "accel:1"]
    if system.n_dampers > 1:
        sources.insert(2, "force:B")
    ctrl = FISObserverController(probe_fis(sources, system.n_dampers), system)
    assert isinstance(ctrl, ForceSensing)
    feats, _ = drive(ctrl, r)
    x = oracle_estimates(system, r.accel_mps2, r.force_N)
    for i, src in enumerate(sources):
        want = oracle_feature(system, x, r.accel_mps2, r.force_N, src)
        scale = np.max(np.abs(want))
        assert scale > 0
        # the observer's DARE solution against the iterated recursion: rounding-level differences only
        tol = 0.0 if src.startswith(("accel", "force")) else 1e-8
        assert np.max(np.abs(feats[:, i] - want)) <= tol * scale, src


def test_observer_noise_levels_come_from_the_fis() -> None:
    system = load_system("miso")
    r = passive_response(system, 4.0)
    fis = probe_fis(["drift_vel:1"], 1)
    fis.observer = {"ground_accel_std_mps2": 0.3, "sensor_noise_std_mps2": 0.1}
    feats, _ = drive(FISObserverController(fis, system), r)
    x = oracle_estimates(system, r.accel_mps2, r.force_N, 0.3, 0.1)
    want = oracle_feature(system, x, r.accel_mps2, r.force_N, "drift_vel:1")
    default, _ = drive(FISObserverController(probe_fis(["drift_vel:1"], 1), system), r)
    assert np.max(np.abs(feats[:, 0] - want)) <= 1e-5 * np.max(np.abs(want))
    assert np.max(np.abs(default[:, 0] - want)) > 1e-2 * np.max(np.abs(want))  # the setting changes the filter


def test_small_switching_fis_is_the_sign_rule_on_drift_velocity_and_force() -> None:
    """miso_observer_switch: full voltage exactly when the estimated story-1 drift velocity and the force differ
    in sign (zero-order Sugeno, crisp MFs, threshold 0.6 V)."""
    system = load_system("miso")
    r = passive_response(system)
    ctrl = build_controller(str(CONTROLLERS / "miso_observer_switch.fis.json"), system)
    assert isinstance(ctrl, FISObserverController)
    _, cmds = drive(ctrl, r)
    x = oracle_estimates(system, r.accel_mps2, r.force_N)
    dv1 = oracle_feature(system, x, r.accel_mps2, r.force_N, "drift_vel:1")
    want = np.where(dv1 * r.force_N[:, 0] < 0, 1.2, 0.0)
    clear = np.abs(dv1) > 1e-9 * np.max(np.abs(dv1))  # the sign of a near-zero estimate is rounding's
    assert set(np.unique(cmds)) == {0.0, 1.2}
    assert np.array_equal(cmds[clear, 0], want[clear]) and clear.mean() > 0.98
    # a passive damper's force mostly opposes the drift velocity; "off" follows each velocity reversal
    assert 0.5 < (cmds == 1.2).mean() < 0.99 and (cmds == 0.0).sum() > 100


@pytest.mark.parametrize(("config", "law"), [("miso", "lyapunov"), ("miso", "clipped-optimal"),
                                             ("mimo", "lyapunov"), ("mimo", "clipped-optimal")])
def test_fis_written_laws_equal_the_python_laws_command_for_command(config: str, law: str) -> None:
    """configs/controllers/<system>_<law>.fis.json (scripts/make_law_fis.py) in closed loop on El Centro."""
    system = load_system(config)
    motion = load_record("el_centro", system.dt_s, 200.0)
    python_law = simulate(system, build_controller(law, system), motion)
    fis_law = build_controller(str(CONTROLLERS / f"{config}_{law.replace('-', '_')}.fis.json"), system)
    assert isinstance(fis_law, FISObserverController)
    written = simulate(system, fis_law, motion)
    assert np.array_equal(python_law.cmd_V, written.cmd_V)
    on = (python_law.cmd_V > 0).mean()
    assert 0.2 < on < 0.9  # the law switches: equality is not two constant traces
    assert np.array_equal(python_law.drift_m, written.drift_m)


def test_switch_gives_the_range_ends_and_keeps_nan() -> None:
    fis = fis_files.load(CONTROLLERS / "miso_observer_switch.fis.json")
    fis.outputs[0].range = (0.2, 1.0)
    fis.outputs[0].mfs[1].params = (1.0,)
    fis.outputs[0].switch_threshold_V = 0.5
    ctrl = FISObserverController(fis.validate(), load_system("miso"))
    raw = CompiledFIS(fis)
    rng = np.random.default_rng(5)
    for x in rng.uniform(-1, 1, (50, 2)) * [0.3, 1e4]:
        y = float(raw.evaluate(x)[0])
        assert ctrl.evaluate_features(x)[0] == (1.0 if y >= 0.5 else 0.2)
    assert np.isnan(ctrl.evaluate_features(np.array([np.nan, 1.0]))[0])


def test_thesis_form_fis_stays_on_the_compiled_tick_controller() -> None:
    system = load_system("miso")
    ctrl = build_controller(str(CONTROLLERS / "miso_thesis_form.fis.json"), system)
    assert type(ctrl) is FISController
    explicit = fis_files.load(CONTROLLERS / "miso_thesis_form.fis.json")
    for i, var in enumerate(explicit.inputs):
        var.source = f"accel:{i + 1}"
    assert type(FISController(explicit, 1)) is FISController


def test_accel_inputs_in_another_order_run_on_the_observer_controller() -> None:
    system = load_system("miso")
    fis = fis_files.load(CONTROLLERS / "miso_thesis_form.fis.json")
    base = FISController(fis, 1)
    for var, src in zip(fis.inputs, ("accel:3", "accel:1", "accel:2"), strict=True):
        var.source = src
    ctrl = FISObserverController(fis, system)
    assert ctrl.observer is None  # no drift source: no filter to run
    a = np.array([0.3, -0.2, 0.5])
    ctrl.sense_force(np.array([100.0]))
    assert ctrl.evaluate(a)[0] == pytest.approx(float(base.evaluate(a[[2, 0, 1]])[0]), abs=0)


BAD = [
    ("miso", ["drift:4"], r"inputs\[0\]\.source='drift:4': system 'miso' has 3 stories; use drift:1 \.\. drift:3"),
    ("miso", ["accel:1", "drift_vel:9"], r"inputs\[1\]\.source='drift_vel:9': system 'miso' has 3 stories"),
    ("miso", ["accel:4"], r"inputs\[0\]\.source='accel:4': system 'miso' has 3 floors"),
    ("miso", ["force:B"], r"inputs\[0\]\.source='force:B': system 'miso' has dampers A; use force:A"),
    ("mimo", ["force:C"], r"system 'mimo' has dampers A, B; use force:A \.\. force:B"),
]


@pytest.mark.parametrize(("config", "sources", "message"), BAD)
def test_sources_the_system_lacks_are_one_line_errors(config: str, sources: list[str], message: str) -> None:
    system = load_system(config)
    with pytest.raises(ConfigError, match=message) as exc:
        FISObserverController(probe_fis(sources, system.n_dampers), system, source="x.fis.json")
    assert "\n" not in str(exc.value) and str(exc.value).startswith("x.fis.json: inputs[")


def test_output_count_and_the_thesis_controller_refusal() -> None:
    with pytest.raises(ConfigError, match=r"has 2 outputs but system 'miso' has 1 dampers"):
        FISObserverController(probe_fis(["drift:1"], 2), load_system("miso"))
    with pytest.raises(ConfigError, match=r"reads drift_vel:1, force:A and switches its output; this controller "
                                          r"takes floor accelerations 1\.\.3 in order only"):
        FISController(fis_files.load(CONTROLLERS / "miso_observer_switch.fis.json"), 1)


def _cli(*args: str) -> subprocess.CompletedProcess[str]:
    quakeloop = Path(sys.executable).with_name("quakeloop")
    return subprocess.run([str(quakeloop), *args], capture_output=True, text=True, cwd=ROOT, timeout=300)


def test_cli_sim_refuses_a_source_the_system_lacks(tmp_path: Path) -> None:
    fis = fis_files.load(CONTROLLERS / "miso_observer_switch.fis.json")
    fis.inputs[1].source = "force:B"
    path = tmp_path / "b.fis.json"
    fis_files.save(fis, path)
    proc = _cli("sim", "--config", "miso", "--controller", str(path), "--record", "el_centro", "--pga-gal", "100")
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "inputs[1].source='force:B'" in lines[0] and "Traceback" not in proc.stderr


def test_a_pickled_controller_commands_as_the_original() -> None:
    """The deploy verifier ships controllers by pickle: the restored one must still feed its feature product."""
    import pickle

    system = load_system("miso")
    r = passive_response(system, 3.0)
    original = build_controller(str(CONTROLLERS / "miso_lyapunov.fis.json"), system)
    restored = pickle.loads(pickle.dumps(original))
    _, want = drive(original, r)  # type: ignore[arg-type]
    _, got = drive(restored, r)
    assert np.array_equal(want, got) and 0.1 < (want > 0).mean() < 0.99
