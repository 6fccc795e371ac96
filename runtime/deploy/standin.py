"""A stand-in for the HIL loop, for the deploy tests and benchmark until ``runtime.hil_loop`` lands.

It does what the real loop does around the slot and nothing else: absolute 1 kHz deadlines, at each
tick ``slot.at_tick_boundary(k)`` then ``evaluate`` on a synthetic acceleration snapshot, and per tick
records (tick, active hash, command, shadow command, lateness). Overrun = the tick's work finished
after the next tick's deadline. Also: ``example_fis`` makes thesis-shaped FIS controllers (10 rules,
one Gaussian MF per rule on every input/output) with a chosen output level, for tests.
"""

from __future__ import annotations

import sys
import threading
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from runtime.controller_slot import ControllerSlot

SWITCH_INTERVAL_S = 1e-4


def example_fis(n_outputs: int = 1, level_V: float = 0.6, name: str = "flc", seed: int = 1,
                v_hi: float = 1.2, input_names: tuple[str, ...] = ("a1", "a2", "a3")) -> dict:
    """A 10-rule Mamdani quakeloop-fis document whose output stays near level_V (easy to tell apart)."""
    rng = np.random.default_rng(seed)
    inputs = [{"name": nm, "unit": "m/s^2", "range": [-1.0, 1.0],
               "mfs": [{"name": f"r{r + 1}", "type": "gaussmf", "params": [0.3, float(rng.uniform(-1, 1))]}
                       for r in range(10)]} for nm in input_names]
    outputs = [{"name": "AB"[o], "unit": "V", "range": [0.0, v_hi],
                "mfs": [{"name": f"r{r + 1}", "type": "gaussmf", "params": [0.1, level_V]} for r in range(10)]}
               for o in range(n_outputs)]
    rules = [{"if": [r + 1] * len(input_names), "then": [r + 1] * n_outputs, "weight": 1.0} for r in range(10)]
    return {"format": "quakeloop-fis", "version": 1, "name": name, "type": "mamdani", "and_method": "min",
            "or_method": "max", "imp_method": "min", "agg_method": "max", "defuzz_method": "centroid",
            "inputs": inputs, "outputs": outputs, "rules": rules}


class StandInLoop:
    """Fixed-rate loop thread around a ControllerSlot; ``records`` grows one row per tick."""

    def __init__(self, slot: ControllerSlot, rate_hz: float = 1000.0, n_floors: int = 3) -> None:
        self.slot, self.period = slot, 1.0 / rate_hz
        self.n_floors = n_floors
        self.tick = 0
        self.overruns = 0
        self.lateness_s: list[float] = []  # tick start - its deadline
        self.work_s: list[float] = []  # tick start -> command ready (boundary + evaluate)
        self.records: list[tuple[int, str, float, float | None]] = []  # tick, active hash, cmd[0], shadow cmd[0]
        self.events: list[tuple[int, str]] = []
        self.taps: list = []
        self._stop = threading.Event()
        self._ring: deque = deque()
        self._thread = threading.Thread(target=self._run, name="standin-loop", daemon=True)
        self._telemetry = threading.Thread(target=self._drain, name="standin-telemetry", daemon=True)

    def start(self) -> StandInLoop:
        # Other threads (deploy worker, Zenoh callbacks, telemetry) hold the GIL for up to the switch
        # interval (5 ms by default) before the loop thread gets it back: at 1 kHz the real loop must
        # shorten it too, which is what this stand-in does.
        sys.setswitchinterval(SWITCH_INTERVAL_S)
        self._thread.start()
        self._telemetry.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        self._telemetry.join(timeout=5)

    def _drain(self) -> None:
        """The telemetry thread: taps run here, never on the tick thread."""
        while not self._stop.is_set():
            while self._ring:
                rec = self._ring.popleft()
                for tap in self.taps:
                    tap(rec)
            time.sleep(0.005)

    def add_tap(self, fn: Callable[[dict], None]) -> None:  # the runtime's tap signature: fn(record)
        self.taps.append(fn)

    def status(self) -> dict:
        late = self.lateness_s[-1000:]
        return {"tick": self.tick, "overruns": self.overruns, "safe_state": False, "faults": 0,
                "lateness_max_us": round(max(late) * 1e6, 1) if late else 0.0}

    def _run(self) -> None:
        t0 = time.perf_counter() + 0.01
        k = 0
        x = np.zeros(self.n_floors)
        while not self._stop.is_set():
            deadline = t0 + k * self.period
            while (now := time.perf_counter()) < deadline:
                if deadline - now > 0.0005:
                    time.sleep(0.0002)
            self.lateness_s.append(now - deadline)
            kind = self.slot.at_tick_boundary(k)
            if kind:
                self.events.append((k, kind))
            t = k * self.period
            x[:] = [0.5 * np.sin(2 * np.pi * 1.0 * t + f) for f in range(self.n_floors)]
            cmd = self.slot.active.controller.evaluate(x)
            shadow = self.slot.shadow.controller.evaluate(x)[0] if self.slot.shadow else None
            self.work_s.append(time.perf_counter() - now)
            self.records.append((k, self.slot.active.hash, float(cmd[0]), None if shadow is None else float(shadow)))
            if k % 10 == 0 and len(self._ring) < 1000:  # bounded hand-over, never blocks the loop
                self._ring.append({"tick": k, "cmd_V": cmd.tolist(), "accel_mps2": x.tolist()})
            if time.perf_counter() > deadline + self.period:
                self.overruns += 1
            self.tick = k
            k += 1


def free_port() -> int:
    """A free TCP port on 127.0.0.1 (tests and the bench listen on loopback only)."""
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def make_lab(directory: str | Path, rig_name: str = "testrig", port: int | None = None, base_rig: str | None = None,
             deployers: tuple[str, ...] = ("deployer",), **deploy_overrides: Any) -> dict:
    """A throwaway lab in directory: PKI (CA, rig, deployers, monitor, a foreign CA's look-alike deployer,
    a second signing key nobody trusts) and a rig dict with a [deploy] section on 127.0.0.1.

    deployers: their CNs; each is mapped to its own signing key, the first is the client's.

    base_rig: a full rig config (e.g. configs/rig.toml) whose bus/floors/dampers the written rig.toml
    copies (paths made absolute), so ``drivers.rig_config.load_rig`` and ``quakeloop run`` accept it.
    Returns {"rig": dict, "pki": paths, "wrong_key": path, "foreign": {"cert", "key"}, "rig_toml": path}.
    """
    from pathlib import Path

    from runtime.deploy.pki import issue, make_ca, make_lab_pki, make_signing_key

    d = Path(directory)
    pki = make_lab_pki(d / "pki", deployers=deployers, monitors=("monitor",))
    wrong_priv, _ = make_signing_key(d / "pki", "stranger")
    (d / "foreign").mkdir(parents=True, exist_ok=True)
    foreign_ca = make_ca(d / "foreign", cn="not-the-lab-ca")
    foreign = issue(foreign_ca, d / "foreign", "deployer", "deployer", server=False)
    dep = pki["deployers"][deployers[0]]
    deploy = {"enabled": True, "endpoint": f"tls/127.0.0.1:{port or free_port()}", "ca": pki["ca"],
              "cert": pki["rig_cert"], "key": pki["rig_key"],
              "deployers": {cn: pki["deployers"][cn]["signing_pub"] for cn in deployers}, "monitors": ["monitor"],
              "audit_log": str(d / "audit.jsonl"), "telemetry_hz": 50,
              "preflight_system": "miso", "client": {"cert": dep["cert"], "key": dep["key"],
                                                     "signing_key": dep["signing_key"]}}
    deploy.update(deploy_overrides)
    rig = {"name": rig_name, "deploy": deploy, "path": str(d / "rig.toml")}
    rig_toml = d / "rig.toml"
    rig_toml.write_text(_toml({**_full_rig(base_rig, rig_name), "deploy": deploy}))
    return {"rig": rig, "pki": pki, "wrong_key": str(wrong_priv),
            "foreign": {"cert": str(foreign.cert), "key": str(foreign.key)}, "rig_toml": str(rig_toml)}


def _full_rig(base_rig: str | None, rig_name: str) -> dict:
    """The base rig's tables with dbc/system as absolute paths (the copy lives in another directory)."""
    import tomllib
    from pathlib import Path

    if base_rig is None:
        return {"name": rig_name}
    base = Path(base_rig).resolve()
    data = tomllib.loads(base.read_text())
    data["name"] = rig_name
    data["dbc"] = str((base.parent / data.get("dbc", "quakeloop.dbc")).resolve())
    system = str(data.get("system", "miso"))
    named = base.parent / "systems" / f"{system}.toml"
    data["system"] = str(Path(system).resolve() if system.endswith(".toml") else named)
    data.pop("deploy", None)
    return data


def _toml(data: dict) -> str:
    """Just enough TOML for make_lab's rig file (strings, numbers, bools, lists of strings, tables)."""
    import json as _json

    def val(v: object) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, int | float):
            return repr(v)
        if isinstance(v, list):
            return "[" + ", ".join(val(x) for x in v) + "]"
        return _json.dumps(str(v))

    def table(prefix: str, t: dict, header: str | None = None) -> list[str]:
        lines = [header or f"[{prefix}]"] if prefix else []
        subs: list[tuple[str, dict, str | None]] = []
        for k, v in t.items():
            name = f"{prefix}.{k}" if prefix else k
            if isinstance(v, dict):
                subs.append((name, v, None))
            elif isinstance(v, list) and v and all(isinstance(x, dict) for x in v):
                subs += [(name, x, f"[[{name}]]") for x in v]
            else:
                lines.append(f"{k} = {val(v)}")
        for p, sub, head in subs:
            lines += [""] + table(p, sub, head)
        return lines

    return "\n".join(table("", data)) + "\n"
