"""The damper's rating belongs to the damper: a rig's v_max_V may only be lower, anything else is refused at load."""

from __future__ import annotations

from pathlib import Path

import pytest

from core.errors import ConfigError
from drivers.rig_config import CONFIG_DIR, load_rig
from runtime.deploy.validation import rig_facts


def _rig_file(tmp_path: Path, v_max_V: float = 1.2, system: Path | None = None) -> Path:
    text = (CONFIG_DIR / "rig.toml").read_text()
    text = text.replace('dbc = "quakeloop.dbc"', f'dbc = "{CONFIG_DIR / "quakeloop.dbc"}"')
    text = text.replace('system = "miso"', f'system = "{system or CONFIG_DIR / "systems" / "miso.toml"}"')
    text = text.replace("v_max_V = 1.2 ", f"v_max_V = {v_max_V} ")
    out = tmp_path / "rig.toml"
    out.write_text(text)
    return out


def test_a_rig_limit_above_the_wire_range_is_refused_naming_the_key(tmp_path):
    with pytest.raises(ConfigError, match=r"dampers\[0\]\.v_max_V=5 exceeds damper A's rating.*0\.\.1\.2 V"):
        load_rig(_rig_file(tmp_path, 5.0))


def test_a_lower_rig_limit_is_accepted_and_is_what_deploy_checks_against(tmp_path):
    rig = load_rig(_rig_file(tmp_path, 1.0))
    assert rig.v_max_V == (1.0,)
    assert rig_facts(rig, {}).v_max_V == 1.0


def test_a_damper_rated_below_the_wire_range_wins(tmp_path):
    damper = tmp_path / "damper_A.toml"
    damper.write_text((CONFIG_DIR / "dampers" / "damper_A.toml").read_text().replace("cmd_max_V = 1.2",
                                                                                       "cmd_max_V = 1.0"))
    system = tmp_path / "miso.toml"
    text = (CONFIG_DIR / "systems" / "miso.toml").read_text()
    structure = CONFIG_DIR / "structures" / "ncree_3dof.toml"
    system.write_text(text.replace('"../structures/ncree_3dof.toml"', f'"{structure}"')
                      .replace('"../dampers/damper_A.toml"', f'"{damper}"'))
    with pytest.raises(ConfigError, match=r"dampers\[0\]\.v_max_V=1\.2 exceeds damper A's rating cmd_max_V=1"):
        load_rig(_rig_file(tmp_path, 1.2, system))


@pytest.mark.parametrize("override", [5.0, 1.3, 0, -1, True])
def test_a_deploy_override_may_only_tighten_the_limit(override):
    rig = load_rig(CONFIG_DIR / "rig.toml")
    with pytest.raises(ConfigError, match=r"\[deploy\] v_max_V"):
        rig_facts(rig, {"v_max_V": override})
    assert rig_facts(rig, {"v_max_V": 0.8}).v_max_V == 0.8
