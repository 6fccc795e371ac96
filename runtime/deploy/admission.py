"""Admitting a deploy artifact: wire bytes in, a checked, compiled controller and its facts out.

Decode (schema, content hash), signature against the rig's trusted keys, the rig it was built for, then
``validation.validate`` (structure, compile, timing, pre-flight). One function for both places it runs:
the rig's verifier process (``verifier.py``, the default), which pickles the compiled controller back to
the runtime, and the runtime's own deploy thread when ``[deploy] verify_in_subprocess = false``.

Why all of it in the verifier process: every step holds the GIL the loop thread needs. Measured in the
runtime process on a slow day: decode 0.2 ms, signature 0.5 ms, parse 0.4 ms, compile 1.1-2.3 ms; the
compile alone outlasts the loop's idle time in a 1 ms period. What is left in the runtime is unpickling
the arrays (~0.2 ms) and one first evaluation, each run while the loop sleeps.
"""

from __future__ import annotations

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

    meta: dict  # hash, name, deployed_by, deployed_at, key_id, mode
    checks: dict  # timing, preflight, name
    controller: Controller


def admit(payload: bytes, trusted: dict, facts: RigFacts, run_preflight: bool,
          idle: Callable[[], None] = lambda: None) -> Admission:
    """Every check on an artifact from the wire, in order; the first failing one raises DeployRejected.

    idle: called before each step (the runtime's deploy thread passes ``HILLoop.wait_idle``).
    """
    idle()
    artifact = art.decode(payload)
    idle()
    kid = verify_artifact(artifact, trusted)
    built_for = artifact["compat"].get("rig")
    if built_for != facts.name:
        raise DeployRejected(f"artifact was validated for rig {built_for!r}, this is rig {facts.name!r}; "
                             "run quakeloop deploy with this rig's config")
    idle()
    verdict = validate(artifact["fis"], facts, run_preflight)
    checks = {"timing": verdict.timing.as_dict(), "preflight": verdict.preflight, "name": verdict.fis.name}
    meta = {"hash": artifact["hash"], "name": verdict.fis.name, "deployed_by": artifact["deployed_by"],
            "deployed_at": artifact["deployed_at"], "key_id": kid, "mode": artifact["mode"]}
    return Admission(meta, checks, verdict.controller)
