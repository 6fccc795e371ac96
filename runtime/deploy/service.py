"""The rig side of deploy-to-rig: Zenoh queryables for deploy, rollback and status, and telemetry.

Factory for the runtime (``quakeloop run`` calls it when ``[deploy] enabled = true``)::

    handle = start_deploy_service(rig, slot, status_fn, add_tap, audit)
    ...
    handle.close()

Call it before the loop starts ticking: it loads the FIS engine's compiled kernels (about a second
holding the GIL on a fresh process) so that no deploy compiles anything while the loop runs.

- ``rig``: the loaded rig config; ``rig.deploy`` is the ``[deploy]`` dict, ``rig.name`` its name
  (a ``path``/``source`` attribute, when present, anchors relative paths; else the cwd).
- ``slot``: the loop's ``ControllerSlot``; swaps go through ``request_swap`` / ``request_shadow`` /
  ``request_rollback`` and land at a tick boundary in the loop thread.
- ``status_fn() -> dict``: the runtime's thread-safe snapshot (controller, safe-state and fault
  counters, timing stats, tick); served as is under ``runtime`` in the status reply.
- ``add_tap(fn)``: registers ``fn(record)``, called on the telemetry thread with tick records; the
  service decimates to ``telemetry_hz`` and publishes with congestion control DROP (never blocks).
- ``audit(event: dict)``: logs the event into the recording; the service also appends it to the
  ``audit_log`` JSON-lines file.

Why the work is split the way it is: the loop thread shares the GIL with this service, so everything
about an artifact (decoding, the signature, validation, compiling, timing, the pre-flight:
``admission.admit``) runs in a separate *process* (``verifier.py``, started with the service); this
process only unpickles the compiled controller it sends back, calls it once and hands it to the slot,
each step right after a tick (``idle_wait``). Deploys and rollbacks go through one worker thread, so two
deploys at once are serialized.
"""

from __future__ import annotations

import datetime as dt
import json
import queue
import threading
import time
from collections.abc import Callable
from concurrent.futures import TimeoutError as FutureTimeout
from pathlib import Path

import numpy as np
import zenoh

from core.errors import DeployRejected, QuakeloopError
from runtime.controller_slot import ControllerSlot
from runtime.deploy.admission import Admission, admit
from runtime.deploy.audit import AuditLog
from runtime.deploy.fisview import warm_up
from runtime.deploy.signing import load_trusted_keys, verify_artifact
from runtime.deploy.validation import RigFacts, rig_facts
from runtime.deploy.verifier import VerifierProcess
from runtime.deploy.zenoh_config import DeployConfig, key, server_config

ROLLBACK_SCHEMA = "quakeloop.rollback/1"
MAX_REQUEST_AGE_S = 300.0


def _jsonable(obj: object) -> object:
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if hasattr(obj, "__dataclass_fields__"):
        return {k: getattr(obj, k) for k in obj.__dataclass_fields__}  # type: ignore[attr-defined]
    if hasattr(obj, "__dict__"):
        return vars(obj)
    return str(obj)


def to_json_bytes(obj: object) -> bytes:
    return json.dumps(obj, default=_jsonable, allow_nan=True).encode()


def _base_dir(rig: object) -> Path:
    for attr in ("path", "source", "config_path"):
        p = getattr(rig, attr, None) or (rig.get(attr) if isinstance(rig, dict) else None)
        if p:
            return Path(p).resolve().parent
    return Path.cwd()


class DeployService:
    """Owns the Zenoh router session, the verifier process and the deploy worker thread."""

    def __init__(self, cfg: DeployConfig, facts: RigFacts, slot: ControllerSlot,
                 status_fn: Callable[[], dict] | None, audit: AuditLog,
                 idle_wait: Callable[[], None] | None = None) -> None:
        """idle_wait: sleeps until the loop has just finished a tick (HILLoop.wait_idle); each GIL-holding step
        of a deploy starts after it, so it runs while the loop sleeps."""
        self.cfg, self.facts, self.slot, self.status_fn, self.audit = cfg, facts, slot, status_fn, audit
        self._idle = idle_wait or (lambda: None)
        self.trusted = load_trusted_keys(cfg.trusted_keys)  # type: ignore[arg-type]
        self.counters = {"deploys": 0, "shadows": 0, "rollbacks": 0, "rejected": 0, "telemetry_sent": 0}
        self._work: queue.Queue = queue.Queue()
        self._closed = threading.Event()
        self._pool: VerifierProcess | None = None
        self._session: zenoh.Session | None = None
        self._entities: list = []
        self._publisher = None
        # the telemetry thread puts while close() (another thread) may undeclare: zenoh's publisher is not safe
        # to use from both at once (seen: "Already mutably borrowed" raised in the telemetry thread at close)
        self._publisher_lock = threading.Lock()
        self._tap_period = 1.0 / cfg.telemetry_hz if cfg.telemetry_hz > 0 else float("inf")
        self._tap_next = 0.0
        self._worker = threading.Thread(target=self._run_worker, name="deploy-worker", daemon=True)

    # -- lifecycle -----------------------------------------------------------------------------------
    def start(self, add_tap: Callable[[Callable[[object], None]], object] | None = None) -> DeployService:
        if self.cfg.verify_in_subprocess:
            self._pool = VerifierProcess(self.facts, self.cfg.trusted_keys)  # type: ignore[arg-type]
        warm_up(len(self.facts.dampers))
        try:
            self._session = zenoh.open(server_config(self.cfg, self.facts.name))
        except zenoh.ZError as exc:
            self.close()
            raise QuakeloopError(f"deploy service cannot listen on {self.cfg.endpoint}: {exc}; is the port free and "
                                 "are the [deploy] ca/cert/key files valid PEM?") from None
        s, name = self._session, self.facts.name
        self._entities = [s.declare_queryable(key(name, "deploy"), self._enqueue),
                          s.declare_queryable(key(name, "rollback"), self._enqueue),
                          s.declare_queryable(key(name, "status"), self._on_status)]
        self._publisher = s.declare_publisher(key(name, "telemetry"), congestion_control=zenoh.CongestionControl.DROP,
                                              priority=zenoh.Priority.DATA_LOW, express=True)
        self._worker.start()
        if add_tap is not None:
            add_tap(self.tap)
        self.audit.record({"event": "deploy_service_started", "endpoint": self.cfg.endpoint,
                           "active_hash": self.slot.active.hash})
        return self

    def close(self) -> None:
        """Stop answering, finish the current request, release the port and the verifier process."""
        if self._closed.is_set():
            return
        self._closed.set()
        self._work.put(None)
        if self._worker.is_alive():
            self._worker.join(timeout=10)
        for ent in self._entities:
            ent.undeclare()
        self._entities = []
        with self._publisher_lock:
            if self._publisher is not None:
                self._publisher.undeclare()
                self._publisher = None
        if self._session is not None:
            self._session.close()
            self._session = None
        if self._pool is not None:
            self._pool.close()
            self._pool = None

    def __enter__(self) -> DeployService:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- telemetry (telemetry thread) ------------------------------------------------------------------
    def tap(self, record: object) -> None:
        """Decimate tick records to telemetry_hz and publish; drops rather than waits (CongestionControl.DROP)."""
        now = time.monotonic()
        if now < self._tap_next or self._publisher is None:
            return
        self._tap_next = now + self._tap_period
        payload = to_json_bytes(record)
        with self._publisher_lock:
            if self._publisher is None:  # closed meanwhile
                return
            self._publisher.put(payload)
        self.counters["telemetry_sent"] += 1

    # -- status (zenoh callback thread: quick, read-only) -----------------------------------------------
    def status(self) -> dict:
        slot = self.slot

        def facts(inst: object) -> dict | None:
            if inst is None:
                return None
            meta = inst.meta  # type: ignore[attr-defined]
            return {"name": getattr(inst.controller, "name", ""), "hash": meta.get("hash", ""),  # type: ignore
                    "deployed_by": meta.get("deployed_by"), "deployed_at": meta.get("deployed_at")}

        runtime = self.status_fn() if self.status_fn else {}
        return {"rig": self.facts.name, "controller": facts(slot.active), "previous": facts(slot.previous),
                "shadow": facts(slot.shadow), "swaps": slot.swaps, "last_swap_tick": slot.last_swap_tick,
                "deploy": dict(self.counters), "runtime": runtime}

    def _on_status(self, query: zenoh.Query) -> None:
        query.reply(query.key_expr, to_json_bytes(self.status()))

    # -- deploy / rollback (one worker thread: serialized) -----------------------------------------------
    def _enqueue(self, query: zenoh.Query) -> None:
        payload = query.payload.to_bytes() if query.payload is not None else b""
        self._work.put((query, str(query.key_expr), payload, time.perf_counter()))

    def _run_worker(self) -> None:
        while True:
            item = self._work.get()
            if item is None:
                return
            query, ke, payload, t_recv = item
            del item
            fn = self._rollback if ke.endswith("/rollback") else self._deploy
            try:
                reply = self._handle(fn, payload)
            except Exception as exc:  # noqa: BLE001 - the worker must outlive any one bad request
                reply = {"ok": False, "error": f"internal error on the rig: {exc!r}", "event": "error"}
                self.audit.record({"event": "deploy_error", "reason": repr(exc)})
            reply["service_ms"] = round((time.perf_counter() - t_recv) * 1e3, 2)
            self._idle()
            query.reply(query.key_expr, to_json_bytes(reply))
            del query  # finalizes the query: the client sees the end of the replies now

    def _handle(self, fn: Callable[[bytes], dict], payload: bytes) -> dict:
        try:
            return fn(payload)
        except (QuakeloopError, LookupError) as exc:
            self.counters["rejected"] += 1
            event = self.audit.record({"event": f"{fn.__name__.strip('_')}_rejected", "reason": str(exc),
                                       "active_hash": self.slot.active.hash})
            return {"ok": False, "error": str(exc), "event": event["event"], "active_hash": self.slot.active.hash}

    def _admit(self, payload: bytes) -> Admission:
        """Every check, in the verifier process unless ``verify_in_subprocess = false`` (then here, each step
        after a tick)."""
        if self._pool is None:
            return admit(payload, self.trusted, self.facts, self.cfg.server_preflight, self._idle)
        self._idle()  # writing the request and reading the reply: a few syscalls, the GIL released in them
        return self._pool.admit(payload, self.cfg.server_preflight, self._idle)

    def _deploy(self, payload: bytes) -> dict:
        t0, c0 = time.perf_counter(), time.thread_time()
        found = self._admit(payload)
        controller, meta, checks = found.controller, found.meta, found.checks
        self._idle()
        controller.evaluate(np.zeros(len(self.facts.sensors)))  # first call off the tick thread (cold caches)
        controller.reset()
        # wall time (mostly the verifier's work and waits for the loop's idle time) and this thread's CPU time
        # in the runtime process (what competes with the loop for the GIL), reported in the ack
        cost = {"wall_ms": round((time.perf_counter() - t0) * 1e3, 2),
                "inproc_cpu_ms": round((time.thread_time() - c0) * 1e3, 3),
                "verifier": self._pool is not None}
        shadow = meta["mode"] == "shadow"
        self._idle()
        fut = self.slot.request_shadow(controller, meta) if shadow else self.slot.request_swap(controller, meta)
        result = self._await(fut, "shadow" if shadow else "swap")
        self.counters["shadows" if shadow else "deploys"] += 1
        event = self.audit.record({"event": "shadow" if shadow else "deploy", "hash": meta["hash"],
                                   "tick": result["tick"], "previous_hash": result["previous_hash"],
                                   "deployed_by": meta["deployed_by"], "key_id": meta["key_id"],
                                   "name": checks["name"],
                                   "timing": checks["timing"], "preflight": checks["preflight"]})
        return {"ok": True, "event": event["event"], "hash": meta["hash"], "tick": result["tick"],
                "previous_hash": result["previous_hash"], "active_hash": result["hash"],
                "shadow_hash": result["shadow_hash"], "timing": checks["timing"], "cost": cost}

    def _await(self, fut: object, what: str) -> dict:
        try:
            return fut.result(timeout=self.cfg.swap_timeout_s)  # type: ignore[attr-defined]
        except FutureTimeout:
            fut.cancel()  # type: ignore[attr-defined]
            raise DeployRejected(f"the loop did not reach a tick boundary within {self.cfg.swap_timeout_s} s, so the "
                                 f"{what} was withdrawn; is the run active?") from None

    def _rollback(self, payload: bytes) -> dict:
        self._idle()
        request = self._verify_rollback(payload)
        expected = self.slot.previous.hash if self.slot.previous else None
        if expected is None:
            raise DeployRejected("nothing to roll back to: no controller was deployed since the run started")
        if request.get("expect_hash") and request["expect_hash"] != expected:
            raise DeployRejected(f"rollback asked for {request['expect_hash']} but the previous controller is "
                                 f"{expected}; check `quakeloop status`")
        result = self._await(self.slot.request_rollback(), "rollback")
        self.counters["rollbacks"] += 1
        event = self.audit.record({"event": "rollback", "hash": result["hash"], "tick": result["tick"],
                                   "previous_hash": result["previous_hash"], "requested_by": request["requested_by"]})
        return {"ok": True, "event": event["event"], "hash": result["hash"], "tick": result["tick"],
                "previous_hash": result["previous_hash"], "active_hash": result["hash"]}

    def _verify_rollback(self, payload: bytes) -> dict:
        """A rollback request is signed like an artifact and must be fresh (no replay of an old one)."""
        try:
            request = json.loads(payload)
        except (UnicodeDecodeError, json.JSONDecodeError):
            raise DeployRejected("rollback request is not valid JSON") from None
        if not isinstance(request, dict) or request.get("schema") != ROLLBACK_SCHEMA:
            raise DeployRejected(f"rollback request schema must be {ROLLBACK_SCHEMA!r}")
        verify_artifact(request, self.trusted)
        if request.get("rig") != self.facts.name:
            raise DeployRejected(f"rollback request is for rig {request.get('rig')!r}, this is {self.facts.name!r}")
        try:
            issued = dt.datetime.fromisoformat(str(request.get("requested_at")))
        except ValueError:
            raise DeployRejected("rollback request has no valid requested_at time") from None
        age = abs((dt.datetime.now(dt.UTC) - issued).total_seconds())
        if age > MAX_REQUEST_AGE_S:
            raise DeployRejected(f"rollback request is {age:.0f} s old (limit {MAX_REQUEST_AGE_S:.0f} s); "
                                 "check the clocks and send a new one")
        return request


def start_deploy_service(rig: object, slot: ControllerSlot, status_fn: Callable[[], dict] | None = None,
                         add_tap: Callable[[Callable[[object], None]], object] | None = None,
                         audit: Callable[[dict], None] | None = None,
                         idle_wait: Callable[[], None] | None = None) -> DeployService:
    """Validate ``rig.deploy``, open the TLS router, serve deploy/rollback/status and publish telemetry."""
    section = rig.get("deploy") if isinstance(rig, dict) else getattr(rig, "deploy", None)
    cfg = DeployConfig.from_section(section, _base_dir(rig))  # type: ignore[arg-type]
    facts = rig_facts(rig, cfg.raw)
    log = AuditLog(cfg.audit_log, facts.name, audit)
    return DeployService(cfg, facts, slot, status_fn, log, idle_wait).start(add_tap)
