"""The HIL loop at 1 kHz for 60 s (python-can virtual bus, software plant in-process, telemetry to a Rerun
file and to the recording) with the controller ``make run`` runs (the designed MISO FIS), and the same
controller evaluated the naive way with ``skfuzzy.control``.

Reported: overruns (share of ticks), lateness p50/p99/max, the tick's work (read -> update -> guard ->
write -> publish) and the controller's evaluate time (the tick's compiled call, runtime/fused_tick.py: with a
FIS the frames' decode, the FIS, the guard, the frames' encoding and the ring row), against skfuzzy's per-tick
compute on the same FIS and the same recorded inputs (skfuzzy cannot keep 1 kHz: it runs a few hundred ticks after the
loop, and its outputs are compared with the compiled FIS's on those inputs).

Set-up measured (the run's defaults where permitted): the tick thread SCHED_FIFO 50 and the in-process plant
thread SCHED_FIFO 40 (``--rt``; the bench says when the kernel refused), the plant sampling half a period
after the loop's tick (``PlantNode.phase_s``), the recording and Rerun sinks in the telemetry process
(shared-memory ring; ``--telemetry thread`` puts them back on a thread, as peer: ``--compare-thread``).

Peer for the timing numbers, in the same run: a *bare* loop (the same FixedRateScheduler and priority,
an empty tick) for ``--bare-seconds`` before and after the HIL run. It is what this machine's timer wake-ups
allow: on a VM whose host is busy even the bare loop is tens of microseconds late at the median, and the
ratio of the HIL loop's lateness to the bare loop's says how much of it is the loop's own.

Idle CPUs halting vs polling (``--idle-poll both``, the default: the whole bench twice in the same run,
peers included): with ``--idle-poll`` the runtime keeps idle CPUs polling at SCHED_IDLE for the run
(runtime/idle_poll.py), so the loop's wake-up does not wait for a halted vCPU to be scheduled by the host.

Stages (``--profile-seconds``, default 20 s: one more run, idle CPUs as the last run): each tick of that run split
into read (the bus receive; the frames' decode is in the compiled call when the controller runs there), update
(a Python controller's evaluate), guard+publish (the compiled call), write (the frames sent, the heartbeat, the
bus health) and bookkeeping (the rest: the scheduler after its wake-up, the swap check, the ring row's timings,
the histograms), by wrapping those methods on the run's loop (``StageProfile``).

Each figure is printed as a ``FIGURE`` line beside its same-run peer (``bench.figures``; ``bench/run_all.py``
writes them into docs/BENCHMARKS.md).

Targets: overruns <= 0.1 % of ticks, lateness p99 < 100 us, tick work median < 50 us; the controller's
compute per tick against skfuzzy's on the same inputs. Caveat printed with the result: the machine's load
average (a shared 2-core box shows it in every number here; rerun on an idle machine for the loop's own
figures).

    python bench/bench_loop.py [--seconds 60] [--naive-ticks 300] [--controller FILE] [--no-rt]
                               [--telemetry process|thread] [--compare-thread] [--idle-poll off|on|both]
                               [--profile-seconds 20]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from bench.figures import figure  # noqa: E402 - after the path set-up

STARTER = ROOT / "configs" / "controllers" / "miso_starter.fis.json"
#: what ``make run`` runs on the MISO rig (runtime.cli_run.default_controller_spec); the starter where it is missing
DESIGNED = ROOT / "configs" / "controllers" / "miso_designed.fis.json"
#: the stages of one tick as ``--profile-stages`` splits it (bookkeeping: the rest of the tick's work)
STAGES = ("read", "update", "guard_publish", "write", "bookkeeping")


class StageProfile:
    """Per-tick time of each stage of the run's loop, in-run: the loop's stage methods (``_read`` or, when the
    compiled call decodes the frames, ``_receive``; ``_evaluate``, ``_write``) and the compiled call
    (``runtime.hil_loop.tick_kernel``: then the decode is in guard_publish) are wrapped on the instance for the
    run, and each tick's share is taken when the loop adds its tick time to its histogram. The wrappers cost a
    few clock reads a tick: the profiled run's tick is a little slower than a plain one (both are printed)."""

    def __init__(self) -> None:
        self._cur = [0, 0, 0, 0]  # read, update, guard_publish, write of the tick under way (ns)
        self.samples: dict[str, list[int]] = {name: [] for name in (*STAGES, "tick")}
        self._undo: list[tuple[object, str, object]] = []

    def attach(self, loop: object) -> None:
        """Wrap loop's stages (run_hil's on_start hook, before the first tick)."""
        from runtime import hil_loop

        for k, owner, name in ((0, loop, "_read"), (0, loop, "_receive"), (1, loop, "_evaluate"),
                               (2, hil_loop, "tick_kernel"), (3, loop, "_write")):
            if hasattr(owner, name):
                self._wrap(owner, name, k)
        hist = loop.tick_hist_ns  # type: ignore[attr-defined]
        self._wrap_hist(hist)

    def _wrap(self, owner: object, name: str, k: int) -> None:
        inner, cur, clock = getattr(owner, name), self._cur, time.perf_counter_ns

        def timed(*args: object) -> object:
            t0 = clock()
            try:
                return inner(*args)
            finally:
                cur[k] += clock() - t0

        self._undo.append((owner, name, inner))
        setattr(owner, name, timed)

    def _wrap_hist(self, hist: object) -> None:
        add, cur, samples = hist.add, self._cur, self.samples  # type: ignore[attr-defined]
        lists = [samples[name] for name in STAGES[:4]]
        book, total = samples["bookkeeping"], samples["tick"]

        def add_tick(value_ns: int) -> None:
            add(value_ns)
            for k in range(4):
                lists[k].append(cur[k])
            book.append(value_ns - sum(cur))
            total.append(value_ns)
            cur[0] = cur[1] = cur[2] = cur[3] = 0

        hist.add = add_tick  # type: ignore[attr-defined]

    def detach(self) -> None:
        """Put the module-level kernel (and the loop's methods) back."""
        for owner, name, original in reversed(self._undo):
            setattr(owner, name, original)
        self._undo.clear()

    def summary_us(self) -> dict[str, dict[str, float]]:
        """p50 / p99 / mean of each stage over the run's ticks (the first second left out: start-up)."""
        out = {}
        for name, values in self.samples.items():
            v = np.asarray(values[1000:] or values, dtype=np.float64) / 1e3
            if len(v):
                out[name] = {"p50": round(float(np.median(v)), 1), "p99": round(float(np.percentile(v, 99)), 1),
                             "mean": round(float(v.mean()), 1)}
        return out


def skfuzzy_system(fis: object) -> object:
    """The FIS built the naive way with skfuzzy.control (MATLAB-default operators: min, min, max, centroid)."""
    import skfuzzy as fuzz
    from skfuzzy import control as ctrl

    from fis.compiled import DEFAULT_GRID_POINTS

    ants = []
    for v in fis.inputs:
        a = ctrl.Antecedent(np.linspace(v.range[0], v.range[1], DEFAULT_GRID_POINTS), v.name)
        for k, mf in enumerate(v.mfs):
            sigma, c = mf.params
            a[f"m{k + 1}"] = fuzz.gaussmf(a.universe, c, sigma)
        ants.append(a)
    cons = []
    for v in fis.outputs:
        c_ = ctrl.Consequent(np.linspace(v.range[0], v.range[1], DEFAULT_GRID_POINTS), v.name,
                             defuzzify_method="centroid")
        for k, mf in enumerate(v.mfs):
            sigma, c = mf.params
            c_[f"m{k + 1}"] = fuzz.gaussmf(c_.universe, c, sigma)
        cons.append(c_)
    rules = []
    for r in fis.rules:
        term = None
        for a, k in zip(ants, r.antecedent, strict=True):
            if k == 0:
                continue
            t = a[f"m{abs(k)}"] if k > 0 else ~a[f"m{-k}"]
            term = t if term is None else (term & t)
        rules.append(ctrl.Rule(term, tuple(c_[f"m{k}"] for c_, k in zip(cons, r.consequent, strict=True) if k)))
    sim = ctrl.ControlSystemSimulation(ctrl.ControlSystem(rules), cache=False)  # no memo: every tick computes
    return sim, [a.label for a in ants], [c.label for c in cons]


def naive_per_tick_us(fis: object, inputs: np.ndarray, compiled: object) -> tuple[float, float, int]:
    """Median skfuzzy compute per tick (us), max |skfuzzy - compiled| (V), ticks evaluated."""
    sim, in_names, out_names = skfuzzy_system(fis)
    times, diffs = [], []
    for x in inputs:
        xs = np.clip(x, [v.range[0] for v in fis.inputs], [v.range[1] for v in fis.inputs])
        t0 = time.perf_counter_ns()
        for name, value in zip(in_names, xs, strict=True):
            sim.input[name] = float(value)
        sim.compute()
        y = sim.output[out_names[0]]
        times.append(time.perf_counter_ns() - t0)
        diffs.append(abs(y - float(compiled.evaluate(x)[0])))
    return float(np.median(times) / 1e3), float(np.max(diffs)), len(times)


def compiled_per_call_us(controller: object, inputs: np.ndarray) -> float:
    for x in inputs[:100]:
        controller.evaluate(x)
    t = []
    for x in inputs:
        t0 = time.perf_counter_ns()
        controller.evaluate(x)
        t.append(time.perf_counter_ns() - t0)
    return float(np.median(t) / 1e3)


def bare_loop(seconds: float, fifo_priority: int | None) -> dict:
    """Lateness of an empty fixed-rate loop at 1 kHz on a thread of its own (the platform's floor)."""
    import threading

    from runtime.fixed_rate import FixedRateScheduler, configure_realtime, normal_scheduling

    out: dict = {}

    def run() -> None:
        out["realtime"] = configure_realtime(fifo_priority, False)
        sched = FixedRateScheduler(1_000_000)
        sched.start()
        for _ in range(int(seconds * 1000)):
            sched.wait_next()
        out.update(sched.stats())
        out["lateness_us"] = sched.lateness.summary_us()
        normal_scheduling()

    t = threading.Thread(target=run, name="bare-loop")
    t.start()
    t.join()
    return out


def tick_work_peer(controller: object, ticks: int = 3000, gap_s: float = 0.0009) -> dict:
    """The loop's own tick (HILLoop's read -> update -> guard -> write -> publish, the real reader, writer and
    ring on an in-process bus, a node side sending the plant's five frames) timed back to back and after a
    sleep of most of a period, as in the real loop (the difference is what cold caches cost on this machine),
    with the FIS evaluated inside the tick's compiled call and, as peer, the same FIS as a Python controller
    (its evaluate called from the tick, as any Python Controller is), same run."""
    from control.fis_observer import FISObserverController
    from drivers.bus import open_bus
    from drivers.codec import RigCodec
    from drivers.commands import CommandWriter
    from drivers.rig_config import load_rig
    from drivers.sensors import SensorReader
    from fis.controller import FISController
    from runtime.controller_slot import ControllerSlot
    from runtime.guard import SafetyGuard, guard_config
    from runtime.hil_loop import HILLoop, record_schema
    from runtime.ring import TickRing

    class PythonFIS(FISController):
        """The same FIS through its evaluate (a subclass that overrides it is never run inside the kernel)."""

        def evaluate(self, accel_mps2: np.ndarray) -> np.ndarray:
            return self.compiled.evaluate(accel_mps2)

    class PythonSourcedFIS(FISObserverController):
        """The same FIS on observer states and forces through its evaluate (its tick steps in Python)."""

        def evaluate(self, accel_mps2: np.ndarray) -> np.ndarray:
            return super().evaluate(accel_mps2)

    # a FIS the tick kernel evaluates (a FISController or a FISObserverController), peered by its Python twin; any
    # other controller runs in Python only: its compiled rows are left out
    python_fis: object = controller
    if type(controller) is FISController:
        python_fis = PythonFIS(controller.fis, controller.n_dampers)  # type: ignore[attr-defined]
    elif type(controller) is FISObserverController:
        python_fis = PythonSourcedFIS(controller.fis, controller.system, n_grid=controller.compiled.n_grid)
    in_kernel = python_fis is not controller

    rig = load_rig(ROOT / "configs" / "rig.toml")
    codec = RigCodec(rig)
    channel = f"virtual:tick-peer-{os.getpid()}"
    runtime_bus, node = open_bus(channel, rig), open_bus(channel)
    reader, writer = SensorReader(runtime_bus, codec, rig), CommandWriter(runtime_bus, codec, rig)
    n_rules = len(controller.firing) if in_kernel else 0  # type: ignore[attr-defined]
    ring = TickRing(record_schema(rig.n_floors, rig.n_dampers, n_rules), capacity=8192)
    loop = HILLoop(reader, writer, ControllerSlot(controller, {"name": controller.name}), SafetyGuard(
        guard_config(rig), start_safe=False), ring, rate_hz=rig.rate_hz, n_floors=rig.n_floors,
        n_dampers=rig.n_dampers, heartbeat=lambda tick, safe, faults: runtime_bus.send(
            codec.encode_heartbeat(tick, "safe" if safe else "ok", faults)))
    cells = [j for j, d in enumerate(rig.dampers) if d.force_can_id is not None]
    result = {}
    t = 0
    try:
        for name, gap, compiled in (("back_to_back", 0.0, False), ("after_sleep", gap_s, False),
                                    ("compiled_back_to_back", 0.0, True), ("compiled_after_sleep", gap_s, True)):
            if compiled and not in_kernel:
                result[name] = None
                continue
            loop.slot.active.controller = controller if compiled else python_fis
            work = []
            for _ in range(ticks):
                t += 1
                for j in cells:
                    node.send(codec.encode_force(j, 100.0, t))
                for i in range(rig.n_floors):
                    node.send(codec.encode_accel(i, 0.1 * (i + 1), t))
                for m in codec.encode_truth(t, [1e-3] * rig.n_floors, [10.0] * rig.n_dampers, 0.2):
                    node.send(m)
                if gap:
                    time.sleep(gap)
                t0 = time.monotonic_ns()
                # the loop's tick without its scheduler, as run() does it: with the FIS compiled the receive, then
                # the decode inside the tick's compiled call; else the read, then update -> guard -> write
                loop._tick(t, 0, False, t0, 0)  # noqa: SLF001
                work.append(time.monotonic_ns() - t0)
                node.drain()
                if len(ring) > 4096:
                    ring.drain()
            result[name] = round(float(np.median(work[ticks // 10:])) / 1e3, 1)
        result["compiled_ticks"] = loop.ticks_run
    finally:
        runtime_bus.shutdown()
        node.shutdown()
    return result


def _merge_bare(a: dict, b: dict) -> dict:
    """Two bare runs (before and after): ticks and overruns summed, the worse of each lateness figure."""
    return {"ticks": a["ticks"] + b["ticks"], "overruns": a["overruns"] + b["overruns"],
            "lateness_us": {k: max(a["lateness_us"][k], b["lateness_us"][k]) for k in ("p50", "p99", "max")},
            "sched": a["realtime"].get("sched")}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--naive-ticks", type=int, default=300)
    ap.add_argument("--controller", default=str(DESIGNED if DESIGNED.exists() else STARTER)
                    if DESIGNED.exists() or STARTER.exists() else None,
                    help="FIS file (default: the designed MISO FIS, what make run runs)")
    ap.add_argument("--profile-seconds", type=float, default=20.0,
                    help="seconds of one more run with each tick split into read / update / guard+publish / write / "
                         "bookkeeping (0: none)")
    ap.add_argument("--no-rt", action="store_true", help="no SCHED_FIFO (the loop and the plant at normal priority)")
    ap.add_argument("--telemetry", choices=("process", "thread"), default="process")
    ap.add_argument("--bare-seconds", type=float, default=5.0,
                    help="seconds of the bare-loop peer before and after the HIL run (0: none)")
    ap.add_argument("--idle-poll", choices=("off", "on", "both"), default="both",
                    help="idle CPUs halting (off), polling (on), or both in the same run (default)")
    ap.add_argument("--compare-thread", action="store_true",
                    help="also run the same bench with the sinks on a thread (the older layout), same run")
    args = ap.parse_args()
    polls = {"off": [False], "on": [True], "both": [False, True]}[args.idle_poll]
    by_poll = [run_once(args, args.telemetry, poll) for poll in polls]
    if len(by_poll) == 2:
        a, b = by_poll
        print(f"bench_loop: same run, idle CPUs halting vs polling: overruns {a['overruns']} vs {b['overruns']} "
              f"({a['overrun_pct']} vs {b['overrun_pct']} %), lateness p50/p99 {a['lateness_us']['p50']}/"
              f"{a['lateness_us']['p99']} vs {b['lateness_us']['p50']}/{b['lateness_us']['p99']} us, tick work p50 "
              f"{a['tick_work_us']['p50']} vs {b['tick_work_us']['p50']} us; bare loop p99 "
              f"{_bare_p99(a)} vs {_bare_p99(b)} us")
    if args.profile_seconds > 0:
        plain = by_poll[-1]
        prof = run_once(argparse.Namespace(**{**vars(args), "seconds": args.profile_seconds}), args.telemetry,
                        polls[-1], profile=True, figures=False)
        st = prof["stages_us"]
        print(f"bench_loop: stages in-run ({args.profile_seconds:g} s profiled run, idle CPUs "
              f"{'polling' if polls[-1] else 'halting'}), p50 / p99 us: "
              + ", ".join(f"{name} {st[name]['p50']} / {st[name]['p99']}" for name in (*STAGES, "tick"))
              + f"; tick work p50 {plain['tick_work_us']['p50']} us in the plain run")
        for name in STAGES:
            figure(f"stage {name} p50 (profiled run)", st[name]["p50"], "us", "the whole tick, same profiled run",
                   st["tick"]["p50"], note="a share of the tick, not a race: ratio = tick / stage")
    rows = [by_poll[-1]]
    if args.compare_thread and args.telemetry != "thread":
        rows.append(run_once(args, "thread", polls[-1]))
    if len(rows) == 2:
        a, b = rows
        print(f"bench_loop: same run, sinks in a process vs on a thread: overruns {a['overruns']} vs {b['overruns']}, "
              f"lateness p99 {a['lateness_us']['p99']} vs {b['lateness_us']['p99']} us, tick work p50 "
              f"{a['tick_work_us']['p50']} vs {b['tick_work_us']['p50']} us")
    return 0


def _figures(r: dict, idle: str, telemetry: str) -> None:
    """The run's figures, each beside its same-run peer, for docs/BENCHMARKS.md (bench/run_all.py)."""
    where = f"[idle CPUs {idle}, {telemetry} sinks]"
    figure(f"tick work p50 {where}", r["tick_work_us"]["p50"], "us",
           "the same tick outside the run, after a 0.9 ms sleep",
           r["tick_work_peer_us_p50"]["compiled_after_sleep"] or r["tick_work_peer_us_p50"]["after_sleep"],
           target="< 50 us")
    bare = r["bare_loop"]
    if bare is not None:
        figure(f"lateness p99 {where}", r["lateness_us"]["p99"], "us", "a bare fixed-rate loop (empty tick)",
               bare["lateness_us"]["p99"], target="< 100 us")
        bare_pct = round(100.0 * bare["overruns"] / max(bare["ticks"], 1), 3)
        figure(f"overruns {where}", r["overrun_pct"], "% of ticks", "a bare fixed-rate loop (empty tick)", bare_pct,
               target="<= 0.1 %")
    figure(f"controller per tick p50 {where}", r["controller_in_loop_us"]["p50"], "us",
           "skfuzzy.control on the same inputs", r["skfuzzy_us_per_tick"])


def _bare_p99(report: dict) -> object:
    return report["bare_loop"]["lateness_us"]["p99"] if report["bare_loop"] else "-"


def run_once(args: argparse.Namespace, telemetry: str, idle_poll: bool, profile: bool = False,
             figures: bool = True) -> dict:

    import fis as fis_files
    from control.registry import sourced_fis_controller
    from fis.compiled import CompiledFIS
    from fis.controller import FISController
    from runtime.cli_run import RunOptions, run_hil
    from runtime.idle_poll import idle_polling
    from runtime.recording import read_recording
    from sim_plant.ground_motion import artificial_earthquake
    from sim_plant.plant import load_system

    if args.controller is None:
        raise SystemExit("bench_loop: no configs/controllers/miso_starter.fis.json; pass --controller FILE")
    # as `quakeloop run` builds it: a FIS on observer states or forces is a FISObserverController (evaluated in the
    # tick's compiled call, as the thesis's accelerometer FIS)
    fis = fis_files.load(args.controller)
    controller = (sourced_fis_controller(args.controller, load_system("miso"))
                  or FISController(fis, 1, source=args.controller))
    motion = artificial_earthquake(dt_s=0.001, duration_s=args.seconds).scaled_to(100.0)
    load_before = os.getloadavg()[0]
    fifo = None if args.no_rt else 50
    with idle_polling(idle_poll):
        bare_before = bare_loop(args.bare_seconds, fifo) if args.bare_seconds > 0 else None
    with tempfile.TemporaryDirectory() as tmp:
        opts = RunOptions(rig=str(ROOT / "configs" / "rig.toml"), bus=f"virtual:bench-{os.getpid()}",
                          controller_object=controller, record="artificial",
                          rerun=["save", str(Path(tmp) / "bench.rrd")], record_dir=str(Path(tmp) / "rec"),
                          quiet=True, motion_object=motion, rt=not args.no_rt, telemetry=telemetry,
                          idle_poll=idle_poll)
        stages = StageProfile() if profile else None
        try:
            result = run_hil(opts, out=lambda _line: None,
                             on_start=None if stages is None else lambda loop, _plant: stages.attach(loop))
        finally:
            if stages is not None:
                stages.detach()
        rec = read_recording(Path(tmp) / "rec")
        rrd_mb = (Path(tmp) / "bench.rrd").stat().st_size / 1e6
    with idle_polling(idle_poll):
        bare = _merge_bare(bare_before, bare_loop(args.bare_seconds, fifo)) if bare_before is not None else None
        peer_work = tick_work_peer(controller)
    s = result.summary
    load_after = os.getloadavg()[0]
    inputs = rec["accel_mps2"][np.isfinite(rec["accel_mps2"]).all(axis=1)]
    pick = inputs[np.linspace(0, len(inputs) - 1, args.naive_ticks).astype(int)]
    naive_us, naive_diff, naive_n = naive_per_tick_us(fis, pick, CompiledFIS(fis))
    compiled_us = compiled_per_call_us(controller, pick)
    ticks = s["ticks"]
    slots = ticks + s["skipped_slots"]
    overrun_pct = 100.0 * s["overruns"] / max(ticks, 1)
    late, work, ev = s["lateness_us"], s["tick_us"], s["controller_us"]
    report = {
        "seconds": args.seconds, "ticks": ticks, "compiled_ticks": s["compiled_ticks"], "slots": slots,
        "overruns": s["overruns"],
        "overrun_pct": round(overrun_pct, 3), "skipped_slots": s["skipped_slots"], "lateness_us": late,
        "tick_work_us": work, "controller_in_loop_us": ev, "compiled_fis_us_isolated": round(compiled_us, 2),
        "skfuzzy_us_per_tick": round(naive_us, 1), "skfuzzy_ticks": naive_n,
        "skfuzzy_vs_compiled_max_abs_V": naive_diff, "speedup_vs_skfuzzy": round(naive_us / max(ev["p50"], 1e-9), 1),
        "telemetry_dropped": s["telemetry_dropped"], "safe_state_entries": s["safe_state_entries"],
        "rerun_file_MB": round(rrd_mb, 1), "loadavg_1min": [round(load_before, 2), round(load_after, 2)],
        "controller": controller.name, "realtime": s["realtime"], "telemetry": s["telemetry"].get("where"),
        "telemetry_stats": s["telemetry"], "bare_loop": bare, "tick_work_peer_us_p50": peer_work,
        "idle_poll": s["idle_poll"],
    }
    if stages is not None:
        report["stages_us"] = stages.summary_us()
    print(json.dumps(report, indent=1))
    verdict = " ".join(f"{name}={'PASS' if ok else 'MISS'}" for name, ok in (
        ("overruns", overrun_pct <= 0.1), ("lateness_p99", late["p99"] < 100), ("tick_work_p50", work["p50"] < 50),
        ("controller_p50", ev["p50"] < 50)))
    ok = "MISS" not in verdict
    print(f"bench_loop: [{telemetry} sinks, {s['realtime'].get('sched', '?')}, idle CPUs "
          f"{'polling' if idle_poll else 'halting'}]: {ticks} ticks/{args.seconds:g} s, "
          f"overruns {s['overruns']} ({overrun_pct:.2f} %), "
          f"lateness p50/p99/max {late['p50']}/{late['p99']}/{late['max']} us, tick work p50 {work['p50']} us, "
          f"controller p50 {ev['p50']} us vs skfuzzy {naive_us:.0f} us per tick ({report['speedup_vs_skfuzzy']}x), "
          f"targets {'met' if ok else 'NOT met'} (load avg {load_before:.1f}->{load_after:.1f} on "
          f"{os.cpu_count()} cores); {verdict}")
    if bare is not None:
        b = bare["lateness_us"]
        bare_pct = 100.0 * bare["overruns"] / max(bare["ticks"], 1)
        print(f"bench_loop: peer, a bare fixed-rate loop ({bare['sched']}, empty tick, {bare['ticks']} ticks before "
              f"and after): overruns {bare['overruns']} ({bare_pct:.2f} %), lateness p50/p99/max {b['p50']}/{b['p99']}/"
              f"{b['max']} us; HIL/bare lateness p50 {late['p50'] / max(b['p50'], 1e-9):.2f}x, p99 "
              f"{late['p99'] / max(b['p99'], 1e-9):.2f}x")
    if figures:
        _figures(report, "polling" if idle_poll else "halting", telemetry)
    if peer_work["compiled_back_to_back"] is None:
        print(f"bench_loop: peer, the same tick outside the run ({controller.name} in the update stage, in Python): "
              f"work p50 {peer_work['back_to_back']} us back to back, {peer_work['after_sleep']} us after a 0.9 ms "
              f"sleep; the run's tick: {work['p50']} us")
        return report
    print(f"bench_loop: peer, the same tick outside the run, the FIS as a Python controller vs inside the tick's "
          f"compiled call (runtime/fused_tick.py): "
          f"work p50 {peer_work['back_to_back']} vs {peer_work['compiled_back_to_back']} us back to back "
          f"({peer_work['back_to_back'] / max(peer_work['compiled_back_to_back'], 1e-9):.2f}x), "
          f"{peer_work['after_sleep']} vs {peer_work['compiled_after_sleep']} us after a 0.9 ms sleep "
          f"({peer_work['after_sleep'] / max(peer_work['compiled_after_sleep'], 1e-9):.2f}x); the run's tick: "
          f"{work['p50']} us")
    return report


if __name__ == "__main__":
    sys.exit(main())
