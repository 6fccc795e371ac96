"""How much of the CAN bus a rig's traffic takes: worst-case frame lengths (bit stuffing) at the configured bitrate.

Why worst case: the loop's deadline is a hard 1 ms, and a bus that is fine on average but full when the
payloads happen to stuff badly delays the command frames exactly when it matters. The budget is the sum
over the rig's frames of (worst-case frame time x frames per second), against ``[bus] max_load_percent``
(default 80 %: the rest is arbitration slack, error frames and retransmissions).

Frame lengths (11-bit identifiers; ``n`` payload bytes):

- classic CAN: ``34 + 8n`` bits between SOF and the CRC are subject to stuffing (one stuff bit after
  five equal bits, worst case one per four bits after the first), then CRC delimiter, ACK, EOF and the
  3-bit intermission: ``47 + 8n + floor((34 + 8n - 1) / 4)`` bits (Davis et al., Real-Time Systems
  35, 2007); 135 bits for 8 bytes.
- CAN FD with bit-rate switch (ISO 11898-1:2015): the arbitration phase (SOF, id, RRS, IDE, FDF, res,
  BRS: 17 bits, up to 4 stuff bits) and the end (CRC delimiter, ACK, ACK delimiter, EOF, intermission:
  13 bits) run at the nominal bitrate; ESI, DLC and the data (``5 + 8n`` bits, dynamically stuffed), the
  stuff count (4 bits), the CRC (17 bits up to 16 bytes, 21 above) and its fixed stuff bits (one per 4
  bits: 6 or 7) run at the data bitrate. The payload is padded to the next FD length (12, 16, 20, 24, 32,
  48, 64). Without bit-rate switch everything runs at the nominal bitrate.

The frames counted are those the rig config puts on the bus: one accelerometer frame per floor, one
command frame per damper and one load-cell force frame per damper that has ``force_can_id``, the heartbeat, and the
software plant's status and truth frames (a simulation puts them on the same bus, and a rig that fits
them fits its real traffic too). Periods come from the DBC's ``GenMsgCycleTime``; the per-tick frames'
cycle time must equal the rig's control period (and the heartbeat's ``heartbeat_every_ticks`` of it),
so the DBC and the rig config cannot disagree about the rate silently.

``python -m drivers.cli_bus_load configs/rig.toml`` prints the table.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

from core.errors import ConfigError
from drivers.dbc import load_dbc

if TYPE_CHECKING:  # drivers.rig_config checks a rig's bus load with this module
    from cantools.database.can import Message

    from drivers.rig_config import RigConfig

#: payload lengths a CAN FD frame can carry
FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)
DEFAULT_MAX_LOAD_PERCENT = 80.0


def classic_bits(n_bytes: int) -> int:
    """Worst-case length in bits of a classic CAN data frame with an 11-bit id, intermission included."""
    if not 0 <= n_bytes <= 8:
        raise ValueError(f"a classic CAN frame carries 0..8 bytes, not {n_bytes}")
    stuffed = 34 + 8 * n_bytes
    return stuffed + 13 + (stuffed - 1) // 4


def fd_length(n_bytes: int) -> int:
    """The FD payload length a frame of n_bytes is sent with (padded to the next valid DLC)."""
    for length in FD_LENGTHS:
        if length >= n_bytes:
            return length
    raise ValueError(f"a CAN FD frame carries at most 64 bytes, not {n_bytes}")


def fd_bits(n_bytes: int) -> tuple[int, int]:
    """(nominal-rate bits, data-rate bits) of a worst-case CAN FD frame with an 11-bit id and bit-rate switch."""
    n = fd_length(n_bytes)
    arbitration, end = 17, 13
    dynamic = arbitration + 5 + 8 * n  # SOF .. last data bit: dynamically stuffed
    stuff_total = (dynamic - 1) // 4
    stuff_arbitration = (arbitration - 1) // 4
    crc = 17 if n <= 16 else 21
    fixed_stuff = math.ceil((4 + crc) / 4)
    data = 5 + 8 * n + (stuff_total - stuff_arbitration) + 4 + crc + fixed_stuff
    return arbitration + stuff_arbitration + end, data


@dataclass(frozen=True)
class BusTiming:
    """What the frame times depend on: nominal (arbitration) bitrate and, for CAN FD, the data bitrate."""

    bitrate: int
    fd: bool = False
    data_bitrate: int | None = None  # CAN FD data phase; None or == bitrate: no bit-rate switch

    def frame_s(self, n_bytes: int) -> float:
        """Worst-case time on the wire of one frame."""
        if not self.fd:
            return classic_bits(n_bytes) / self.bitrate
        nominal, data = fd_bits(n_bytes)
        return nominal / self.bitrate + data / (self.data_bitrate or self.bitrate)

    def describe(self) -> str:
        if not self.fd:
            return f"classic CAN at {self.bitrate / 1e6:g} Mbit/s"
        brs = f", data {self.data_bitrate / 1e6:g} Mbit/s (BRS)" if self.data_bitrate else " (no BRS)"
        return f"CAN FD, nominal {self.bitrate / 1e6:g} Mbit/s{brs}"


@dataclass(frozen=True)
class FrameLoad:
    name: str
    can_id: int
    n_bytes: int
    rate_hz: float
    frame_us: float

    @property
    def share(self) -> float:
        """Fraction of the bus time this frame takes."""
        return self.rate_hz * self.frame_us * 1e-6


@dataclass(frozen=True)
class BusLoad:
    timing: BusTiming
    frames: tuple[FrameLoad, ...]

    @property
    def fraction(self) -> float:
        return sum(f.share for f in self.frames)

    @property
    def frames_per_s(self) -> float:
        return sum(f.rate_hz for f in self.frames)

    def table(self) -> str:
        lines = [f"{self.timing.describe()}: {self.fraction:.1%} worst case, {self.frames_per_s:,.0f} frames/s",
                 f"  {'frame':<18} {'id':>5} {'bytes':>5} {'rate Hz':>8} {'us':>7} {'share':>7}"]
        lines += [f"  {f.name:<18} {f.can_id:#5x} {f.n_bytes:>5} {f.rate_hz:>8g} {f.frame_us:>7.1f} {f.share:>7.1%}"
                  for f in self.frames]
        return "\n".join(lines)


def bus_load(frames: list[tuple[str, int, int, float]], timing: BusTiming) -> BusLoad:
    """frames: (name, can_id, payload bytes, rate in Hz)."""
    return BusLoad(timing, tuple(FrameLoad(name, can_id, n, rate, timing.frame_s(n) * 1e6)
                                 for name, can_id, n, rate in frames))


def rig_frames(rig: RigConfig, where: str = "rig config") -> list[tuple[str, int, int, float]]:
    """The frames a rig config puts on the bus, with their DBC lengths and rates (checked against the rig)."""
    db = load_dbc(rig.dbc_path)
    period_ms = 1000.0 / rig.rate_hz
    names = [n.message_name for n in rig.floors]
    for d in rig.dampers:
        names.append(d.message_name)
        if d.force_can_id is not None:  # the damper's load cell is on this rig's bus (rig config, [[dampers]])
            names.append(d.force_message_name)
    names += ["SIM_TRUTH_DRIFT", "SIM_TRUTH_FORCE"]
    out: list[tuple[str, int, int, float]] = []
    for name in names:
        msg = db.get_message_by_name(name)
        _check_cycle(msg, period_ms, f"{where}: [bus].rate_hz={rig.rate_hz}", rig)
        out.append((name, msg.frame_id, msg.length, rig.rate_hz))
    hb = db.get_message_by_name("RUNTIME_HEARTBEAT")
    hb_ms = period_ms * rig.heartbeat_every_ticks
    _check_cycle(hb, hb_ms, f"{where}: [bus].heartbeat_every_ticks={rig.heartbeat_every_ticks}", rig)
    out.append((hb.name, hb.frame_id, hb.length, 1000.0 / hb_ms))
    status = db.get_message_by_name("SIM_PLANT_STATUS")
    if not status.cycle_time:
        raise ConfigError(f"{where}: {status.name} has no GenMsgCycleTime in {rig.dbc_path}; add one")
    out.append((status.name, status.frame_id, status.length, 1000.0 / status.cycle_time))
    return out


def _check_cycle(msg: Message, expected_ms: float, what: str, rig: RigConfig) -> None:
    cycle = msg.cycle_time
    if not cycle:
        raise ConfigError(f"{rig.dbc_path}: {msg.name} has no GenMsgCycleTime; the bus load "
                          "is computed from it (BA_ \"GenMsgCycleTime\" BO_ <id> <ms>;)")
    if not math.isclose(cycle, expected_ms, rel_tol=1e-9):
        raise ConfigError(f"{what} sends {msg.name} every {expected_ms:g} ms but {rig.dbc_path.name} "
                          f"says GenMsgCycleTime {cycle} ms; edit one of them so they match")


def rig_timing(rig: RigConfig) -> BusTiming:
    return BusTiming(rig.bitrate, bool(rig.fd), rig.data_bitrate)


def rig_bus_load(rig: RigConfig, where: str = "rig config") -> BusLoad:
    return bus_load(rig_frames(rig, where), rig_timing(rig))


def check_rig_bus_load(rig: RigConfig, where: str = "rig config") -> BusLoad:
    """The rig's worst-case load; ConfigError when it is above ``[bus] max_load_percent``."""
    load = rig_bus_load(rig, where)
    limit = rig.max_load_percent
    if load.fraction * 100 > limit:
        top = sorted(load.frames, key=lambda f: -f.share)[:3]
        raise ConfigError(f"{where}: [bus] worst-case load {load.fraction:.1%} of {load.timing.describe()} is above "
                          f"max_load_percent = {limit:g} ({load.frames_per_s:,.0f} frames/s; largest: "
                          + ", ".join(f"{f.name} {f.share:.1%}" for f in top)
                          + "); use CAN FD with bit-rate switch (fd = true, data_bitrate), a higher bitrate, "
                          "or lower frame rates (see docs/CAN_BUS.md)")
    return load
