"""Rerun output of a HIL run: sinks (spawn / connect / serve / save), the lab blueprint, logging in columns.

Everything here runs in the telemetry sink (a thread or the telemetry process). Tick records arrive in
batches and go out as one ``send_columns`` call per entity, which costs about as much as a single ``log`` call.
A saved file gets chunks of about ``SAVE_CHUNK_ROWS`` rows (Rerun's own compaction target), so the .rrd is
compact without a post-processing step; a live viewer gets every batch as it comes (smooth scrolling).
The 3-D view of the swaying frame is decimated to ``frame_hz``.

Entity layout (``time`` timeline in seconds of plant time, ``tick`` sequence); each entity holds several
series (a multi-column Scalars): ``sensors/accel`` (m/s^2, one series per floor), ``truth/ground_accel``
(m/s^2, shown with the floors), ``truth/drift`` (mm, per story), ``commands/written``,
``commands/controller``, ``commands/shadow`` (V, per damper), ``forces`` (kN: the plant's truth, per damper),
``forces/load_cell`` (kN: what the load cells measured, on a rig that has them), ``timing`` (us: lateness, tick
work, controller), ``health/safe`` (1 while the safe state holds), ``health/counters`` (fault bits, frames
rejected), ``events`` (a TextLog: safe state in/out with its reason, faults, deploys and rollbacks with the
controller's hash), ``fis/firing`` (per rule), ``frame/ground``, ``frame/floors`` (boxes) and ``frame/columns``
(line strips), displaced by the truth displacement times ``exaggeration``.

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
from typing import TYPE_CHECKING

import numpy as np

from core.errors import UsageError
from runtime.fixed_rate import children_at_normal_priority

if TYPE_CHECKING:  # rerun is imported where a sink opens: a run without one never loads it
    from rerun.blueprint import Blueprint, ScalarAxis

RERUN_MODES = ("spawn", "connect", "serve", "save")
STORY_HEIGHT_M = 3.0
FLOOR_HALF_SIZE_M = (2.0, 1.5, 0.1)
#: rows per chunk in a saved .rrd: Rerun's default compaction target (RERUN_CHUNK_MAX_ROWS)
SAVE_CHUNK_ROWS = 4096
#: where the 3-D view's eye sits and looks: the whole frame, ground to roof, from the front and a little above
EYE_POSITION_M = (10.0, -14.0, 8.0)
#: panels whose y scale a saved file gets fitted to the run's peaks (the viewer labels only powers of ten,
#: so an auto range of +-8 mm shows a single "0" tick; +-10 shows -10, 0, 10)
FITTED_PANELS = ("accel", "drift", "force")

#: event kind -> (TextLog level, text; {detail} is the event's detail)
EVENT_TEXT = {
    "safe_enter": ("WARN", "SAFE STATE entered: {detail}"),
    "safe_leave": ("INFO", "safe state left: {detail}"),
    "armed": ("INFO", "armed: the controller is in charge ({detail})"),
    "swap": ("INFO", "deploy: controller {detail} active"),
    "rollback": ("WARN", "rollback: controller {detail} active"),
    "rollback_refused": ("WARN", "rollback refused: {detail}"),
    "shadow": ("INFO", "shadow controller {detail} installed"),
    "clear_shadow": ("INFO", "shadow controller cleared ({detail})"),
    "bus_fault": ("ERROR", "bus fault: {detail}"),
    "bus_ok": ("INFO", "bus ok: {detail}"),
    "bus_reopened": ("WARN", "bus reopened: {detail}"),
    "read_error": ("ERROR", "read error: {detail}"),
    "controller_error": ("ERROR", "controller error: {detail}"),
    "lockstep_timeout": ("WARN", "lockstep timeout: {detail}"),
    "stop": ("INFO", "run stopped: {detail}"),
}


def event_line(kind: str, detail: str) -> tuple[str, str]:
    """(level, text) of one loop event as the lab reads it in the Events panel."""
    if kind == "audit":
        return "INFO", "audit: " + _audit_text(detail)
    level, text = EVENT_TEXT.get(kind, ("INFO", kind + ": {detail}"))
    if not detail:  # e.g. "armed" with no reason: no empty ": " or "()"
        text = text.replace(": {detail}", "").replace(" ({detail})", "")
    return level, text.format(detail=detail)


def _audit_text(detail: str) -> str:
    """The deploy service's audit record (JSON) as key=value pairs, scalars only."""
    import json

    try:
        record = json.loads(detail)
    except json.JSONDecodeError:
        return detail
    if not isinstance(record, dict):
        return detail
    return ", ".join(f"{k}={v}" for k, v in record.items() if isinstance(v, str | int | float | bool))


def labelled_range(peak: float) -> tuple[float, float]:
    """A symmetric y range around +-peak whose power-of-ten ticks the viewer labels (at least two besides 0)."""
    if not np.isfinite(peak) or peak <= 0:
        return (-1.0, 1.0)
    decade = 10.0 ** np.floor(np.log10(peak))
    for m in (1.0, 1.5, 2.0, 2.5, 10.0):
        if peak * 1.05 <= m * decade:
            return (-m * decade, m * decade)
    return (-10.0 * decade, 10.0 * decade)


def blueprint(n_floors: int, damper_names: tuple[str, ...], has_firing: bool,
              y_ranges: dict[str, tuple[float, float]] | None = None) -> Blueprint:
    """The wall-screen layout: signals left, the frame and rule firing in the middle, the loop's health right.

    y_ranges: fixed y scales by FITTED_PANELS name (a saved file's final layout); else the viewer's auto range.
    """
    import rerun.blueprint as rrb

    legend = rrb.PlotLegend(corner="RightTop", visible=True)
    ranges = y_ranges or {}

    def axis(panel: str) -> ScalarAxis | None:
        return rrb.ScalarAxis(range=ranges[panel]) if panel in ranges else None

    signals = [rrb.TimeSeriesView(origin="/", contents=["/truth/ground_accel", "/sensors/accel"],
                                  name="Ground and floor acceleration (m/s²)", plot_legend=legend,
                                  axis_y=axis("accel")),
               rrb.TimeSeriesView(origin="/truth/drift", name="Inter-story drift (mm, plant truth)",
                                  plot_legend=legend, axis_y=axis("drift")),
               rrb.TimeSeriesView(origin="/forces", name="Damper force (kN)", plot_legend=legend,
                                  axis_y=axis("force")),
               rrb.TimeSeriesView(origin="/commands", name="Damper command (V): written, controller, shadow",
                                  plot_legend=legend)]
    eye = rrb.EyeControls3D(position=EYE_POSITION_M, look_target=(0.0, 0.0, n_floors * STORY_HEIGHT_M / 2),
                            eye_up=(0.0, 0.0, 1.0))
    middle: list = [rrb.Spatial3DView(origin="/frame", name="Frame (displacement exaggerated; red: safe state)",
                                      eye_controls=eye)]
    if has_firing:
        middle.append(rrb.TimeSeriesView(origin="/fis", name="FIS rule firing strength (0..1)",
                                         plot_legend=rrb.PlotLegend(corner="LeftTop", visible=True)))
    from rerun.blueprint.encodings import TextLogColumn, TimelineColumn

    # level and text only: the entity path is always /events, and the viewer cuts a time column to "+1..." in a
    # panel this wide, so each line starts with its plant time instead
    columns = rrb.TextLogColumns(
        timeline_columns=[TimelineColumn("time", visible=False), TimelineColumn("tick", visible=False)],
        text_log_columns=[TextLogColumn("loglevel"), TextLogColumn("body"), TextLogColumn("entitypath", visible=False)])
    health = [rrb.TextLogView(origin="/events", name="Events", columns=columns),
              rrb.TimeSeriesView(origin="/health/safe", name="Safe state (1 = safe)",
                                 axis_y=rrb.ScalarAxis(range=(-0.1, 1.1)), plot_legend=rrb.PlotLegend(visible=False)),
              rrb.TimeSeriesView(origin="/health/counters", name="Fault counters", plot_legend=legend),
              rrb.TimeSeriesView(origin="/timing", name="Loop timing (µs)", plot_legend=legend)]
    return rrb.Blueprint(rrb.Horizontal(rrb.Vertical(*signals), rrb.Vertical(*middle, row_shares=[3, 2][:len(middle)]),
                                        rrb.Vertical(*health, row_shares=[2, 1, 1, 1]), column_shares=[5, 4, 4]),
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
                 application_id: str = "quakeloop", recording_name: str = "", recording_id: str = "",
                 rate_hz: float = 1000.0) -> None:
        import rerun as rr

        if mode not in RERUN_MODES:
            raise UsageError(f"--rerun {mode}: choose one of {', '.join(RERUN_MODES)}")
        self.rr = rr
        self.mode = mode
        self.n_floors, self.damper_names, self.n_rules = n_floors, tuple(damper_names), n_rules
        self.exaggeration = exaggeration
        self._frame_every_s = 1.0 / frame_hz
        self._next_frame_t = 0.0
        self.rate_hz = float(rate_hz)
        self._proc: subprocess.Popen | None = None
        self._pending: list[dict[str, np.ndarray]] = []
        self._pending_rows = 0
        self._pending_events: list[tuple[int, str, str]] = []
        #: a live viewer (spawn / serve / connect) gets every batch at once and its scales refitted as peaks grow
        self.live = mode != "save"
        self.chunk_rows = 1 if self.live else SAVE_CHUNK_ROWS
        self.peaks = dict.fromkeys(FITTED_PANELS, 0.0)
        self._ranges_shown: dict[str, tuple[float, float]] = {}
        self.url = ""
        self.rec = rr.RecordingStream(application_id, recording_id=recording_id or str(uuid.uuid4()))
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
        """Series names, once: each entity carries several series (one send_columns per entity per chunk)."""
        rr, rec = self.rr, self.rec
        floors = [f"floor {i + 1}" for i in range(self.n_floors)]
        rec.log("sensors/accel", rr.SeriesLines(names=floors), static=True)
        rec.log("truth/ground_accel", rr.SeriesLines(names="ground", colors=[(40, 40, 40)], widths=2.0), static=True)
        rec.log("truth/drift", rr.SeriesLines(names=[f"story {i + 1}" for i in range(self.n_floors)]), static=True)
        rec.log("commands/written", rr.SeriesLines(names=[f"{n} written" for n in self.damper_names]), static=True)
        rec.log("commands/controller", rr.SeriesLines(names=[f"{n} controller" for n in self.damper_names]),
                static=True)
        rec.log("commands/shadow", rr.SeriesLines(names=[f"{n} shadow" for n in self.damper_names]), static=True)
        rec.log("forces", rr.SeriesLines(names=[f"damper {n} truth" for n in self.damper_names]), static=True)
        rec.log("forces/load_cell", rr.SeriesLines(names=[f"damper {n} load cell" for n in self.damper_names]),
                static=True)
        rec.log("timing", rr.SeriesLines(names=["lateness", "tick work", "controller"]), static=True)
        # zoomed out, the viewer aggregates samples per pixel: max keeps a short safe stretch or fault visible (an
        # average would draw it as a 0.5 step), and a step line shows a 0/1 state as what it is
        rec.log("health/safe", rr.SeriesLines(names="safe state", colors=[(220, 80, 60)], aggregation_policy="max",
                                              interpolation_mode="stepafter"), static=True)
        rec.log("health/counters", rr.SeriesLines(names=["fault bits", "frames rejected"], aggregation_policy="max",
                                                  interpolation_mode="stepafter"), static=True)
        if self.n_rules:
            rec.log("fis/firing", rr.SeriesLines(names=[f"rule {r + 1}" for r in range(self.n_rules)]), static=True)
        rec.log("frame", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        rec.log("frame/floors", rr.Boxes3D.from_fields(half_sizes=[FLOOR_HALF_SIZE_M] * self.n_floors,
                                                       labels=floors), static=True)
        rec.log("frame/columns", rr.LineStrips3D.from_fields(radii=0.05, colors=[(60, 60, 60)]), static=True)
        ground = [FLOOR_HALF_SIZE_M[0] * 1.6, FLOOR_HALF_SIZE_M[1] * 1.6, 0.05]
        rec.log("frame/ground", rr.Boxes3D(centers=[(0.0, 0.0, 0.0)], half_sizes=[ground], colors=[(140, 120, 90)],
                                           labels=["ground"], fill_mode="solid"), static=True)

    def send(self, batch: dict[str, np.ndarray]) -> None:
        """Queue a batch; a chunk of ``chunk_rows`` rows (saved file) or every batch (live) goes out."""
        self._pending.append(batch)
        self._pending_rows += len(batch["tick"])
        if self._pending_rows >= self.chunk_rows:
            self._send_pending()

    def _send_pending(self) -> None:
        self._send_events()
        if not self._pending:
            return
        batches, self._pending, self._pending_rows = self._pending, [], 0
        batch = batches[0] if len(batches) == 1 else {k: np.concatenate([b[k] for b in batches]) for k in batches[0]}
        self._send_columns(batch)
        self._send_frames(batch)
        if self.live:
            self._refit_live()

    def _send_columns(self, batch: dict[str, np.ndarray]) -> None:
        """About ten send_columns calls for the whole chunk, whatever its length."""
        rr, rec = self.rr, self.rec
        idx = [rr.TimeColumn("time", duration=batch["time_s"][:, 0]),
               rr.TimeColumn("tick", sequence=batch["tick"][:, 0].astype(np.int64))]

        def scalars(path: str, values: np.ndarray) -> None:
            rec.send_columns(path, indexes=idx, columns=rr.Scalars.columns(scalars=np.ascontiguousarray(values)))

        self._track_peaks(batch)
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
        measured = batch.get("force_N")  # a ring built before the load cells were on the bus has none
        if measured is not None and np.isfinite(measured).any():
            scalars("forces/load_cell", measured * 1e-3)
        scalars("timing", np.column_stack([batch["lateness_us"], batch["tick_us"], batch["eval_us"]]))
        scalars("health/safe", batch["safe"])
        scalars("health/counters", np.column_stack([batch["faults"], batch["rejected_total"]]))
        if self.n_rules and "firing" in batch:
            scalars("fis/firing", batch["firing"])

    def _track_peaks(self, batch: dict[str, np.ndarray]) -> None:
        def peak(*arrays: np.ndarray) -> float:
            finite = [np.abs(a[np.isfinite(a)]) for a in arrays]
            return max((float(f.max()) for f in finite if f.size), default=0.0)

        for panel, value in (("accel", peak(batch["accel_mps2"], batch["truth_ground_accel_mps2"])),
                             ("drift", peak(batch["truth_drift_m"]) * 1e3),
                             ("force", peak(batch["truth_force_N"], batch.get("force_N", np.zeros(0))) * 1e-3)):
            self.peaks[panel] = max(self.peaks[panel], value)

    def fitted_ranges(self) -> dict[str, tuple[float, float]]:
        return {k: labelled_range(v) for k, v in self.peaks.items() if v > 0}

    def _refit_live(self) -> None:
        """Live: send the layout again when a peak outgrows its labelled range (a few times per run at most;
        a wall screen has nobody resetting its scales by hand)."""
        ranges = self.fitted_ranges()
        if ranges != self._ranges_shown:
            self._ranges_shown = ranges
            self.rec.send_blueprint(self.fitted_blueprint(), make_active=True, make_default=True)

    def fitted_blueprint(self) -> Blueprint:
        """The layout with y scales fitted to the peaks seen so far (what a saved file opens with)."""
        ranges = self.fitted_ranges()
        return blueprint(self.n_floors, self.damper_names, self.n_rules > 0, ranges)

    def log_events(self, events: list[tuple[int, str, str]]) -> None:
        """Loop events as TextLog lines at their tick: live at once, in a saved file with the next chunk."""
        self._pending_events += events
        if self.live:
            self._send_events()

    def _send_events(self) -> None:
        events, self._pending_events = self._pending_events, []
        if not events:
            return
        rr = self.rr
        ticks = np.array([int(t) for t, _, _ in events], dtype=np.int64)
        lines = [event_line(str(kind), str(detail)) for _, kind, detail in events]
        lines = [(lv, f"{t / self.rate_hz:8.3f} s  {text}") for (lv, text), t in zip(lines, ticks, strict=True)]
        self.rec.send_columns("events", indexes=[rr.TimeColumn("time", duration=ticks / self.rate_hz),
                                                 rr.TimeColumn("tick", sequence=ticks)],
                              columns=rr.TextLog.columns(text=[t for _, t in lines], level=[lv for lv, _ in lines]))

    def _send_frames(self, batch: dict[str, np.ndarray]) -> None:
        """The swaying frame at frame_hz, in columns: floors as boxes, columns as line strips (4 per frame)."""
        rr, rec = self.rr, self.rec
        t = batch["time_s"][:, 0]
        picks = []
        for k in range(len(t)):
            if t[k] >= self._next_frame_t:
                picks.append(k)
                self._next_frame_t = t[k] + self._frame_every_s
        if not picks:
            return
        n, m = self.n_floors, len(picks)
        disp = batch["truth_disp_m"][picks]
        disp = np.where(np.isfinite(disp).all(axis=1, keepdims=True), disp, 0.0)
        x = np.column_stack([np.zeros(m), disp * self.exaggeration])  # (m, n + 1): ground, floors
        z = np.arange(n + 1) * STORY_HEIGHT_M
        centers = np.stack([x[:, 1:], np.zeros((m, n)), np.broadcast_to(z[1:], (m, n))], axis=-1).reshape(-1, 3)
        safe = batch["safe"][picks, 0] > 0.5
        colors = np.repeat(np.where(safe[:, None], [[220, 80, 60]], [[90, 140, 220]]), n, axis=0).astype(np.uint8)
        idx = [rr.TimeColumn("time", duration=t[picks]),
               rr.TimeColumn("tick", sequence=batch["tick"][picks, 0].astype(np.int64))]
        rec.send_columns("frame/floors", indexes=idx,
                         columns=rr.Boxes3D.columns(centers=centers, colors=colors).partition([n] * m))
        hx, hy = FLOOR_HALF_SIZE_M[0] * 0.9, FLOOR_HALF_SIZE_M[1] * 0.9
        strips = [np.column_stack([x[f] + sx * hx, np.full(n + 1, sy * hy), z])
                  for f in range(m) for sx in (-1, 1) for sy in (-1, 1)]
        rec.send_columns("frame/columns", indexes=idx,
                         columns=rr.LineStrips3D.columns(strips=strips).partition([4] * m))

    def close(self) -> None:
        self._send_pending()
        if self.mode == "save":
            self.rec.send_blueprint(self.fitted_blueprint(), make_active=True, make_default=True)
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
        if self._proc is None:  # called only with the viewer process running
            return
        try:
            os.killpg(self._proc.pid, sig)
        except ProcessLookupError:
            pass
