"""``quakeloop fis``: evaluate a FIS file on one input vector, or convert between .fis and .json.

    quakeloop fis eval FILE --inputs -0.3,0.2,0.5 [--json] [--rules]
    quakeloop fis convert IN OUT [--json]   (format from each extension: .fis or .json)

``eval`` takes the FIS's inputs in its own order, whatever they read (accelerations, observer drifts,
forces): no observer runs here. A switching output prints the FIS output and the command it gives.
"""

from __future__ import annotations

import argparse
import json
import math

import fis as fis_files
from core.cli_common import Parser, add_output_options, check_output_file, notice
from core.errors import UsageError
from fis.compiled import CompiledFIS
from fis.switch import apply_switches, switch_table


def _parser() -> argparse.ArgumentParser:
    parser = Parser(prog="quakeloop fis", description="evaluate or convert a FIS file (.json / MATLAB .fis)")
    sub = parser.add_subparsers(dest="action", required=True, parser_class=Parser)
    ev = sub.add_parser("eval", help="evaluate the FIS on one input vector",
                        description="Evaluate the FIS on one input vector. The values are the FIS's inputs in its "
                                    "own order, in their units (e.g. drift_vel:1 in m/s, force:A in N): they are "
                                    "the features themselves, no observer runs. A switching output also prints "
                                    "its command (the range's upper end at or above the threshold, else its "
                                    "lower end).")
    ev.add_argument("file", help="FIS file (.json or .fis)")
    ev.add_argument("--inputs", required=True,
                    help="comma-separated input values in the FIS's input order, e.g. -0.3,0.2,0.5")
    ev.add_argument("--json", action="store_true",
                    help='print {"outputs": [...]} as JSON (and "commands" when an output switches)')
    ev.add_argument("--rules", action="store_true", help="also print the per-rule firing strengths")
    add_output_options(ev)
    cv = sub.add_parser("convert", help="convert between .fis and .json (by extension)")
    cv.add_argument("src", help="input FIS file")
    cv.add_argument("dst", help="output FIS file")
    add_output_options(cv, json_help='print {"wrote": ..., "type": ..., ...} as JSON')
    return parser


def _parse_inputs(text: str, n_inputs: int) -> list[float]:
    parts = [p.strip() for p in text.split(",") if p.strip()]
    try:
        values = [float(p) for p in parts]
    except ValueError:
        raise UsageError(f"--inputs {text!r}: give comma-separated numbers, e.g. 0.3,-0.2,0.5") from None
    if len(values) != n_inputs:
        raise UsageError(f"--inputs has {len(values)} values but the FIS has {n_inputs} inputs; give them in the "
                         "FIS's input order")
    if not all(math.isfinite(v) for v in values):
        raise UsageError(f"--inputs {text!r}: values must be finite")
    return values


def _eval(args: argparse.Namespace) -> int:
    fis = fis_files.load(args.file)
    values = _parse_inputs(args.inputs, fis.n_inputs)
    compiled = CompiledFIS(fis)
    y = compiled.evaluate(values)
    outputs = [float(v) for v in y]
    firing = [float(v) for v in compiled.firing]
    commands = [float(v) for v in apply_switches(y, switch_table(fis), y.copy())]
    if args.json:
        doc: dict[str, list[float] | list[str]] = {"outputs": outputs}
        if fis.switches:
            doc["commands"] = commands
        if not fis.is_accel_only:
            doc["sources"] = fis.sources
        if args.rules:
            doc["firing"] = firing
        print(json.dumps(doc))
        return 0
    for var, value, cmd in zip(fis.outputs, outputs, commands, strict=True):
        if var.switch_threshold_V is None:
            print(f"{var.name} = {value:.6g}")
        else:
            print(f"{var.name} = {cmd:.6g} (FIS output {value:.6g}, switches at {var.switch_threshold_V:g} V)")
    if args.rules:
        for r, w in enumerate(firing, 1):
            print(f"rule {r}: firing {w:.6g}")
    return 0


def _convert(args: argparse.Namespace) -> int:
    check_output_file(args.dst, "convert OUT")
    fis = fis_files.load(args.src)
    fis_files.save(fis, args.dst)
    if args.json:
        print(json.dumps({"wrote": str(args.dst), "type": fis.type, "inputs": fis.n_inputs,
                          "outputs": fis.n_outputs, "rules": fis.n_rules}))
    else:
        notice(args, f"wrote {args.dst} ({fis.type}, {fis.n_inputs} inputs, {fis.n_outputs} outputs, "
                     f"{fis.n_rules} rules)")
    return 0


def main(argv: list[str]) -> int:
    args = _parser().parse_args(argv)
    return _eval(args) if args.action == "eval" else _convert(args)
