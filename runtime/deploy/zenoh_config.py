"""The ``[deploy]`` section of the rig config, and the Zenoh configs built from it.

Security model (zenoh's own mechanisms, verified in tests/integration/test_deploy_acl.py):
- the rig's session is a Zenoh *router* listening only on the configured ``tls/`` endpoint, with
  mutual TLS: a peer without a certificate signed by the lab CA cannot even open a session;
- access control, default deny, and clients may only *ask*: the rig alone declares the queryables and
  publishes telemetry (no client may declare a queryable or put anywhere, so none can answer in the
  rig's name or forge telemetry). Each deployer may query only its own keys
  ``.../deploy/<CN>`` and ``.../rollback/<CN>``: the last key chunk the rig sees *is* the TLS-authenticated
  certificate CN, which is how the service binds a signing key to the sender. Deployers and monitors may
  query status and subscribe to telemetry;
- scouting (multicast and gossip) is off: peers connect to the explicit endpoint only;
- no message larger than ``MAX_MESSAGE_BYTES`` is accepted by the rig's link layer (nothing bigger is buffered).
The artifact is additionally Ed25519-signed (``signing.py``) with the key listed for its sender's CN.

``[deploy]`` keys (paths are relative to the rig config's directory)::

    enabled = true
    rig_name = "ncree"                  # optional; default: the rig's name. Keys: quakeloop/rig/<name>/...
    endpoint = "tls/127.0.0.1:7447"     # where the rig listens (the deployer connects there)
    ca = "deploy/pki/ca.pem"            # lab CA (trust root for both sides)
    cert = "deploy/pki/rig.pem"         # rig server certificate (SAN = the endpoint's host)
    key = "deploy/pki/rig.key"
    deployers = { deployer = "deploy/pki/deployer.ed25519.pub" }  # client-cert CN -> its signing key(s)
    monitors = ["monitor"]              # client-cert CNs allowed status + telemetry
    audit_log = "../runs/deploy_audit.jsonl"
    telemetry_hz = 50
    tick_budget_fraction = 0.2          # a controller may use this share of a tick (worst case)
    preflight_system = "miso"           # software plant for the pre-flight ("" = by damper count)
    preflight_record = "el_centro"
    preflight_pga_gal = 100
    server_preflight = false            # re-run the pre-flight simulation on the rig too
    swap_timeout_s = 2.0                # how long the loop may take to reach a tick boundary
    validation_budget_s = 20.0          # a deploy's checks on the rig stop (refused) after this long
    queue_depth = 2                     # deploys waiting behind the current one; more are refused at once
    deploys_per_minute = 6              # per deployer CN; more are refused at once (rollbacks are exempt)
    artifact_ttl_s = 600                # a signed artifact / rollback is refused this long after signing

    [deploy.client]                     # the deploying machine's side (CLI flags override)
    cert = "deploy/pki/deployer.pem"
    key = "deploy/pki/deployer.key"
    signing_key = "deploy/pki/deployer.ed25519.key"
"""

from __future__ import annotations

import json
import re
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from core.errors import ConfigError

KEY_PREFIX = "quakeloop/rig"
#: what a client sends into the rig (ingress) and what the rig sends back (egress); nothing else passes
ACL_ASK = ["query"]
ACL_ANSWER = ["reply", "declare_queryable"]
ACL_SUBSCRIBE = ["declare_subscriber"]
ACL_TELEMETRY = ["put", "declare_subscriber"]
#: largest message the rig's links accept: an artifact (``artifact.MAX_ARTIFACT_BYTES``) plus framing
MAX_MESSAGE_BYTES = (1 << 20) + (64 << 10)
#: a CN is a key chunk: no '/', wildcards or zenoh's reserved characters
_CN = re.compile(r"[A-Za-z0-9_.@+-]{1,64}")
_KNOWN = {"enabled", "rig_name", "endpoint", "ca", "cert", "key", "deployers", "monitors",
          "audit_log", "telemetry_hz", "tick_budget_fraction", "preflight_system", "preflight_record",
          "preflight_pga_gal", "server_preflight", "swap_timeout_s", "client", "sensors", "dampers", "v_max_V",
          "rate_hz", "verify_in_subprocess", "validation_budget_s", "queue_depth", "deploys_per_minute",
          "artifact_ttl_s"}


def key(rig_name: str, what: str, cn: str | None = None) -> str:
    """``quakeloop/rig/<rig>/<what>[/<cn>]``: what in deploy, rollback (with the sender's CN), status, telemetry."""
    return f"{KEY_PREFIX}/{rig_name}/{what}" + (f"/{cn}" if cn is not None else "")


def check_cn(cn: str, where: str) -> str:
    if not isinstance(cn, str) or not _CN.fullmatch(cn):
        raise ConfigError(f"{where}: certificate CN {cn!r} must be 1-64 letters, digits or _ . @ + - (it becomes a "
                          "Zenoh key chunk); reissue the certificate with such a CN")
    return cn


def _no_scouting() -> dict:
    return {"multicast": {"enabled": False}, "gossip": {"enabled": False}}


@dataclass
class DeployConfig:
    """The validated ``[deploy]`` section, paths resolved."""

    enabled: bool
    endpoint: str
    ca: Path | None
    cert: Path | None
    key: Path | None
    deployers: dict[str, list[Path]]  # CN -> the signing keys that CN may sign with
    monitors: list[str]
    audit_log: Path | None
    telemetry_hz: float = 50.0
    server_preflight: bool = False
    swap_timeout_s: float = 2.0
    verify_in_subprocess: bool = True
    validation_budget_s: float = 20.0
    queue_depth: int = 2
    deploys_per_minute: float = 6.0
    artifact_ttl_s: float = 600.0
    client: dict = field(default_factory=dict)
    raw: dict = field(default_factory=dict)

    @property
    def trusted_keys(self) -> list[Path]:
        """Every deployer's signing keys (what the verifier loads)."""
        return [p for paths in self.deployers.values() for p in paths]

    @classmethod
    def from_section(cls, section: dict | None, base_dir: Path, need_server: bool = True,
                     need_endpoint: bool = True) -> DeployConfig:
        """Check types and files; need_server=False for the deploying machine (no rig key needed there),
        need_endpoint=False for a dry run (validation only: nothing is sent, so no endpoint or CA is needed)."""
        if not isinstance(section, dict):
            raise ConfigError("rig config has no [deploy] section; add one (see runtime/deploy/zenoh_config.py)")
        if "trusted_keys" in section:
            raise ConfigError("[deploy] trusted_keys: replaced by deployers = { CN = \"CN.ed25519.pub\" }, which binds "
                              "each signing key to the certificate CN allowed to send it; move the keys there")
        unknown = set(section) - _KNOWN
        if unknown:
            raise ConfigError(f"[deploy]: unknown key(s) {sorted(unknown)}; known: {sorted(_KNOWN)}")
        endpoint = str(section.get("endpoint", ""))
        if need_endpoint and not endpoint.startswith("tls/"):
            raise ConfigError(f"[deploy] endpoint {endpoint!r} must be a tls/HOST:PORT endpoint (mutual TLS is what "
                              "lets the rig tell deployers from everyone else), e.g. tls/127.0.0.1:7447")

        def resolve(value: str) -> Path:
            return Path(value) if Path(value).is_absolute() else base_dir / value

        def path(name: str, required: bool) -> Path | None:
            value = section.get(name)
            if not value:
                if required:
                    raise ConfigError(f"[deploy] {name} is missing; make the lab PKI with scripts/make_rig_pki.py")
                return None
            p = resolve(str(value))
            if not p.exists() and name != "audit_log":
                raise ConfigError(f"[deploy] {name} = {value!r}: {p} does not exist")
            return p

        deployers = _deployers(section.get("deployers", {}), resolve, need_server)
        monitors = [check_cn(str(x), "[deploy] monitors") for x in section.get("monitors", [])]
        both = sorted(set(deployers) & set(monitors))
        if both:
            raise ConfigError(f"[deploy] {both} listed as deployer and monitor; a CN has one role")
        client = dict(section.get("client") or {})
        for k in ("cert", "key", "signing_key"):
            if client.get(k) and not Path(client[k]).is_absolute():
                client[k] = str(base_dir / client[k])
        return cls(bool(section.get("enabled", False)), endpoint, path("ca", need_endpoint),
                   path("cert", need_server), path("key", need_server), deployers, monitors,
                   path("audit_log", False), _number(section, "telemetry_hz", 50.0, 0.0, 1e6),
                   bool(section.get("server_preflight", False)), _number(section, "swap_timeout_s", 2.0, 0.01, 600),
                   bool(section.get("verify_in_subprocess", True)),
                   _number(section, "validation_budget_s", 20.0, 0.5, 3600),
                   int(_number(section, "queue_depth", 2, 0, 64)),
                   _number(section, "deploys_per_minute", 6.0, 0.1, 6000),
                   _number(section, "artifact_ttl_s", 600.0, 5.0, 86400), client, dict(section))


def _number(section: dict, name: str, default: float, lo: float, hi: float) -> float:
    value = section.get(name, default)
    if isinstance(value, bool) or not isinstance(value, int | float) or not lo <= value <= hi:
        raise ConfigError(f"[deploy] {name} = {value!r}: expected a number in {lo:g}..{hi:g}")
    return float(value)


def _deployers(raw: object, resolve: Callable[[str], Path], need_server: bool) -> dict[str, list[Path]]:
    """``{CN = "key.pub"}`` or ``{CN = ["k1.pub", "k2.pub"]}``: each signing key belongs to one certificate CN."""
    if isinstance(raw, list):
        raise ConfigError("[deploy] deployers must map each certificate CN to its signing key file(s), e.g. "
                          "deployers = { alice = \"deploy/pki/alice.ed25519.pub\" }: a key is accepted only from "
                          "the CN it is listed under")
    if not isinstance(raw, dict):
        raise ConfigError("[deploy] deployers must be a table { CN = \"key.ed25519.pub\" }")
    out: dict[str, list[Path]] = {}
    for cn, keys in raw.items():
        check_cn(cn, "[deploy] deployers")
        paths = [resolve(str(k)) for k in ([keys] if isinstance(keys, str) else keys if isinstance(keys, list) else [])]
        if not paths:
            raise ConfigError(f"[deploy] deployers.{cn}: give the signing key file(s) of {cn!r}")
        missing = [str(p) for p in paths if not p.exists()]
        if need_server and missing:
            raise ConfigError(f"[deploy] deployers.{cn}: {missing} do not exist; list existing .ed25519.pub files")
        out[cn] = paths
    if need_server and not out:
        raise ConfigError("[deploy] deployers is empty: nobody could deploy; map the deployers' certificate CNs "
                          "to their signing keys")
    return out


def acl(rig_name: str, deployers: list[str], monitors: list[str]) -> dict:
    """Default deny. Clients only ask (query, subscribe); only the rig answers (reply) and publishes (put).

    Each deployer's query is allowed on its own ``deploy/<CN>`` and ``rollback/<CN>`` keys only, so the CN
    in the key the rig receives is the one TLS authenticated. No ``declare_queryable`` or ``put`` is
    allowed *into* the rig from anyone: a client cannot stand in for the rig's status or deploy service,
    nor publish telemetry, nor receive copies of another deployer's artifacts.
    """
    status, telemetry = key(rig_name, "status"), key(rig_name, "telemetry")
    rules = [{"id": "ask-status", "permission": "allow", "flows": ["ingress"], "messages": ACL_ASK,
              "key_exprs": [status]},
             {"id": "answer-status", "permission": "allow", "flows": ["egress"], "messages": ACL_ANSWER,
              "key_exprs": [status]},
             {"id": "subscribe-telemetry", "permission": "allow", "flows": ["ingress"], "messages": ACL_SUBSCRIBE,
              "key_exprs": [telemetry]},
             {"id": "receive-telemetry", "permission": "allow", "flows": ["egress"], "messages": ACL_TELEMETRY,
              "key_exprs": [telemetry]}]
    readers = ["ask-status", "answer-status", "subscribe-telemetry", "receive-telemetry"]
    subjects, policies = [], []
    for i, cn in enumerate(deployers):
        own = [key(rig_name, "deploy", cn), key(rig_name, "rollback", cn)]
        rules += [{"id": f"ask-{i}", "permission": "allow", "flows": ["ingress"], "messages": ACL_ASK,
                   "key_exprs": own},
                  {"id": f"answer-{i}", "permission": "allow", "flows": ["egress"], "messages": ACL_ANSWER,
                   "key_exprs": own}]
        subjects.append({"id": f"deployer-{i}", "cert_common_names": [cn]})
        policies.append({"rules": [f"ask-{i}", f"answer-{i}", *readers], "subjects": [f"deployer-{i}"]})
    if monitors:
        subjects.append({"id": "monitors", "cert_common_names": monitors})
        policies.append({"rules": readers, "subjects": ["monitors"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


def server_config(cfg: DeployConfig, rig_name: str) -> zenoh.Config:
    """The rig's router: TLS listener only, mTLS required, ACL on, no scouting."""
    conf = {"mode": "router", "scouting": _no_scouting(),
            "listen": {"endpoints": [cfg.endpoint]}, "connect": {"endpoints": []},
            "transport": {"link": {"tls": {"root_ca_certificate": str(cfg.ca), "listen_certificate": str(cfg.cert),
                                           "listen_private_key": str(cfg.key), "enable_mtls": True},
                                   "rx": {"max_message_size": MAX_MESSAGE_BYTES}}},
            "access_control": acl(rig_name, list(cfg.deployers), cfg.monitors),
            "adminspace": {"enabled": False}}
    return zenoh.Config.from_json5(json.dumps(conf))


def client_config(endpoint: str, ca: str | Path, cert: str | Path | None, key_: str | Path | None,
                  timeout_ms: int = 3000) -> zenoh.Config:
    """A deployer/monitor client: connects to the rig's endpoint only, presents its client certificate."""
    tls: dict = {"root_ca_certificate": str(ca), "enable_mtls": cert is not None}
    if cert is not None:
        tls.update(connect_certificate=str(cert), connect_private_key=str(key_))
    conf = {"mode": "client", "scouting": _no_scouting(),
            "connect": {"endpoints": [endpoint], "timeout_ms": timeout_ms, "exit_on_failure": True},
            "listen": {"endpoints": []}, "transport": {"link": {"tls": tls}}}
    return zenoh.Config.from_json5(json.dumps(conf))
