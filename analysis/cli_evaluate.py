"""``quakeloop evaluate``: the thesis's Table 8/10 for any controller.

Every record of the evaluation set at every PGA (default: El Centro, Kobe, TCU076, TCU082 at 100
and 200 gal; 32 cases, a case being one J of one excitation) is simulated with the controller,
passive-on (1.2 V) and passive-off (0 V). J's are relative to passive-off (so passive-off is 1). The
shares count the cases the controller beats passive-off, passive-on and both, strictly and by a 1 %
margin (J < 0.99 min(1, J_on)): a near-passive controller "wins" many cases by a hair, the margin
does not reward that.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from analysis.cli_sim import build_controller
from analysis.design.training_set import load_training_motion
from analysis.evaluation import EVALUATION_PGAS_GAL, EVALUATION_RECORDS, EvaluationTable, evaluate_controller
from control.registry import LAWS
from core.cli_common import Parser, add_output_options, check_output_dir, json_finite, notice, show_progress
from core.errors import UsageError
from sim_plant.plant import load_system


def parse_args(argv: list[str]) -> argparse.Namespace:
    p = Parser(prog="quakeloop evaluate", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", default="miso", help="system config: miso, mimo or a .toml path")
    p.add_argument("--controller", required=True,
                   help=f"a FIS file, {', '.join(LAWS)}, a law's .toml, passive-on/off or a voltage")
    p.add_argument("--records", nargs="+", default=list(EVALUATION_RECORDS), metavar="NAME|FILE",
                   help="records, space- or comma-separated (default: the thesis's evaluation set): built-in names, "
                        "record files (.AT2, time/accel text or CSV, a measured-data CSV), or artificial-SEED, "
                        "the artificial quake with that seed (the design's training set)")
    p.add_argument("--pga-gal", nargs="+", default=[f"{g:g}" for g in EVALUATION_PGAS_GAL], metavar="GAL",
                   help="peak ground accelerations (gal), space- or comma-separated")
    p.add_argument("--json", action="store_true", help="print the table as one JSON object")
    p.add_argument("--plot", type=Path, metavar="DIR", help="write a heat map and J bar charts as PNG")
    add_output_options(p)
    args = p.parse_args(argv)
    check_output_dir(args.plot, "--plot")
    return args


def _list(values: list[str] | str, what: str) -> list[str]:
    text = ",".join([values] if isinstance(values, str) else values)
    items = [t.strip() for t in text.split(",") if t.strip()]
    if not items:
        raise UsageError(f"--{what} is empty; give one or more values")
    return items


def _pgas(text: list[str] | str) -> tuple[float, ...]:
    try:
        values = tuple(float(t) for t in _list(text, "pga-gal"))
    except ValueError:
        raise UsageError(f"--pga-gal {' '.join(text) if isinstance(text, list) else text!r}: give numbers in gal, "
                         "e.g. 100 200") from None
    if any(not 0 < v < 2000 for v in values):
        raise UsageError(f"--pga-gal {values}: each PGA must be in (0, 2000) gal")
    return values


def format_table(table: EvaluationTable) -> str:
    lines = [f"{table.controller} on {table.system} (J relative to passive-off; * beats both, ** by >= 1 %)",
             f"{'record':<12} {'PGA':>5}  {'J':<3} {'ctrl':>7} {'p-on':>7} {'p-off':>6}"]
    for c in table.cases:
        mark = "**" if c.beats_both(0.01) else ("*" if c.beats_both() else "")
        lines.append(f"{c.record:<12} {c.pga_gal:5g}  {c.J:<3} {c.controller:7.3f} {c.passive_on:7.3f} "
                     f"{c.passive_off:6.3f} {mark}")
    s = table.shares()
    n = len(table.cases)
    lines.append(f"beats passive-off {s['beats_passive_off_share']:.0%}, passive-on {s['beats_passive_on_share']:.0%}, "
                 f"both {s['beats_both_passive_share']:.0%} ({round(s['beats_both_passive_share'] * n)}/{n}); "
                 f"by >= 1 %: off {s['beats_passive_off_share_1pct']:.0%}, on {s['beats_passive_on_share_1pct']:.0%}, "
                 f"both {s['beats_both_passive_share_1pct']:.0%} ({round(s['beats_both_passive_share_1pct'] * n)}/{n})")
    return "\n".join(lines)


def main(argv: list[str]) -> int:
    args = parse_args(argv)
    system = load_system(args.config)
    records, pgas = tuple(_list(args.records, "records")), _pgas(args.pga_gal)
    controller = build_controller(args.controller, system)
    progress = (lambda what: print(f"evaluate: {what}", file=sys.stderr)) if show_progress(args) else None
    table = evaluate_controller(system, controller, records, pgas, motions=load_training_motion, progress=progress)
    if args.json:
        print(json.dumps(json_finite(table.as_dict())))
    else:
        print(format_table(table))
    if args.plot is not None:
        from analysis.evaluation_plots import bars, heat_map

        for path in (heat_map(table, args.plot / "evaluation_heatmap.png"),
                     bars(table, args.plot / "evaluation_J.png")):
            notice(args, f"wrote {path}")
    return 0
