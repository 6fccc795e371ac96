"""``quakeloop run``: the HIL job. The runtime against the rig, or against the software plant on CAN.

Where the kernel has SocketCAN (vcan0 exists, or can be created because we run as root) the plant is a
separate process (``quakeloop plant``) and the two talk over vcan0 exactly as the rig would. Elsewhere
both ends use python-can's in-process virtual bus and the plant runs as a thread of this process
(said in one line). The record (default El Centro at 100 gal) runs under the designed controller
(``configs/controllers/<system>_designed.fis.json`` when it exists, else passive-on: said in the
output); the run is recorded (``--record-dir``) and optionally sent to Rerun; at the end J1-J4 (against
an offline passive-off simulation of the same record, drift from the plant's truth frames) and the
loop timing are printed (``--json`` for one machine-readable line).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Protocol

import numpy as np

from core.cli_common import Parser, add_output_options, check_output_dir, check_output_file, notice, show_live_status
from core.errors import BusError, ConfigError, QuakeloopError, UsageError
from core.paths import config_path, find_config
from drivers.rig_config import TELEMETRY_MODES, RigConfig
from runtime.controller_slot import ControllerSlot, warm_up
from runtime.controllers import Controller, make_controller
from runtime.fixed_rate import children_at_normal_priority
from runtime.gc_pauses import frozen_heap
from runtime.guard import SafetyGuard, guard_config
from runtime.hil_loop import HILLoop, record_schema
from runtime.idle_poll import idle_polling
from runtime.recording import (
    EXPORT_FORMATS,
    RecordingWriter,
    export,
    new_run_dir,
    new_run_id,
    read_recording,
    write_summary,
)
from runtime.ring import TickRing
from runtime.run_report import RunTalk, summary_json, summary_text
from runtime.telemetry import Telemetry
from sim_plant.record_args import RecordSpec, add_record_arguments, record_spec

if TYPE_CHECKING:
    import can

    from control.fis_observer import FISObserverController
    from drivers.commands import CommandWriter
    from drivers.sensors import SensorReader
    from sim_plant.can_node import PlantNode
    from sim_plant.ground_motion import GroundMotion
    from sim_plant.plant import System

log = logging.getLogger("quakeloop.runtime")


class Closable(Protocol):
    """What the run closes at its end (the deploy service a factory started)."""

    def close(self) -> None: ...


ROOT = Path(__file__).resolve().parent.parent
CONTROLLERS_DIR = config_path("controllers")
#: --rt: SCHED_FIFO priorities of the tick thread and of an in-process plant thread (below the loop, above
#: everything else: a plant thread preempted by other work while it holds the GIL would stall the loop)
LOOP_FIFO_PRIORITY, PLANT_FIFO_PRIORITY = 50, 40
#: --rt: the policy the runtime's other threads inherit (telemetry relay, Zenoh's, the deploy worker): a thread
#: that holds the GIL must never be preempted by unrelated work while the loop waits for it (priority
#: inversion through the GIL: without it a swap tick can stall for whole periods on a loaded machine). Child processes
#: (telemetry sinks, deploy verifier) reset themselves to normal scheduling.
RUNTIME_FIFO_PRIORITY = 30
#: GIL switch interval while the loop runs: a thread that wants the GIL (the tick thread waking from its
#: sleep) waits at most about this long for another thread to drop it (CPython's default is 5 ms)
SWITCH_INTERVAL_S = 5e-5


@dataclass
class RunOptions:
    rig: str = "configs/rig.toml"
    bus: str | None = None                 # None: the rig's channel (vcan0), falling back to virtual
    controller: str | None = None          # None: the designed controller if present, else passive-on
    record: str = "el_centro"              # a built-in record's name or a record file
    pga_gal: float | None = 100.0          # None: a record file plays as recorded
    record_units: str | None = None        # g | mps2 | gal, for a record file without a unit in its header
    record_dt_s: float | None = None       # the step of a one-column record file
    duration_s: float | None = None
    lockstep: bool = False
    lockstep_timeout_s: float = 0.5         # lockstep: wait this long for a tick's frames, then run it stale
    rerun: list[str] | None = None         # ["save"] (run.rrd in the run dir), ["save", FILE], ["serve"], ...
    #: None: a new runs_dir/<run id>/ (runs_dir/latest links to it); "": no recording; a path: exactly there
    #: (refused when it already holds a recording: nothing is ever overwritten)
    record_dir: str | None = None
    runs_dir: str = "runs"
    export_csv: str | None = None
    rt: bool = False
    plant: str = "auto"                    # auto | thread | process | none (a real rig)
    telemetry: str | None = None           # None: the rig's [runtime] telemetry (auto | process | thread)
    idle_poll: bool | None = None          # None: the rig's [runtime] idle_poll
    quiet: bool = False
    deploy_service_factory: Callable | None = None
    #: a ready ground motion instead of --record/--pga-gal (benchmarks: a 60 s artificial quake)
    motion_object: GroundMotion | None = None
    #: a ready Controller instead of a spec (tests, benchmarks); meta from controller_meta
    controller_object: Controller | None = None
    controller_meta: dict | None = None
    #: tests: build the plant yourself, (rig, bus_spec, system, motion, lockstep) -> PlantHandle
    plant_factory: Callable | None = None


@dataclass
class RunResult:
    summary: dict
    loop: HILLoop
    record_dir: Path | None
    notices: list[str] = field(default_factory=list)


# -- choices made before the run ----------------------------------------------------------------------
def _shown(path: Path) -> str:
    """path relative to the working directory when it is below it (shorter in messages), else absolute."""
    try:
        return str(path.relative_to(Path.cwd()))
    except ValueError:
        return str(path)


def default_controller_spec(system_name: str) -> tuple[str, str]:
    """(spec, notice): the designed FIS for this system if it exists, else passive-on."""
    designed = CONTROLLERS_DIR / f"{system_name}_designed.fis.json"
    if designed.exists():
        return str(designed), f"controller: {_shown(designed)} (the designed {system_name.upper()} FIS)"
    return "passive-on", (f"controller: passive-on ({_shown(designed)} does not exist yet; "
                          "pass --controller FILE to run a FIS)")


def _ensure_vcan(channel: str) -> bool:
    """Create and bring up a vcan interface when we are root and the kernel has the module."""
    if os.geteuid() != 0 or not channel.startswith("vcan") or shutil.which("ip") is None:
        return False
    # MTU 72: a vcan that carries CAN FD frames too (a rig config with fd = true sends nothing else)
    cmds = [["modprobe", "vcan"], ["ip", "link", "add", "dev", channel, "type", "vcan"],
            ["ip", "link", "set", channel, "mtu", "72"], ["ip", "link", "set", "up", channel]]
    for cmd in cmds:
        if shutil.which(cmd[0]) is None:
            return False
        subprocess.run(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, check=False, timeout=10)
    from drivers.bus import socketcan_available

    return socketcan_available(channel)


def choose_bus(requested: str | None, rig: RigConfig) -> tuple[str, str]:
    """(bus spec, notice). SocketCAN when available (or creatable), else an in-process virtual bus."""
    from drivers.bus import is_virtual, kernel_has_can, socketcan_available

    spec = requested or rig.can_channel
    if is_virtual(spec):
        return (spec if ":" in spec else f"virtual:quakeloop-{os.getpid()}"), ""
    if socketcan_available(spec) or _ensure_vcan(spec):
        return spec, ""
    if requested is not None and not spec.startswith("vcan"):
        raise BusError(f"CAN interface {spec!r} is not available; check `ip link show {spec}`")
    why = "this kernel has no CAN support" if not kernel_has_can() else f"no interface {spec}"
    return (f"virtual:quakeloop-{os.getpid()}",
            f"notice: {why}: runtime and plant run over python-can's virtual bus, in one process")


# -- the plant ------------------------------------------------------------------------------------------
class PlantHandle:
    """The software plant, as a thread of this process (virtual bus) or a child process (vcan)."""

    def __init__(self, node: PlantNode | None = None, proc: subprocess.Popen | None = None,
                 bus: can.BusABC | None = None) -> None:
        self.node, self.proc, self.bus = node, proc, bus

    @classmethod
    def thread(cls, rig: RigConfig, bus_spec: str, system: System, motion: GroundMotion, lockstep: bool,
               fifo_priority: int | None = None) -> PlantHandle:
        from drivers.bus import open_bus
        from sim_plant.can_node import PlantNode

        bus = open_bus(bus_spec, rig)
        keep_records = getattr(bus, "keep_records", None)
        if keep_records is not None:
            # an in-process bus: the loop's command frames reach the plant as records packed by the sender,
            # and the plant's recv builds their Messages on its own thread, off the tick's write
            keep_records()
        node = PlantNode(rig, bus, system, motion, lockstep=lockstep, wait_start=True, fifo_priority=fifo_priority)
        node.start_thread()
        return cls(node=node, bus=bus)

    @classmethod
    def process(cls, opts: RunOptions, bus_spec: str) -> PlantHandle:
        args = [sys.executable, "-c", "import sys; from runtime.cli import dispatch; sys.exit(dispatch(sys.argv[1:]))",
                "plant", "--rig", str(find_config(opts.rig).resolve()), "--bus", bus_spec, *_record_spec(opts).argv()]
        if opts.duration_s is not None:
            args += ["--duration", str(opts.duration_s)]
        args.append("--lockstep" if opts.lockstep else "--wait-start")
        if opts.quiet:
            args.append("--quiet")
        # the plant's own report goes to our stderr: stdout carries only our results (--json)
        with children_at_normal_priority():  # the plant process sets its own priority
            proc = subprocess.Popen(args, cwd=ROOT, stdin=subprocess.DEVNULL,
                                    stdout=subprocess.DEVNULL if opts.quiet else sys.stderr)
        return cls(proc=proc)

    @property
    def pid(self) -> int | None:
        return None if self.proc is None else self.proc.pid

    def stop(self) -> None:
        if self.node is not None:
            self.node.stop()
        if self.bus is not None:
            self.bus.shutdown()
            self.bus = None
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


# -- building and running --------------------------------------------------------------------------------
def _controller(spec: str | None, system: System, rig: RigConfig) -> tuple[Controller, dict, str]:
    notice = ""
    if spec is None:
        spec, notice = default_controller_spec(system.name)
    ctrl = _build_controller(spec, system, rig)
    meta = {"name": ctrl.name, "source": spec, "deployed_by": "quakeloop run"}
    if Path(spec).exists():
        import hashlib

        meta["hash"] = hashlib.sha256(Path(spec).read_bytes()).hexdigest()[:16]
    else:
        meta["hash"] = spec
    return ctrl, meta, notice


def _build_controller(spec: str, system: System, rig: RigConfig) -> Controller:
    """A baseline law by name or law .toml, or a FIS file that is not the accelerometer-only form (control.registry,
    as ``sim`` and ``evaluate`` resolve them), else a FIS file, passive-on/off or a voltage
    (runtime.controllers.make_controller) at the rig's voltage limit."""
    from control.registry import LAWS, build_controller, sourced_fis_controller

    if spec in LAWS or spec.endswith(".toml"):
        return build_controller(spec, system)
    if spec.endswith((".json", ".fis")) and Path(spec).is_file():
        # a FIS on observer states or forces, or with switching outputs: a FISObserverController (the compiled tick)
        sourced = sourced_fis_controller(spec, system)
        if sourced is not None:
            _check_load_cells(spec, sourced, rig)
            return sourced
    return make_controller(spec, rig.n_dampers, max(rig.v_max_V))


def _check_load_cells(spec: str, controller: FISObserverController, rig: RigConfig) -> None:
    """A FIS reading force:X needs damper X's load cell on the bus; without it the input would be a constant 0."""
    from control.fis_observer import force_sources_without_load_cell

    cells = [d.name for d in rig.load_cells]
    missing = force_sources_without_load_cell(controller.fis, cells)
    if missing:
        have = ", ".join(cells) or "no damper"
        raise ConfigError(f"{spec} reads {', '.join(missing)} but rig {rig.name!r} has load cells on the bus for "
                          f"{have}; set force_can_id for that damper in the rig config or use a FIS without that input")


def _record_spec(opts: RunOptions) -> RecordSpec:
    """The record the options name, as the runtime loads it and the plant process is told to."""
    return RecordSpec(opts.record, opts.pga_gal, opts.record_units, opts.record_dt_s)


def _truncate(motion: GroundMotion, duration_s: float | None) -> GroundMotion:
    if duration_s is None:
        return motion
    if duration_s <= 0:
        raise UsageError(f"--duration {duration_s}: must be > 0 s")
    n = int(round(duration_s / motion.dt_s)) + 1
    return motion.__class__(motion.name, motion.dt_s, motion.accel_mps2[:n], motion.source)


def run_hil(opts: RunOptions, *, out: Callable[[str], None] = print,
            on_start: Callable[[HILLoop, PlantHandle | None], None] | None = None,
            talk: RunTalk | None = None) -> RunResult:
    """The whole job; returns the summary (also written to the recording's summary.json).

    ``talk`` says the setup stages and "loop started" (and runs the live status line); by default through ``out``.
    """
    from drivers.codec import RigCodec
    from drivers.commands import CommandWriter
    from drivers.health import BusHealth
    from drivers.rig_config import load_rig
    from drivers.sensors import SensorReader
    from sim_plant.plant import load_system

    t_start = time.monotonic()
    talk = talk if talk is not None else RunTalk(out)
    walls: dict[str, float] = {}
    notices: list[str] = []
    rig = load_rig(opts.rig)
    system = load_system(rig.system_path)
    motion = opts.motion_object if opts.motion_object is not None else _record_spec(opts).load(system.dt_s, out)
    motion = _truncate(motion, opts.duration_s)
    n_ticks = len(motion.accel_mps2)
    if opts.controller_object is not None:
        controller, notice = opts.controller_object, ""
        meta = {"name": controller.name, "hash": controller.name, **(opts.controller_meta or {})}
    else:
        controller, meta, notice = _controller(opts.controller, system, rig)
    if notice:
        notices.append(notice)
    bus_spec, notice = choose_bus(opts.bus, rig)
    if notice:
        notices.append(notice)
    for line in notices:
        out(line)
    talk.stage("loading the rig, system, record and controller")

    with contextlib.ExitStack() as stack:  # cleanup in reverse order of creation, also on errors
        if opts.rt:  # every thread created from here on (telemetry relay, Zenoh, deploy worker) inherits FIFO
            notices.append(f"rt: runtime threads {_runtime_threads_realtime(stack)}")
        codec = RigCodec(rig)
        health = BusHealth(bus_spec, rig)
        stack.callback(lambda: health.bus.shutdown())
        reader = SensorReader(health.bus, codec, rig, on_error_frame=health.note_error_frame,
                              on_failure=health.note_failure)
        writer = CommandWriter(health.bus, codec, rig, on_failure=health.note_failure)
        health.attach(reader, writer)
        talk.stage(f"opening the bus ({bus_spec}), compiling the frame codec")

        firing = getattr(controller, "firing", None)
        n_rules = 0 if firing is None else len(firing)
        schema = record_schema(rig.n_floors, rig.n_dampers, n_rules)
        warm_up(controller, rig.n_floors)  # JIT / first-call work now, not in tick 0
        talk.stage(f"compiling the controller's kernels ({controller.name})")
        slot = ControllerSlot(controller, meta, n_inputs=rig.n_floors)

        def heartbeat(tick: int, safe: bool, faults: int) -> None:
            writer.send_heartbeat(tick, "safe" if safe else "ok", faults)

        # real time starts before the first frame arrives: begin safe, arm after healthy ticks (not an entry)
        guard = SafetyGuard(guard_config(rig), start_safe=not opts.lockstep)
        run_id = new_run_id()
        record_dir = _record_dir(opts, run_id)
        run_meta = {"run_id": run_id, "rig": rig.name, "system": system.name, "record": opts.record,
                    "pga_gal": opts.pga_gal, "rate_hz": rig.rate_hz, "bus": bus_spec, "lockstep": opts.lockstep,
                    "controller": controller.name, "controller_hash": meta["hash"],
                    "damper_names": list(rig.damper_names),
                    "started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
        opts.rerun = _rerun_target(opts.rerun, record_dir)  # the resolved file, also for the caller's report
        rerun_kwargs = {"n_floors": rig.n_floors, "damper_names": tuple(rig.damper_names), "n_rules": n_rules,
                        "recording_id": run_id, "rate_hz": rig.rate_hz,
                        "recording_name": f"{motion.name} {motion.pga_gal:.4g} gal, {controller.name}"}
        period_s = 0.1 if opts.rerun else 0.05
        telemetry = _open_telemetry(opts, rig, schema, record_dir, run_meta, rerun_kwargs, period_s, stack, out)
        ring = telemetry.ring
        loop = HILLoop(reader, writer, slot, guard, ring, rate_hz=rig.rate_hz,
                       n_floors=rig.n_floors, n_dampers=rig.n_dampers, lockstep=opts.lockstep,
                       lockstep_timeout_s=opts.lockstep_timeout_s, health=health,
                       heartbeat=heartbeat, heartbeat_every_ticks=rig.heartbeat_every_ticks)
        telemetry.events = loop.events
        deploy = _start_deploy(opts, rig, slot, loop, telemetry, notices, out)
        if deploy is not None:
            stack.callback(deploy.close)
        telemetry.start()
        stack.callback(telemetry.stop)
        talk.stage(f"starting the telemetry ({'process' if telemetry.process is not None else 'thread'})")

        mode = opts.plant
        if mode == "auto":
            mode = "thread" if bus_spec.startswith("virtual") else "process"
        plant: PlantHandle | None = None
        if opts.plant_factory is not None:
            plant = opts.plant_factory(rig, bus_spec, system, motion, opts.lockstep)
        elif mode == "thread":
            plant = PlantHandle.thread(rig, bus_spec, system, motion, opts.lockstep,
                                       fifo_priority=PLANT_FIFO_PRIORITY if opts.rt else None)
        elif mode == "process":
            plant = PlantHandle.process(opts, bus_spec)
        if plant is not None:
            stack.callback(plant.stop)
            _await_plant(reader, plant, timeout_s=180.0)  # a plant process imports numba, scipy: slow in a VM
            talk.stage(f"starting the plant ({'process' if plant.proc is not None else 'thread'}) and its kernels")
        stack.callback(_send_stopped, writer, loop)
        stack.callback(_restore_signal_handlers, _install_signal_handlers(loop))
        stack.callback(sys.setswitchinterval, sys.getswitchinterval())
        if opts.lockstep:
            heartbeat(0, False, 0)  # start handshake: the plant's sample 0 is our tick 0
        idle = stack.enter_context(idle_polling(
            rig.runtime.idle_poll if opts.idle_poll is None else opts.idle_poll))
        if on_start is not None:
            on_start(loop, plant)
        sys.setswitchinterval(SWITCH_INTERVAL_S)
        walls["setup_s"] = time.monotonic() - t_start
        # with a software plant the run ends on its "done" (a plant running late still plays the whole record);
        # the tick limit is a backstop. Against a rig (no plant) it is the record length.
        limit = n_ticks if plant is None or opts.lockstep else 3 * n_ticks + 10 * rig.rate_hz
        if plant is not None and plant.proc is not None:  # a plant process that dies never says "done"
            proc = plant.proc

            def watch_plant() -> None:
                proc.wait()
                loop.limit_to(n_ticks)

            threading.Thread(target=watch_plant, daemon=True, name="quakeloop-plant-watch").start()
        talk.loop_started(loop, n_ticks, rig.rate_hz)
        with frozen_heap() as gc_pauses:  # the imports' and set-up's objects are never scanned during the run
            try:
                loop.run(limit, fifo_priority=LOOP_FIFO_PRIORITY if opts.rt else None, lock_memory=opts.rt)
            finally:
                talk.loop_ended()
        walls["loop_s"] = time.monotonic() - t_start - walls["setup_s"]
    summary = {"run_id": run_id, **_summary(loop, telemetry, system, motion, record_dir, notices)}
    summary["gc"] = gc_pauses.summary()
    summary["idle_poll"] = idle["idle_poll"]
    summary.update({"lockstep": opts.lockstep, "rate_hz": rig.rate_hz, "record": opts.record,
                    "pga_gal": opts.pga_gal, "setup_stages_s": dict(talk.stages_s)})
    walls["total_s"] = time.monotonic() - t_start
    summary["wall_s"] = {k: round(v, 2) for k, v in walls.items()}
    if telemetry.recorder is not None:
        telemetry.recorder.close(summary)
    elif record_dir is not None:
        write_summary(record_dir, summary)
    if record_dir is not None:
        if opts.export_csv:
            export(record_dir, opts.export_csv)
    return RunResult(summary, loop, record_dir, notices)


def _record_dir(opts: RunOptions, run_id: str) -> Path | None:
    """Where this run is recorded: its own new directory unless told (see RunOptions.record_dir)."""
    if opts.record_dir == "":
        return None
    if opts.record_dir is None:
        return new_run_dir(opts.runs_dir, run_id)
    return Path(opts.record_dir)


def _rerun_target(rerun: list[str] | None, record_dir: Path | None) -> list[str] | None:
    """``--rerun save`` without a file saves into the run's directory; an existing .rrd is never overwritten."""
    if not rerun or rerun[0] != "save":
        return rerun
    if len(rerun) == 1:
        if record_dir is None:
            raise UsageError("--rerun save without a file needs a recording directory; give --rerun save FILE.rrd")
        return ["save", str(record_dir / "run.rrd")]
    if Path(rerun[1]).exists():
        raise UsageError(f"--rerun save {rerun[1]}: the file exists and is never overwritten; give a new name, or "
                         "--rerun save alone (the run's directory then holds run.rrd)")
    return rerun


def _runtime_threads_realtime(stack: contextlib.ExitStack) -> str:
    """SCHED_FIFO RUNTIME_FIFO_PRIORITY for the calling thread (its new threads inherit it), undone at exit."""
    try:
        old = (os.sched_getscheduler(0), os.sched_getparam(0))
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(RUNTIME_FIFO_PRIORITY))
    except (OSError, AttributeError) as exc:
        return f"SCHED_OTHER (SCHED_FIFO refused: {exc})"
    stack.callback(lambda: os.sched_setscheduler(0, old[0], old[1]))
    return f"SCHED_FIFO priority {RUNTIME_FIFO_PRIORITY} (inherited by the relay, Zenoh and deploy threads)"


def _open_telemetry(opts: RunOptions, rig: RigConfig, schema: dict, record_dir: Path | None, run_meta: dict,
                    rerun_kwargs: dict, period_s: float, stack: contextlib.ExitStack,
                    out: Callable[[str], None]) -> Telemetry:
    """The ring and its sinks: in a child process (shared-memory ring) or on a thread of this process."""
    # QUAKELOOP_TELEMETRY overrides the rig's default where a whole environment wants it (the emulated vcan VM:
    # timing means nothing there and a second interpreter per run costs minutes)
    mode = opts.telemetry or os.environ.get("QUAKELOOP_TELEMETRY") or rig.runtime.telemetry
    if mode not in TELEMETRY_MODES:
        raise UsageError(f"--telemetry {mode}: choose one of {', '.join(TELEMETRY_MODES)}")
    auto = mode == "auto"
    if auto:
        mode = "thread" if opts.lockstep else "process"
    capacity = rig.runtime.telemetry_queue
    flush_s = rig.runtime.recording_flush_s
    if mode == "process" and (record_dir is not None or opts.rerun):
        from runtime.telemetry_process import SinkConfig, TelemetryProcess, TelemetryProcessError

        try:
            proc = TelemetryProcess(schema, capacity, SinkConfig(
                record_dir=str(record_dir) if record_dir else None, run_meta=run_meta, rerun=opts.rerun,
                rerun_kwargs=rerun_kwargs, period_s=period_s, flush_s=flush_s))
            proc.start()
        except (TelemetryProcessError, OSError) as exc:  # no /dev/shm, a child that cannot start
            if not auto:
                raise
            out(f"notice: telemetry process unavailable ({exc}); recording and Rerun run on a thread")
        else:
            if opts.rerun and opts.rerun[0] in ("serve", "spawn"):
                out(f"rerun: {opts.rerun[0]} at {proc.rerun_url}")
            telemetry = Telemetry(proc.ring, period_s=period_s, flush_s=flush_s, process=proc)
            stack.callback(lambda: proc.stop() if not proc.closed else None)  # after telemetry.stop: a no-op
            return telemetry
    recorder = RecordingWriter(record_dir, schema, run_meta) if record_dir else None
    sink = None
    if opts.rerun:
        from runtime.rerun_view import RerunSink

        sink = RerunSink(opts.rerun[0], opts.rerun[1] if len(opts.rerun) > 1 else None, **rerun_kwargs)
        stack.callback(sink.close)
        if sink.mode in ("serve", "spawn"):
            out(f"rerun: {sink.mode} at {sink.url}")
    ring = TickRing(schema, capacity=capacity)
    return Telemetry(ring, recorder=recorder, rerun=sink, period_s=period_s, flush_s=flush_s)


def _await_plant(reader: SensorReader, plant: PlantHandle, timeout_s: float) -> None:
    """Before the loop starts: wait until the software plant announces 'waiting' (it starts on our heartbeat)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            reader.poll(0)
        except BusError as exc:
            raise BusError(f"waiting for the software plant: {exc}") from exc
        status = getattr(reader, "plant_status", None)
        if status is not None and status.state == "waiting":
            return
        if plant.proc is not None and plant.proc.poll() is not None:
            raise BusError(f"the plant process exited with code {plant.proc.returncode} before the run started")
        time.sleep(0.01)
    raise BusError(f"the software plant did not announce itself within {timeout_s:.0f} s")


def _send_stopped(writer: CommandWriter, loop: HILLoop) -> None:
    """Tell the plant (and the drivers) the runtime stopped; best effort, the bus may be gone."""
    try:
        writer.send_heartbeat(max(loop.tick, 0), "stopped", 0)
    except BusError as exc:
        log.info("could not send the 'stopped' heartbeat: %s", exc)


def _start_deploy(opts: RunOptions, rig: RigConfig, slot: ControllerSlot, loop: HILLoop, telemetry: Telemetry,
                  notices: list[str], out: Callable[[str], None]) -> Closable | None:
    """The deploy engineer's Zenoh service, when the rig has an enabled [deploy] section."""
    section = getattr(rig, "deploy", {}) or {}
    if not section.get("enabled", False):
        return None
    factory = opts.deploy_service_factory
    if factory is None:
        from runtime.deploy.service import start_deploy_service  # lazily: Zenoh only when enabled

        factory = start_deploy_service

    def audit(event: dict) -> None:
        loop.events.append((loop.tick, "audit", json.dumps(event, default=str)))

    handle = factory(rig, slot, loop.status, lambda fn: telemetry.add_tap(fn, 10), audit, idle_wait=loop.wait_idle)
    out("deploy: Zenoh service started ([deploy] enabled)")
    notices.append("deploy service started")
    return handle


def _install_signal_handlers(loop: HILLoop) -> dict:
    if threading.current_thread() is not threading.main_thread():
        return {}
    old = {}
    for sig in (signal.SIGINT, signal.SIGTERM):
        old[sig] = signal.signal(sig, lambda signum, frame: loop.stop(f"signal {signum}"))
    return old


def _restore_signal_handlers(old: dict) -> None:
    for sig, handler in old.items():
        signal.signal(sig, handler)


# -- results -----------------------------------------------------------------------------------------------
def scores_from_recording(rec_dir: Path, system: System, motion: GroundMotion, whole_record: bool = False) -> dict:
    """J1-J4 of the run (truth drift, measured accelerations) against offline passive-off (compiled path).

    whole_record: the plant played the whole motion (it said "done"), so passive-off runs on all of it;
    otherwise on as many samples as the run had ticks. In real time the recorded ticks sample the plant's
    trajectory (a skipped slot is a missing sample), so peaks can be missed by a sample: J1/J2 are then
    slightly optimistic; lockstep runs have every sample.
    """
    from analysis.evaluation import raw_measures
    from analysis.simulation import simulate_passive_population

    rec = read_recording(rec_dir)
    drift, accel = rec["truth_drift_m"], rec["accel_mps2"]
    ok = np.isfinite(drift).all(axis=1) & np.isfinite(accel).all(axis=1)
    if not ok.any():
        return {"J1": None, "J2": None, "J3": None, "J4": None, "scored_ticks": 0}
    n = len(motion.accel_mps2) if whole_record else int(rec["tick"][ok, 0].max()) + 1
    ref_motion = motion.__class__(motion.name, motion.dt_s, motion.accel_mps2[:n], motion.source)
    off = raw_measures(simulate_passive_population(system, np.zeros(1), ref_motion))
    d, a = np.abs(drift[ok]), accel[ok]
    run = (float(d.max()), float(np.abs(a).max()), float(np.sqrt((drift[ok] ** 2).mean(axis=0)).max()),
           float(np.sqrt((a ** 2).mean(axis=0)).max()))
    out: dict[str, object] = {f"J{i + 1}": (round(r / o, 4) if o > 0 else None)
                              for i, (r, o) in enumerate(zip(run, off, strict=True))}
    force = rec["truth_force_N"][ok]
    out.update({"scored_ticks": int(ok.sum()), "peak_drift_mm": round(run[0] * 1e3, 3),
                "peak_accel_mps2": round(run[1], 3),
                # where the peaks are, 1-based: drift column i is story i, acceleration column i is floor i
                "peak_drift_story": int(np.argmax(d.max(axis=0))) + 1,
                "peak_accel_floor": int(np.argmax(np.abs(a).max(axis=0))) + 1,
                "peak_force_kN": {name: round(float(np.nanmax(np.abs(force[:, j]))) / 1e3, 2)
                                  for j, name in enumerate(system.damper_names)}})
    return out


def _summary(loop: HILLoop, telemetry: Telemetry, system: System, motion: GroundMotion,
             record_dir: Path | None, notices: list[str]) -> dict:
    """The run's counters and timing, and J1-J4 from the recording (closed or flushed by now)."""
    if telemetry.recorder is not None:
        telemetry.recorder.flush()
    timing = loop.timing()
    st = loop.status()
    summary = {
        "ticks": loop.ticks_run,
        "compiled_ticks": timing["compiled_ticks"],
        "overruns": timing["overruns"],
        "skipped_slots": timing["skipped_slots"],
        "lateness_us": {k: round(v, 1) for k, v in timing["lateness_us"].items() if k in ("p50", "p99", "max")},
        "tick_us": {k: round(v, 1) for k, v in timing["tick_us"].items() if k in ("p50", "p99", "max")},
        "controller_us": {k: round(v, 1) for k, v in timing["eval_us"].items() if k in ("p50", "p99", "max")},
        "frames_rejected": st["faults"]["frames_rejected"],
        "frames_rejected_by_reason": st["faults"]["frames_rejected_by_reason"],
        "safe_state_entries": st["guard"]["safe_state_entries"],
        "safe_state_entries_by_reason": st["guard"]["entries_by_reason"],
        "nan_commands": st["guard"]["nan_commands"],
        "controller_errors": st["faults"]["controller_errors"],
        "write_errors": st["faults"]["write_errors"],
        "lockstep_timeouts": st["faults"]["lockstep_timeouts"],
        # ticks a force-sensing controller ran on a load cell older than stale_ticks (safe state, stale_force)
        "force_stale_ticks": st["faults"]["force_stale_ticks"],
        "lost_force_frames": getattr(loop.reader, "lost_force_frames", []),
        "telemetry_dropped": loop.ring.dropped,
        "telemetry": telemetry.stats(),
        "stop_reason": loop.stop_reason,
        "controller": st["controller"]["name"],
        "realtime": loop.realtime,
        "notices": notices,
    }
    if record_dir is not None:
        summary.update(scores_from_recording(record_dir, system, motion,
                                             whole_record=loop.stop_reason == "plant done"))
    else:
        summary.update({"J1": None, "J2": None, "J3": None, "J4": None})
    return summary


def build_parser() -> argparse.ArgumentParser:
    p = Parser(prog="quakeloop run", description=__doc__.split("\n\n")[0])
    p.add_argument("--rig", default="configs/rig.toml", help="rig config (default configs/rig.toml)")
    p.add_argument("--bus", default=None, help="vcan0 / can0 (socketcan) or virtual[:NAME]; default: the rig's "
                                               "channel, falling back to the virtual bus where there is no vcan")
    p.add_argument("--controller", default=None, help="FIS file, clipped-optimal, skyhook, lyapunov, a law .toml, "
                                                      "passive-on, passive-off, a voltage; default: "
                                                      "configs/controllers/<system>_designed.fis.json or passive-on")
    add_record_arguments(p, default="el_centro")
    p.add_argument("--duration", type=float, default=None, help="seconds of the record to run (default: all)")
    p.add_argument("--lockstep", action="store_true", help="pace the loop by the plant's frames, not the clock")
    p.add_argument("--rerun", nargs="+", metavar=("MODE", "ARG"), default=None,
                   help="spawn [PORT] | connect [URL] | serve [PORT] | save [FILE.rrd] (default: run.rrd in the run's "
                        "directory; servers bind 127.0.0.1)")
    p.add_argument("--record-dir", default=None, help="recording directory (default: a new runs/<run id>/, "
                                                      "runs/latest links to it; never overwritten; '' for none)")
    p.add_argument("--export-csv", default=None, help="also export the run here: .csv (+ .meta.json), .parquet, .mat")
    p.add_argument("--plant", choices=("auto", "thread", "process", "none"), default="auto",
                   help="where the software plant runs (none: a real rig is on the bus)")
    p.add_argument("--telemetry", choices=TELEMETRY_MODES, default=None,
                   help="where the recording and Rerun sinks run (default: the rig's [runtime] telemetry; "
                        "process keeps them off the loop's GIL)")
    p.add_argument("--rt", action="store_true",
                   help="SCHED_FIFO (and mlockall) for the loop thread and an in-process plant thread")
    p.add_argument("--idle-poll", action=argparse.BooleanOptionalAction, default=None,
                   help="keep idle CPUs polling during the run, not halting (the loop's wake-up then does not "
                        "wait for a halted CPU; they show 100%% busy); default: the rig's [runtime] idle_poll")
    p.add_argument("--json", action="store_true", help="print the whole run summary as one JSON line")
    add_output_options(p)
    return p


def _check_rerun(rerun: list[str] | None) -> None:
    """--rerun MODE [ARG]: the mode known, a port a port, a save file writable, before anything starts."""
    if not rerun:
        return
    mode, arg = rerun[0], rerun[1:]
    if mode not in ("spawn", "connect", "serve", "save"):
        raise UsageError(f"--rerun {mode}: choose spawn, connect, serve or save")
    if len(arg) > 1:
        raise UsageError(f"--rerun {' '.join(rerun)}: give at most one argument after the mode")
    if mode in ("spawn", "serve") and arg and not (arg[0].isdigit() and 1 <= int(arg[0]) <= 65535):
        raise UsageError(f"--rerun {mode} {arg[0]}: the argument is a TCP port 1..65535 (servers bind 127.0.0.1)")
    if mode == "save" and arg:
        check_output_file(arg[0], "--rerun save")


def _export(result: RunResult, path: str) -> str | None:
    """The run exported (by suffix); None, or the one-line error (the run and its summary stand)."""
    if result.record_dir is None:
        return f"--export-csv {path}: the run was not recorded (--record-dir ''); nothing to export"
    try:
        export(result.record_dir, path)
    except OSError as exc:
        return f"--export-csv {path}: {exc.strerror or exc}; the run is recorded in {result.record_dir}"
    except QuakeloopError as exc:
        return f"--export-csv {path}: {exc}; the run is recorded in {result.record_dir}"
    return None


def main(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    _check_rerun(args.rerun)
    check_output_dir(args.record_dir, "--record-dir")
    check_output_file(args.export_csv, "--export-csv")
    if args.export_csv and args.record_dir == "":
        raise UsageError("--export-csv needs the recording; drop --record-dir '' or --export-csv")
    if args.export_csv and Path(args.export_csv).suffix.lower() not in EXPORT_FORMATS:
        raise UsageError(f"--export-csv {args.export_csv}: export to {', '.join(EXPORT_FORMATS)} (by the suffix)")
    if args.duration is not None and args.duration <= 0:
        raise UsageError(f"--duration {args.duration}: must be > 0 s")
    level = logging.INFO if args.verbose else logging.ERROR if args.quiet else logging.WARNING
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    spec = record_spec(args)
    opts = RunOptions(rig=args.rig, bus=args.bus, controller=args.controller, record=spec.name,
                      pga_gal=spec.pga_gal, record_units=spec.units, record_dt_s=spec.record_dt_s,
                      duration_s=args.duration, lockstep=args.lockstep, rerun=args.rerun,
                      record_dir=args.record_dir, export_csv=None, rt=args.rt, plant=args.plant,
                      telemetry=args.telemetry, idle_poll=args.idle_poll, quiet=args.quiet)

    def say(line: str) -> None:  # setup stages, notices: stderr, so stdout holds only the result
        notice(args, line)

    result = run_hil(opts, out=say, talk=RunTalk(say, live=show_live_status(args)))
    export_error = _export(result, args.export_csv) if args.export_csv else None
    if export_error is not None:
        result.summary["export_error"] = export_error
    result.summary["record_dir"] = None if result.record_dir is None else str(result.record_dir)
    if args.json:
        print(summary_json(result.summary), flush=True)
    else:
        print(summary_text(result.summary, int(result.summary.get("rate_hz") or 1000), verbose=args.verbose),
              flush=True)
        if result.record_dir is not None:
            saved = opts.rerun[1] if opts.rerun and len(opts.rerun) > 1 and opts.rerun[0] == "save" else None
            say(f"recording: {result.record_dir}" + (f"; rerun: {saved}" if saved else ""))
    if export_error is not None:
        raise UsageError(export_error)  # after the summary: the run's results are never lost to a bad path
    return 0
