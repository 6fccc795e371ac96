"""Benchmark: deploy round trip (command to ack) and the loop's lateness with vs without deploys.

One process runs the 1 kHz loop (runtime.deploy.standin until runtime.hil_loop lands) and the deploy
service (mutual TLS on 127.0.0.1); a second process plays the deploying laptop, so its work does not
count against the loop's GIL. Quiet and deploy windows alternate (the machine is shared: alternating
cancels slow drifts in background load); the ratio compares them measured in the same run.

    .venv/bin/python bench/bench_deploy.py [--windows 3] [--window-s 3] [--json]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from runtime.controller_slot import ControllerSlot  # noqa: E402
from runtime.controllers import Passive  # noqa: E402
from runtime.deploy.service import start_deploy_service  # noqa: E402
from runtime.deploy.standin import StandInLoop, make_lab  # noqa: E402

CLIENT = r"""
import json, sys, time
from runtime.deploy.artifact import build_artifact
from runtime.deploy.client import DeployClient
from runtime.deploy.signing import load_private_key, sign_artifact
from runtime.deploy.standin import example_fis
from runtime.deploy.validation import rig_facts, validate
lab = json.loads(sys.argv[1]); seconds = float(sys.argv[2])
dep = lab["pki"]["deployers"]["deployer"]
facts = rig_facts(lab["rig"], lab["rig"]["deploy"])
key = load_private_key(dep["signing_key"])
arts = []
for i, level in enumerate((0.3, 0.9)):
    fis = example_fis(level_V=level, name=f"bench{i}", seed=i)
    arts.append(sign_artifact(build_artifact(fis, validate(fis, facts, run_preflight=False).compat(facts)), key))
with DeployClient(lab["rig"]["deploy"]["endpoint"], lab["rig"]["name"], lab["pki"]["ca"], dep["cert"], dep["key"]) as c:
    for line in sys.stdin:
        if line.strip() == "quit":
            break
        out, t_end, i = [], time.monotonic() + seconds, 0
        while time.monotonic() < t_end:
            ack = c.deploy(arts[i % 2]); i += 1
            out.append({"rtt_ms": ack["round_trip_ms"], "service_ms": ack["service_ms"], "ok": ack["ok"],
                        "tick": ack.get("tick"), "inproc_ms": ack.get("cost", {}).get("inproc_ms", float("nan"))})
        print(json.dumps(out), flush=True)
"""


def _window(loop: StandInLoop, fn) -> dict:  # noqa: ANN001
    k0 = len(loop.lateness_s)
    o0 = loop.overruns
    extra = fn()
    late = np.array(loop.lateness_s[k0:]) * 1e6
    return {"ticks": len(late), "overruns": loop.overruns - o0, "p50_us": float(np.percentile(late, 50)),
            "p99_us": float(np.percentile(late, 99)), "max_us": float(late.max()), "extra": extra}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--windows", type=int, default=3)
    ap.add_argument("--window-s", type=float, default=3.0)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        lab = make_lab(tmp, rig_name="benchrig")
        slot = ControllerSlot(Passive(1, 0.0), {"hash": "builtin:passive-off"})
        loop = StandInLoop(slot).start()
        service = start_deploy_service(lab["rig"], slot, loop.status, loop.add_tap, None)
        client = subprocess.Popen([sys.executable, "-c", CLIENT, json.dumps(lab), str(args.window_s)], cwd=ROOT,
                                  stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        quiet, busy = [], []
        try:
            time.sleep(1.0)
            for _ in range(args.windows):
                quiet.append(_window(loop, lambda: time.sleep(args.window_s)))

                def deploys() -> list:
                    client.stdin.write("go\n")  # type: ignore[union-attr]
                    client.stdin.flush()  # type: ignore[union-attr]
                    return json.loads(client.stdout.readline())  # type: ignore[union-attr]

                busy.append(_window(loop, deploys))
            client.stdin.write("quit\n")  # type: ignore[union-attr]
            client.stdin.flush()  # type: ignore[union-attr]
            client.wait(timeout=30)
        finally:
            if client.poll() is None:
                client.kill()
            service.close()
            loop.stop()
    acks = [a for w in busy for a in w["extra"]]
    rtt = np.array([a["rtt_ms"] for a in acks])
    svc = np.array([a["service_ms"] for a in acks])
    inproc = np.array([a["inproc_ms"] for a in acks])

    def agg(ws: list[dict]) -> dict:
        ticks = sum(w["ticks"] for w in ws)
        return {"ticks": ticks, "overrun_rate": sum(w["overruns"] for w in ws) / ticks,
                "p99_us": float(np.median([w["p99_us"] for w in ws])), "max_us": max(w["max_us"] for w in ws)}

    q, b = agg(quiet), agg(busy)
    result = {"deploys": len(acks), "all_ok": all(a["ok"] for a in acks),
              "rtt_ms_p50": float(np.median(rtt)), "rtt_ms_max": float(rtt.max()),
              "service_ms_p50": float(np.median(svc)), "inproc_ms_p50": float(np.median(inproc)),
              "inproc_ms_max": float(inproc.max()), "quiet": q, "deploying": b,
              "lateness_p99_ratio": b["p99_us"] / max(q["p99_us"], 1e-9),
              "overrun_rate_ratio": b["overrun_rate"] / q["overrun_rate"] if q["overrun_rate"] else float("inf")}
    if args.json:
        print(json.dumps(result))
    print(f"bench_deploy: {len(acks)} deploys, round trip p50 {result['rtt_ms_p50']:.0f} ms (max "
          f"{result['rtt_ms_max']:.0f}); loop lateness p99 {b['p99_us']:.0f} us deploying vs "
          f"{q['p99_us']:.0f} us quiet "
          f"(ratio {result['lateness_p99_ratio']:.2f}); overruns {b['overrun_rate']:.2%} vs {q['overrun_rate']:.2%}; "
          f"GIL-side work per deploy p50 {result['inproc_ms_p50']:.2f} ms (max {result['inproc_ms_max']:.2f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
