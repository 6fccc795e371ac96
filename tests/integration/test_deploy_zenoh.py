"""Deploy-to-rig over Zenoh (mutual TLS on 127.0.0.1) into a running 1 kHz loop.

Until runtime.hil_loop lands, the loop is runtime.deploy.standin.StandInLoop: the same ControllerSlot
protocol the HIL loop uses (at_tick_boundary, then evaluate), recording every tick's command.
"""

from __future__ import annotations

import copy
import json
import threading
import time

import pytest
import zenoh

from runtime.controller_slot import ControllerSlot
from runtime.controllers import Passive
from runtime.deploy.artifact import build_artifact, content_hash
from runtime.deploy.audit import read_audit
from runtime.deploy.client import DeployClient
from runtime.deploy.service import start_deploy_service
from runtime.deploy.signing import load_private_key, sign_artifact
from runtime.deploy.standin import StandInLoop, example_fis, make_lab
from runtime.deploy.validation import rig_facts
from runtime.deploy.zenoh_config import client_config, key

pytestmark = pytest.mark.timeout(180)


@pytest.fixture(scope="module", params=["verifier-process", "in-process"])
def rig(request, tmp_path_factory):
    """Every test twice: artifacts admitted in the verifier process (the default) and in the runtime's own
    deploy thread (``[deploy] verify_in_subprocess = false``)."""
    lab = make_lab(tmp_path_factory.mktemp("lab"), deploys_per_minute=600)
    in_subprocess = request.param == "verifier-process"
    lab["rig"]["deploy"]["verify_in_subprocess"] = in_subprocess
    slot = ControllerSlot(Passive(1, 0.0), {"hash": "builtin:passive-off", "name": "passive-off"})
    loop = StandInLoop(slot)
    recorded: list[dict] = []
    idle_waits: list[str] = []  # HILLoop.wait_idle in the runtime; counted here
    service = start_deploy_service(lab["rig"], slot, loop.status, loop.add_tap, recorded.append,
                                   idle_wait=lambda: idle_waits.append(threading.current_thread().name))
    loop.start()  # as the runtime does: the service (and its FIS-engine warm-up) first, then the ticks
    time.sleep(0.3)
    dep = lab["pki"]["deployers"]["deployer"]
    client = DeployClient(lab["rig"]["deploy"]["endpoint"], "testrig", lab["pki"]["ca"], dep["cert"], dep["key"])
    facts = rig_facts(lab["rig"], lab["rig"]["deploy"])
    yield {"lab": lab, "slot": slot, "loop": loop, "service": service, "client": client, "recorded": recorded,
           "idle_waits": idle_waits, "in_subprocess": in_subprocess,
           "facts": facts, "signing_key": load_private_key(dep["signing_key"])}
    client.close()
    service.close()
    loop.stop()


def _artifact(rig, fis, mode="swap", key=None, sequence=None):
    compat = {**rig["facts"].as_dict(), "inputs": [v["name"] for v in fis.get("inputs", [])]}
    seq = sequence if sequence is not None else rig["client"].next_sequence()
    return sign_artifact(build_artifact(fis, compat, mode, sequence=seq), key or rig["signing_key"])


def _deploy(rig, fis, mode="swap"):
    return rig["client"].deploy(_artifact(rig, fis, mode))


def test_deploy_lands_at_a_tick_boundary_and_the_recording_shows_it(rig):
    fis = example_fis(level_V=0.9, name="flc-high")
    loop = rig["loop"]
    before = rig["slot"].active.hash
    overruns_before = loop.overruns
    waits_before = len(rig["idle_waits"])
    ack = _deploy(rig, fis)
    # each GIL-holding step in the runtime process waited for the loop's idle time. With the verifier process:
    # its request, unpickling the controller it compiled, the first call, hand-over, the reply. Without: decode,
    # signature, validation (compile, timing, pre-flight), first call, hand-over, reply.
    assert ack["cost"]["verifier"] is rig["in_subprocess"], ack
    steps = 5 if rig["in_subprocess"] else 6
    assert len(rig["idle_waits"]) - waits_before == steps and set(rig["idle_waits"]) == {"deploy-worker"}
    overruns_during = loop.overruns - overruns_before
    assert ack["ok"], ack
    assert ack["hash"] == content_hash(fis) and ack["previous_hash"] == before
    tick = ack["tick"]
    time.sleep(0.05)
    rows = {r[0]: r for r in loop.records[-2000:]}
    # the command changes at exactly the acked tick: before it the old controller (0 V), from it the new one
    assert rows[tick - 1][1] == before and rows[tick - 1][2] == 0.0
    assert rows[tick][1] == ack["hash"] and rows[tick][2] > 0.8
    assert (tick, "swap") in loop.events
    # the swap tick and the next are no slower than any tick: the swap is a pointer exchange, every
    # parse/compile/validate ran before the request (verifier process, deploy worker)
    work = loop.work_s[tick:tick + 2]
    assert max(work) < 1e-3, f"tick work at the swap: {[round(x * 1e6) for x in work]} us"
    print(f"swap at tick {tick}; overruns while the deploy was in flight: {overruns_during}; "
          f"round trip {ack['round_trip_ms']:.0f} ms")
    ev = [e for e in rig["recorded"] if e["event"] == "deploy" and e["hash"] == ack["hash"]]
    assert ev and ev[-1]["tick"] == tick
    audit = read_audit(rig["lab"]["rig"]["deploy"]["audit_log"])
    assert any(e["event"] == "deploy" and e["tick"] == tick for e in audit)


def _bad_fis_cases():
    good = example_fis(level_V=0.5, name="base")
    two_inputs = example_fis(name="two-inputs", input_names=("a1", "a2"))
    wrong_unit = copy.deepcopy(good)
    wrong_unit["inputs"][0]["unit"] = "mm"
    over_voltage = example_fis(name="too-hot", v_hi=2.0)
    nan = copy.deepcopy(good)
    nan["inputs"][1]["mfs"][3]["params"][0] = float("nan")
    missing_mf = copy.deepcopy(good)
    missing_mf["rules"][4]["if"][2] = 17  # Input3 has 10 MFs
    return [("wrong inputs (2 of 3)", two_inputs, "3 sensor channels"),
            ("input unit mm", wrong_unit, "unit 'mm'"),
            ("output above 1.2 V", over_voltage, "0..1.2 V"),
            ("NaN parameter", nan, "NaN"),
            ("rule with a missing MF", missing_mf, "refers to MF 17")]


@pytest.mark.parametrize("label,fis,message", _bad_fis_cases(), ids=[c[0] for c in _bad_fis_cases()])
def test_invalid_controllers_are_rejected_and_the_running_one_is_untouched(rig, label, fis, message):
    active = rig["slot"].active.hash
    swaps = rig["slot"].swaps
    ack = _deploy(rig, fis)
    assert not ack["ok"]
    assert message in ack["error"], ack["error"]
    assert ack["active_hash"] == active == rig["slot"].active.hash and rig["slot"].swaps == swaps
    assert rig["recorded"][-1]["event"] == "deploy_rejected"


def test_corrupted_unsigned_and_wrongly_signed_artifacts_are_rejected(rig):
    active = rig["slot"].active.hash
    fis = example_fis(level_V=0.3, name="tamper")
    art = _artifact(rig, fis)
    corrupted = copy.deepcopy(art)
    corrupted["fis"]["outputs"][0]["mfs"][0]["params"][1] = 1.1  # edited after hashing and signing
    unsigned = {k: v for k, v in art.items() if k != "signature"}
    wrong = _artifact(rig, fis, key=load_private_key(rig["lab"]["wrong_key"]))
    resigned_edit = copy.deepcopy(art)
    resigned_edit["deployed_by"] = "someone-else"  # hash still fine, signature no longer covers it
    cases = {"hash mismatch": (corrupted, "hash mismatch"), "unsigned": (unsigned, "unsigned"),
             "wrong key": (wrong, "does not trust"), "edited after signing": (resigned_edit, "does not verify")}
    for label, (artifact, message) in cases.items():
        ack = rig["client"].deploy(artifact)
        assert not ack["ok"], label
        assert message in ack["error"], (label, ack["error"])
        assert rig["slot"].active.hash == active, label
    garbage = rig["client"].request("deploy", b"{not json")
    assert not garbage["ok"] and "not valid JSON" in garbage["error"]


def test_two_deploys_at_once_are_serialized_and_rollback_restores_the_exact_previous_hash(rig):
    first, second = example_fis(level_V=0.2, name="one", seed=5), example_fis(level_V=1.0, name="two", seed=6)
    acks: dict[str, dict] = {}

    seq = rig["client"].next_sequence()
    signed = {"one": _artifact(rig, first, sequence=seq), "two": _artifact(rig, second, sequence=seq + 1)}

    def go(name):
        acks[name] = rig["client"].deploy(signed[name])

    threads = [threading.Thread(target=go, args=(name,)) for name in ("one", "two")]
    for t in threads:  # "two" is sent while "one" is being checked: it waits in the queue, then lands after it
        t.start()
        time.sleep(0.02)
    for t in threads:
        t.join(timeout=60)
    assert acks["one"]["ok"] and acks["two"]["ok"], acks
    a, b = sorted(acks.values(), key=lambda x: x["tick"])
    assert a["tick"] < b["tick"] and b["previous_hash"] == a["hash"]  # one after the other, never interleaved
    assert rig["slot"].active.hash == b["hash"]
    ack = rig["client"].rollback(rig["signing_key"])
    assert ack["ok"], ack
    assert ack["hash"] == a["hash"] and ack["previous_hash"] == b["hash"]
    assert rig["slot"].active.hash == a["hash"]
    time.sleep(0.05)
    rows = {r[0]: r for r in rig["loop"].records[-3000:]}
    assert rows[ack["tick"]][1] == a["hash"] and rows[ack["tick"] - 1][1] == b["hash"]
    assert rig["recorded"][-1]["event"] == "rollback"
    stale = rig["client"].rollback(rig["signing_key"], expect_hash="sha256:" + "0" * 64)
    assert not stale["ok"] and "previous controller is" in stale["error"]


def test_shadow_runs_on_live_data_without_applying(rig):
    active = rig["slot"].active.hash
    fis = example_fis(level_V=0.7, name="candidate", seed=9)
    ack = _deploy(rig, fis, mode="shadow")
    assert ack["ok"] and ack["shadow_hash"] == content_hash(fis) and ack["active_hash"] == active
    time.sleep(0.1)
    rows = [r for r in rig["loop"].records[-3000:] if r[0] > ack["tick"]]
    assert rows and all(r[1] == active for r in rows) and all(r[3] is not None and r[3] > 0.6 for r in rows)
    assert rig["recorded"][-1]["event"] == "shadow"
    rig["slot"].request_clear_shadow()


def test_status_and_decimated_telemetry(rig, tmp_path):
    lab = rig["lab"]
    st = rig["client"].status()
    assert st["controller"]["hash"] == rig["slot"].active.hash
    assert {"tick", "overruns", "faults", "safe_state"} <= set(st["runtime"])
    mon = lab["pki"]["monitors"]["monitor"]
    session = zenoh.open(client_config(lab["rig"]["deploy"]["endpoint"], lab["pki"]["ca"], mon["cert"], mon["key"]))
    got: list[dict] = []
    sub = session.declare_subscriber(key("testrig", "telemetry"),
                                     lambda s: got.append(json.loads(s.payload.to_bytes())))
    time.sleep(1.0)
    sub.undeclare()
    session.close()
    rate = len(got) / 1.0
    assert 20 <= rate <= 60, f"telemetry at {rate} Hz, configured 50 Hz"
    assert {"tick", "cmd_V"} <= set(got[-1])


def test_closing_the_service_while_its_telemetry_flows_raises_nothing_in_the_tapping_thread(tmp_path, monkeypatch):
    """close() undeclares the telemetry publisher while the telemetry thread may be inside tap()'s put: the two
    never meet (before the lock, the tapping thread died with zenoh's "Already mutably borrowed" at a close)."""
    lab = make_lab(tmp_path)
    lab["rig"]["deploy"]["verify_in_subprocess"] = False
    lab["rig"]["deploy"]["telemetry_hz"] = 1_000_000  # every tap publishes
    errors: list[BaseException] = []
    monkeypatch.setattr(threading, "excepthook", lambda args: errors.append(args.exc_value))
    slot = ControllerSlot(Passive(1, 0.0), {"hash": "builtin:passive-off", "name": "passive-off"})
    taps: list = []
    service = start_deploy_service(lab["rig"], slot, lambda: {"tick": 0}, taps.append, [].append)
    stop = threading.Event()

    def telemetry() -> None:
        record = {"tick": 1, "cmd_V": [0.1], "accel_mps2": [0.0, 0.0, 0.0]}
        while not stop.is_set():
            for tap in taps:
                tap(record)

    thread = threading.Thread(target=telemetry, name="test-telemetry")
    thread.start()
    time.sleep(0.3)
    sent_before_close = service.counters["telemetry_sent"]
    service.close()
    time.sleep(0.1)  # the thread keeps tapping a closed service
    stop.set()
    thread.join(timeout=5)
    assert sent_before_close > 100 and not errors, errors
    assert service.counters["telemetry_sent"] >= sent_before_close
