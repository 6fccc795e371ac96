"""``quakeloop identify DATA.csv``: GA system identification of the bare frame (thesis section 5, App. C).

Unknowns k1, k2, k3 (searched +-50 % around the closed-form 2,000 kN/m) and zeta (0.01-0.1); masses
from the config's structure. Training data: the uncontrolled response (no dampers) to a recorded
ground motion (the thesis: El Centro at 100 gal) in the measured-data CSV layout. Objectives: max
over floors of RMS error / RMS measured for displacement, velocity and acceleration; the compromise
(smallest sum of the three, or smallest worst) of the final first front is reported.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from analysis.design.nsga2 import NSGA2CE, compromise_index
from analysis.design.sysid_problem import OBJECTIVE_NAMES, SysidData, SysidProblem, structure_toml
from analysis.measured_data import load_measured_csv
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
from core.errors import UsageError
from sim_plant.plant import load_system

#: bounds that keep a mistyped --pop / --gen from allocating a population larger than memory
MAX_POP, MAX_GEN = 10_000, 100_000


def parse_args(argv: list[str]) -> argparse.Namespace:
    p = Parser(prog="quakeloop identify", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("data", type=Path, help="measured-data CSV of the uncontrolled (bare-frame) test")
    p.add_argument("--config", default="miso", help="system config whose structure gives the masses")
    p.add_argument("--pop", type=int_in(4, MAX_POP), default=40, help=f"population size (even, 4..{MAX_POP})")
    p.add_argument("--gen", type=int_in(1, MAX_GEN), default=50, help=f"number of generations (1..{MAX_GEN})")
    p.add_argument("--seed", type=seed_int, default=None, help="GA seed")
    p.add_argument("--compromise", choices=("sum", "minmax"), default="sum",
                   help="pick from the first front: smallest sum (default) or smallest worst error")
    p.add_argument("--velocity-cutoff-hz", type=float, default=20.0,
                   help="zero-phase low-pass on the differentiated displacement (0 = none)")
    p.add_argument("--out", type=Path, help="write the identified structure as a structure TOML")
    p.add_argument("--plots", type=Path, metavar="DIR", help="write the Pareto-front PNG into DIR")
    p.add_argument("--json", action="store_true", help="print the result as one JSON object")
    add_output_options(p)
    args = p.parse_args(argv)
    check_output_file(args.out, "--out")
    check_output_dir(args.plots, "--plots")
    return args


def main(argv: list[str]) -> int:
    args = parse_args(argv)
    if args.pop < 4 or args.pop % 2:
        raise UsageError(f"--pop {args.pop}: use an even population of at least 4")
    if args.gen < 1:
        raise UsageError(f"--gen {args.gen}: need at least one generation")
    system = load_system(args.config)
    data = SysidData.from_measured(load_measured_csv(args.data, system.n_floors), args.velocity_cutoff_hz)
    problem = SysidProblem(system.structure, data, system.ground_hold)
    algo = NSGA2CE(problem, pop_size=args.pop, n_gen=args.gen, seed=args.seed)
    bar = None
    if show_progress(args):
        from tqdm import tqdm

        bar = tqdm(total=args.gen + 1, desc="identify", unit="gen", file=sys.stderr)
    pop = algo.run((lambda _a: bar.update(1)) if bar is not None else None)
    if bar is not None:
        bar.close()
    front = np.flatnonzero(pop.rank == 0)
    best = int(front[compromise_index(pop.F[front], args.compromise)])
    x, F = pop.X[best], pop.F[best]
    n = system.n_floors
    result = {"story_stiffness_N_per_m": [float(k) for k in x[:n]], "damping_ratio": float(x[n]),
              "objectives": [float(f) for f in F], "objective_names": list(OBJECTIVE_NAMES),
              "pareto_size": int(front.size), "pop": args.pop, "gen": args.gen, "seed": args.seed,
              "data": str(args.data), "dt_s": data.dt_s}
    identified = problem.structure_of(x).with_changes(name=f"identified from {args.data.name}")
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        note = (f"quakeloop identify {args.data} (pop {args.pop}, gen {args.gen}, seed {args.seed}); "
                f"objectives {F.round(5).tolist()}")
        args.out.write_text(structure_toml(identified, note))
        result["out"] = str(args.out)
    if args.plots is not None:
        from analysis.design.plots import pareto_pairs

        result["plots"] = [str(pareto_pairs(pop.F, pop.rank, OBJECTIVE_NAMES, args.plots / "pareto_sysid.png",
                                            "quakeloop identify", best))]
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    w, _ = identified.undamped_modes()
    print(f"identified from {args.data} ({data.disp_m.shape[0]} samples at {data.dt_s * 1e3:g} ms), "
          f"pop {args.pop} x gen {args.gen}")
    print("story stiffness (kN/m): " + " / ".join(f"{k / 1e3:.1f}" for k in x[:n])
          + f"; zeta {x[n]:.4f}; modes (Hz): " + " / ".join(f"{f:.2f}" for f in w / (2 * np.pi)))
    errors = ", ".join(f"{name} {f:.4f}" for name, f in zip(OBJECTIVE_NAMES, F, strict=True))
    print(f"RMS error / RMS measured: {errors}")
    for key in ("out", "plots"):
        if key in result:
            notice(args, f"wrote {result[key]}")
    return 0
