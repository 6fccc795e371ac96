"""Artifact hashing and Ed25519 signing: stable hashes, tamper evidence, trusted keys only."""

from __future__ import annotations

import copy
import json

import pytest

from core.errors import ConfigError, DeployRejected
from runtime.deploy import artifact as art
from runtime.deploy.pki import make_signing_key
from runtime.deploy.signing import key_id, load_private_key, load_trusted_keys, sign_artifact, verify_artifact
from runtime.deploy.standin import example_fis


@pytest.fixture()
def keys(tmp_path):
    good, good_pub = make_signing_key(tmp_path, "good")
    bad, _ = make_signing_key(tmp_path, "bad")
    return load_private_key(good), load_private_key(bad), load_trusted_keys([good_pub])


def test_content_hash_ignores_key_order_and_whitespace():
    fis = example_fis()
    shuffled = json.loads(json.dumps(dict(reversed(list(fis.items())))), object_pairs_hook=dict)
    assert art.content_hash(fis) == art.content_hash(shuffled)
    assert art.content_hash(fis).startswith("sha256:") and len(art.content_hash(fis)) == 7 + 64
    other = copy.deepcopy(fis)
    other["outputs"][0]["mfs"][0]["params"][1] = 0.61
    assert art.content_hash(other) != art.content_hash(fis)


def test_signed_artifact_round_trips_over_the_wire(keys):
    good, _, trusted = keys
    a = sign_artifact(art.build_artifact(example_fis(), {"rig": "r"}, deployed_by="alice"), good)
    decoded = art.decode(art.encode(a))
    assert verify_artifact(decoded, trusted) == key_id(good.public_key())
    assert decoded["deployed_by"] == "alice" and decoded["mode"] == "swap"


def test_tampering_is_detected(keys):
    good, bad, trusted = keys
    a = sign_artifact(art.build_artifact(example_fis(), {"rig": "r"}), good)
    edited = copy.deepcopy(a)
    edited["fis"]["rules"][0]["weight"] = 0.5
    with pytest.raises(DeployRejected, match="hash mismatch"):
        art.decode(art.encode(edited))
    relabeled = copy.deepcopy(a)
    relabeled["compat"]["rig"] = "other"
    with pytest.raises(DeployRejected, match="does not verify"):
        verify_artifact(art.decode(art.encode(relabeled)), trusted)
    with pytest.raises(DeployRejected, match="unsigned"):
        verify_artifact({k: v for k, v in a.items() if k != "signature"}, trusted)
    with pytest.raises(DeployRejected, match="does not trust"):
        verify_artifact(sign_artifact(a, bad), trusted)


@pytest.mark.parametrize("payload,message", [(b"\xff\xfe", "not valid JSON"), (b"[1]", "JSON object"),
                                             (b'{"schema": "x"}', "schema"),
                                             (b"{" + b" " * (1 << 20) + b"}", "bytes")])
def test_malformed_payloads_are_refused_with_a_reason(payload, message):
    with pytest.raises(DeployRejected, match=message):
        art.decode(payload)


def test_no_trusted_keys_is_a_config_error():
    with pytest.raises(ConfigError, match="trusted_keys is empty"):
        load_trusted_keys([])


def test_unknown_mode_is_refused():
    with pytest.raises(DeployRejected, match="mode"):
        art.build_artifact(example_fis(), {}, mode="yolo")
