"""Rerun output of a HIL run: sinks (spawn / connect / serve / save), the lab blueprint, batched logging.

Everything here runs in the telemetry thread. Tick records arrive in batches (tens of ticks) and go
out as one ``send_columns`` call per entity, which costs about as much as a single ``log`` call: logging
three scalars per tick one call at a time would cost ~100 us of the tick thread's GIL time. The 3-D view
of the swaying frame is decimated to ``frame_hz``.

Entity layout (``time`` timeline in seconds of plant time, ``tick`` sequence); each entity holds several
series (a multi-column Scalars), because a send_columns call costs ~0.2 ms whatever its size:
``sensors/accel`` (m/s^2, one series per floor), ``truth/drift`` (mm, per story), ``truth/ground_accel``,
``commands/written``, ``commands/controller``, ``commands/shadow`` (V, per damper), ``forces`` (kN),
``timing`` (us: lateness, tick work, controller), ``faults`` (safe, fault bits, frames rejected),
``fis/firing`` (per rule), ``frame/floors`` (boxes) and ``frame/columns`` (line strips), displaced by the
truth displacement times ``exaggeration``.

Servers and viewers we start bind 127.0.0.1 (the rerun binary binds 0.0.0.0 unless told).
"""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import time
import uuid
from pathlib import Path

import numpy as np

from core.errors import UsageError
from runtime.fixed_rate import children_at_normal_priority

RERUN_MODES = ("spawn", "connect", "serve", "save")
STORY_HEIGHT_M = 3.0
FLOOR_HALF_SIZE_M = (2.0, 1.5, 0.1)


def blueprint(n_floors: int, damper_names: tuple[str, ...], has_firing: bool) -> object:
    """The lab layout: signals on the left, the frame and the health of the loop on the right."""
    import rerun.blueprint as rrb

    left = [rrb.TimeSeriesView(origin="/sensors/accel", name="Floor acceleration (m/s²)"),
            rrb.TimeSeriesView(origin="/truth/drift", name="Inter-story drift (mm, plant truth)"),
            rrb.TimeSeriesView(origin="/commands", name="Damper commands (V): written, controller, shadow"),
            rrb.TimeSeriesView(origin="/forces", name="Damper forces (kN)")]
    right = [rrb.Spatial3DView(origin="/frame", name="Frame (displacement exaggerated)"),
             rrb.TimeSeriesView(origin="/timing", name="Loop timing (us)"),
             rrb.TimeSeriesView(origin="/faults", name="Faults / safe state")]
    if has_firing:
        right.append(rrb.TimeSeriesView(origin="/fis", name="FIS rule firing strengths"))
    return rrb.Blueprint(rrb.Horizontal(rrb.Vertical(*left), rrb.Vertical(*right), column_shares=[3, 2]),
                         collapse_panels=True)


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _rerun_binary() -> str:
    exe = Path(sys.executable).with_name("rerun")
    if exe.exists():
        return str(exe)
    found = shutil.which("rerun")
    if found is None:
        raise UsageError("the rerun binary is not on PATH; install rerun-sdk (make install)")
    return found


def _wait_listening(port: int, timeout_s: float = 10.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.05)
    raise UsageError(f"rerun did not start listening on 127.0.0.1:{port} within {timeout_s:.0f} s")


class RerunSink:
    """One Rerun recording stream fed with batches of tick records."""

    def __init__(self, mode: str, target: str | None, *, n_floors: int, damper_names: tuple[str, ...],
                 n_rules: int = 0, exaggeration: float = 50.0, frame_hz: float = 25.0,
                 application_id: str = "quakeloop", recording_name: str = "") -> None:
        import rerun as rr

        if mode not in RERUN_MODES:
            raise UsageError(f"--rerun {mode}: choose one of {', '.join(RERUN_MODES)}")
        self.rr = rr
        self.mode = mode
        self.n_floors, self.damper_names, self.n_rules = n_floors, tuple(damper_names), n_rules
        self.exaggeration = exaggeration
        self._frame_every_s = 1.0 / frame_hz
        self._next_frame_t = 0.0
        self._proc: subprocess.Popen | None = None
        self.url = ""
        self.rec = rr.RecordingStream(application_id, recording_id=str(uuid.uuid4()))
        bp = blueprint(n_floors, self.damper_names, n_rules > 0)
        if mode == "save":
            if not target:
                raise UsageError("--rerun save needs a file name (e.g. runs/main.rrd)")
            Path(target).parent.mkdir(parents=True, exist_ok=True)
            self.rec.save(target, default_blueprint=bp)
            self.url = str(target)
        elif mode == "connect":
            self.url = target or "rerun+http://127.0.0.1:9876/proxy"
            self.rec.connect_grpc(self.url, default_blueprint=bp)
        else:  # spawn a viewer / serve a gRPC proxy, both bound to loopback
            port = int(target) if target else _free_port()
            args = [_rerun_binary(), "--bind", "127.0.0.1", "--port", str(port)]
            if mode == "serve":
                args.insert(1, "--serve-grpc")
            # own process group: .venv/bin/rerun is a wrapper that starts the real binary as its child
            with children_at_normal_priority():  # a viewer must never render at the runtime's priority
                self._proc = subprocess.Popen(args, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                              stderr=subprocess.DEVNULL, start_new_session=True)
            try:
                _wait_listening(port)
            except UsageError:
                self._signal_group(signal.SIGKILL)  # a viewer that cannot start (no display): leave nothing behind
                raise
            self.url = f"rerun+http://127.0.0.1:{port}/proxy"
            self.rec.connect_grpc(self.url, default_blueprint=bp)
        if recording_name:
            self.rec.send_recording_name(recording_name)
        self._log_static()

    def _log_static(self) -> None:
        """Series names, once: each entity carries several series (one send_columns per entity per batch)."""
        rr, rec = self.rr, self.rec
        floors = [f"floor {i + 1}" for i in range(self.n_floors)]
        rec.log("sensors/accel", rr.SeriesLines(names=floors), static=True)
        rec.log("truth/drift", rr.SeriesLines(names=[f"story {i + 1}" for i in range(self.n_floors)]), static=True)
        rec.log("truth/ground_accel", rr.SeriesLines(names="ground"), static=True)
        rec.log("commands/written", rr.SeriesLines(names=[f"{n} written" for n in self.damper_names]), static=True)
        rec.log("commands/controller", rr.SeriesLines(names=[f"{n} controller" for n in self.damper_names]),
                static=True)
        rec.log("commands/shadow", rr.SeriesLines(names=[f"{n} shadow" for n in self.damper_names]), static=True)
        rec.log("forces", rr.SeriesLines(names=[f"{n} force" for n in self.damper_names]), static=True)
        rec.log("timing", rr.SeriesLines(names=["lateness", "tick work", "controller"]), static=True)
        rec.log("faults", rr.SeriesLines(names=["safe", "fault bits", "frames rejected"]), static=True)
        if self.n_rules:
            rec.log("fis/firing", rr.SeriesLines(names=[f"rule {r + 1}" for r in range(self.n_rules)]), static=True)

    def send(self, batch: dict[str, np.ndarray]) -> None:
        """About eight send_columns calls for the whole batch, whatever its length (telemetry thread)."""
        rr, rec = self.rr, self.rec
        idx = [rr.TimeColumn("time", duration=batch["time_s"][:, 0]),
               rr.TimeColumn("tick", sequence=batch["tick"][:, 0].astype(np.int64))]

        def scalars(path: str, values: np.ndarray) -> None:
            rec.send_columns(path, indexes=idx, columns=rr.Scalars.columns(scalars=np.ascontiguousarray(values)))

        scalars("sensors/accel", batch["accel_mps2"])
        if np.isfinite(batch["truth_drift_m"]).any():
            scalars("truth/drift", batch["truth_drift_m"] * 1e3)
            scalars("truth/ground_accel", batch["truth_ground_accel_mps2"])
        scalars("commands/written", batch["cmd_V"])
        scalars("commands/controller", batch["cmd_raw_V"])
        if np.isfinite(batch["shadow_cmd_V"]).any():
            scalars("commands/shadow", batch["shadow_cmd_V"])
        if np.isfinite(batch["truth_force_N"]).any():
            scalars("forces", batch["truth_force_N"] * 1e-3)
        scalars("timing", np.column_stack([batch["lateness_us"], batch["tick_us"], batch["eval_us"]]))
        scalars("faults", np.column_stack([batch["safe"], batch["faults"], batch["rejected_total"]]))
        if self.n_rules and "firing" in batch:
            scalars("fis/firing", batch["firing"])
        self._send_frames(batch)

    def _send_frames(self, batch: dict[str, np.ndarray]) -> None:
        """The swaying frame at frame_hz: floors as boxes, columns as line strips."""
        rr, rec = self.rr, self.rec
        t = batch["time_s"][:, 0]
        disp = batch["truth_disp_m"]
        for k in range(len(t)):
            if t[k] < self._next_frame_t:
                continue
            self._next_frame_t = t[k] + self._frame_every_s
            d = disp[k] if np.isfinite(disp[k]).all() else np.zeros(self.n_floors)
            x = np.concatenate([[0.0], d * self.exaggeration])
            z = np.arange(self.n_floors + 1) * STORY_HEIGHT_M
            rec.set_time("time", duration=float(t[k]))
            rec.set_time("tick", sequence=int(batch["tick"][k, 0]))
            centers = np.column_stack([x[1:], np.zeros(self.n_floors), z[1:]])
            safe = bool(batch["safe"][k, 0])
            rec.log("frame/floors", rr.Boxes3D(centers=centers, half_sizes=[FLOOR_HALF_SIZE_M] * self.n_floors,
                                               colors=[(220, 80, 60)] if safe else [(90, 140, 220)],
                                               labels=[f"floor {i + 1}" for i in range(self.n_floors)]))
            hx, hy = FLOOR_HALF_SIZE_M[0] * 0.9, FLOOR_HALF_SIZE_M[1] * 0.9
            strips = [np.column_stack([x + sx * hx, np.full(len(x), sy * hy), z]) for sx in (-1, 1) for sy in (-1, 1)]
            rec.log("frame/columns", rr.LineStrips3D(strips, radii=0.05, colors=[(60, 60, 60)]))

    def close(self) -> None:
        self.rec.flush()
        if self.mode == "save":
            self.rec.disconnect()
        if self._proc is not None and self.mode == "spawn":
            return  # the viewer belongs to the user now
        if self._proc is not None:  # the served proxy ends with the run (as rr.serve_grpc's would)
            self._signal_group(signal.SIGTERM)
            try:
                self._proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self._signal_group(signal.SIGKILL)
                self._proc.wait(timeout=5)

    def _signal_group(self, sig: int) -> None:
        try:
            os.killpg(self._proc.pid, sig)  # type: ignore[union-attr]
        except ProcessLookupError:
            pass
