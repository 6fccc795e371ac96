"""`quakeloop plant --lockstep` in a subprocess on vcan0, answered by a tiny responder; candump sees it all."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import cantools
import cantools.logreader
import numpy as np
import pytest

from drivers.codec import RigCodec
from drivers.commands import CommandWriter
from drivers.rig_config import CONFIG_DIR
from drivers.sensors import SensorReader

pytestmark = pytest.mark.vcan

REPO = CONFIG_DIR.parent
DURATION_S = 0.2  # 201 samples: Python in the VM is ~15x slower (and the imports dominate)


def _plant_cmd(channel: str, *extra: str) -> list[str]:
    return [sys.executable, "-c", "from runtime.cli import main; main()", "plant", "--rig",
            str(CONFIG_DIR / "rig.toml"), "--bus", channel, "--record", "el_centro", "--pga-gal", "100",
            "--duration", str(DURATION_S), *extra]


def _wait_for_plant(reader: SensorReader, proc: subprocess.Popen, timeout_s: float) -> None:
    """The plant announces 'waiting' once its bus is open (numba import first: slow in a VM)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        snap = reader.poll_lockstep(0, 0, 0.5)
        if snap.plant_status is not None and snap.plant_status.state == "waiting":
            return
        if proc.poll() is not None:
            pytest.fail(f"plant exited early ({proc.returncode}): {proc.communicate()}")
    pytest.fail("the plant never announced 'waiting'")


@pytest.mark.slow
@pytest.mark.timeout(1200)  # in the VM the plant's imports (numpy, scipy, numba) alone take minutes under load
def test_lockstep_plant_subprocess(vcan_bus_factory, vcan_channel, rig, tmp_path: Path) -> None:
    bus = vcan_bus_factory()
    codec = RigCodec(rig)
    reader, writer = SensorReader(bus, codec, rig), CommandWriter(bus, codec, rig)
    log = tmp_path / "plant.log"
    candump = subprocess.Popen(["candump", "-L", vcan_channel], stdout=log.open("w"), stderr=subprocess.PIPE)
    plant = subprocess.Popen(_plant_cmd(vcan_channel, "--lockstep", "--lockstep-timeout-s", "10"),
                             cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    n = int(round(DURATION_S * rig.rate_hz)) + 1
    start = 1000
    try:
        _wait_for_plant(reader, plant, 900.0)
        bus.send(codec.encode_heartbeat(start, "ok", 0))
        peak = 0.0
        for k in range(n):
            snap = reader.poll_lockstep(start + k, start + k, 20.0)
            assert snap.complete, f"tick {start + k}: {snap}"
            assert snap.truth is not None and snap.truth.counter == (start + k) & 0xFF
            peak = max(peak, float(np.abs(snap.accel_mps2).max()))
            writer.write(np.array([0.5 + 0.5 * (k % 2)]), start + k)  # alternating: a visible command
        snap = reader.poll_lockstep(start + n, start + n, 30.0)
        assert snap.plant_status is not None and snap.plant_status.state == "done"
        assert snap.plant_status.tick == start + n - 1
        out, err = plant.communicate(timeout=60)
    finally:
        if plant.poll() is None:
            plant.kill()
        time.sleep(0.3)
        candump.send_signal(signal.SIGINT)
        candump.wait(timeout=10)
    assert plant.returncode == 0, err
    assert f"plant done: {n} samples from tick {start}" in out and f"{n} commands, 0 rejected" in out
    assert reader.rejected_total == 0 and peak > 0.01
    # the capture, decoded with the DBC by cantools (not our codec); the `python -m cantools decode` CLI
    # itself is exercised in test_vcan_drivers (its import alone costs a minute or two in the VM)
    db = cantools.database.load_file(str(CONFIG_DIR / "quakeloop.dbc"))
    names: dict[str, int] = {}
    for line in log.read_text().splitlines():
        entry = cantools.logreader.Parser().parse(line)
        assert entry is not None, line
        msg = db.get_message_by_frame_id(entry.frame_id)
        db.decode_message(entry.frame_id, entry.data)
        names[msg.name] = names.get(msg.name, 0) + 1
    assert names["ACCEL_F1"] == names["ACCEL_F3"] == names["SIM_TRUTH_DRIFT"] == names["DAMPER_CMD_A"] == n
    assert names["SIM_PLANT_STATUS"] >= 2 and names["RUNTIME_HEARTBEAT"] == 1
