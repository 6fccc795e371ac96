"""drivers.rig_config: the default rigs load, and every broken key is named in the error."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from core.errors import ConfigError
from drivers.rig_config import CONFIG_DIR, load_rig


def _write_variant(tmp_path: Path, old: str, new: str, name: str = "rig.toml") -> Path:
    """A copy of configs/rig.toml with one edit, next to copies of the DBC and systems it refers to."""
    text = (CONFIG_DIR / "rig.toml").read_text()
    assert old in text, old
    out = tmp_path / name
    out.write_text(text.replace(old, new, 1))
    (tmp_path / "quakeloop.dbc").write_text((CONFIG_DIR / "quakeloop.dbc").read_text())
    (tmp_path / "systems").symlink_to(CONFIG_DIR / "systems")
    return out


def test_default_rig_matches_the_brief(rig) -> None:
    assert rig.can_channel == "vcan0" and rig.rate_hz == 1000 and rig.bitrate == 1_000_000
    assert rig.system == "miso" and rig.damper_names == ("A",)
    assert [f.floor for f in rig.floors] == [1, 2, 3]
    assert rig.dampers[0].v_max_V == 1.2
    assert rig.runtime.safe_state in ("passive-off", "passive-on", "hold-ramp")
    assert rig.path == CONFIG_DIR / "rig.toml" and rig.dt_s == pytest.approx(0.001)
    assert isinstance(rig.deploy, dict)


def test_mimo_rig_has_damper_b(rig_mimo) -> None:
    assert rig_mimo.system == "mimo" and rig_mimo.damper_names == ("A", "B")
    assert rig_mimo.dampers[1].can_id == 0x111


@pytest.mark.parametrize(("old", "new", "needle"), [
    ('channel = "vcan0"', "channel = 5", "[bus].channel"),
    ("can_id = 0x120 ", "can_id = 0x125 ", "floors[0] can_id=0x125"),
    ("can_id = 0x121", "can_id = 0x120", "is also used by"),
    ('safe_state = "hold-ramp"', 'safe_state = "explode"', "safe_state"),
    ("stale_ticks = 10", "stale_ticks = 0", "stale_ticks"),
    ("scale_V_per_lsb = 0.0001", "scale_V_per_lsb = 0.001", "factor"),
    ('system = "miso"', 'system = "nope"', "system='nope'"),
    ("rate_hz = 1000", "rate_hz = 500", "dt_s"),
    ("heartbeat_id = 0x130", "heartbeat_id = 0x230", "outside the receive filter"),
    ("[runtime]", "[runtime]\nbogus = 1", "bogus"),
    ('telemetry = "auto"', 'telemetry = "cloud"', "[runtime].telemetry='cloud'"),
    ("idle_poll = false", 'idle_poll = "yes"', "[runtime].idle_poll='yes': expected bool"),
])
def test_errors_name_the_key(tmp_path: Path, old: str, new: str, needle: str) -> None:
    path = _write_variant(tmp_path, old, new)
    with pytest.raises(ConfigError, match=re.escape(needle)):
        load_rig(path)


def test_deploy_section_passes_through(tmp_path: Path) -> None:
    path = _write_variant(tmp_path, "[deploy]", '[deploy]\nendpoint = "tcp/127.0.0.1:7447"\nkeys = ["a"]')
    assert load_rig(path).deploy == {"endpoint": "tcp/127.0.0.1:7447", "keys": ["a"]}


def test_missing_file_says_which() -> None:
    with pytest.raises(ConfigError, match="not found"):
        load_rig("/nonexistent/rig.toml")
