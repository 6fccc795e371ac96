"""The HIL runtime against the CAN plant node on python-can's virtual bus (host; no kernel CAN needed).

The same scenarios run over real SocketCAN in test_hil_vcan.py (make test-vcan, in the VM here).

Quantization: the bus carries accelerations in 1e-4 m/s^2 steps, commands in 1e-4 V steps and truth
drifts in 1e-6 m steps. The controller therefore sees quantized inputs and the plant gets quantized
commands, so the loop is compared with ``simulate()`` running ``WireController``: the same controller
fed the accelerations after an encode/decode through the rig's own codec, the same guard, and its
command passed through the codec too. That reproduces what the wire does operation for operation,
so commands must be *equal* and the truth drift equal up to its 1e-6 m frame quantization.
"""

from __future__ import annotations

import gc
import threading
import time
from pathlib import Path

import can
import numpy as np
import pytest
from wire_controller import WireController

from analysis.simulation import simulate
from drivers.bus import open_bus
from drivers.codec import RigCodec, frame_crc
from drivers.rig_config import CONFIG_DIR, load_rig
from runtime.cli_run import PlantHandle, RunOptions, run_hil
from runtime.controllers import Controller
from runtime.recording import read_recording
from sim_plant.ground_motion import load_record
from sim_plant.plant import load_system

pytestmark = pytest.mark.timeout(300)


class Proportional(Controller):
    """V = gain * |a1| + gain2 * |a3|: sensitive to every input sample (a passive one would prove nothing)."""

    name = "proportional"

    def __init__(self, n_dampers: int, gain: float = 0.8, gain2: float = 0.3) -> None:
        super().__init__(n_dampers)
        self.gain, self.gain2 = gain, gain2

    def evaluate(self, accel_mps2: np.ndarray) -> np.ndarray:
        self._out[:] = self.gain * abs(float(accel_mps2[0])) + self.gain2 * abs(float(accel_mps2[2]))
        return self._out


class DroppingBus:
    """A plant-side bus proxy that drops chosen frames: a silent node, or a plant that died."""

    def __init__(self, inner: can.BusABC, drop: callable) -> None:
        self.inner, self.drop = inner, drop
        self.sent_by_id: dict[int, int] = {}
        self.dropped = 0

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        n = self.sent_by_id.get(msg.arbitration_id, 0)
        self.sent_by_id[msg.arbitration_id] = n + 1
        if self.drop(msg.arbitration_id, n):
            self.dropped += 1
            return
        self.inner.send(msg, timeout)

    def __getattr__(self, name: str) -> object:
        return getattr(self.inner, name)


def dropping_plant(drop: callable, holder: dict) -> callable:
    """A RunOptions.plant_factory whose PlantNode sends through a DroppingBus (kept in holder['bus'])."""

    def factory(rig, bus_spec, system, motion, lockstep):  # noqa: ANN001, ANN202
        from sim_plant.can_node import PlantNode

        inner = open_bus(bus_spec, rig)
        proxy = DroppingBus(inner, drop)
        node = PlantNode(rig, proxy, system, motion, lockstep=lockstep, wait_start=True)
        holder["bus"], holder["node"] = proxy, node
        node.start_thread()
        return PlantHandle(node=node, bus=inner)

    return factory


def relaxed_rig(tmp_path: Path, **runtime: object) -> str:
    """configs/rig.toml with [runtime] overrides (absolute system/dbc paths so it can live in tmp_path)."""
    text = (CONFIG_DIR / "rig.toml").read_text()
    text = text.replace('system = "miso"', f'system = "{CONFIG_DIR / "systems" / "miso.toml"}"')
    text = text.replace('dbc = "quakeloop.dbc"', f'dbc = "{CONFIG_DIR / "quakeloop.dbc"}"')
    for key, value in runtime.items():
        lines = text.splitlines()
        lines = [f"{key} = {value!r}".replace("'", '"') if ln.split("=")[0].strip() == key else ln for ln in lines]
        text = "\n".join(lines) + "\n"
    path = tmp_path / "rig.toml"
    path.write_text(text)
    return str(path)


def _opts(tmp_path: Path, **kw: object) -> RunOptions:
    base = {"rig": str(CONFIG_DIR / "rig.toml"), "bus": f"virtual:hil-{tmp_path.name}", "record": "el_centro",
            "pga_gal": 100.0, "record_dir": str(tmp_path / "rec"), "quiet": True}
    base.update(kw)
    return RunOptions(**base)


def _quiet(_line: str) -> None:
    pass


def lockstep_equals_simulate(tmp_path: Path, bus: str, duration_s: float, plant: str = "auto",
                             inject: callable | None = None) -> dict:
    """Run a lockstep HIL with the Proportional controller and compare with simulate(WireController)."""
    rig = load_rig(CONFIG_DIR / "rig.toml")
    system = load_system(rig.system_path)
    motion = load_record("el_centro", system.dt_s, 100.0)
    n = int(round(duration_s / system.dt_s)) + 1
    short = motion.__class__(motion.name, motion.dt_s, motion.accel_mps2[:n], motion.source)
    wire = WireController(Proportional(1), rig)
    ref = simulate(system, wire, short)
    written = np.array(wire.written)

    # lockstep_timeout_s: this compares samples, not timing; a loaded machine (or a cold numba cache in the
    # plant thread) can stall a tick past the 0.5 s default, which would run it stale and go safe.
    opts = _opts(tmp_path, bus=bus, lockstep=True, duration_s=duration_s, plant=plant,
                 controller_object=Proportional(1), lockstep_timeout_s=10.0)
    stop_inject = threading.Event()

    def on_start(loop, handle):  # noqa: ANN001, ANN202
        if inject is not None:
            threading.Thread(target=inject, args=(stop_inject,), daemon=True).start()

    result = run_hil(opts, out=_quiet, on_start=on_start)
    stop_inject.set()
    rec = read_recording(tmp_path / "rec")
    s = result.summary
    assert s["ticks"] == n, s
    assert rec["tick"][:, 0].tolist() == list(range(n))
    # the heap was frozen before the loop (imports, kernels, plant) and the run's collections were counted
    assert s["gc"]["frozen_objects"] > 10_000 and len(s["gc"]["collections"]) == 3
    assert gc.get_freeze_count() == 0  # unfrozen after the run
    assert s["safe_state_entries"] == 0, s
    # commands: the guard output at tick k (recorded) is what simulate's wire controller produced at tick k
    np.testing.assert_array_equal(rec["cmd_V"], written)
    assert written.max() > 0.01  # the controller really acted (0.04 V in El Centro's first 0.3 s)
    # the plant's truth equals the offline plant to the truth frames' quantization (1e-6 m)
    assert np.max(np.abs(rec["truth_drift_m"] - ref.drift_m)) <= 0.5e-6 + 1e-12
    # and what the controller saw is the offline acceleration after the codec
    assert np.max(np.abs(rec["accel_mps2"] - ref.accel_mps2)) <= 0.5e-4 + 1e-12
    return s


def test_lockstep_closed_loop_equals_offline_simulation(tmp_path: Path) -> None:
    s = lockstep_equals_simulate(tmp_path, f"virtual:eq-{tmp_path.name}", duration_s=3.0)
    assert s["frames_rejected"] == 0 and s["J1"] is not None


def injector(bus_spec: str, counts: dict[str, int]) -> callable:
    """A thread body sending malformed frames: wrong DLC, bad crc, unknown id (every 2 ms until stopped)."""
    rig = load_rig(CONFIG_DIR / "rig.toml")
    codec = RigCodec(rig)
    accel_id = rig.floors[0].can_id

    def run(stop: threading.Event) -> None:
        bus = open_bus(bus_spec, rig)
        try:
            k = 0
            while not stop.is_set():
                good = codec.encode_accel(0, 0.5, 7)
                kind = ("dlc", "checksum", "unknown_id")[k % 3]
                if kind == "dlc":
                    msg = can.Message(arbitration_id=accel_id, data=bytes(good.data[:4]), is_extended_id=False)
                elif kind == "checksum":
                    data = bytearray(good.data)
                    data[-1] ^= 0x5A
                    msg = can.Message(arbitration_id=accel_id, data=bytes(data), is_extended_id=False)
                else:
                    payload = bytes(5)
                    msg = can.Message(arbitration_id=0x1FE, data=payload + bytes((frame_crc(0x1FE, payload),)),
                                      is_extended_id=False)
                bus.send(msg)
                counts[kind] += 1
                k += 1
                time.sleep(0.002)
        finally:
            bus.shutdown()

    return run


def test_malformed_frames_are_rejected_counted_and_change_nothing_in_lockstep(tmp_path: Path) -> None:
    bus = f"virtual:bad-{tmp_path.name}"
    counts = {"dlc": 0, "checksum": 0, "unknown_id": 0}
    s = lockstep_equals_simulate(tmp_path, bus, duration_s=2.0, inject=injector(bus, counts))
    by_reason = s["frames_rejected_by_reason"]
    sent = sum(counts.values())
    assert sent > 30
    # everything injected while the loop ran was rejected under its own reason (the rest came after the end)
    for kind in counts:
        assert 0 < by_reason[kind] <= counts[kind], (by_reason, counts)
    assert by_reason["counter"] == 0 and s["frames_rejected"] == sum(by_reason.values())


def test_counter_jumps_rejected_while_the_loop_keeps_its_rate(tmp_path: Path) -> None:
    rig_path = relaxed_rig(tmp_path, overrun_streak=100000)
    bus = f"virtual:jump-{tmp_path.name}"
    rig = load_rig(rig_path)
    codec = RigCodec(rig)
    sent = {"n": 0}

    def inject(stop: threading.Event, loop) -> None:  # noqa: ANN001
        b = open_bus(bus, rig)
        try:
            while not stop.wait(0.05) and not loop.stop_reason:
                if loop.running:  # a floor-3 frame with a counter far from the node's sequence
                    b.send(codec.encode_accel(2, 0.1, (int(time.monotonic() * 1000) + 128) & 0xFF))
                    sent["n"] += 1
        finally:
            b.shutdown()

    stop = threading.Event()

    def on_start(loop, handle):  # noqa: ANN001, ANN202
        threading.Thread(target=inject, args=(stop, loop), daemon=True).start()

    result = run_hil(_opts(tmp_path, rig=rig_path, bus=bus, duration_s=2.0, controller="0.5"), out=_quiet,
                     on_start=on_start)
    stop.set()
    s = result.summary
    # each injected frame is rejected, and so is the node's next genuine one (it resynchronised on the fake)
    assert s["frames_rejected_by_reason"]["counter"] >= sent["n"] - 1 > 10
    # the loop neither stalled nor stopped: every slot of the run was a tick or a counted skip
    t = result.loop.sched
    assert s["ticks"] + t.skipped_slots >= 2000
    print(f"counter-jump run: {s['ticks']} ticks, overruns {s['overruns']}, lateness {s['lateness_us']}")


def silent_accelerometer(tmp_path: Path, bus: str, timeout_s: float = 0.1, start: int = 800, n_silent: int = 50,
                         duration_s: float = 1.5) -> None:
    """Floor 2's node is silent for its samples start..start+n_silent-1; lockstep, so the outcome is exact."""
    rig_path = relaxed_rig(tmp_path, safe_state="passive-off")
    rig = load_rig(rig_path)
    f2 = rig.floors[1].can_id
    holder: dict = {}
    opts = _opts(tmp_path, rig=rig_path, bus=bus, duration_s=duration_s, controller="1.0", lockstep=True,
                 lockstep_timeout_s=timeout_s,
                 plant_factory=dropping_plant(lambda cid, n: cid == f2 and start <= n < start + n_silent, holder))
    result = run_hil(opts, out=_quiet)
    s = result.summary
    rec = read_recording(tmp_path / "rec")
    n = int(round(duration_s * 1000)) + 1
    assert holder["bus"].dropped == n_silent and s["ticks"] == n
    assert s["safe_state_entries"] == 1 and s["safe_state_entries_by_reason"]["stale_sensor"] == 1, s
    events = [(e["tick"], e["kind"]) for e in rec.events if e["kind"] in ("safe_enter", "safe_leave")]
    # a lockstep tick whose frame did not come within the timeout is stale at once; back after 50 healthy
    # ticks (the guard's recover_ticks) once the node is back. Its first frame jumps n_silent + 1 counts past
    # its last one and is rejected ("counter": the node resynchronises on it), so the first healthy tick is
    # start + n_silent + 1 and the guard lets the controller back 49 ticks later.
    back = start + n_silent + 50
    assert events == [(start, "safe_enter"), (back, "safe_leave")], events
    safe = rec["safe"][:, 0].astype(bool)
    assert safe[start:back].all() and not safe[:start].any() and not safe[back:].any()
    assert (rec["cmd_V"][start:back] == 0.0).all()
    # bumpless: the slew limit (120 V/s = 0.12 V per tick) brings the command back to 1.0 V
    np.testing.assert_allclose(rec["cmd_V"][back:back + 8, 0], 0.12 * np.arange(1, 9), atol=1e-12)
    np.testing.assert_allclose(rec["cmd_V"][back + 9:, 0], 1.0, atol=1e-12)
    assert s["lockstep_timeouts"] == n_silent + 1 and s["frames_rejected_by_reason"]["counter"] == 1


def test_silent_accelerometer_goes_safe_and_comes_back(tmp_path: Path) -> None:
    silent_accelerometer(tmp_path, f"virtual:silent-{tmp_path.name}")


def plant_dies(tmp_path: Path, bus: str, lockstep: bool) -> dict:
    """The plant stops sending anything after its sample 1000: safe state, recording intact."""
    rig_path = relaxed_rig(tmp_path, overrun_streak=100000, safe_state="hold-ramp", hold_ramp_s=0.2)
    holder: dict = {}
    rig = load_rig(rig_path)
    f1 = rig.floors[0].can_id
    sent = {"n": 0}

    def dead(cid: int, n: int) -> bool:
        if cid == f1:
            sent["n"] = n
        return sent["n"] >= 1000

    opts = _opts(tmp_path, rig=rig_path, bus=bus, duration_s=3.0, controller="0.8", lockstep=lockstep,
                 lockstep_timeout_s=0.05, plant_factory=dropping_plant(dead, holder))
    result = run_hil(opts, out=_quiet)
    s = result.summary
    rec = read_recording(tmp_path / "rec")
    assert s["safe_state_entries_by_reason"]["stale_sensor"] == 1, s
    assert rec["safe"][-5:, 0].all()  # safe at the end: the plant never came back
    assert rec.n_ticks == s["ticks"] and rec.complete
    assert np.isfinite(rec["truth_drift_m"][1:1000]).all()  # the truth before the plant died is all there
    return s


def test_plant_dies_runtime_goes_safe_and_recording_survives(tmp_path: Path) -> None:
    s = plant_dies(tmp_path, f"virtual:dies-{tmp_path.name}", lockstep=True)
    assert s["stop_reason"].startswith("lockstep: no frames")  # gave up after 2 s of silence
    rec = read_recording(tmp_path / "rec")
    assert np.allclose(rec["cmd_V"][-1], 0.0) or rec.n_ticks < 1200  # hold-ramp toward 0 V
