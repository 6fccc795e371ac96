"""The deploy artifact: a FIS plus the facts that make it checkable and attributable.

``{"schema", "fis", "hash", "compat", "deployed_by", "deployed_at", "expires_at", "sequence", "mode",
"signature"}``. ``hash`` is ``sha256:`` + the SHA-256 of the FIS's canonical JSON, so the same controller
has the same hash whoever built the artifact; the Ed25519 ``signature`` covers the canonical bytes of
everything except itself, so neither the FIS nor its compatibility facts nor the deployer's name can
change in transit.

Why ``sequence`` and ``expires_at``: a valid signature says who made an artifact, not that it is wanted
*now*. The rig keeps one counter per rig (every deploy and rollback it accepts raises it) and refuses a
request whose signed ``sequence`` is not above it, so an old artifact or rollback replayed is refused; a
signed request also expires (``[deploy] artifact_ttl_s``), so one captured and held back is refused later.
"""

from __future__ import annotations

import datetime as dt
import getpass
import hashlib
import json
import socket

from core.errors import DeployRejected

SCHEMA = "quakeloop.deploy-artifact/2"
MODES = ("swap", "shadow")
MAX_ARTIFACT_BYTES = 1 << 20
_FIELDS = {"schema": str, "fis": dict, "hash": str, "compat": dict, "deployed_by": str, "deployed_at": str,
           "expires_at": str, "sequence": int, "mode": str}
#: how long a signed artifact or rollback stays valid by default (the rig's ``artifact_ttl_s`` caps it)
DEFAULT_TTL_S = 300.0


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


def utc_now() -> dt.datetime:
    return dt.datetime.now(dt.UTC)


def stamp(when: dt.datetime) -> str:
    return when.isoformat(timespec="milliseconds")


def build_artifact(fis: dict, compat: dict, mode: str = "swap", deployed_by: str | None = None, *,
                   sequence: int = 1, ttl_s: float = DEFAULT_TTL_S) -> dict:
    """An unsigned artifact for fis (sign it with ``signing.sign_artifact``).

    sequence: above the rig's current one (``quakeloop status`` shows it; ``DeployClient`` asks for it).
    """
    if mode not in MODES:
        raise DeployRejected(f"deploy mode {mode!r} unknown; use one of {MODES}")
    now = utc_now()
    return {"schema": SCHEMA, "fis": fis, "hash": content_hash(fis), "compat": compat,
            "deployed_by": deployed_by or who_am_i(), "deployed_at": stamp(now),
            "expires_at": stamp(now + dt.timedelta(seconds=ttl_s)), "sequence": int(sequence), "mode": mode}


def check_fresh(request: dict, issued_key: str, min_sequence: int, max_ttl_s: float, what: str) -> int:
    """The request's signed sequence, if it is at least min_sequence and the request is still valid.

    Refused: a sequence already used (a replay, or a request overtaken by a newer one), an expired request,
    one issued in the future (a clock off by more than a minute) or one valid for longer than the rig allows.
    """
    seq = request.get("sequence")
    if not isinstance(seq, int) or isinstance(seq, bool) or seq < 1:
        raise DeployRejected(f"{what} has no valid sequence number; rebuild it with this quakeloop version")
    if seq < min_sequence:
        raise DeployRejected(f"{what} sequence {seq} is not newer than the rig's {min_sequence - 1}: a replayed or "
                             "overtaken request; build a new one (quakeloop asks the rig for its sequence)")
    try:
        issued = dt.datetime.fromisoformat(str(request.get(issued_key)))
        expires = dt.datetime.fromisoformat(str(request.get("expires_at")))
    except ValueError:
        raise DeployRejected(f"{what} has no valid {issued_key} / expires_at times (ISO 8601, UTC)") from None
    if issued.tzinfo is None or expires.tzinfo is None:
        raise DeployRejected(f"{what} times must carry a UTC offset")
    now = utc_now()
    if issued > now + dt.timedelta(seconds=60):
        ahead_s = (issued - now).total_seconds()
        raise DeployRejected(f"{what} was issued {ahead_s:.0f} s in the future; check the clocks")
    if now > expires:
        raise DeployRejected(f"{what} expired at {stamp(expires)} (issued {stamp(issued)}); build and send a new one "
                             "(or check the clocks)")
    if (expires - issued).total_seconds() > max_ttl_s:
        raise DeployRejected(f"{what} is valid for {(expires - issued).total_seconds():.0f} s, longer than this rig's "
                             f"artifact_ttl_s = {max_ttl_s:g} s; build it with a shorter validity")
    return seq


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


def peek_size(payload_len: int) -> None:
    """The size check that runs before anything is copied out of the transport (the rig's Zenoh callback)."""
    if payload_len > MAX_ARTIFACT_BYTES:
        raise DeployRejected(f"request is {payload_len} bytes, more than {MAX_ARTIFACT_BYTES}; a FIS is a few kB")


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
