"""The deploying machine's side: one Zenoh client session to the rig, one query per request.

A refused TLS handshake (no or foreign certificate) fails at ``open``; a certificate the rig's ACL
does not allow on a key gets no reply at all (Zenoh drops the query silently), so "no reply" is
reported as "not reachable or not authorized", naming the key and the certificate used.

Deploys and rollbacks go to ``.../deploy/<CN>`` and ``.../rollback/<CN>``, CN being this client's own
certificate's: the rig's ACL lets each certificate reach only its own keys. Each request carries the
next sequence number, which the client reads from the rig's status just before signing.
"""

from __future__ import annotations

import datetime as dt
import json
import time
from pathlib import Path

import zenoh
from cryptography import x509
from cryptography.hazmat.primitives.asymmetric import ed25519
from cryptography.x509.oid import NameOID

from core.errors import ConfigError, DeployRejected
from runtime.deploy.artifact import DEFAULT_TTL_S, build_artifact, encode, peek_size, stamp, utc_now, who_am_i
from runtime.deploy.service import ROLLBACK_SCHEMA
from runtime.deploy.signing import sign_artifact
from runtime.deploy.zenoh_config import check_cn, client_config, key


class DeployClient:
    """Talks to one rig; use as a context manager."""

    def __init__(self, endpoint: str, rig_name: str, ca: str | Path, cert: str | Path | None,
                 cert_key: str | Path | None, timeout_s: float = 30.0, connect_timeout_s: float = 3.0) -> None:
        """timeout_s: per query; connect_timeout_s: the TLS session's open (an emulated VM needs tens of s)."""
        self.endpoint, self.rig_name, self.cert = endpoint, rig_name, cert
        self.timeout_s = timeout_s
        self.cn = certificate_cn(cert) if cert else None
        try:
            self.session = zenoh.open(client_config(endpoint, ca, cert, cert_key,
                                                    timeout_ms=round(connect_timeout_s * 1000)))
        except zenoh.ZError as exc:
            raise DeployRejected(f"cannot open a TLS session to rig {rig_name!r} at {endpoint}: {exc}. The rig refuses "
                                 "peers without a client certificate signed by the lab CA; pass --cert/--cert-key "
                                 "(or [deploy.client]) and check the rig is running") from None

    def close(self) -> None:
        self.session.close()

    def __enter__(self) -> DeployClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def request(self, what: str, payload: bytes | None = None, timeout_s: float | None = None) -> dict:
        """One query on quakeloop/rig/<rig>/<what>[/<CN>]; the rig's JSON reply (``ok`` false for a refusal)."""
        ke = key(self.rig_name, what, self.cn if what in ("deploy", "rollback") else None)
        if payload is not None:
            peek_size(len(payload))  # the rig's links drop anything much larger without a reply: say why here
        replies = self.session.get(ke, payload=payload, timeout=timeout_s or self.timeout_s)
        for reply in replies:
            if reply.ok is not None:
                return json.loads(reply.ok.payload.to_bytes())
            err = reply.err  # a reply is ok or err
            detail = "" if err is None else err.payload.to_bytes().decode(errors="replace")
            raise DeployRejected(f"rig {self.rig_name!r} answered {ke} with an error: {detail}")
        raise DeployRejected(f"no answer on {ke} from rig {self.rig_name!r} at {self.endpoint}: the rig is not "
                             f"running a deploy service, or certificate {str(self.cert)!r} is not authorized for "
                             "this key by the rig's access control ([deploy] deployers / monitors)")

    def next_sequence(self) -> int:
        """One above the rig's newest accepted sequence: what the next signed request must carry."""
        return int(self.status().get("sequence", 0)) + 1

    def deploy(self, signed_artifact: dict) -> dict:
        t0 = time.perf_counter()
        ack = self.request("deploy", encode(signed_artifact))
        ack["round_trip_ms"] = round((time.perf_counter() - t0) * 1e3, 2)
        return ack

    def sign_and_deploy(self, fis: dict, compat: dict, signing_key: ed25519.Ed25519PrivateKey,
                        mode: str = "swap") -> dict:
        """Build the artifact with the rig's next sequence, sign it, send it."""
        artifact = build_artifact(fis, compat, mode, sequence=self.next_sequence())
        return self.deploy(sign_artifact(artifact, signing_key))

    def rollback(self, signing_key: ed25519.Ed25519PrivateKey, expect_hash: str | None = None,
                 sequence: int | None = None) -> dict:
        now = utc_now()
        req = {"schema": ROLLBACK_SCHEMA, "rig": self.rig_name, "requested_by": who_am_i(),
               "requested_at": stamp(now), "expires_at": stamp(now + dt.timedelta(seconds=DEFAULT_TTL_S)),
               "sequence": sequence if sequence is not None else self.next_sequence()}
        if expect_hash:
            req["expect_hash"] = expect_hash
        t0 = time.perf_counter()
        ack = self.request("rollback", encode(sign_artifact(req, signing_key)))
        ack["round_trip_ms"] = round((time.perf_counter() - t0) * 1e3, 2)
        return ack

    def status(self) -> dict:
        return self.request("status", timeout_s=min(self.timeout_s, 5.0))


def certificate_cn(cert: str | Path) -> str:
    """The common name of a PEM certificate: the identity the rig's ACL knows this client by."""
    try:
        parsed = x509.load_pem_x509_certificate(Path(cert).read_bytes())
    except (OSError, ValueError) as exc:
        raise ConfigError(f"client certificate {cert}: cannot read a PEM certificate ({exc})") from None
    names = parsed.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
    if not names:
        raise ConfigError(f"client certificate {cert} has no common name; the rig identifies deployers by it")
    return check_cn(str(names[0].value), f"client certificate {cert}")
