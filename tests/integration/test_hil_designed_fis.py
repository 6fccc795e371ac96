"""``make run``'s controller, the designed MISO FIS (story-1 drift and drift velocity from the observer, damper A's
measured force, a switching output), in a lockstep HIL run: evaluated inside the loop's compiled tick.

Its command history must equal ``simulate()`` of the same FIS fed the wire's numbers, tick for tick
(``test_hil_force_sensing.hil_equals_sim``: the offline run steps the controller in Python), and a silent load cell
must stop it as it stops a force-sensing law in Python: the stale-force fault, counted, one event.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from test_hil_force_sensing import _short, hil_equals_sim, silent_load_cell_plant
from test_hil_virtual import _quiet

from drivers.rig_config import CONFIG_DIR, load_rig
from runtime.cli_run import RunOptions, run_hil
from runtime.hil_loop import HILLoop
from runtime.recording import read_recording
from sim_plant.ground_motion import load_record

pytestmark = pytest.mark.timeout(600)
DESIGNED = str(CONFIG_DIR / "controllers" / "miso_designed.fis.json")


def _python_evaluations(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    """The ticks on which a loop evaluated its controller in Python (the update stage), counted."""
    ticks: list[int] = []
    inner = HILLoop._evaluate

    def counted(self: HILLoop, tick: int, controller: object) -> bool:
        ticks.append(tick)
        return inner(self, tick, controller)  # type: ignore[arg-type]

    monkeypatch.setattr(HILLoop, "_evaluate", counted)
    return ticks


def test_lockstep_designed_fis_in_the_kernel_equals_offline_simulation(tmp_path: Path,
                                                                       monkeypatch: pytest.MonkeyPatch) -> None:
    python_ticks = _python_evaluations(monkeypatch)
    motion = _short(load_record("el_centro", 0.001, 100.0), 3.0, before_peak_s=1.5)
    out = hil_equals_sim(tmp_path, "rig.toml", motion, controller=DESIGNED)
    assert python_ticks == []  # every tick's command came from the compiled tick
    assert out["switches"] >= 4, out["switches"]
    print(f"miso_designed on rig.toml: J HIL {np.round(out['J_hil'], 4).tolist()}, {out['switches']} switches")


def test_a_silent_load_cell_stops_the_designed_fis_in_the_kernel(tmp_path: Path,
                                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    python_ticks = _python_evaluations(monkeypatch)
    rig = load_rig(CONFIG_DIR / "rig.toml")
    force_id = rig.dampers[0].force_can_id
    motion = _short(load_record("el_centro", 0.001, 100.0), 1.2)
    holder: dict = {}
    factory = silent_load_cell_plant(force_id, holder)
    opts = RunOptions(rig=str(CONFIG_DIR / "rig.toml"), bus=f"virtual:designed-silent-{tmp_path.name}",
                      controller=DESIGNED, lockstep=True, motion_object=motion, record_dir=str(tmp_path / "rec"),
                      quiet=True, lockstep_timeout_s=10.0, plant_factory=factory)
    result = run_hil(opts, out=_quiet)
    rec = read_recording(tmp_path / "rec")
    s = result.summary
    assert holder["bus"].dropped == 60 and python_ticks == []
    assert s["ticks"] == len(motion.accel_mps2) and s["safe_state_entries_by_reason"]["stale_force"] == 1, s
    assert s["safe_state_entries_by_reason"]["stale_sensor"] == 0, s  # the accelerometers never went stale
    stale = result.loop.counters.force_stale_ticks
    assert s["force_stale_ticks"] == stale
    assert 60 - rig.runtime.stale_ticks - 1 <= stale <= 60 - rig.runtime.stale_ticks + 1, stale
    assert [e["kind"] for e in rec.events].count("force_stale") == 1
    assert rec["safe"][300 + rig.runtime.stale_ticks + 5, 0] == 1 and rec["safe"][-1, 0] == 0
    assert rec["fresh"][:, 0].all()  # the accelerations never waited for the load cell
