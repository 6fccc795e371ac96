"""The baseline laws in the HIL loop: force frames on the bus, ``sense_force`` in the update stage, lockstep == sim.

A clipped-optimal controller reads the three floor accelerations and the dampers' measured forces. In a
lockstep HIL run those come off the bus (accelerometer and load-cell frames, CAN FD as the rig config says),
and the plant applies the commands it receives. Offline, ``simulate()`` runs ``WireForceController``: the same
law fed the accelerations and forces after an encode/decode through the rig's codec, its command through the
guard and the codec too, which is what the wire does, operation for operation. So the command histories must
be *equal*, tick for tick, and J1-J4 equal up to the truth frames' quantization. The rigs here set
``slew_V_per_s = inf`` so that the guard is the driver's clamp alone, as in ``sim`` (a bang-bang law under the
default 120 V/s slew is another controller), and the unquantized ``sim`` of the bare law is compared too.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from test_hil_virtual import DroppingBus, _quiet
from wire_controller import WireForceController

from analysis.evaluation import raw_measures
from analysis.simulation import simulate, simulate_passive_population
from control.registry import build_controller
from core.interfaces import ForceSensing
from drivers.bus import open_bus
from drivers.rig_config import CONFIG_DIR, load_rig
from runtime.cli_run import PlantHandle, RunOptions, run_hil
from runtime.recording import export, read_recording
from sim_plant.ground_motion import GroundMotion, load_record
from sim_plant.plant import load_system

pytestmark = pytest.mark.timeout(600)


def rig_variant(tmp_path: Path, rig_file: str, **keys: object) -> str:
    """A shipped rig config with some keys replaced (absolute system/dbc paths so it can live in tmp_path)."""
    text = (CONFIG_DIR / rig_file).read_text()
    for name in ("miso", "mimo"):
        text = text.replace(f'system = "{name}"', f'system = "{CONFIG_DIR / "systems" / f"{name}.toml"}"')
    text = text.replace('dbc = "quakeloop.dbc"', f'dbc = "{CONFIG_DIR / "quakeloop.dbc"}"')
    lines = text.splitlines()
    for key, value in keys.items():
        shown = str(value).lower() if isinstance(value, bool) else repr(value).replace("'", '"')
        lines = [f"{key} = {shown}" if ln.split("=")[0].strip() == key else ln for ln in lines]
    path = tmp_path / rig_file
    path.write_text("\n".join(lines) + "\n")
    return str(path)


def _short(motion: GroundMotion, duration_s: float, before_peak_s: float | None = None) -> GroundMotion:
    """duration_s of the record: from its start, or from before_peak_s before its peak (a record's first seconds
    can be all but quiet: nothing to compare there)."""
    n = int(round(duration_s / motion.dt_s)) + 1
    a = motion.accel_mps2
    first = 0 if before_peak_s is None else max(0, int(np.argmax(np.abs(a))) - int(round(before_peak_s / motion.dt_s)))
    return motion.__class__(motion.name, motion.dt_s, a[first:first + n], motion.source)


def _J(drift_m: np.ndarray, accel_mps2: np.ndarray, off: tuple[float, ...]) -> np.ndarray:
    raw = (np.abs(drift_m).max(), np.abs(accel_mps2).max(), np.sqrt((drift_m ** 2).mean(axis=0)).max(),
           np.sqrt((accel_mps2 ** 2).mean(axis=0)).max())
    return np.array(raw) / np.array(off)


def hil_equals_sim(tmp_path: Path, rig_file: str, motion: GroundMotion | None, bus: str | None = None,
                   plant: str = "auto", controller: str = "clipped-optimal",
                   record: tuple[str, float, float] | None = None, min_drift_m: float = 1e-3) -> dict:
    """A lockstep HIL run of a baseline law by name against simulate() of the same law on the wire's numbers.
    motion None: record = (name, pga_gal, duration_s) from its start, as a plant process loads it itself."""
    rig_path = rig_variant(tmp_path, rig_file, slew_V_per_s=float("inf"))
    rig = load_rig(rig_path)
    system = load_system(rig.system_path)
    if motion is None:
        name, pga_gal, duration_s = record  # type: ignore[misc]
        motion = _short(load_record(name, system.dt_s, pga_gal), duration_s)
        where = {"record": name, "pga_gal": pga_gal, "duration_s": duration_s}
    else:
        where = {"motion_object": motion, "record": motion.name}
    law = build_controller(controller, system)
    assert isinstance(law, ForceSensing)
    wire = WireForceController(law, rig)
    ref = simulate(system, wire, motion)
    written = np.array(wire.written)
    bare = simulate(system, build_controller(controller, system), motion)  # `quakeloop sim`: no wire, no guard
    opts = RunOptions(rig=rig_path, bus=bus or f"virtual:force-{tmp_path.name}", controller=controller,
                      lockstep=True, record_dir=str(tmp_path / "rec"), quiet=True, lockstep_timeout_s=10.0,
                      plant=plant, **where)  # type: ignore[arg-type]
    s = run_hil(opts, out=_quiet).summary
    rec = read_recording(tmp_path / "rec")
    n = len(motion.accel_mps2)
    assert s["ticks"] == n and s["safe_state_entries"] == 0 and s["frames_rejected"] == 0, s
    assert s["controller"] == law.name
    # the command history: equal, tick for tick, and the law really switched
    np.testing.assert_array_equal(rec["cmd_V"], written)
    switches = int((np.diff(written, axis=0) != 0).sum())
    assert switches >= 4, switches
    # what the law read off the load cells is the plant's force after the codec (0.01 N steps)
    assert np.max(np.abs(rec["force_N"] - ref.force_N)) <= 0.005 + 1e-9
    assert np.max(np.abs(rec["accel_mps2"] - ref.accel_mps2)) <= 0.5e-4 + 1e-12
    # J1-J4: the loop's (its recording) against the offline run's, the same passive-off reference
    off = raw_measures(simulate_passive_population(system, np.zeros(1), motion))
    j_hil = np.array([s[f"J{i}"] for i in range(1, 5)])
    j_ref = np.array(raw_measures(ref)) / np.array(off)
    j_rec = _J(rec["truth_drift_m"], rec["accel_mps2"], off)
    # the bound is the frames' quantization (truth drift 1e-6 m, acceleration 1e-4 m/s^2: half a step) over the
    # passive-off measure; the summary rounds to 4 decimals on top
    bound = np.array([0.5e-6, 0.5e-4, 0.5e-6, 0.5e-4]) / np.array(off) + 1e-12
    assert np.abs(rec["truth_drift_m"]).max() > min_drift_m  # (a millimetre of drift: the bound is a tight one)
    assert (np.abs(j_rec - j_ref) <= bound).all(), (j_rec, j_ref, bound)
    assert (np.abs(j_hil - j_ref) <= bound + 0.5e-4).all(), (j_hil, j_ref)
    j_bare = np.array(raw_measures(bare)) / np.array(off)
    same_cmd = float((bare.cmd_V == rec["cmd_V"]).mean())
    return {"summary": s, "J_hil": j_rec, "J_sim": j_ref, "J_bare_sim": j_bare, "switches": switches,
            "same_cmd_as_bare_sim": same_cmd, "record": rec}


CASES = [("rig.toml", "el_centro", 100.0, None), ("rig.toml", "artificial", 200.0, 2011),
         ("rig_mimo.toml", "kobe", 100.0, None), ("rig_mimo.toml", "artificial", 100.0, 2012)]


@pytest.mark.parametrize(("rig_file", "record", "pga_gal", "seed"), CASES)
def test_lockstep_clipped_optimal_equals_offline_simulation(tmp_path: Path, rig_file: str, record: str,
                                                             pga_gal: float, seed: int | None) -> None:
    dt_s = 0.001
    motion = load_record(record, dt_s, pga_gal, seed=seed or 2006)
    out = hil_equals_sim(tmp_path, rig_file, _short(motion, 4.0, before_peak_s=2.0))
    assert out["switches"] > 20, out["switches"]
    # the bare sim (unquantized inputs) takes other decisions at a few ticks only; its J within 2 %
    assert out["same_cmd_as_bare_sim"] > 0.9, out["same_cmd_as_bare_sim"]
    assert np.max(np.abs(out["J_bare_sim"] / out["J_sim"] - 1)) < 0.02, (out["J_bare_sim"], out["J_sim"])
    print(f"{rig_file} {record} {pga_gal:g} gal seed {seed}: J HIL {np.round(out['J_hil'], 4).tolist()}, "
          f"sim {np.round(out['J_sim'], 4).tolist()}, bare sim {np.round(out['J_bare_sim'], 4).tolist()}, "
          f"{out['switches']} switches, {out['same_cmd_as_bare_sim']:.3f} of the commands as the bare sim")


def test_hil_recording_exports_the_measured_forces(tmp_path: Path) -> None:
    """The CSV export's damper_X_force_N is what the load cells sent (the measured data diagnose reads)."""
    motion = _short(load_record("el_centro", 0.001, 100.0), 1.0)
    out = hil_equals_sim(tmp_path, "rig_mimo.toml", motion, controller="skyhook")
    rec = out["record"]
    export(tmp_path / "rec", tmp_path / "run.csv")
    from analysis.measured_data import load_measured_csv

    data = load_measured_csv(tmp_path / "run.csv")
    for j, name in enumerate(("A", "B")):
        np.testing.assert_allclose(data.force_N[name], rec["force_N"][:, j], rtol=0, atol=1e-6)
        assert not np.array_equal(rec["force_N"][:, j], rec["truth_force_N"][:, j])  # measured, not the truth


def silent_load_cell_plant(force_id: int, holder: dict) -> Callable[..., PlantHandle]:
    """A run's plant factory: the software plant on a bus that drops load cell force_id's frames 300..359 (the
    dropping bus is left in holder["bus"], with its count)."""

    def factory(rig, bus_spec, system, motion, lockstep):  # noqa: ANN001
        from sim_plant.can_node import PlantNode

        inner = open_bus(bus_spec, rig)
        proxy = DroppingBus(inner, lambda can_id, n: can_id == force_id and 300 <= n < 360)
        node = PlantNode(rig, proxy, system, motion, lockstep=lockstep, wait_start=True)
        holder["bus"] = proxy
        node.start_thread()
        return PlantHandle(node=node, bus=inner)

    return factory


def test_a_silent_load_cell_stops_a_force_sensing_law_not_a_fis(tmp_path: Path) -> None:
    """Load cell A silent for 60 ticks: clipped-optimal goes safe (stale force, counted) and recovers; the
    accelerations never wait for it, and a controller on the accelerations alone stays armed throughout."""
    rig = load_rig(CONFIG_DIR / "rig.toml")
    force_id = rig.dampers[0].force_can_id
    motion = _short(load_record("el_centro", 0.001, 100.0), 1.2)
    results = {}
    for spec in ("clipped-optimal", "0.6"):
        holder: dict = {}
        factory = silent_load_cell_plant(force_id, holder)
        d = tmp_path / spec
        opts = RunOptions(rig=str(CONFIG_DIR / "rig.toml"), bus=f"virtual:silent-{spec}-{tmp_path.name}",
                          controller=spec, lockstep=True, motion_object=motion, record_dir=str(d / "rec"),
                          quiet=True, lockstep_timeout_s=10.0, plant_factory=factory)
        result = run_hil(opts, out=_quiet)
        results[spec] = (result, read_recording(d / "rec"), holder["bus"].dropped)
    law, rec, dropped = results["clipped-optimal"]
    assert dropped == 60
    s = law.summary
    assert s["ticks"] == len(motion.accel_mps2) and s["safe_state_entries_by_reason"]["stale_force"] == 1, s
    assert s["safe_state_entries_by_reason"]["stale_sensor"] == 0, s  # the accelerometers never went stale
    stale = law.loop.counters.force_stale_ticks
    assert s["force_stale_ticks"] == stale and s["lost_force_frames"] == [0]  # 60 lost: beyond the counter gap
    assert 60 - rig.runtime.stale_ticks - 1 <= stale <= 60 - rig.runtime.stale_ticks + 1, stale
    assert [e["kind"] for e in rec.events].count("force_stale") == 1
    # the last good force is held while the cell is silent (the row shows it), then the new ones come
    f = rec["force_N"][:, 0]
    assert np.isfinite(f).all() and (np.diff(f[301:360]) == 0).all() and f[370] != f[359]
    assert rec["safe"][300 + rig.runtime.stale_ticks + 5, 0] == 1 and rec["safe"][-1, 0] == 0
    assert np.isfinite(rec["accel_mps2"]).all() and rec["fresh"][:, 0].all()  # the accelerations never waited
    other, rec_other, _ = results["0.6"]
    assert other.summary["safe_state_entries"] == 0 and other.loop.counters.force_stale_ticks == 0
    assert np.isnan(rec_other["force_N"][301:360, 0]).sum() == 0  # recorded all the same, last good value


@pytest.mark.parametrize("spec", ["lyapunov", "configs/controllers/clipped_optimal_mimo.toml"])
def test_quakeloop_run_takes_a_baseline_by_name_or_law_file(tmp_path: Path, spec: str) -> None:
    import json
    import subprocess
    import sys

    root = Path(__file__).resolve().parents[2]
    cmd = [sys.executable, "-c", "import sys; from runtime.cli import dispatch; sys.exit(dispatch(sys.argv[1:]))",
           "run", "--rig", "configs/rig_mimo.toml", "--bus", f"virtual:cli-law-{tmp_path.name}", "--lockstep",
           "--duration", "0.5", "--controller", spec, "--record-dir", str(tmp_path / "rec"), "--json"]
    proc = subprocess.run(cmd, cwd=root, capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    assert result["ticks"] == 501 and result["safe_state_entries"] == 0 and result["controller_errors"] == 0
    rec = read_recording(tmp_path / "rec")
    assert rec.summary["controller"] == ("lyapunov" if spec == "lyapunov" else "clipped-optimal")
    assert np.isfinite(rec["force_N"]).all() and set(np.unique(rec["cmd_raw_V"])) <= {0.0, 1.2}


def test_lockstep_from_a_record_name_as_a_plant_process_loads_it(tmp_path: Path) -> None:
    """The path the vcan test takes (the plant loads the record itself), here on the in-process bus."""
    out = hil_equals_sim(tmp_path, "rig_mimo.toml", None, record=("el_centro", 100.0, 0.6), min_drift_m=0.0)
    assert out["switches"] >= 4
