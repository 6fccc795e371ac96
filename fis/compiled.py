"""The FIS compiled once into arrays and evaluated by one numba kernel.

Why arrays: the control tick (1 kHz), the GA (a population per time step) and the ANFIS damper model
(a whole time history) all evaluate the same FIS shape many times. Compilation precomputes what does
not depend on the input: MF type codes and parameters, the rule table, and for Mamdani outputs every
output MF sampled on a fixed grid plus trapezoid-rule weights, so a call is a few small loops.

Semantics (MATLAB Fuzzy Logic Toolbox; scikit-fuzzy agrees on the ones it has):

* inputs saturate at the universe limits (the thesis truncates its accelerations); NaN passes through
  to a NaN output, which the runtime's safety guard turns into the safe state;
* rule firing = weight * (AND or OR over its non-zero antecedents), a negated antecedent is 1 - mu;
* Mamdani: implication min/prod of the firing with the (possibly negated) output MF, aggregation
  max/sum, defuzzification on the output grid: centroid and bisector with trapezoid weights; mom,
  som, lom from the grid maxima (som/lom = smallest/largest *absolute* value, as MATLAB's defuzz);
  when nothing fires the output is the middle of its range (MATLAB's choice);
* Sugeno: z = constant or a1 x1 + ... + an xn + c on the saturated inputs; wtaver = sum(w z)/sum(w)
  (middle of range if no rule fires), wtsum = sum(w z).

The default grid (1001 points) gives a centroid within a few 1e-6 V of the continuous integral on the
thesis-shaped controller; the tests and ``bench/bench_fis.py`` measure this against
``evaluate_reference`` with 1e6 points.

Speed, all exact or within a proven bound: an AND rule over Gaussians costs one exp (the min of
exponentials is the exponential of the max exponent); for centroid, rules firing below 1e-8 of the
strongest are skipped unless the resulting centroid shift could exceed 1e-7 of the output range; centroid
output samples are float32. Centroid with max aggregation (the controllers; min or prod implication) never
builds the aggregate on the grid: per 128-point block, bounds of each rule's curve decide whether the block
is flat (one clip level), follows one curve (its trapezoid moments precomputed per block) or has to be
summed point by point (a few blocks per row), see ``_block_moments``. The other defuzzifiers and sum
aggregation build the aggregate (with min/max, per 32-point block a rule whose upper bound cannot beat the
best rule's lower bound is not applied). ``threads > 1`` splits long batches over numba threads.
``evaluate`` allocates nothing; ``evaluate_batch`` allocates only its result unless given ``out=``.
"""

from __future__ import annotations

from collections.abc import Sequence

import numba as nb
import numpy as np

from core.errors import UsageError
from fis.membership import MF_CODES, evaluate_mf
from fis.model import FIS

DEFAULT_GRID_POINTS = 1001
#: batches at least this long use the threaded kernel when CompiledFIS(threads > 1)
PARALLEL_MIN_ROWS = 256
#: grid points per block in the min/max aggregation on the grid (bisector, mom, som, lom)
_BLOCK = 32
#: grid points per block of the centroid path (max aggregation): long enough that a block's fixed cost is
#: small, short enough that most blocks are flat or follow one curve (bench/bench_fis.py compares sizes);
#: a multiple of 32 keeps the vector loops whole
_CENTROID_BLOCK = 128
#: reassociation lets LLVM vectorize the grid sums; no nnan/ninf, so NaN checks keep working
_FAST = {"reassoc", "contract", "nsz", "arcp"}
#: centroid: rules firing below this fraction of the strongest are left out while the bound allows ...
_SKIP_RELATIVE = 1e-8
#: ... i.e. while the proven centroid shift stays below this fraction of the output range
_SKIP_TOLERANCE = 1e-7

_AND = {"min": 0, "prod": 1}
_OR = {"max": 0, "probor": 1}
_IMP = {"min": 0, "prod": 1}
_AGG = {"max": 0, "sum": 1}
_DEFUZZ = {"centroid": 0, "bisector": 1, "mom": 2, "som": 3, "lom": 4, "wtaver": 5, "wtsum": 6}
#: a scalar in compiled code: a float64 or a float32 one (the grids are float32)
Real = float | np.floating
# ops vector layout
_OP_KIND, _OP_AND, _OP_OR, _OP_IMP, _OP_AGG, _OP_DEFUZZ, _OP_SAT = range(7)


@nb.njit(cache=True, inline="always")
def _lesser(a: Real, b: Real) -> Real:
    """min(a, b) of two non-NaN numbers as a plain compare-and-select.

    In the kernel as it was (one large function), numba's builtin min/max of floats were left as calls to
    out-of-line helpers, which also kept LLVM from vectorizing the loops around them.
    """
    return a if a < b else b


@nb.njit(cache=True, inline="always")
def _greater(a: Real, b: Real) -> Real:
    """max(a, b) of two non-NaN numbers (see _lesser)."""
    return a if a > b else b


@nb.njit(cache=True, inline="always", fastmath=_FAST)
def _mf_value(code: int, p0: float, p1: float, p2: float, p3: float, x: float) -> Real:
    """Scalar copy of fis.membership for gbellmf, trimf, trapmf (gaussmf is inlined in _firing)."""
    if code == 1:
        return 1.0 / (1.0 + np.abs((x - p2) / p0) ** (2.0 * p1))
    if code == 2:
        if x == p1:
            return 1.0
        if p0 < x < p1:
            return (x - p0) / (p1 - p0)
        if p1 < x < p2:
            return (p2 - x) / (p2 - p1)
        return 0.0
    if code == 3:
        y1 = 1.0
        if x < p0:
            y1 = 0.0
        elif x < p1:
            y1 = (x - p0) / (p1 - p0)
        y2 = 1.0
        if x > p3:
            y2 = 0.0
        elif x > p2:
            y2 = (p3 - x) / (p3 - p2)
        return _lesser(y1, y2)
    return 0.0


@nb.njit(cache=True, inline="always", fastmath=_FAST)
def _firing(p: int, x: np.ndarray, ops: np.ndarray, in_range: np.ndarray, mf_type: np.ndarray,
            mf_params: np.ndarray, rules: np.ndarray, rule_w: np.ndarray, rule_mu: np.ndarray, mu: np.ndarray,
            xs: np.ndarray, fire: np.ndarray) -> None:
    """Saturate the inputs into ``xs``, fill ``mu`` (flat: input i, MF k at i * n_mf + k) and the firings.

    For gaussmf, ``mu`` holds the exponent e = (x-c)^2 / (2 sigma^2) (membership exp(-e)): an AND rule
    over plain Gaussians then costs one exp, min_i exp(-e_i) = exp(-max_i e_i), prod = exp(-sum e_i).
    ``rule_mu[p, r]`` = (1 if rule r is such a rule, then per input the index into ``mu`` of its MF, or of
    the last slot, which stays 0 and so leaves the max or the sum unchanged, when the input is not used).
    The Gaussian exponents of an input are one branch-free loop over contiguous parameters (centre, 1/sigma);
    the other MF types overwrite theirs after it.
    """
    n_in = xs.shape[0]
    n_mf = mf_params.shape[3]
    n_out = rules.shape[2] - n_in - 1
    for i in range(n_in):
        if x[i] != x[i]:  # a NaN sensor value makes every rule's firing NaN, so the outputs are NaN too
            for r in range(rules.shape[1]):
                fire[r] = np.nan
            return
    for i in range(n_in):
        v = x[i]
        if ops[_OP_SAT] != 0:
            if v < in_range[p, i, 0]:
                v = in_range[p, i, 0]
            elif v > in_range[p, i, 1]:
                v = in_range[p, i, 1]
        xs[i] = v
        centre = mf_params[p, i, 1]
        inv_sigma = mf_params[p, i, 2]  # 1/sigma for gaussmf, 0 for the other types
        row = mu[i * n_mf:(i + 1) * n_mf]
        for k in range(n_mf):
            d = (v - centre[k]) * inv_sigma[k]
            row[k] = 0.5 * d * d
        if mf_type[p, i, n_mf] != 0:  # the input has MFs of other types
            for k in range(n_mf):
                code = mf_type[p, i, k]
                if code > 0:
                    row[k] = _mf_value(code, mf_params[p, i, 0, k], mf_params[p, i, 1, k], mf_params[p, i, 2, k],
                                       mf_params[p, i, 3, k], v)
    and_prod = ops[_OP_AND] == 1
    or_probor = ops[_OP_OR] == 1
    for r in range(rules.shape[1]):
        if rule_mu[p, r, 0] != 0:
            e: Real = 0.0
            for i in range(n_in):
                m = mu[rule_mu[p, r, 1 + i]]
                e = e + m if and_prod else _greater(e, m)
            fire[r] = np.exp(-e) * rule_w[p, r]
            continue
        is_and = rules[p, r, n_in + n_out] == 1
        acc: Real = 1.0 if is_and else 0.0
        for i in range(n_in):
            k = rules[p, r, i]
            if k == 0:
                continue
            kk = (k if k > 0 else -k) - 1
            m = np.exp(-mu[i * n_mf + kk]) if mf_type[p, i, kk] == 0 else mu[i * n_mf + kk]
            if k < 0:
                m = 1.0 - m
            if is_and:
                acc = acc * m if and_prod else _lesser(acc, m)
            else:
                acc = acc + m - acc * m if or_probor else _greater(acc, m)
        fire[r] = acc * rule_w[p, r]


@nb.njit(cache=True, inline="always", fastmath=_FAST)
def _aggregate(p: int, o: int, ops: np.ndarray, rules: np.ndarray, n_in: int, fire: np.ndarray,
               out_mu: np.ndarray, blocks: np.ndarray, agg: np.ndarray, cast: np.ndarray, act: np.ndarray,
               lo_w: float, hi_w: float) -> float:
    """Add the rules of output ``o`` firing in [lo_w, hi_w) to ``agg``; returns the sum of the others' firing.

    A rule's implied MF never exceeds its firing w, so leaving it out moves ``agg`` by at most w anywhere:
    the caller bounds the centroid error from the returned sum and adds the skipped rules when needed.
    """
    skipped = 0.0
    n_act = 0
    plain = ops[_OP_IMP] == 0 and ops[_OP_AGG] == 0
    for r in range(rules.shape[1]):
        k = rules[p, r, n_in + o]
        w = fire[r]
        if k == 0 or w == 0.0:
            continue
        if w != w:  # NaN firing: poison the output rather than hide it
            agg[0] = np.nan
            continue
        if w < lo_w or w >= hi_w:
            skipped += w
            continue
        cast[0] = w  # the firing in the curves' dtype (float32 for centroid, float64 otherwise)
        act[0, n_act] = k
        act[1, n_act] = cast[0]
        n_act += 1
        plain = plain and k > 0
    if plain:
        _aggregate_min_max(p, o, out_mu, blocks, agg, cast, act, n_act)
        return skipped
    for j in range(n_act):
        k = int(act[0, j])
        cast[0] = act[1, j]
        wf = cast[0]
        curve = out_mu[p, o, abs(k) - 1]
        for g in range(agg.shape[0]):
            m = curve[g] if k > 0 else 1.0 - curve[g]
            v = min(wf, m) if ops[_OP_IMP] == 0 else wf * m
            agg[g] = max(agg[g], v) if ops[_OP_AGG] == 0 else agg[g] + v
    return skipped


@nb.njit(cache=True, inline="always", fastmath=_FAST)
def _aggregate_min_max(p: int, o: int, out_mu: np.ndarray, blocks: np.ndarray, agg: np.ndarray, cast: np.ndarray,
                       act: np.ndarray, n_act: int) -> None:
    """agg = max(agg, min(w_j, curve_j)) over the active rules, block by block, skipping dominated rules.

    Exact: in a block, rule j's contribution is at most min(w_j, max curve_j) and the best rule's at least
    L = max_j min(w_j, min curve_j) everywhere, so a rule whose upper bound is <= L cannot change the max.
    Each rule is applied over the one span from its first to its last surviving block (applying it to a
    dominated block in between changes nothing), which keeps the inner loop long and vectorized. With one
    Gaussian per rule (the thesis shape) about one rule survives per block.
    """
    n_grid = agg.shape[0]
    n_blocks = blocks.shape[4]
    floor = act[2]
    best = act[3]
    for b in range(n_blocks):
        floor[b] = 0.0
        best[b] = -1.0
    for j in range(n_act):
        lows = blocks[p, o, int(act[0, j]) - 1, 0]
        w = act[1, j]
        for b in range(n_blocks):
            lower = min(w, lows[b])
            if lower > floor[b]:
                floor[b] = lower
                best[b] = j
    for j in range(n_act):
        kk = int(act[0, j]) - 1
        highs = blocks[p, o, kk, 1]
        w = act[1, j]
        first = n_blocks
        last = -1
        for b in range(n_blocks):  # branch-free scan: the span of blocks this rule may raise
            need = best[b] == j or min(w, highs[b]) > floor[b]
            first = b if need and b < first else first
            last = b if need else last
        cast[0] = w
        wf = cast[0]
        # slices, so the loop index is provably >= 0: numba's negative-index wraparound check would stop
        # LLVM from vectorizing a loop over range(start, stop)
        start, stop = first * _BLOCK, min(n_grid, (last + 1) * _BLOCK)
        seg = agg[start:stop]
        seg_curve = out_mu[p, o, kk, start:stop]
        for g in range(seg.shape[0]):
            seg[g] = max(seg[g], min(seg_curve[g], wf))


@nb.njit(cache=True, inline="always", fastmath=_FAST)
def _centroid_max(p: int, o: int, imp_prod: bool, rules: np.ndarray, n_in: int, fire: np.ndarray,
                  grid: np.ndarray, out_mid: np.ndarray, rule_curve: np.ndarray, rule_bounds: np.ndarray,
                  rule_mom: np.ndarray, agg: np.ndarray, act: np.ndarray, order: np.ndarray) -> float:
    """Centroid of output ``o`` under max aggregation (min or prod implication), without a grid pass.

    The rules of output o that fire are the candidates (act[1], order[1]: firing rounded to float32, the
    curves' dtype, so that block bounds and sampled points compare exactly; rule index). Those below
    _SKIP_RELATIVE of the strongest are left out while the proven centroid shift stays below
    _SKIP_TOLERANCE of the range, otherwise all are used (as in _mamdani_output). NaN firing: NaN; nothing
    fires (or zero area): the middle of the range.
    """
    n_cand = 0
    top: Real = 0.0
    for r in range(rules.shape[1]):
        w = fire[r]
        if rules[p, r, n_in + o] == 0 or w == 0.0:
            continue
        if w != w:  # NaN firing (NaN input): NaN output
            return np.nan
        act[1, n_cand] = np.float32(w)
        order[1, n_cand] = r
        top = _greater(top, act[1, n_cand])
        n_cand += 1
    if n_cand == 0:
        return out_mid[p, o]
    ws = act[0]
    rs = order[0]
    n_use, skipped = _strongest_first(n_cand, top * _SKIP_RELATIVE, act, order)
    num, area = _block_moments(p, o, imp_prod, n_use, ws, rs, grid, rule_curve, rule_bounds, rule_mom, agg)
    if skipped > 0.0:
        # a left-out rule raises the aggregate by at most its firing anywhere: the centroid moves by at most
        # skipped * span * (max |y| + |centroid|) / area
        lo = grid[p, o, 0, 0]
        hi = grid[p, o, 0, grid.shape[3] - 1]
        span = hi - lo
        value = num / area if area > 0.0 else 0.0
        bound = skipped * span * (_greater(abs(lo), abs(hi)) + abs(value)) / area if area > 0.0 else np.inf
        if not bound <= _SKIP_TOLERANCE * span:
            n_use, skipped = _strongest_first(n_cand, 0.0, act, order)
            num, area = _block_moments(p, o, imp_prod, n_use, ws, rs, grid, rule_curve, rule_bounds, rule_mom, agg)
    if area != area:
        return np.nan
    return num / area if area > 0.0 else out_mid[p, o]


@nb.njit(cache=True, inline="always", fastmath=_FAST)
def _strongest_first(n_cand: int, level: Real, act: np.ndarray, order: np.ndarray) -> tuple[int, float]:
    """Sort the candidates (act[1], order[1]) firing >= level into act[0], order[0], strongest first
    (insertion: a handful of rules); returns their number and the sum of the others' firing."""
    n_use = 0
    skipped = 0.0
    for c in range(n_cand):
        w = act[1, c]
        if w < level:
            skipped += w
            continue
        j = n_use
        while j > 0 and act[0, j - 1] < w:
            act[0, j] = act[0, j - 1]
            order[0, j] = order[0, j - 1]
            j -= 1
        act[0, j] = w
        order[0, j] = order[1, c]
        n_use += 1
    return n_use, skipped


@nb.njit(cache=True, inline="always", fastmath=_FAST)
def _block_moments(p: int, o: int, imp_prod: bool, n_use: int, ws: np.ndarray, rs: np.ndarray, grid: np.ndarray,
                   rule_curve: np.ndarray, rule_bounds: np.ndarray, rule_mom: np.ndarray,
                   agg: np.ndarray) -> tuple[float, float]:
    """(first moment, area) with trapezoid weights of agg = max_j f_j over the rules ws, rs (strongest first).

    f_j = min(w_j, c_j) (or w_j c_j for prod), c_j the rule's sampled consequent (1 - MF if negated).
    Exact, per block b of the grid (disjoint point ranges): f_j lies in [lo_jb, hi_jb] there (from the
    curve's min and max over the block), so agg >= L = max_j lo_jb at every point, and a rule with
    hi_jb <= L never exceeds L: agg = max(L, max of f_j over the rules with hi_jb > L). As f_j <= w_j and
    the rules are sorted by firing, the scan of a block stops at the first rule with w_j <= L. Then
      no rule above L: agg = L, moments L * (sum tw, sum tw y) of the block;
      one, which is its own floor (lo_jb = L) and unclipped there (w_j >= max c_j; always so for prod):
        agg = f_j, moments from the rule's precomputed (sum tw c, sum tw y c) on the block (times w_j for prod);
      one otherwise: the block's points, agg = max(L, f_j), summed directly;
      several: agg evaluated on the block's points in ``agg``, then summed.
    Before that, with min implication, the blocks where the strongest rule is clipped flat (its curve's
    block min >= w_0, the largest firing) have agg = w_0: when they are one run (always, for unimodal
    curves) it is summed at once from the prefix sums of (sum tw, sum tw y). On the thesis shape the rest
    are mostly flat or follow one curve, and two or three blocks per row are summed point by point.
    Array slices are free here (no reference counts: _nrt=False), and loops over them start at 0, so LLVM
    vectorizes them without negative-index checks. Products for prod implication are float32 in the point
    sums and float64 in the precomputed ones: the two agree to rounding.
    """
    n_grid = rule_curve.shape[3]
    n_blocks = rule_bounds.shape[2]
    unit = rule_mom.shape[3] - 2  # block sums of (tw, tw y); unit + 1: the same summed over the blocks before
    bounds = rule_bounds[p, o]
    mom = rule_mom[p, o]
    curves = rule_curve[p, o]
    tw = grid[p, o, 1]
    twy = grid[p, o, 2]
    num = 0.0
    area = 0.0
    f0 = n_blocks  # the run of blocks where the strongest rule is flat
    f1 = -1
    if not imp_prod:
        w0 = ws[0]
        r0 = rs[0]
        count = 0
        for b in range(n_blocks):
            flat = bounds[b, r0, 0] >= w0
            f0 = b if flat and b < f0 else f0
            f1 = b if flat else f1
            count += 1 if flat else 0
        if count > 0 and count == f1 - f0 + 1:
            num += w0 * (mom[f1, unit, 1] + mom[f1, unit + 1, 1] - mom[f0, unit + 1, 1])
            area += w0 * (mom[f1, unit, 0] + mom[f1, unit + 1, 0] - mom[f0, unit + 1, 0])
        else:
            f0 = n_blocks
    for b in range(n_blocks):
        if f0 <= b <= f1:
            continue
        floor: Real = 0.0
        up1: Real = 0.0  # the largest and second largest upper bound, and the rule with the largest
        up2: Real = 0.0
        best = 0
        for j in range(n_use):
            w = ws[j]
            if w <= floor:
                break
            r = rs[j]
            lo = bounds[b, r, 0]
            hi = bounds[b, r, 1]
            lower = w * lo if imp_prod else _lesser(w, lo)
            upper = w * hi if imp_prod else _lesser(w, hi)
            floor = _greater(floor, lower)
            above = upper > up1
            up2 = up1 if above else _greater(up2, upper)
            best = j if above else best
            up1 = upper if above else up1
        if up1 <= floor:
            num += floor * mom[b, unit, 1]
            area += floor * mom[b, unit, 0]
            continue
        start = b * _CENTROID_BLOCK
        stop = min(start + _CENTROID_BLOCK, n_grid)
        seg_tw = tw[start:stop]
        seg_twy = twy[start:stop]
        lf = np.float32(floor)
        if up2 <= floor:
            w = ws[best]
            r = rs[best]
            if imp_prod and w * bounds[b, r, 0] >= floor:
                num += w * mom[b, r, 1]
                area += w * mom[b, r, 0]
                continue
            if not imp_prod and w >= bounds[b, r, 1] and bounds[b, r, 0] >= floor:
                num += mom[b, r, 1]
                area += mom[b, r, 0]
                continue
            wf = np.float32(w)
            curve = curves[r, start:stop]
            if imp_prod:
                for g in range(curve.shape[0]):
                    a = _greater(lf, wf * curve[g])
                    num += seg_twy[g] * a
                    area += seg_tw[g] * a
            else:
                for g in range(curve.shape[0]):
                    a = _greater(lf, _lesser(wf, curve[g]))
                    num += seg_twy[g] * a
                    area += seg_tw[g] * a
            continue
        seg = agg[: stop - start]
        for g in range(seg.shape[0]):
            seg[g] = lf
        for j in range(n_use):
            w = ws[j]
            if w <= floor:
                break
            r = rs[j]
            if not (w * bounds[b, r, 1] if imp_prod else _lesser(w, bounds[b, r, 1])) > floor:
                continue
            wf = np.float32(w)
            curve = curves[r, start:stop]
            if imp_prod:
                for g in range(seg.shape[0]):
                    seg[g] = _greater(seg[g], wf * curve[g])
            else:
                for g in range(seg.shape[0]):
                    seg[g] = _greater(seg[g], _lesser(wf, curve[g]))
        for g in range(seg.shape[0]):
            num += seg_twy[g] * seg[g]
            area += seg_tw[g] * seg[g]
    return num, area


@nb.njit(cache=True, inline="always", fastmath=_FAST)
def _mamdani_output(p: int, o: int, ops: np.ndarray, rules: np.ndarray, n_in: int, fire: np.ndarray,
                    out_mu: np.ndarray, blocks: np.ndarray, grid: np.ndarray, out_mid: np.ndarray,
                    agg: np.ndarray, cast: np.ndarray, act: np.ndarray) -> float:
    """Aggregate and defuzzify one output; for centroid, negligible rules are skipped within a proven bound."""
    for g in range(agg.shape[0]):
        agg[g] = 0.0
    method = ops[_OP_DEFUZZ]
    if method != 0:
        _aggregate(p, o, ops, rules, n_in, fire, out_mu, blocks, agg, cast, act, -np.inf, np.inf)
        return _defuzz(method, grid[p, o, 0], grid[p, o, 1], grid[p, o, 2], agg, out_mid[p, o])
    top = 0.0
    for r in range(rules.shape[1]):
        if rules[p, r, n_in + o] != 0 and fire[r] > top:
            top = fire[r]
    level = top * _SKIP_RELATIVE
    skipped = _aggregate(p, o, ops, rules, n_in, fire, out_mu, blocks, agg, cast, act, level, np.inf)
    num, area = _moments(grid[p, o, 1], grid[p, o, 2], agg)
    if skipped > 0.0:
        y = grid[p, o, 0]
        span = y[y.shape[0] - 1] - y[0]
        y_abs = max(abs(y[0]), abs(y[y.shape[0] - 1]))
        value = num / area if area > 0.0 else 0.0
        bound = skipped * span * (y_abs + abs(value)) / area if area > 0.0 else np.inf
        if not bound <= _SKIP_TOLERANCE * span:
            _aggregate(p, o, ops, rules, n_in, fire, out_mu, blocks, agg, cast, act, -np.inf, level)
            num, area = _moments(grid[p, o, 1], grid[p, o, 2], agg)
    if area != area:
        return np.nan
    return num / area if area > 0.0 else out_mid[p, o]


@nb.njit(cache=True, inline="always", fastmath=_FAST)
def _moments(tw: np.ndarray, twy: np.ndarray, agg: np.ndarray) -> tuple[float, float]:
    """(first moment, area) of the sampled aggregate with trapezoid weights."""
    num = 0.0
    den = 0.0
    for g in range(agg.shape[0]):
        num += twy[g] * agg[g]
        den += tw[g] * agg[g]
    return num, den


@nb.njit(cache=True, inline="always", fastmath=_FAST)
def _defuzz(method: int, y: np.ndarray, tw: np.ndarray, twy: np.ndarray, agg: np.ndarray, mid: float) -> float:
    """Crisp value of an aggregated MF sampled on grid ``y`` (trapezoid weights ``tw``)."""
    n_grid = agg.shape[0]
    if method == 0:
        num, den = _moments(tw, twy, agg)
        if den != den:
            return np.nan
        return num / den if den > 0.0 else mid
    if method == 1:
        total = 0.0
        for g in range(n_grid - 1):
            total += 0.5 * (agg[g] + agg[g + 1]) * (y[g + 1] - y[g])
        if total != total:
            return np.nan
        if not total > 0.0:
            return mid
        half = 0.5 * total
        cum = 0.0
        for g in range(n_grid - 1):
            seg = 0.5 * (agg[g] + agg[g + 1]) * (y[g + 1] - y[g])
            if cum + seg >= half and seg > 0.0:
                return y[g] + (half - cum) / seg * (y[g + 1] - y[g])
            cum += seg
        return y[n_grid - 1]
    top = 0.0
    for g in range(n_grid):
        if agg[g] != agg[g]:
            return np.nan
        top = max(top, agg[g])
    if not top > 0.0:
        return mid
    level = top * (1.0 - 1e-12)
    count = 0
    total_y = 0.0
    best = 0.0
    for g in range(n_grid):
        if agg[g] >= level:
            if method == 2:
                total_y += y[g]
            elif count == 0 or (method == 3 and abs(y[g]) < abs(best)) or (method == 4 and abs(y[g]) >= abs(best)):
                best = y[g]
            count += 1
    return total_y / count if method == 2 else best


@nb.njit(cache=True, fastmath=_FAST, _nrt=False)  # type: ignore[call-overload]  # _nrt: an option numba's hints omit
def _rows_centroid(X: np.ndarray, per_row: bool, t: int, n0: int, n1: int, ops: np.ndarray, in_range: np.ndarray,
                   out_mid: np.ndarray, mf_type: np.ndarray, mf_params: np.ndarray, rules: np.ndarray,
                   rule_w: np.ndarray, rule_mu: np.ndarray, grid: np.ndarray, rule_curve: np.ndarray,
                   rule_bounds: np.ndarray, rule_mom: np.ndarray, Y: np.ndarray, firing: np.ndarray, keep_firing: bool,
                   mu: np.ndarray, xs: np.ndarray, fire: np.ndarray, agg: np.ndarray, act: np.ndarray,
                   order: np.ndarray) -> None:
    """Rows n0..n1-1 of a Mamdani FIS with max aggregation and centroid (the controllers), work buffers [t].

    A function of its own (not inlined into the kernel): the loop nest gets its registers to itself, which
    measured 15% faster than one function for every path.
    """
    n_in = X.shape[1]
    imp_prod = ops[_OP_IMP] == 1
    fire_t = fire[t]
    for n in range(n0, n1):
        p = n if per_row else 0
        _firing(p, X[n], ops, in_range, mf_type, mf_params, rules, rule_w, rule_mu, mu[t], xs[t], fire_t)
        if keep_firing:
            for r in range(fire_t.shape[0]):
                firing[n, r] = fire_t[r]
        for o in range(Y.shape[1]):
            Y[n, o] = _centroid_max(p, o, imp_prod, rules, n_in, fire_t, grid, out_mid, rule_curve, rule_bounds,
                                    rule_mom, agg[t], act[t], order[t])


@nb.njit(cache=True, fastmath=_FAST, _nrt=False)  # type: ignore[call-overload]  # _nrt: an option numba's hints omit
def _rows(X: np.ndarray, per_row: bool, t: int, n0: int, n1: int, ops: np.ndarray, in_range: np.ndarray,
          out_mid: np.ndarray, mf_type: np.ndarray, mf_params: np.ndarray, rules: np.ndarray, rule_w: np.ndarray,
          rule_mu: np.ndarray, out_mu: np.ndarray, blocks: np.ndarray, grid: np.ndarray, sugeno: np.ndarray,
          Y: np.ndarray, firing: np.ndarray, keep_firing: bool, mu: np.ndarray, xs: np.ndarray, fire: np.ndarray,
          agg: np.ndarray, cast: np.ndarray, act: np.ndarray) -> None:
    """Rows n0..n1-1 of any other FIS (Sugeno, other defuzzifiers, sum aggregation), work buffers [t]."""
    n_in = X.shape[1]
    n_rules = rules.shape[1]
    fire_t = fire[t]
    xs_t = xs[t]
    for n in range(n0, n1):
        p = n if per_row else 0
        _firing(p, X[n], ops, in_range, mf_type, mf_params, rules, rule_w, rule_mu, mu[t], xs_t, fire_t)
        if keep_firing:
            for r in range(n_rules):
                firing[n, r] = fire_t[r]
        for o in range(Y.shape[1]):
            if ops[_OP_KIND] == 0:
                Y[n, o] = _mamdani_output(p, o, ops, rules, n_in, fire_t, out_mu, blocks, grid, out_mid, agg[t],
                                          cast[t], act[t])
                continue
            num = 0.0
            den = 0.0
            for r in range(n_rules):
                k = rules[p, r, n_in + o]
                if k == 0:
                    continue
                z = sugeno[p, o, k - 1, n_in]
                for i in range(n_in):
                    z += sugeno[p, o, k - 1, i] * xs_t[i]
                num += fire_t[r] * z
                den += fire_t[r]
            if ops[_OP_DEFUZZ] == 6:
                Y[n, o] = num
            elif den != den:
                Y[n, o] = np.nan
            else:
                Y[n, o] = num / den if den > 0.0 else out_mid[p, o]


@nb.njit(cache=True, inline="always", fastmath=_FAST)
def _chunk(X: np.ndarray, per_row: bool, t: int, n0: int, n1: int, ops: np.ndarray, in_range: np.ndarray,
           out_mid: np.ndarray, mf_type: np.ndarray, mf_params: np.ndarray, rules: np.ndarray, rule_w: np.ndarray,
           rule_mu: np.ndarray, out_mu: np.ndarray, blocks: np.ndarray, grid: np.ndarray, sugeno: np.ndarray,
           rule_curve: np.ndarray, rule_bounds: np.ndarray, rule_mom: np.ndarray, Y: np.ndarray,
           firing: np.ndarray, mu: np.ndarray, xs: np.ndarray, fire: np.ndarray, agg: np.ndarray, cast: np.ndarray,
           act: np.ndarray, order: np.ndarray) -> None:
    """Rows n0..n1-1 with work buffers [t], through the routine of the FIS's path (one call per chunk, not per row)."""
    keep_firing = firing.shape[0] == X.shape[0]
    if ops[_OP_KIND] == 0 and ops[_OP_DEFUZZ] == 0 and ops[_OP_AGG] == 0:
        _rows_centroid(X, per_row, t, n0, n1, ops, in_range, out_mid, mf_type, mf_params, rules, rule_w, rule_mu,
                       grid, rule_curve, rule_bounds, rule_mom, Y, firing, keep_firing, mu, xs, fire, agg, act, order)
    else:
        _rows(X, per_row, t, n0, n1, ops, in_range, out_mid, mf_type, mf_params, rules, rule_w, rule_mu, out_mu,
              blocks, grid, sugeno, Y, firing, keep_firing, mu, xs, fire, agg, cast, act)


# _nrt=False (here and on the row routines): the kernels allocate nothing, and without numba's runtime an
# array view (a row, a block's slice of a curve) is a plain struct, while with it every view costs two atomic
# reference-count updates on the hot path. Every call in the kernels has at most 30
# arguments: above that, Python 3.11 compiles a call through *args, which numba rejects.
@nb.njit(cache=True, nogil=True, fastmath=_FAST, _nrt=False)  # type: ignore[call-overload]  # _nrt: an option numba's hints omit
def _kernel(X: np.ndarray, per_row: bool, ops: np.ndarray, in_range: np.ndarray, out_mid: np.ndarray,
            mf_type: np.ndarray, mf_params: np.ndarray, rules: np.ndarray, rule_w: np.ndarray, rule_mu: np.ndarray,
            out_mu: np.ndarray, blocks: np.ndarray, grid: np.ndarray, sugeno: np.ndarray, rule_curve: np.ndarray,
            rule_bounds: np.ndarray, rule_mom: np.ndarray, Y: np.ndarray, firing: np.ndarray, mu: np.ndarray,
            xs: np.ndarray, fire: np.ndarray, agg: np.ndarray, cast: np.ndarray, act: np.ndarray,
            order: np.ndarray) -> None:
    """Every row of X (FIS ``p = row`` when per_row, else FIS 0) into Y, one thread; work buffers (T, ...)."""
    _chunk(X, per_row, 0, 0, X.shape[0], ops, in_range, out_mid, mf_type, mf_params, rules, rule_w, rule_mu, out_mu,
           blocks, grid, sugeno, rule_curve, rule_bounds, rule_mom, Y, firing, mu, xs, fire, agg, cast, act, order)
    if firing.shape[0] != X.shape[0]:
        for r in range(rules.shape[1]):
            firing[0, r] = fire[0, r]


@nb.njit(cache=True, nogil=True, parallel=True, fastmath=_FAST, _nrt=False)  # type: ignore[call-overload]  # _nrt: an option numba's hints omit
def _kernel_parallel(X: np.ndarray, per_row: bool, ops: np.ndarray, in_range: np.ndarray, out_mid: np.ndarray,
                     mf_type: np.ndarray, mf_params: np.ndarray, rules: np.ndarray, rule_w: np.ndarray,
                     rule_mu: np.ndarray, out_mu: np.ndarray, blocks: np.ndarray, grid: np.ndarray,
                     sugeno: np.ndarray, rule_curve: np.ndarray, rule_bounds: np.ndarray, rule_mom: np.ndarray,
                     Y: np.ndarray, firing: np.ndarray, mu: np.ndarray, xs: np.ndarray, fire: np.ndarray,
                     agg: np.ndarray, cast: np.ndarray, act: np.ndarray, order: np.ndarray) -> None:
    """The same routines, rows split into one contiguous chunk per work buffer (thread)."""
    n_rows = X.shape[0]
    n_chunks = mu.shape[0]
    for t in nb.prange(n_chunks):
        _chunk(X, per_row, t, t * n_rows // n_chunks, (t + 1) * n_rows // n_chunks, ops, in_range, out_mid,
               mf_type, mf_params, rules, rule_w, rule_mu, out_mu, blocks, grid, sugeno, rule_curve, rule_bounds,
               rule_mom, Y, firing, mu, xs, fire, agg, cast, act, order)
    if firing.shape[0] != X.shape[0]:
        for r in range(rules.shape[1]):
            firing[0, r] = fire[n_chunks - 1, r]


def _block_bounds(out_mu: np.ndarray) -> np.ndarray:
    """(min, max) of every sampled output MF over each block of _BLOCK grid points: (P, n_out, K, 2, n_blocks)."""
    n_grid = out_mu.shape[-1]
    n_blocks = -(-n_grid // _BLOCK)
    padded = np.full((*out_mu.shape[:-1], n_blocks * _BLOCK), np.nan)
    padded[..., :n_grid] = out_mu
    padded = padded.reshape(*out_mu.shape[:-1], n_blocks, _BLOCK)
    return np.ascontiguousarray(np.stack([np.nanmin(padded, axis=-1), np.nanmax(padded, axis=-1)], axis=-2))


def _centroid_block_edges(n_grid: int) -> np.ndarray:
    """Grid points edges[b] .. edges[b+1]-1 form block b of the centroid path: _CENTROID_BLOCK points each
    (the last block what is left), as _block_moments computes them."""
    return np.append(np.arange(0, n_grid, _CENTROID_BLOCK), n_grid)


def _rule_tables(rules: np.ndarray, n_in: int, out_mu: np.ndarray,
                 grid: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The centroid path's per-rule tables: curves (P, n_out, R, G) float32, bounds (P, n_out, n_blocks, R, 2)
    float32, moments (P, n_out, n_blocks, R + 2, 2) float64.

    curves[p, o, r] is rule r's consequent for output o on the grid as the kernel uses it (the MF, 1 - MF if
    negated, 0 if the rule has none); bounds[..., b, r, :] its (min, max) over block b's points; moments
    [..., b, r, :] = (sum tw c, sum tw y c) over them, tw the trapezoid weights (each grid point in exactly one
    block, so its weight is counted once). Index R holds the constant 1, (sum tw, sum tw y), and R + 1 the
    sums of index R over the blocks before b.
    """
    n_pop, n_out, _, n_grid = out_mu.shape
    k = rules[:, :, n_in:n_in + n_out].transpose(0, 2, 1)  # (P, n_out, R): MF index, negative if negated, 0 none
    sampled = np.take_along_axis(out_mu, np.maximum(np.abs(k) - 1, 0)[..., None], axis=2)
    curves = np.where((k > 0)[..., None], sampled, np.where((k < 0)[..., None], 1 - sampled, 0)).astype(np.float32)
    starts = _centroid_block_edges(n_grid)[:-1]
    bounds = np.stack([np.minimum.reduceat(curves, starts, axis=-1), np.maximum.reduceat(curves, starts, axis=-1)],
                      axis=-1)  # (P, O, R, B, 2)
    with_unit = np.concatenate([curves.astype(np.float64), np.ones((n_pop, n_out, 1, n_grid))], axis=2)
    tw, twy = grid[:, :, None, 1], grid[:, :, None, 2]
    moments = np.stack([np.add.reduceat(with_unit * tw, starts, axis=-1),
                        np.add.reduceat(with_unit * twy, starts, axis=-1)], axis=-1)  # (P, O, R + 1, B, 2)
    unit = moments[:, :, -1:]
    moments = np.concatenate([moments, np.cumsum(unit, axis=3) - unit], axis=2)
    # with several outputs the transposed rule index leaves curves strided; the run loop's array table needs C order
    return (np.ascontiguousarray(curves), np.ascontiguousarray(bounds.transpose(0, 1, 3, 2, 4)),
            np.ascontiguousarray(moments.transpose(0, 1, 3, 2, 4)))


def trapezoid_weights(y: np.ndarray) -> np.ndarray:
    """Weights w with sum(w f) = trapezoid integral of f sampled at the points y."""
    dy = np.diff(y)
    w = np.zeros_like(y)
    w[:-1] += 0.5 * dy
    w[1:] += 0.5 * dy
    return w


class CompiledFIS:
    """One FIS (or a population of same-shaped FISs) as arrays, evaluated by the numba kernel.

    ``evaluate(x)`` returns a reused (n_out,) buffer and sets ``.firing`` (n_rules,); no allocation.
    ``threads > 1`` splits long batches over that many numba threads (same row routine; default serial,
    since the runtime tick and a shared 2-core machine gain nothing from it).
    ``evaluate_batch(X)`` evaluates many input rows with FIS 0; ``evaluate_population(X)`` evaluates
    row p with FIS p (a GA population, one row per individual). Both accept ``out=`` / ``firing_out=``
    buffers to stay allocation-free.
    """

    def __init__(self, fis: FIS | Sequence[FIS], n_grid: int = DEFAULT_GRID_POINTS,
                 saturate_inputs: bool = True, threads: int = 1) -> None:
        members = [fis] if isinstance(fis, FIS) else list(fis)
        if not members:
            raise UsageError("CompiledFIS needs at least one FIS")
        if n_grid < 3:
            raise UsageError(f"n_grid={n_grid} is too small; use at least 3 (default {DEFAULT_GRID_POINTS})")
        for member in members:
            member.validate()
        _check_same_shape(members)
        self.fis = members[0]
        self.members = members
        self.n_grid = int(n_grid)
        self.saturate_inputs = saturate_inputs
        if threads < 1:
            raise UsageError(f"threads={threads}: use 1 (serial) or more")
        self.threads = min(int(threads), nb.config.NUMBA_NUM_THREADS)  # type: ignore[attr-defined]  # set at import
        self._build(members)
        self._x1 = np.zeros((1, self.n_inputs))
        self._y1 = np.zeros((1, self.n_outputs))
        self._firing1 = np.zeros((1, self.n_rules))
        self.firing = self._firing1[0]
        self.output = self._y1[0]

    def __getstate__(self) -> dict:
        """Pickled without the ``firing``/``output`` views: a pickle copies a view, so the restored object
        would keep returning the value of the pickled one's last call (the deploy verifier ships compiled
        controllers to the runtime process by pickle)."""
        state = dict(self.__dict__)
        del state["firing"], state["output"]
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self.firing = self._firing1[0]
        self.output = self._y1[0]

    @property
    def n_population(self) -> int:
        return len(self.members)

    def _build(self, members: list[FIS]) -> None:
        first = members[0]
        n_pop, n_in, n_out = len(members), first.n_inputs, first.n_outputs
        self.n_inputs, self.n_outputs = n_in, n_out
        self.n_rules = max(m.n_rules for m in members)
        n_mf_in = max(len(v.mfs) for m in members for v in m.inputs)
        n_mf_out = max(len(v.mfs) for m in members for v in m.outputs)
        mamdani = first.type == "mamdani"
        n_grid = self.n_grid if mamdani else 1
        self.ops = np.array([0 if mamdani else 1, _AND[first.and_method], _OR[first.or_method],
                             _IMP[first.imp_method], _AGG[first.agg_method], _DEFUZZ[first.defuzz_method],
                             int(self.saturate_inputs)], dtype=np.int64)
        self.in_range = np.zeros((n_pop, n_in, 2))
        self.out_mid = np.zeros((n_pop, n_out))
        # mf_type[..., n_mf_in] is 1 when the input has MFs other than gaussmf; mf_params[p, i, :, k] are MF k's
        # parameters, contiguous per parameter, gaussmf's as (sigma, centre, 1/sigma, 0)
        self.mf_type = np.full((n_pop, n_in, n_mf_in + 1), -1, dtype=np.int64)
        self.mf_type[..., n_mf_in] = 0
        self.mf_params = np.zeros((n_pop, n_in, 4, n_mf_in))
        self.rules = np.zeros((n_pop, self.n_rules, n_in + n_out + 1), dtype=np.int64)
        self.rules[:, :, -1] = 1
        self.rule_w = np.zeros((n_pop, self.n_rules))
        # per rule: 1 if an AND of plain gaussmf antecedents (one exp), then per input its index into the flat
        # work buffer of MF values, the last slot (always 0) for an unused input
        self.rule_mu = np.zeros((n_pop, self.n_rules, 1 + n_in), dtype=np.int64)
        self.rule_mu[:, :, 1:] = n_in * n_mf_in
        # float32 samples halve the centroid's memory traffic (error ~1e-7 relative); the max-based
        # defuzzifiers (bisector, mom, som, lom) keep float64 so ties between rules are not created by rounding
        out_dtype = np.float32 if first.defuzz_method == "centroid" else np.float64
        self.out_mu = np.zeros((n_pop, n_out, n_mf_out if mamdani else 1, n_grid), dtype=out_dtype)
        self.grid = np.zeros((n_pop, n_out, 3, n_grid))
        self.sugeno = np.zeros((n_pop, n_out, 1 if mamdani else n_mf_out, n_in + 1))
        for p, member in enumerate(members):
            self._fill(p, member, mamdani)
        if mamdani and first.defuzz_method == "centroid" and first.agg_method == "max":
            self.rule_curve, self.rule_bounds, self.rule_mom = _rule_tables(self.rules, n_in, self.out_mu, self.grid)
        else:  # placeholders: only the centroid path reads them
            self.rule_curve = np.zeros((1, 1, 1, 1), dtype=np.float32)
            self.rule_bounds = np.zeros((1, 1, 1, 1, 2), dtype=np.float32)
            self.rule_mom = np.zeros((1, 1, 1, 3, 2))
        t = self.threads
        self._mu = np.zeros((t, n_in * n_mf_in + 1))
        self._xs = np.zeros((t, n_in))
        self._fire = np.zeros((t, self.n_rules))
        self._agg = np.zeros((t, n_grid), dtype=out_dtype)
        self._cast = np.zeros((t, 1), dtype=out_dtype)
        self.blocks = _block_bounds(self.out_mu)
        # active rules (MF index, firing) in rows 0-1, per-block floor and best rule in rows 2-3
        self._act = np.zeros((t, 4, max(self.n_rules, self.blocks.shape[-1])))
        # the centroid path's firing order (its sorted firings are in _act[:, 0])
        self._order = np.zeros((t, 2, self.n_rules), dtype=np.int64)

    def _fill(self, p: int, member: FIS, mamdani: bool) -> None:
        n_in = member.n_inputs
        for i, var in enumerate(member.inputs):
            self.in_range[p, i] = var.range
            for k, mf in enumerate(var.mfs):
                self.mf_type[p, i, k] = MF_CODES[mf.type]
                self.mf_params[p, i, : len(mf.params), k] = mf.params
                if mf.type == "gaussmf":
                    self.mf_params[p, i, 2, k] = 1.0 / mf.params[0]
                else:
                    self.mf_type[p, i, -1] = 1
        for r, rule in enumerate(member.rules):
            self.rules[p, r, :n_in] = rule.antecedent
            self.rules[p, r, n_in:-1] = rule.consequent
            self.rules[p, r, -1] = rule.connection
            self.rule_w[p, r] = rule.weight
            self.rule_mu[p, r, 0] = rule.connection == 1 and all(
                k >= 0 and (k == 0 or member.inputs[i].mfs[k - 1].type == "gaussmf")
                for i, k in enumerate(rule.antecedent))
            for i, k in enumerate(rule.antecedent):
                if k > 0:
                    self.rule_mu[p, r, 1 + i] = i * self.mf_params.shape[3] + k - 1
        for o, var in enumerate(member.outputs):
            lo, hi = var.range
            self.out_mid[p, o] = 0.5 * (lo + hi)
            if mamdani:
                y = np.linspace(lo, hi, self.n_grid)
                tw = trapezoid_weights(y)
                self.grid[p, o] = (y, tw, tw * y)
                for k, mf in enumerate(var.mfs):
                    self.out_mu[p, o, k] = evaluate_mf(mf.type, mf.params, y)
                continue
            for k, mf in enumerate(var.mfs):
                if mf.type == "constant":
                    self.sugeno[p, o, k, n_in] = mf.params[0]
                else:
                    self.sugeno[p, o, k, :] = mf.params

    def _run(self, X: np.ndarray, per_row: bool, out: np.ndarray, firing: np.ndarray) -> None:
        kernel = _kernel_parallel if self.threads > 1 and X.shape[0] >= PARALLEL_MIN_ROWS else _kernel
        kernel(X, per_row, self.ops, self.in_range, self.out_mid, self.mf_type, self.mf_params, self.rules,
               self.rule_w, self.rule_mu, self.out_mu, self.blocks, self.grid, self.sugeno, self.rule_curve,
               self.rule_bounds, self.rule_mom, out, firing, self._mu, self._xs, self._fire, self._agg, self._cast,
               self._act, self._order)

    def evaluate(self, x: np.ndarray | Sequence[float]) -> np.ndarray:
        """Outputs for one input vector (FIS 0); the returned array is reused by the next call."""
        self._x1[0] = x
        self._run(self._x1, False, self._y1, self._firing1)
        return self.output

    def evaluate_batch(self, X: np.ndarray, out: np.ndarray | None = None,
                       firing_out: np.ndarray | None = None) -> np.ndarray:
        """(N, n_in) -> (N, n_out) with FIS 0; ``firing_out`` (N, n_rules) gets every row's firing."""
        return self._batch(X, False, out, firing_out)

    def evaluate_population(self, X: np.ndarray, out: np.ndarray | None = None,
                            firing_out: np.ndarray | None = None) -> np.ndarray:
        """(P, n_in) -> (P, n_out), row p through FIS p (P = n_population)."""
        X = self._as_rows(X)
        if X.shape[0] != self.n_population:
            raise UsageError(f"evaluate_population got {X.shape[0]} rows for a population of {self.n_population}")
        return self._batch(X, True, out, firing_out)

    def _batch(self, X: np.ndarray, per_row: bool, out: np.ndarray | None,
               firing_out: np.ndarray | None) -> np.ndarray:
        X = self._as_rows(X)
        n = X.shape[0]
        if out is None:
            out = np.empty((n, self.n_outputs))
        elif out.shape != (n, self.n_outputs) or out.dtype != np.float64 or not out.flags.c_contiguous:
            raise UsageError(f"out must be a C-contiguous float64 array of shape {(n, self.n_outputs)}")
        if firing_out is None:
            firing = self._firing1
        elif firing_out.shape != (n, self.n_rules) or firing_out.dtype != np.float64:
            raise UsageError(f"firing_out must be a float64 array of shape {(n, self.n_rules)}")
        else:
            firing = firing_out
        if n:
            self._run(X, per_row, out, firing)  # without firing_out, .firing holds the last row's
        return out

    def _as_rows(self, X: np.ndarray) -> np.ndarray:
        X = np.ascontiguousarray(X, dtype=np.float64)
        if X.ndim != 2 or X.shape[1] != self.n_inputs:
            raise UsageError(f"expected inputs of shape (N, {self.n_inputs}), got {X.shape}")
        return X


def compile_fis(fis: FIS | Sequence[FIS], n_grid: int = DEFAULT_GRID_POINTS, saturate_inputs: bool = True,
                threads: int = 1) -> CompiledFIS:
    """Compile one FIS or a same-shaped population (validates each first)."""
    return CompiledFIS(fis, n_grid=n_grid, saturate_inputs=saturate_inputs, threads=threads)


def _check_same_shape(members: list[FIS]) -> None:
    first = members[0]
    keys = ("type", "and_method", "or_method", "imp_method", "agg_method", "defuzz_method")
    for idx, member in enumerate(members[1:], 1):
        for key in keys:
            if getattr(member, key) != getattr(first, key):
                raise UsageError(f"population member {idx} has {key}={getattr(member, key)!r}, member 0 has "
                                 f"{getattr(first, key)!r}; a population shares its operators")
        if (member.n_inputs, member.n_outputs) != (first.n_inputs, first.n_outputs):
            raise UsageError(f"population member {idx} has {member.n_inputs} inputs / {member.n_outputs} outputs, "
                             f"member 0 has {first.n_inputs} / {first.n_outputs}")


# --------------------------------------------------------------------------------------------------------------
# Reference evaluator: plain NumPy, written independently of the kernel, for tests and the benchmark.

def reference_firing(fis: FIS, x: Sequence[float], saturate_inputs: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """(saturated inputs, rule firing strengths) computed directly from the data model."""
    xs = np.array([float(v) for v in x])
    if saturate_inputs:
        xs = np.array([np.clip(v, *var.range) for v, var in zip(xs, fis.inputs, strict=True)])
    fire = np.zeros(fis.n_rules)
    for r, rule in enumerate(fis.rules):
        degrees = []
        for i, k in enumerate(rule.antecedent):
            if k == 0:
                continue
            mf = fis.inputs[i].mfs[abs(k) - 1]
            m = float(evaluate_mf(mf.type, mf.params, xs[i]))
            degrees.append(m if k > 0 else 1.0 - m)
        if rule.connection == 1:
            acc = 1.0
            for m in degrees:
                acc = acc * m if fis.and_method == "prod" else min(acc, m)
        else:
            acc = 0.0
            for m in degrees:
                acc = acc + m - acc * m if fis.or_method == "probor" else max(acc, m)
        fire[r] = acc * rule.weight
    return xs, fire


def reference_aggregate(fis: FIS, fire: np.ndarray, o: int, y: np.ndarray) -> np.ndarray:
    """Aggregated Mamdani output MF of output ``o`` at the points ``y``."""
    agg = np.zeros_like(y)
    for r, rule in enumerate(fis.rules):
        k = rule.consequent[o]
        if k == 0 or fire[r] <= 0:
            continue
        mf = fis.outputs[o].mfs[abs(k) - 1]
        m = evaluate_mf(mf.type, mf.params, y)
        m = m if k > 0 else 1.0 - m
        v = np.minimum(fire[r], m) if fis.imp_method == "min" else fire[r] * m
        agg = np.maximum(agg, v) if fis.agg_method == "max" else agg + v
    return agg


def evaluate_reference(fis: FIS, x: Sequence[float], n_grid: int = 1_000_001,
                       saturate_inputs: bool = True) -> np.ndarray:
    """Outputs by direct evaluation; Mamdani centroid/bisector on a dense grid (~continuous integral)."""
    xs, fire = reference_firing(fis, x, saturate_inputs)
    out = np.zeros(fis.n_outputs)
    for o, var in enumerate(fis.outputs):
        lo, hi = var.range
        if fis.type == "sugeno":
            num = den = 0.0
            for r, rule in enumerate(fis.rules):
                k = rule.consequent[o]
                if k == 0:
                    continue
                p = var.mfs[k - 1].params
                z = p[0] if var.mfs[k - 1].type == "constant" else float(np.dot(p[:-1], xs) + p[-1])
                num += fire[r] * z
                den += fire[r]
            out[o] = num if fis.defuzz_method == "wtsum" else (num / den if den > 0 else 0.5 * (lo + hi))
            continue
        y = np.linspace(lo, hi, n_grid)
        agg = reference_aggregate(fis, fire, o, y)
        out[o] = _reference_defuzz(fis.defuzz_method, y, agg, 0.5 * (lo + hi))
    return out


def _reference_defuzz(method: str, y: np.ndarray, agg: np.ndarray, mid: float) -> float:
    area = np.trapezoid(agg, y)
    if not area > 0:
        return mid
    if method == "centroid":
        return float(np.trapezoid(agg * y, y) / area)
    if method == "bisector":
        seg = 0.5 * (agg[1:] + agg[:-1]) * np.diff(y)
        cum = np.concatenate([[0.0], np.cumsum(seg)])
        g = int(np.searchsorted(cum, 0.5 * area))
        g = min(max(g, 1), len(y) - 1)
        return float(y[g - 1] + (0.5 * area - cum[g - 1]) / seg[g - 1] * (y[g] - y[g - 1]))
    top = agg.max()
    ys = y[agg >= top * (1 - 1e-12)]
    if method == "mom":
        return float(ys.mean())
    if method == "som":
        return float(ys[np.argmin(np.abs(ys))])
    return float(ys[::-1][np.argmax(np.abs(ys[::-1]))])


#: the one-thread FIS kernel under its public name, for compiled callers that hold a CompiledFIS's arrays (the
#: HIL loop's tick kernel); its arguments after ``X, per_row`` are these CompiledFIS attributes, in this order
evaluate_kernel = _kernel
KERNEL_ARRAYS = ("ops", "in_range", "out_mid", "mf_type", "mf_params", "rules", "rule_w", "rule_mu", "out_mu",
                 "blocks", "grid", "sugeno", "rule_curve", "rule_bounds", "rule_mom", "_y1", "_firing1", "_mu", "_xs",
                 "_fire", "_agg", "_cast", "_act", "_order")
