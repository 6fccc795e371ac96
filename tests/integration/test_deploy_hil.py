"""Deploy into a running `quakeloop run` (runtime.cli_run.run_hil): the real HIL loop, the software plant,
the deploy service started by the runtime from [deploy].

Shows: the swap lands at a tick boundary, the ack names the tick, the recording's raw command changes at
exactly that tick (and its events log the swap and the audit records), zero overruns at the swap, and a
rollback restores the exact previous hash.

Two variants:
- the virtual bus (host, real time): the plant is a thread of this process on python-can's virtual bus;
  the swap and rollback ticks' work is also held to the 1 ms period.
- vcan (marked vcan_deploy; `make test-vcan` runs it as its own stage): the plant is a separate process on
  vcan0, through the kernel's SocketCAN. Where the kernel has vcan this is the same real-time run with the
  same timing checks. In the emulated VM of scripts/run_vcan_tests.sh (QUAKELOOP_VCAN_EMULATED=1; Python
  ~15x slower, every 1 ms deadline missed) the run is lockstep instead: the loop is paced by the plant
  process's frames, so the guest's slowness costs wall time, not ticks, and every tick is recorded. What
  is asserted there is what the guest can show: the swap at a tick boundary, the ack's tick, the command
  changing at exactly that tick (no tick missing around it), the rollback's tick and hashes; the timing
  (tick work, overruns, which lockstep has none of by construction) is printed, not asserted.
"""

from __future__ import annotations

import json
import os
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

from runtime.deploy.artifact import build_artifact
from runtime.deploy.client import DeployClient
from runtime.deploy.signing import load_private_key, sign_artifact
from runtime.deploy.standin import example_fis, make_lab
from runtime.deploy.validation import rig_facts, validate
from runtime.deploy.zenoh_config import key as zkey

ROOT = Path(__file__).resolve().parents[2]
pytestmark = [pytest.mark.timeout(300), pytest.mark.slow]
#: set by scripts/run_vcan_tests.sh in the QEMU guest: software emulation, timing means nothing there
EMULATED = os.environ.get("QUAKELOOP_VCAN_EMULATED", "") not in ("", "0")


@dataclass(frozen=True)
class Budget:
    """How long to wait for what, and what timing to hold the run to (the defaults: the host, real time)."""

    lockstep: bool = False
    duration_s: float = 6.0            # seconds of the record (the run's length unless stop_after_ticks)
    start_s: float = 120.0             # run_hil up to the loop's start (deploy service, plant, warm-up)
    deploy_after_tick: int = 1500      # past the guard's arming, plant shaking
    active_ticks: int = 0              # the deployed FIS runs at least this many ticks before the rollback
    stop_after_ticks: int | None = None  # stop the run this many ticks after the rollback (None: its end)
    client_timeout_s: float = 30.0     # Zenoh queries: deploy (verify + swap) and rollback
    connect_timeout_s: float = 3.0     # the client's TLS session open
    status_timeout_s: float = 5.0
    join_s: float = 120.0              # the run's end and clean-up (J1-J4 against an offline simulation)
    lockstep_timeout_s: float | None = None  # lockstep: runtime's wait for a tick's frames, plant's for a command
    lab: dict = field(default_factory=dict)  # [deploy] overrides
    timing_checked: bool = True        # the swap and rollback ticks' work < 1 ms


#: the QEMU guest: lockstep and patient; timing printed, not asserted
EMULATED_BUDGET = Budget(
    lockstep=True,
    duration_s=30.0,                   # never played to its end: the test stops the run after the rollback
    start_s=1200.0,                    # the verifier and the plant process import numba & co: 85-525 s here
    deploy_after_tick=500, active_ticks=400, stop_after_ticks=400,
    client_timeout_s=300.0, connect_timeout_s=120.0, status_timeout_s=120.0, join_s=600.0,
    lockstep_timeout_s=30.0,           # stalls of seconds happen in the guest
    # the verifier's worst-case evaluation time (20 % of a tick) is a host figure (7 us here): in the guest
    # it was 0.4 ms and, under load, 11 ms. The check still runs and its figure is printed; a budget of a
    # second keeps guest jitter from refusing the artifact. The next tick boundary may be seconds away.
    lab={"tick_budget_fraction": 1000.0, "swap_timeout_s": 60.0},
    timing_checked=False,
)


def _plant_process(rig_toml: str, budget: Budget):  # -> RunOptions.plant_factory
    """The plant process as PlantHandle.process starts it, plus the lockstep command timeout."""
    import subprocess

    from runtime.cli_run import PlantHandle

    def make(rig, bus_spec, system, motion, lockstep):
        args = [sys.executable, "-c", "import sys; from runtime.cli import dispatch; sys.exit(dispatch(sys.argv[1:]))",
                "plant", "--rig", rig_toml, "--bus", bus_spec, "--record", "el_centro", "--pga-gal", "100",
                "--duration", str(budget.duration_s), "--lockstep" if lockstep else "--wait-start", "--quiet",
                "--lockstep-timeout-s", str(budget.lockstep_timeout_s), "--start-timeout-s", str(budget.start_s)]
        return PlantHandle(proc=subprocess.Popen(args, cwd=ROOT, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL))

    return make


def _wait_tick(loop, runner: threading.Thread, tick: int) -> None:
    while loop.tick < tick and runner.is_alive():
        time.sleep(0.05)


def _run_and_deploy(tmp_path: Path, bus: str, plant: str, budget: Budget, fis: dict | None = None) -> dict:
    from drivers.rig_config import load_rig
    from runtime.cli_run import RunOptions, run_hil
    from runtime.recording import read_recording

    t0 = time.monotonic()
    lab = make_lab(tmp_path / "lab", base_rig=str(ROOT / "configs" / "rig.toml"), **budget.lab)
    rig = load_rig(lab["rig_toml"])
    facts = rig_facts(rig, rig.deploy)
    dep = lab["pki"]["deployers"]["deployer"]
    key = load_private_key(dep["signing_key"])
    fis = fis or example_fis(level_V=0.9, name="hil-deploy")
    artifact = sign_artifact(build_artifact(fis, validate(fis, facts, run_preflight=False).compat(facts)), key)

    started = threading.Event()
    holder: dict = {}
    opts = RunOptions(rig=lab["rig_toml"], bus=bus, controller="passive-off", duration_s=budget.duration_s,
                      plant=plant, record_dir=str(tmp_path / "rec"), quiet=True, lockstep=budget.lockstep)
    if budget.lockstep_timeout_s is not None:
        opts.lockstep_timeout_s = budget.lockstep_timeout_s
        if plant == "process":
            opts.plant_factory = _plant_process(lab["rig_toml"], budget)

    def on_start(loop, _plant):
        holder["loop"] = loop
        started.set()

    def run():
        holder["result"] = run_hil(opts, out=lambda _line: None, on_start=on_start)

    runner = threading.Thread(target=run, name="hil-run")
    runner.start()
    assert started.wait(budget.start_s), "the run did not start"
    t_started = time.monotonic()
    loop = holder["loop"]
    _wait_tick(loop, runner, budget.deploy_after_tick)
    t_deploy = time.monotonic()
    telemetry: list[dict] = []
    with DeployClient(rig.deploy["endpoint"], rig.name, lab["pki"]["ca"], dep["cert"], dep["key"],
                      timeout_s=budget.client_timeout_s, connect_timeout_s=budget.connect_timeout_s) as client:
        sub = client.session.declare_subscriber(zkey(rig.name, "telemetry"),
                                                lambda s: telemetry.append(json.loads(s.payload.to_bytes())))
        ack = client.deploy(artifact)
        time.sleep(0.5)
        if ack.get("ok"):
            _wait_tick(loop, runner, ack["tick"] + budget.active_ticks)
        status = client.request("status", timeout_s=budget.status_timeout_s)
        back = client.rollback(key)
        sub.undeclare()
    if budget.stop_after_ticks is not None and back.get("ok"):
        _wait_tick(loop, runner, back["tick"] + budget.stop_after_ticks)
        loop.stop("test: deployed and rolled back")
    t_stop = time.monotonic()
    runner.join(timeout=budget.join_s)
    assert not runner.is_alive()
    walls = {"start": t_started - t0, "to_deploy": t_deploy - t_started, "deploy_rollback": t_stop - t_deploy,
             "end": time.monotonic() - t_stop}
    return {"ack": ack, "back": back, "status": status, "rec": read_recording(tmp_path / "rec"),
            "summary": holder["result"].summary, "fis": fis, "telemetry": telemetry, "walls": walls}


def _check(out: dict, budget: Budget) -> None:
    ack, back, rec = out["ack"], out["back"], out["rec"]
    assert ack["ok"], ack
    assert back["ok"] and back["hash"] == ack["previous_hash"] and back["previous_hash"] == ack["hash"], back
    assert out["status"]["controller"]["hash"] == ack["hash"]
    runtime_status = out["status"]["runtime"]  # the HIL loop's own snapshot, served as is
    assert runtime_status["controller"]["hash"] == ack["hash"] and "overruns" in runtime_status["timing"]
    assert "safe_state_entries" in runtime_status["guard"] and "frames_rejected" in runtime_status["faults"]
    tele = out["telemetry"]
    assert len(tele) >= 10 and {"tick", "cmd_V"} <= set(tele[-1]), tele[-1:]  # ~50 Hz for about a second
    ticks = rec["tick"][:, 0].astype(int)
    raw = rec["cmd_raw_V"][:, 0]
    i = int(np.searchsorted(ticks, ack["tick"]))
    assert ticks[i] == ack["tick"]
    if budget.lockstep:  # every tick runs: the change is between tick ack-1 and tick ack, both recorded
        assert ticks[i - 1] == ack["tick"] - 1, ticks[i - 3:i + 3]
    # passive-off up to the tick before the ack's tick, the deployed FIS from that tick on
    assert np.all(raw[max(0, i - 200):i] == 0.0)
    assert np.all(raw[i:i + 200] > 0.5), raw[i:i + 5]
    j = int(np.searchsorted(ticks, back["tick"]))
    assert ticks[j] == back["tick"]
    if budget.lockstep:
        assert ticks[j - 1] == back["tick"] - 1, ticks[j - 3:j + 3]
    assert raw[j - 1] > 0.5 and raw[j] == 0.0  # rollback: back to passive-off at exactly its tick
    tick_us = rec["tick_us"][:, 0]
    if budget.timing_checked:
        # the swap itself costs the loop nothing: the swap and rollback ticks' own work (boundary + evaluate +
        # guard + write) stays far inside the 1 ms period. Lateness arriving *at* those ticks comes from
        # before them (this machine is shared; the run's own overrun rate is printed below for comparison).
        for k in (i, i + 1, j, j + 1):
            assert tick_us[k] < 1000.0, f"tick {ticks[k]} took {tick_us[k]:.0f} us"
    overrun = rec["overrun"][:, 0]
    kinds = [(e.get("tick"), e.get("kind")) for e in rec.events]
    assert (ack["tick"], "swap") in kinds and (back["tick"], "rollback") in kinds, rec.events[:10]
    assert any(e.get("kind") == "audit" and '"event": "deploy"' in str(e.get("detail")) for e in rec.events)
    window = overrun[max(0, i - 500):j + 500]
    mode = "lockstep" if budget.lockstep else "real time"
    timing = "" if budget.timing_checked else " [not asserted: emulated guest]"
    walls = ", ".join(f"{k} {v:.0f} s" for k, v in out.get("walls", {}).items())
    print(f"{mode}: swap at tick {ack['tick']} (round trip {ack['round_trip_ms']:.0f} ms, rig-side "
          f"{ack.get('service_ms', float('nan')):.0f} ms, tick work {tick_us[i]:.0f} us, overrun flag "
          f"{int(overrun[i])}), rollback at {back['tick']} (round trip {back['round_trip_ms']:.0f} ms, tick work "
          f"{tick_us[j]:.0f} us); overruns in the deploy window: {int(window.sum())} of {len(window)} ticks{timing}; "
          f"verifier timing max {ack['timing']['max_us']:.0f} us; "
          f"run: {out['summary']['overruns']} overruns in {out['summary']['ticks']} ticks, "
          f"lateness {out['summary']['lateness_us']}; wall: {walls}")


def test_deploy_into_a_running_hil_run_on_the_virtual_bus(tmp_path):
    budget = Budget()
    _check(_run_and_deploy(tmp_path, "virtual:deploy-hil-test", "thread", budget), budget)


@pytest.mark.vcan_deploy
@pytest.mark.timeout(1800)  # measured 100-580 s in the emulated VM (the host shared with other jobs)
def test_deploy_into_a_running_hil_run_on_vcan(tmp_path, vcan_channel):
    """The plant as its own process on vcan0 (`make test-vcan` runs this as its own stage, in the VM here)."""
    budget = EMULATED_BUDGET if EMULATED else Budget(start_s=300.0)  # a plant process: numba imports
    _check(_run_and_deploy(tmp_path, vcan_channel, "process", budget), budget)


def test_deploy_a_switching_fis_on_observer_states_and_the_load_cell(tmp_path):
    """miso_observer_switch (drift_vel:1 from the observer, force:A from the load cell, a switching Sugeno) into
    a running run: the verifier builds the observer controller, the loop feeds it the load cell's forces, and
    from the swap's tick the command is bang-bang (0 or 1.2 V) until the rollback's tick."""
    # lockstep runs as fast as the machine allows: a record long enough that the run is still going when the
    # status and rollback requests arrive; the test stops it after the rollback
    budget = Budget(lockstep=True, lockstep_timeout_s=10.0, timing_checked=False, duration_s=30.0,
                    active_ticks=2000, stop_after_ticks=200)
    doc = json.loads((ROOT / "configs" / "controllers" / "miso_observer_switch.fis.json").read_text())
    out = _run_and_deploy(tmp_path, "virtual:deploy-hil-switch", "thread", budget, fis=doc)
    ack, back, rec = out["ack"], out["back"], out["rec"]
    assert ack["ok"] and back["ok"] and back["hash"] == ack["previous_hash"], (ack, back)
    ticks = rec["tick"][:, 0].astype(int)
    raw = rec["cmd_raw_V"][:, 0]
    i, j = int(np.searchsorted(ticks, ack["tick"])), int(np.searchsorted(ticks, back["tick"]))
    assert ticks[i] == ack["tick"] and ticks[j] == back["tick"] and j - i > 100
    assert np.all(raw[:i] == 0.0) and np.all(raw[j:] == 0.0)
    deployed = raw[i:j]
    assert set(np.unique(deployed)) == {0.0, 1.2}, np.unique(deployed)
    assert np.count_nonzero(np.diff(deployed)) >= 4  # it switches on the observer's and the load cell's signs
    assert out["summary"]["safe_state_entries"] == 0, out["summary"]
    print(f"switching FIS deployed at tick {ack['tick']}, rolled back at {back['tick']}: "
          f"{(deployed == 1.2).mean():.0%} on, {np.count_nonzero(np.diff(deployed))} switches; "
          f"verifier timing max {ack['timing']['max_us']:.0f} us")
