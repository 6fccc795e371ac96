"""drivers.codec: every frame checked against cantools decoding independently; rejections by reason."""

from __future__ import annotations

import can
import cantools
import numpy as np
import pytest

from core.errors import FrameError
from drivers.codec import (
    FAULT_BUS,
    FAULT_STALE_SENSOR,
    STATUS_SATURATED,
    AccelFrame,
    CommandFrame,
    HeartbeatFrame,
    PlantStatusFrame,
    RigCodec,
    crc8_j1850,
    frame_crc,
)
from drivers.rig_config import CONFIG_DIR

DBC = CONFIG_DIR / "quakeloop.dbc"


@pytest.fixture(scope="module")
def db() -> cantools.database.can.Database:
    return cantools.database.load_file(str(DBC))


@pytest.fixture(scope="module")
def codec(rig_mimo) -> RigCodec:
    return RigCodec(rig_mimo)


def _reason(codec: RigCodec, msg: can.Message) -> str:
    with pytest.raises(FrameError) as info:
        codec.decode(msg)
    return info.value.reason  # type: ignore[attr-defined]


def test_crc_is_crc8_sae_j1850() -> None:
    assert crc8_j1850(b"123456789") == 0x4B
    assert frame_crc(0x120, b"\x01\x02") == crc8_j1850(bytes([0x20, 0x01, 0x01, 0x02]))


@pytest.mark.parametrize("accel", [0.0, 1e-4, -3.14159, 9.80665, -39.2, 25.0])
def test_accel_against_cantools(codec: RigCodec, db, accel: float) -> None:
    for floor in range(3):
        msg = codec.encode_accel(floor, accel, 300 + floor, status=0)
        ref = db.decode_message(msg.arbitration_id, msg.data)
        assert db.get_message_by_frame_id(msg.arbitration_id).name == f"ACCEL_F{floor + 1}"
        assert ref["accel_mps2"] == pytest.approx(accel, abs=0.5e-4)
        assert ref["counter"] == (300 + floor) & 0xFF and ref["status"] == 0
        assert ref["crc"] == frame_crc(msg.arbitration_id, bytes(msg.data[:-1]))
        frame = codec.decode(msg)
        assert isinstance(frame, AccelFrame) and frame.floor_index == floor
        assert frame.accel_mps2 == pytest.approx(ref["accel_mps2"], abs=1e-12)


def test_command_heartbeat_status_against_cantools(codec: RigCodec, db) -> None:
    for damper, volts in ((0, 0.0), (0, 1.2), (1, 0.7321)):
        msg = codec.encode_command(damper, volts, 1000, mode=1)
        ref = db.decode_message(msg.arbitration_id, msg.data, decode_choices=False)
        assert ref["cmd_V"] == pytest.approx(volts, abs=0.5e-4) and ref["counter"] == 1000 & 0xFF
        assert ref["mode"] == 1
        frame = codec.decode(msg)
        assert isinstance(frame, CommandFrame) and frame.damper_index == damper
        assert frame.cmd_V == pytest.approx(ref["cmd_V"])
    msg = codec.encode_heartbeat(4_000_000_123, "safe", FAULT_STALE_SENSOR | FAULT_BUS)
    ref = db.decode_message(msg.arbitration_id, msg.data)
    assert ref["tick"] == 4_000_000_123 and ref["state"] == "safe"
    assert ref["fault_stale_sensor"] == 1 and ref["fault_bus"] == 1 and ref["fault_overrun_streak"] == 0
    assert codec.decode(msg) == HeartbeatFrame(4_000_000_123, "safe", 3, msg.timestamp)
    msg = codec.encode_status(1234, "done", 1)
    ref = db.decode_message(msg.arbitration_id, msg.data)
    assert ref["state"] == "done" and ref["tick"] == 1234
    assert codec.decode(msg) == PlantStatusFrame(1234, "done", 1, msg.timestamp)


def test_truth_against_cantools(codec: RigCodec, db) -> None:
    drift = [0.0499995, -0.0123456, 1e-6]
    force = [14999.9, -20000.0]
    drift_msg, force_msg = codec.encode_truth(77, drift, force, -2.5)
    ref = db.decode_message(drift_msg.arbitration_id, drift_msg.data)
    assert [ref[f"drift_s{s}_m"] for s in (1, 2, 3)] == pytest.approx(drift, abs=0.5e-6)
    ref = db.decode_message(force_msg.arbitration_id, force_msg.data)
    assert [ref["force_A_N"], ref["force_B_N"]] == pytest.approx(force, abs=0.05)
    assert ref["ground_accel_mps2"] == pytest.approx(-2.5) and ref["counter"] == 77
    d, f = codec.decode(drift_msg), codec.decode(force_msg)
    assert np.allclose(d.drift_m, drift, atol=0.5e-6) and d.counter == 77
    assert np.allclose(f.force_N, force, atol=0.05) and f.ground_accel_mps2 == pytest.approx(-2.5)
    assert np.allclose(d.disp_m, np.cumsum(d.drift_m))


def test_truth_saturates_instead_of_wrapping(codec: RigCodec) -> None:
    drift_msg, _ = codec.encode_truth(0, [1.0, -1.0, np.nan], [0.0, 0.0], 0.0)
    d = codec.decode(drift_msg).drift_m
    assert d[0] == pytest.approx(0.131071) and d[1] == pytest.approx(-0.131072) and d[2] == 0.0


def test_rejections_by_reason(codec: RigCodec) -> None:
    good = codec.encode_accel(0, 1.0, 5)
    assert _reason(codec, can.Message(arbitration_id=0x1FF, data=good.data, is_extended_id=False)) == "unknown_id"
    assert _reason(codec, can.Message(arbitration_id=0x120, data=good.data, is_extended_id=True)) == "unknown_id"
    assert _reason(codec, can.Message(arbitration_id=0x120, data=bytes(good.data[:5]), is_extended_id=False)) == "dlc"
    bad = bytearray(good.data)
    bad[0] ^= 0x01
    assert _reason(codec, can.Message(arbitration_id=0x120, data=bad, is_extended_id=False)) == "checksum"
    # the right payload on another floor's id fails too: the crc covers the id
    assert _reason(codec, can.Message(arbitration_id=0x121, data=good.data, is_extended_id=False)) == "checksum"
    sat = codec.encode_accel(0, 100.0, 5)
    assert sat.data[4] & STATUS_SATURATED
    assert _reason(codec, sat) == "range"
    assert _reason(codec, can.Message(arbitration_id=0x20000004, is_error_frame=True, data=bytes(8))) == "error_frame"
    with pytest.raises(FrameError, match="clamp"):
        codec.encode_command(0, 1.3, 0)
    with pytest.raises(FrameError):
        codec.encode_command(0, float("nan"), 0)
    with pytest.raises(FrameError):
        codec.encode_accel(0, float("nan"), 0)


def test_quantize_matches_the_wire(codec: RigCodec) -> None:
    for a in (0.123456, -0.98765):
        assert codec.decode(codec.encode_accel(2, a, 0)).accel_mps2 == codec.quantize_accel(2, a)
    assert codec.decode(codec.encode_command(0, 0.33333, 0)).cmd_V == codec.quantize_command(0, 0.33333)


def _reference_command(codec: RigCodec, damper: int, cmd_V: float, counter: int, mode: int) -> can.Message:
    """encode_command as the generic layout code writes it (fields by name, frame_crc, keyword Message)."""
    lay = codec._layouts[codec.command_ids[damper]]
    f = lay.fields
    raw = round(cmd_V / f["cmd_V"].scale)
    value = (raw << f["cmd_V"].start) | ((counter & 0xFF) << f["counter"].start) | ((mode & 0xFF) << f["mode"].start)
    payload = value.to_bytes(lay.length - 1, "little")
    return can.Message(arbitration_id=lay.frame_id, data=payload + bytes((frame_crc(lay.frame_id, payload),)),
                       is_extended_id=False, is_fd=codec.rig.fd, bitrate_switch=codec.rig.brs)


def test_encode_command_matches_the_generic_encoder(codec: RigCodec, db) -> None:
    """The inline encoder (layout as a tuple of numbers, crc inline, Message built positionally) gives the frame
    the generic field-by-name encoder gives, on random voltages, counters and modes, and cantools agrees."""
    rng = np.random.default_rng(7)
    attrs = ("timestamp", "arbitration_id", "is_extended_id", "is_remote_frame", "is_error_frame", "channel", "dlc",
             "is_fd", "is_rx", "bitrate_switch", "error_state_indicator")
    for _ in range(2000):
        damper = int(rng.integers(2))
        volts = float(rng.choice([rng.uniform(0, 1.2), 0.0, 1.2, 0.00005, 1.19995]))
        counter, mode = int(rng.integers(0, 1 << 20)), int(rng.integers(0, 2))
        msg, ref = codec.encode_command(damper, volts, counter, mode), _reference_command(codec, damper, volts,
                                                                                           counter, mode)
        assert isinstance(msg.data, bytearray) and msg.data == ref.data
        assert [getattr(msg, a) for a in attrs] == [getattr(ref, a) for a in attrs]
        decoded = db.decode_message(msg.arbitration_id, msg.data, decode_choices=False)
        assert decoded["counter"] == counter & 0xFF and decoded["mode"] == mode
        assert codec.decode(msg).cmd_V == codec.quantize_command(damper, volts)


def test_accel_wire_is_the_decoders_layout(codec: RigCodec) -> None:
    """The numbers SensorReader's inline path (drivers.frame_kernel.SensorTables) decodes with are the codec's
    own; truth frames without a crc are described too."""
    wire = codec.accel_wire()
    assert sorted(wire) == sorted(codec.accel_ids)
    for can_id, w in wire.items():
        spec = codec._accel[w.floor_index]
        assert spec.can_id == can_id and w.length == spec.length and w.range_raw == spec.range_raw
        assert (w.value_start, w.value_mask, w.value_sign_bit, w.scale) == (spec.value.start, spec.value.mask,
                                                                             spec.value.sign_bit, spec.value.scale)
        assert w.crc_seed ^ 0xFF == frame_crc(can_id, b"")
    truth = codec.truth_wire()
    assert sorted(truth) == [codec.rig.truth_drift_id, codec.rig.truth_force_id]
    assert [len(w.fields) for w in truth.values()] == [3, 2] and truth[codec.rig.truth_force_id].ground is not None
