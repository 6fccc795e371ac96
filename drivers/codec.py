"""Encoding and decoding the rig's CAN frames (``configs/quakeloop.dbc``) on the 1 kHz hot path.

The DBC is the definition: at construction ``RigCodec`` reads each message's signal layout (start
bit, length, sign, factor) from cantools and precomputes shifts, masks and scales, so a call is a
few integer operations (measured against cantools on the same frames in ``bench/bench_codec.py``: 1.2-1.6x
faster to decode, with the crc checked, and 3.2-3.8x to encode). Tests check every frame against
``cantools`` decoding independently.

Checksum (the ``crc`` byte, the last byte of a frame): CRC-8/SAE-J1850 (poly 0x1D, init 0xFF,
xorout 0xFF, not reflected; check value 0x4B) over the *data id* -- the 11-bit CAN id as two bytes,
low byte first -- followed by every payload byte before the crc. Including the id means a frame
copied onto the wrong id fails its check, not only a corrupted payload (AUTOSAR E2E's data-id idea).

Counters are 8 bit rolling (tick mod 256); callers may pass the full tick, it is masked here.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any, NamedTuple

import can
import numpy as np

from core.errors import FrameError
from drivers.bus import data_frame
from drivers.dbc import load_dbc
from drivers.rig_config import HEARTBEAT_MSG, STATUS_MSG, TRUTH_DRIFT_MSG, TRUTH_FORCE_MSG, RigConfig

if TYPE_CHECKING:
    from cantools.database.can import Message as DbcMessage

#: FrameError.reason values raised by decode (the reader adds "counter")
REASONS = ("unknown_id", "dlc", "checksum", "range", "error_frame", "counter")

#: accelerometer status bits
STATUS_SATURATED = 0x01
STATUS_SENSOR_FAULT = 0x02

#: command mode
MODE_NORMAL = 0
MODE_SAFE = 1

#: heartbeat states (runtime) and plant states (simulation), wire value = index
HEARTBEAT_STATES = ("init", "ok", "safe", "stopped")
PLANT_STATES = ("waiting", "running", "done", "aborted")
PLANT_FLAG_LOCKSTEP = 0x01
PLANT_FLAG_CMD_TIMEOUT = 0x02

#: heartbeat fault bits: the same values as runtime.guard's F_* bits
FAULT_STALE_SENSOR = 0x01
FAULT_BUS = 0x02
FAULT_OVERRUN_STREAK = 0x04
FAULT_NAN_COMMAND = 0x08
FAULT_CONTROLLER = 0x10


def _crc8_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1D) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return tuple(table)


_CRC_TABLE = _crc8_table()
CRC8_TABLE = _CRC_TABLE  # public: the inline paths of drivers.sensors
#: the CRC register after running the table over a whole valid frame, its crc byte included: the crc byte is
#: register ^ 0xFF, so one more step always lands on table[0xFF] (the table is a bijection). Checking that
#: needs no slice of the payload and no separate look at the last byte (SensorReader's fast path).
CRC_RESIDUE = _CRC_TABLE[0xFF]


def crc8_j1850(data: bytes | bytearray, crc: int = 0xFF) -> int:
    """CRC-8/SAE-J1850 of data (init 0xFF, xorout 0xFF); crc8_j1850(b'123456789') == 0x4B."""
    table = _CRC_TABLE
    for b in data:
        crc = table[crc ^ b]
    return crc ^ 0xFF


def crc_seed(can_id: int) -> int:
    """The CRC register after the data id (the two id bytes): where a frame's payload starts (precomputed)."""
    table = _CRC_TABLE
    return table[table[0xFF ^ (can_id & 0xFF)] ^ ((can_id >> 8) & 0x07)]


def frame_crc(can_id: int, payload: bytes | bytearray) -> int:
    """The crc byte of a frame: CRC-8/SAE-J1850 over (id low, id high) + payload without the crc."""
    return crc8_j1850(payload, crc_seed(can_id))


def rejected(reason: str, text: str) -> FrameError:
    """A FrameError carrying a machine-readable ``.reason`` (one of REASONS) for the counters."""
    exc = FrameError(text)
    exc.reason = reason
    return exc


class AccelFrame(NamedTuple):
    floor_index: int        # 0-based
    accel_mps2: float       # absolute floor acceleration
    counter: int
    status: int
    timestamp: float


class ForceFrame(NamedTuple):
    """One damper load cell's sample (DAMPER_FORCE_<X>)."""

    damper_index: int       # 0-based, in the rig's damper order
    force_N: float
    counter: int
    status: int
    timestamp: float


class CommandFrame(NamedTuple):
    damper_index: int
    cmd_V: float
    counter: int
    mode: int
    timestamp: float


class HeartbeatFrame(NamedTuple):
    tick: int
    state: str              # one of HEARTBEAT_STATES
    faults: int             # FAULT_* bits
    timestamp: float


class PlantStatusFrame(NamedTuple):
    tick: int
    state: str              # one of PLANT_STATES
    flags: int
    timestamp: float


class TruthFrame(NamedTuple):
    """Simulation-only plant truth. A decoded frame carries one part (drift or force+ground);
    the SensorReader merges both parts of one counter into a complete TruthFrame."""

    counter: int
    drift_m: np.ndarray | None          # (n_floors,) inter-story drift, story s = floor s - floor s-1
    force_N: np.ndarray | None          # (n_dampers,) damper force on the floor above its story
    ground_accel_mps2: float | None
    timestamp: float

    @property
    def disp_m(self) -> np.ndarray | None:
        """Floor displacements relative to the ground (cumulative drift)."""
        return None if self.drift_m is None else np.cumsum(self.drift_m)

    @property
    def complete(self) -> bool:
        return self.drift_m is not None and self.force_N is not None


Frame = AccelFrame | ForceFrame | CommandFrame | HeartbeatFrame | PlantStatusFrame | TruthFrame


class _Field(NamedTuple):
    start: int
    mask: int
    sign_bit: int           # 0 for unsigned
    scale: float
    lo_raw: int             # representable raw range (for saturation)
    hi_raw: int


class _Layout:
    """Bit layout of one DBC message (little-endian signals), precomputed for pack/unpack by name."""

    def __init__(self, message: DbcMessage) -> None:
        self.name = message.name
        self.frame_id = message.frame_id
        self.length = message.length
        self.has_crc = any(s.name == "crc" for s in message.signals)
        self.fields: dict[str, _Field] = {}
        for s in message.signals:
            if s.byte_order != "little_endian" or s.offset != 0:
                raise ValueError(f"{message.name}.{s.name}: the fast codec handles little-endian, offset-0 signals")
            lo, hi = (-(1 << (s.length - 1)), (1 << (s.length - 1)) - 1) if s.is_signed else (0, (1 << s.length) - 1)
            self.fields[s.name] = _Field(s.start, (1 << s.length) - 1, (1 << (s.length - 1)) if s.is_signed else 0,
                                         float(s.scale), lo, hi)
        if self.has_crc and self.fields["crc"].start != 8 * (self.length - 1):
            raise ValueError(f"{message.name}: the crc must be the last byte")

    def field(self, name: str) -> _Field:
        return self.fields[name]


def _get(value: int, f: _Field) -> int:
    raw = (value >> f.start) & f.mask
    if f.sign_bit and raw & f.sign_bit:
        raw -= f.mask + 1
    return raw


def _put(raw: int, f: _Field) -> int:
    return (raw & f.mask) << f.start


def _saturate(x: float, f: _Field) -> int:
    """Physical value -> raw, clipped to what the field can represent (simulation truth only)."""
    if x != x:  # NaN
        return 0
    raw = round(x / f.scale)
    return f.lo_raw if raw < f.lo_raw else f.hi_raw if raw > f.hi_raw else raw


class _Accel(NamedTuple):
    floor_index: int
    can_id: int
    length: int
    value: _Field
    counter: _Field
    status: _Field
    inv_scale: float
    range_mps2: float
    range_raw: int


class _Force(NamedTuple):
    damper_index: int              # damper index
    name: str
    can_id: int
    length: int
    value: _Field
    counter: _Field
    status: _Field
    inv_scale: float
    range_N: float
    range_raw: int


class _Command(NamedTuple):
    damper_index: int
    can_id: int
    length: int
    value: _Field
    counter: _Field
    mode: _Field
    inv_scale: float
    v_max_V: float
    v_max_raw: int


class AccelWire(NamedTuple):
    """One floor's accelerometer frame as plain numbers, for a validate-and-decode without calls
    (``SensorReader.poll``); the frame is good when every check of ``RigCodec.decode`` would pass."""

    floor_index: int
    length: int             # DLC
    crc_seed: int           # CRC register after the data id (crc_seed)
    value_start: int
    value_mask: int
    value_sign_bit: int
    scale: float            # m/s^2 per LSB (the DBC factor)
    counter_start: int
    status_start: int
    range_raw: int          # |raw| beyond this (or status bit0): reason "range"


class TruthWire(NamedTuple):
    """One simulation truth frame (no crc) as plain numbers; ``fields`` are (start, mask, sign_bit, scale)."""

    length: int
    counter_start: int
    is_drift: bool          # drift_m (per story) or force_N (per damper) + ground_accel_mps2
    fields: tuple[tuple[int, int, int, float], ...]
    ground: tuple[int, int, int, float] | None


def _node_value(value: int, spec: _Accel | _Force, name: str, value_format: str, range_text: str) -> tuple[int, int]:
    """A sensor node's raw value and status byte; FrameError "range" (the value shown with value_format, e.g.
    "{:.4f} m/s^2", and the range as range_text) when saturated or beyond its range."""
    raw = _get(value, spec.value)
    status = (value >> spec.status.start) & 0xFF
    if status & STATUS_SATURATED or raw > spec.range_raw or raw < -spec.range_raw:
        raise rejected("range", f"{name}: {value_format.format(raw * spec.value.scale)} (status {status:#04x}) "
                                f"beyond {range_text}")
    return raw, status


class RigCodec:
    """Frames of one rig: accelerometers, damper commands, heartbeat, plant status and truth."""

    def __init__(self, rig: RigConfig) -> None:
        self.rig = rig
        #: CAN FD rig: every frame sent as an FD frame (bit-rate switch where the rig has a faster data phase)
        self.fd, self.brs = bool(rig.fd), bool(rig.brs)
        db = load_dbc(rig.dbc_path)
        self._layouts = {m.frame_id: _Layout(m) for m in db.messages}
        self._accel = tuple(self._accel_spec(i, n.can_id, n.scale_mps2_per_lsb, n.range_mps2)
                            for i, n in enumerate(rig.floors))
        self._cmd = tuple(self._command_spec(i, d.can_id, d.scale_V_per_lsb, d.v_max_V)
                          for i, d in enumerate(rig.dampers))
        self._force = tuple(self._force_spec(i, d.name, d.force_can_id, d.force_scale_N_per_lsb, d.force_range_N)
                            for i, d in enumerate(rig.dampers) if d.force_can_id is not None)
        self._force_by_damper = {spec.damper_index: spec for spec in self._force}
        self._hb = self._layouts[rig.heartbeat_id]
        self._status = self._layouts[rig.status_id]
        drift = self._layouts[rig.truth_drift_id]
        force = self._layouts[rig.truth_force_id]
        self._drift_layout = drift
        self._drift_fields = tuple(drift.field(f"drift_s{s + 1}_m") for s in range(rig.n_floors))
        self._force_layout = force
        self._force_fields = tuple(force.field(f"force_{d.name}_N") for d in rig.dampers)
        self._ground_field = force.field("ground_accel_mps2")
        self._handlers: dict[int, tuple[Callable[[int, Any, float], Frame], _Accel | _Force | _Command | None]] = {
            spec.can_id: (self._decode_accel, spec) for spec in self._accel}
        self._handlers.update({spec.can_id: (self._decode_command, spec) for spec in self._cmd})
        self._handlers.update({spec.can_id: (self._decode_load_cell, spec) for spec in self._force})
        self._handlers[rig.heartbeat_id] = (self._decode_heartbeat, None)
        self._handlers[rig.status_id] = (self._decode_status, None)
        self._handlers[rig.truth_drift_id] = (self._decode_drift, None)
        self._handlers[rig.truth_force_id] = (self._decode_force, None)
        names = {name: i for i, name in enumerate(HEARTBEAT_STATES)}
        self._hb_state = names
        self._plant_state = {name: i for i, name in enumerate(PLANT_STATES)}
        #: per damper (can_id, length, v_max_V, inv_scale, counter_start, mode_start, crc_seed): encode_command
        self._cmd_wire = tuple((c.can_id, c.length, c.v_max_V, c.inv_scale, c.counter.start, c.mode.start,
                                crc_seed(c.can_id)) for c in self._cmd)

    # -- construction -----------------------------------------------------------------------------
    def _accel_spec(self, i: int, can_id: int, scale: float, range_mps2: float) -> _Accel:
        lay = self._layouts[can_id]
        value = lay.field("accel_mps2")
        range_raw = min(int(math.floor(range_mps2 / scale)), value.hi_raw)
        return _Accel(i, can_id, lay.length, value, lay.field("counter"), lay.field("status"), 1.0 / scale,
                      range_mps2, range_raw)

    def _force_spec(self, i: int, name: str, can_id: int, scale: float, range_N: float) -> _Force:
        lay = self._layouts[can_id]
        value = lay.field("force_N")
        range_raw = min(int(math.floor(range_N / scale)), value.hi_raw)
        return _Force(i, name, can_id, lay.length, value, lay.field("counter"), lay.field("status"), 1.0 / scale,
                      range_N, range_raw)

    def _command_spec(self, i: int, can_id: int, scale: float, v_max_V: float) -> _Command:
        lay = self._layouts[can_id]
        value = lay.field("cmd_V")
        return _Command(i, can_id, lay.length, value, lay.field("counter"), lay.field("mode"), 1.0 / scale,
                        v_max_V, min(int(round(v_max_V / scale)), value.hi_raw))

    @property
    def accel_ids(self) -> tuple[int, ...]:
        return tuple(s.can_id for s in self._accel)

    @property
    def command_ids(self) -> tuple[int, ...]:
        return tuple(s.can_id for s in self._cmd)

    def accel_wire(self) -> dict[int, AccelWire]:
        """The accelerometer frames by CAN id, as plain numbers (the crc: ``frame_checks``)."""
        wire = {}
        for spec in self._accel:
            v = spec.value
            wire[spec.can_id] = AccelWire(spec.floor_index, spec.length, crc_seed(spec.can_id), v.start, v.mask,
                                          v.sign_bit, v.scale, spec.counter.start, spec.status.start, spec.range_raw)
        return wire

    @property
    def force_ids(self) -> tuple[int, ...]:
        """The load cells' frame ids, in damper order (dampers without a load cell have none)."""
        return tuple(s.can_id for s in self._force)

    def force_wire(self) -> dict[int, AccelWire]:
        """The load-cell frames by CAN id, as plain numbers in the accelerometers' layout (``floor_index`` is the
        damper's index here)."""
        wire = {}
        for spec in self._force:
            v = spec.value
            wire[spec.can_id] = AccelWire(spec.damper_index, spec.length, crc_seed(spec.can_id), v.start, v.mask,
                                          v.sign_bit, v.scale, spec.counter.start, spec.status.start, spec.range_raw)
        return wire

    def truth_wire(self) -> dict[int, TruthWire]:
        """The two simulation truth frames by CAN id, as plain numbers (a crc, if the DBC gives one, is checked by
        ``frame_checks``)."""
        wire = {}
        for lay, is_drift, fields, ground in (
                (self._drift_layout, True, self._drift_fields, None),
                (self._force_layout, False, self._force_fields, self._ground_field)):
            wire[lay.frame_id] = TruthWire(lay.length, lay.fields["counter"].start, is_drift,
                                           tuple((f.start, f.mask, f.sign_bit, f.scale) for f in fields),
                                           None if ground is None else (ground.start, ground.mask, ground.sign_bit,
                                                                        ground.scale))
        return wire

    def frame_checks(self) -> dict[int, tuple[int, int]]:
        """Every frame id ``decode`` takes: (its DLC, its crc seed or -1 without a crc), the checks ``decode``
        makes before it looks at the signals (drivers.frame_kernel applies the same to every frame)."""
        return {can_id: (self._layouts[can_id].length, crc_seed(can_id) if self._layouts[can_id].has_crc else -1)
                for can_id in self._handlers}

    def command_ranges(self) -> dict[int, tuple[int, int, int]]:
        """Per command frame id: (damper index, the value field's mask, the largest raw value ``decode`` takes)."""
        return {c.can_id: (c.damper_index, c.value.mask, c.v_max_raw) for c in self._cmd}

    def status_wire(self) -> tuple[int, int, int, int, int, int]:
        """(plant status id, its state's start bit, its flags' start bit, heartbeat id, its state's start bit,
        its faults' start bit): the tick is the low 32 bits of both."""
        s, h = self._status.fields, self._hb.fields
        return (self.rig.status_id, s["state"].start, s["flags"].start, self.rig.heartbeat_id, h["state"].start,
                h["fault_stale_sensor"].start)

    def command_wire(self) -> tuple[tuple[int, int, float, float, int, int, int], ...]:
        """Per damper (can_id, length, v_max_V, inv_scale, counter_start, mode_start, crc_seed): what
        ``encode_command`` encodes from (drivers.frame_kernel.CommandTables)."""
        return self._cmd_wire

    # -- encoding ---------------------------------------------------------------------------------
    def _message(self, can_id: int, value: int, length: int, with_crc: bool) -> can.Message:
        if with_crc:
            data = bytearray(value.to_bytes(length - 1, "little"))
            data.append(frame_crc(can_id, data))
        else:
            data = bytearray(value.to_bytes(length, "little"))
        return data_frame(can_id, data, self.fd, self.brs)

    def encode_accel(self, floor_index: int, accel_mps2: float, counter: int, status: int = 0) -> can.Message:
        """An accelerometer frame, as the node sends it: beyond the node range it saturates and sets bit0."""
        spec = self._accel[floor_index]
        if accel_mps2 != accel_mps2:
            raise rejected("range", f"ACCEL_F{floor_index + 1}: acceleration is NaN; a node never sends NaN")
        return self._sensor_frame(spec, accel_mps2, counter, status)

    def _sensor_frame(self, spec: _Accel | _Force, value_si: float, counter: int, status: int) -> can.Message:
        """A sensor node's frame (accelerometer or load cell): value, counter, status; saturated values set bit0."""
        raw = round(value_si * spec.inv_scale)
        if raw > spec.range_raw or raw < -spec.range_raw:
            raw = spec.range_raw if raw > 0 else -spec.range_raw
            status |= STATUS_SATURATED
        value = (_put(raw, spec.value) | ((counter & 0xFF) << spec.counter.start)
                 | ((status & 0xFF) << spec.status.start))
        return self._message(spec.can_id, value, spec.length, True)

    def encode_force(self, damper_index: int, force_N: float, counter: int, status: int = 0) -> can.Message:
        """A load-cell frame of damper damper_index, as the node sends it: beyond its range it saturates and sets
        bit0 (the reader rejects it, reason range), as an accelerometer node does."""
        spec = self._force_by_damper.get(damper_index)
        if spec is None:
            raise rejected("unknown_id", f"damper {damper_index} of rig {self.rig.name} has no load cell "
                                         "(force_can_id in its [[dampers]] table)")
        if force_N != force_N:
            raise rejected("range", f"DAMPER_FORCE_{spec.name}: force is NaN; a load cell never sends NaN")
        return self._sensor_frame(spec, force_N, counter, status)

    def encode_command(self, damper_index: int, cmd_V: float, counter: int, mode: int = MODE_NORMAL) -> can.Message:
        """A current-driver command. The guard clamps; a value outside 0..v_max here is a bug: FrameError."""
        # once per damper per tick: the layout as a tuple of numbers and the crc from its id's seed
        can_id, length, v_max_V, inv_scale, counter_start, mode_start, crc = self._cmd_wire[damper_index]
        if not 0.0 <= cmd_V <= v_max_V:  # also catches NaN
            raise rejected("range", f"DAMPER_CMD_{self.rig.dampers[damper_index].name}: cmd_V={cmd_V} outside "
                                    f"0..{v_max_V} V; clamp it in the guard before encoding")
        raw = round(cmd_V * inv_scale)
        value = raw | ((counter & 0xFF) << counter_start) | ((mode & 0xFF) << mode_start)
        data = bytearray(value.to_bytes(length - 1, "little"))
        data.append(crc8_j1850(data, crc))  # from the id's precomputed seed
        return data_frame(can_id, data, self.fd, self.brs)

    def encode_heartbeat(self, tick: int, state: str | int, faults: int) -> can.Message:
        """The runtime heartbeat: tick (32 bit, wraps), state name or number, FAULT_* bits (8 bit)."""
        lay = self._hb
        code = self._hb_state.get(state, -1) if isinstance(state, str) else int(state)
        if not 0 <= code < len(HEARTBEAT_STATES):
            raise rejected("range", f"heartbeat state {state!r}: choose one of {', '.join(HEARTBEAT_STATES)}")
        f = lay.fields
        value = ((tick & 0xFFFFFFFF) << f["tick"].start) | (code << f["state"].start) | \
            ((int(faults) & 0xFF) << f["fault_stale_sensor"].start)
        return self._message(lay.frame_id, value, lay.length, True)

    def encode_status(self, tick: int, state: str | int, flags: int = 0) -> can.Message:
        """The simulated plant's status (simulation only)."""
        lay = self._status
        code = self._plant_state.get(state, -1) if isinstance(state, str) else int(state)
        if not 0 <= code < len(PLANT_STATES):
            raise rejected("range", f"plant state {state!r}: choose one of {', '.join(PLANT_STATES)}")
        f = lay.fields
        value = (((tick & 0xFFFFFFFF) << f["tick"].start) | (code << f["state"].start)
                 | ((flags & 0xFF) << f["flags"].start))
        return self._message(lay.frame_id, value, lay.length, True)

    def encode_truth(self, counter: int, drift_m: Sequence[float] | np.ndarray, force_N: Sequence[float] | np.ndarray,
                     ground_accel_mps2: float) -> tuple[can.Message, can.Message]:
        """The two simulation-only truth frames of one tick (drift; force + ground). Values saturate
        at the field limits (+-131 mm, +-52 kN, +-32 m/s^2): truth beyond them means a collapsed model."""
        c = counter & 0xFF
        lay = self._drift_layout
        value = c << lay.fields["counter"].start
        for x, f in zip(drift_m, self._drift_fields, strict=True):
            value |= _put(_saturate(float(x), f), f)
        drift = self._message(lay.frame_id, value, lay.length, False)
        lay = self._force_layout
        value = (c << lay.fields["counter"].start) | _put(_saturate(float(ground_accel_mps2), self._ground_field),
                                                          self._ground_field)
        for x, f in zip(force_N, self._force_fields, strict=True):
            value |= _put(_saturate(float(x), f), f)
        force = self._message(lay.frame_id, value, lay.length, False)
        return drift, force

    # -- what the wire does to values (for exact offline comparisons) ------------------------------
    def quantize_accel(self, floor_index: int, accel_mps2: float) -> float:
        """The acceleration the runtime receives for a true accel_mps2 (LSB rounding)."""
        spec = self._accel[floor_index]
        return round(accel_mps2 * spec.inv_scale) * spec.value.scale

    def quantize_force(self, damper_index: int, force_N: float) -> float:
        """The force the runtime receives for a true force_N (LSB rounding; within the load cell's range)."""
        spec = self._force_by_damper[damper_index]
        return round(force_N * spec.inv_scale) * spec.value.scale

    def quantize_command(self, damper_index: int, cmd_V: float) -> float:
        """The voltage the driver applies for a commanded cmd_V (LSB rounding)."""
        spec = self._cmd[damper_index]
        return round(cmd_V * spec.inv_scale) * spec.value.scale

    # -- decoding ---------------------------------------------------------------------------------
    def decode(self, msg: can.Message) -> Frame:
        """Validate and decode one received frame; FrameError(.reason) if it is not a good frame of ours."""
        if msg.is_error_frame:
            raise rejected("error_frame", f"CAN error frame (class bits {msg.arbitration_id:#x}) on {msg.channel}")
        handler = None if msg.is_extended_id else self._handlers.get(msg.arbitration_id)
        if handler is None:
            raise rejected("unknown_id", f"frame id {msg.arbitration_id:#x} is not in {self.rig.dbc_path.name} "
                                         f"for rig {self.rig.name}")
        lay = self._layouts[msg.arbitration_id]
        data = msg.data
        if msg.is_remote_frame or msg.dlc != lay.length or len(data) != lay.length:
            raise rejected("dlc", f"{lay.name}: DLC {msg.dlc}, the DBC defines {lay.length}")
        if lay.has_crc and frame_crc(msg.arbitration_id, data[:-1]) != data[-1]:
            raise rejected("checksum", f"{lay.name}: crc {data[-1]:#04x} does not match the payload")
        fn, spec = handler
        return fn(int.from_bytes(data, "little"), spec, msg.timestamp)

    def _decode_accel(self, value: int, spec: _Accel, timestamp: float) -> AccelFrame:
        raw, status = _node_value(value, spec, f"ACCEL_F{spec.floor_index + 1}",
                                  "{:.4f} m/s^2", f"the node range +-{spec.range_mps2} m/s^2")
        return AccelFrame(spec.floor_index, raw * spec.value.scale, (value >> spec.counter.start) & 0xFF, status,
                          timestamp)

    def _decode_load_cell(self, value: int, spec: _Force, timestamp: float) -> ForceFrame:
        raw, status = _node_value(value, spec, f"DAMPER_FORCE_{spec.name}",
                                  "{:.2f} N", f"the load cell's range +-{spec.range_N:g} N")
        return ForceFrame(spec.damper_index, raw * spec.value.scale, (value >> spec.counter.start) & 0xFF, status,
                          timestamp)

    def _decode_command(self, value: int, spec: _Command, timestamp: float) -> CommandFrame:
        raw = value & spec.value.mask
        if raw > spec.v_max_raw:
            name = self.rig.dampers[spec.damper_index].name
            raise rejected("range", f"DAMPER_CMD_{name}: {raw * spec.value.scale} V beyond v_max {spec.v_max_V} V")
        return CommandFrame(spec.damper_index, raw * spec.value.scale, (value >> spec.counter.start) & 0xFF,
                            (value >> spec.mode.start) & 0xFF, timestamp)

    def _decode_heartbeat(self, value: int, _spec: None, timestamp: float) -> HeartbeatFrame:
        f = self._hb.fields
        code = (value >> f["state"].start) & 0xFF
        if code >= len(HEARTBEAT_STATES):
            raise rejected("range", f"{HEARTBEAT_MSG}: state {code} unknown (0..{len(HEARTBEAT_STATES) - 1})")
        return HeartbeatFrame(value & 0xFFFFFFFF, HEARTBEAT_STATES[code],
                              (value >> f["fault_stale_sensor"].start) & 0xFF, timestamp)

    def _decode_status(self, value: int, _spec: None, timestamp: float) -> PlantStatusFrame:
        f = self._status.fields
        code = (value >> f["state"].start) & 0xFF
        if code >= len(PLANT_STATES):
            raise rejected("range", f"{STATUS_MSG}: state {code} unknown (0..{len(PLANT_STATES) - 1})")
        return PlantStatusFrame(value & 0xFFFFFFFF, PLANT_STATES[code], (value >> f["flags"].start) & 0xFF, timestamp)

    def _decode_drift(self, value: int, _spec: None, timestamp: float) -> TruthFrame:
        drift = np.array([_get(value, f) * f.scale for f in self._drift_fields])
        return TruthFrame((value >> self._drift_layout.fields["counter"].start) & 0xFF, drift, None, None, timestamp)

    def _decode_force(self, value: int, _spec: None, timestamp: float) -> TruthFrame:
        force = np.array([_get(value, f) * f.scale for f in self._force_fields])
        ground = _get(value, self._ground_field) * self._ground_field.scale
        return TruthFrame((value >> self._force_layout.fields["counter"].start) & 0xFF, None, force, ground,
                          timestamp)


__all__ = ["AccelFrame", "AccelWire", "ForceFrame", "TruthWire", "CRC8_TABLE", "CRC_RESIDUE", "crc_seed",
           "CommandFrame", "HeartbeatFrame", "PlantStatusFrame", "TruthFrame", "Frame", "RigCodec", "REASONS",
           "crc8_j1850", "frame_crc", "rejected", "TRUTH_DRIFT_MSG", "TRUTH_FORCE_MSG", "STATUS_MSG"]
