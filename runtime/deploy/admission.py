"""Admitting a deploy artifact: wire bytes in, a checked, compiled controller and its facts out.

Decode (schema, content hash), signature against the rig's trusted keys, the key bound to the sender's
certificate CN, freshness (sequence above the rig's, not expired), the rig it was built for, then
``validation.validate`` (structure, compile, timing, pre-flight) within a time budget. One function for
both places it runs: the rig's verifier process (``verifier.py``, the default), which pickles the
compiled controller back to the runtime, and the runtime's own deploy thread when
``[deploy] verify_in_subprocess = false``.

Why all of it in the verifier process: every step holds the GIL the loop thread needs. Measured in the
runtime process on a slow day: decode 0.2 ms, signature 0.5 ms, parse 0.4 ms, compile 1.1-2.3 ms; the
compile alone outlasts the loop's idle time in a 1 ms period. What is left in the runtime is unpickling
the arrays (~0.2 ms) and one first evaluation, each run while the loop sleeps.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

from core.errors import DeployRejected
from runtime.controllers import Controller
from runtime.deploy import artifact as art
from runtime.deploy.signing import verify_artifact
from runtime.deploy.validation import RigFacts, validate


@dataclass
class Admission:
    """An artifact that passed every check: the slot's metadata, the verifier's findings, the controller."""

    meta: dict  # hash, name, deployed_by, deployed_at, key_id, mode, sequence, expires_at
    checks: dict  # timing, preflight, name
    controller: Controller


@dataclass(frozen=True)
class Policy:
    """What the rig requires of this request beyond a trusted signature (sent to the verifier per request)."""

    key_ids: tuple[str, ...] | None = None  # the sender CN's keys (None: any trusted key; tests and tools only)
    sender: str = ""  # the authenticated CN, for messages
    min_sequence: int = 1
    max_ttl_s: float = 600.0
    budget_s: float | None = None  # validation time budget (None: no limit)


def admit(payload: bytes, trusted: dict, facts: RigFacts, run_preflight: bool,
          idle: Callable[[], None] = lambda: None, policy: Policy | None = None) -> Admission:
    """Every check on an artifact from the wire, in order; the first failing one raises DeployRejected.

    idle: called before each step (the runtime's deploy thread passes ``HILLoop.wait_idle``).
    """
    policy = policy or Policy()
    deadline = None if policy.budget_s is None else time.monotonic() + policy.budget_s
    idle()
    artifact = art.decode(payload)
    idle()
    kid = verify_artifact(artifact, trusted)
    if policy.key_ids is not None and kid not in policy.key_ids:
        raise DeployRejected(f"artifact signed by key {kid}, which is not a key of deployer {policy.sender!r} who "
                             "sent it; each deployer deploys only what it signed itself ([deploy] deployers)")
    seq = art.check_fresh(artifact, "deployed_at", policy.min_sequence, policy.max_ttl_s, "artifact")
    built_for = artifact["compat"].get("rig")
    if built_for != facts.name:
        raise DeployRejected(f"artifact was validated for rig {built_for!r}, this is rig {facts.name!r}; "
                             "run quakeloop deploy with this rig's config")
    idle()
    verdict = validate(artifact["fis"], facts, run_preflight, deadline=deadline)
    checks = {"timing": verdict.timing.as_dict(), "preflight": verdict.preflight, "name": verdict.fis.name}
    meta = {"hash": artifact["hash"], "name": verdict.fis.name, "deployed_by": artifact["deployed_by"],
            "deployed_at": artifact["deployed_at"], "key_id": kid, "mode": artifact["mode"], "sequence": seq,
            "expires_at": artifact["expires_at"], "signer_cn": policy.sender or None}
    return Admission(meta, checks, verdict.controller)
