"""The good accelerometer, load-cell and truth frames of a tick validated, decoded and applied in compiled code.

``SensorReader.read`` (every tick of the loop) calls ``accept_records``: frames
as ``struct can_frame``-like records in the reader's ring (``drivers.record_ring.RecordRing``), the reader's
tables and state as one ``ArrayTable`` (``SensorTables``). It applies frames in order and stops at the first
one it would not accept as is (an unknown id, a wrong DLC, a bad CRC, a saturated or out-of-range value, a
counter repeat or jump, an extended, remote or error frame, any id without a crc of ours), returning its
index: the reader hands that one frame to its reference path (``RigCodec.decode``, which rejects and counts it
by reason) and calls again after it. So what is accepted, rejected and counted is decided by the same rules
either way (tests/unit/test_drivers_sensors.py compares the two on random and corrupted traffic).

The checks are ``RigCodec.decode``'s on numbers precomputed from the DBC (``RigCodec.accel_wire`` /
``truth_wire``); ``encode_commands`` (``CommandWriter.write``) is ``RigCodec.encode_command`` likewise (tests
compare it with cantools).
"""

from __future__ import annotations

import sys

import numba as nb
import numpy as np

from core import array_table
from core.array_table import ArrayTable, f64_1, i64_1, i64_2, u8_1
from core.numba_cache import tie_cache_to_sources
from drivers import codec as codec_module
from drivers.codec import CRC8_TABLE, CRC_RESIDUE, STATUS_SATURATED, RigCodec
from drivers.record_ring import HEAD, RECORD_SIZE, TAIL

# one record (drivers.record_ring.RECORD, 24 bytes): the id word (id | EXT << 31 | RTR << 30 | ERR << 29, as in
# struct can_frame), dlc, the data's length, a flags byte, a pad byte, the receive timestamp (float64), then 8
# data bytes
#: kind_by_id codes besides a floor index (>= 0); damper d's load cell is KIND_LOAD_CELL - d
KIND_OTHER, KIND_DRIFT, KIND_FORCE, KIND_LOAD_CELL = -1, -2, -3, -4
#: what _node_raw returns for a frame the reference path must see (a raw value never reaches it: <= 63 bits)
NOT_ACCEPTED = -(1 << 62)
#: the reader's int64 counters and flags (SensorTables.ints)
FRAMES, TRUTH_SEEN, DRIFT_CTR, FORCE_CTR, TRUTH_CTR, TRUTH_VERSION, MAX_STEP, N_INTS = range(8)
#: its float64 scalars (SensorTables.scalars): the force part's ground and timestamp, the merged truth's
FORCE_GROUND, FORCE_TS, TRUTH_GROUND, TRUTH_TS, N_SCALARS = range(5)
#: age of a floor that never delivered a valid frame (always stale)
NEVER = 1_000_000_000

# the table's arrays, in this order (SensorTables builds it; the compiled code reads it by these indices)
(T_KIND, T_ACC_I, T_ACC_SCALE, T_TR_I, T_TR_SCALE, T_TR_META, T_ACCEL, T_LAST_TICK, T_COUNTER, T_FRESH, T_LOST,
 T_INTS, T_DRIFT_PART, T_FORCE_PART, T_TRUTH_DRIFT, T_TRUTH_FORCE, T_SCALARS, T_CRC,
 T_LC_I, T_LC_SCALE, T_FORCE, T_FORCE_LAST_TICK, T_FORCE_COUNTER, T_FORCE_LOST) = range(24)
#: the truth meta row: each kind's DLC and counter start
TM_DRIFT_LEN, TM_FORCE_LEN, TM_DRIFT_CTR_START, TM_FORCE_CTR_START = range(4)


class SensorTables:
    """The reader's frame layouts (from the DBC) and its per-floor and truth state, as arrays in one table.

    The state arrays are the reader's own (``SensorReader`` reads and writes them directly on its reference
    path); nothing here is resized, so the table's addresses stay valid for the reader's lifetime."""

    def __init__(self, codec: RigCodec | None, n_floors: int, n_dampers: int, max_counter_gap: int) -> None:
        """codec None: the state alone, no frame layouts (a reader that fills the state itself, e.g. a test's
        in-process plant: every frame would be handed to its reference path)."""
        self.n_floors, self.n_dampers = n_floors, n_dampers
        self.kind_by_id = np.full(2048, KIND_OTHER, dtype=np.int64)
        self.acc_i = np.zeros((n_floors, 8), dtype=np.int64)
        self.acc_scale = np.zeros(n_floors)
        for can_id, w in (codec.accel_wire() if codec is not None else {}).items():
            self.kind_by_id[can_id] = w.floor_index
            self.acc_i[w.floor_index] = (w.length, w.crc_seed, w.value_start, w.value_mask, w.value_sign_bit,
                                         w.counter_start, w.status_start, w.range_raw)
            self.acc_scale[w.floor_index] = w.scale
        # the load cells: the accelerometers' layout, one row per damper (a damper without one: never decoded)
        self.lc_i = np.zeros((n_dampers, 8), dtype=np.int64)
        self.lc_scale = np.zeros(n_dampers)
        for can_id, w in (codec.force_wire() if codec is not None else {}).items():
            self.kind_by_id[can_id] = KIND_LOAD_CELL - w.floor_index
            self.lc_i[w.floor_index] = (w.length, w.crc_seed, w.value_start, w.value_mask, w.value_sign_bit,
                                        w.counter_start, w.status_start, w.range_raw)
            self.lc_scale[w.floor_index] = w.scale
        self.tr_i = np.zeros((n_floors + n_dampers + 1, 3), dtype=np.int64)
        self.tr_scale = np.zeros(n_floors + n_dampers + 1)
        self.tr_meta = np.zeros(4, dtype=np.int64)
        for can_id, w in (codec.truth_wire() if codec is not None else {}).items():
            first = 0 if w.is_drift else n_floors
            fields = w.fields if w.is_drift else (*w.fields, w.ground)
            if len(fields) != (n_floors if w.is_drift else n_dampers + 1) or any(f is None for f in fields):
                continue  # not the layout this reader decodes inline: every such frame takes the reference path
            self.kind_by_id[can_id] = KIND_DRIFT if w.is_drift else KIND_FORCE
            for k, (start, mask, sign, scale) in enumerate(fields):
                self.tr_i[first + k] = (start, mask, sign)
                self.tr_scale[first + k] = scale
            if w.is_drift:
                self.tr_meta[TM_DRIFT_LEN], self.tr_meta[TM_DRIFT_CTR_START] = w.length, w.counter_start
            else:
                self.tr_meta[TM_FORCE_LEN], self.tr_meta[TM_FORCE_CTR_START] = w.length, w.counter_start
        self.accel = np.zeros(n_floors)
        self.last_tick = np.full(n_floors, -NEVER, dtype=np.int64)
        self.counter = np.full(n_floors, -1, dtype=np.int64)
        self.fresh = np.zeros(n_floors, dtype=np.uint8)
        self.lost = np.zeros(n_floors, dtype=np.int64)
        self.ints = np.zeros(N_INTS, dtype=np.int64)
        self.ints[[DRIFT_CTR, FORCE_CTR, TRUTH_CTR]] = -1
        self.ints[MAX_STEP] = max_counter_gap + 1
        self.drift_part = np.zeros(n_floors)
        self.force_part = np.zeros(n_dampers)
        self.truth_drift = np.zeros(n_floors)
        self.truth_force = np.zeros(n_dampers)
        self.scalars = np.zeros(N_SCALARS)
        self.crc = np.array(CRC8_TABLE, dtype=np.uint8)
        #: per damper: the last valid measured force (0 N before any: what a force-sensing law then sees), the
        #: tick it came (-NEVER: never), its counter and the frames its counter says were lost
        self.force = np.zeros(n_dampers)
        self.force_last_tick = np.full(n_dampers, -NEVER, dtype=np.int64)
        self.force_counter = np.full(n_dampers, -1, dtype=np.int64)
        self.force_lost = np.zeros(n_dampers, dtype=np.int64)
        self._table = ArrayTable(
            [self.kind_by_id, self.acc_i, self.acc_scale, self.tr_i, self.tr_scale, self.tr_meta, self.accel,
             self.last_tick, self.counter, self.fresh, self.lost, self.ints, self.drift_part, self.force_part,
             self.truth_drift, self.truth_force, self.scalars, self.crc, self.lc_i, self.lc_scale, self.force,
             self.force_last_tick, self.force_counter, self.force_lost],
            ["kind_by_id", "acc_i", "acc_scale", "tr_i", "tr_scale", "tr_meta", "accel", "last_tick", "counter",
             "fresh", "lost", "ints", "drift_part", "force_part", "truth_drift", "truth_force", "scalars", "crc",
             "lc_i", "lc_scale", "force", "force_last_tick", "force_counter", "force_lost"])
        self.table = self._table.table


@nb.njit(inline="always")
def _word(rec: np.ndarray, base: int, length: int) -> int:
    """The first length (<= 8) data bytes of a record, little-endian, as an int64 (fields never reach bit 63)."""
    value = 0
    for j in range(length):
        value |= np.int64(rec[base + 16 + j]) << (8 * j)
    return value


@nb.njit(inline="always")
def _signed(value: int, start: int, mask: int, sign: int) -> int:
    raw = (value >> start) & mask
    return raw - ((raw & sign) << 1)


@nb.njit(cache=True)
def accept_records(rec: np.ndarray, start: int, n: int, tick: int, t: np.ndarray) -> int:
    """Apply frames start..n-1 of the ring rec (a RecordRing's array: frame k at slot k mod its power-of-two
    capacity) to the state in table t; the index of the first one the reference path must see (n when every
    one was accepted)."""
    kind_by_id, acc_i, acc_scale = i64_1(t, T_KIND), i64_2(t, T_ACC_I), f64_1(t, T_ACC_SCALE)
    tr_i, tr_scale, tr_meta = i64_2(t, T_TR_I), f64_1(t, T_TR_SCALE), i64_1(t, T_TR_META)
    accel, last_tick, counter_of = f64_1(t, T_ACCEL), i64_1(t, T_LAST_TICK), i64_1(t, T_COUNTER)
    fresh = u8_1(t, T_FRESH)
    lost, ints, crc_table = i64_1(t, T_LOST), i64_1(t, T_INTS), u8_1(t, T_CRC)
    n_floors = accel.shape[0]
    mask = rec.shape[0] // RECORD_SIZE - 1
    for k in range(start, n):
        base = (k & mask) * RECORD_SIZE
        word = np.int64(rec[base]) | np.int64(rec[base + 1]) << 8 | np.int64(rec[base + 2]) << 16 | \
            np.int64(rec[base + 3]) << 24
        if word >= 2048:  # an extended, remote or error frame, or an id beyond 11 bits
            return k
        kind = kind_by_id[word]
        dlc, dlen = np.int64(rec[base + 4]), np.int64(rec[base + 5])
        if kind >= 0:
            raw = _node_raw(rec, base, dlc, dlen, acc_i, kind, crc_table, counter_of, lost, ints[MAX_STEP])
            if raw == NOT_ACCEPTED:
                return k
            ints[FRAMES] += 1
            accel[kind] = raw * acc_scale[kind]
            last_tick[kind] = tick
            fresh[kind] = 1
            continue
        if kind <= KIND_LOAD_CELL:
            d = KIND_LOAD_CELL - kind
            raw = _node_raw(rec, base, dlc, dlen, i64_2(t, T_LC_I), d, crc_table, i64_1(t, T_FORCE_COUNTER),
                            i64_1(t, T_FORCE_LOST), ints[MAX_STEP])
            if raw == NOT_ACCEPTED:
                return k
            ints[FRAMES] += 1
            f64_1(t, T_FORCE)[d] = raw * f64_1(t, T_LC_SCALE)[d]
            i64_1(t, T_FORCE_LAST_TICK)[d] = tick
            continue
        if kind == KIND_OTHER:
            return k
        drift = kind == KIND_DRIFT
        length = tr_meta[TM_DRIFT_LEN] if drift else tr_meta[TM_FORCE_LEN]
        if dlc != length or dlen != length:
            return k
        ints[FRAMES] += 1
        value = _word(rec, base, length)
        counter = (value >> (tr_meta[TM_DRIFT_CTR_START] if drift else tr_meta[TM_FORCE_CTR_START])) & 0xFF
        ts = rec[base + 8:base + 16].view(np.float64)[0]
        _truth_part(t, drift, value, counter, ts, tr_i, tr_scale, n_floors, ints)
    return n


@nb.njit(inline="always")
def _node_raw(rec: np.ndarray, base: int, dlc: int, dlen: int, lay: np.ndarray, row: int, crc_table: np.ndarray,
              counter_of: np.ndarray, lost: np.ndarray, max_step: int) -> int:
    """A sensor node's frame (an accelerometer's or a load cell's, layout row of lay): its raw value with the
    node's counter and lost count advanced, or NOT_ACCEPTED (nothing changed) when RigCodec.decode or the counter
    rule would refuse it."""
    length = lay[row, 0]
    if dlc != length or dlen != length:
        return NOT_ACCEPTED
    crc = lay[row, 1]
    for j in range(length):  # over the crc byte too: a good frame ends on CRC_RESIDUE
        crc = crc_table[crc ^ rec[base + 16 + j]]
    if crc != CRC_RESIDUE:
        return NOT_ACCEPTED
    value = _word(rec, base, length)
    raw = _signed(value, lay[row, 2], lay[row, 3], lay[row, 4])
    status = (value >> lay[row, 6]) & 0xFF
    if status & STATUS_SATURATED or raw > lay[row, 7] or raw < -lay[row, 7]:
        return NOT_ACCEPTED
    counter = (value >> lay[row, 5]) & 0xFF
    last = counter_of[row]
    if last >= 0:
        step = (counter - last) & 0xFF
        if step == 0 or step > max_step:
            return NOT_ACCEPTED  # rejected with reason "counter" there; the node resynchronises on it
        lost[row] += step - 1
    counter_of[row] = counter
    return raw


@nb.njit(cache=True)
def read_records(rec: np.ndarray, ctr: np.ndarray, tick: int, t: np.ndarray) -> int:
    """A tick's read in one call: no floor fresh yet, then the frames waiting in the ring (rec, ctr: a
    RecordRing) applied (accept_records) and consumed up to the first one the reference path must see; returns
    its index, or the head when every frame was taken."""
    fresh = u8_1(t, T_FRESH)
    for i in range(fresh.shape[0]):
        fresh[i] = 0
    k = accept_records(rec, ctr[TAIL], ctr[HEAD], tick, t)
    ctr[TAIL] = k
    return k


@nb.njit(inline="always")
def _truth_part(t: np.ndarray, drift: bool, value: int, counter: int, ts: float, tr_i: np.ndarray,
                tr_scale: np.ndarray, n_floors: int, ints: np.ndarray) -> None:
    """The truth merge: keep the latest part of each kind; both of one counter make the truth."""
    drift_part, force_part = f64_1(t, T_DRIFT_PART), f64_1(t, T_FORCE_PART)
    scalars = f64_1(t, T_SCALARS)
    ints[TRUTH_SEEN] = 1
    if drift:
        for f in range(n_floors):
            drift_part[f] = _signed(value, tr_i[f, 0], tr_i[f, 1], tr_i[f, 2]) * tr_scale[f]
        ints[DRIFT_CTR] = counter
    else:
        m = force_part.shape[0]
        for d in range(m):
            r = n_floors + d
            force_part[d] = _signed(value, tr_i[r, 0], tr_i[r, 1], tr_i[r, 2]) * tr_scale[r]
        r = n_floors + m
        scalars[FORCE_GROUND] = _signed(value, tr_i[r, 0], tr_i[r, 1], tr_i[r, 2]) * tr_scale[r]
        scalars[FORCE_TS] = ts
        ints[FORCE_CTR] = counter
    if ints[DRIFT_CTR] >= 0 and ints[DRIFT_CTR] == ints[FORCE_CTR]:
        truth_drift, truth_force = f64_1(t, T_TRUTH_DRIFT), f64_1(t, T_TRUTH_FORCE)
        truth_drift[:] = drift_part
        truth_force[:] = force_part
        scalars[TRUTH_GROUND] = scalars[FORCE_GROUND]
        scalars[TRUTH_TS] = scalars[FORCE_TS]
        ints[TRUTH_CTR] = ints[DRIFT_CTR]
        ints[TRUTH_VERSION] += 1
        ints[DRIFT_CTR] = -1
        ints[FORCE_CTR] = -1


class CommandTables:
    """The damper command frames' layout (``RigCodec.command_wire``) for ``encode_commands``."""

    def __init__(self, codec: RigCodec) -> None:
        wire = codec.command_wire()
        self.can_ids = [w[0] for w in wire]
        self.lengths = [w[1] for w in wire]
        self.layout = np.array([(w[1], w[4], w[5], w[6]) for w in wire], dtype=np.int64).reshape(len(wire), 4)
        self.scale = np.array([(w[2], w[3]) for w in wire], dtype=np.float64).reshape(len(wire), 2)
        #: the encoded payloads, row d at bytes 8 d .. 8 d + length - 1 of payload_bytes (what is sent)
        self.payload_bytes = bytearray(8 * len(wire))
        self.payload = np.frombuffer(self.payload_bytes, dtype=np.uint8).reshape(len(wire), 8)
        self.crc = np.array(CRC8_TABLE, dtype=np.uint8)


@nb.njit(cache=True)
def encode_commands(cmd_V: np.ndarray, counter: int, mode: int, layout: np.ndarray, scale: np.ndarray,
                    crc_table: np.ndarray, payload: np.ndarray) -> bool:
    """RigCodec.encode_command for every damper into payload rows; False (nothing written) if a value is
    outside 0..v_max or NaN (the guard clamps: the reference encoder raises there)."""
    for d in range(cmd_V.shape[0]):
        if not 0.0 <= cmd_V[d] <= scale[d, 0]:
            return False
    for d in range(cmd_V.shape[0]):
        length, counter_start, mode_start, crc = layout[d, 0], layout[d, 1], layout[d, 2], layout[d, 3]
        value = np.int64(round(cmd_V[d] * scale[d, 1])) | ((counter & 0xFF) << counter_start) | \
            ((mode & 0xFF) << mode_start)
        for j in range(length - 1):
            b = (value >> (8 * j)) & 0xFF
            payload[d, j] = b
            crc = crc_table[crc ^ b]
        payload[d, length - 1] = crc ^ 0xFF
    return True


# the kernels freeze the codec's constants and inline the array viewers: edits there recompile them too
tie_cache_to_sources((accept_records, read_records, encode_commands),
                     (sys.modules[__name__], codec_module, array_table))

__all__ = ["NEVER", "CommandTables", "SensorTables", "accept_records", "encode_commands"]
