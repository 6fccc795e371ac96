"""sim_plant.can_node: the plant on the virtual bus, in lockstep, equals analysis.simulation.simulate."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from analysis.simulation import simulate
from drivers.bus import open_bus
from drivers.codec import RigCodec
from drivers.commands import CommandWriter
from drivers.sensors import SensorReader
from runtime.controllers import Controller
from sim_plant.can_node import PlantNode
from sim_plant.ground_motion import GroundMotion, load_record
from sim_plant.plant import load_system

_names = itertools.count()


class AccelFeedback(Controller):
    """A simple state-dependent controller, so any timing slip changes the response."""

    name = "accel-feedback"

    def __init__(self, n_dampers: int, quantize: RigCodec | None = None) -> None:
        super().__init__(n_dampers)
        self.q = quantize

    def evaluate(self, accel_mps2: np.ndarray) -> np.ndarray:
        a = accel_mps2
        if self.q is not None:  # what the runtime receives over the bus
            a = np.array([self.q.quantize_accel(i, float(x)) for i, x in enumerate(a)])
        v = np.clip(0.6 + 0.8 * a[2] - 0.3 * a[0], 0.0, 1.2)
        out = np.full(self.n_dampers, v)
        if self.q is not None:  # what the driver applies
            out = np.array([self.q.quantize_command(j, float(x)) for j, x in enumerate(out)])
        return out


def _short(motion: GroundMotion, n: int) -> GroundMotion:
    return GroundMotion(motion.name, motion.dt_s, motion.accel_mps2[:n], motion.source)


@pytest.mark.parametrize("rig_name", ["rig", "rig_mimo"])
def test_lockstep_equals_offline_simulation(rig_name: str, request: pytest.FixtureRequest) -> None:
    rig = request.getfixturevalue(rig_name)
    system = load_system(rig.system_path)
    motion = _short(load_record("el_centro", system.dt_s, 200.0), 1500)
    channel = f"virtual:plant-{next(_names)}"
    pbus, rbus = open_bus(channel, rig), open_bus(channel, rig)
    codec = RigCodec(rig)
    node = PlantNode(rig, pbus, system, motion, lockstep=True)
    node.start_thread()
    reader, writer = SensorReader(rbus, codec, rig), CommandWriter(rbus, codec, rig)
    ctl = AccelFeedback(rig.n_dampers)
    start = 40  # the runtime's tick when it starts: counters follow the runtime's ticks
    rbus.send(codec.encode_heartbeat(start, "ok", 0))
    acc, drift, force = [], [], []
    try:
        for k in range(len(motion.accel_mps2)):
            snap = reader.poll_lockstep(start + k, start + k, 5.0)
            assert snap.complete, f"tick {k}: {snap}"
            acc.append(snap.accel_mps2)
            drift.append(snap.truth.drift_m)
            force.append(snap.truth.force_N)
            writer.write(ctl.evaluate(snap.accel_mps2), start + k)
        result = node.wait(10.0)
        snap = reader.poll_lockstep(start + k + 1, start + k + 1, 5.0)
    finally:
        node.stop()
        pbus.shutdown()
        rbus.shutdown()
    assert result.state == "done" and result.samples == len(motion.accel_mps2) and result.cmd_timeouts == 0
    assert result.start_tick == start and not result.rejected
    assert snap.plant_status.state == "done" and snap.plant_status.tick == start + k
    ref = simulate(system, AccelFeedback(rig.n_dampers, quantize=codec), motion)
    # identical up to the wire's quantization of the *reported* values (accel 1e-4, drift 1e-6, force 0.1)
    assert np.abs(np.array(acc) - ref.accel_mps2).max() <= 0.5e-4 + 1e-9
    assert np.abs(np.array(drift) - ref.drift_m).max() <= 0.5e-6 + 1e-12
    assert np.abs(np.array(force) - ref.force_N).max() <= 0.05 + 1e-9
    assert np.abs(ref.drift_m).max() > 1e-4  # the structure really moved


def test_lockstep_aborts_without_commands(rig) -> None:
    system = load_system(rig.system_path)
    motion = _short(load_record("el_centro", system.dt_s, 100.0), 50)
    channel = f"virtual:plant-{next(_names)}"
    pbus, rbus = open_bus(channel, rig), open_bus(channel, rig)
    codec = RigCodec(rig)
    node = PlantNode(rig, pbus, system, motion, lockstep=True, lockstep_timeout_s=0.05, max_cmd_timeouts=2)
    node.start_thread()
    rbus.send(codec.encode_heartbeat(0, "ok", 0))
    result = node.wait(5.0)
    reader = SensorReader(rbus, codec, rig)
    snap = reader.poll(0)
    pbus.shutdown()
    rbus.shutdown()
    assert result.state == "aborted" and result.cmd_timeouts == 2 and "counter 1" in result.reason
    assert snap.plant_status.state == "aborted"


def test_real_time_mode_paces_and_applies_latest_command(rig) -> None:
    system = load_system(rig.system_path)
    motion = _short(load_record("el_centro", system.dt_s, 100.0), 200)
    channel = f"virtual:plant-{next(_names)}"
    pbus, rbus = open_bus(channel, rig), open_bus(channel, rig)
    codec = RigCodec(rig)
    rbus.send(codec.encode_command(0, 0.9, 0))
    node = PlantNode(rig, pbus, system, motion, lockstep=False)
    result = node.run()
    pbus.shutdown()
    rbus.shutdown()
    assert result.state == "done" and result.samples == 200 and result.commands == 1
    assert result.last_cmd_V == [pytest.approx(0.9)]
    assert result.wall_s >= 0.19  # 200 ticks at 1 kHz on absolute deadlines


def _lockstep_accel(rig, system, motion, effects=None) -> np.ndarray:
    """Floor accelerations a 0 V responder receives from a lockstep plant (with optional effects)."""
    channel = f"virtual:plant-{next(_names)}"
    pbus, rbus = open_bus(channel, rig), open_bus(channel, rig)
    codec = RigCodec(rig)
    node = PlantNode(rig, pbus, system, motion, lockstep=True, effects=effects)
    node.start_thread()
    reader, writer = SensorReader(rbus, codec, rig), CommandWriter(rbus, codec, rig)
    rbus.send(codec.encode_heartbeat(0, "ok", 0))
    acc = []
    try:
        for k in range(node.n_samples):
            snap = reader.poll_lockstep(k, k, 5.0)
            assert snap.complete
            acc.append(snap.accel_mps2)
            writer.write(np.zeros(rig.n_dampers), k)
        assert node.wait(10.0).state == "done"
    finally:
        node.stop()
        pbus.shutdown()
        rbus.shutdown()
    return np.array(acc)


def test_effects_are_applied(rig) -> None:
    from sim_plant.effects import parse_effects

    system = load_system(rig.system_path)
    motion = _short(load_record("el_centro", system.dt_s, 100.0), 100)
    plain = _lockstep_accel(rig, system, motion)
    biased = _lockstep_accel(rig, system, motion, parse_effects(["sensor_bias:column=accel_1_mps2,value=0.5"]))
    assert np.allclose(biased[:, 0] - plain[:, 0], 0.5, atol=1e-4)
    assert np.allclose(biased[:, 1:], plain[:, 1:])


def test_cli_real_time_on_the_virtual_bus(capsys: pytest.CaptureFixture[str]) -> None:
    from sim_plant.cli_plant import main

    assert main(["--bus", "virtual:cli-test", "--duration", "0.05", "--quiet"]) == 0
    assert "plant done: 51 samples" in capsys.readouterr().out


def test_cli_effect_errors_name_the_kind() -> None:
    from core.errors import UsageError
    from sim_plant.cli_plant import main

    with pytest.raises(UsageError, match="nonsense"):
        main(["--bus", "virtual:cli-test2", "--duration", "0.05", "--effect", "nonsense:x=1"])


def test_cli_missing_interface_is_a_one_line_error(capsys: pytest.CaptureFixture[str]) -> None:
    from runtime.cli import dispatch

    assert dispatch(["plant", "--bus", "vcan_nope_9", "--duration", "0.01"]) == 2
    err = capsys.readouterr().err
    assert "vcan_nope_9" in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
