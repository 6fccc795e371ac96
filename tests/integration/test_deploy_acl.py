"""Who may reach the deploy key: mutual TLS + Zenoh access control, verified against a live rig router.

- no client certificate, or one from another CA: the TLS session is refused (open fails);
- a valid lab certificate whose CN is only a monitor: status works, the deploy and rollback queries
  get no reply (ACL drops them) and the running controller is untouched;
- the deployer's certificate: deploys.
"""

from __future__ import annotations

import time

import pytest
import zenoh

from core.errors import DeployRejected
from runtime.controller_slot import ControllerSlot
from runtime.controllers import Passive
from runtime.deploy.artifact import build_artifact
from runtime.deploy.client import DeployClient
from runtime.deploy.service import start_deploy_service
from runtime.deploy.signing import load_private_key, sign_artifact
from runtime.deploy.standin import StandInLoop, example_fis, make_lab
from runtime.deploy.zenoh_config import client_config, key

pytestmark = pytest.mark.timeout(180)


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    lab = make_lab(tmp_path_factory.mktemp("acl"))
    slot = ControllerSlot(Passive(1, 0.0), {"hash": "builtin:passive-off"})
    loop = StandInLoop(slot)
    service = start_deploy_service(lab["rig"], slot, loop.status, loop.add_tap, None)
    loop.start()
    yield {"lab": lab, "slot": slot, "service": service, "endpoint": lab["rig"]["deploy"]["endpoint"]}
    service.close()
    loop.stop()


def _signed(lab):
    dep = lab["pki"]["deployers"]["deployer"]
    fis = example_fis(level_V=0.8, name="acl")
    return sign_artifact(build_artifact(fis, {"rig": "testrig"}), load_private_key(dep["signing_key"]))


@pytest.mark.parametrize("who", ["no certificate", "certificate from a foreign CA"])
def test_peers_without_lab_credentials_cannot_open_a_session(rig, who):
    lab = rig["lab"]
    cert, cert_key = (None, None) if who == "no certificate" else (lab["foreign"]["cert"], lab["foreign"]["key"])
    t0 = time.monotonic()
    with pytest.raises(DeployRejected, match="cannot open a TLS session"):
        DeployClient(rig["endpoint"], "testrig", lab["pki"]["ca"], cert, cert_key)
    assert time.monotonic() - t0 < 15
    # and not even a raw zenoh session in peer mode gets in
    with pytest.raises(zenoh.ZError):
        zenoh.open(client_config(rig["endpoint"], lab["pki"]["ca"], cert, cert_key, timeout_ms=1500))
    assert rig["slot"].active.hash == "builtin:passive-off"


def test_plain_tcp_to_the_rig_port_gets_no_session(rig):
    plain = rig["endpoint"].replace("tls/", "tcp/")
    conf = client_config(rig["endpoint"], rig["lab"]["pki"]["ca"], None, None, timeout_ms=1500)
    conf.insert_json5("connect/endpoints", f'["{plain}"]')
    with pytest.raises(zenoh.ZError):
        zenoh.open(conf)


def test_monitor_certificate_gets_status_but_cannot_reach_the_deploy_key(rig):
    lab = rig["lab"]
    mon = lab["pki"]["monitors"]["monitor"]
    with DeployClient(rig["endpoint"], "testrig", lab["pki"]["ca"], mon["cert"], mon["key"], timeout_s=3) as c:
        assert c.status()["controller"]["hash"] == "builtin:passive-off"
        with pytest.raises(DeployRejected, match="not authorized"):
            c.deploy(_signed(lab))  # a validly signed artifact: only the ACL stops it
        with pytest.raises(DeployRejected, match="not authorized"):
            c.request("rollback", b"{}", timeout_s=2)
        # a raw get on the key, bypassing our client: still no reply
        for target in ("deployer", "monitor", "*"):
            assert list(c.session.get(key("testrig", "deploy", target), payload=b"x", timeout=2.0)) == []
    assert rig["slot"].active.hash == "builtin:passive-off" and rig["slot"].swaps == 0
    assert rig["service"].counters["deploys"] == 0 and rig["service"].counters["rejected"] == 0


def test_deployer_certificate_reaches_the_deploy_key(rig):
    lab = rig["lab"]
    dep = lab["pki"]["deployers"]["deployer"]
    with DeployClient(rig["endpoint"], "testrig", lab["pki"]["ca"], dep["cert"], dep["key"]) as c:
        ack = c.deploy(_signed(lab))
    assert ack["ok"], ack
    assert rig["slot"].active.hash == ack["hash"]
