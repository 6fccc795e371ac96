"""drivers.sensors / commands / health / bus on python-can's in-process virtual bus."""

from __future__ import annotations

import itertools
import threading
import time

import can
import numpy as np
import pytest

from drivers.bus import InProcessBus, open_bus, receiver, rig_filters, socketcan_available
from drivers.codec import RigCodec
from drivers.commands import CommandWriter
from drivers.health import CAN_ERR_BUSOFF, CAN_ERR_RESTARTED, BusHealth
from drivers.sensors import NEVER, SensorReader
from runtime.errors import BusError, ConfigError

_names = itertools.count()


@pytest.fixture
def pair(rig):
    """(node side bus, runtime side bus, codec, reader) on a fresh virtual channel."""
    channel = f"virtual:test-sensors-{next(_names)}"
    node, runtime = open_bus(channel, rig), open_bus(channel, rig)
    codec = RigCodec(rig)
    yield node, runtime, codec, SensorReader(runtime, codec, rig)
    node.shutdown()
    runtime.shutdown()


def _send_tick(bus, codec, counter, accel=(0.1, 0.2, 0.3), truth=True):
    if truth:
        for m in codec.encode_truth(counter, [1e-3, 2e-3, 3e-3], [100.0], 0.5):
            bus.send(m)
    for i, a in enumerate(accel):
        bus.send(codec.encode_accel(i, a, counter))


def test_poll_ages_fresh_and_truth(pair) -> None:
    node, _, codec, reader = pair
    snap = reader.poll(0)
    assert not snap.fresh.any() and (snap.age_ticks == NEVER).all() and snap.truth is None
    _send_tick(node, codec, 0)
    snap = reader.poll(1)
    assert snap.complete and np.allclose(snap.accel_mps2, [0.1, 0.2, 0.3]) and (snap.age_ticks == 0).all()
    assert snap.truth is not None and snap.truth.counter == 0 and np.allclose(snap.truth.force_N, [100.0])
    assert list(snap.counters) == [0, 0, 0]
    snap = reader.poll(4)
    assert not snap.fresh.any() and (snap.age_ticks == 3).all() and snap.stale(2).all()
    assert np.allclose(snap.accel_mps2, [0.1, 0.2, 0.3])  # last valid values are kept
    assert reader.rejected_total == 0


def test_malformed_frames_rejected_and_counted(pair) -> None:
    node, _, codec, reader = pair
    _send_tick(node, codec, 10, truth=False)
    good = codec.encode_accel(0, 1.0, 11)
    node.send(can.Message(arbitration_id=good.arbitration_id, data=good.data[:4], is_extended_id=False))  # dlc
    bad = bytearray(good.data)
    bad[1] ^= 0xFF
    node.send(can.Message(arbitration_id=good.arbitration_id, data=bad, is_extended_id=False))  # checksum
    node.send(can.Message(arbitration_id=0x1F0, data=good.data, is_extended_id=False))  # unknown id
    node.send(codec.encode_accel(1, 1.0, 10))  # repeated counter
    node.send(codec.encode_accel(2, 1.0, 50))  # counter jump beyond max_counter_gap
    node.send(codec.encode_accel(0, 100.0, 11))  # saturated: range
    snap = reader.poll(1)
    assert reader.rejected == {"unknown_id": 1, "dlc": 1, "checksum": 1, "range": 1, "error_frame": 0, "counter": 2}
    assert reader.rejected_total == 6
    assert list(snap.fresh) == [True, True, True]  # the good frames of counter 10
    node.send(codec.encode_accel(2, 2.0, 51))  # resynchronised after the jump
    node.send(codec.encode_accel(1, 2.0, 12))  # 11 lost: a gap of one, accepted
    snap = reader.poll(2)
    assert list(snap.fresh) == [False, True, True] and reader.lost_frames == [0, 1, 0]


def test_poll_lockstep_waits_without_spinning(pair) -> None:
    node, _, codec, reader = pair

    def later() -> None:
        time.sleep(0.05)
        _send_tick(node, codec, 7)

    threading.Thread(target=later).start()
    t0, cpu0 = time.monotonic(), time.process_time()
    snap = reader.poll_lockstep(7, 7, 2.0)
    assert snap.complete and snap.truth.counter == 7
    assert time.monotonic() - t0 < 1.5
    assert time.process_time() - cpu0 < 0.04  # blocked in recv, not spinning
    t0 = time.monotonic()
    snap = reader.poll_lockstep(8, 8, 0.1)  # nothing comes
    assert not snap.complete and 0.09 < time.monotonic() - t0 < 1.0


def test_lockstep_returns_at_plant_done(pair) -> None:
    node, _, codec, reader = pair
    node.send(codec.encode_status(99, "done", 1))
    t0 = time.monotonic()
    snap = reader.poll_lockstep(100, 100, 5.0)
    assert time.monotonic() - t0 < 1.0 and snap.plant_status.state == "done" and not snap.complete


def test_command_writer_sends_and_counts(pair, rig) -> None:
    node, runtime, codec, _ = pair
    writer = CommandWriter(runtime, codec, rig)
    writer.write(np.array([0.6]), 513)
    frame = codec.decode(node.recv(1.0))
    assert frame.cmd_V == pytest.approx(0.6) and frame.counter == 513 & 0xFF and writer.sent == 1


def test_command_writer_failure_is_bus_error(rig) -> None:
    class Broken(can.BusABC):
        def __init__(self) -> None:
            super().__init__(channel="broken")

        def send(self, msg, timeout=None) -> None:
            raise can.CanOperationError("Failed to transmit: Network is down", 100)

        def _recv_internal(self, timeout):
            return None, False

    failures = []
    writer = CommandWriter(Broken(), RigCodec(rig), rig, on_failure=failures.append)
    with pytest.raises(BusError, match="DAMPER_CMD_A"):
        writer.write(np.array([0.1]), 0)
    assert writer.send_errors == 1 and len(failures) == 1


def test_health_states_and_virtual_reopen(rig) -> None:
    health = BusHealth("virtual:test-health", rig)
    reader = SensorReader(health.bus, RigCodec(rig), rig, on_error_frame=health.note_error_frame)
    health.attach(reader)
    health.note_error_frame(can.Message(arbitration_id=CAN_ERR_BUSOFF, is_error_frame=True))
    assert health.state == "bus-off" and health.bus_off_events == 1
    old = health.bus
    assert health.try_reopen() and health.ok and reader.bus is health.bus is not old and health.reopens == 1
    health.note_error_frame(can.Message(arbitration_id=CAN_ERR_RESTARTED, is_error_frame=True))
    assert health.check() == "ok" and health.interface_up() is None
    health.bus.shutdown()


def test_open_bus_specs(rig) -> None:
    assert rig_filters(rig) == [{"can_id": 0x100, "can_mask": 0x700, "extended": False}]
    with pytest.raises(ConfigError, match="leave this machine"):
        open_bus("udp_multicast:239.0.0.1", rig)
    if not socketcan_available("vcan0"):
        with pytest.raises(BusError, match="vcan0"):
            open_bus("vcan0", rig)


def test_in_process_bus_drain_matches_python_can_recv(rig) -> None:
    """drain() gives what python-can's recv gives: the same frames, in order, through the same filters.

    (python-can's recv(0) returns None at the first frame its software filter drops, leaving the rest queued
    for the next tick; the reference here is recv with a timeout, which goes on past it.)"""
    channel = f"test-drain-{next(_names)}"
    node = can.Bus(interface="virtual", channel=channel)  # python-can's own bus as the peer
    fast = open_bus(f"virtual:{channel}", rig)
    plain = can.Bus(interface="virtual", channel=channel, can_filters=rig_filters(rig))
    assert isinstance(fast, InProcessBus) and fast.drain() == []
    ids = [0x101, 0x7FF, 0x102, 0x123, 0x250, 0x103]  # 0x7FF and 0x250 are outside the rig's id block
    for k, can_id in enumerate(ids):
        node.send(can.Message(arbitration_id=can_id, data=bytes([k, 2, 3]), is_extended_id=False))
    got = fast.drain()
    want = list(iter(lambda: plain.recv(0.05), None))
    assert [(m.arbitration_id, bytes(m.data)) for m in got] == [(m.arbitration_id, bytes(m.data)) for m in want]
    assert [m.arbitration_id for m in got] == [0x101, 0x102, 0x123, 0x103]
    assert fast.drain() == [] and receiver(plain)() == []  # the recv(0) fallback on an empty queue
    fast.shutdown()
    with pytest.raises(can.CanOperationError):
        fast.drain()
    node.shutdown()
    plain.shutdown()


def test_in_process_bus_send_delivers_independent_copies(rig) -> None:
    channel = f"test-send-{next(_names)}"
    fast = open_bus(f"virtual:{channel}", rig)
    peer = can.Bus(interface="virtual", channel=channel)
    msg = RigCodec(rig).encode_command(0, 0.75, 9)
    fast.send(msg)
    msg.data[0] ^= 0xFF  # the sender reusing its message must not change what was sent
    got = peer.recv(1.0)
    assert got is not None and got.is_rx and got.channel == channel and got.timestamp > 0
    assert RigCodec(rig).decode(got).cmd_V == pytest.approx(0.75)
    assert fast.drain() == []  # receive_own_messages is off
    fast.shutdown()
    peer.shutdown()


def test_reader_turns_a_failed_drain_into_bus_error(pair) -> None:
    _, runtime, _, reader = pair
    failures = []
    reader._on_failure = failures.append
    runtime.shutdown()
    with pytest.raises(BusError, match="receive"):
        reader.poll(0)
    assert len(failures) == 1
