"""Our MATLAB .fis files against an independent implementation: GNU Octave's fuzzy-logic-toolkit.

The toolkit (Debian ``octave-fuzzy-logic-toolkit`` 0.4.6, installed by scripts/install_system.sh) implements
MATLAB's ``readfis`` / ``writefis`` / ``evalfis`` and the classic text format. Two directions:

* ours -> Octave: files written by ``fis.save`` / ``fis.matlab_fis.save_fis`` (the shipped controllers, the
  damper ANFIS models, random FISs of every MF type and operator) must be accepted by ``readfis``, and
  ``evalfis`` on a batch of inputs must match ``CompiledFIS``;
* Octave -> ours: FISs built with newfis/addvar/addmf/addrule (and one of ours modified with setfis) and
  saved by ``writefis`` must be read by ``fis.load`` and evaluate the same.

Each test runs one ``octave-cli`` process for all its files (it writes a .m script and CSVs into tmp_path).

Discretization: ``evalfis(x, fis, n)`` samples each Mamdani output on ``linspace(lo, hi, n)`` (n = 101 by
default) and integrates with ``trapz``; we pass the same n as our ``CompiledFIS(n_grid=n)``, so both
evaluate the same sampled curves and what remains is rounding (our centroid keeps the output MF samples in
float32: ~1e-7 relative). Sugeno outputs have no grid. Tolerances, and in brackets the maxima measured over
all cases of the three tests (Octave 7.3.0, toolkit 0.4.6):

* centroid: 1e-6 x output range [1.3e-8 x range; 1.6e-8 V on the controllers];
* mom / som / lom: 1e-9 absolute [1.8e-15; in 2 rows a rounding-broken tie, resolved as ``compare`` says];
* bisector: the toolkit's ``defuzz`` returns the *index* of its grid point, not x (a bug: MATLAB returns x);
  we map the index to x and allow 1 grid step [0.505 step: it picks about the nearest grid point, we
  interpolate between grid points];
* Sugeno wtaver / wtsum: 1e-9 relative (to max(1, |output|)) [7.4e-15; 1.1e-11 N on the damper models].

Known differences of the toolkit from MATLAB, worked around here (none is in our files):

* it has no ``probor`` function (its name is ``algebraic_sum``), so an OR rule of a MATLAB file with
  ``OrMethod='probor'`` fails; a two-line ``probor.m`` forwarding to the toolkit's ``algebraic_sum`` is put
  on Octave's path;
* its ``trapmf`` refuses vertical sides (a == b or c == d), which MATLAB allows; for the shipped
  controllers (the switching ones' crisp sign MFs) a ``trapmf.m`` with MATLAB's formula is put on the path;
* its ``gbellmf`` refuses a non-integer b (MATLAB allows any b); random FISs use integer b, and only for the
  damper models (trained b = 1.56..10.8) a ``gbellmf.m`` with the toolkit's own formula minus that check is
  put on the path;
* ``som`` / ``lom`` take the signed smallest / largest maximizer, MATLAB (and we) the smallest / largest
  absolute value: the same on a non-negative output range, which the som/lom cases use;
* when no rule fires it returns NaN (centroid 0/0) or errors (Sugeno), MATLAB (and we) the middle of the
  output range: such rows are checked to fire no rule in our engine and to give the midpoint;
* it cannot evaluate a rule whose antecedent is all 0 (``min([])``) nor inputs outside the ranges, and its
  readfis splits MF lines at spaces and quotes, so the random FISs avoid those (our unit tests cover them).
"""

from __future__ import annotations

import copy
import shutil
import subprocess
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

import fis as fis_files
from fis.compiled import DEFAULT_GRID_POINTS, CompiledFIS
from fis.matlab_fis import dumps_fis, save_fis
from fis.model import FIS, MF, Rule, Variable
from fis.switch import apply_switches, switch_table

ROOT = Path(__file__).resolve().parents[2]
CONTROLLERS = ROOT / "configs" / "controllers"
DAMPERS = ROOT / "configs" / "dampers"
pytestmark = [pytest.mark.timeout(600), pytest.mark.slow]

OCTAVE = shutil.which("octave-cli")
INSTALL_HINT = "run scripts/install_system.sh as root (apt-get install octave octave-fuzzy-logic-toolkit)"

PROBOR_M = """function y = probor (varargin)
  % MATLAB's name for the probabilistic OR; the fuzzy-logic-toolkit calls it algebraic_sum
  y = algebraic_sum (varargin{:});
end
"""
GBELLMF_M = """function y = gbellmf (x, params)
  % the toolkit's gbellmf formula without its check that b is an integer (MATLAB allows any b)
  y = 1 ./ (1 + abs ((x - params(3)) ./ params(1)) .^ (2 * params(2)));
end
"""
TRAPMF_M = """function y = trapmf (x, params)
  % MATLAB's trapmf, vertical sides (a == b or c == d) included; the toolkit's refuses them
  a = params(1); b = params(2); c = params(3); d = params(4);
  y1 = ones (size (x)); y1(x < a) = 0;
  if (a != b)
    k = (a <= x) & (x < b); y1(k) = (x(k) - a) / (b - a);
  end
  y2 = ones (size (x)); y2(x > d) = 0;
  if (c != d)
    k = (c < x) & (x <= d); y2(k) = (d - x(k)) / (d - c);
  end
  y = min (y1, y2);
end
"""

#: tolerances, see the module docstring
CENTROID_TOL_OF_RANGE = 1e-6
MAX_METHOD_TOL = 1e-9
BISECTOR_STEPS = 1
SUGENO_REL_TOL = 1e-9


@dataclass
class Case:
    """One FIS file for Octave: evaluated on ``X`` (None: the script's prelude writes it) at ``n_points``."""

    id: str
    path: Path
    X: np.ndarray | None
    n_points: int = DEFAULT_GRID_POINTS
    want_aggregate: bool = False  # also return Octave's aggregated output MFs (for the max-based defuzzifiers)


@dataclass
class Result:
    Y: np.ndarray  # (N, n_out), NaN where evalfis failed or gave NaN
    errors: int
    first_error: str
    aggregate: np.ndarray | None = None  # (N, n_out, n_points) when asked for


# ------------------------------------------------------------------------------------------------ Octave

@pytest.fixture(scope="module")
def octave() -> str:
    """octave-cli with the toolkit loadable: skip without Octave, fail if the toolkit does not load."""
    if OCTAVE is None:
        pytest.skip(f"octave-cli not found; {INSTALL_HINT}")
    proc = subprocess.run([OCTAVE, "--no-gui", "--norc", "--quiet", "--eval", "pkg load fuzzy-logic-toolkit"],
                          capture_output=True, text=True, timeout=120)
    if proc.returncode != 0:
        pytest.fail(f"octave-cli is installed but `pkg load fuzzy-logic-toolkit` failed ({INSTALL_HINT}):\n"
                    f"{proc.stderr.strip()}", pytrace=False)
    return OCTAVE


def _m_string(text: str | Path) -> str:
    return "'" + str(text).replace("'", "''") + "'"


def _run_octave(octave: str, workdir: Path, body: str, shims: dict[str, str]) -> str:
    """Run ``body`` after loading the toolkit and putting ``shims`` (name -> .m text) first on the path."""
    shim_dir = workdir / "shims"
    shim_dir.mkdir(exist_ok=True)
    for name, text in shims.items():
        (shim_dir / f"{name}.m").write_text(text, encoding="utf-8")
    script = workdir / "run_cases.m"
    script.write_text(f"pkg load fuzzy-logic-toolkit\naddpath({_m_string(shim_dir)});\n{body}\n", encoding="utf-8")
    proc = subprocess.run([octave, "--no-gui", "--norc", "--quiet", str(script)], capture_output=True, text=True,
                          cwd=workdir, timeout=540)
    assert proc.returncode == 0, f"octave-cli failed (rc {proc.returncode}):\n{proc.stdout}\n{proc.stderr}"
    return proc.stdout


EVAL_CASES_M = """
for k = 1:numel(cases)
  c = cases{k};
  try
    f = readfis(c{2});
  catch err
    printf("CASE\\t%s\\tREADFAIL\\t0\\t%s\\n", c{1}, strrep(err.message, "\\n", " "));
    continue
  end
  X = dlmread(c{3}, ",");
  Y = nan(rows(X), numel(f.output));
  A = nan(rows(X), c{5} * numel(f.output));
  nerr = 0;
  first = "";
  for i = 1:rows(X)
    try
      [Y(i, :), ~, ~, agg] = evalfis(X(i, :), f, c{5});
      if (c{6})
        A(i, :) = agg(:)';
      end
    catch err
      nerr++;
      if (nerr == 1)
        first = strrep(err.message, "\\n", " ");
      end
    end
  end
  dlmwrite(c{4}, Y, "precision", "%.17g");
  if (c{6})
    dlmwrite([c{4} ".agg"], A, "precision", "%.17g");
  end
  printf("CASE\\t%s\\tOK\\t%d\\t%s\\n", c{1}, nerr, first);
end
"""


def octave_evaluate(octave: str, workdir: Path, cases: Sequence[Case], shims: dict[str, str],
                    prelude: str = "") -> dict[str, Result]:
    """readfis + evalfis (row by row) of every case in one octave-cli run (after ``prelude``).

    Inputs are x{n}.csv, outputs y{n}.csv in ``workdir`` (n = position in ``cases``); fails on any readfis
    rejection.
    """
    lines = []
    for n, case in enumerate(cases):
        x_csv, y_csv = workdir / f"x{n}.csv", workdir / f"y{n}.csv"
        if case.X is not None:
            np.savetxt(x_csv, case.X, delimiter=",", fmt="%.17g")
        lines.append("{" + ", ".join([_m_string(case.id), _m_string(case.path), _m_string(x_csv), _m_string(y_csv),
                                      str(case.n_points), "true" if case.want_aggregate else "false"]) + "}")
    body = prelude + "\ncases = {" + ", ...\n  ".join(lines) + "};\n" + EVAL_CASES_M
    out = _run_octave(octave, workdir, body, shims)
    status = {}
    for line in out.splitlines():
        if line.startswith("CASE\t"):
            _, cid, state, nerr, msg = (line.split("\t") + [""])[:5]
            status[cid] = (state, int(nerr), msg)
    rejected = {cid: msg for cid, (state, _, msg) in status.items() if state != "OK"}
    assert not rejected, f"Octave's readfis rejected: {rejected}"
    assert set(status) == {c.id for c in cases}, f"Octave did not report every case:\n{out}"
    results = {}
    for n, case in enumerate(cases):
        if case.X is None:
            case.X = np.loadtxt(workdir / f"x{n}.csv", delimiter=",", ndmin=2)
        Y = np.loadtxt(workdir / f"y{n}.csv", delimiter=",", ndmin=2).reshape(case.X.shape[0], -1)
        agg = None
        if case.want_aggregate:
            agg = np.loadtxt(workdir / f"y{n}.csv.agg", delimiter=",", ndmin=2)
            agg = agg.reshape(case.X.shape[0], Y.shape[1], case.n_points)
        results[case.id] = Result(Y, status[case.id][1], status[case.id][2], agg)
    return results


# ------------------------------------------------------------------------------------------------ comparison

@dataclass
class Diff:
    """Largest |ours - Octave| of one case, absolute and in the units of its tolerance; rows set aside."""

    abs: float = 0.0
    scaled: float = 0.0
    rows: int = 0
    no_fire_rows: int = 0
    tie_rows: int = 0


#: relative width of a tie in the aggregate for mom/som/lom, as in fis.compiled's _defuzz
TIE_RELATIVE = 1e-12


def _max_method(method: str, y: np.ndarray, agg: np.ndarray) -> float:
    """mom / som / lom of Octave's sampled aggregate, grid points within TIE_RELATIVE of the maximum tied."""
    ys = y[agg >= agg.max() * (1.0 - TIE_RELATIVE)]
    if method == "mom":
        return float(ys.mean())
    return float(ys[np.argmin(np.abs(ys))] if method == "som" else ys[::-1][np.argmax(np.abs(ys[::-1]))])


def compare(fis: FIS, X: np.ndarray, octave_result: Result, n_points: int) -> Diff:
    """Assert our engine matches Octave's evalfis on every row (see the module docstring for the rules)."""
    compiled = CompiledFIS(fis, n_grid=n_points)
    firing = np.zeros((X.shape[0], fis.n_rules))
    ours = compiled.evaluate_batch(X, firing_out=firing)
    diff = Diff(rows=X.shape[0])
    for o, var in enumerate(fis.outputs):
        lo, hi = var.range
        acting = np.array([rule.consequent[o] != 0 for rule in fis.rules])
        no_fire = ~(firing[:, acting] > 0).any(axis=1)
        # rows where no rule fires: MATLAB and we give the middle of the range; the toolkit NaN or an error
        assert np.allclose(ours[no_fire, o], 0.5 * (lo + hi), rtol=0, atol=1e-12)
        diff.no_fire_rows += int(no_fire.sum())
        fired = np.flatnonzero(~no_fire)
        theirs = octave_result.Y[fired, o]
        assert not np.isnan(theirs).any(), (
            f"Octave failed/NaN on rows where rules fire ({octave_result.errors} evalfis errors, first: "
            f"{octave_result.first_error!r})")
        if not fired.size:
            continue
        step = (hi - lo) / (n_points - 1)
        method = fis.defuzz_method
        if method == "bisector":
            # the toolkit returns the (1-based) index of its grid point; MATLAB returns x there
            assert np.all(theirs == np.round(theirs)) and np.all((theirs >= 1) & (theirs <= n_points)), (
                "the toolkit's bisector no longer returns a grid index; drop the index -> x mapping")
            theirs = lo + (theirs - 1) * step
        err = np.abs(ours[fired, o] - theirs)
        if fis.type == "sugeno":
            scaled, limit = err / np.maximum(1.0, np.abs(theirs)), SUGENO_REL_TOL
        elif method == "centroid":
            scaled, limit = err / (hi - lo), CENTROID_TOL_OF_RANGE
        elif method == "bisector":
            scaled, limit = err / step, BISECTOR_STEPS
        else:
            scaled, limit = err, MAX_METHOD_TOL
            # a plateau summed in another order differs by an ulp: Octave takes exact equality with its max,
            # we (like fis.compiled) tie points within 1e-12; where the two disagree, Octave's own aggregate,
            # with the same tie, must give our value
            assert octave_result.aggregate is not None
            y = np.linspace(lo, hi, n_points)
            for n in np.flatnonzero(err > limit):
                agg = octave_result.aggregate[fired[n], o]
                assert np.count_nonzero(agg >= agg.max() * (1 - TIE_RELATIVE)) > np.count_nonzero(agg == agg.max())
                err[n] = abs(ours[fired[n], o] - _max_method(method, y, agg))
                scaled[n] = err[n]
                diff.tie_rows += 1
        worst = int(np.argmax(scaled))
        assert scaled[worst] <= limit, (
            f"output {o + 1} ({fis.type}, {method}): ours {ours[fired[worst], o]!r} vs Octave {theirs[worst]!r} "
            f"at x={X[fired[worst]].tolist()} (scaled diff {scaled[worst]:.3g} > {limit:g})")
        diff.abs = max(diff.abs, float(err.max()))
        diff.scaled = max(diff.scaled, float(scaled.max()))
    return diff


def input_batch(fis: FIS, rng: np.random.Generator, n_random: int = 30) -> np.ndarray:
    """Random points inside the input ranges, the range corners and every MF breakpoint (kinks of tri/trap)."""
    lo = np.array([v.range[0] for v in fis.inputs])
    hi = np.array([v.range[1] for v in fis.inputs])
    rows = [lo + rng.random(fis.n_inputs) * (hi - lo) for _ in range(n_random)]
    rows += [lo, hi, 0.5 * (lo + hi)]
    for i, var in enumerate(fis.inputs):
        for mf in var.mfs:
            points = mf.params[1:] if mf.type == "gaussmf" else mf.params[-1:] if mf.type == "gbellmf" else mf.params
            for p in points:
                if lo[i] <= p <= hi[i]:
                    row = lo + rng.random(fis.n_inputs) * (hi - lo)
                    row[i] = p
                    rows.append(row)
    return np.array(rows)


# ------------------------------------------------------------------------------------------------ random FISs

def _mf(rng: np.random.Generator, kind: str, name: str, lo: float, hi: float) -> MF:
    span = hi - lo
    if kind == "gaussmf":
        return MF(name, kind, (rng.uniform(0.05, 0.4) * span, rng.uniform(lo, hi)))
    if kind == "gbellmf":  # the toolkit's gbellmf takes integer b only
        return MF(name, kind, (rng.uniform(0.05, 0.4) * span, float(rng.integers(1, 4)), rng.uniform(lo, hi)))
    # the toolkit wants a < b < c (trimf) and a < b <= c < d (trapmf); feet may reach past the range
    feet = np.sort(rng.uniform(lo - 0.25 * span, hi + 0.25 * span, 3 if kind == "trimf" else 4))
    return MF(name, kind, tuple(feet))


MF_KINDS = ("gaussmf", "gbellmf", "trimf", "trapmf")
AND_OR = [("min", "max"), ("prod", "probor"), ("min", "probor"), ("prod", "max")]
IMP_AGG = [("min", "max"), ("prod", "sum"), ("min", "sum"), ("prod", "max")]
MAMDANI_DEFUZZ = ("centroid", "bisector", "mom", "som", "lom")


def random_fis(rng: np.random.Generator, n: int, sugeno: bool) -> FIS:
    """FIS number ``n`` of a set that cycles through every operator combination and MF type.

    Names have no spaces or quotes (the toolkit's readfis splits MF lines at them); every rule has a
    non-zero antecedent; negated antecedents (and, for Mamdani, consequents), don't-cares, weights < 1 and
    OR rules all occur.
    """
    n_in, n_out = int(rng.integers(1, 4)), int(rng.integers(1, 3))
    inputs = []
    for i in range(n_in):
        lo = float(rng.uniform(-2, 0))
        hi = lo + float(rng.uniform(0.5, 3))
        inputs.append(Variable(f"in{i + 1}", (lo, hi), [_mf(rng, MF_KINDS[(n + i + k) % 4], f"m{k + 1}", lo, hi)
                                                         for k in range(3)]))
    and_method, or_method = AND_OR[n % 4]
    if sugeno:
        outputs = [Variable(f"out{j + 1}", (-5.0, 5.0),
                            [MF("c", "constant", (float(rng.normal()),)),
                             MF("l", "linear", tuple(float(v) for v in rng.normal(size=n_in + 1)))])
                   for j in range(n_out)]
        defuzz = ("wtaver", "wtsum")[(n // 4) % 2]
        imp_method, agg_method = "prod", "sum"
    else:
        defuzz = MAMDANI_DEFUZZ[n % 5]
        imp_method, agg_method = IMP_AGG[(n // 5) % 4]
        # som/lom: the toolkit's signed choice equals MATLAB's absolute one only on a non-negative range
        out_range = (0.0, 1.2) if defuzz in ("som", "lom") or n % 2 else (-1.0, 0.8)
        outputs = [Variable(f"out{j + 1}", out_range, [_mf(rng, MF_KINDS[(n + j + k) % 4], f"o{k + 1}", *out_range)
                                                       for k in range(4)])
                   for j in range(n_out)]
    n_out_mf = 2 if sugeno else 4
    rules = []
    for r in range(7):
        ante = [int(rng.integers(-3, 4)) for _ in range(n_in)]
        if not any(ante):
            ante[int(rng.integers(n_in))] = int(rng.choice([-3, -2, -1, 1, 2, 3]))
        cons = tuple(int(rng.integers(0 if sugeno else -n_out_mf, n_out_mf + 1)) for _ in range(n_out))
        weight = 1.0 if r % 3 == 0 else float(rng.uniform(0.1, 1.0))
        rules.append(Rule(tuple(ante), cons, weight=weight, connection=1 + (r % 2 if n_in > 1 else 0)))
    return FIS(f"rand{n}", "sugeno" if sugeno else "mamdani", inputs, outputs, rules, and_method=and_method,
               or_method=or_method, imp_method=imp_method, agg_method=agg_method, defuzz_method=defuzz,
               description=f"random FIS {n} for the Octave cross-check").validate()


# ------------------------------------------------------------------------------------------------ tests

def matlab_core(fis: FIS) -> FIS:
    """The FIS without what MATLAB's format cannot hold (inputs' sources, outputs' switches): its inference."""
    core = copy.deepcopy(fis)
    for var in core.inputs:
        var.source = None
    for var in core.outputs:
        var.switch_threshold_V = None
    core.observer = None
    return core


def _check_cases(octave: str, tmp_path: Path, items: list[tuple[str, FIS, Path, int]], shims: dict[str, str],
                 rng: np.random.Generator, n_random: int = 30) -> dict[str, Diff]:
    cases, fises = [], {}
    for cid, fis, path, n_points in items:
        fises[cid] = fis
        max_method = fis.type == "mamdani" and fis.defuzz_method in ("mom", "som", "lom")
        cases.append(Case(cid, path, input_batch(fis, rng, n_random), n_points, max_method))
    results = octave_evaluate(octave, tmp_path, cases, shims)
    diffs = {c.id: compare(fises[c.id], c.X, results[c.id], c.n_points) for c in cases}
    for cid, d in diffs.items():
        _report(cid, fises[cid], d)
    return diffs


def _report(cid: str, fis: FIS, d: Diff) -> None:
    """The measured differences (shown with -s and on failure)."""
    print(f"{cid} ({fis.type} {fis.defuzz_method}): max |diff| {d.abs:.3g} (scaled {d.scaled:.3g}); "
          f"{d.rows} rows, {d.no_fire_rows} no-fire, {d.tie_rows} ties")


def test_shipped_controllers_and_dampers_in_octave(octave: str, tmp_path: Path) -> None:
    """Controllers (Mamdani, gaussmf, centroid, 1001 points; the switching ones' Sugeno inference without its
    sources and switches) and damper ANFIS models (first-order Sugeno, gbellmf).

    Measured: centroid within 1.6e-8 V (1.3e-8 of the range), damper forces within 1.1e-11 N (7.4e-15 relative).
    """
    items: list[tuple[str, FIS, Path, int]] = []
    for src in sorted(CONTROLLERS.glob("*.fis.json")) + sorted(DAMPERS.glob("*_fis.json")):
        fis = matlab_core(fis_files.load(src))
        dst = tmp_path / (src.name.removesuffix(".json").removesuffix(".fis") + ".fis")
        save_fis(fis, dst)
        items.append((src.name, fis, dst, DEFAULT_GRID_POINTS))
    # the shipped .fis is exactly what our writer makes of it (and of its .json twin): checked once, as shipped
    shipped = CONTROLLERS / "miso_starter.fis"
    text = shipped.read_text(encoding="utf-8")
    assert dumps_fis(fis_files.load(shipped)) == text == (tmp_path / shipped.name).read_text(encoding="utf-8")
    items = [item for item in items if item[0] != "miso_starter.fis.json"]
    items.append((shipped.name, fis_files.load(shipped), shipped, DEFAULT_GRID_POINTS))
    n_shipped = len(list(CONTROLLERS.glob("*.fis.json"))) + len(list(DAMPERS.glob("*_fis.json")))
    assert {fis.type for _, fis, _, _ in items} == {"mamdani", "sugeno"} and len(items) == n_shipped >= 4
    diffs = _check_cases(octave, tmp_path, items, {"probor": PROBOR_M, "gbellmf": GBELLMF_M, "trapmf": TRAPMF_M},
                         np.random.default_rng(2024), n_random=20)
    assert all(d.no_fire_rows == 0 and d.tie_rows == 0 for d in diffs.values())  # Gaussian / gbell: all fire


def test_switching_sugeno_controllers_in_octave(octave: str, tmp_path: Path) -> None:
    """The shipped switching FISs (zero- and first-order Sugeno on observer states and forces): Octave's evalfis
    of their inference, switched by the threshold, gives our controller's command on every row.

    Rows: random points in the input ranges, the MF breakpoints (0: the force's sign changes there) and the
    same points with states a thousand times smaller. Their crisp MFs are trapezoids with vertical sides,
    which MATLAB's trapmf takes and the toolkit's refuses: a ``trapmf.m`` with MATLAB's formula is put on
    the path (the toolkit's evalfis, rules, negation and weighted average do the rest).
    """
    from control.fis_observer import FISObserverController
    from sim_plant.plant import load_system

    system = load_system("miso")
    rng = np.random.default_rng(99)
    cases, ours = [], {}
    for name in ("miso_observer_switch", "miso_lyapunov", "miso_clipped_optimal"):
        fis = fis_files.load(CONTROLLERS / f"{name}.fis.json")
        assert fis.switches and fis.type == "sugeno"
        path = tmp_path / f"{name}.fis"
        save_fis(matlab_core(fis), path)
        X = input_batch(fis, rng, 40)
        small = X.copy()
        small[:, :-1] *= 1e-3  # states of a few mm and cm/s, the force as drawn
        X = np.vstack([X, small])
        controller = FISObserverController(fis, system)
        ours[name] = (fis, np.array([controller.evaluate_features(x).copy() for x in X]))
        cases.append(Case(name, path, X, DEFAULT_GRID_POINTS))
    results = octave_evaluate(octave, tmp_path, cases, {"trapmf": TRAPMF_M})
    for case in cases:
        fis, commands = ours[case.id]
        theirs = results[case.id].Y
        assert not np.isnan(theirs).any(), results[case.id].first_error
        raw = CompiledFIS(fis).evaluate_batch(case.X)  # type: ignore[arg-type]
        assert np.all(np.abs(raw - theirs) <= SUGENO_REL_TOL * np.maximum(1.0, np.abs(theirs))), case.id
        table = switch_table(fis)
        switched = np.array([apply_switches(y, table, y.copy()) for y in theirs])
        # a row whose FIS output sits within rounding of the threshold could switch either way: none may
        near = np.abs(theirs - np.array([t for _, t, _, _ in table])) <= 1e-12 * np.maximum(1.0, np.abs(theirs))
        assert not near.any(), case.id
        assert np.array_equal(switched, commands), case.id
        on = (commands > 0).mean()
        print(f"{case.id}: {len(commands)} rows, {on:.0%} on, all commands equal")
        assert 0.1 < on < 0.9


@pytest.mark.parametrize("sugeno", [False, True], ids=["mamdani", "sugeno"])
def test_random_fis_files_in_octave(octave: str, tmp_path: Path, sugeno: bool) -> None:
    """Every MF type, and/or, implication/aggregation and defuzzification both sides support, at 101 points.

    Measured: centroid 8.6e-9 of the range, bisector 0.505 grid step, mom/som/lom 2.2e-16, Sugeno 1e-15 relative.
    """
    rng = np.random.default_rng(7 + sugeno)
    n_points = 101  # evalfis's default
    items = []
    for n in range(20 if not sugeno else 8):
        fis = random_fis(rng, n, sugeno)
        path = tmp_path / f"rand{n}.fis"
        save_fis(fis, path)
        items.append((f"rand{n}", fis, path, n_points))
    fises = [f for _, f, _, _ in items]
    assert {mf.type for f in fises for v in f.inputs for mf in v.mfs} == set(MF_KINDS)
    assert {(f.and_method, f.or_method) for f in fises} == set(AND_OR)
    assert {f.defuzz_method for f in fises} == ({"wtaver", "wtsum"} if sugeno else set(MAMDANI_DEFUZZ))
    if not sugeno:
        assert {(f.imp_method, f.agg_method) for f in fises} == set(IMP_AGG)
        assert {mf.type for f in fises for v in f.outputs for mf in v.mfs} == set(MF_KINDS)
        assert any(k < 0 for f in fises for r in f.rules for k in r.consequent)
    assert any(k < 0 for f in fises for r in f.rules for k in r.antecedent)
    assert any(r.connection == 2 for f in fises for r in f.rules) and any(r.weight < 1 for f in fises for r in f.rules)
    diffs = _check_cases(octave, tmp_path, items, {"probor": PROBOR_M}, rng)
    rows = sum(d.rows * f.n_outputs for d, f in zip(diffs.values(), fises, strict=True))
    assert sum(d.no_fire_rows + d.tie_rows for d in diffs.values()) < 0.2 * rows  # the comparison is not vacuous


#: FISs built in Octave (newfis/addvar/addmf/addrule, setfis) and saved with writefis; ``ours`` is our
#: miso_starter.fis read by Octave's readfis and changed there. Rule rows: antecedents, consequents, weight,
#: connection (weights with <= 4 decimals: writefis prints them with %.4f).
OCTAVE_BUILD_M = """
function f = two_inputs (f)
  f = addvar (f, 'input', 'err', [-1 1]);
  f = addmf (f, 'input', 1, 'neg', 'trimf', [-1.5 -1 0]);
  f = addmf (f, 'input', 1, 'zero', 'gaussmf', [0.3 0]);
  f = addmf (f, 'input', 1, 'pos', 'trapmf', [0 0.5 1 1.5]);
  f = addvar (f, 'input', 'derr', [-2 2]);
  f = addmf (f, 'input', 2, 'down', 'gbellmf', [0.8 2 -1]);
  f = addmf (f, 'input', 2, 'up', 'gbellmf', [1.2 3 1]);
end

mam = newfis ('oct_mamdani', 'mamdani', 'prod', 'probor', 'prod', 'sum', 'centroid');
mam = two_inputs (mam);
mam = addvar (mam, 'output', 'u', [0 10]);
mam = addmf (mam, 'output', 1, 'low', 'trimf', [0 2 4]);
mam = addmf (mam, 'output', 1, 'mid', 'gaussmf', [1.5 5]);
mam = addmf (mam, 'output', 1, 'high', 'trapmf', [6 7 9 10.5]);
mam = addmf (mam, 'output', 1, 'top', 'gbellmf', [1 3 8]);
mam = addrule (mam, [1 1 1 1 1; 2 0 2 0.5 1; 3 2 4 1 2; -2 1 3 0.75 1; 1 -2 -3 0.25 2]);
mam_mom = setfis (setfis (setfis (mam, 'andmethod', 'min'), 'ormethod', 'max'), 'defuzzmethod', 'mom');
mam_mom = setfis (setfis (setfis (mam_mom, 'impmethod', 'min'), 'aggmethod', 'max'), 'name', 'oct_mom');
mam_lom = setfis (setfis (mam_mom, 'defuzzmethod', 'lom'), 'name', 'oct_lom');

sug = newfis ('oct_sugeno', 'sugeno', 'prod', 'max', 'prod', 'sum', 'wtaver');
sug = two_inputs (sug);
sug = addvar (sug, 'output', 'z1', [-5 5]);
sug = addmf (sug, 'output', 1, 'c1', 'constant', 2.5);
sug = addmf (sug, 'output', 1, 'c2', 'constant', -1);
sug = addmf (sug, 'output', 1, 'l1', 'linear', [0.5 -0.25 1]);
sug = addvar (sug, 'output', 'z2', [0 10]);
sug = addmf (sug, 'output', 2, 'l2', 'linear', [1 2 3]);
sug = addmf (sug, 'output', 2, 'c3', 'constant', 0.125);
sug = addrule (sug, [1 1 1 1 1 1; 2 0 2 0 0.5 1; 3 2 3 2 1 2; -1 2 1 0 0.75 1; 0 -1 3 1 0.25 1]);
sug_sum = setfis (setfis (sug, 'defuzzmethod', 'wtsum'), 'name', 'oct_wtsum');

ours = readfis (OURS);
ours.rule(2).weight = 0.5;
ours = addrule (ours, [-1 0 1 4 0.8 2]);
ours = setfis (setfis (ours, 'andmethod', 'prod'), 'name', 'starter_modified_in_octave');

built = {mam, mam_mom, mam_lom, sug, sug_sum, ours};
rand ('seed', 42);
for k = 1:numel(built)
  writefis (built{k}, sprintf ('oct%d.fis', k - 1));
  g = readfis (sprintf ('oct%d.fis', k - 1));  % evaluate what the file says (writefis rounds)
  lo = arrayfun (@(v) v.range(1), g.input);
  hi = arrayfun (@(v) v.range(2), g.input);
  X = [lo; hi; (lo + hi) / 2; lo + rand(40, numel(lo)) .* (hi - lo)];
  dlmwrite (sprintf ('x%d.csv', k - 1), X, 'precision', '%.17g');
end
"""
OCTAVE_BUILT = ["oct_mamdani", "oct_mom", "oct_lom", "oct_sugeno", "oct_wtsum", "starter_modified_in_octave"]


def test_octave_written_fis_files_read_by_us(octave: str, tmp_path: Path) -> None:
    """Octave's writefis -> fis.load -> CompiledFIS against Octave's evalfis of the same file, 1001 points.

    Measured: centroid 1.0e-8 of the range, mom/lom 1.8e-15, Sugeno 3.8e-16 relative.
    """
    prelude = OCTAVE_BUILD_M.replace("OURS", _m_string(CONTROLLERS / "miso_starter.fis"))
    cases = [Case(name, tmp_path / f"oct{k}.fis", None, DEFAULT_GRID_POINTS, name in ("oct_mom", "oct_lom"))
             for k, name in enumerate(OCTAVE_BUILT)]
    results = octave_evaluate(octave, tmp_path, cases, {"probor": PROBOR_M}, prelude)
    loaded = {case.id: fis_files.load(case.path) for case in cases}
    assert [f.name for f in loaded.values()] == OCTAVE_BUILT
    mam, sug, modified = loaded["oct_mamdani"], loaded["oct_sugeno"], loaded["starter_modified_in_octave"]
    assert (mam.and_method, mam.or_method, mam.imp_method, mam.agg_method) == ("prod", "probor", "prod", "sum")
    assert [mf.type for v in mam.inputs + mam.outputs for mf in v.mfs] == [
        "trimf", "gaussmf", "trapmf", "gbellmf", "gbellmf", "trimf", "gaussmf", "trapmf", "gbellmf"]
    assert mam.rules[3] == Rule((-2, 1), (3,), 0.75, 1) and mam.rules[4] == Rule((1, -2), (-3,), 0.25, 2)
    assert sug.outputs[0].mfs[2] == MF("l1", "linear", (0.5, -0.25, 1.0)) and sug.rules[1].consequent == (2, 0)
    assert modified.n_rules == 11 and modified.rules[1].weight == 0.5 and modified.and_method == "prod"
    assert modified.rules[10] == Rule((-1, 0, 1), (4,), 0.8, 2)
    for case in cases:
        _report(case.id, loaded[case.id], compare(loaded[case.id], case.X, results[case.id], case.n_points))
