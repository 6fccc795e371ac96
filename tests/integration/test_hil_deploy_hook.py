"""The hooks the deploy service uses, on a real HIL run: factory started for an enabled [deploy], status(),
taps on the telemetry thread, a swap landing at a tick boundary (recorded), audit events in the recording."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import numpy as np
import pytest
from test_hil_virtual import _opts, _quiet, relaxed_rig

from runtime.cli_run import run_hil
from runtime.controllers import Passive
from runtime.recording import read_recording

pytestmark = pytest.mark.timeout(300)


def test_deploy_factory_status_taps_swap_and_audit(tmp_path: Path) -> None:
    rig_path = relaxed_rig(tmp_path)
    Path(rig_path).write_text(Path(rig_path).read_text() + "enabled = true\n")  # the [deploy] section is last
    seen: dict = {"records": [], "threads": set(), "status": None, "swap": None, "closed": False}

    class Handle:
        def close(self) -> None:
            seen["closed"] = True

    def factory(rig, slot, status_fn, add_tap, audit, idle_wait):  # noqa: ANN001, ANN202
        assert rig.deploy["enabled"] is True
        idle_wait()  # lockstep: returns at once

        def tap(record: dict) -> None:
            seen["records"].append(record)
            seen["threads"].add(threading.current_thread().name)

        add_tap(tap)

        def deployer() -> None:
            while status_fn()["tick"] < 400:
                time.sleep(0.005)
            seen["status"] = status_fn()
            seen["swap"] = slot.request_swap(Passive(1, 0.3), {"hash": "h-new", "name": "passive 0.3"})
            audit({"event": "deploy", "hash": "h-new", "by": "test"})

        threading.Thread(target=deployer, daemon=True).start()
        return Handle()

    opts = _opts(tmp_path, rig=rig_path, lockstep=True, duration_s=1.5, controller="0.9",
                 deploy_service_factory=factory)
    result = run_hil(opts, out=_quiet)
    assert seen["closed"] and result.summary["ticks"] == 1501
    st = seen["status"]
    assert st["controller"]["name"].startswith("passive") and st["guard"]["safe_state_entries"] == 0
    assert {"timing", "faults", "tick", "swaps", "telemetry_dropped"} <= set(st)
    swap_tick = seen["swap"].result(timeout=1)["tick"]
    rec = read_recording(tmp_path / "rec")
    cmd = rec["cmd_V"][:, 0]
    # slew-limited (0.12 V per tick) up to 0.9 V, then the new controller from the swap tick on, slewing down
    assert np.all(cmd[8:swap_tick] == 0.9) and cmd[swap_tick] == pytest.approx(0.78) and cmd[-1] == pytest.approx(0.3)
    kinds = {e["kind"]: e for e in rec.events}
    assert kinds["swap"]["tick"] == swap_tick and kinds["swap"]["detail"] == "h-new"
    assert '"event": "deploy"' in kinds["audit"]["detail"]
    assert seen["threads"] == {"quakeloop-telemetry"}
    ticks = [int(r["tick"]) for r in seen["records"]]
    assert ticks == list(range(0, 1501, 10))  # decimated every 10 ticks
