"""The extended model as a config a simulation can load: a system TOML plus an ``[effects]`` section.

Layout (read by ``sim_plant.effects.load_extended_system``)::

    name = "miso+stiffness_change"
    base = "/abs/path/configs/systems/miso.toml"   # the nominal system
    [effects]
    specs = ["stiffness_change:story=2,factor=0.8801"]
    [dampers]                                       # optional: damper model files replaced by the fit
    A = "damper_A_fitted.toml"
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from analysis.diagnose.run import Diagnosis


def _toml_value(v: object) -> str:
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, bool):
        return "true" if v else "false"
    return repr(v)


def write_extended_config(diag: Diagnosis, out_dir: str | Path) -> Path:
    """Write extended_system.toml (and any fitted damper TOML) into out_dir; returns its path."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    base = diag.ctx.system.source or diag.ctx.system.name
    specs = list(diag.effects)
    lines = ["# extended model written by quakeloop diagnose; load with sim_plant.effects.load_extended_system",
             f"name = {_toml_value(diag.ctx.system.name + '+' + diag.cause)}",
             f"base = {_toml_value(str(Path(base).resolve()) if Path(base).exists() else base)}",
             "", "[effects]", "specs = [" + ", ".join(_toml_value(s) for s in specs) + "]"]
    replaced = []
    for w in diag.all_winners or ([diag.winner] if diag.winner is not None else []):
        if "replacement" not in w.extra:
            continue
        params = w.extra["replacement"](w.x)
        name = str(w.location).split()[-1]
        dpath = out / f"damper_{name}_fitted.toml"
        body = ["# Bouc-Wen damper fitted by quakeloop diagnose (damper_model extension)", 'model = "bouc_wen"']
        body += [f"{k} = {_toml_value(v)}" for k, v in dataclasses.asdict(params).items()]
        dpath.write_text("\n".join(body) + "\n")
        replaced.append(f"{name} = {_toml_value(dpath.name)}")
    if replaced:
        lines += ["", "[dampers]", *replaced]
    path = out / "extended_system.toml"
    path.write_text("\n".join(lines) + "\n")
    return path
