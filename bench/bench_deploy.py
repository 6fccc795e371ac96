"""Benchmark: deploy round trip (command to ack) and the HIL loop's timing while deploys arrive.

The real run (``runtime.cli_run.run_hil``: the 1 kHz loop, the software plant on the virtual bus, the
recording in the telemetry process, the deploy service from the rig's ``[deploy]``, mutual TLS on
127.0.0.1), with ``--rt`` as ``make run`` uses it. A second process plays the deploying laptop (its work
does not count against the loop's GIL): it alternates quiet windows and windows of back-to-back
deploys of two signed controllers (the machine is shared: alternating cancels slow drifts in background
load, and both kinds of window are measured in the same run).

Read from the recording afterwards: every swap's tick (the ack's), whether that tick or the next one
overran (an overrun caused by a swap would show there), the swap tick's own work, and lateness / overrun
rate in deploy windows vs quiet windows.

Idle CPUs halting vs polling (``--idle-poll``, runtime/idle_poll.py): by default the whole bench runs
both ways in the same run, halting first.

    .venv/bin/python bench/bench_deploy.py [--windows 3] [--window-s 3] [--no-rt] [--idle-poll off|on|both] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

CLIENT = r"""
import json, sys, time
from drivers.rig_config import load_rig
from runtime.deploy.artifact import build_artifact
from runtime.deploy.client import DeployClient
from runtime.deploy.signing import load_private_key, sign_artifact
from runtime.deploy.standin import example_fis
from runtime.deploy.validation import rig_facts, validate
lab = json.loads(sys.argv[1]); windows = int(sys.argv[2]); window_s = float(sys.argv[3])
rig = load_rig(lab["rig_toml"])
dep = lab["pki"]["deployers"]["deployer"]
facts = rig_facts(rig, rig.deploy)
key = load_private_key(dep["signing_key"])
arts = []  # (fis, compat): signed per deploy, each with the rig's next sequence (the rig refuses a replay)
for i, level in enumerate((0.3, 0.9)):
    fis = example_fis(level_V=level, name=f"bench{i}", seed=i)
    arts.append((fis, validate(fis, facts, run_preflight=False).compat(facts)))
seq = 0
out = []
with DeployClient(rig.deploy["endpoint"], rig.name, lab["pki"]["ca"], dep["cert"], dep["key"]) as c:
    print(json.dumps({"ready": True}), flush=True)
    sys.stdin.readline()  # go: the loop is armed
    for w in range(windows):
        quiet_tick = c.status()["runtime"]["tick"]
        time.sleep(window_s)
        acks, t_end, i = [], time.monotonic() + window_s, 0
        start_tick = c.status()["runtime"]["tick"]
        while time.monotonic() < t_end:
            seq = max(seq, c.next_sequence() - 1) + 1
            fis, compat = arts[i % 2]; i += 1
            ack = c.deploy(sign_artifact(build_artifact(fis, compat, sequence=seq), key))
            acks.append({"rtt_ms": ack["round_trip_ms"], "ok": ack["ok"], "tick": ack.get("tick"),
                         "wall_ms": ack.get("cost", {}).get("wall_ms", float("nan")),
                         "inproc_cpu_ms": ack.get("cost", {}).get("inproc_cpu_ms", float("nan"))})
        end_tick = c.status()["runtime"]["tick"]
        out.append({"quiet": [quiet_tick, start_tick], "deploy": [start_tick, end_tick], "acks": acks})
print(json.dumps(out), flush=True)
"""


def _window_stats(ticks: np.ndarray, late_us: np.ndarray, overrun: np.ndarray, spans: list[list[int]]) -> dict:
    sel = np.zeros(len(ticks), dtype=bool)
    for a, b in spans:
        sel |= (ticks >= a) & (ticks < b)
    n = int(sel.sum())
    return {"ticks": n, "overruns": int(overrun[sel].sum()), "overrun_rate": float(overrun[sel].mean()) if n else 0.0,
            "p99_us": float(np.percentile(late_us[sel], 99)) if n else float("nan"),
            "max_us": float(late_us[sel].max()) if n else float("nan")}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--windows", type=int, default=3)
    ap.add_argument("--window-s", type=float, default=3.0)
    ap.add_argument("--no-rt", action="store_true")
    ap.add_argument("--idle-poll", choices=("off", "on", "both"), default="both")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    for idle_poll in {"off": [False], "on": [True], "both": [False, True]}[args.idle_poll]:
        bench_once(args, idle_poll)
    return 0


def bench_once(args: argparse.Namespace, idle_poll: bool) -> dict:
    from runtime.cli_run import RunOptions, run_hil
    from runtime.deploy.standin import make_lab
    from runtime.recording import read_recording

    duration_s = 4.0 + 2 * args.windows * args.window_s + 6.0  # arming, the windows, slack for slow acks
    with tempfile.TemporaryDirectory() as tmp:
        lab = make_lab(Path(tmp) / "lab", rig_name="benchrig", base_rig=str(ROOT / "configs" / "rig.toml"),
                       deploys_per_minute=6000)  # back-to-back deploys are the point here
        opts = RunOptions(rig=lab["rig_toml"], bus=f"virtual:bench-deploy-{os.getpid()}", controller="passive-off",
                          record="artificial", duration_s=duration_s, plant="thread", record_dir=str(Path(tmp) / "rec"),
                          quiet=True, rt=not args.no_rt, telemetry="process",
                          idle_poll=idle_poll)
        started = threading.Event()
        holder: dict = {}

        def run() -> None:
            holder["result"] = run_hil(opts, out=lambda _line: None, on_start=lambda loop, _p: (
                holder.setdefault("loop", loop), started.set()))

        runner = threading.Thread(target=run, name="hil-run")
        runner.start()
        client = None
        try:
            if not started.wait(120):
                raise SystemExit("bench_deploy: the HIL run did not start")
            # the deploying laptop connects once the rig's service is up (it starts with the run)
            client = subprocess.Popen([sys.executable, "-c", CLIENT, json.dumps(lab), str(args.windows),
                                       str(args.window_s)], cwd=ROOT, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                      text=True)
            if not json.loads(client.stdout.readline() or "{}").get("ready"):  # type: ignore[union-attr]
                raise SystemExit("bench_deploy: the deploying client did not connect")
            while holder["loop"].tick < 2000 and runner.is_alive():  # armed, plant shaking
                time.sleep(0.05)
            client.stdin.write("go\n")  # type: ignore[union-attr]
            client.stdin.flush()  # type: ignore[union-attr]
            windows = json.loads(client.stdout.readline())  # type: ignore[union-attr]
            client.wait(timeout=30)
            runner.join(timeout=duration_s + 120)
        finally:
            if client is not None and client.poll() is None:
                client.kill()
            if runner.is_alive():
                holder["loop"].stop("bench aborted")
                runner.join(60)
        rec = read_recording(Path(tmp) / "rec")
        summary = holder["result"].summary
    ticks = rec["tick"][:, 0].astype(int)
    late = rec["lateness_us"][:, 0]
    overrun = rec["overrun"][:, 0] > 0
    tick_us = rec["tick_us"][:, 0]
    acks = [a for w in windows for a in w["acks"]]
    swaps = []
    for a in acks:
        i = int(np.searchsorted(ticks, a["tick"]))
        if i + 1 < len(ticks) and ticks[i] == a["tick"]:
            swaps.append({"tick": a["tick"], "overrun_at_or_after": bool(overrun[i] or overrun[i + 1]),
                          "tick_us": float(tick_us[i])})
    quiet = _window_stats(ticks, late, overrun, [w["quiet"] for w in windows])
    busy = _window_stats(ticks, late, overrun, [w["deploy"] for w in windows])
    rtt = np.array([a["rtt_ms"] for a in acks])
    wall = np.array([a["wall_ms"] for a in acks])
    inproc_cpu = np.array([a["inproc_cpu_ms"] for a in acks])
    normal_work = np.median(tick_us[~np.isin(ticks, [s["tick"] for s in swaps])])
    swap_overruns = sum(s["overrun_at_or_after"] for s in swaps)
    result = {"deploys": len(acks), "all_ok": all(a["ok"] for a in acks), "swaps_in_recording": len(swaps),
              "swaps_with_an_overrun_at_or_after": swap_overruns,
              "swap_tick_work_us_max": max((s["tick_us"] for s in swaps), default=float("nan")),
              "swaps": swaps, "rtt_ms_p50": float(np.median(rtt)), "rtt_ms_max": float(rtt.max()),
              "rig_wall_ms_p50": float(np.nanmedian(wall)), "inproc_cpu_ms_p50": float(np.nanmedian(inproc_cpu)),
              "swap_tick_work_us_p50": float(np.median([s["tick_us"] for s in swaps])) if swaps else float("nan"),
              "other_tick_work_us_p50": float(normal_work), "quiet": quiet, "deploying": busy,
              "lateness_p99_ratio": busy["p99_us"] / max(quiet["p99_us"], 1e-9),
              "run": {k: summary[k] for k in ("ticks", "overruns", "lateness_us", "realtime", "gc", "idle_poll")},
              "loadavg_1min": round(os.getloadavg()[0], 2)}
    if args.json:
        print(json.dumps(result))
    print(f"bench_deploy [idle CPUs {'polling' if idle_poll else 'halting'}]: {len(acks)} deploys into a running "
          f"HIL run, round trip p50 {result['rtt_ms_p50']:.0f} ms "
          f"(max {result['rtt_ms_max']:.0f}); swaps with an overrun at the swap tick or the next: {swap_overruns} of "
          f"{len(swaps)} (swap tick work p50 {result['swap_tick_work_us_p50']:.0f} us vs {normal_work:.0f} us for "
          f"the other ticks, max {result['swap_tick_work_us_max']:.0f} us); rig-side per deploy p50 "
          f"{result['rig_wall_ms_p50']:.1f} ms wall (verifier process included), "
          f"{result['inproc_cpu_ms_p50']:.2f} ms CPU in the runtime process; lateness p99 "
          f"{busy['p99_us']:.0f} us deploying vs {quiet['p99_us']:.0f} us quiet (ratio "
          f"{result['lateness_p99_ratio']:.2f}); overruns {busy['overruns']}/{busy['ticks']} vs "
          f"{quiet['overruns']}/{quiet['ticks']} ticks; garbage collections in the run "
          f"{summary['gc']['collections']} (longest {max(summary['gc']['max_us']):.0f} us); "
          f"load {result['loadavg_1min']}")
    return result


if __name__ == "__main__":
    sys.exit(main())
