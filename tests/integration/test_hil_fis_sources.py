"""FIS controllers on observer states and load-cell forces, with switching outputs, in a lockstep HIL run.

They are ``ForceSensing`` controllers run in the loop's compiled tick: the lockstep run must equal, command
for command, ``simulate()`` of the same FIS fed the wire's numbers (``test_hil_force_sensing.hil_equals_sim``),
and the FIS-written clipped-optimal law must command what the Python law commands in the same HIL setting.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from test_hil_force_sensing import _short, hil_equals_sim, rig_variant

import fis as fis_files
from control.fis_observer import FISObserverController
from control.registry import build_controller
from sim_plant.ground_motion import load_record
from sim_plant.plant import load_system

pytestmark = pytest.mark.timeout(600)
CONTROLLERS = Path(__file__).resolve().parents[2] / "configs" / "controllers"


@pytest.mark.parametrize(("rig_file", "fis_file", "record", "pga_gal"), [
    ("rig.toml", "miso_observer_switch.fis.json", "el_centro", 100.0),
    ("rig_mimo.toml", "mimo_clipped_optimal.fis.json", "kobe", 100.0),
])
def test_lockstep_sourced_fis_equals_offline_simulation(tmp_path: Path, rig_file: str, fis_file: str, record: str,
                                                        pga_gal: float) -> None:
    path = str(CONTROLLERS / fis_file)
    system = load_system("miso" if rig_file == "rig.toml" else "mimo")
    assert isinstance(build_controller(path, system), FISObserverController)
    motion = _short(load_record(record, 0.001, pga_gal), 3.0, before_peak_s=1.5)
    fis_dir, law_dir = tmp_path / f"{tmp_path.name}-fis", tmp_path / f"{tmp_path.name}-law"  # bus names from these
    fis_dir.mkdir()
    law_dir.mkdir()
    out = hil_equals_sim(fis_dir, rig_file, motion, controller=path)
    assert out["switches"] >= 10, out["switches"]
    law = hil_equals_sim(law_dir, rig_file, motion,
                         controller="clipped-optimal" if "clipped" in fis_file else "lyapunov")
    same = float((law["record"]["cmd_V"] == out["record"]["cmd_V"]).mean())
    print(f"{fis_file} on {rig_file}: J HIL {np.round(out['J_hil'], 4).tolist()}, {out['switches']} switches; "
          f"{same:.4f} of its commands equal the Python law's in the same HIL run")
    if "clipped" in fis_file:
        np.testing.assert_array_equal(law["record"]["cmd_V"], out["record"]["cmd_V"])


def test_run_refuses_a_force_source_without_its_load_cell(tmp_path: Path) -> None:
    """A rig with no load cell on the bus: a FIS on force:A is refused in one line naming the input, a FIS on
    drift velocities only is not (its observer then sees zero force: a pure accelerometer filter)."""
    path = Path(rig_variant(tmp_path, "rig.toml"))
    path.write_text("".join(ln for ln in path.read_text().splitlines(keepends=True) if not ln.startswith("force_")))
    exe = Path(sys.executable).with_name("quakeloop")
    argv = [str(exe), "run", "--rig", str(path), "--lockstep", "--bus", f"virtual:nocell-{tmp_path.name}",
            "--duration", "0.2", "--record-dir", str(tmp_path / "rec"), "--no-progress", "--controller"]
    proc = subprocess.run([*argv, str(CONTROLLERS / "miso_observer_switch.fis.json")], capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode == 2, proc.stderr
    err = proc.stderr.strip().splitlines()
    assert len(err) == 1 and "reads force:A but rig" in err[0] and "has load cells on the bus for no damper" in err[0]
    drift_only = tmp_path / "drift_only.fis.json"
    model = fis_files.load(CONTROLLERS / "miso_observer_switch.fis.json")
    model.inputs[1].source = "drift:1"
    fis_files.save(model, drift_only)
    proc = subprocess.run([*argv, str(drift_only)], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
