"""Every frame of a tick validated, decoded and applied in compiled code: the reader's one read.

``SensorReader.read`` (every tick of the loop, or the loop's compiled tick itself) calls ``read_records``: frames
as ``struct can_frame``-like records in the reader's ring (``drivers.record_ring.RecordRing``), the reader's
tables and state as one ``ArrayTable`` (``SensorTables``). Each frame is accepted (an accelerometer, a load cell,
a truth part, the plant's status, a heartbeat, another node's command) or rejected and counted by reason
(``REASONS``, in ``RigCodec.decode``'s order of checks: an error frame, an unknown or extended id, a remote frame
or wrong DLC, a bad crc, a value out of range, then the counter rule), and nothing is left for another path.

The checks are ``RigCodec.decode``'s on numbers precomputed from the DBC (``RigCodec.frame_checks``,
``accel_wire``, ``force_wire``, ``truth_wire``, ``command_ranges``, ``status_wire``); ``RigCodec.decode`` itself
is what the tests compare this with (``OracleReader`` in tests/unit/oracle_tick.py, a reader of its own on it).
``encode_commands`` (the loop's command frames) is ``RigCodec.encode_command`` likewise (tests compare it with
cantools).
"""

from __future__ import annotations

import sys

import numba as nb
import numpy as np

from core import array_table
from core.array_table import ArrayTable, Int64, f64_1, i64_1, i64_2, u8_1
from core.errors import ConfigError
from core.numba_cache import tie_cache_to_sources
from drivers import codec as codec_module
from drivers.codec import CRC8_TABLE, CRC_RESIDUE, HEARTBEAT_STATES, PLANT_STATES, REASONS, STATUS_SATURATED, RigCodec
from drivers.record_ring import HEAD, RECORD_SIZE, TAIL

# one record (drivers.record_ring.RECORD, 24 bytes): the id word (id | EXT << 31 | RTR << 30 | ERR << 29, as in
# struct can_frame), dlc, the data's length, a flags byte, a pad byte, the receive timestamp (float64), then 8
# data bytes
#: what an 11-bit id is to the reader (id_kind); its row (id_row) is the floor, damper or command index
K_UNKNOWN, K_ACCEL, K_LOAD_CELL, K_DRIFT, K_FORCE, K_STATUS, K_HEARTBEAT, K_COMMAND = range(8)
#: REASONS' indices in the rejected counts (SensorTables.rejected)
R_UNKNOWN_ID, R_DLC, R_CHECKSUM, R_RANGE, R_ERROR_FRAME, R_COUNTER = (REASONS.index(r) for r in (
    "unknown_id", "dlc", "checksum", "range", "error_frame", "counter"))
#: _node_raw's result for a refused frame: REFUSED - reason (a raw value never reaches it: <= 63 bits)
REFUSED = -(1 << 62)
#: the reader's int64 counters and flags (SensorTables.ints)
(FRAMES, TRUTH_SEEN, DRIFT_CTR, FORCE_CTR, TRUTH_CTR, TRUTH_VERSION, MAX_STEP, PLANT_TICK, PLANT_STATE, PLANT_FLAGS,
 PLANT_VERSION, HB_TICK, HB_STATE, HB_FAULTS, HB_VERSION, ERR_FRAMES, N_INTS) = range(17)
#: its float64 scalars (SensorTables.scalars): the force part's ground and timestamp, the merged truth's, and the
#: last plant status's and heartbeat's receive times
FORCE_GROUND, FORCE_TS, TRUTH_GROUND, TRUTH_TS, PLANT_TS, HB_TS, N_SCALARS = range(7)
#: the status layout row (SensorTables.status_i): the state's and flags' start bits of the plant status, the
#: heartbeat's state and faults start bits, and how many states each has
S_PLANT_STATE, S_PLANT_FLAGS, S_HB_STATE, S_HB_FAULTS, S_N_PLANT, S_N_HB = range(6)
#: the plant status codes that end a run against the plant (drivers.codec.PLANT_STATES)
PLANT_DONE, PLANT_ABORTED = PLANT_STATES.index("done"), PLANT_STATES.index("aborted")
#: error frames whose class bits a read keeps for the bus health (the rest are counted, not classified)
ERR_KEEP = 16
#: age of a floor that never delivered a valid frame (always stale)
NEVER = 1_000_000_000

# the table's arrays, in this order (SensorTables builds it; the compiled code reads it by these indices)
(T_KIND, T_ACC_I, T_ACC_SCALE, T_TR_I, T_TR_SCALE, T_TR_META, T_ACCEL, T_LAST_TICK, T_COUNTER, T_FRESH, T_LOST,
 T_INTS, T_DRIFT_PART, T_FORCE_PART, T_TRUTH_DRIFT, T_TRUTH_FORCE, T_SCALARS, T_CRC,
 T_LC_I, T_LC_SCALE, T_FORCE, T_FORCE_LAST_TICK, T_FORCE_COUNTER, T_FORCE_LOST,
 T_ROW, T_LEN, T_CRC_SEED, T_CMD_I, T_STATUS_I, T_REJECTED, T_ERR_CLASS) = range(31)
#: the truth meta row: each kind's DLC and counter start
TM_DRIFT_LEN, TM_FORCE_LEN, TM_DRIFT_CTR_START, TM_FORCE_CTR_START = range(4)


class SensorTables:
    """The reader's frame layouts (from the DBC) and its per-floor and truth state, as arrays in one table.

    Nothing here is resized, so the table's addresses stay valid for the reader's lifetime."""

    def __init__(self, codec: RigCodec | None, n_floors: int, n_dampers: int, max_counter_gap: int) -> None:
        """codec None: the state alone, no frame layouts (a test's reader that fills the state itself: any frame
        read through it would be rejected as an unknown id)."""
        self.n_floors, self.n_dampers = n_floors, n_dampers
        self.kind_by_id = np.full(2048, K_UNKNOWN, dtype=np.int64)
        self.row_by_id = np.zeros(2048, dtype=np.int64)
        self.len_by_id = np.zeros(2048, dtype=np.int64)
        self.crc_by_id = np.full(2048, -1, dtype=np.int64)
        self.acc_i = np.zeros((n_floors, 8), dtype=np.int64)
        self.acc_scale = np.zeros(n_floors)
        self.lc_i = np.zeros((n_dampers, 8), dtype=np.int64)
        self.lc_scale = np.zeros(n_dampers)
        self.tr_i = np.zeros((n_floors + n_dampers + 1, 3), dtype=np.int64)
        self.tr_scale = np.zeros(n_floors + n_dampers + 1)
        self.tr_meta = np.zeros(4, dtype=np.int64)
        self.cmd_i = np.zeros((max(1, n_dampers), 2), dtype=np.int64)  # per damper: the value mask, v_max raw
        self.status_i = np.zeros(6, dtype=np.int64)
        if codec is not None:
            self._layouts(codec, n_floors, n_dampers)
        self.accel = np.zeros(n_floors)
        self.last_tick = np.full(n_floors, -NEVER, dtype=np.int64)
        self.counter = np.full(n_floors, -1, dtype=np.int64)
        self.fresh = np.zeros(n_floors, dtype=np.uint8)
        self.lost = np.zeros(n_floors, dtype=np.int64)
        self.ints = np.zeros(N_INTS, dtype=np.int64)
        self.ints[[DRIFT_CTR, FORCE_CTR, TRUTH_CTR, PLANT_STATE, HB_STATE]] = -1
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
        #: frames rejected, by REASONS' index; the class bits of the error frames of the current read (ERR_FRAMES)
        self.rejected = np.zeros(len(REASONS), dtype=np.int64)
        self.err_class = np.zeros(ERR_KEEP, dtype=np.int64)
        self._table = ArrayTable(
            [self.kind_by_id, self.acc_i, self.acc_scale, self.tr_i, self.tr_scale, self.tr_meta, self.accel,
             self.last_tick, self.counter, self.fresh, self.lost, self.ints, self.drift_part, self.force_part,
             self.truth_drift, self.truth_force, self.scalars, self.crc, self.lc_i, self.lc_scale, self.force,
             self.force_last_tick, self.force_counter, self.force_lost, self.row_by_id, self.len_by_id,
             self.crc_by_id, self.cmd_i, self.status_i, self.rejected, self.err_class],
            ["kind_by_id", "acc_i", "acc_scale", "tr_i", "tr_scale", "tr_meta", "accel", "last_tick", "counter",
             "fresh", "lost", "ints", "drift_part", "force_part", "truth_drift", "truth_force", "scalars", "crc",
             "lc_i", "lc_scale", "force", "force_last_tick", "force_counter", "force_lost", "row_by_id",
             "len_by_id", "crc_by_id", "cmd_i", "status_i", "rejected", "err_class"])
        self.table = self._table.table

    def _layouts(self, codec: RigCodec, n_floors: int, n_dampers: int) -> None:
        """Every id the codec decodes, its checks and its fields, from the DBC."""
        for can_id, (length, seed) in codec.frame_checks().items():
            self.len_by_id[can_id], self.crc_by_id[can_id] = length, seed
        for can_id, w in codec.accel_wire().items():
            self.kind_by_id[can_id], self.row_by_id[can_id] = K_ACCEL, w.floor_index
            self.acc_i[w.floor_index] = (w.length, w.crc_seed, w.value_start, w.value_mask, w.value_sign_bit,
                                         w.counter_start, w.status_start, w.range_raw)
            self.acc_scale[w.floor_index] = w.scale
        # the load cells: the accelerometers' layout, one row per damper (a damper without one: never decoded)
        for can_id, w in codec.force_wire().items():
            self.kind_by_id[can_id], self.row_by_id[can_id] = K_LOAD_CELL, w.floor_index
            self.lc_i[w.floor_index] = (w.length, w.crc_seed, w.value_start, w.value_mask, w.value_sign_bit,
                                        w.counter_start, w.status_start, w.range_raw)
            self.lc_scale[w.floor_index] = w.scale
        for can_id, t in codec.truth_wire().items():
            first = 0 if t.is_drift else n_floors
            # a force frame without its ground field is one field short
            fields = t.fields if t.is_drift or t.ground is None else (*t.fields, t.ground)
            if len(fields) != (n_floors if t.is_drift else n_dampers + 1):
                raise ConfigError(f"truth frame {can_id:#x}: {len(fields)} fields for a rig of {n_floors} floors and "
                                  f"{n_dampers} dampers; give the DBC one signal per story (drift) or per damper "
                                  "and the ground (force)")
            self.kind_by_id[can_id] = K_DRIFT if t.is_drift else K_FORCE
            for k, (start, mask, sign, scale) in enumerate(fields):
                self.tr_i[first + k] = (start, mask, sign)
                self.tr_scale[first + k] = scale
            if t.is_drift:
                self.tr_meta[TM_DRIFT_LEN], self.tr_meta[TM_DRIFT_CTR_START] = t.length, t.counter_start
            else:
                self.tr_meta[TM_FORCE_LEN], self.tr_meta[TM_FORCE_CTR_START] = t.length, t.counter_start
        for can_id, (d, mask, v_max_raw) in codec.command_ranges().items():
            self.kind_by_id[can_id], self.row_by_id[can_id] = K_COMMAND, d
            self.cmd_i[d] = (mask, v_max_raw)
        status_id, state, flags, hb_id, hb_state, hb_faults = codec.status_wire()
        self.kind_by_id[status_id], self.kind_by_id[hb_id] = K_STATUS, K_HEARTBEAT
        self.status_i[:] = (state, flags, hb_state, hb_faults, len(PLANT_STATES), len(HEARTBEAT_STATES))
        unread = [f"{i:#x}" for i in codec.frame_checks() if self.kind_by_id[i] == K_UNKNOWN]
        if unread:  # pragma: no cover - a frame kind RigCodec.decode learnt and this table did not
            raise ConfigError(f"frames {', '.join(unread)}: RigCodec decodes them and drivers.frame_kernel does not")


@nb.njit(inline="always")
def _word(rec: np.ndarray, base: int, length: int) -> Int64:
    """The first length (<= 8) data bytes of a record, little-endian, as an int64 (fields never reach bit 63)."""
    value: Int64 = 0
    for j in range(length):
        value |= np.int64(rec[base + 16 + j]) << (8 * j)
    return value


@nb.njit(inline="always")
def _signed(value: Int64, start: int, mask: int, sign: int) -> Int64:
    raw = (value >> start) & mask
    return raw - ((raw & sign) << 1)


@nb.njit(cache=True)
def accept_records(rec: np.ndarray, start: int, n: int, tick: int, t: np.ndarray) -> None:
    """Apply frames start..n-1 of the ring rec (a RecordRing's array: frame k at slot k mod its power-of-two
    capacity) to the state in table t, in order: each one accepted or counted as rejected by reason."""
    kind_by_id, row_by_id = i64_1(t, T_KIND), i64_1(t, T_ROW)
    len_by_id, crc_by_id = i64_1(t, T_LEN), i64_1(t, T_CRC_SEED)
    ints, rejected, crc_table = i64_1(t, T_INTS), i64_1(t, T_REJECTED), u8_1(t, T_CRC)
    mask = rec.shape[0] // RECORD_SIZE - 1
    for k in range(start, n):
        base = (k & mask) * RECORD_SIZE
        word = np.int64(rec[base]) | np.int64(rec[base + 1]) << 8 | np.int64(rec[base + 2]) << 16 | \
            np.int64(rec[base + 3]) << 24
        ints[FRAMES] += 1
        if word & 0x20000000:  # an error frame: its class bits for the bus health
            rejected[R_ERROR_FRAME] += 1
            if ints[ERR_FRAMES] < ERR_KEEP:
                i64_1(t, T_ERR_CLASS)[ints[ERR_FRAMES]] = word & 0x1FFFFFFF
            ints[ERR_FRAMES] += 1
            continue
        can_id = word & 0x1FFFFFFF
        if word & 0x80000000 or can_id >= 2048 or kind_by_id[can_id] == K_UNKNOWN:
            rejected[R_UNKNOWN_ID] += 1
            continue
        length = len_by_id[can_id]
        if word & 0x40000000 or np.int64(rec[base + 4]) != length or np.int64(rec[base + 5]) != length:
            rejected[R_DLC] += 1  # a remote frame, or not the DBC's length
            continue
        crc = crc_by_id[can_id]
        if crc >= 0:
            for j in range(length):  # over the crc byte too: a good frame ends on CRC_RESIDUE
                crc = crc_table[crc ^ rec[base + 16 + j]]
            if crc != CRC_RESIDUE:
                rejected[R_CHECKSUM] += 1
                continue
        reason = _apply(rec, base, length, kind_by_id[can_id], row_by_id[can_id], tick, t, ints)
        if reason >= 0:
            rejected[reason] += 1


@nb.njit(inline="always")
def _apply(rec: np.ndarray, base: int, length: int, kind: int, row: int, tick: int, t: np.ndarray,
           ints: np.ndarray) -> Int64:
    """A frame that passed the id, DLC and crc checks, applied by kind; -1, or the reason it is refused."""
    value = _word(rec, base, length)
    if kind == K_ACCEL:
        raw = _node_raw(value, i64_2(t, T_ACC_I), row, i64_1(t, T_COUNTER), i64_1(t, T_LOST), ints[MAX_STEP])
        if raw <= REFUSED:
            return REFUSED - raw
        f64_1(t, T_ACCEL)[row] = raw * f64_1(t, T_ACC_SCALE)[row]
        i64_1(t, T_LAST_TICK)[row] = tick
        u8_1(t, T_FRESH)[row] = 1
        return -1
    if kind == K_LOAD_CELL:
        raw = _node_raw(value, i64_2(t, T_LC_I), row, i64_1(t, T_FORCE_COUNTER), i64_1(t, T_FORCE_LOST),
                        ints[MAX_STEP])
        if raw <= REFUSED:
            return REFUSED - raw
        f64_1(t, T_FORCE)[row] = raw * f64_1(t, T_LC_SCALE)[row]
        i64_1(t, T_FORCE_LAST_TICK)[row] = tick
        return -1
    if kind == K_DRIFT or kind == K_FORCE:
        tr_meta = i64_1(t, T_TR_META)
        drift = kind == K_DRIFT
        counter = (value >> (tr_meta[TM_DRIFT_CTR_START] if drift else tr_meta[TM_FORCE_CTR_START])) & 0xFF
        ts = rec[base + 8:base + 16].view(np.float64)[0]
        _truth_part(t, drift, value, counter, ts, i64_2(t, T_TR_I), f64_1(t, T_TR_SCALE),
                    f64_1(t, T_ACCEL).shape[0], ints)
        return -1
    if kind == K_COMMAND:  # another node's command: checked, not used
        cmd_i = i64_2(t, T_CMD_I)
        return R_RANGE if value & cmd_i[row, 0] > cmd_i[row, 1] else -1
    s = i64_1(t, T_STATUS_I)
    plant = kind == K_STATUS
    code = (value >> (s[S_PLANT_STATE] if plant else s[S_HB_STATE])) & 0xFF
    if code >= (s[S_N_PLANT] if plant else s[S_N_HB]):
        return R_RANGE
    ts = rec[base + 8:base + 16].view(np.float64)[0]
    if plant:
        ints[PLANT_TICK], ints[PLANT_STATE] = value & 0xFFFFFFFF, code
        ints[PLANT_FLAGS] = (value >> s[S_PLANT_FLAGS]) & 0xFF
        ints[PLANT_VERSION] += 1
        f64_1(t, T_SCALARS)[PLANT_TS] = ts
    else:
        ints[HB_TICK], ints[HB_STATE] = value & 0xFFFFFFFF, code
        ints[HB_FAULTS] = (value >> s[S_HB_FAULTS]) & 0xFF
        ints[HB_VERSION] += 1
        f64_1(t, T_SCALARS)[HB_TS] = ts
    return -1


@nb.njit(inline="always")
def _node_raw(value: Int64, lay: np.ndarray, row: int, counter_of: np.ndarray, lost: np.ndarray,
              max_step: int) -> Int64:
    """A sensor node's frame (an accelerometer's or a load cell's, layout row of lay): its raw value with the
    node's counter and lost count advanced, or REFUSED - reason (range: nothing changed; counter: a repeat or a
    jump, and the node resynchronises on it)."""
    raw = _signed(value, lay[row, 2], lay[row, 3], lay[row, 4])
    status = (value >> lay[row, 6]) & 0xFF
    if status & STATUS_SATURATED or raw > lay[row, 7] or raw < -lay[row, 7]:
        return REFUSED - R_RANGE
    counter = (value >> lay[row, 5]) & 0xFF
    last = counter_of[row]
    counter_of[row] = counter
    if last >= 0:
        step = (counter - last) & 0xFF
        if step == 0 or step > max_step:
            return REFUSED - R_COUNTER
        lost[row] += step - 1
    return raw


@nb.njit(cache=True)
def read_records(rec: np.ndarray, ctr: np.ndarray, tick: int, t: np.ndarray) -> None:
    """A tick's read in one call: no floor fresh yet, then every frame waiting in the ring (rec, ctr: a
    RecordRing) applied (accept_records) and consumed."""
    fresh = u8_1(t, T_FRESH)
    for i in range(fresh.shape[0]):
        fresh[i] = 0
    head = ctr[HEAD]
    accept_records(rec, ctr[TAIL], head, tick, t)
    ctr[TAIL] = head


@nb.njit(inline="always")
def _truth_part(t: np.ndarray, drift: bool, value: Int64, counter: int, ts: float, tr_i: np.ndarray,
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

__all__ = ["NEVER", "CommandTables", "SensorTables", "accept_records", "encode_commands", "read_records"]
