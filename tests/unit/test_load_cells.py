"""The dampers' load cells on the bus: the frame against cantools, the rig config's keys, the FD interface check.

cantools (the DBC read by a standard tool) is the oracle of the codec's load-cell frames; the frames a lockstep
run actually puts on the bus are decoded by it too, and counted against the bus-load table.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from core.errors import BusError, ConfigError, DeployRejected, FrameError
from drivers import bus as bus_module
from drivers.bus import check_fd_mtu, open_bus
from drivers.bus_load import rig_bus_load
from drivers.codec import STATUS_SATURATED, ForceFrame, RigCodec
from drivers.dbc import load_dbc
from drivers.rig_config import CONFIG_DIR, load_rig


def _variant(tmp_path: Path, name: str, **edits: str) -> Path:
    text = (CONFIG_DIR / name).read_text()
    text = text.replace('dbc = "quakeloop.dbc"', f'dbc = "{CONFIG_DIR / "quakeloop.dbc"}"')
    system = "mimo" if "mimo" in name else "miso"
    text = text.replace(f'system = "{system}"', f'system = "{CONFIG_DIR / "systems" / (system + ".toml")}"')
    for old, new in edits.items():
        assert old in text, old
        text = text.replace(old, new, 1)
    out = tmp_path / name
    out.write_text(text)
    return out


@pytest.mark.parametrize("rig_file", ["rig.toml", "rig_mimo.toml"])
def test_force_frames_decode_with_cantools_and_saturate_like_an_accelerometer(rig_file: str) -> None:
    rig = load_rig(CONFIG_DIR / rig_file)
    codec, db = RigCodec(rig), load_dbc(rig.dbc_path)
    assert codec.force_ids == tuple(d.force_can_id for d in rig.dampers)
    rng = np.random.default_rng(15)
    for _ in range(500):
        d = int(rng.integers(rig.n_dampers))
        force, counter = float(rng.uniform(-49_999, 49_999)), int(rng.integers(0, 1 << 16))
        msg = codec.encode_force(d, force, counter)
        assert msg.is_fd and msg.bitrate_switch and msg.dlc == 6  # the rig says fd with a 5 Mbit/s data phase
        ref = db.decode_message(msg.arbitration_id, msg.data, decode_choices=False)
        assert db.get_message_by_frame_id(msg.arbitration_id).name == f"DAMPER_FORCE_{rig.dampers[d].name}"
        assert ref["counter"] == counter & 0xFF and ref["status"] == 0
        assert ref["force_N"] == pytest.approx(force, abs=0.005 + 1e-9)
        frame = codec.decode(msg)
        assert isinstance(frame, ForceFrame) and frame.damper_index == d
        assert frame.force_N == pytest.approx(ref["force_N"], abs=1e-9) == codec.quantize_force(d, force)
    beyond = codec.encode_force(0, 60_000.0, 1)  # the load cell saturates: status bit0, the reader refuses it
    assert db.decode_message(beyond.arbitration_id, beyond.data)["status"] == STATUS_SATURATED
    with pytest.raises(FrameError, match=r"DAMPER_FORCE_A: 50000.00 N .* beyond the load cell's range") as exc:
        codec.decode(beyond)
    assert exc.value.reason == "range"  # type: ignore[attr-defined]
    with pytest.raises(FrameError, match="NaN"):
        codec.encode_force(0, float("nan"), 1)


def test_a_classic_rig_sends_classic_frames(tmp_path: Path) -> None:
    rig = load_rig(_variant(tmp_path, "rig.toml", **{"fd = true": "fd = false",
                                                      "data_bitrate = 5_000_000": "# classic",
                                                      "max_load_percent = 80": "max_load_percent = 90"}))
    msg = RigCodec(rig).encode_force(0, 1234.5, 3)
    assert not msg.is_fd and not msg.bitrate_switch and RigCodec(rig).decode(msg).force_N == pytest.approx(1234.5)


@pytest.mark.parametrize(("edit", "message"), [
    ({"force_range_N = 50000.0": "force_range_N = 60000.0"}, r"dampers\[0\].force_range_N=60000 exceeds what "
                                                              r"quakeloop.dbc DAMPER_FORCE_A.force_N carries"),
    ({"force_scale_N_per_lsb = 0.01": "force_scale_N_per_lsb = 0.1"}, r"dampers\[0\].force_can_id scale 0.1 but "
                                                                      r"quakeloop.dbc DAMPER_FORCE_A.force_N"),
    ({"force_can_id = 0x128": "force_can_id = 0x129"}, r"dampers\[0\].force_can_id can_id=0x129 but quakeloop.dbc "
                                                       r"defines DAMPER_FORCE_A at 0x128"),
    ({"force_can_id = 0x128": "force_can_id = 0x120"}, r"dampers\[0\].force_can_id=0x120 is also used by "
                                                       r"floors\[0\].can_id"),
    ({"force_can_id = 0x128": "force_range_N_typo = 1"}, r"unknown key\(s\) \['force_range_N_typo'\]"),
    ({"force_can_id = 0x128": ""}, r"force_scale_N_per_lsb / force_range_N describe a load cell: give its frame id"),
])
def test_load_cell_keys_are_checked_naming_the_key(tmp_path: Path, edit: dict, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        load_rig(_variant(tmp_path, "rig.toml", **edit))


def test_an_fd_rig_on_a_classic_interface_is_refused_with_the_fix(tmp_path: Path, monkeypatch) -> None:
    (tmp_path / "vcan7").mkdir()
    monkeypatch.setattr(bus_module, "NET_DIR", tmp_path)
    (tmp_path / "vcan7" / "mtu").write_text("16\n")
    with pytest.raises(BusError, match=r"fd = true but the interface's MTU is 16 .*ip link set vcan7 mtu 72"):
        check_fd_mtu("vcan7")
    (tmp_path / "vcan7" / "mtu").write_text("72\n")
    check_fd_mtu("vcan7")


def test_a_baseline_law_is_refused_by_deploy_naming_the_way_to_run_it(tmp_path: Path) -> None:
    from runtime.cli_deploy import load_fis_file

    for spec in ("clipped-optimal", "skyhook", str(CONFIG_DIR / "controllers" / "clipped_optimal_miso.toml")):
        with pytest.raises(DeployRejected, match=r"deploy sends FIS files only .* `quakeloop run --controller"):
            load_fis_file(spec)


def test_what_a_lockstep_run_sends_is_the_bus_load_table_and_cantools_decodes_it(tmp_path: Path) -> None:
    """Every frame of a short lockstep run with clipped-optimal (MIMO), seen from a third node: CAN FD with
    bit-rate switch, each id as often as the bus-load table says, each decoded by cantools, and the load cells'
    forces the plant's truth forces of the same tick (to their 0.01 N / 0.1 N steps)."""
    from runtime.cli_run import RunOptions, run_hil

    rig = load_rig(CONFIG_DIR / "rig_mimo.toml")
    db = load_dbc(rig.dbc_path)
    channel = f"virtual:sent-{tmp_path.name}"
    peer = open_bus(channel)
    n_ticks = 301
    try:
        opts = RunOptions(rig=str(CONFIG_DIR / "rig_mimo.toml"), bus=channel, controller="clipped-optimal",
                          lockstep=True, duration_s=(n_ticks - 1) / 1000, record_dir="", quiet=True,
                          lockstep_timeout_s=10.0)
        result = run_hil(opts, out=lambda _line: None)
        frames = peer.drain()
    finally:
        peer.shutdown()
    assert result.summary["ticks"] == n_ticks
    by_id: dict[int, list] = {}
    for msg in frames:
        by_id.setdefault(msg.arbitration_id, []).append(msg)
        assert msg.is_fd and msg.bitrate_switch, msg
        db.decode_message(msg.arbitration_id, msg.data)  # raises on anything the DBC does not describe
    table = rig_bus_load(rig)
    per_tick = {f.can_id for f in table.frames if f.rate_hz == rig.rate_hz}
    assert per_tick == {i for i, m in by_id.items() if len(m) >= n_ticks}
    for f in table.frames:
        if f.rate_hz == rig.rate_hz:
            assert len(by_id[f.can_id]) == n_ticks, f.name
        assert all(m.dlc == f.n_bytes for m in by_id.get(f.can_id, [])), f.name
    assert len(by_id[rig.heartbeat_id]) >= n_ticks // rig.heartbeat_every_ticks
    truth = [db.decode_message(rig.truth_force_id, m.data) for m in by_id[rig.truth_force_id]]
    for node in rig.dampers:
        cell = [db.decode_message(node.force_can_id, m.data) for m in by_id[node.force_can_id]]
        assert [c["counter"] for c in cell] == [k & 0xFF for k in range(n_ticks)]
        got = np.array([c["force_N"] for c in cell])
        want = np.array([t[f"force_{node.name}_N"] for t in truth])
        assert np.abs(got).max() > 10 and np.max(np.abs(got - want)) <= 0.05 + 0.005 + 1e-9
