"""``quakeloop tune``: design a Mamdani FIS controller with NSGA-II CE on J1-J4 (thesis sections 4 and 6).

``--objective thesis`` (default) is the thesis's design on one record; ``--objective margin`` trains on
a set of seeded artificial quakes (``--training``, at ``--training-pga``), minimizes per J the mean of
J / min(J_off, J_on), widens the input universes to the training PGA and picks the member of the
final population that wins the most training cases by >= 1 % against both passive cases.
Populations are evaluated in this process (``--engine serial``, default: the member kernel runs the
members on every core with numba threads), on a pool of processes (``processes``: each worker with its
share of the cores) or on a Dask cluster (``--engine dask``: an embedded LocalCluster on 127.0.0.1, or
``--scheduler ADDRESS``); every engine gives the same objectives. ``--checkpoint FILE`` is rewritten after each
generation; ``--resume FILE`` continues such a run to the result it would have had uninterrupted.

Genes: 10 rules x (inputs + n_dampers outputs) Gaussian MFs x (center, sigma); by default the inputs are
the absolute floor accelerations on [-1, 1] m/s^2 (saturated), the outputs the damper commands on
[0, 1.2] V (the thesis's accelerometer-only Mamdani FLC). ``--inputs`` picks other inputs: ``accel:N``,
``drift:N`` and ``drift_vel:N`` (story N, estimated by the Kalman observer of control/observer.py from the
floor accelerations and damper forces), ``force:X`` (damper X's load cell); their universes are the
largest passive-on (1.2 V) response of the training motions (accelerations: +-2 x the PGA in m/s^2 per
100 gal for margin). ``--output sugeno`` makes each rule's output one constant (weighted average);
``--switch`` adds one gene per output, a threshold: the command is 1.2 V when the output reaches it, else 0 V.
Objectives J1..J4 (peak/RMS drift and acceleration, max over floors, over passive-off) on the training
record, the whole population simulated in lockstep. The compromise controller (``--compromise
minmax``: smallest worst J; ``sum``: smallest sum) of the final first front is re-simulated with the
deployed evaluator on the system's own step and written as a FIS JSON (``--out``).
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from analysis.design.controller_problem import OBJECTIVE_NAMES, ControllerDesignProblem
from analysis.design.engines import ENGINES, make_engine
from analysis.design.margin_problem import CaseRatioView, MarginDesignProblem, margin_wins, most_margin_wins
from analysis.design.member_kernel import parse_source
from analysis.design.nsga2 import CROSSOVERS, NSGA2CE, Population
from analysis.design.population_fis import OUTPUT_FORMS, ControllerLayout
from analysis.design.training_set import load_training_motion, training_records
from analysis.design.tuning import (
    ChromosomeController,
    DesignResult,
    deployed_controller,
    objective_table,
    passive_on_peaks,
    run_design,
    validate,
    validate_with_kernel,
    write_fis_json,
)
from core.cli_common import (
    Parser,
    add_output_options,
    check_output_dir,
    check_output_file,
    int_in,
    notice,
    seed_int,
    show_progress,
)
from core.errors import ConfigError, UsageError
from sim_plant.ground_motion import GroundMotion
from sim_plant.plant import System, load_system
from sim_plant.record_args import add_record_arguments, motion_from_args

CONTROLLERS_OUT_DIR = Path("configs/controllers")
#: options that do not change the design (may differ between a run and its resume)
NOT_IN_FINGERPRINT = {"out", "plots", "json", "no_validate", "checkpoint", "resume", "engine", "workers", "scheduler",
                      "no_progress", "quiet", "verbose"}


def default_out(system_name: str) -> Path:
    """configs/controllers/<config>_designed.fis.json: a MIMO design never overwrites the MISO one."""
    return CONTROLLERS_OUT_DIR / f"{system_name}_designed.fis.json"


#: bounds that keep a mistyped --pop / --gen from allocating a population larger than memory
MAX_POP, MAX_GEN = 10_000, 100_000


def parse_args(argv: list[str]) -> argparse.Namespace:
    p = Parser(prog="quakeloop tune", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", default="miso", help="system config: miso, mimo or a .toml path")
    add_record_arguments(p, default="artificial", what="training motion (the thesis trains at 100 gal)")
    p.add_argument("--pop", type=int_in(4, MAX_POP), default=20, help=f"population size N (even, 4..{MAX_POP})")
    p.add_argument("--gen", type=int_in(1, MAX_GEN), default=20, help=f"number of generations (1..{MAX_GEN})")
    p.add_argument("--seed", type=seed_int, default=None, help="GA seed (omit for a random run)")
    p.add_argument("--record-seed", type=seed_int, default=2006, help="seed of the artificial earthquake")
    p.add_argument("--duration-s", type=float, default=None,
                   help="train on the first DURATION seconds only (the validation uses the full record)")
    p.add_argument("--ga-dt-s", type=float, default=None,
                   help="GA simulation step (e.g. 0.002); the pick is validated on the system's own step")
    p.add_argument("--crossover", choices=CROSSOVERS, default="blend", help="crossover operator (default blend)")
    p.add_argument("--mutation-rate", type=float, default=0.3, help="fraction of children mutated (one gene each)")
    p.add_argument("--mutation-shape", type=float, default=1.0, help="shape b of the dynamic mutation")
    p.add_argument("--compromise", choices=("minmax", "sum"), default="minmax",
                   help="how the controller is picked from the final first front")
    p.add_argument("--objective", choices=("thesis", "margin"), default="thesis",
                   help="thesis: J1-J4 on --record; margin: J / best passive over the training set")
    p.add_argument("--training", default=",".join(training_records()),
                   help="margin: comma-separated training records (artificial-SEED or built-in names)")
    p.add_argument("--training-pga", default="100,200", help="margin: comma-separated training PGAs (gal)")
    p.add_argument("--inputs", default=None, metavar="SRC,SRC,..",
                   help="FIS inputs, e.g. drift_vel:1,force:A,accel:1 (accel:N, drift:N, drift_vel:N, force:X; "
                        "default: accel:1..n_floors)")
    p.add_argument("--output", choices=OUTPUT_FORMS, default="mamdani",
                   help="output form: mamdani (centroid, the thesis's) or sugeno (zero order, one constant per rule)")
    p.add_argument("--switch", action="store_true",
                   help="on/off commands: 1.2 V when the FIS output reaches a designed threshold, else 0 V")
    p.add_argument("--input-range-mps2", type=float, default=None,
                   help="input universe +-R (default: 1 for thesis, 2 x the largest training PGA for margin)")
    p.add_argument("--engine", choices=ENGINES, default="serial",
                   help="where populations are evaluated (serial: here, on every core through numba threads)")
    p.add_argument("--workers", type=int, default=None, help="processes / LocalCluster workers (default: all cores)")
    p.add_argument("--scheduler", default=None, help="Dask scheduler address (tcp://HOST:PORT); implies --engine dask")
    p.add_argument("--checkpoint", type=Path, default=None, help="rewrite this checkpoint after every generation")
    p.add_argument("--resume", type=Path, default=None, help="continue the run checkpointed in this file")
    p.add_argument("--out", type=Path, default=None,
                   help="FIS JSON to write (default: configs/controllers/<config>_designed.fis.json)")
    p.add_argument("--plots", type=Path, metavar="DIR", help="write Pareto-front PNGs into DIR")
    p.add_argument("--no-validate", action="store_true", help="skip the re-simulation of the pick")
    p.add_argument("--json", action="store_true", help="print a JSON summary instead of text")
    add_output_options(p)
    args = p.parse_args(argv)
    check_output_file(args.out, "--out")
    check_output_dir(args.plots, "--plots")
    return args


def training_setup(args: argparse.Namespace) -> tuple[System, System, GroundMotion, GroundMotion]:
    """(system, GA system, full motion at the system's step, training motion at the GA step)."""
    system = load_system(args.config)
    if args.pop < 4 or args.pop % 2:
        raise UsageError(f"--pop {args.pop}: use an even population of at least 4")
    if args.gen < 1:
        raise UsageError(f"--gen {args.gen}: need at least one generation")
    full = motion_from_args(args, system.dt_s, seed=args.record_seed)
    train = full
    if args.duration_s is not None:
        if args.duration_s <= 0:
            raise UsageError(f"--duration-s {args.duration_s} must be positive")
        n = min(len(full.accel_mps2), int(round(args.duration_s / full.dt_s)) + 1)
        train = GroundMotion(full.name, full.dt_s, full.accel_mps2[:n].copy(), full.source)
    ga_system = system
    if args.ga_dt_s is not None:
        if not 0 < args.ga_dt_s <= 0.01:
            raise UsageError(f"--ga-dt-s {args.ga_dt_s} must be in (0, 0.01] s")
        ga_system = system.replace(dt_s=args.ga_dt_s)
        train = train.resampled(args.ga_dt_s)  # the same earthquake, sampled coarser
    return system, ga_system, full, train


def _progress_bar(n_gen: int, enabled: bool) -> tuple[Callable[[NSGA2CE], None] | None, Any]:  # tqdm: no hints
    if not enabled:
        return None, None
    from tqdm import tqdm

    bar = tqdm(total=n_gen + 1, desc="tune", unit="gen", file=sys.stderr)

    def step(algo: NSGA2CE) -> None:
        front = algo.pop.F[algo.pop.rank == 0] if algo.pop is not None else np.zeros((1, 4))
        bar.set_postfix(front=len(front), best_maxJ=f"{front.max(axis=1).min():.3f}")
        bar.update(1)

    return step, bar


def _plots(args: argparse.Namespace, result: DesignResult, title: str) -> list[str]:
    from analysis.design.plots import pareto_pairs

    path = pareto_pairs(result.population.F, result.population.rank, OBJECTIVE_NAMES,
                        args.plots / "pareto_J.png", title, result.chosen, result.history[:-1])
    return [str(path)]


def _truncated(motion: GroundMotion, duration_s: float | None) -> GroundMotion:
    if duration_s is None:
        return motion
    n = min(len(motion.accel_mps2), int(round(duration_s / motion.dt_s)) + 1)
    return GroundMotion(motion.name, motion.dt_s, motion.accel_mps2[:n].copy(), motion.source)


def _pgas(text: str) -> list[float]:
    try:
        values = [float(t) for t in text.split(",") if t.strip()]
    except ValueError:
        raise UsageError(f"--training-pga {text!r}: give numbers in gal, e.g. 100,200") from None
    if not values or any(not 0 < v < 2000 for v in values):
        raise UsageError(f"--training-pga {text!r}: each PGA must be in (0, 2000) gal")
    return values


def margin_setup(args: argparse.Namespace, system: System, ga_system: System) -> MarginDesignProblem:
    """The training set at the GA step (each motion cut to --duration-s) and the widened layout."""
    records = [r.strip() for r in args.training.split(",") if r.strip()]
    if not records:
        raise UsageError("--training is empty; give training records, e.g. artificial-2006,artificial-2007")
    pgas = _pgas(args.training_pga)
    motions = [_truncated(load_training_motion(r, system.dt_s, g), args.duration_s).resampled(ga_system.dt_s)
               for r in records for g in pgas]
    return MarginDesignProblem(ga_system, motions, _layout(args, system, max(pgas), motions))


def parse_inputs(text: str | None, system: System) -> tuple[str, ...]:
    """--inputs as a tuple of sources (checked against the system); () = the thesis's accelerations."""
    if text is None:
        return ()
    sources = tuple(t.strip() for t in text.split(",") if t.strip())
    if not sources:
        raise UsageError("--inputs is empty; give sources, e.g. drift_vel:1,force:A,accel:1")
    try:
        for s in sources:
            parse_source(s, system, "--inputs:")
    except ConfigError as exc:
        raise UsageError(str(exc)) from None
    if len(set(sources)) != len(sources):
        raise UsageError(f"--inputs {text!r}: a source is listed twice")
    return sources


def _layout(args: argparse.Namespace, system: System, pga_gal: float, motions: list[GroundMotion]) -> ControllerLayout:
    r = args.input_range_mps2 if args.input_range_mps2 is not None else (
        2.0 * pga_gal / 100.0 if args.objective == "margin" else 1.0)
    if not 0 < r < 100:
        raise UsageError(f"--input-range-mps2 {r}: the universe half-width must be in (0, 100) m/s^2")
    sources = parse_inputs(args.inputs, system)
    n_in = len(sources) or system.n_floors
    ranges: tuple[tuple[float, float], ...] = ()
    if sources:
        peaks = passive_on_peaks(system, motions)
        ranges = tuple((-r, r) if s.startswith("accel:") else (-peaks[s], peaks[s]) for s in sources)
    return ControllerLayout(n_inputs=n_in, n_outputs=system.n_dampers, input_range=(-r, r), sources=sources,
                            input_ranges=ranges, output_form=args.output, switch=args.switch)


def fingerprint(args: argparse.Namespace) -> dict:
    """The options that define a design run (a checkpoint of other options is refused on resume)."""
    return {k: (str(v) if isinstance(v, Path) else v) for k, v in sorted(vars(args).items())
            if k not in NOT_IN_FINGERPRINT}


def main(argv: list[str]) -> int:
    args = parse_args(argv)
    system, ga_system, full, train = training_setup(args)
    if args.resume is not None and not args.resume.is_file():
        raise UsageError(f"--resume {args.resume}: no such checkpoint file")
    problem = (margin_setup(args, system, ga_system) if args.objective == "margin"
               else ControllerDesignProblem(ga_system, train, _layout(args, system, args.pga_gal, [train])))
    engine = make_engine(args.engine, args.workers, args.scheduler)
    step, bar = _progress_bar(args.gen, show_progress(args))
    training_ratios: np.ndarray | None = None
    try:
        pick = None
        if isinstance(problem, MarginDesignProblem):
            view = CaseRatioView(problem)

            def pick(pop: Population) -> int:
                nonlocal training_ratios
                training_ratios = engine.evaluate(view, pop.X)
                return most_margin_wins(training_ratios)

        result = run_design(problem, args.pop, args.gen, args.seed, args.compromise, step, engine=engine,
                            checkpoint_path=args.checkpoint, resume_path=args.resume, fingerprint=fingerprint(args),
                            pick=pick, crossover=args.crossover, mutation_rate=args.mutation_rate,
                            mutation_shape_b=args.mutation_shape)
    finally:
        engine.close()
        if bar is not None:
            bar.close()
    out = args.out or default_out(system.name)
    pick_text = "most training cases won by >= 1 %" if args.objective == "margin" else args.compromise
    what = (f"training set {args.training} at {args.training_pga} gal, objective J / best passive"
            if args.objective == "margin" else f"record {args.record} at {args.pga_gal:g} gal")
    description = (f"NSGA-II CE design: config {system.name}, {what}, "
                   f"pop {args.pop}, gen {args.gen}, seed {args.seed}, pick {pick_text}; "
                   f"GA objectives = {np.round(result.chosen_F, 4).tolist()}")
    out = write_fis_json(problem.layout, result.chosen_x, out, description, system.damper_names)
    summary: dict = {
        "config": system.name, "objective": args.objective, "record": args.record, "pga_gal": args.pga_gal,
        "pop": args.pop, "gen": args.gen, "seed": args.seed, "ga_dt_s": ga_system.dt_s,
        "engine": engine.name, "workers": engine.n_workers, "training_duration_s": train.duration_s,
        "seconds_total": result.seconds_total,
        "seconds_per_generation": float(np.mean(result.seconds_per_generation)),
        "pareto_size": int((result.population.rank == 0).sum()),
        "pareto_J": result.population.F[result.population.rank == 0].tolist(),
        "chosen": {"index": result.chosen, "compromise": result.compromise,
                   "J_ga": objective_table(result.chosen_F)},
        "out": str(out),
    }
    if training_ratios is not None:
        wins = margin_wins(training_ratios)
        summary["chosen"]["training_cases_won_1pct"] = int(wins[result.chosen])
        summary["chosen"]["training_cases"] = int(training_ratios.shape[1])
    if not args.no_validate:
        summary["validation"] = _validation(args, system, problem.layout, result.chosen_x, problem.n_grid, out, full)
    if args.plots is not None:
        summary["plots"] = _plots(args, result, f"quakeloop tune: {system.name}, {args.record} {args.pga_gal:g} gal")
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        print(_text(summary))
        for path in [summary["out"], *summary.get("plots", [])]:
            notice(args, f"wrote {path}")
    return 0


def _validation(args: argparse.Namespace, system: System, layout: ControllerLayout, x: np.ndarray, n_grid: int,
                out: Path, full: GroundMotion) -> dict:
    """The pick re-simulated on the system's own step: the deployed FIS evaluator when the FIS engine runs
    this form, else the GA's own evaluator (ChromosomeController, or the member kernel for the new forms)."""
    head = {"record": args.record, "dt_s": system.dt_s, "duration_s": full.duration_s}
    controller = deployed_controller(out, system)
    if controller is None and layout.is_accel_mamdani:
        controller = ChromosomeController(layout, x, n_grid)
    if controller is None:
        return {**head, "evaluator": "member_kernel", **validate_with_kernel(system, layout, x, n_grid, full)}
    return {**head, "evaluator": type(controller).__name__, **validate(system, controller, full)}


def _text(s: dict) -> str:
    lines = [f"tune {s['config']}: {s['record']} at {s['pga_gal']:g} gal, pop {s['pop']} x gen {s['gen']}, "
             f"{s['seconds_total']:.1f} s ({s['seconds_per_generation']:.2f} s per generation)",
             f"first front: {s['pareto_size']} controllers; chosen ({s['chosen']['compromise']}): "
             + ", ".join(f"{k} {v:.3f}" for k, v in s["chosen"]["J_ga"].items())]
    if "validation" in s:
        v = s["validation"]
        for name in ("controller", "passive_on"):
            lines.append(f"validated {name:<10} ({v['evaluator']}, dt {v['dt_s'] * 1e3:g} ms, {v['duration_s']:g} s): "
                         + ", ".join(f"{k} {x:.3f}" for k, x in v[name].items()))
    return "\n".join(lines)
