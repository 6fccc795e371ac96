"""The deploy artifact: a FIS plus the facts that make it checkable and attributable.

``{"schema", "fis", "hash", "compat", "deployed_by", "deployed_at", "mode", "signature"}``. ``hash`` is
``sha256:`` + the SHA-256 of the FIS's canonical JSON, so the same controller has the same hash whoever
built the artifact; the Ed25519 ``signature`` covers the canonical bytes of everything except itself,
so neither the FIS nor its compatibility facts nor the deployer's name can change in transit.
"""

from __future__ import annotations

import datetime as dt
import getpass
import hashlib
import json
import socket

from core.errors import DeployRejected

SCHEMA = "quakeloop.deploy-artifact/1"
MODES = ("swap", "shadow")
MAX_ARTIFACT_BYTES = 1 << 20
_FIELDS = {"schema": str, "fis": dict, "hash": str, "compat": dict, "deployed_by": str, "deployed_at": str,
           "mode": str}


def canonical_json(obj: object) -> bytes:
    """Sorted keys, no whitespace, UTF-8: one byte string per value, whatever wrote the JSON.

    NaN/inf are written (as ``NaN``) rather than refused here, so a bad FIS still gets a hash and a
    validation message that names the field, instead of an opaque serialization error.
    """
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), ensure_ascii=False).encode()


def content_hash(fis: dict) -> str:
    return "sha256:" + hashlib.sha256(canonical_json(fis)).hexdigest()


def signed_bytes(artifact: dict) -> bytes:
    """What the signature covers: the artifact without its signature."""
    return canonical_json({k: v for k, v in artifact.items() if k != "signature"})


def who_am_i() -> str:
    return f"{getpass.getuser()}@{socket.gethostname()}"


def build_artifact(fis: dict, compat: dict, mode: str = "swap", deployed_by: str | None = None) -> dict:
    """An unsigned artifact for fis (sign it with ``signing.sign_artifact``)."""
    if mode not in MODES:
        raise DeployRejected(f"deploy mode {mode!r} unknown; use one of {MODES}")
    return {"schema": SCHEMA, "fis": fis, "hash": content_hash(fis), "compat": compat,
            "deployed_by": deployed_by or who_am_i(),
            "deployed_at": dt.datetime.now(dt.UTC).isoformat(timespec="milliseconds"), "mode": mode}


def encode(artifact: dict) -> bytes:
    return canonical_json(artifact)


def decode(payload: bytes) -> dict:
    """Parse and schema-check an artifact from the wire; checks the content hash too."""
    if len(payload) > MAX_ARTIFACT_BYTES:
        raise DeployRejected(f"artifact is {len(payload)} bytes, more than {MAX_ARTIFACT_BYTES}; a FIS is a few kB")
    try:
        artifact = json.loads(payload)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DeployRejected(f"artifact is not valid JSON ({exc}); was it corrupted in transit?") from None
    if not isinstance(artifact, dict):
        raise DeployRejected("artifact must be a JSON object")
    check_schema(artifact)
    check_hash(artifact)
    return artifact


def check_schema(artifact: dict) -> None:
    if artifact.get("schema") != SCHEMA:
        raise DeployRejected(f"artifact schema {artifact.get('schema')!r} unknown; this rig accepts {SCHEMA!r} "
                             "(update quakeloop on the deploying machine)")
    for key, kind in _FIELDS.items():
        if not isinstance(artifact.get(key), kind):
            raise DeployRejected(f"artifact field {key!r} is missing or not a {kind.__name__}")
    if artifact["mode"] not in MODES:
        raise DeployRejected(f"artifact mode {artifact['mode']!r} unknown; use one of {MODES}")


def check_hash(artifact: dict) -> None:
    actual = content_hash(artifact["fis"])
    if actual != artifact["hash"]:
        raise DeployRejected(f"artifact hash mismatch: it claims {artifact['hash']} but its FIS hashes to {actual}; "
                             "the artifact was corrupted or edited after it was built: rebuild and redeploy")
