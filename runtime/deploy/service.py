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
each step right after a tick (``idle_wait``).

What one deployer cannot do to the others (or to the rig): every request is size-checked in the Zenoh
callback before its payload is copied (and the link layer refuses any message over
``zenoh_config.MAX_MESSAGE_BYTES``); deploys wait in a bounded queue (``queue_depth``; a full queue is
refused at once, with the reason) and are rate-limited per certificate CN (``deploys_per_minute``); the
checks on an artifact have a time budget (``validation_budget_s``; the verifier child is killed and
restarted past it); rollbacks have their own worker thread, so a rollback never waits behind a deploy.
Two deploys are still serialized (one deploy worker).

Replay and attribution: every accepted deploy or rollback consumes the signed ``sequence`` it carries; the
rig keeps the highest (recovered from the audit log at start) and refuses anything not above it. The
sender's CN comes from the key the query arrived on (the ACL lets each CN query only its own keys), and
the signature must be by a key listed for that CN. The audit log records CN, key id, hash, sequence and
outcome of every request.
"""

from __future__ import annotations

import hashlib
import json
import queue
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future
from concurrent.futures import TimeoutError as FutureTimeout
from pathlib import Path

import numpy as np
import zenoh

from core.errors import DeployRejected, QuakeloopError
from runtime.controller_slot import ControllerSlot, Installed
from runtime.deploy.admission import Admission, Policy, admit
from runtime.deploy.artifact import check_fresh, peek_size
from runtime.deploy.audit import AuditLog, read_audit
from runtime.deploy.fisview import warm_up
from runtime.deploy.signing import key_id, load_public_key, load_trusted_keys, verify_artifact
from runtime.deploy.validation import RigFacts, rig_facts
from runtime.deploy.verifier import VerifierProcess
from runtime.deploy.zenoh_config import DeployConfig, key, server_config

ROLLBACK_SCHEMA = "quakeloop.rollback/2"
ROLLBACK_QUEUE = 4


def _jsonable(obj: object) -> object:
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if hasattr(obj, "__dataclass_fields__"):
        return {k: getattr(obj, k) for k in obj.__dataclass_fields__}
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
    """Owns the Zenoh router session, the verifier process and the deploy and rollback worker threads."""

    def __init__(self, cfg: DeployConfig, facts: RigFacts, slot: ControllerSlot,
                 status_fn: Callable[[], dict] | None, audit: AuditLog,
                 idle_wait: Callable[[], None] | None = None) -> None:
        """idle_wait: sleeps until the loop has just finished a tick (HILLoop.wait_idle); each GIL-holding step
        of a deploy starts after it, so it runs while the loop sleeps."""
        self.cfg, self.facts, self.slot, self.status_fn, self.audit = cfg, facts, slot, status_fn, audit
        self._idle = idle_wait or (lambda: None)
        self.trusted = load_trusted_keys(cfg.trusted_keys)
        self.key_ids = {cn: tuple(key_id(load_public_key(p)) for p in paths) for cn, paths in cfg.deployers.items()}
        self.counters = {"deploys": 0, "shadows": 0, "rollbacks": 0, "rejected": 0, "refused_busy": 0,
                         "telemetry_sent": 0}
        self._work: queue.Queue = queue.Queue(maxsize=max(cfg.queue_depth, 1))
        self._rollbacks: queue.Queue = queue.Queue(maxsize=ROLLBACK_QUEUE)
        self._queue_depth = cfg.queue_depth
        self._busy = threading.Semaphore(cfg.queue_depth + 1)  # queued + the one being checked
        self._rate = {cn: RateLimit(cfg.deploys_per_minute) for cn in cfg.deployers}
        self._seq_lock = threading.Lock()
        self.sequence = last_sequence(cfg.audit_log)
        self._closed = threading.Event()
        self._pool: VerifierProcess | None = None
        self._session: zenoh.Session | None = None
        self._entities: list = []
        self._publisher: zenoh.Publisher | None = None
        # the telemetry thread puts while close() (another thread) may undeclare: zenoh's publisher is not safe
        # to use from both at once (seen: "Already mutably borrowed" raised in the telemetry thread at close)
        self._publisher_lock = threading.Lock()
        self._tap_period = 1.0 / cfg.telemetry_hz if cfg.telemetry_hz > 0 else float("inf")
        self._tap_next = 0.0
        self._worker = threading.Thread(target=self._run_worker, args=(self._work,), name="deploy-worker", daemon=True)
        self._rollback_worker = threading.Thread(target=self._run_worker, args=(self._rollbacks,),
                                                 name="rollback-worker", daemon=True)

    # -- lifecycle -----------------------------------------------------------------------------------
    def start(self, add_tap: Callable[[Callable[[object], None]], object] | None = None) -> DeployService:
        if self.cfg.verify_in_subprocess:
            self._pool = VerifierProcess(self.facts, self.cfg.trusted_keys)
        warm_up(len(self.facts.dampers))
        try:
            self._session = zenoh.open(server_config(self.cfg, self.facts.name))
        except zenoh.ZError as exc:
            self.close()
            raise QuakeloopError(f"deploy service cannot listen on {self.cfg.endpoint}: {exc}; is the port free and "
                                 "are the [deploy] ca/cert/key files valid PEM?") from None
        s, name = self._session, self.facts.name
        self._entities = [s.declare_queryable(key(name, "status"), self._on_status)]
        for cn in self.cfg.deployers:  # one queryable per CN: the key a query arrives on names its sender
            self._entities += [s.declare_queryable(key(name, "deploy", cn), self._receiver(cn, "deploy")),
                               s.declare_queryable(key(name, "rollback", cn), self._receiver(cn, "rollback"))]
        self._publisher = s.declare_publisher(key(name, "telemetry"), congestion_control=zenoh.CongestionControl.DROP,
                                              priority=zenoh.Priority.DATA_LOW, express=True)
        self._worker.start()
        self._rollback_worker.start()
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
        for q, worker in ((self._work, self._worker), (self._rollbacks, self._rollback_worker)):
            _put_stop(q)
            if worker.is_alive():
                worker.join(timeout=10)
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

        def facts(inst: Installed | None) -> dict | None:
            if inst is None:
                return None
            meta = inst.meta
            return {"name": getattr(inst.controller, "name", ""), "hash": meta.get("hash", ""),
                    "deployed_by": meta.get("deployed_by"), "deployed_at": meta.get("deployed_at"),
                    "signer_cn": meta.get("signer_cn"), "key_id": meta.get("key_id")}

        runtime = self.status_fn() if self.status_fn else {}
        return {"rig": self.facts.name, "controller": facts(slot.active), "previous": facts(slot.previous),
                "shadow": facts(slot.shadow), "swaps": slot.swaps, "last_swap_tick": slot.last_swap_tick,
                "deploy": dict(self.counters), "sequence": self.sequence, "runtime": runtime}

    def _on_status(self, query: zenoh.Query) -> None:
        query.reply(query.key_expr, to_json_bytes(self.status()))

    # -- deploy / rollback: admission in the Zenoh callback, work on the two worker threads --------------
    def _receiver(self, cn: str, kind: str) -> Callable[[zenoh.Query], None]:
        expected = key(self.facts.name, kind, cn)

        def receive(query: zenoh.Query) -> None:
            self._enqueue(query, cn, kind, expected)

        return receive

    def _enqueue(self, query: zenoh.Query, cn: str, kind: str, expected: str) -> None:
        """Quick checks before anything is copied or queued; a refusal is answered at once."""
        t_recv = time.perf_counter()
        payload = query.payload
        size = len(payload) if payload is not None else 0
        try:
            if str(query.key_expr) != expected:  # a wildcard query would reach every deployer's queryable
                raise DeployRejected(f"query on {query.key_expr} refused: send to {expected} exactly")
            peek_size(size)
            if kind == "deploy":
                self._rate[cn].take(cn)
                if not self._busy.acquire(blocking=False):
                    self.counters["refused_busy"] += 1
                    raise DeployRejected(f"rig busy: {self._queue_depth} deploy(s) already wait behind the one being "
                                         "checked; retry in a few seconds")
            item = (query, cn, kind, payload.to_bytes() if payload is not None and size else b"", t_recv)
            try:
                (self._work if kind == "deploy" else self._rollbacks).put_nowait(item)
            except queue.Full:
                if kind == "deploy":
                    self._busy.release()
                raise DeployRejected(f"rig busy: too many {kind} requests queued; retry in a few seconds") from None
        except DeployRejected as exc:
            self.counters["rejected"] += 1
            self.audit.record({"event": f"{kind}_refused", "outcome": "refused", "cn": cn, "reason": str(exc),
                               "bytes": size, "active_hash": self.slot.active.hash})
            query.reply(query.key_expr, to_json_bytes({"ok": False, "error": str(exc), "event": f"{kind}_refused",
                                                       "active_hash": self.slot.active.hash,
                                                       "service_ms": round((time.perf_counter() - t_recv) * 1e3, 2)}))

    def _run_worker(self, work: queue.Queue) -> None:
        while True:
            item = work.get()
            if item is None:
                return
            query, cn, kind, payload, t_recv = item
            del item
            try:
                reply = self._handle(self._rollback if kind == "rollback" else self._deploy, payload, cn)
            except Exception as exc:  # noqa: BLE001 - the worker must outlive any one bad request
                reply = {"ok": False, "error": f"internal error on the rig: {exc!r}", "event": "error"}
                self.audit.record({"event": "deploy_error", "outcome": "error", "cn": cn, "reason": repr(exc)})
            finally:
                if kind == "deploy":
                    self._busy.release()
            reply["service_ms"] = round((time.perf_counter() - t_recv) * 1e3, 2)
            self._idle()
            query.reply(query.key_expr, to_json_bytes(reply))
            del query  # finalizes the query: the client sees the end of the replies now

    def _handle(self, fn: Callable[[bytes, str], dict], payload: bytes, cn: str) -> dict:
        try:
            return fn(payload, cn)
        except (QuakeloopError, LookupError) as exc:
            self.counters["rejected"] += 1
            event = self.audit.record({"event": f"{fn.__name__.strip('_')}_rejected", "outcome": "rejected",
                                       "cn": cn, "reason": str(exc), "payload_sha256": _sha256(payload),
                                       "active_hash": self.slot.active.hash})
            return {"ok": False, "error": str(exc), "event": event["event"], "active_hash": self.slot.active.hash}

    def _policy(self, cn: str) -> Policy:
        return Policy(self.key_ids[cn], cn, self.sequence + 1, self.cfg.artifact_ttl_s, self.cfg.validation_budget_s)

    def _consume(self, seq: int, what: str) -> None:
        """Take seq as the rig's newest; refuse if another request got there first (the rollback thread)."""
        with self._seq_lock:
            if seq <= self.sequence:
                raise DeployRejected(f"{what} sequence {seq} is not newer than the rig's {self.sequence}: a replayed "
                                     "or overtaken request; build a new one")
            self.sequence = seq

    def _admit(self, payload: bytes, cn: str) -> Admission:
        """Every check, in the verifier process unless ``verify_in_subprocess = false`` (then here, each step
        after a tick)."""
        policy = self._policy(cn)
        if self._pool is None:
            return admit(payload, self.trusted, self.facts, self.cfg.server_preflight, self._idle, policy)
        self._idle()  # writing the request and reading the reply: a few syscalls, the GIL released in them
        return self._pool.admit(payload, self.cfg.server_preflight, self._idle, policy)

    def _deploy(self, payload: bytes, cn: str) -> dict:
        t0, c0 = time.perf_counter(), time.thread_time()
        found = self._admit(payload, cn)
        controller, meta, checks = found.controller, found.meta, found.checks
        self._consume(int(meta["sequence"]), "artifact")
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
        event = self.audit.record({"event": "shadow" if shadow else "deploy", "outcome": "accepted", "cn": cn,
                                   "key_id": meta["key_id"], "hash": meta["hash"], "sequence": meta["sequence"],
                                   "tick": result["tick"], "previous_hash": result["previous_hash"],
                                   "deployed_by": meta["deployed_by"], "name": checks["name"],
                                   "timing": checks["timing"], "preflight": checks["preflight"]})
        return {"ok": True, "event": event["event"], "hash": meta["hash"], "tick": result["tick"],
                "previous_hash": result["previous_hash"], "active_hash": result["hash"],
                "shadow_hash": result["shadow_hash"], "timing": checks["timing"], "cost": cost}

    def _await(self, fut: Future, what: str) -> dict:
        try:
            return fut.result(timeout=self.cfg.swap_timeout_s)
        except FutureTimeout:
            fut.cancel()
            raise DeployRejected(f"the loop did not reach a tick boundary within {self.cfg.swap_timeout_s} s, so the "
                                 f"{what} was withdrawn; is the run active?") from None

    def _rollback(self, payload: bytes, cn: str) -> dict:
        self._idle()
        request, kid = self._verify_rollback(payload, cn)
        expected = self.slot.previous.hash if self.slot.previous else None
        if expected is None:
            raise DeployRejected("nothing to roll back to: no controller was deployed since the run started")
        if request.get("expect_hash") and request["expect_hash"] != expected:
            raise DeployRejected(f"rollback asked for {request['expect_hash']} but the previous controller is "
                                 f"{expected}; check `quakeloop status`")
        self._consume(request["sequence"], "rollback request")
        result = self._await(self.slot.request_rollback(), "rollback")
        self.counters["rollbacks"] += 1
        event = self.audit.record({"event": "rollback", "outcome": "accepted", "cn": cn, "key_id": kid,
                                   "hash": result["hash"], "sequence": request["sequence"], "tick": result["tick"],
                                   "previous_hash": result["previous_hash"], "requested_by": request["requested_by"]})
        return {"ok": True, "event": event["event"], "hash": result["hash"], "tick": result["tick"],
                "previous_hash": result["previous_hash"], "active_hash": result["hash"]}

    def _verify_rollback(self, payload: bytes, cn: str) -> tuple[dict, str]:
        """A rollback request is signed like an artifact, by the sender's own key, and fresh (sequence, expiry)."""
        try:
            request = json.loads(payload)
        except (UnicodeDecodeError, json.JSONDecodeError):
            raise DeployRejected("rollback request is not valid JSON") from None
        if not isinstance(request, dict) or request.get("schema") != ROLLBACK_SCHEMA:
            raise DeployRejected(f"rollback request schema must be {ROLLBACK_SCHEMA!r} (update quakeloop on the "
                                 "deploying machine)")
        kid = verify_artifact(request, self.trusted)
        if kid not in self.key_ids[cn]:
            raise DeployRejected(f"rollback request signed by key {kid}, which is not a key of deployer {cn!r} who "
                                 "sent it")
        if request.get("rig") != self.facts.name:
            raise DeployRejected(f"rollback request is for rig {request.get('rig')!r}, this is {self.facts.name!r}")
        check_fresh(request, "requested_at", self.sequence + 1, self.cfg.artifact_ttl_s, "rollback request")
        return request, kid


class RateLimit:
    """A token bucket: ``per_minute`` requests a minute on average, bursts up to that many."""

    def __init__(self, per_minute: float) -> None:
        self.capacity = max(per_minute, 1.0)
        self.rate_per_s = per_minute / 60.0
        self.tokens = self.capacity
        self.t = time.monotonic()
        self._lock = threading.Lock()

    def take(self, who: str) -> None:
        with self._lock:
            now = time.monotonic()
            self.tokens = min(self.capacity, self.tokens + (now - self.t) * self.rate_per_s)
            self.t = now
            if self.tokens < 1.0:
                wait_s = (1.0 - self.tokens) / self.rate_per_s
                raise DeployRejected(f"deployer {who!r} is over its rate limit ({self.capacity:g} deploys a minute); "
                                     f"retry in {wait_s:.0f} s")
            self.tokens -= 1.0


def last_sequence(audit_log: Path | None) -> int:
    """The highest sequence the rig accepted (from its audit log): a restarted rig does not accept old requests."""
    if audit_log is None or not Path(audit_log).exists():
        return 0
    best = 0
    for event in read_audit(audit_log):
        seq = event.get("sequence")
        if event.get("outcome") == "accepted" and isinstance(seq, int):
            best = max(best, seq)
    return best


def _put_stop(q: queue.Queue) -> None:
    """Wake the worker with the stop marker, making room in a full queue (pending requests are dropped)."""
    while True:
        try:
            q.put_nowait(None)
            return
        except queue.Full:
            try:
                q.get_nowait()
            except queue.Empty:
                pass


def _sha256(payload: bytes) -> str:
    return "sha256:" + hashlib.sha256(payload).hexdigest()


def start_deploy_service(rig: object, slot: ControllerSlot, status_fn: Callable[[], dict] | None = None,
                         add_tap: Callable[[Callable[[object], None]], object] | None = None,
                         audit: Callable[[dict], None] | None = None,
                         idle_wait: Callable[[], None] | None = None) -> DeployService:
    """Validate ``rig.deploy``, open the TLS router, serve deploy/rollback/status and publish telemetry."""
    section = rig.get("deploy") if isinstance(rig, dict) else getattr(rig, "deploy", None)
    cfg = DeployConfig.from_section(section, _base_dir(rig))
    facts = rig_facts(rig, cfg.raw)
    log = AuditLog(cfg.audit_log, facts.name, audit)
    return DeployService(cfg, facts, slot, status_fn, log, idle_wait).start(add_tap)
