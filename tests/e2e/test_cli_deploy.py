"""`quakeloop deploy | rollback | status` and `deploy-to-rig`, run as a user would (subprocesses)."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest

from runtime.controller_slot import ControllerSlot
from runtime.controllers import Passive
from runtime.deploy.service import start_deploy_service
from runtime.deploy.standin import StandInLoop, example_fis, make_lab

ROOT = Path(__file__).resolve().parents[2]
BIN = Path(sys.executable).parent
pytestmark = pytest.mark.timeout(300)


def _cli(*args: str, tool: str = "quakeloop") -> subprocess.CompletedProcess:
    exe = BIN / tool
    cmd = [str(exe), *args] if exe.exists() else [sys.executable, "-c", "from runtime.cli import main; main()", *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=240, cwd=ROOT)


@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    d = tmp_path_factory.mktemp("e2e")
    lab = make_lab(d, base_rig=str(ROOT / "configs" / "rig.toml"))
    good, hot = d / "good.fis.json", d / "hot.fis.json"
    good.write_text(json.dumps(example_fis(level_V=0.9, name="cli-good")))
    hot.write_text(json.dumps(example_fis(v_hi=1.8, name="cli-hot")))
    lab.update(good=str(good), hot=str(hot))
    return lab


def test_dry_run_validates_times_and_preflights(lab):
    r = _cli("deploy", lab["good"], "--rig", lab["rig_toml"], "--dry-run", "--json")
    assert r.returncode == 0, r.stderr + r.stdout
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert out["ok"] and out["dry_run"] and out["hash"].startswith("sha256:")
    assert out["compat"]["timing"]["max_us"] <= out["compat"]["timing"]["budget_us"] == 200.0
    pre = out["compat"]["preflight"]
    assert pre["record"] == "el_centro" and {"J1", "J2", "J3", "J4"} <= set(pre)
    text = _cli("deploy", lab["good"], "--rig", lab["rig_toml"], "--dry-run", "--no-preflight")
    assert text.returncode == 0 and "passed every check" in text.stdout


def test_dry_run_rejects_a_controller_above_the_damper_voltage(lab):
    r = _cli("deploy", lab["hot"], "--rig", lab["rig_toml"], "--dry-run")
    assert r.returncode == 1
    assert "REJECTED" in r.stdout and "0..1.2 V" in r.stdout


@pytest.mark.parametrize("rig", ["rig.toml", "rig_mimo.toml"])
def test_dry_run_with_the_shipped_rig_config_needs_no_deploy_endpoint(lab, tmp_path, rig):
    """The shipped configs have an empty [deploy] section: validating a controller offline must still work."""
    fis = example_fis(n_outputs=2 if "mimo" in rig else 1, level_V=0.7, name="offline")
    path = tmp_path / "offline.fis.json"
    path.write_text(json.dumps(fis))
    r = _cli("deploy", str(path), "--rig", str(ROOT / "configs" / rig), "--dry-run", "--no-preflight", "--json")
    assert r.returncode == 0, r.stderr + r.stdout
    assert json.loads(r.stdout.strip().splitlines()[-1])["dry_run"] is True
    sent = _cli("deploy", str(path), "--rig", str(ROOT / "configs" / rig), "--no-preflight")
    assert sent.returncode == 2 and "tls/HOST:PORT" in sent.stderr  # sending still needs the endpoint


def test_usage_and_config_errors_exit_2_with_a_message(lab, tmp_path):
    r = _cli("deploy", "missing.json", "--rig", lab["rig_toml"], "--dry-run")
    assert r.returncode == 2 and "no such file" in r.stderr
    bare = tmp_path / "rig.toml"
    bare.write_text(Path(lab["rig_toml"]).read_text().split("[deploy]")[0])
    r = _cli("status", "--rig", str(bare))
    assert r.returncode == 2 and "[deploy]" in r.stderr


def test_deploy_status_shadow_and_rollback_against_a_running_rig(lab):
    from drivers.rig_config import load_rig

    rig = load_rig(lab["rig_toml"])
    slot = ControllerSlot(Passive(1, 0.0), {"hash": "builtin:passive-off", "name": "passive-off"})
    loop = StandInLoop(slot)
    service = start_deploy_service(rig, slot, loop.status, loop.add_tap, None)
    loop.start()
    try:
        r = _cli(lab["good"], "--rig", lab["rig_toml"], "--no-preflight", "--json", tool="deploy-to-rig")
        assert r.returncode == 0, r.stderr + r.stdout
        ack = json.loads(r.stdout.strip().splitlines()[-1])
        assert ack["ok"] and ack["tick"] >= 0 and slot.active.hash == ack["hash"]
        r = _cli("status", "--rig", lab["rig_toml"])
        assert r.returncode == 0 and ack["hash"] in r.stdout
        r = _cli("deploy", lab["hot"], "--rig", lab["rig_toml"], "--no-preflight")
        assert r.returncode == 1 and "REJECTED" in r.stdout and slot.active.hash == ack["hash"]
        r = _cli("deploy", lab["good"], "--rig", lab["rig_toml"], "--no-preflight", "--shadow", "--json")
        assert r.returncode == 0 and json.loads(r.stdout.strip().splitlines()[-1])["shadow_hash"] == ack["hash"]
        r = _cli("rollback", "--rig", lab["rig_toml"], "--json")
        assert r.returncode == 0, r.stderr + r.stdout
        back = json.loads(r.stdout.strip().splitlines()[-1])
        assert back["hash"] == "builtin:passive-off" and slot.active.hash == "builtin:passive-off"
        r = _cli("status", "--rig", lab["rig_toml"], "--json")
        st = json.loads(r.stdout.strip().splitlines()[-1])
        assert st["controller"]["hash"] == "builtin:passive-off" and st["deploy"]["rollbacks"] == 1
        r = _cli("deploy", lab["good"], "--rig", lab["rig_toml"], "--no-preflight", "--key", lab["wrong_key"])
        assert r.returncode == 1 and "does not trust" in r.stdout
        time.sleep(0.1)
    finally:
        service.close()
        loop.stop()
