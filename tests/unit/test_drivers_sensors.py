"""drivers.sensors / commands / health / bus on python-can's in-process virtual bus."""

from __future__ import annotations

import itertools
import threading
import time

import can
import numpy as np
import pytest
from oracle_tick import OracleReader
from traffic import mangled_tick

from core.errors import BusError, ConfigError, FrameError
from drivers.bus import InProcessBus, open_bus, receiver, rig_filters, socketcan_available
from drivers.codec import RigCodec
from drivers.commands import CommandWriter
from drivers.health import CAN_ERR_BUSOFF, CAN_ERR_RESTARTED, BusHealth
from drivers.record_ring import HEAD, RECORD_SIZE, TAIL, RecordRing, frame_record, id_word
from drivers.sensors import NEVER, SensorReader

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
    with pytest.raises(BusError, match="DAMPER_CMD_A"):
        writer.write(np.array([1.0]), 1, 1)
    assert writer.send_errors == 2 and len(failures) == 2 and writer.sent == 0


def test_command_writer_refuses_what_the_codec_refuses(pair, rig) -> None:
    """The compiled encoder refuses a value outside 0..v_max (or NaN) as the codec does: FrameError, nothing sent."""
    node, runtime, codec, _ = pair
    writer = CommandWriter(runtime, codec, rig)
    for bad in (1.3, -0.01, float("nan")):
        with pytest.raises(FrameError, match="DAMPER_CMD_A") as err:
            writer.write(np.array([bad]), 5)
        assert err.value.reason == "range"
        with pytest.raises(FrameError):
            codec.encode_command(0, bad, 5)
    assert writer.sent == 0 and node.recv(0.05) is None


class WithoutSendData(InProcessBus):
    """A bus with python-can's send only (what any other backend offers)."""

    send_data = None  # type: ignore[assignment]


@pytest.mark.parametrize("sender", ["in-process", "python-can"])
@pytest.mark.parametrize(("cmd_V", "counter", "mode"), [(0.6, 7, 0), (0.0, 255, 1), (1.2, 256 + 3, 0), (0.3337, 9, 1)])
def test_command_writer_sends_what_the_codec_encodes(rig, sender, cmd_V, counter, mode) -> None:
    """write() (the compiled encoder, then InProcessBus.send_data or a python-can bus's send of a data frame)
    puts on the bus the frame RigCodec.encode_command builds for the same command."""
    channel = f"test-encoded-{next(_names)}"
    bus = open_bus(f"virtual:{channel}") if sender == "in-process" else WithoutSendData(channel=channel)
    peer = InProcessBus(channel=channel)
    codec = RigCodec(rig)
    writer = CommandWriter(bus, codec, rig)
    assert (getattr(bus, "send_data", None) is not None) == (sender == "in-process")
    want = codec.encode_command(0, cmd_V, counter, mode)
    writer.write(np.array([cmd_V]), counter, mode)
    got = peer.recv(1.0)
    assert got is not None and (got.arbitration_id, bytes(got.data), got.is_extended_id) == \
        (want.arbitration_id, bytes(want.data), False)
    assert codec.decode(got).cmd_V == pytest.approx(cmd_V, abs=1e-3) and writer.sent == 1
    bus.shutdown()
    peer.shutdown()


def test_health_states_and_virtual_reopen(rig) -> None:
    health = BusHealth("virtual:test-health", rig)
    reader = SensorReader(health.bus, RigCodec(rig), rig, on_error_frame=health.note_error_frame)
    health.attach(reader)
    peer = InProcessBus(channel="test-health")
    peer.send(can.Message(arbitration_id=CAN_ERR_BUSOFF, is_error_frame=True))  # through the reader's read
    reader.read(0)
    assert health.state == "bus-off" and health.bus_off_events == 1 and reader.rejected["error_frame"] == 1
    peer.shutdown()
    old = health.bus
    assert health.try_reopen() and health.ok and reader.bus is health.bus is not old and health.reopens == 1
    health.note_error_frame(CAN_ERR_RESTARTED)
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
    """drain() gives what python-can's recv (BusABC.recv over the bus's _recv_internal) gives: the same frames,
    in order, through the same filters."""
    channel = f"test-drain-{next(_names)}"
    node = InProcessBus(channel=channel)
    fast = open_bus(f"virtual:{channel}", rig)
    plain = InProcessBus(channel=channel, can_filters=rig_filters(rig))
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
    peer = InProcessBus(channel=channel)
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


# -- the compiled read against the oracle reader (RigCodec.decode per frame, its own rules) -------------------


def _same_as_oracle(fast: SensorReader, snap, ref: OracleReader, tick: int) -> None:
    assert fast.stats() | {"rx_dropped": 0} == ref.stats() | {"rx_dropped": fast.ring.dropped}
    assert snap.tick == tick
    assert snap.accel_mps2.tolist() == ref.accel and snap.accel_mps2.dtype == np.float64
    assert snap.age_ticks.tolist() == [min(tick - t, NEVER) for t in ref.last_tick]
    assert snap.fresh.tolist() == ref.fresh and snap.counters.tolist() == ref.counter
    truth = snap.truth
    assert (truth is None) == (ref.truth is None)
    if truth is not None:
        counter, drift, force, ground, ts = ref.truth
        assert (truth.counter, truth.ground_accel_mps2, truth.timestamp) == (counter, ground, ts)
        assert truth.drift_m.tolist() == drift and truth.force_N.tolist() == force
    assert snap.plant_status == fast.plant_status == ref.plant_status and fast.heartbeat == ref.heartbeat
    t = fast.tables  # the load cells' state
    assert (t.force.tolist(), t.force_last_tick.tolist(), t.force_counter.tolist(), t.force_lost.tolist()) == \
        (ref.force, ref.force_tick, ref.force_counter, ref.force_lost)


@pytest.mark.parametrize("seed", [20240611, 7, 99])
def test_compiled_read_matches_the_oracle_on_random_and_corrupted_frames(rig, seed) -> None:
    """Same frames into poll (the compiled read) and into a reader that decodes every frame with codec.decode and
    its own counter rule and truth merge: the same accepted values, the same rejections by reason, lost frames,
    ages, counters, truth, status, heartbeat and error frames, every tick."""
    codec = RigCodec(rig)
    channel = f"test-inline-{next(_names)}"
    node, fast_bus, ref_bus = (open_bus(f"virtual:{channel}") for _ in range(3))  # no filters: everything arrives
    classes: list[int] = []
    fast = SensorReader(fast_bus, codec, rig, on_error_frame=classes.append)
    ref = OracleReader(ref_bus, codec, rig)
    rng = np.random.default_rng(seed)
    for tick in range(1500):
        for msg in mangled_tick(rng, codec, tick):
            node.send(msg)
        snap = fast.poll(tick)
        ref.read(tick)
        _same_as_oracle(fast, snap, ref, tick)
    assert classes == ref.error_classes != []
    # every reason occurred, and most frames were good ones
    assert all(n > 0 for r, n in fast.rejected.items()), fast.rejected
    assert fast.rejected_total < 0.25 * fast.frames and sum(fast.lost_frames) > 0, (fast.rejected, fast.frames)
    for bus in (node, fast_bus, ref_bus):
        bus.shutdown()


def test_lockstep_read_matches_the_oracle(rig) -> None:
    """read_lockstep (waits, then the same compiled read) on corrupted traffic: the oracle's state after each
    tick's frames, and complete exactly when every floor's frame of the tick's counter was accepted."""
    codec = RigCodec(rig)
    channel = f"test-lockstep-{next(_names)}"
    node, fast_bus, ref_bus = (open_bus(f"virtual:{channel}") for _ in range(3))
    fast = SensorReader(fast_bus, codec, rig)
    ref = OracleReader(ref_bus, codec, rig)
    rng = np.random.default_rng(3)
    completes = 0
    for tick in range(300):
        for msg in mangled_tick(rng, codec, tick):
            node.send(msg)
        complete = fast.read_lockstep(tick, tick, 0.0)
        ref.read(tick)
        want = [ref.fresh[i] and ref.counter[i] == tick & 0xFF for i in range(rig.n_floors)]
        assert complete == all(want) and fast.tables.fresh.tolist() == want
        completes += complete
        ref.fresh = want
        _same_as_oracle(fast, fast.snapshot(tick), ref, tick)
    assert 0 < completes < 300
    for bus in (node, fast_bus, ref_bus):
        bus.shutdown()


def test_snapshot_arrays_are_copies_built_once(pair) -> None:
    node, _, codec, reader = pair
    _send_tick(node, codec, 0)
    snap = reader.poll(0)
    accel, age, fresh, counters, truth = snap.accel_mps2, snap.age_ticks, snap.fresh, snap.counters, snap.truth
    assert snap.age_ticks is age and snap.fresh is fresh and snap.counters is counters and snap.truth is truth
    assert age.dtype == np.int64 and fresh.dtype == bool and counters.dtype == np.int64
    _send_tick(node, codec, 1, accel=(1.0, 2.0, 3.0))
    assert reader.poll(1).complete
    later = reader.poll(5)
    assert np.allclose(accel, [0.1, 0.2, 0.3]) and list(age) == [0, 0, 0] and list(counters) == [0, 0, 0]
    assert truth.counter == 0 and later.truth.counter == 1 and later.truth.drift_m is not truth.drift_m
    assert list(later.age_ticks) == [4, 4, 4] and later.oldest_age_ticks == 4 and not later.complete
    assert reader.poll(6).truth is reader.truth is reader.poll(7).truth  # one frame per merged truth


def test_a_records_bus_receives_what_a_plain_one_does_with_the_records_of_those_frames(rig) -> None:
    """keep_records (the reader's bus): from an InProcessBus sender (records packed at send, filters applied
    there, send and send_data: no Message, built from the record when asked for) and from a python-can
    VirtualBus sender (Queue.put: its Message kept), the ring holds the frames a plain InProcessBus with the same
    filters drains, every attribute equal, and their RECORDs, in order; recv() and drain() take from the same
    ring."""
    channel = f"test-records-{next(_names)}"
    filters = rig_filters(rig)
    records_bus = InProcessBus(channel=channel, can_filters=filters)
    records_bus.send(RigCodec(rig).encode_command(0, 0.1, 0))  # nobody else yet: not queued anywhere
    early = InProcessBus(channel=channel)
    plain = InProcessBus(channel=channel, can_filters=filters)
    sender, pc_sender = InProcessBus(channel=channel), InProcessBus(channel=channel, preserve_timestamps=True)
    early.send(RigCodec(rig).encode_accel(0, 0.5, 1))  # queued before keep_records: converted and filtered then
    ring = records_bus.keep_records()
    assert records_bus.keep_records() is ring and len(ring) == 1
    codec = RigCodec(rig)
    rng = np.random.default_rng(7)
    attrs = ("arbitration_id", "is_extended_id", "is_remote_frame", "is_error_frame", "dlc", "data", "timestamp",
             "channel", "is_rx", "is_fd", "bitrate_switch", "error_state_indicator")
    got_plain: list[can.Message] = []
    got_records: list[can.Message] = []
    blob = b""
    for tick in range(200):
        for msg in mangled_tick(rng, codec, tick):
            if rng.random() < 0.3:
                pc_sender.send(msg)
            elif rng.random() < 0.3 and not msg.is_extended_id and not msg.is_remote_frame \
                    and not msg.is_error_frame:
                sender.send_data(msg.arbitration_id, msg.data)  # a classic data frame without its Message
            else:
                sender.send(msg)
        if rng.random() < 0.3:
            sender.send(can.Message(arbitration_id=0x7FF, data=b"\x01", is_extended_id=False))  # not the rig's
        got_plain += plain.drain()
        tail, head = int(ring.ctr[TAIL]), int(ring.ctr[HEAD])
        blob += b"".join(bytes(ring.buffer[(k & ring.mask) * RECORD_SIZE:][:RECORD_SIZE]) for k in range(tail, head))
        got_records += records_bus.drain() if tick % 2 else ring.take()
        if rng.random() < 0.1:
            sender.send(codec.encode_accel(1, 0.2, tick))
            one = records_bus.recv(1.0)  # one frame off the ring
            assert one is not None and len(ring) == 0 and records_bus.drain() == []
            assert plain.recv(1.0).arbitration_id == one.arbitration_id
    assert len(got_records) == len(got_plain) > 600
    assert got_records[0].arbitration_id == codec.accel_ids[0]  # `early`'s frame, queued before keep_records
    assert [[getattr(m, a) for a in attrs] for m in got_records] == [[getattr(m, a) for a in attrs] for m in got_plain]
    assert blob == b"".join(frame_record(m) for m in got_records)
    assert ring.dropped == 0 and int(ring.ctr[HEAD]) > ring.capacity // 8
    assert all(not m.is_extended_id and m.arbitration_id & rig.id_mask == rig.id_base & rig.id_mask
               for m in got_records)
    for bus in (records_bus, early, plain, sender, pc_sender):
        bus.shutdown()


def test_frames_built_from_records_equal_what_a_plain_receiver_gets() -> None:
    """A records receiver's Messages built from records (flags, remote, own frames with is_rx False) and kept
    whole where a record cannot hold them (FD data beyond 8 bytes) equal a plain receiver's, every attribute."""
    channel = f"test-rebuilt-{next(_names)}"
    own = InProcessBus(channel=channel, receive_own_messages=True)
    ring = own.keep_records()
    plain = InProcessBus(channel=channel)
    msgs = [can.Message(arbitration_id=0x123, data=b"\x01\x02\x03", is_extended_id=False),
            can.Message(arbitration_id=0x1ABCDE, data=bytes(12), is_extended_id=True, is_fd=True, bitrate_switch=True),
            can.Message(arbitration_id=0x124, data=b"\x05", is_fd=True, bitrate_switch=True, error_state_indicator=True,
                        is_extended_id=False),
            can.Message(arbitration_id=0x125, is_remote_frame=True, dlc=4, is_extended_id=False),
            can.Message(arbitration_id=0x040, is_error_frame=True, data=bytes(8), is_extended_id=False)]
    for m in msgs:
        own.send(m)
    attrs = ("arbitration_id", "is_extended_id", "is_remote_frame", "is_error_frame", "dlc", "data", "timestamp",
             "channel", "is_fd", "bitrate_switch", "error_state_indicator")
    got, want = ring.take(), plain.drain()
    assert [[getattr(m, a) for a in attrs] for m in got] == [[getattr(m, a) for a in attrs] for m in want]
    assert len(got) == len(msgs) and [m.is_rx for m in got] == [False] * 5 and [m.is_rx for m in want] == [True] * 5
    assert got[1].data == bytes(12) and got[3].data == bytearray() and got[3].dlc == 4
    own.shutdown()
    plain.shutdown()


def test_a_full_record_ring_drops_new_frames_and_counts_them(rig) -> None:
    """A reader that stops reading loses the newest frames, counted (a full SocketCAN socket does the same),
    never the ones already waiting, and wraps around cleanly once read again."""
    ring = RecordRing(8)
    msgs = [RigCodec(rig).encode_accel(0, 0.01 * k, k) for k in range(12)]
    assert [ring.push(m) for m in msgs] == [True] * 8 + [False] * 4
    assert len(ring) == 8 and ring.dropped == 4 and ring.take() == msgs[:8]
    for m in msgs[8:]:
        ring.push(m)
    assert ring.frame(8) is msgs[8] and ring.pop() is msgs[8] and ring.take() == msgs[9:]
    assert bytes(ring.buffer[:RECORD_SIZE * 4]) == b"".join(frame_record(m) for m in msgs[8:])
    with pytest.raises(ValueError, match="power of two"):
        RecordRing(6)


def test_in_process_bus_send_delivers_what_was_sent(rig) -> None:
    """send() gives each receiver a frame of its own with every attribute of the one sent (channel and is_rx
    its own), as a copy; a receiver blocked in recv() is woken by it."""
    channel = f"test-send-fields-{next(_names)}"
    fast, peer = InProcessBus(channel=channel), InProcessBus(channel=channel)
    msgs = [RigCodec(rig).encode_command(0, 0.5, 3),
            can.Message(arbitration_id=0x1ABCDE, data=b"\x01\x02", is_extended_id=True, is_fd=False),
            can.Message(arbitration_id=0x123, is_remote_frame=True, dlc=4, is_extended_id=False),
            can.Message(arbitration_id=0x040, is_error_frame=True, data=bytes(8), bitrate_switch=True,
                        error_state_indicator=True)]
    attrs = ("arbitration_id", "is_extended_id", "is_remote_frame", "is_error_frame", "dlc", "data", "is_fd",
             "bitrate_switch", "error_state_indicator")
    for msg in msgs:
        fast.send(msg)
        got = peer.recv(1.0)
        assert [getattr(got, a) for a in attrs] == [getattr(msg, a) for a in attrs]
        assert got.data is not msg.data and got.timestamp > 0 and got.is_rx and got.channel == channel
    waiter: list[can.Message | None] = []
    thread = threading.Thread(target=lambda: waiter.append(peer.recv(5.0)))  # a blocked recv is woken
    thread.start()
    time.sleep(0.05)
    fast.send(msgs[0])
    thread.join(5.0)
    assert waiter and waiter[0] is not None and waiter[0].arbitration_id == msgs[0].arbitration_id
    assert peer.recv(0.0) is None and peer.recv(0.02) is None  # nothing left: a timeout, no frame
    for bus in (fast, peer):
        bus.shutdown()
    with pytest.raises(can.CanOperationError):
        peer.recv(0.0)


def test_in_process_bus_drain_filters_like_python_can(rig) -> None:
    """drain()'s compiled filters keep exactly the frames BusABC._matches_filters keeps, for one filter, several
    (with and without 'extended'), after set_filters() and with none."""
    channel = f"test-drain-filters-{next(_names)}"
    node = InProcessBus(channel=channel)
    fast = open_bus(f"virtual:{channel}", rig)
    rng = np.random.default_rng(3)
    msgs = [can.Message(arbitration_id=int(rng.integers(0, 0x800)) if ext < 0.8 else int(rng.integers(0, 1 << 29)),
                        data=b"\x00", is_extended_id=bool(ext >= 0.8)) for ext in rng.random(400)]
    for filters in (rig_filters(rig), [{"can_id": 0x120, "can_mask": 0x7F0}, {"can_id": 0x110, "can_mask": 0x7FE,
                                                                               "extended": False},
                                       {"can_id": 0x100, "can_mask": 0x100, "extended": True}],
                    [{"can_id": 0x003, "can_mask": 0x00F}], None):
        fast.set_filters(filters)
        for msg in msgs:
            node.send(msg)
        got = fast.drain()
        want = [m for m in msgs if fast._matches_filters(m)]
        assert [(m.arbitration_id, m.is_extended_id) for m in got] == [(m.arbitration_id, m.is_extended_id)
                                                                         for m in want]
        assert 0 < len(got) <= len(msgs) and (filters is not None or len(got) == len(msgs))
    node.shutdown()
    fast.shutdown()


def test_socket_frames_are_read_as_records_like_the_in_process_ones(rig) -> None:
    """The SocketCAN receive (struct can_frame read off the raw socket into the reader's own ring, no
    can.Message) leaves the reader in the state the in-process bus's records leave it in, on corrupted traffic.
    A SEQPACKET socket pair stands in for the raw CAN socket (one frame a datagram; the host has no CAN)."""
    import socket as socket_module
    import struct

    from drivers.sensors import CAN_FRAME

    codec = RigCodec(rig)
    channel = f"test-socket-{next(_names)}"
    node, runtime = InProcessBus(channel=channel), open_bus(f"virtual:{channel}", rig)
    via_bus = SensorReader(runtime, codec, rig)
    via_socket = SensorReader(WithoutSendData(channel=f"{channel}-unused"), codec, rig)
    tx, rx = socket_module.socketpair(socket_module.AF_UNIX, socket_module.SOCK_SEQPACKET)
    via_socket._sock = rx
    rng = np.random.default_rng(11)
    try:
        for tick in range(300):
            frames = mangled_tick(rng, codec, tick)
            for msg in frames:
                node.send(msg)
                if msg.is_extended_id or not id_in_block(rig, msg.arbitration_id):
                    continue  # what the bus's kernel filter keeps out
                can_id = id_word(msg.arbitration_id, msg.is_extended_id, msg.is_remote_frame, msg.is_error_frame)
                tx.send(CAN_FRAME.pack(can_id, msg.dlc, bytes(msg.data).ljust(8, b"\0")))
            via_bus.read(tick)
            via_socket.read(tick)
            a, b = via_bus.snapshot(tick), via_socket.snapshot(tick)
            assert via_bus.stats() == via_socket.stats() and np.array_equal(a.accel_mps2, b.accel_mps2)
            assert (a.age_ticks_by_floor, a.fresh_by_floor, a.counter_by_floor) == \
                (b.age_ticks_by_floor, b.fresh_by_floor, b.counter_by_floor)
            ta, tb = a.decoded_truth, b.decoded_truth  # (the receive timestamps differ: when each was read)
            assert (ta is None) == (tb is None)
            if ta is not None:
                assert (ta.counter, ta.drift_m, ta.force_N, ta.ground_accel_mps2) == \
                    (tb.counter, tb.drift_m, tb.force_N, tb.ground_accel_mps2)
        assert via_bus.rejected_total > 0 and via_bus.frames > 900
        assert struct.calcsize("=IB3x8s") == 16
    finally:
        tx.close()
        runtime.shutdown()
        node.shutdown()


def id_in_block(rig, can_id: int) -> bool:
    return can_id & rig.id_mask == rig.id_base & rig.id_mask


def test_can_message_takes_its_documented_parameters_in_order() -> None:
    """InProcessBus builds each receiver's Message by position; fails loudly if python-can reorders them."""
    import inspect

    from drivers.bus import MESSAGE_PARAMETERS

    assert tuple(inspect.signature(can.Message).parameters)[:len(MESSAGE_PARAMETERS)] == MESSAGE_PARAMETERS
