"""Random and corrupted CAN traffic of the rig's nodes, for the tests that compare a fast path with its reference."""

from __future__ import annotations

import can
import numpy as np

from drivers.codec import RigCodec, frame_crc


def mangled_tick(rng: np.random.Generator, codec: RigCodec, tick: int, n_dampers: int = 1) -> list[can.Message]:
    """One tick's traffic: the node frames with random corruption, repeats, gaps, foreign and error frames."""
    frames: list[can.Message] = []
    for i in range(3):
        # mostly in order and in range; repeats, gaps, jumps, values at and beyond the range, status bits
        counter = tick if rng.random() < 0.9 else tick + int(rng.choice([-1, 1, 2, 3, 5, 128]))
        accel = float(rng.normal(0, 3)) if rng.random() < 0.9 else float(rng.choice([
            rng.uniform(-45, 45), 39.2, -39.2, 39.2001, -39.2001, 0.0]))
        status = 0 if rng.random() < 0.95 else int(rng.choice([1, 2, 0xFE]))
        if rng.random() < 0.03:  # a raw value at or just beyond the node range, status clear (no encoder makes it)
            edge = codec.accel_wire()[0x120 + i].range_raw
            raw = int(rng.choice([edge, edge + 1, -edge, -edge - 1, 0x7FFFFF, -0x800000]))
            payload = bytes([*(raw & 0xFFFFFF).to_bytes(3, "little"), counter & 0xFF, status])
            can_id = 0x120 + i
            frames.append(can.Message(arbitration_id=can_id, data=payload + bytes([frame_crc(can_id, payload)]),
                                      is_extended_id=False))
            continue
        frames.append(codec.encode_accel(i, accel, counter, status=status))
    for d in range(len(codec.force_ids)):  # the load cells: the same kinds of fault as the accelerometers
        counter = tick if rng.random() < 0.9 else tick + int(rng.choice([-1, 1, 2, 3, 5, 128]))
        force = float(rng.normal(0, 1e4)) if rng.random() < 0.9 else float(rng.choice([
            rng.uniform(-6e4, 6e4), 5e4, -5e4, 50000.01, -50000.01, 0.0]))
        status = 0 if rng.random() < 0.95 else int(rng.choice([1, 2, 0xFE]))
        frames.append(codec.encode_force(d, force, counter, status=status))
    if rng.random() < 0.9:
        drift, force = codec.encode_truth(tick + int(rng.choice([0, 0, 0, 1])), rng.normal(0, 0.05, 3),
                                          rng.normal(0, 2e4, n_dampers), float(rng.normal(0, 5)))
        frames += [drift, force] if rng.random() < 0.8 else [force, drift]
    if rng.random() < 0.2:
        frames.append(codec.encode_status(tick, int(rng.integers(0, 2))))
    if rng.random() < 0.2:
        frames.append(codec.encode_heartbeat(tick, "ok", 0))
    out = []
    for msg in frames:
        data = bytearray(msg.data)
        kind = rng.random()
        if kind < 0.04:
            data[int(rng.integers(len(data)))] ^= 1 << int(rng.integers(8))  # bit flip: checksum (or truth value)
        elif kind < 0.06:
            data = data[:int(rng.integers(len(data)))]  # short frame: dlc
        elif kind < 0.07:
            data += b"\x00"
        out.append(can.Message(arbitration_id=msg.arbitration_id, data=data, is_extended_id=kind >= 0.99,
                               is_remote_frame=0.98 <= kind < 0.985, timestamp=tick * 1e-3 + kind * 1e-4,
                               dlc=len(data) + 1 if 0.975 <= kind < 0.98 else None))  # a DLC the data disagrees with
        if 0.07 <= kind < 0.08:
            out.append(out[-1])  # the same frame twice: a repeated counter
        if 0.08 <= kind < 0.09:
            out.append(can.Message(arbitration_id=int(rng.choice([0x100, 0x1FF, 0x110, 0x123, 0x120])),
                                   data=bytes(rng.integers(0, 256, int(rng.integers(0, 9)), dtype=np.uint8)),
                                   is_extended_id=False))
        if 0.09 <= kind < 0.095:
            out.append(can.Message(arbitration_id=0x120, is_error_frame=True, data=bytes(8), is_extended_id=False))
    return out
