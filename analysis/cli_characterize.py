"""``quakeloop characterize``: damper tests -> ANFIS damper FIS (JSON) -> Table 7 (E_t, E_x, E_v).

Without ``--data`` the thesis's tests (RD1/RD2 x 7 voltages) are run on the truth model of ``--damper``;
with ``--data`` a lab's measured test (CSV) is fitted on its first ``--fit-seconds`` and validated on the
rest. ``--json`` prints ``{"validation": {...}, "per_test": [...]}``; the table otherwise.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from analysis import characterize as ch
from analysis.damper_data import DamperTest, load_damper_csv, resample
from core.cli_common import Parser, add_output_options, check_output_dir, check_output_file, notice, show_progress
from core.errors import UsageError
from core.paths import config_path
from fis.anfis import AnfisModel, TrainingHistory

if TYPE_CHECKING:
    from sim_plant.mr_damper import BoucWenParams

DAMPER_DIR = config_path("dampers")


def build_parser() -> argparse.ArgumentParser:
    p = Parser(prog="quakeloop characterize", description=__doc__.splitlines()[0])
    p.add_argument("--damper", required=True,
                   help="A or B (truth model configs/dampers/damper_X.toml), a Bouc-Wen .toml path, or with --data "
                        "just the device's name")
    p.add_argument("--data", help="measured test CSV (time, displacement, voltage, force [, velocity])")
    p.add_argument("--units", help="units of the CSV columns, e.g. disp=cm,vel=cm/s,force=N,volt=V")
    p.add_argument("--columns", help="CSV column names, e.g. time=t,disp=D,volt=Y,force=F,vel=V")
    p.add_argument("--velocity", choices=("derive", "column"), default="derive",
                   help="derive velocity from displacement by eq. 9 (default) or take the CSV's column")
    p.add_argument("--decimate", type=int, default=1, help="average and keep every N-th sample of --data")
    p.add_argument("--fit-seconds", type=float, default=8.0, help="with --data: fit on t < this, validate after")
    p.add_argument("--structure", default="2-2-2", help="MFs on displacement-velocity-voltage (default 2-2-2)")
    p.add_argument("--epochs", type=int, default=100)
    p.add_argument("--step-size", type=float, default=0.3, help="ANFIS initial step size")
    p.add_argument("--duration", type=float, default=40.0, help="length of RD1/RD2 (s) for the truth-model tests")
    p.add_argument("--fs", type=float, default=200.0, help="data rate of the truth-model tests (Hz)")
    p.add_argument("--trim-mm", type=float, default=25.0, help="drop training samples with |x| above this")
    p.add_argument("--out", required=True, help="damper FIS JSON to write (e.g. configs/dampers/damper_A_fis.json)")
    p.add_argument("--plots", help="directory for PNG plots (surfaces, predicted vs measured, error curves)")
    p.add_argument("--json", action="store_true", help="print the validation result as JSON")
    p.add_argument("--no-progress", action="store_true", help="no tqdm progress bar")
    add_output_options(p)
    return p


def _truth_params(damper: str) -> BoucWenParams:
    from sim_plant.mr_damper import load_bouc_wen

    if damper.endswith(".toml"):
        return load_bouc_wen(damper)
    if damper.upper() in ("A", "B"):
        return load_bouc_wen(DAMPER_DIR / f"damper_{damper.upper()}.toml")
    raise UsageError(f"--damper {damper!r}: without --data use A, B or a Bouc-Wen .toml file")


def _tests(args: argparse.Namespace) -> tuple[list[DamperTest], list[DamperTest], dict]:
    """(training tests, validation tests, provenance) for the chosen source."""
    if args.data:
        test = load_damper_csv(args.data, args.columns, args.units, args.velocity)
        test = resample(test, args.decimate)
        T = float(test.t_s[-1])
        if not 0 < args.fit_seconds < T:
            raise UsageError(f"--fit-seconds {args.fit_seconds}: the record is {T:.3g} s long; "
                             f"pick 0 < value < {T:.3g}")
        fit = test.window(0.0, args.fit_seconds, f"{test.name} (0-{args.fit_seconds:g} s)")
        val = test.window(args.fit_seconds, np.inf, f"{test.name} ({args.fit_seconds:g}-{T:.3g} s)")
        return [fit], [val], {"source": "measured", "data": str(args.data), "fit_seconds": args.fit_seconds,
                              "velocity": args.velocity, "decimate": args.decimate, "rate_hz": 1.0 / test.dt_s}
    if args.duration <= 10 or args.fs < 50:
        raise UsageError("--duration must exceed 10 s and --fs be at least 50 Hz for the RD1/RD2 tests")
    params = _truth_params(args.damper)
    rd1 = dataclasses.replace(ch.RD1, duration_s=args.duration)
    rd2 = dataclasses.replace(ch.RD2, duration_s=args.duration)
    train = ch.run_test_suite(params, rd1, "RD1", fs_hz=args.fs)
    validation = ch.run_test_suite(params, rd2, "RD2", fs_hz=args.fs)
    return train, validation, {"source": "truth model", "damper_config": params.name, "rd1": dataclasses.asdict(rd1),
                        "rd2": dataclasses.asdict(rd2), "rate_hz": args.fs, "voltages_V": list(ch.VOLTAGES_V)}


def _progress(enabled: bool, epochs: int) -> tuple[Callable[[int, float, float | None], None] | None, Any]:
    if not enabled:
        return None, None
    from tqdm import tqdm

    bar = tqdm(total=epochs, desc="ANFIS epochs", unit="epoch", file=sys.stderr, leave=False)

    def hook(epoch: int, trn: float, chk: float | None) -> None:
        bar.update(1)
        bar.set_postfix(trn=f"{trn:.4g}", chk="-" if chk is None else f"{chk:.4g}")

    return hook, bar


def main(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    check_output_file(args.out, "--out")
    check_output_dir(args.plots, "--plots")
    options = ch.FitOptions(structure=ch.parse_structure(args.structure), epochs=args.epochs,
                            step_size=args.step_size, trim_mm=args.trim_mm)
    if args.epochs < 1 or not args.step_size > 0:
        raise UsageError("--epochs must be >= 1 and --step-size > 0")
    train_tests, val_tests, provenance = _tests(args)
    hook, bar = _progress(show_progress(args), args.epochs)
    try:
        fit = ch.fit_damper(train_tests, val_tests, options, progress=hook)
    finally:
        if bar is not None:
            bar.close()
    result = ch.validate(fit.model, val_tests)
    training = ch.validate(fit.model, train_tests)
    name = Path(args.damper).stem if args.damper.endswith(".toml") else args.damper
    ch.save_damper_fis(args.out, fit, name, provenance, result, training)
    if args.plots:
        for png in ch.write_plots(Path(args.plots), name, fit.model, fit.history, val_tests):
            notice(args, f"wrote {png}")
    if args.json:
        print(json.dumps({"validation": result["validation"], "per_test": result["per_test"],
                          "training": training["validation"], "structure": args.structure,
                          "best_epoch": fit.history.best_epoch, "out": args.out}, indent=2))
    else:
        print(format_table(name, args.structure, training, result, fit.model, fit.history))
    return 0


def format_table(name: str, structure: str, training: dict, validation: dict, model: AnfisModel,
                 history: TrainingHistory) -> str:
    """Table 7 for one damper: E_t, E_x, E_v per test and averaged, training and validation sets."""
    lines = [f"damper {name}: {structure} gbell ANFIS ({model.n_rules} rules + seat), best epoch "
             f"{history.best_epoch + 1} of {len(history.train_rmse)}",
             f"{'test':<28} {'E_t':>7} {'E_x':>7} {'E_v':>7}"]
    for label, block in (("training", training), ("validation", validation)):
        lines.append(f"-- {label}")
        for row in block["per_test"]:
            lines.append(f"{row['test']:<28} {row['E_t']:7.4f} {row['E_x']:7.4f} {row['E_v']:7.4f}")
        avg = block["validation"]
        lines.append(f"{'  avg':<28} {avg['E_t']:7.4f} {avg['E_x']:7.4f} {avg['E_v']:7.4f}")
    return "\n".join(lines)
