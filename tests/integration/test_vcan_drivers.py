"""The drivers over real SocketCAN (vcan0): round trips, candump + cantools decode, rejections, link down/up.

Run by scripts/run_vcan_tests.sh (directly where the kernel has vcan, else in a VM).
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import can
import numpy as np
import pytest

from core.errors import BusError
from drivers.codec import RigCodec
from drivers.commands import CommandWriter
from drivers.health import BusHealth
from drivers.rig_config import CONFIG_DIR
from drivers.sensors import SensorReader

pytestmark = pytest.mark.vcan

DBC = CONFIG_DIR / "quakeloop.dbc"


def _drain(reader: SensorReader, tick: int, until: float = 2.0, want: int = 3):
    """Poll until `want` floors are fresh (frames cross the kernel asynchronously)."""
    deadline = time.monotonic() + until
    fresh = np.zeros(reader.rig.n_floors, dtype=bool)
    snap = reader.poll(tick)
    while True:
        fresh |= snap.fresh
        if fresh.sum() >= want or time.monotonic() > deadline:
            return snap, fresh
        time.sleep(0.005)
        snap = reader.poll(tick)


def _start_candump(channel: str, path: Path) -> subprocess.Popen:
    proc = subprocess.Popen(["candump", "-L", channel], stdout=path.open("w"), stderr=subprocess.PIPE)
    time.sleep(0.5)  # candump binds its socket
    return proc


def _stop_candump(proc: subprocess.Popen) -> None:
    time.sleep(0.3)
    proc.send_signal(signal.SIGINT)
    proc.wait(timeout=10)


def test_round_trip_between_two_buses(vcan_bus_factory, rig) -> None:
    node, runtime = vcan_bus_factory(), vcan_bus_factory()
    codec = RigCodec(rig)
    reader, writer = SensorReader(runtime, codec, rig), CommandWriter(runtime, codec, rig)
    for m in codec.encode_truth(5, [0.01, -0.02, 0.003], [1234.5], 0.75):
        node.send(m)
    for i, a in enumerate((0.5, -1.25, 2.0)):
        node.send(codec.encode_accel(i, a, 5))
    snap, fresh = _drain(reader, 1)
    assert fresh.all() and np.allclose(snap.accel_mps2, [0.5, -1.25, 2.0])
    assert snap.truth is not None and np.allclose(snap.truth.drift_m, [0.01, -0.02, 0.003])
    assert reader.rejected_total == 0
    writer.write(np.array([0.85]), 5)
    msg = node.recv(2.0)
    assert msg is not None and codec.decode(msg).cmd_V == pytest.approx(0.85)
    assert runtime.recv(0.2) is None  # receive_own_messages is off


def test_candump_capture_decodes_with_the_dbc(vcan_bus_factory, vcan_channel, rig, tmp_path: Path) -> None:
    bus = vcan_bus_factory()
    codec = RigCodec(rig)
    log = tmp_path / "capture.log"
    proc = _start_candump(vcan_channel, log)
    try:
        bus.send(codec.encode_accel(0, -0.4321, 17))
        bus.send(codec.encode_command(0, 0.6, 17))
        bus.send(codec.encode_heartbeat(17, "ok", 0))
        for m in codec.encode_truth(17, [0.001, 0.002, 0.003], [500.0], 0.25):
            bus.send(m)
    finally:
        _stop_candump(proc)
    lines = log.read_text().splitlines()
    assert len(lines) == 5, lines
    out = subprocess.run([sys.executable, "-m", "cantools", "decode", "--single-line", str(DBC)],
                         input="\n".join(lines) + "\n", capture_output=True, text=True, timeout=600, check=True).stdout
    decoded = _parse_cantools_decode(out)
    assert decoded["ACCEL_F1"]["accel_mps2"] == pytest.approx(-0.4321) and decoded["ACCEL_F1"]["counter"] == 17
    assert decoded["DAMPER_CMD_A"]["cmd_V"] == pytest.approx(0.6) and decoded["DAMPER_CMD_A"]["counter"] == 17
    assert decoded["RUNTIME_HEARTBEAT"]["tick"] == 17 and decoded["RUNTIME_HEARTBEAT"]["state"] == "ok"
    assert decoded["SIM_TRUTH_DRIFT"]["drift_s3_m"] == pytest.approx(0.003)
    assert decoded["SIM_TRUTH_FORCE"]["force_A_N"] == pytest.approx(500.0)
    assert decoded["SIM_TRUTH_FORCE"]["ground_accel_mps2"] == pytest.approx(0.25)


def _parse_cantools_decode(out: str) -> dict[str, dict[str, float | str]]:
    """`cantools decode --single-line` lines -> {message: {signal: value}} (units dropped)."""
    result: dict[str, dict[str, float | str]] = {}
    for m in re.finditer(r":: (\w+)\((.*)\)\s*$", out, re.MULTILINE):
        signals: dict[str, float | str] = {}
        for part in m.group(2).split(", "):
            name, _, value = part.partition(": ")
            text = value.split(" ")[0].strip("'")
            try:
                signals[name] = float(text)
            except ValueError:
                signals[name] = text
        result[m.group(1)] = signals
    return result


def test_malformed_frames_over_the_wire(vcan_bus_factory, vcan_channel, rig) -> None:
    node, runtime = vcan_bus_factory(), vcan_bus_factory()
    codec = RigCodec(rig)
    reader = SensorReader(runtime, codec, rig)
    for i in range(3):
        node.send(codec.encode_accel(i, 0.1, 20))
    good = codec.encode_accel(0, 0.2, 21)
    subprocess.run(["cansend", vcan_channel, "120#0102"], check=True, timeout=10)  # wrong DLC, standard tool
    bad = bytearray(good.data)
    bad[2] ^= 0x10
    node.send(can.Message(arbitration_id=0x120, data=bad, is_extended_id=False))  # checksum
    node.send(can.Message(arbitration_id=0x1EE, data=good.data, is_extended_id=False))  # unknown id in our block
    node.send(can.Message(arbitration_id=0x3EE, data=good.data, is_extended_id=False))  # outside: kernel-filtered
    node.send(codec.encode_accel(1, 0.2, 90))  # counter jump
    node.send(codec.encode_accel(2, 0.2, 20))  # repeated counter
    deadline = time.monotonic() + 3.0
    while reader.rejected_total < 5 and time.monotonic() < deadline:
        reader.poll(1)
        time.sleep(0.01)
    assert reader.rejected == {"unknown_id": 1, "dlc": 1, "checksum": 1, "range": 0, "error_frame": 0, "counter": 2}
    node.send(good)  # the node carries on: accepted
    _, fresh = _drain(reader, 2, want=1)
    assert fresh[0]


def test_interface_down_detected_reopened_traffic_resumes(vcan_bus_factory, vcan_channel, rig) -> None:
    if os.geteuid() != 0:
        pytest.skip("taking vcan0 down needs root (the VM harness runs as root)")
    node = vcan_bus_factory()
    codec = RigCodec(rig)
    health = BusHealth(vcan_channel, rig)
    reader = SensorReader(health.bus, codec, rig, on_failure=health.note_failure)
    writer = CommandWriter(health.bus, codec, rig, on_failure=health.note_failure)
    health.attach(reader, writer)
    writer.write(np.array([0.3]), 1)
    assert node.recv(2.0) is not None
    try:
        subprocess.run(["ip", "link", "set", vcan_channel, "down"], check=True, timeout=10)
        assert health.check() == "down" and health.interface_up() is False
        with pytest.raises(BusError):
            writer.write(np.array([0.3]), 2)
        assert writer.send_errors == 1 and health.failures >= 1 and health.state == "down"
        assert not health.try_reopen()  # still down: no reopen, no exception
    finally:
        subprocess.run(["ip", "link", "set", vcan_channel, "up"], check=True, timeout=10)
    time.sleep(0.25)  # try_reopen is rate limited
    assert health.try_reopen() and health.ok and health.reopens == 1
    assert reader.bus is health.bus and writer.bus is health.bus
    writer.write(np.array([0.4]), 3)
    node2 = vcan_bus_factory()  # the old test-side socket saw ENETDOWN as well: a fresh one receives
    for i in range(3):
        node2.send(codec.encode_accel(i, 0.7, 3))
    try:
        snap, fresh = _drain(reader, 5)
        assert fresh.all() and np.allclose(snap.accel_mps2, 0.7)
    finally:
        health.bus.shutdown()
