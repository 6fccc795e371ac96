"""Ed25519 signatures on artifacts and commands, checked against the keys the rig trusts.

A key is named by its id, the first 16 hex digits of the SHA-256 of its raw public bytes, so the rig's
audit log says *which* configured key signed a controller without storing anything secret.
"""

from __future__ import annotations

import base64
import hashlib
from collections.abc import Sequence
from pathlib import Path

from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric import ed25519

from core.errors import ConfigError, DeployRejected
from runtime.deploy.artifact import signed_bytes

ALG = "ed25519"


def key_id(public: ed25519.Ed25519PublicKey) -> str:
    raw = public.public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)
    return hashlib.sha256(raw).hexdigest()[:16]


def load_private_key(path: str | Path) -> ed25519.Ed25519PrivateKey:
    try:
        key = serialization.load_pem_private_key(Path(path).read_bytes(), password=None)
    except (OSError, ValueError, TypeError) as exc:
        raise ConfigError(f"signing key {path}: cannot read an unencrypted PEM private key ({exc}); "
                          "make one with scripts/make_rig_pki.py") from None
    if not isinstance(key, ed25519.Ed25519PrivateKey):
        raise ConfigError(f"signing key {path}: not an Ed25519 key; artifacts are signed with Ed25519")
    return key


def load_public_key(path: str | Path) -> ed25519.Ed25519PublicKey:
    try:
        key = serialization.load_pem_public_key(Path(path).read_bytes())
    except (OSError, ValueError) as exc:
        raise ConfigError(f"trusted key {path}: cannot read a PEM public key ({exc})") from None
    if not isinstance(key, ed25519.Ed25519PublicKey):
        raise ConfigError(f"trusted key {path}: not an Ed25519 public key")
    return key


def load_trusted_keys(paths: Sequence[str | Path]) -> dict[str, ed25519.Ed25519PublicKey]:
    keys = {}
    for p in paths:
        pub = load_public_key(p)
        keys[key_id(pub)] = pub
    if not keys:
        raise ConfigError("[deploy] trusted_keys is empty: the rig would accept no artifact; "
                          "list the deployers' .ed25519.pub files")
    return keys


def sign_artifact(artifact: dict, key: ed25519.Ed25519PrivateKey) -> dict:
    """artifact with a ``signature`` {alg, key_id, value} over its canonical bytes (a new dict)."""
    unsigned = {k: v for k, v in artifact.items() if k != "signature"}
    value = key.sign(signed_bytes(unsigned))
    return {**unsigned, "signature": {"alg": ALG, "key_id": key_id(key.public_key()),
                                      "value": base64.b64encode(value).decode()}}


def verify_artifact(artifact: dict, trusted: dict[str, ed25519.Ed25519PublicKey]) -> str:
    """The id of the trusted key that signed artifact; DeployRejected when unsigned or not trusted."""
    sig = artifact.get("signature")
    if not isinstance(sig, dict) or not sig.get("value"):
        raise DeployRejected("artifact is unsigned; sign it with your Ed25519 key (quakeloop deploy --key KEYFILE)")
    if sig.get("alg") != ALG:
        raise DeployRejected(f"artifact signature algorithm {sig.get('alg')!r} not accepted; use {ALG}")
    kid = str(sig.get("key_id", ""))
    pub = trusted.get(kid)
    if pub is None:
        raise DeployRejected(f"artifact signed by key {kid or '?'}, which this rig does not trust; add its .pub "
                             "to [deploy] trusted_keys on the rig or sign with a trusted key")
    try:
        pub.verify(base64.b64decode(sig["value"], validate=True), signed_bytes(artifact))
    except (InvalidSignature, ValueError):
        raise DeployRejected(f"artifact signature does not verify against trusted key {kid}: the artifact was "
                             "altered after signing or signed with a different key") from None
    return kid
