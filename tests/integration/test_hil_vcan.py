"""The HIL scenarios over real SocketCAN (vcan0): `make test-vcan` runs them natively or in a QEMU VM.

In the VM Python runs ~15x slower, so real-time timing means nothing there (the rigs used here relax
overrun_streak); what these tests check is behaviour over a real kernel CAN stack: the plant as a
separate process, frames through sockets, a process killed with SIGKILL, an interface taken down.
"""

from __future__ import annotations

import os
import signal
import subprocess
import threading
import time
from pathlib import Path

import can
import numpy as np
import pytest
from test_hil_virtual import _opts, _quiet, injector, lockstep_equals_simulate, relaxed_rig, silent_accelerometer

from drivers.bus import open_bus
from runtime.cli_run import PlantHandle, run_hil
from runtime.guard import F_BUS
from runtime.recording import read_recording

pytestmark = [pytest.mark.vcan, pytest.mark.timeout(900)]


def _wait_event(loop: object, kind: str, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if any(e[1] == kind for e in list(loop.events)):  # type: ignore[attr-defined]
            return True
        time.sleep(0.01)
    return False


def test_vcan_lockstep_with_plant_process_equals_offline_simulation_despite_malformed_frames(
        tmp_path: Path, vcan_channel: str) -> None:
    """The plant as its own process over vcan0, with wrong-DLC / bad-crc / unknown-id frames injected from a
    third socket: every one rejected and counted, and the run still equal to simulate() sample for sample."""
    counts = {"dlc": 0, "checksum": 0, "unknown_id": 0}
    s = lockstep_equals_simulate(tmp_path, vcan_channel, duration_s=0.3, plant="process",
                                 inject=injector(vcan_channel, counts))
    for kind in counts:
        assert 0 < s["frames_rejected_by_reason"][kind] <= counts[kind]
    assert s["frames_rejected_by_reason"]["counter"] == 0


def test_vcan_lockstep_clipped_optimal_over_can_fd_with_plant_process_equals_offline_simulation(
        tmp_path: Path, vcan_channel: str) -> None:
    """CAN FD frames with bit-rate switch over real SocketCAN (vcan0 at MTU 72): the plant process sends the load
    cells' forces, the loop's reader decodes them and clipped-optimal (a ForceSensing law) gets them before each
    evaluate; its commands equal simulate()'s on the wire's numbers, tick for tick (MIMO: two load cells)."""
    from test_hil_force_sensing import hil_equals_sim

    with open(f"/sys/class/net/{vcan_channel}/mtu") as f:
        assert int(f.read()) == 72, "vcan0 is not CAN FD capable (scripts/run_vcan_tests.sh sets MTU 72)"
    out = hil_equals_sim(tmp_path, "rig_mimo.toml", None, bus=vcan_channel, plant="process",
                         record=("el_centro", 100.0, 0.6), min_drift_m=0.0)
    assert out["switches"] >= 4 and np.isfinite(out["record"]["force_N"]).all()


def test_vcan_silent_accelerometer_goes_safe_and_back(tmp_path: Path, vcan_channel: str) -> None:
    # a VM can stall for 0.1 s: a longer lockstep timeout, and a shorter silence to keep the test short
    silent_accelerometer(tmp_path, vcan_channel, timeout_s=0.5, start=200, n_silent=20, duration_s=0.4)


def test_vcan_plant_process_killed_runtime_goes_safe_recording_intact(tmp_path: Path, vcan_channel: str) -> None:
    # a VM runs Python ~15x slower: most 1 kHz slots are skipped, so ages in ticks jump; stale after 200
    rig_path = relaxed_rig(tmp_path, overrun_streak=10**6, stale_ticks=200, safe_state="passive-off")
    killed = {}

    def on_start(loop, handle: PlantHandle) -> None:  # noqa: ANN001
        def kill() -> None:
            if _wait_event(loop, "armed", 120):
                time.sleep(0.5)
                os.kill(handle.pid, signal.SIGKILL)  # the plant process dies without a word
                killed["tick"] = loop.tick

        threading.Thread(target=kill, daemon=True).start()

    # 15 s: in the emulated VM the plant process needs seconds before its frames make the loop arm
    opts = _opts(tmp_path, rig=rig_path, bus=vcan_channel, duration_s=15.0, controller="1.0", plant="process")
    result = run_hil(opts, out=_quiet, on_start=on_start)
    s = result.summary
    assert "tick" in killed, "the loop never armed (no plant frames?)"
    rec = read_recording(tmp_path / "rec")
    assert rec.complete and rec.n_ticks == s["ticks"]
    assert s["safe_state_entries_by_reason"]["stale_sensor"] >= 1
    assert rec["safe"][-10:, 0].all() and (rec["cmd_V"][-10:] == 0.0).all()
    enter = [e["tick"] for e in rec.events if e["kind"] == "safe_enter"]
    assert enter and enter[-1] >= killed["tick"]


class ResilientBus:
    """The plant's socket for the down/up test: a failed send/recv reopens the socket (a real node would
    simply keep transmitting once the bus is back); nothing else changes."""

    def __init__(self, channel: str, rig: object) -> None:
        self.channel, self.rig = channel, rig
        self.bus = open_bus(channel, rig)
        self.failures = 0

    def _reopen(self) -> None:
        self.failures += 1
        time.sleep(0.01)
        try:
            self.bus.shutdown()
            self.bus = open_bus(self.channel, self.rig)
        except Exception:  # noqa: BLE001 - still down: try again at the next call
            pass

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        try:
            self.bus.send(msg, timeout)
        except (can.CanError, OSError):
            self._reopen()

    def recv(self, timeout: float | None = None) -> can.Message | None:
        try:
            return self.bus.recv(timeout)
        except (can.CanError, OSError):
            self._reopen()
            return None

    def shutdown(self) -> None:
        self.bus.shutdown()


def test_vcan_interface_down_and_up(tmp_path: Path, vcan_channel: str) -> None:
    # the emulated guest runs a tick every 50-200 ms (98 % of slots skipped): frames there are often older than
    # 200 ticks, and the loop once never had the 50 healthy ticks in a row it needs to arm. Staleness is not what
    # this test is about (the bus fault drives the safe state): 2,000 ticks there.
    emulated = os.environ.get("QUAKELOOP_VCAN_EMULATED", "") not in ("", "0")
    rig_path = relaxed_rig(tmp_path, overrun_streak=10**6, stale_ticks=2000 if emulated else 200,
                           safe_state="passive-off")
    holder: dict = {}

    def factory(rig, bus_spec, system, motion, lockstep):  # noqa: ANN001, ANN202
        from sim_plant.can_node import PlantNode

        bus = ResilientBus(bus_spec, rig)
        node = PlantNode(rig, bus, system, motion, lockstep=False, wait_start=True)
        holder["bus"] = bus
        node.start_thread()
        return PlantHandle(node=node, bus=bus)

    def on_start(loop, handle) -> None:  # noqa: ANN001
        def flap() -> None:
            if not _wait_event(loop, "armed", 120):
                return
            time.sleep(0.5)
            subprocess.run(["ip", "link", "set", vcan_channel, "down"], check=True)
            holder["down_tick"] = loop.tick
            time.sleep(0.5)
            subprocess.run(["ip", "link", "set", vcan_channel, "up"], check=True)
            holder["up_tick"] = loop.tick

        threading.Thread(target=flap, daemon=True).start()

    # in the emulated VM the loop can need tens of seconds to arm (it once never armed within 8 s, and under
    # a host loaded by two VMs and valgrind not within the 70 s wall of a 20 s record): 40 s there
    opts = _opts(tmp_path, rig=rig_path, bus=vcan_channel, duration_s=40.0 if emulated else 20.0, controller="1.0",
                 plant_factory=factory)
    try:
        result = run_hil(opts, out=_quiet, on_start=on_start)
    finally:
        subprocess.run(["ip", "link", "set", vcan_channel, "up"], check=False)
    rec = read_recording(tmp_path / "rec")
    assert "up_tick" in holder, "the loop never armed"
    kinds = [e["kind"] for e in rec.events]
    assert "bus_fault" in kinds and "bus_reopened" in kinds, kinds
    assert kinds.index("bus_reopened") > kinds.index("bus_fault")
    ticks = rec["tick"][:, 0]
    down = (ticks > holder["down_tick"]) & (ticks <= holder["up_tick"])
    assert down.any() and rec["safe"][down, 0].all()  # safe while the interface was down
    assert (rec["faults"][down, 0].astype(int) & F_BUS).any()  # ... because of the bus
    after = ticks > holder["up_tick"]
    assert (rec["safe"][after, 0] == 0).any(), "never healthy again after the interface came back"
    assert rec["cmd_V"][after][rec["safe"][after, 0] == 0].max() > 0.1  # the controller's command gets through
    faults = result.loop.counters
    assert faults.read_errors + faults.write_errors > 0 and result.loop.health.reopens >= 1
