"""``quakeloop fis``: evaluate a FIS file on one input vector, or convert between .fis and .json.

    quakeloop fis eval FILE --inputs -0.3,0.2,0.5 [--json] [--rules]
    quakeloop fis convert IN OUT [--json]   (format from each extension: .fis or .json)
"""

from __future__ import annotations

import argparse
import json
import math

import fis as fis_files
from core.cli_common import Parser, add_output_options, check_output_file, notice
from core.errors import UsageError
from fis.compiled import CompiledFIS


def _parser() -> argparse.ArgumentParser:
    parser = Parser(prog="quakeloop fis", description="evaluate or convert a FIS file (.json / MATLAB .fis)")
    sub = parser.add_subparsers(dest="action", required=True, parser_class=Parser)
    ev = sub.add_parser("eval", help="evaluate the FIS on one input vector")
    ev.add_argument("file", help="FIS file (.json or .fis)")
    ev.add_argument("--inputs", required=True, help="comma-separated input values, e.g. -0.3,0.2,0.5")
    ev.add_argument("--json", action="store_true", help='print {"outputs": [...]} as JSON')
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
        raise UsageError(f"--inputs has {len(values)} values but the FIS has {n_inputs} inputs")
    if not all(math.isfinite(v) for v in values):
        raise UsageError(f"--inputs {text!r}: values must be finite")
    return values


def _eval(args: argparse.Namespace) -> int:
    fis = fis_files.load(args.file)
    values = _parse_inputs(args.inputs, fis.n_inputs)
    compiled = CompiledFIS(fis)
    outputs = [float(v) for v in compiled.evaluate(values)]
    firing = [float(v) for v in compiled.firing]
    if args.json:
        doc: dict[str, list[float]] = {"outputs": outputs}
        if args.rules:
            doc["firing"] = firing
        print(json.dumps(doc))
        return 0
    for var, value in zip(fis.outputs, outputs, strict=True):
        print(f"{var.name} = {value:.6g}")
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
