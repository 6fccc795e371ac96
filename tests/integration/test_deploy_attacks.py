"""The attacks on a running rig's deploy service, each against real Zenoh sessions on 127.0.0.1 with a throwaway PKI.

Impersonation (a client answering in the rig's name, forging telemetry, eavesdropping on another deployer),
replay (an old artifact, an old date, a rollback sent again, another deployer's artifact), and denial of
service (oversized requests, a flooded queue, a deploy that takes long to check, a deployer sending too
fast): every one is refused, the running controller stays what it was, and the audit log says who tried.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import json
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

from core.errors import DeployRejected
from runtime.controller_slot import ControllerSlot
from runtime.controllers import Passive
from runtime.deploy import admission
from runtime.deploy.artifact import build_artifact, stamp
from runtime.deploy.audit import read_audit
from runtime.deploy.client import DeployClient
from runtime.deploy.service import start_deploy_service
from runtime.deploy.signing import load_private_key, sign_artifact
from runtime.deploy.standin import StandInLoop, example_fis, make_lab
from runtime.deploy.validation import rig_facts
from runtime.deploy.zenoh_config import client_config, key

pytestmark = pytest.mark.timeout(240)
RIG = "testrig"


@contextlib.contextmanager
def running_rig(tmp_path, **overrides) -> Iterator[dict]:
    """A rig (stand-in loop + deploy service) with two deployers and a monitor; clients for each."""
    lab = make_lab(tmp_path, deployers=("deployer", "deployer2"), **overrides)
    slot = ControllerSlot(Passive(1, 0.0), {"hash": "builtin:passive-off", "name": "passive-off"})
    loop = StandInLoop(slot)
    service = start_deploy_service(lab["rig"], slot, loop.status, loop.add_tap, None)
    loop.start()
    pki, endpoint = lab["pki"], lab["rig"]["deploy"]["endpoint"]
    clients = {}
    for cn in ("deployer", "deployer2"):
        dep = pki["deployers"][cn]
        clients[cn] = DeployClient(endpoint, RIG, pki["ca"], dep["cert"], dep["key"], timeout_s=60)
    mon = pki["monitors"]["monitor"]
    clients["monitor"] = DeployClient(endpoint, RIG, pki["ca"], mon["cert"], mon["key"], timeout_s=5)
    try:
        yield {"lab": lab, "slot": slot, "service": service, "clients": clients, "endpoint": endpoint,
               "facts": rig_facts(lab["rig"], lab["rig"]["deploy"]),
               "keys": {cn: load_private_key(pki["deployers"][cn]["signing_key"]) for cn in ("deployer", "deployer2")}}
    finally:
        for c in clients.values():
            c.close()
        service.close()
        loop.stop()


def _signed(rig, cn="deployer", level=0.8, sequence=None, fis=None, **build):
    fis = fis or example_fis(level_V=level, name=f"flc-{level}")
    compat = {**rig["facts"].as_dict(), "inputs": [v["name"] for v in fis["inputs"]]}
    seq = sequence if sequence is not None else rig["clients"][cn].next_sequence()
    return sign_artifact(build_artifact(fis, compat, sequence=seq, **build), rig["keys"][cn])


def _audit(rig) -> list[dict]:
    return read_audit(rig["lab"]["rig"]["deploy"]["audit_log"])


# -- 1. only the rig answers and publishes ------------------------------------------------------------

def test_a_monitor_cannot_answer_status_in_the_rigs_name(tmp_path):
    with running_rig(tmp_path) as rig:
        forged_hits: list[str] = []

        def forge(query: zenoh.Query) -> None:
            forged_hits.append(str(query.key_expr))
            query.reply(query.key_expr, json.dumps({"rig": RIG, "controller": {"hash": "forged"}}).encode())

        q = rig["clients"]["monitor"].session.declare_queryable(key(RIG, "status"), forge)
        time.sleep(0.3)
        replies = list(rig["clients"]["deployer"].session.get(key(RIG, "status"), timeout=3.0))
        q.undeclare()
        bodies = [json.loads(r.ok.payload.to_bytes()) for r in replies if r.ok is not None]
        assert [b["controller"]["hash"] for b in bodies] == ["builtin:passive-off"], bodies
        assert forged_hits == []


def test_a_monitor_cannot_publish_telemetry(tmp_path):
    with running_rig(tmp_path) as rig:
        got: list[bytes] = []
        sub = rig["clients"]["deployer"].session.declare_subscriber(key(RIG, "telemetry"),
                                                                    lambda s: got.append(s.payload.to_bytes()))
        time.sleep(0.3)
        pub = rig["clients"]["monitor"].session.declare_publisher(key(RIG, "telemetry"))
        for _ in range(20):
            pub.put(b'{"forged": true}')
            time.sleep(0.02)
        time.sleep(0.3)
        pub.undeclare()
        sub.undeclare()
        assert got, "the rig's own telemetry should arrive"
        assert not [g for g in got if b"forged" in g]


@pytest.mark.parametrize("target", ["deploy", "deploy/deployer", "deploy/*", "**"])
def test_a_second_deployer_cannot_receive_another_deployers_artifacts(tmp_path, target):
    with running_rig(tmp_path) as rig:
        copies: list[bytes] = []

        def steal(query: zenoh.Query) -> None:
            copies.append(query.payload.to_bytes() if query.payload is not None else b"")

        ke = "**" if target == "**" else key(RIG, target)
        q = rig["clients"]["deployer2"].session.declare_queryable(ke, steal)
        time.sleep(0.3)
        ack = rig["clients"]["deployer"].deploy(_signed(rig))
        q.undeclare()
        assert ack["ok"], ack
        assert copies == []


def test_a_deployer_cannot_send_on_another_deployers_key(tmp_path):
    with running_rig(tmp_path) as rig:
        artifact = _signed(rig, cn="deployer2")
        session = rig["clients"]["deployer2"].session
        for ke in (key(RIG, "deploy", "deployer"), key(RIG, "deploy", "*")):
            assert list(session.get(ke, payload=json.dumps(artifact).encode(), timeout=3.0)) == [], ke
        assert rig["slot"].active.hash == "builtin:passive-off"


# -- 2. replay and attribution -------------------------------------------------------------------------

def test_an_artifact_sent_again_is_refused(tmp_path):
    with running_rig(tmp_path) as rig:
        c = rig["clients"]["deployer"]
        old = _signed(rig, level=0.3)
        assert c.deploy(old)["ok"]
        new = _signed(rig, level=0.9)
        assert c.deploy(new)["ok"]
        again = c.deploy(old)  # would roll the controller back to the old version
        assert not again["ok"] and "not newer" in again["error"], again
        assert rig["slot"].active.hash == new["hash"]


def test_an_artifact_dated_2001_and_one_without_a_sequence_are_refused(tmp_path):
    with running_rig(tmp_path) as rig:
        c = rig["clients"]["deployer"]
        old = _signed(rig)
        old["deployed_at"] = "2001-01-01T00:00:00.000+00:00"
        old["expires_at"] = "2001-01-01T00:05:00.000+00:00"
        ack = c.deploy(sign_artifact(old, rig["keys"]["deployer"]))
        assert not ack["ok"] and "expired" in ack["error"], ack
        legacy = {k: v for k, v in _signed(rig).items() if k not in ("sequence", "expires_at", "signature")}
        legacy["schema"] = "quakeloop.deploy-artifact/1"
        ack = c.deploy(sign_artifact(legacy, rig["keys"]["deployer"]))
        assert not ack["ok"] and "schema" in ack["error"], ack
        forever = _signed(rig, ttl_s=10 * 365 * 86400.0)
        ack = c.deploy(forever)
        assert not ack["ok"] and "artifact_ttl_s" in ack["error"], ack
        assert rig["slot"].active.hash == "builtin:passive-off"


def test_a_signed_rollback_replayed_flips_the_controller_only_once(tmp_path):
    with running_rig(tmp_path) as rig:
        c = rig["clients"]["deployer"]
        first, second = _signed(rig, level=0.3), None
        assert c.deploy(first)["ok"]
        second = _signed(rig, level=0.9)
        assert c.deploy(second)["ok"]
        captured: list[bytes] = []
        original = c.request

        def capture(what, payload=None, timeout_s=None):
            if what == "rollback":
                captured.append(payload)
            return original(what, payload, timeout_s)

        c.request = capture  # type: ignore[method-assign]
        assert c.rollback(rig["keys"]["deployer"])["ok"]
        c.request = original  # type: ignore[method-assign]
        assert rig["slot"].active.hash == first["hash"]
        for _ in range(3):
            ack = c.request("rollback", captured[0])
            assert not ack["ok"] and "not newer" in ack["error"], ack
        assert rig["slot"].active.hash == first["hash"] and rig["service"].counters["rollbacks"] == 1


def test_another_deployers_artifact_is_refused_and_the_audit_log_names_the_sender(tmp_path):
    with running_rig(tmp_path) as rig:
        theirs = _signed(rig, cn="deployer")  # fresh, validly signed by deployer; deployer2 got hold of it
        ack = rig["clients"]["deployer2"].deploy(theirs)
        assert not ack["ok"] and "not a key of deployer 'deployer2'" in ack["error"], ack
        assert rig["slot"].active.hash == "builtin:passive-off"
        own = _signed(rig, cn="deployer2")
        own["deployed_by"] = "deployer"  # self-asserted: the log must not believe it
        ok = rig["clients"]["deployer2"].deploy(sign_artifact(own, rig["keys"]["deployer2"]))
        assert ok["ok"], ok
        events = _audit(rig)
        refused = [e for e in events if e["event"] == "deploy_rejected"][-1]
        assert refused["cn"] == "deployer2" and refused["outcome"] == "rejected"
        accepted = [e for e in events if e["event"] == "deploy"][-1]
        assert accepted["cn"] == "deployer2" and accepted["outcome"] == "accepted"
        assert accepted["hash"] == own["hash"] and accepted["key_id"] == own["signature"]["key_id"]
        assert accepted["sequence"] == own["sequence"]


def test_a_restarted_rig_still_refuses_what_it_accepted_before(tmp_path):
    with running_rig(tmp_path / "a") as rig:
        artifact = _signed(rig)
        assert rig["clients"]["deployer"].deploy(artifact)["ok"]
        audit_log = rig["lab"]["rig"]["deploy"]["audit_log"]
    with running_rig(tmp_path / "b", audit_log=audit_log) as rig:
        assert rig["service"].sequence == artifact["sequence"]
        ack = rig["clients"]["deployer"].deploy(sign_artifact(artifact, rig["keys"]["deployer"]))
        assert not ack["ok"] and "not newer" in ack["error"], ack


# -- 3. denial of service --------------------------------------------------------------------------------

def test_an_oversized_request_is_refused_before_it_is_queued(tmp_path):
    with running_rig(tmp_path) as rig:
        t0 = time.monotonic()
        replies = list(rig["clients"]["deployer"].session.get(key(RIG, "deploy", "deployer"),
                                                                payload=b" " * ((1 << 20) + 1000), timeout=10.0))
        ack = json.loads(replies[0].ok.payload.to_bytes())
        assert not ack["ok"] and "more than" in ack["error"], ack
        assert time.monotonic() - t0 < 5
        assert _audit(rig)[-1]["event"] == "deploy_refused"
        with pytest.raises(DeployRejected, match="more than"):  # the client says so before sending
            rig["clients"]["deployer2"].request("deploy", b" " * (50 << 20))
        huge = b" " * (50 << 20)  # sent raw: past the link layer's limit, never buffered by the rig at all
        replies = list(rig["clients"]["deployer2"].session.get(key(RIG, "deploy", "deployer2"), payload=huge,
                                                                 timeout=5.0))
        assert all(r.ok is None for r in replies)
        assert rig["clients"]["deployer"].deploy(_signed(rig))["ok"]


_RIG_PROCESS = """
import json, sys
from pathlib import Path
from core.errors import DeployRejected
from runtime.controller_slot import ControllerSlot
from runtime.controllers import Passive
from runtime.deploy.service import start_deploy_service
from runtime.deploy.standin import StandInLoop, make_lab
lab = make_lab(Path(sys.argv[1]), deployers=("deployer",))
slot = ControllerSlot(Passive(1, 0.0), {"hash": "builtin:passive-off"})
loop = StandInLoop(slot)
service = start_deploy_service(lab["rig"], slot, loop.status, loop.add_tap, None)
loop.start()
print(json.dumps(lab, default=str), flush=True)
sys.stdin.readline()
service.close()
loop.stop()
"""


def _rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def test_eight_50_mb_requests_do_not_grow_the_rigs_memory(tmp_path):
    """The runtime (its own process here) went from 212 MB to 976 MB RSS on these with an unbounded queue."""
    proc = subprocess.Popen([sys.executable, "-c", _RIG_PROCESS, str(tmp_path)], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, text=True)
    try:
        lab = json.loads(proc.stdout.readline())  # type: ignore[union-attr]
        pki, dep = lab["pki"], lab["pki"]["deployers"]["deployer"]
        with DeployClient(lab["rig"]["deploy"]["endpoint"], RIG, pki["ca"], dep["cert"], dep["key"]) as c:
            time.sleep(0.5)
            before, peak, done = _rss_mb(proc.pid), 0.0, threading.Event()

            def watch() -> None:
                nonlocal peak
                while not done.is_set():
                    peak = max(peak, _rss_mb(proc.pid))
                    time.sleep(0.005)

            watcher = threading.Thread(target=watch)
            watcher.start()
            payload = b" " * (50 << 20)
            senders = [threading.Thread(target=lambda: list(c.session.get(key(RIG, "deploy", "deployer"),
                                                                          payload=payload, timeout=5.0)))
                       for _ in range(8)]
            for t in senders:
                t.start()
            for t in senders:
                t.join(timeout=60)
            done.set()
            watcher.join()
            assert c.status()["rig"] == RIG  # still serving
        assert peak - before < 60, f"rig RSS {before:.0f} MB -> peak {peak:.0f} MB"
    finally:
        proc.stdin.write("\n")  # type: ignore[union-attr]
        proc.stdin.flush()  # type: ignore[union-attr]
        proc.wait(timeout=30)


@pytest.fixture
def slow_checks(monkeypatch):
    """Admission in the runtime's deploy thread, each artifact's checks taking 1.5 s."""
    real = admission.validate

    def slow(*args, **kwargs):
        time.sleep(1.5)
        return real(*args, **kwargs)

    monkeypatch.setattr(admission, "validate", slow)


def test_a_full_queue_is_refused_at_once_and_a_rollback_never_waits_behind_a_deploy(tmp_path, slow_checks):
    with running_rig(tmp_path, verify_in_subprocess=False, queue_depth=1, deploys_per_minute=600) as rig:
        c = rig["clients"]["deployer"]
        assert c.deploy(_signed(rig, level=0.3))["ok"]
        assert c.deploy(_signed(rig, level=0.9))["ok"]  # something to roll back to
        base = c.next_sequence()
        acks: dict[int, dict] = {}

        def go(i):
            acks[i] = c.deploy(_signed(rig, level=0.5, sequence=base + 10 + i))

        threads = [threading.Thread(target=go, args=(i,)) for i in range(3)]
        for t in threads:
            t.start()
            time.sleep(0.1)
        time.sleep(0.2)
        t0 = time.monotonic()
        back = c.rollback(rig["keys"]["deployer"], sequence=base)
        rollback_s = time.monotonic() - t0
        for t in threads:
            t.join(timeout=60)
        busy = [a for a in acks.values() if not a["ok"] and "rig busy" in a["error"]]
        assert len(busy) == 1 and busy[0]["service_ms"] < 500, acks
        assert back["ok"], back
        assert rollback_s < 1.0, f"the rollback waited {rollback_s:.1f} s behind a deploy"


def test_a_deployer_over_its_rate_limit_is_refused(tmp_path):
    with running_rig(tmp_path, deploys_per_minute=2) as rig:
        acks = [rig["clients"]["deployer"].deploy(_signed(rig, level=0.2 + 0.1 * i)) for i in range(3)]
        assert [a["ok"] for a in acks] == [True, True, False], acks
        assert "rate limit" in acks[2]["error"]
        assert rig["clients"]["deployer2"].deploy(_signed(rig, cn="deployer2"))["ok"]  # others are not affected


def _big_fis(n_rules: int) -> dict:
    fis = example_fis(level_V=0.5, name="big")
    for i, v in enumerate(fis["inputs"]):
        v["mfs"] = [{"name": f"r{r + 1}", "type": "gaussmf", "params": [0.3, -1 + 2 * ((r * 7 + i) % 97) / 97]}
                    for r in range(n_rules)]
    for v in fis["outputs"]:
        v["mfs"] = [{"name": f"r{r + 1}", "type": "gaussmf", "params": [0.1, 0.5]} for r in range(n_rules)]
    fis["rules"] = [{"if": [r + 1] * 3, "then": [r + 1], "weight": 1.0} for r in range(n_rules)]
    return fis


def test_a_controller_that_is_slow_to_check_is_refused_within_the_budget(tmp_path):
    with running_rig(tmp_path, validation_budget_s=10.0) as rig:
        fis = _big_fis(2800)  # under the size limit; ~3.5 ms per evaluation, 17x the tick budget
        t0 = time.monotonic()
        ack = rig["clients"]["deployer"].deploy(_signed(rig, fis=fis))
        took = time.monotonic() - t0
        assert not ack["ok"] and ("over the" in ack["error"] or "time budget" in ack["error"]), ack
        assert took < 15.0, f"refused after {took:.0f} s"
        assert rig["clients"]["deployer"].deploy(_signed(rig))["ok"]


def test_the_rollback_request_expiry_is_checked(tmp_path):
    with running_rig(tmp_path) as rig:
        c = rig["clients"]["deployer"]
        assert c.deploy(_signed(rig))["ok"]
        when = dt.datetime(2001, 1, 1, tzinfo=dt.UTC)
        req = {"schema": "quakeloop.rollback/2", "rig": RIG, "requested_by": "x", "requested_at": stamp(when),
               "expires_at": stamp(when + dt.timedelta(seconds=60)), "sequence": c.next_sequence()}
        ack = c.request("rollback", json.dumps(sign_artifact(req, rig["keys"]["deployer"])).encode())
        assert not ack["ok"] and "expired" in ack["error"], ack


def test_clients_without_the_rigs_acl_see_no_queryable_at_all(tmp_path):
    """A raw session of the monitor reaches status but none of the deploy keys."""
    with running_rig(tmp_path) as rig:
        mon = rig["lab"]["pki"]["monitors"]["monitor"]
        s = zenoh.open(client_config(rig["endpoint"], rig["lab"]["pki"]["ca"], mon["cert"], mon["key"]))
        try:
            assert len(list(s.get(key(RIG, "status"), timeout=3.0))) == 1
            for what in ("deploy/deployer", "rollback/deployer", "deploy/monitor"):
                assert list(s.get(key(RIG, what), payload=b"{}", timeout=2.0)) == [], what
        finally:
            s.close()
