"""``quakeloop identify`` on data this project did not make (tests/foreign/ident_data.py: solve_ivp,
anti-aliased sensors, 1 % noise), through the CLI: the benchmark frame with its stiffnesses 5-10 %
off nominal at 200 Hz-5 kHz (k within 1 %, zeta within 5 %), and two light 3-story frames recorded
at 120 Hz with four accelerometers (modes within 3 %) and 2/1/1 % damping, whose identified configs hold
one damping ratio per mode, reproduce the record to near its noise, and run in sim and diagnose.
"""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

import numpy as np
import pytest
from ident_data import Frame, GroundMotion, ncree_like, simulate, small_frame, write_csv

from runtime.cli import dispatch
from sim_plant.plant import load_system
from sim_plant.structure import ShearBuilding

GA = ["--pop", "20", "--gen", "10", "--seed", "3"]
TRUE_ZETA = 0.0525
#: (name, stiffness factors on nominal, rate Hz, duration s, displacement columns)
NCREE_CASES = [
    ("200Hz", (1.07, 0.93, 1.05), 200.0, 20.0, False),
    ("500Hz+disp", (0.94, 1.08, 0.95), 500.0, 20.0, True),
    ("1kHz", (1.10, 0.95, 1.06), 1000.0, 16.0, False),
    ("2kHz", (0.92, 1.06, 1.09), 2000.0, 12.0, False),
    ("1kHz-5s", (1.07, 0.93, 1.05), 1000.0, 5.0, False),   # five cycles of mode 1, still ringing at the end
    ("5kHz-6s", (0.95, 1.07, 0.93), 5000.0, 6.0, False),
]
SMALL_MASSES_KG = (1.2, 1.2, 1.0)
SMALL_ZETAS = (0.02, 0.01, 0.01)
SMALL_CASES = {"stiff": (8.0, 25.0, 40.0), "soft": (3.7, 11.0, 17.0)}


def _read_csv(path: Path) -> dict[str, np.ndarray]:
    lines = [line for line in path.read_text().splitlines() if line and not line.startswith("#")]
    values = np.array([[float(v) for v in line.split(",")] for line in lines[1:]])
    return {name: values[:, j] for j, name in enumerate(lines[0].split(","))}


def _response_nrmse(structure: ShearBuilding, table: dict[str, np.ndarray]) -> np.ndarray:
    """Per-floor NRMSE of the structure's absolute accelerations, driven by the recorded ground, against the record.

    The response is computed from the structure's own state matrices in the frequency domain (exact for
    the band-limited, anti-aliased channels; a time-stepping hold would distort a 120 Hz record), with
    enough zero padding for the lightest mode to ring down.
    """
    cm = structure.continuous()
    ag = table["ground_accel_mps2"]
    dt_s = float(np.median(np.diff(table["time_s"])))
    n_fft = int(2 ** np.ceil(np.log2(4 * len(ag))))
    omega = 2 * np.pi * np.fft.rfftfreq(n_fft, dt_s)
    ns = cm.A.shape[0]
    X = np.linalg.solve(1j * omega[:, None, None] * np.eye(ns) - cm.A, np.broadcast_to(cm.Bg, (len(omega), ns, 1)))
    H = (cm.Ca @ X)[:, :, 0]                                   # ground -> absolute floor acceleration
    pred = np.fft.irfft(H * np.fft.rfft(ag, n_fft)[:, None], n_fft, axis=0)[:len(ag)]
    meas = np.column_stack([table[f"accel_{j + 1}_mps2"] for j in range(structure.n_floors)])
    return np.sqrt(np.mean((pred - meas) ** 2, axis=0) / np.mean(meas**2, axis=0))


def _show(capsys: pytest.CaptureFixture[str], line: str) -> None:
    """One row of the accuracy table, shown with pytest -s (docs/IDENTIFICATION.md quotes it)."""
    with capsys.disabled():
        print("\n" + line)


def _identify(csv: Path, out: Path, capsys: pytest.CaptureFixture[str], *extra: str) -> dict:
    code = dispatch(["identify", str(csv), "--json", "--out", str(out), *GA, *extra])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    return json.loads(captured.out)


@pytest.mark.parametrize(("name", "factors", "rate_hz", "duration_s", "disp"), NCREE_CASES,
                         ids=[c[0] for c in NCREE_CASES])
def test_benchmark_frame_off_nominal(tmp_path: Path, capsys: pytest.CaptureFixture[str], name: str,
                                     factors: tuple[float, float, float], rate_hz: float, duration_s: float,
                                     disp: bool) -> None:
    frame = ncree_like(factors, TRUE_ZETA)
    cols = simulate(frame, GroundMotion((0.3, 25.0), duration_s, 1.0, seed=len(name)), rate_hz, noise=0.01,
                    seed=7, with_disp=disp)
    csv = write_csv(tmp_path / f"ncree_{name}.csv", cols, "independent generator, bare frame")
    result = _identify(csv, tmp_path / "id.toml", capsys, "--config", "miso")
    k_err = np.array(result["story_stiffness_N_per_m"]) / np.array(frame.stiffness_N_per_m) - 1
    z_err = result["damping_ratio"] / TRUE_ZETA - 1
    _show(capsys, f"benchmark {name:<11} k error % {np.round(100 * k_err, 3).tolist()}  zeta error % "
                 f"{100 * z_err:.2f}  warnings {len(result['warnings'])}")
    assert np.all(np.abs(k_err) < 0.01), k_err
    assert abs(z_err) < 0.05
    assert result["warnings"] == []
    assert "--config miso" in result["masses_from"]
    system = tomllib.loads((tmp_path / "id.toml").read_text())
    assert "dampers" not in system  # bare-frame data give a bare frame
    # a Rayleigh-damped frame keeps the Rayleigh form: per-mode ratios would only fit the noise
    assert result["damping_form"] == "rayleigh" and "damping_ratios" not in system["structure"]


def test_measured_damper_force_is_an_input_and_the_damper_is_kept(tmp_path: Path,
                                                                   capsys: pytest.CaptureFixture[str]) -> None:
    base = ncree_like((1.06, 0.94, 1.04), TRUE_ZETA)
    frame = Frame(base.masses_kg, base.stiffness_N_per_m, base.zeta_modes, story1_damper_Ns_per_m=2.0e4)
    cols = simulate(frame, GroundMotion((0.3, 25.0), 16.0, 1.0, seed=11), 500.0, noise=0.01, seed=5)
    csv = write_csv(tmp_path / "with_damper.csv", cols)
    out = tmp_path / "sub" / "id.toml"
    result = _identify(csv, out, capsys, "--config", "miso")
    k_err = np.array(result["story_stiffness_N_per_m"]) / np.array(frame.stiffness_N_per_m) - 1
    _show(capsys, f"benchmark 500Hz+damper k error % {np.round(100 * k_err, 3).tolist()}  zeta error % "
                 f"{100 * (result['damping_ratio'] / TRUE_ZETA - 1):.2f}")
    assert np.all(np.abs(k_err) < 0.01), k_err
    assert abs(result["damping_ratio"] / TRUE_ZETA - 1) < 0.05
    system = tomllib.loads(out.read_text())
    assert [d["name"] for d in system["dampers"]] == ["A"] and system["dampers"][0]["story"] == 1
    assert (out.parent / system["dampers"][0]["model"]).resolve().is_file()


def test_light_frame_at_100_hz_short_record(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    frame = small_frame(SMALL_CASES["soft"], SMALL_MASSES_KG, SMALL_ZETAS)
    cols = simulate(frame, GroundMotion((0.3, 35.0), 8.0, 2.0, seed=40), 100.0, noise=0.01, seed=41)
    csv = write_csv(tmp_path / "soft_100Hz.csv", cols)
    result = _identify(csv, tmp_path / "soft.toml", capsys, "--masses", ",".join(f"{m:g}" for m in SMALL_MASSES_KG))
    mode_err = np.array(result["modes_hz"]) / frame.modes_hz() - 1
    _show(capsys, f"light soft   100 Hz 8 s  modes error % {np.round(100 * mode_err, 3).tolist()}")
    assert np.all(np.abs(mode_err) < 0.03), mode_err


@pytest.fixture(scope="module")
def small_frames(tmp_path_factory: pytest.TempPathFactory) -> dict[str, tuple[Frame, Path]]:
    root = tmp_path_factory.mktemp("small_frames")
    out = {}
    for i, (name, modes) in enumerate(SMALL_CASES.items()):
        frame = small_frame(modes, SMALL_MASSES_KG, SMALL_ZETAS)
        cols = simulate(frame, GroundMotion((0.3, 50.0), 30.0, 2.0, seed=20 + i), 120.0, noise=0.01, seed=30 + i)
        out[name] = (frame, write_csv(root / f"{name}.csv", cols, f"{name} frame, four accelerometers at 120 Hz"))
    return out


@pytest.mark.parametrize("name", list(SMALL_CASES))
def test_light_frame_at_120_hz_from_accelerations_alone(small_frames: dict, tmp_path: Path,
                                                        capsys: pytest.CaptureFixture[str], name: str) -> None:
    frame, csv = small_frames[name]
    out = tmp_path / f"{name}.toml"
    masses = ",".join(f"{m:g}" for m in SMALL_MASSES_KG)
    result = _identify(csv, out, capsys, "--masses", masses)
    mode_err = np.array(result["modes_hz"]) / frame.modes_hz() - 1
    z_err = np.array(result["damping_ratios"]) / np.array(SMALL_ZETAS) - 1
    _show(capsys, f"light {name:<6} 120 Hz  modes {result['modes_hz']} error % {np.round(100 * mode_err, 3).tolist()}"
                 f"  per-mode zeta error % {np.round(100 * z_err, 1).tolist()}")
    assert np.all(np.abs(mode_err) < 0.03), mode_err
    assert result["masses_kg"] == list(SMALL_MASSES_KG) and result["masses_from"] == "--masses"
    for key in ("modes_hz", "damping_ratios", "story_stiffness_N_per_m", "damping_ratio", "warnings"):
        assert key in result
    # a 2/1/1 % frame is not Rayleigh-damped: the config holds the per-mode ratios, and its model, run
    # on the recorded ground motion, gives the floors to near the 1 % noise, where Rayleigh's cannot
    assert result["damping_form"] == "modal"
    written = load_system(out).structure
    assert written.damping_form == "modal"
    table = _read_csv(csv)
    ray = written.with_changes(story_stiffness_N_per_m=tuple(result["rayleigh_fit"]["story_stiffness_N_per_m"]),
                               damping_ratio=result["damping_ratio"], rayleigh_modes=tuple(result["rayleigh_modes"]),
                               damping_ratios=None)
    nrmse = {label: _response_nrmse(s, table) for label, s in (("per-mode", written), ("Rayleigh", ray))}
    _show(capsys, f"light {name:<6} 120 Hz  config response NRMSE per floor: per-mode "
                 f"{np.round(nrmse['per-mode'], 4).tolist()}, Rayleigh {np.round(nrmse['Rayleigh'], 4).tolist()}")
    assert np.all(nrmse["per-mode"] < 0.025), nrmse
    assert np.mean(nrmse["per-mode"]) < 0.5 * np.mean(nrmse["Rayleigh"]), nrmse
    # the file is a system config the other commands take as it is
    assert dispatch(["sim", "--config", str(out), "--controller", "uncontrolled", "--json"]) == 0
    sim = json.loads(capsys.readouterr().out)
    assert sim["peak_damper_force_N"] == {} and sim["peak_accel_mps2"] > 0
    assert dispatch(["diagnose", str(csv), "--config", str(out), "--json"]) == 0
    diag = json.loads(capsys.readouterr().out)
    assert "cause" in diag and "gain" in diag

