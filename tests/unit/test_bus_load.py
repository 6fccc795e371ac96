"""The CAN bus budget: worst-case frame lengths, the shipped rig configs' load, and refusal above the limit.

The frame-length oracle is a bit-level model written here: classic frames built bit by bit (with their
own CRC-15) and CAN FD frames' dynamically stuffed part, stuffed by a plain stuffer, over adversarial
payloads (each data bit chosen to prolong the current run: the most stuff bits a payload can cause) and
random ones. No frame may be longer than the budget assumes, and the adversarial one comes within a few
bits of it (so the bound is not loose).
"""

from __future__ import annotations

import random
from pathlib import Path

import pytest

from core.errors import ConfigError
from drivers.bus_load import BusTiming, bus_load, classic_bits, fd_bits, rig_bus_load
from drivers.rig_config import CONFIG_DIR, load_rig

INTERMISSION, TAIL = 3, 1 + 1 + 1 + 7  # CRC delimiter, ACK slot, ACK delimiter, EOF


def _bits(value: int, n: int) -> list[int]:
    return [(value >> (n - 1 - i)) & 1 for i in range(n)]


def _crc15(bits: list[int]) -> int:
    crc = 0
    for b in bits:
        nxt = b ^ ((crc >> 14) & 1)
        crc = (crc << 1) & 0x7FFF
        if nxt:
            crc ^= 0x4599
    return crc


def _stuff_count(bits: list[int]) -> int:
    """Stuff bits a transmitter inserts into bits: after 5 equal bits (stuff bits count toward the next run)."""
    count, run, last = 0, 0, None
    for b in bits:
        run = run + 1 if b == last else 1
        last = b
        if run == 5:
            count += 1
            last, run = 1 - b, 1
    return count


def _greedy_payload(header: list[int], n_bytes: int) -> list[int]:
    """Data bits that each extend the current run of the stuffed stream: the adversarial payload."""
    run, last = 0, None
    out: list[int] = []
    for i in range(len(header) + 8 * n_bytes):
        b = header[i] if i < len(header) else (last if last is not None else 0)
        if i >= len(header):
            out.append(b)
        run = run + 1 if b == last else 1
        last = b
        if run == 5:
            last, run = 1 - b, 1
    return out


def _classic_frame_bits(can_id: int, payload_bits: list[int]) -> int:
    n = len(payload_bits) // 8
    head = [0] + _bits(can_id, 11) + [0, 0, 0] + _bits(n, 4)  # SOF, id, RTR, IDE, r0, DLC
    body = head + payload_bits
    stuffed = body + _bits(_crc15(body), 15)
    return len(stuffed) + _stuff_count(stuffed) + TAIL + INTERMISSION


@pytest.mark.parametrize("n_bytes", range(9))
def test_no_classic_frame_is_longer_than_the_budget_and_the_worst_is_close(n_bytes):
    rng = random.Random(n_bytes)
    worst = 0
    for can_id in range(0x800):  # every id, the adversarial payload (its CRC then falls where it falls)
        head = [0] + _bits(can_id, 11) + [0, 0, 0] + _bits(n_bytes, 4)
        worst = max(worst, _classic_frame_bits(can_id, _greedy_payload(head, n_bytes)))
    for _ in range(300):
        can_id = rng.randrange(0x800)
        worst = max(worst, _classic_frame_bits(can_id, [rng.getrandbits(1) for _ in range(8 * n_bytes)]))
    assert worst <= classic_bits(n_bytes)
    assert worst >= classic_bits(n_bytes) - 4, (worst, classic_bits(n_bytes))  # the bound is tight


def test_published_classic_figures():
    """Davis et al. (2007): 135 bits for 8 bytes and 55 for none, worst case, 11-bit id, intermission included."""
    assert (classic_bits(8), classic_bits(0)) == (135, 55)


@pytest.mark.parametrize("n_bytes", [0, 5, 6, 8, 12, 16, 20, 64])
def test_no_fd_frame_stuffs_more_than_the_budget(n_bytes):
    """SOF .. last data bit are dynamically stuffed in CAN FD; after that the stuff count and CRC have fixed stuff
    bits (exactly one per 4 bits), so the dynamic stuffing is where the worst case lives."""
    nominal, data = fd_bits(n_bytes)
    for can_id in (0x000, 0x120, 0x7FF):
        head = [0] + _bits(can_id, 11) + [0, 0, 1, 0, 1] + [0] + _bits(min(n_bytes, 15), 4)  # ..FDF res BRS ESI DLC
        dyn = head + _greedy_payload(head, n_bytes)
        crc_bits = 17 if n_bytes <= 16 else 21
        fixed = 4 + crc_bits + (4 + crc_bits + 3) // 4
        total = len(dyn) + _stuff_count(dyn) + fixed + TAIL + INTERMISSION
        assert total <= nominal + data, (can_id, total, nominal + data)


def test_fd_with_bit_rate_switch_is_shorter_than_classic_and_padding_counts():
    t_classic, t_fd = BusTiming(1_000_000), BusTiming(1_000_000, True, 5_000_000)
    assert t_fd.frame_s(8) < 0.5 * t_classic.frame_s(8)
    assert fd_bits(9) == fd_bits(12)  # 9 bytes go out as a 12-byte FD frame
    assert BusTiming(1_000_000, True).frame_s(8) > t_classic.frame_s(8)  # FD without BRS: longer CRC, no gain


def test_the_shipped_rig_configs_fit_their_bus_with_the_force_frames():
    for name in ("rig.toml", "rig_mimo.toml"):
        rig = load_rig(CONFIG_DIR / name)
        load = rig_bus_load(rig)
        names = {f.name for f in load.frames}
        assert {f"DAMPER_FORCE_{d.name}" for d in rig.dampers} <= names, names
        assert {"SIM_TRUTH_DRIFT", "SIM_TRUTH_FORCE", "RUNTIME_HEARTBEAT"} <= names
        assert load.fraction * 100 <= rig.max_load_percent


def test_the_same_traffic_on_classic_can_does_not_fit():
    rig = load_rig(CONFIG_DIR / "rig_mimo.toml")
    frames = [(f.name, f.can_id, f.n_bytes, f.rate_hz) for f in rig_bus_load(rig).frames]
    assert bus_load(frames, BusTiming(1_000_000)).fraction > 1.0


def _rig_variant(tmp_path: Path, name: str, **edits: str) -> Path:
    text = (CONFIG_DIR / name).read_text()
    text = text.replace('dbc = "quakeloop.dbc"', f'dbc = "{CONFIG_DIR / "quakeloop.dbc"}"')
    system = "mimo" if "mimo" in name else "miso"
    text = text.replace(f'system = "{system}"', f'system = "{CONFIG_DIR / "systems" / (system + ".toml")}"')
    for old, new in edits.items():
        assert old in text, old
        text = text.replace(old, new)
    out = tmp_path / name
    out.write_text(text)
    return out


def test_a_rig_config_on_classic_can_is_refused_naming_the_load_and_the_fix(tmp_path):
    path = _rig_variant(tmp_path, "rig_mimo.toml", **{"fd = true": "fd = false",
                                                      "data_bitrate = 5_000_000": "# no data phase"})
    with pytest.raises(ConfigError, match=r"worst-case load 10\d\.\d% of classic CAN at 1 Mbit/s is above "
                                          r"max_load_percent = 80.*CAN FD"):
        load_rig(path)


def test_the_limit_is_a_config_key(tmp_path):
    path = _rig_variant(tmp_path, "rig_mimo.toml", **{"max_load_percent = 80": "max_load_percent = 40"})
    with pytest.raises(ConfigError, match="max_load_percent = 40"):
        load_rig(path)
    with pytest.raises(ConfigError, match="max_load_percent"):
        load_rig(_rig_variant(tmp_path, "rig.toml", **{"max_load_percent = 80": "max_load_percent = 180"}))


def test_a_rate_that_disagrees_with_the_dbc_cycle_time_is_refused(tmp_path):
    path = _rig_variant(tmp_path, "rig.toml", **{"heartbeat_every_ticks = 10": "heartbeat_every_ticks = 20"})
    with pytest.raises(ConfigError, match="heartbeat_every_ticks=20 sends RUNTIME_HEARTBEAT every 20 ms but "
                                          "quakeloop.dbc says GenMsgCycleTime 10 ms"):
        load_rig(path)


def test_a_data_bitrate_without_fd_is_refused(tmp_path):
    path = _rig_variant(tmp_path, "rig.toml", **{"fd = true": "fd = false"})
    with pytest.raises(ConfigError, match="only CAN FD has a data bitrate"):
        load_rig(path)


def test_the_load_cell_frame_is_what_classic_can_cannot_carry(tmp_path):
    """MISO on classic CAN at 1 Mbit/s: refused with damper A's load cell on the bus, accepted without it (the
    table counts exactly the frames the rig config sends)."""
    classic = {"fd = true": "fd = false", "data_bitrate = 5_000_000": "# no data phase"}
    with pytest.raises(ConfigError, match=r"worst-case load 8\d\.\d% of classic CAN at 1 Mbit/s is above "
                                          r"max_load_percent = 80"):
        load_rig(_rig_variant(tmp_path, "rig.toml", **classic))
    no_cell = {"force_can_id = 0x128": "", "force_scale_N_per_lsb = 0.01": "", "force_range_N = 50000.0": ""}
    rig = load_rig(_rig_variant(tmp_path, "rig.toml", **classic, **no_cell))
    load = rig_bus_load(rig)
    assert "DAMPER_FORCE_A" not in {f.name for f in load.frames} and rig.load_cells == ()
    assert 0.70 < load.fraction < 0.80
