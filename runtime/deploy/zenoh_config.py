"""The ``[deploy]`` section of the rig config, and the Zenoh configs built from it.

Security model (zenoh's own mechanisms, verified in tests/integration/test_deploy_acl.py):
- the rig's session is a Zenoh *router* listening only on the configured ``tls/`` endpoint, with
  mutual TLS: a peer without a certificate signed by the lab CA cannot even open a session;
- access control, default deny: only certificate common names listed in ``deployers`` may query the
  deploy and rollback keys; ``deployers`` and ``monitors`` may query status and subscribe telemetry;
- scouting (multicast and gossip) is off: peers connect to the explicit endpoint only.
The artifact is additionally Ed25519-signed (``signing.py``), checked against ``trusted_keys``.

``[deploy]`` keys (paths are relative to the rig config's directory)::

    enabled = true
    rig_name = "ncree"                  # optional; default: the rig's name. Keys: quakeloop/rig/<name>/...
    endpoint = "tls/127.0.0.1:7447"     # where the rig listens (the deployer connects there)
    ca = "deploy/pki/ca.pem"            # lab CA (trust root for both sides)
    cert = "deploy/pki/rig.pem"         # rig server certificate (SAN = the endpoint's host)
    key = "deploy/pki/rig.key"
    deployers = ["deployer"]            # client-cert CNs allowed to deploy / roll back
    monitors = ["monitor"]              # client-cert CNs allowed status + telemetry
    trusted_keys = ["deploy/pki/deployer.ed25519.pub"]
    audit_log = "../runs/deploy_audit.jsonl"
    telemetry_hz = 50
    tick_budget_fraction = 0.2          # a controller may use this share of a tick (worst case)
    preflight_system = "miso"           # software plant for the pre-flight ("" = by damper count)
    preflight_record = "el_centro"
    preflight_pga_gal = 100
    server_preflight = false            # re-run the pre-flight simulation on the rig too
    swap_timeout_s = 2.0                # how long the loop may take to reach a tick boundary

    [deploy.client]                     # the deploying machine's side (CLI flags override)
    cert = "deploy/pki/deployer.pem"
    key = "deploy/pki/deployer.key"
    signing_key = "deploy/pki/deployer.ed25519.key"
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from core.errors import ConfigError

KEY_PREFIX = "quakeloop/rig"
ACL_MESSAGES_DEPLOY = ["query", "reply", "declare_queryable"]
ACL_MESSAGES_MONITOR = ["query", "reply", "declare_queryable", "declare_subscriber", "put"]
_KNOWN = {"enabled", "rig_name", "endpoint", "ca", "cert", "key", "deployers", "monitors", "trusted_keys",
          "audit_log", "telemetry_hz", "tick_budget_fraction", "preflight_system", "preflight_record",
          "preflight_pga_gal", "server_preflight", "swap_timeout_s", "client", "sensors", "dampers", "v_max_V",
          "rate_hz", "verify_in_subprocess"}


def key(rig_name: str, what: str) -> str:
    """``quakeloop/rig/<rig>/<what>``, what in deploy, rollback, status, telemetry."""
    return f"{KEY_PREFIX}/{rig_name}/{what}"


def _no_scouting() -> dict:
    return {"multicast": {"enabled": False}, "gossip": {"enabled": False}}


@dataclass
class DeployConfig:
    """The validated ``[deploy]`` section, paths resolved."""

    enabled: bool
    endpoint: str
    ca: Path
    cert: Path | None
    key: Path | None
    deployers: list[str]
    monitors: list[str]
    trusted_keys: list[Path]
    audit_log: Path | None
    telemetry_hz: float = 50.0
    server_preflight: bool = False
    swap_timeout_s: float = 2.0
    verify_in_subprocess: bool = True
    client: dict = field(default_factory=dict)
    raw: dict = field(default_factory=dict)

    @classmethod
    def from_section(cls, section: dict | None, base_dir: Path, need_server: bool = True) -> DeployConfig:
        """Check types and files; need_server=False for the deploying machine (no rig key needed there)."""
        if not isinstance(section, dict):
            raise ConfigError("rig config has no [deploy] section; add one (see runtime/deploy/zenoh_config.py)")
        unknown = set(section) - _KNOWN
        if unknown:
            raise ConfigError(f"[deploy]: unknown key(s) {sorted(unknown)}; known: {sorted(_KNOWN)}")
        endpoint = str(section.get("endpoint", ""))
        if not endpoint.startswith("tls/"):
            raise ConfigError(f"[deploy] endpoint {endpoint!r} must be a tls/HOST:PORT endpoint (mutual TLS is what "
                              "lets the rig tell deployers from everyone else), e.g. tls/127.0.0.1:7447")

        def path(name: str, required: bool) -> Path | None:
            value = section.get(name)
            if not value:
                if required:
                    raise ConfigError(f"[deploy] {name} is missing; make the lab PKI with scripts/make_rig_pki.py")
                return None
            p = Path(value) if Path(value).is_absolute() else base_dir / value
            if not p.exists() and name != "audit_log":
                raise ConfigError(f"[deploy] {name} = {value!r}: {p} does not exist")
            return p

        deployers = [str(x) for x in section.get("deployers", [])]
        if need_server and not deployers:
            raise ConfigError("[deploy] deployers is empty: nobody could deploy; list the deployers' certificate CNs")
        trusted = [path_ for v in section.get("trusted_keys", [])
                   for path_ in [Path(v) if Path(v).is_absolute() else base_dir / v]]
        if need_server:
            missing = [str(p) for p in trusted if not p.exists()]
            if missing or not trusted:
                raise ConfigError(f"[deploy] trusted_keys: {missing or 'none listed'}; "
                                  "list existing .ed25519.pub files")
        client = dict(section.get("client") or {})
        for k in ("cert", "key", "signing_key"):
            if client.get(k) and not Path(client[k]).is_absolute():
                client[k] = str(base_dir / client[k])
        return cls(bool(section.get("enabled", False)), endpoint, path("ca", True),  # type: ignore[arg-type]
                   path("cert", need_server), path("key", need_server), deployers,
                   [str(x) for x in section.get("monitors", [])], trusted, path("audit_log", False),
                   float(section.get("telemetry_hz", 50.0)), bool(section.get("server_preflight", False)),
                   float(section.get("swap_timeout_s", 2.0)), bool(section.get("verify_in_subprocess", True)),
                   client, dict(section))


def acl(rig_name: str, deployers: list[str], monitors: list[str]) -> dict:
    """Default deny; deployers: deploy + rollback; deployers and monitors: status + telemetry."""
    rules = [{"id": "deploy", "permission": "allow", "flows": ["ingress", "egress"], "messages": ACL_MESSAGES_DEPLOY,
              "key_exprs": [key(rig_name, "deploy"), key(rig_name, "rollback")]},
             {"id": "monitor", "permission": "allow", "flows": ["ingress", "egress"],
              "messages": ACL_MESSAGES_MONITOR, "key_exprs": [key(rig_name, "status"), key(rig_name, "telemetry")]}]
    subjects = [{"id": "deployers", "cert_common_names": deployers}]
    policies = [{"rules": ["deploy", "monitor"], "subjects": ["deployers"]}]
    if monitors:
        subjects.append({"id": "monitors", "cert_common_names": monitors})
        policies.append({"rules": ["monitor"], "subjects": ["monitors"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


def server_config(cfg: DeployConfig, rig_name: str) -> zenoh.Config:
    """The rig's router: TLS listener only, mTLS required, ACL on, no scouting."""
    conf = {"mode": "router", "scouting": _no_scouting(),
            "listen": {"endpoints": [cfg.endpoint]}, "connect": {"endpoints": []},
            "transport": {"link": {"tls": {"root_ca_certificate": str(cfg.ca), "listen_certificate": str(cfg.cert),
                                           "listen_private_key": str(cfg.key), "enable_mtls": True}}},
            "access_control": acl(rig_name, cfg.deployers, cfg.monitors),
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
