"""``quakeloop sweep``: passive voltage 0..1.2 V in 0.1 V steps; best voltage for drift and accel.

All 13 voltages run as one population in the compiled kernel; J is against 0 V (passive-off).
The thesis found 1.1 V best for drift (J1) and 1.0 V for acceleration (J2), artificial quake.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from analysis.sweep import J_NAMES, SweepResult, passive_sweep
from core.cli_common import Parser, add_output_options, check_output_dir, json_finite, notice, seed_int, show_progress
from sim_plant.plant import load_system
from sim_plant.record_args import add_record_arguments, motion_from_args


def format_table(result: SweepResult, title: str) -> str:
    lines = [title, f"{'V':>4} " + " ".join(f"{n:>6}" for n in J_NAMES)
             + f" {'peak drift (mm)':>16} {'peak accel (m/s^2)':>19}  peak force (kN)"]
    for i, v in enumerate(result.volts_V):
        forces = ", ".join(f"{d} {result.peak_force_N[i, j] / 1e3:.2f}" for j, d in enumerate(result.damper_names))
        lines.append(f"{v:4.1f} " + " ".join(f"{result.J[i, c]:6.3f}" for c in range(4))
                     + f" {result.raw[i, 0] * 1e3:16.3f} {result.raw[i, 1]:19.3f}  {forces}")
    lines.append(f"best voltage for drift (J1): {result.best_drift_V:.1f} V; "
                 f"for acceleration (J2): {result.best_accel_V:.1f} V")
    return "\n".join(lines)



def main(argv: list[str]) -> int:
    parser = Parser(prog="quakeloop sweep", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", default="miso", help="system config: miso, mimo or a .toml path")
    add_record_arguments(parser, default="artificial")
    parser.add_argument("--seed", type=seed_int, default=2006, help="seed of the artificial earthquake")
    parser.add_argument("--json", action="store_true", help="print the sweep as one JSON object")
    parser.add_argument("--plot", type=Path, metavar="DIR", help="write sweep.png (J vs voltage) into DIR")
    add_output_options(parser)
    args = parser.parse_args(argv)
    check_output_dir(args.plot, "--plot")
    system = load_system(args.config)
    motion = motion_from_args(args, system.dt_s, seed=args.seed)
    result = passive_sweep(system, motion, progress=show_progress(args))
    title = f"passive sweep, {system.name}, {motion.name} at {args.pga_gal:g} gal (J relative to 0 V)"
    if args.json:
        print(json.dumps(json_finite({"config": system.name, **result.as_dict()})))
    else:
        print(format_table(result, title))
    if args.plot is not None:
        from analysis.plots import sweep_plot

        path = sweep_plot(result.volts_V, result.J, args.plot / "sweep.png", result.best_drift_V,
                          result.best_accel_V, title)
        notice(args, f"wrote {path}")
    return 0
