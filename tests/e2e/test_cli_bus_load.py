"""A rig config whose bus cannot carry its traffic is refused by the CLI: one line naming the load and the fix."""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
QUAKELOOP = ROOT / ".venv" / "bin" / "quakeloop"
CONFIGS = ROOT / "configs"
pytestmark = pytest.mark.timeout(300)


def _classic_rig(tmp_path: Path) -> Path:
    text = (CONFIGS / "rig_mimo.toml").read_text()
    text = text.replace('dbc = "quakeloop.dbc"', f'dbc = "{CONFIGS / "quakeloop.dbc"}"')
    text = text.replace('system = "mimo"', f'system = "{CONFIGS / "systems" / "mimo.toml"}"')
    text = text.replace("fd = true", "fd = false").replace("data_bitrate = 5_000_000", "")
    out = tmp_path / "rig_classic.toml"
    out.write_text(text)
    return out


@pytest.mark.parametrize("command", [["run", "--duration", "1"], ["deploy", "x.fis.json", "--dry-run"]])
def test_a_rig_config_over_its_bus_budget_is_refused(tmp_path, command):
    p = subprocess.run([str(QUAKELOOP), *command, "--rig", str(_classic_rig(tmp_path))], cwd=ROOT,
                       capture_output=True, text=True, timeout=240)
    lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert p.returncode == 2, (p.stdout, p.stderr)
    assert "Traceback" not in p.stderr and len(lines) == 1, p.stderr
    assert "worst-case load 107.0% of classic CAN at 1 Mbit/s" in lines[0] and "CAN FD" in lines[0], lines[0]
