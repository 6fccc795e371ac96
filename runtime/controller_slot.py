"""The running controller, and the only place it changes: at a tick boundary, in the loop thread.

Other threads (the Zenoh deploy service, the CLI) *request* a swap, a shadow candidate or a rollback;
the loop calls ``at_tick_boundary(tick)`` between ticks, which applies at most one pending request
and resolves its future with the tick from which the new controller computes commands. Nothing here
blocks the loop: requests are handed over through a lock-protected deque that the loop only pops.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass, field

import numpy as np

from core.errors import UsageError
from core.interfaces import Controller


def warm_up(controller: Controller, n_inputs: int, calls: int = 3) -> float:
    """Evaluate a few times on zeros and reset: JIT compilation and first-call caches happen here, off the
    tick path (a numba FIS compiles on its first call: seconds). Returns the seconds it took."""
    t0 = time.perf_counter()
    x = np.zeros(n_inputs)
    for _ in range(calls):
        controller.evaluate(x)
    controller.reset()
    return time.perf_counter() - t0


@dataclass
class Installed:
    """A controller with its artifact facts (hash, name, who deployed it, when)."""

    controller: Controller
    meta: dict = field(default_factory=dict)

    @property
    def hash(self) -> str:
        return str(self.meta.get("hash", ""))


@dataclass
class _Request:
    kind: str  # "swap" | "shadow" | "clear_shadow" | "rollback"
    installed: Installed | None
    future: Future


class ControllerSlot:
    """Active controller, the previous one (for rollback), and an optional shadow candidate."""

    def __init__(self, controller: Controller, meta: dict | None = None, n_inputs: int | None = None) -> None:
        """n_inputs: when given, controllers requested for swap/shadow are warmed up (warm_up) in the
        requesting thread before they are queued, so their first tick in the loop is not a compile."""
        self.n_inputs = n_inputs
        self.active = Installed(controller, dict(meta or {}))
        self.previous: Installed | None = None
        self.shadow: Installed | None = None
        self._pending: deque[_Request] = deque()
        self._lock = threading.Lock()
        self.swaps = 0
        self.last_swap_tick: int | None = None
        self._deferred: list[tuple[Future, dict | BaseException]] = []  # (future, its result or exception)
        self._defer = False
        #: called with each requested controller in the requesting thread, after warm_up (HILLoop: the compiled
        #: tick's tables for it, Python work that would otherwise fall on the tick after the swap)
        self.prepare: Callable[[Controller], object] | None = None

    # -- requests (any thread) ------------------------------------------------------------------
    def request_swap(self, controller: Controller, meta: dict) -> Future:
        """Make controller active from the next tick boundary; the future gives {'tick', 'hash', ...}."""
        return self._push("swap", Installed(controller, dict(meta)))

    def request_shadow(self, controller: Controller, meta: dict) -> Future:
        """Evaluate controller on live data alongside the active one without applying its commands."""
        return self._push("shadow", Installed(controller, dict(meta)))

    def request_clear_shadow(self) -> Future:
        return self._push("clear_shadow", None)

    def request_rollback(self) -> Future:
        """Swap back to the previous controller (fails if there is none)."""
        return self._push("rollback", None)

    def _push(self, kind: str, installed: Installed | None) -> Future:
        if installed is not None and self.n_inputs is not None:
            warm_up(installed.controller, self.n_inputs)
        if installed is not None and self.prepare is not None:
            self.prepare(installed.controller)
        fut: Future = Future()
        with self._lock:
            self._pending.append(_Request(kind, installed, fut))
        return fut

    @property
    def pending(self) -> int:
        return len(self._pending)

    # -- the loop thread only ---------------------------------------------------------------------
    def at_tick_boundary(self, tick: int, defer: bool = False) -> str | None:
        """Apply at most one pending request; returns its kind (for the recording) or None.

        defer=True (the HIL loop): the request's future is resolved only by ``resolve_deferred()``, which
        the loop calls after the tick's write. Resolving wakes the requesting thread (the deploy
        service), whose audit and reply work then competes for the GIL while the loop sleeps, not
        in the middle of the swap tick (where it would be tick work: late commands).
        """
        if not self._pending:
            return None
        self._defer = defer
        with self._lock:
            req = self._pending.popleft()
        if not req.future.set_running_or_notify_cancel():
            return None
        if req.kind == "swap":
            installed = _installed(req)
            installed.controller.reset()
            self.previous, self.active = self.active, installed
        elif req.kind == "rollback":
            if self.previous is None:
                self._settle(req.future, LookupError("no previous controller to roll back to"))
                return "rollback_refused"
            self.active.controller.reset()
            self.previous.controller.reset()
            self.previous, self.active = self.active, self.previous
        elif req.kind == "shadow":
            installed = _installed(req)
            installed.controller.reset()
            self.shadow = installed
        elif req.kind == "clear_shadow":
            self.shadow = None
        if req.kind in ("swap", "rollback"):
            self.swaps += 1
            self.last_swap_tick = tick
        self._settle(req.future, {"tick": tick, "kind": req.kind, "hash": self.active.hash,
                                  "previous_hash": self.previous.hash if self.previous else None,
                                  "shadow_hash": self.shadow.hash if self.shadow else None})
        return req.kind

    def _settle(self, future: Future, value: dict | BaseException) -> None:
        if self._defer:
            self._deferred.append((future, value))
        else:
            _resolve(future, value)

    def resolve_deferred(self) -> None:
        """Resolve the futures of requests applied with defer=True (the loop, after its tick's write)."""
        while self._deferred:
            future, value = self._deferred.pop()
            _resolve(future, value)


def _resolve(future: Future, value: dict | BaseException) -> None:
    if isinstance(value, BaseException):
        future.set_exception(value)
    else:
        future.set_result(value)


def _installed(req: _Request) -> Installed:
    """A swap's or a shadow's controller (request_swap / request_shadow always give one)."""
    if req.installed is None:
        raise UsageError(f"a {req.kind} request without a controller")
    return req.installed
