"""The [deploy] section: refused when insecure or incomplete; the ACL it produces."""

from __future__ import annotations

import json

import pytest
import zenoh

from core.errors import ConfigError
from runtime.deploy.audit import AuditLog, read_audit
from runtime.deploy.standin import make_lab
from runtime.deploy.zenoh_config import DeployConfig, acl, client_config, key, server_config


@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    return make_lab(tmp_path_factory.mktemp("cfg"))


def test_a_complete_section_loads_and_builds_zenoh_configs(lab, tmp_path):
    cfg = DeployConfig.from_section(lab["rig"]["deploy"], tmp_path)
    assert cfg.enabled and cfg.endpoint.startswith("tls/127.0.0.1:") and list(cfg.deployers) == ["deployer"]
    conf = server_config(cfg, "testrig")
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    assert json.loads(conf.get_json("scouting/gossip/enabled")) is False
    assert json.loads(conf.get_json("transport/link/tls/enable_mtls")) is True
    assert json.loads(conf.get_json("access_control/default_permission")) == "deny"
    assert json.loads(conf.get_json("listen/endpoints")) == [cfg.endpoint]
    cc = client_config(cfg.endpoint, cfg.ca, None, None)
    assert json.loads(cc.get_json("connect/endpoints")) == [cfg.endpoint]
    assert isinstance(cc, zenoh.Config)


@pytest.mark.parametrize("change,message", [
    ({"endpoint": "tcp/127.0.0.1:7447"}, "must be a tls/HOST:PORT"),
    ({"ca": "/nonexistent/ca.pem"}, "does not exist"),
    ({"deployers": {}}, "nobody could deploy"),
    ({"deployers": ["deployer"]}, "map each certificate CN"),
    ({"deployers": {"a/b": "x.pub"}}, "becomes a Zenoh key chunk"),
    ({"monitors": ["deployer"]}, "a CN has one role"),
    ({"trusted_keys": []}, "replaced by deployers"),
    ({"queue_depth": -1}, "queue_depth"),
    ({"typo_key": 1}, "unknown key"),
])
def test_bad_sections_are_config_errors(lab, tmp_path, change, message):
    with pytest.raises(ConfigError, match=message):
        DeployConfig.from_section({**lab["rig"]["deploy"], **change}, tmp_path)
    with pytest.raises(ConfigError, match="no \\[deploy\\] section"):
        DeployConfig.from_section(None, tmp_path)


def test_the_deploying_machine_needs_no_rig_key(lab, tmp_path):
    section = {k: v for k, v in lab["rig"]["deploy"].items() if k not in ("cert", "key")}
    cfg = DeployConfig.from_section(section, tmp_path, need_server=False)
    assert cfg.client["signing_key"].endswith(".ed25519.key")


def test_acl_lets_clients_only_ask_and_each_deployer_only_on_its_own_keys():
    rules = acl("r", ["dep", "other"], ["mon"])
    by_id = {r["id"]: r for r in rules["rules"]}
    ingress = {m for r in rules["rules"] if "ingress" in r["flows"] for m in r["messages"]}
    assert ingress == {"query", "declare_subscriber"}  # never declare_queryable or put from a client
    assert all(r["flows"] in (["ingress"], ["egress"]) for r in rules["rules"])
    assert by_id["ask-0"]["key_exprs"] == [key("r", "deploy", "dep"), key("r", "rollback", "dep")]
    assert by_id["ask-1"]["key_exprs"] == [key("r", "deploy", "other"), key("r", "rollback", "other")]
    policies = {p["subjects"][0]: set(p["rules"]) for p in rules["policies"]}
    assert "ask-1" not in policies["deployer-0"] and "ask-0" not in policies["deployer-1"]
    assert not any(r.startswith("ask-") and r != "ask-status" for r in policies["monitors"])
    assert rules["default_permission"] == "deny"


def test_audit_log_appends_json_lines_and_forwards(tmp_path):
    seen = []
    log = AuditLog(tmp_path / "a" / "audit.jsonl", "r", seen.append)
    log.record({"event": "deploy", "hash": "sha256:1", "tick": 5})

    def broken(_event):
        raise RuntimeError("recording closed")

    AuditLog(tmp_path / "a" / "audit.jsonl", "r", broken).record({"event": "rollback"})
    lines = read_audit(tmp_path / "a" / "audit.jsonl")
    assert [e["event"] for e in lines] == ["deploy", "rollback"] and lines[0]["rig"] == "r" and "ts" in lines[0]
    assert seen[0]["tick"] == 5
