"""The rig's verifier: a child process that validates, times and pre-flights an artifact's FIS.

Why a process: the HIL loop thread shares the GIL with everything else in the runtime process, and a
pre-flight simulation or 6,000 timed evaluations would hold it for seconds. A plain subprocess
speaking JSON lines (not multiprocessing) so it works whatever the runtime's ``__main__`` is.
Protocol: one request line ``{"fis", "facts", "preflight"}`` -> one reply line ``{"ok", "result"|"error"}``.
"""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
import threading
from pathlib import Path

from runtime.errors import DeployRejected, QuakeloopError
from runtime.fixed_rate import children_at_normal_priority

_ROOT = Path(__file__).resolve().parent.parent.parent
NICE = 10


class VerifierProcess:
    """One long-lived child; ``verify`` is serialized by a lock (the deploy worker is single anyway)."""

    def __init__(self, n_dampers: int = 1) -> None:
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join([str(_ROOT), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
        with children_at_normal_priority():
            self._proc = subprocess.Popen([sys.executable, "-m", "runtime.deploy.verifier"], stdin=subprocess.PIPE,
                                          stdout=subprocess.PIPE, text=True, env=env, bufsize=1)
        self._lock = threading.Lock()
        self._call({"ping": True, "n_dampers": n_dampers})

    def _call(self, request: dict) -> dict:
        with self._lock:
            if self._proc.poll() is not None:
                raise QuakeloopError(f"the deploy verifier process exited (code {self._proc.returncode})")
            self._proc.stdin.write(json.dumps(request) + "\n")  # type: ignore[union-attr]
            self._proc.stdin.flush()  # type: ignore[union-attr]
            line = self._proc.stdout.readline()  # type: ignore[union-attr]
        if not line:
            raise QuakeloopError("the deploy verifier process died while checking an artifact")
        return json.loads(line)

    def verify(self, fis: dict, facts: object, preflight: bool) -> dict:
        reply = self._call({"fis": fis, "facts": dataclasses.asdict(facts), "preflight": preflight})  # type: ignore
        if not reply.get("ok"):
            raise DeployRejected(str(reply.get("error")))
        return reply["result"]

    def close(self) -> None:
        if self._proc.poll() is None:
            self._proc.stdin.close()  # type: ignore[union-attr]
            try:
                self._proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait(timeout=5)


def _serve() -> None:
    """Reply to requests until stdin closes; runs niced so the loop's process keeps the CPU first."""
    from runtime.deploy.fisview import warm_up
    from runtime.deploy.validation import RigFacts, verify_remote
    from runtime.fixed_rate import normal_scheduling

    normal_scheduling()  # started from a SCHED_FIFO runtime thread under --rt: back to normal, then niced
    os.nice(NICE)

    for line in sys.stdin:
        req = json.loads(line)
        if req.get("ping"):
            warm_up(int(req.get("n_dampers", 1)))
            reply: dict = {"ok": True, "result": "pong"}
        else:
            facts = req["facts"]
            facts["sensors"] = tuple(tuple(s) for s in facts["sensors"])
            facts["dampers"] = tuple(facts["dampers"])
            try:
                reply = {"ok": True, "result": verify_remote(req["fis"], RigFacts(**facts), bool(req["preflight"]))}
            except QuakeloopError as exc:
                reply = {"ok": False, "error": str(exc)}
        sys.stdout.write(json.dumps(reply, allow_nan=True) + "\n")
        sys.stdout.flush()


if __name__ == "__main__":
    _serve()
