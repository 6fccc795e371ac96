"""``quakeloop identify DATA.csv``: the frame's story stiffnesses and damping from a shake-table test.

Needs the ground and floor accelerations (displacements, damper forces: used when present). A
ground-driven test identifies stiffness per unit mass, so the masses come from the config's
structure or ``--masses`` and every stiffness scales with them. The chain (docs/IDENTIFICATION.md):
modes from the measured transfer functions, stiffnesses that match them, the thesis's NSGA-II CE
around that start, a least-squares polish. ``--out FILE.toml`` writes a system config that
``sim``, ``diagnose`` and ``identify`` accept as it is: a bare frame when the data have no damper
columns, else with the config's dampers.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from analysis.design.sysid_problem import SysidData
from analysis.identify.run import Identification, identify_frame, rayleigh_pair
from analysis.identify.system_toml import system_toml
from analysis.measured_data import load_measured_csv
from core.cli_common import (
    Parser,
    add_output_options,
    check_output_dir,
    check_output_file,
    int_in,
    json_finite,
    seed_int,
    show_progress,
)
from core.errors import DataError, UsageError
from sim_plant.plant import System, load_system
from sim_plant.structure import ShearBuilding

MAX_POP = 1000
MAX_GEN = 1000


def parse_args(argv: list[str]) -> argparse.Namespace:
    p = Parser(prog="quakeloop identify", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("data", type=Path, help="measured-data CSV of a test (ground + floor accelerations at least)")
    p.add_argument("--config", default="miso",
                   help="system config: its structure gives the masses, its dampers are kept if the data have them")
    p.add_argument("--masses", metavar="M1,M2,..", help="floor masses in kg, ground up (overrides the config's)")
    p.add_argument("--pop", type=int_in(4, MAX_POP), default=40, help=f"GA population size (even, 4..{MAX_POP})")
    p.add_argument("--gen", type=int_in(1, MAX_GEN), default=30, help=f"GA generations (1..{MAX_GEN})")
    p.add_argument("--seed", type=seed_int, default=0, help="GA seed")
    p.add_argument("--resample", action="store_true",
                   help="interpolate a jittery time_s (a logger's timestamps) onto its median step instead of refusing")
    p.add_argument("--out", type=Path, help="write the identified system config here (.toml)")
    p.add_argument("--plots", type=Path, metavar="DIR", help="write the GA's Pareto-front PNG into DIR")
    p.add_argument("--json", action="store_true", help="print the result as one JSON object")
    add_output_options(p)
    args = p.parse_args(argv)
    check_output_file(args.out, "--out")
    check_output_dir(args.plots, "--plots")
    return args


def parse_masses(text: str) -> np.ndarray:
    try:
        masses = np.array([float(v) for v in text.split(",")])
    except ValueError:
        raise UsageError(f"--masses {text!r}: floor masses in kg, comma separated (e.g. 1.2,1.2,1.0)") from None
    if len(masses) < 2 or not np.all(np.isfinite(masses)) or np.any(masses <= 0):
        raise UsageError(f"--masses {text!r}: need two or more positive, finite masses in kg")
    return masses


def _check_args(args: argparse.Namespace) -> None:
    if not (4 <= args.pop <= MAX_POP) or args.pop % 2:
        raise UsageError(f"--pop {args.pop}: use an even population from 4 to {MAX_POP}")
    if not 1 <= args.gen <= MAX_GEN:
        raise UsageError(f"--gen {args.gen}: use 1 to {MAX_GEN} generations")
    if args.out is not None and (args.out.suffix != ".toml" or args.out.is_dir()):
        raise UsageError(f"--out {args.out}: give a file name ending in .toml (the system config to write)")


def main(argv: list[str]) -> int:
    args = parse_args(argv)
    _check_args(args)
    system = load_system(args.config)
    if args.masses:
        masses, source = parse_masses(args.masses), "--masses"
    else:
        masses, source = np.array(system.structure.masses_kg), f"the structure of --config {args.config}"
    n = len(masses)
    data = load_measured_csv(args.data, n, resample=args.resample)
    stories = {d.name: d.story for d in system.dampers if d.story <= n}
    sysid = SysidData.from_measured(data, stories)
    configured = system.structure.rayleigh_modes if system.n_floors == n else None
    bar = None
    if show_progress(args):
        from tqdm import tqdm

        bar = tqdm(total=args.gen + 1, desc="identify", unit="gen", file=sys.stderr)
    ident = identify_frame(sysid, masses, source, rayleigh_pair(n, configured), args.pop, args.gen, args.seed,
                           progress=(lambda _a: bar.update(1)) if bar is not None else None)
    if bar is not None:
        bar.close()
    ident.warnings = list(data.warnings) + ident.warnings
    result = ident.to_json() | {"data": str(args.data), "config": args.config, "pop": args.pop, "gen": args.gen,
                                "seed": args.seed}
    if args.out is not None:
        result["out"] = str(write_system(args, ident, system, data.force_N.keys()))
    if args.plots is not None:
        result["plots"] = [str(_plot(ident, args.plots))]
    if args.json:
        print(json.dumps(json_finite(result), indent=2, allow_nan=False))
        return 0
    _print_text(result, ident)
    return 0



def identified_structure(ident: Identification, base: ShearBuilding, name: str) -> ShearBuilding:
    """The fit the identification chose (ident.damping_form) as a structure: Rayleigh or one ratio per mode."""
    n = len(ident.masses_kg)
    fit = ident.written
    modal = ident.damping_form == "modal"
    zeta = ident.rayleigh.zeta
    if not modal and zeta is None:  # a Rayleigh fit always has its ratio
        raise DataError("the identification's Rayleigh fit has no damping ratio; rerun `quakeloop identify`")
    return ShearBuilding(tuple(float(m) for m in ident.masses_kg), tuple(float(k) for k in fit.k_N_per_m),
                         0.0 if modal or zeta is None else float(zeta), ident.rayleigh_modes,
                         base.story_height_m if base.n_floors == n else 3.0, name,
                         tuple(float(z) for z in fit.zeta_modes) if modal else None)


def write_system(args: argparse.Namespace, ident: Identification, system: System,
                 damper_columns: Iterable[str]) -> Path:
    name = f"identified from {args.data.name}"
    dampers = tuple(d for d in system.dampers if d.name in set(damper_columns))
    comment = (f"quakeloop identify {args.data.name} --config {args.config}"
               + (f" --masses {args.masses}" if args.masses else "")
               + f"\nmasses from {ident.masses_from}: the stiffnesses scale with them"
               + f"\nmodes (Hz): {', '.join(f'{f:.4g}' for f in ident.model_modes_hz())}; acceleration NRMSE "
               + ", ".join(f"{v:.3g}" for v in ident.written.nrmse)
               + f"\ndamping: {'one ratio per mode' if ident.damping_form == 'modal' else 'Rayleigh'} (the better "
               + "fit of the two)")
    text = system_toml(name, identified_structure(ident, system.structure, name), system, dampers,
                       args.out.parent, comment)
    try:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text)
    except OSError as exc:
        raise UsageError(f"--out {args.out}: cannot write it ({exc.strerror})") from None
    return args.out


def _plot(ident: Identification, directory: Path) -> Path:
    from analysis.design.plots import pareto_pairs

    try:
        return pareto_pairs(ident.ga_F, ident.ga_rank, ident.objective_names, directory / "pareto_sysid.png",
                            "quakeloop identify", ident.ga_best)
    except OSError as exc:
        raise UsageError(f"--plots {directory}: cannot write there ({exc.strerror})") from None


def _print_text(result: dict, ident: Identification) -> None:
    print(f"identified from {result['data']} ({ident.n_samples} samples at {ident.dt_s * 1e3:.4g} ms); masses "
          f"from {ident.masses_from} (the stiffnesses scale with them)")
    print("modes (Hz):          " + " / ".join(f"{f:.4g}" for f in result["modes_hz"])
          + "   damping ratios: " + " / ".join(f"{z:.4f}" for z in result["damping_ratios"]))
    print("story stiffness:     " + " / ".join(f"{k / 1e3:.4g}" for k in result["story_stiffness_N_per_m"])
          + f" kN/m; Rayleigh fit zeta {result['damping_ratio']:.4f} (modes {ident.rayleigh_modes[0]} and "
          f"{ident.rayleigh_modes[1]})")
    print("acceleration NRMSE:  " + ", ".join(f"{v:.4f}" for v in result["model"]["accel_nrmse"]) + " per floor"
          + f" with {'per-mode' if ident.damping_form == 'modal' else 'Rayleigh'} damping (what the config holds)")
    for w in result["warnings"]:
        print(f"warning: {w}", file=sys.stderr)
    for path in [result.get("out"), *result.get("plots", [])]:
        if path:
            print(f"wrote {path}", file=sys.stderr)  # a notice: stdout holds the result
