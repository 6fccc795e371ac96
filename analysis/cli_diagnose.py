"""``quakeloop diagnose``: what the simulation gets wrong on measured data, the cause, the gain.

    quakeloop diagnose DATA.csv --config miso|mimo|miso_fis|PATH.toml [--json] [--report DIR] [--split leading]
    quakeloop diagnose --damper-test [CSV] [--json]

The first form reads a measured-data CSV (analysis/measured_data.py), diagnoses it against the system
config and prints the cause, the evidence and the held-out gain (``--json``: one JSON object);
``--report DIR`` writes an HTML report with plots and the extended model's config. The second form
runs the damper part alone on a damper test (default: the Dyke/NEES test shipped in analysis/data/).
"""

from __future__ import annotations

import os

# One BLAS thread: the fits call small matrix routines thousands of times, and on a shared machine
# multithreaded OpenBLAS spends longer waking its threads than a 10 x 10 call takes (numpy is not imported yet).
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import TYPE_CHECKING  # noqa: E402

from core.cli_common import Parser, add_output_options, check_output_dir  # noqa: E402
from core.errors import ConfigError, DataError, UsageError  # noqa: E402

if TYPE_CHECKING:
    from analysis.diagnose.run import Diagnosis
    from sim_plant.plant import System

#: shortest record a diagnosis is made on (its held-out residual tests need several lags of data)
MIN_DIAGNOSIS_S = 2.0


def _parser() -> argparse.ArgumentParser:
    p = Parser(prog="quakeloop diagnose", description=__doc__.split("\n\n")[0])
    p.add_argument("data", nargs="?", help="measured-data CSV (time_s, ground_accel_mps2, accel_N_mps2, ...)")
    p.add_argument("--config", default="miso", help="system: miso, mimo, miso_fis, mimo_fis or a .toml path")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of text")
    p.add_argument("--report", metavar="DIR", help="write an HTML report, plots and the extended model here")
    p.add_argument("--force-hold", choices=("zoh", "foh"), default="zoh",
                   help="hold of the measured damper forces between samples (zoh: as the plant/HIL tick; "
                        "foh: a continuous load cell sampled coarsely)")
    p.add_argument("--split", choices=("interleaved", "leading"), default="interleaved",
                   help="how the record is split into fitting and judged parts (interleaved: alternate blocks, each "
                        "with its share of the strong motion; leading: the first --fit-fraction fits)")
    p.add_argument("--fit-fraction", type=float, default=0.6,
                   help="with --split leading: leading part of the record used for fitting")
    p.add_argument("--damper-test", nargs="?", const="", metavar="CSV",
                   help="diagnose a damper test alone (default: the Dyke/NEES test in analysis/data/)")
    add_output_options(p)
    return p


def load_diagnosis_system(name: str) -> tuple[System, list[str]]:
    """A system config by name or path; ``*_fis`` falls back to a fitted static stand-in if the FIS is absent."""
    from sim_plant.plant import load_system

    try:
        return load_system(name), []
    except (ConfigError, ImportError, FileNotFoundError) as exc:
        if not name.endswith("_fis"):
            raise
        from analysis.diagnose.damper_fit import standin_static_system

        base = load_system(name.removesuffix("_fis"))
        note = (f"{name}: FIS damper model unavailable ({exc}); using a viscous+Coulomb static model fitted to the "
                "Bouc-Wen damper as its stand-in")
        return standin_static_system(base), [note]


def main(argv: list[str]) -> int:
    args = _parser().parse_args(argv)
    check_output_dir(args.report, "--report")
    if args.damper_test is not None:
        return _damper_test(args)
    if not args.data:
        raise UsageError("give a measured-data CSV (quakeloop diagnose DATA.csv --config miso) or --damper-test")
    if not 0.2 <= args.fit_fraction <= 0.9:
        raise UsageError(f"--fit-fraction {args.fit_fraction} must be in 0.2..0.9")
    from analysis.diagnose import diagnose
    from analysis.measured_data import load_measured_csv

    system, notes = load_diagnosis_system(args.config)
    data = load_measured_csv(args.data, n_floors=system.n_floors)
    if data.n_samples * data.dt_s < MIN_DIAGNOSIS_S:  # the held-out part's residual tests need a few periods
        raise DataError(f"{args.data}: {data.n_samples * data.dt_s:.3g} s of data; a diagnosis needs at least "
                        f"{MIN_DIAGNOSIS_S:g} s (fit on the first part, judge on the rest)")
    diag = diagnose(system, data, force_hold=args.force_hold, fit_fraction=args.fit_fraction, split=args.split)
    diag.warnings = notes + diag.warnings
    if args.report:
        from analysis.diagnose.extend import write_extended_config
        from analysis.diagnose.report import write_report

        write_extended_config(diag, args.report)
        write_report(diag, args.report, title=f"quakeloop diagnose {Path(args.data).name} --config {args.config}")
    if args.json:
        print(json.dumps(diag.to_json(), indent=2))
    else:
        _print_text(diag, args.report)
    return 0


def _print_text(diag: Diagnosis, report: str | None) -> None:
    g = diag.gain
    print(f"cause:      {diag.cause}" + (f" ({diag.location})" if diag.location else ""))
    if diag.parameters:
        print("parameters: " + ", ".join(f"{k}={v:.5g}" for k, v in diag.parameters.items()
                                         if isinstance(v, int | float)))
    print(f"gain:       held-out NRMSE {g['before']:.4g} -> {g['after']:.4g} ({100 * g['improvement']:.1f} %)")
    for f in diag.findings[1:]:
        print(f"also:       {f['cause']}" + (f" ({f['location']})" if f["location"] else ""))
    print(f"evidence:   {diag.evidence}")
    print("ranked:     " + ", ".join(f"{r['cause']}={r['score']:.3g}" for r in diag.ranked[:6]))
    print(f"judging:    {diag.judging}")
    if diag.damper:
        d, dg = diag.damper, diag.damper["gain"]
        print(f"damper:     {d['cause']}" + (f" ({d['location']})" if d["location"] else "")
              + f"; force NRMSE {dg['before']:.4g} -> {dg['after']:.4g} ({100 * dg['improvement']:.1f} %)")
    for w in diag.warnings:
        print(f"warning:    {w}", file=sys.stderr)
    if report:
        print(f"report:     {Path(report) / 'index.html'}", file=sys.stderr)


def _damper_test(args: argparse.Namespace) -> int:
    from analysis.diagnose.damper_test import default_damper_test_path, diagnose_damper_test, load_damper_test

    path = Path(args.damper_test) if args.damper_test else default_damper_test_path()
    result = diagnose_damper_test(load_damper_test(path))
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        g = result["gain"]
        print(f"cause:      {result['cause']}  {result['parameters']}")
        print(f"gain:       held-out NRMSE {g['before']:.4g} -> {g['after']:.4g} ({100 * g['improvement']:.1f} %)")
        print(f"evidence:   {result['evidence']}")
    return 0
