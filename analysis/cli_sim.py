"""``quakeloop sim``: one controller on one record offline; J1-J4 against passive-off, plots.

J1..J4 divide by the passive-off (0 V) response to the same excitation (thesis eqs. 16-19); the
raw peak and RMS values are the maxima over floors. ``--plot DIR`` writes time histories and the
dampers' hysteresis loops as PNG.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from analysis.evaluation import Scores, score
from analysis.simulation import Response, simulate
from control.registry import LAWS
from control.registry import build_controller as build_named_controller
from core.cli_common import Parser, add_output_options, check_output_dir, json_finite, notice, seed_int, show_progress
from core.errors import UsageError
from runtime.controllers import Controller, Passive
from sim_plant.plant import System, load_system
from sim_plant.record_args import add_record_arguments, motion_from_args


def build_controller(spec: str, system: System) -> Controller:
    """make_controller, with a missing controller file reported before the FIS engine is loaded."""
    if spec.endswith((".json", ".fis")) and not Path(spec).is_file():
        raise UsageError(f"controller file {spec} not found; give an existing .json/.fis FIS file")
    try:
        return build_named_controller(spec, system)
    except ImportError as exc:
        raise UsageError(f"controller {spec}: the FIS engine is not available ({exc}); install the fis package"
                         " or use a passive controller") from None


def format_table(rows: list[tuple[str, Scores]], title: str) -> str:
    head = (f"{'controller':<22} {'J1':>6} {'J2':>6} {'J3':>6} {'J4':>6} {'peak drift':>11} "
            f"{'peak accel':>11} {'rms drift':>10} {'rms accel':>10}  peak force")
    units = f"{'':<22} {'':>6} {'':>6} {'':>6} {'':>6} {'(mm)':>11} {'(m/s^2)':>11} {'(mm)':>10} {'(m/s^2)':>10}  (kN)"
    lines = [title, head, units]
    for name, s in rows:
        forces = ", ".join(f"{d} {f / 1e3:.2f}" for d, f in s.peak_damper_force_N.items()) or "-"
        lines.append(f"{name:<22} {s.J1:6.3f} {s.J2:6.3f} {s.J3:6.3f} {s.J4:6.3f} {s.peak_drift_m * 1e3:11.3f} "
                     f"{s.peak_accel_mps2:11.3f} {s.rms_drift_m * 1e3:10.3f} {s.rms_accel_mps2:10.3f}  {forces}")
    return "\n".join(lines)


def write_plots(directory: Path, response: Response, reference: Response, system: System, title: str) -> list[Path]:
    from analysis import plots  # matplotlib only when plots are asked for

    paths = [plots.time_histories(response, directory / "time_histories.png", reference, title)]
    if response.force_N.shape[1]:
        paths.append(plots.hysteresis(response, system.stories, directory / "hysteresis.png", title))
    return paths


def parse_args(argv: list[str]) -> argparse.Namespace:
    parser = Parser(prog="quakeloop sim", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", default="miso", help="system config: miso, mimo or a .toml path")
    parser.add_argument("--controller", default="passive-on",
                        help="uncontrolled, passive-off, passive-on, a voltage (e.g. 0.8), a FIS file, "
                        f"{', '.join(LAWS)} or a law's .toml")
    add_record_arguments(parser, default="artificial")
    parser.add_argument("--seed", type=seed_int, default=2006, help="seed of the artificial earthquake")
    parser.add_argument("--json", action="store_true", help="print the scores as one JSON object")
    parser.add_argument("--plot", type=Path, metavar="DIR", help="write time histories and hysteresis PNGs")
    add_output_options(parser)
    args = parser.parse_args(argv)
    check_output_dir(args.plot, "--plot")
    return args


def main(argv: list[str]) -> int:
    args = parse_args(argv)
    system = load_system(args.config)
    motion = motion_from_args(args, system.dt_s, seed=args.seed)
    controller = build_controller(args.controller, system)
    progress = show_progress(args)
    response = simulate(system, controller, motion, progress=progress)
    is_off = isinstance(controller, Passive) and controller.volts == 0.0
    off = response if is_off else simulate(system, Passive(system.n_dampers, 0.0), motion, progress=progress)
    scores = score(response, off)
    title = f"{system.name}, {motion.name} at {args.pga_gal:g} gal"
    if args.json:
        print(json.dumps(json_finite(scores.as_dict())))
    else:
        rows = [(controller.name, scores)] + ([] if is_off else [(off.controller, score(off, off))])
        print(format_table(rows, title + " (J relative to passive-off)"))
    if args.plot is not None:
        for path in write_plots(args.plot, response, off, system, f"{controller.name}, {title}"):
            notice(args, f"wrote {path}")
    return 0
