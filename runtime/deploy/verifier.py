"""The rig's verifier: a child process that admits artifacts (``admission.admit``) off the runtime's GIL.

Why a process: the HIL loop thread shares the GIL with everything else in the runtime process, and
decoding, the signature check, compiling, 6,000 timed evaluations and a pre-flight simulation would hold
it for milliseconds to seconds. A plain subprocess (not multiprocessing) so it works whatever the
runtime's ``__main__`` is.

Protocol on the child's stdin/stdout, binary: each message is one JSON header line, then ``size`` raw
bytes. Requests: ``{"ping", "facts", "trusted_keys"}`` (once: the rig's facts and trusted keys; loads the
kernels) and ``{"admit", "preflight", "policy", "size"}`` + the artifact exactly as it came off the wire.
A child that does not answer within the policy's budget (plus a margin) is killed and a new one started:
no artifact can keep the rig's deploy service busy for longer than that.
Replies: ``{"ok", "result"|"error", "size"}`` + the pickled compiled controller (admit only). The pickle
crosses only this private pipe, from this child the runtime started with its own code, to the runtime.
The child writes nothing else to that stdout: its fd 1 is pointed at stderr once the pipe is taken.
"""

from __future__ import annotations

import dataclasses
import json
import os
import pickle
import select
import subprocess
import sys
import threading
import traceback
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import IO, TYPE_CHECKING

from core.errors import DeployRejected, QuakeloopError
from core.isolated_child import module_argv
from runtime.deploy.admission import Admission, Policy
from runtime.fixed_rate import children_at_normal_priority

if TYPE_CHECKING:
    from runtime.deploy.validation import RigFacts

NICE = 10
#: the child's start (imports, kernels) and the slack over a request's own budget before it is killed
START_TIMEOUT_S = 120.0
BUDGET_MARGIN_S = 5.0


class VerifierProcess:
    """One long-lived child; ``admit`` is serialized by a lock (the deploy worker is single anyway)."""

    def __init__(self, facts: RigFacts, trusted_keys: Sequence[str | Path]) -> None:
        """facts: the rig's RigFacts, trusted_keys: the paths of the deployers' keys; both sent once."""
        self._facts, self._keys = facts, [str(p) for p in trusted_keys]
        self._lock = threading.Lock()
        self._start()

    def _start(self) -> None:
        self._killed = False
        with children_at_normal_priority():  # isolated: code planted in the cwd never runs in the verifier
            self._proc = subprocess.Popen(module_argv("runtime.deploy.verifier"), stdin=subprocess.PIPE,
                                          stdout=subprocess.PIPE)
        self._call({"ping": True, "facts": dataclasses.asdict(self._facts),
                    "trusted_keys": self._keys}, timeout_s=START_TIMEOUT_S)

    def _call(self, header: dict, body: bytes = b"", timeout_s: float | None = None) -> tuple[dict, bytes]:
        with self._lock:
            if self._proc.poll() is not None:
                raise QuakeloopError(f"the deploy verifier process exited (code {self._proc.returncode})")
            stdin, stdout = self._pipes()
            try:
                stdin.write(json.dumps({**header, "size": len(body)}).encode() + b"\n")
                stdin.write(body)
                stdin.flush()
            except BrokenPipeError:
                raise QuakeloopError("the deploy verifier process died while checking an artifact") from None
            # the child writes its reply line in one go after its work: nothing is buffered before it, so select
            # on the pipe tells whether the reply has begun
            ready, _, _ = select.select([stdout], [], [], timeout_s)
            if not ready:
                self._kill()
                raise TimedOut(f"the rig's checks did not finish within {timeout_s:.0f} s, so the artifact was "
                               "refused (validation_budget_s); use a smaller controller")
            line = stdout.readline()
            if not line:
                raise QuakeloopError("the deploy verifier process died while checking an artifact")
            reply = json.loads(line)
            size = int(reply.get("size", 0))
            blob = stdout.read(size)
        if len(blob) != size:
            raise QuakeloopError("the deploy verifier process died while sending a compiled controller")
        if not reply.get("ok"):
            raise DeployRejected(str(reply.get("error")))
        return reply, blob

    def _pipes(self) -> tuple[IO[bytes], IO[bytes]]:
        """The child's stdin and stdout (it is started with both piped, so neither is None)."""
        stdin, stdout = self._proc.stdin, self._proc.stdout
        if stdin is None or stdout is None:
            raise QuakeloopError("the deploy verifier process was started without its pipes")
        return stdin, stdout

    def _kill(self) -> None:
        self._killed = True
        self._proc.kill()
        self._proc.wait(timeout=5)
        for pipe in self._pipes():
            pipe.close()

    def admit(self, payload: bytes, preflight: bool, idle: Callable[[], None] = lambda: None,
              policy: Policy | None = None) -> Admission:
        """Every check on the artifact in the child; the compiled controller is unpickled here.

        idle: called before the unpickling (0.25 ms hot, 0.5-0.65 ms with cold caches on a slow day, half
        of it the FIS model's objects, half the 120 kB of arrays), so it runs while the loop sleeps.
        A child over the policy's budget is killed (the refusal is raised at once) and replaced by a fresh one
        before the next artifact.
        """
        policy = policy or Policy()
        timeout = None if policy.budget_s is None else policy.budget_s + BUDGET_MARGIN_S
        if self._killed:  # replaced here, not at the kill: the refusal of the slow artifact is not delayed by it
            self._start()
        try:
            reply, blob = self._call({"admit": True, "preflight": preflight, "policy": dataclasses.asdict(policy)},
                                     payload, timeout)
        except TimedOut as exc:
            raise DeployRejected(str(exc)) from None
        idle()
        controller = pickle.loads(blob)  # noqa: S301 - from our own child over a private pipe (module doc)
        return Admission(reply["result"]["meta"], reply["result"]["checks"], controller)

    def close(self) -> None:
        if self._killed:
            return
        if self._proc.poll() is None:
            self._pipes()[0].close()
            try:
                self._proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait(timeout=5)
        stdout = self._pipes()[1]
        if not stdout.closed:
            stdout.close()


class TimedOut(QuakeloopError):
    """The verifier child did not answer in time (it has been killed)."""


def _facts(raw: dict) -> RigFacts:
    from runtime.deploy.validation import RigFacts

    raw["sensors"] = tuple(tuple(s) for s in raw["sensors"])
    raw["dampers"] = tuple(raw["dampers"])
    return RigFacts(**raw)


def _ids(policy: dict) -> tuple[str, ...] | None:
    ids = policy.get("key_ids")
    return None if ids is None else tuple(ids)


def _serve() -> None:
    """Reply to requests until stdin closes; runs niced so the loop's process keeps the CPU first."""
    from runtime.deploy.admission import Policy, admit
    from runtime.deploy.fisview import warm_up
    from runtime.deploy.signing import load_trusted_keys
    from runtime.fixed_rate import normal_scheduling

    normal_scheduling()  # started from a SCHED_FIFO runtime thread under --rt: back to normal, then niced
    os.nice(NICE)
    out = os.fdopen(os.dup(1), "wb")  # the protocol's pipe; anything printed from here on goes to stderr
    os.dup2(2, 1)
    stdin = sys.stdin.buffer
    trusted: dict = {}
    facts: RigFacts | None = None
    while line := stdin.readline():
        req = json.loads(line)
        body = stdin.read(int(req.get("size", 0)))
        blob = b""
        try:
            if req.get("ping"):
                facts = _facts(req["facts"])
                warm_up(len(facts.dampers))
                trusted = load_trusted_keys(req["trusted_keys"])
                reply: dict = {"ok": True, "result": "pong"}
            else:
                policy = Policy(**{**req.get("policy", {}), "key_ids": _ids(req.get("policy", {}))})
                if facts is None:
                    raise QuakeloopError("the deploy verifier was asked to admit before it was given the rig's facts")
                found = admit(body, trusted, facts, bool(req["preflight"]), policy=policy)
                blob = pickle.dumps(found.controller, protocol=pickle.HIGHEST_PROTOCOL)
                reply = {"ok": True, "result": {"meta": found.meta, "checks": found.checks}}
        except (QuakeloopError, LookupError) as exc:
            reply = {"ok": False, "error": str(exc)}
        except Exception as exc:  # noqa: BLE001 - a bug here rejects this artifact, not every later one
            traceback.print_exc()
            reply = {"ok": False, "error": f"internal error in the rig's verifier: {exc!r} (traceback on its stderr)"}
        out.write(json.dumps({**reply, "size": len(blob)}, allow_nan=True).encode() + b"\n")
        out.write(blob)
        out.flush()


if __name__ == "__main__":
    _serve()
