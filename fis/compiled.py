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
strongest are skipped unless the resulting centroid shift could exceed 1e-7 of the output range; with
min implication and max aggregation, per 32-point block of the grid a rule whose upper bound cannot beat
the best rule's lower bound is not applied; centroid output samples are float32. ``threads > 1`` splits
long batches over numba threads. ``evaluate`` allocates nothing; ``evaluate_batch`` allocates only its
result unless given ``out=``.
"""

from __future__ import annotations

from collections.abc import Sequence

import numba as nb
import numpy as np

from fis.membership import MF_CODES, evaluate_mf
from fis.model import FIS
from runtime.errors import UsageError

DEFAULT_GRID_POINTS = 1001
#: batches at least this long use the threaded kernel when CompiledFIS(threads > 1)
PARALLEL_MIN_ROWS = 256
#: grid points per block in the min/max aggregation's dominance test
_BLOCK = 32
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
# ops vector layout
_OP_KIND, _OP_AND, _OP_OR, _OP_IMP, _OP_AGG, _OP_DEFUZZ, _OP_SAT = range(7)


@nb.njit(cache=True, inline="always", fastmath=_FAST)
def _mf_value(code: int, p0: float, p1: float, p2: float, p3: float, x: float) -> float:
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
        return min(y1, y2)
    return 0.0


@nb.njit(cache=True, inline="always", fastmath=_FAST)
def _firing(p: int, x: np.ndarray, ops: np.ndarray, in_range: np.ndarray, mf_type: np.ndarray,
            mf_params: np.ndarray, rules: np.ndarray, rule_w: np.ndarray, rule_gauss: np.ndarray, mu: np.ndarray,
            xs: np.ndarray, fire: np.ndarray) -> None:
    """Saturate the inputs into ``xs``, fill ``mu`` (input, MF) and the rule firing strengths.

    For gaussmf, ``mu`` holds the exponent e = (x-c)^2 / (2 sigma^2) (membership exp(-e)): an AND rule
    over plain Gaussians then costs one exp, min_i exp(-e_i) = exp(-max_i e_i), prod = exp(-sum e_i).
    """
    n_in = xs.shape[0]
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
        for k in range(mf_type.shape[2]):
            code = mf_type[p, i, k]
            if code == 0:
                d = (v - mf_params[p, i, k, 1]) * mf_params[p, i, k, 2]  # p2 holds 1/sigma for gaussmf
                mu[i, k] = 0.5 * d * d
            elif code > 0:
                mu[i, k] = _mf_value(code, mf_params[p, i, k, 0], mf_params[p, i, k, 1],
                                     mf_params[p, i, k, 2], mf_params[p, i, k, 3], v)
    and_prod = ops[_OP_AND] == 1
    or_probor = ops[_OP_OR] == 1
    for r in range(rules.shape[1]):
        if rule_gauss[p, r]:
            e = 0.0
            for i in range(n_in):
                k = rules[p, r, i]
                if k != 0:
                    e = e + mu[i, k - 1] if and_prod else max(e, mu[i, k - 1])
            fire[r] = np.exp(-e) * rule_w[p, r]
            continue
        is_and = rules[p, r, n_in + n_out] == 1
        acc = 1.0 if is_and else 0.0
        for i in range(n_in):
            k = rules[p, r, i]
            if k == 0:
                continue
            kk = abs(k) - 1
            m = np.exp(-mu[i, kk]) if mf_type[p, i, kk] == 0 else mu[i, kk]
            if k < 0:
                m = 1.0 - m
            if is_and:
                acc = acc * m if and_prod else min(acc, m)
            else:
                acc = acc + m - acc * m if or_probor else max(acc, m)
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
        # LLVM from vectorizing a loop over range(start, stop) (measured 10x slower)
        start, stop = first * _BLOCK, min(n_grid, (last + 1) * _BLOCK)
        seg = agg[start:stop]
        seg_curve = out_mu[p, o, kk, start:stop]
        for g in range(seg.shape[0]):
            seg[g] = max(seg[g], min(seg_curve[g], wf))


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


@nb.njit(cache=True, inline="always", fastmath=_FAST)
def _row(n: int, p: int, X: np.ndarray, ops: np.ndarray, in_range: np.ndarray, out_mid: np.ndarray,
         mf_type: np.ndarray, mf_params: np.ndarray, rules: np.ndarray, rule_w: np.ndarray, rule_gauss: np.ndarray,
         out_mu: np.ndarray, blocks: np.ndarray, grid: np.ndarray, sugeno: np.ndarray, Y: np.ndarray,
         firing: np.ndarray, keep_firing: bool, mu: np.ndarray, xs: np.ndarray, fire: np.ndarray, agg: np.ndarray,
         cast: np.ndarray, act: np.ndarray) -> None:
    """One input row through FIS p into Y[n] (and firing[n] when keep_firing)."""
    n_in = X.shape[1]
    n_rules = rules.shape[1]
    _firing(p, X[n], ops, in_range, mf_type, mf_params, rules, rule_w, rule_gauss, mu, xs, fire)
    if keep_firing:
        for r in range(n_rules):
            firing[n, r] = fire[r]
    for o in range(Y.shape[1]):
        if ops[_OP_KIND] == 0:
            Y[n, o] = _mamdani_output(p, o, ops, rules, n_in, fire, out_mu, blocks, grid, out_mid, agg, cast, act)
            continue
        num = 0.0
        den = 0.0
        for r in range(n_rules):
            k = rules[p, r, n_in + o]
            if k == 0:
                continue
            z = sugeno[p, o, k - 1, n_in]
            for i in range(n_in):
                z += sugeno[p, o, k - 1, i] * xs[i]
            num += fire[r] * z
            den += fire[r]
        if ops[_OP_DEFUZZ] == 6:
            Y[n, o] = num
        elif den != den:
            Y[n, o] = np.nan
        else:
            Y[n, o] = num / den if den > 0.0 else out_mid[p, o]


@nb.njit(cache=True, nogil=True, fastmath=_FAST)
def _kernel(X: np.ndarray, per_row: bool, ops: np.ndarray, in_range: np.ndarray, out_mid: np.ndarray,
            mf_type: np.ndarray, mf_params: np.ndarray, rules: np.ndarray, rule_w: np.ndarray,
            rule_gauss: np.ndarray, out_mu: np.ndarray, blocks: np.ndarray, grid: np.ndarray, sugeno: np.ndarray,
            Y: np.ndarray, firing: np.ndarray, mu: np.ndarray, xs: np.ndarray, fire: np.ndarray, agg: np.ndarray,
            cast: np.ndarray, act: np.ndarray) -> None:
    """Every row of X (FIS ``p = row`` when per_row, else FIS 0) into Y, one thread; work buffers (T, ...)."""
    keep_firing = firing.shape[0] == X.shape[0]
    for n in range(X.shape[0]):
        _row(n, n if per_row else 0, X, ops, in_range, out_mid, mf_type, mf_params, rules, rule_w, rule_gauss,
             out_mu, blocks, grid, sugeno, Y, firing, keep_firing, mu[0], xs[0], fire[0], agg[0], cast[0], act[0])
    if not keep_firing:
        for r in range(rules.shape[1]):
            firing[0, r] = fire[0, r]


@nb.njit(cache=True, nogil=True, parallel=True, fastmath=_FAST)
def _kernel_parallel(X: np.ndarray, per_row: bool, ops: np.ndarray, in_range: np.ndarray, out_mid: np.ndarray,
                     mf_type: np.ndarray, mf_params: np.ndarray, rules: np.ndarray, rule_w: np.ndarray,
                     rule_gauss: np.ndarray, out_mu: np.ndarray, blocks: np.ndarray, grid: np.ndarray,
                     sugeno: np.ndarray, Y: np.ndarray, firing: np.ndarray, mu: np.ndarray, xs: np.ndarray,
                     fire: np.ndarray, agg: np.ndarray, cast: np.ndarray, act: np.ndarray) -> None:
    """The same row routine, rows split into one contiguous chunk per work buffer (thread)."""
    keep_firing = firing.shape[0] == X.shape[0]
    n_rows = X.shape[0]
    n_chunks = mu.shape[0]
    for t in nb.prange(n_chunks):
        for n in range(t * n_rows // n_chunks, (t + 1) * n_rows // n_chunks):
            _row(n, n if per_row else 0, X, ops, in_range, out_mid, mf_type, mf_params, rules, rule_w, rule_gauss,
                 out_mu, blocks, grid, sugeno, Y, firing, keep_firing, mu[t], xs[t], fire[t], agg[t], cast[t],
                 act[t])
    if not keep_firing:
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
        self.threads = min(int(threads), nb.config.NUMBA_NUM_THREADS)
        self._build(members)
        self._x1 = np.zeros((1, self.n_inputs))
        self._y1 = np.zeros((1, self.n_outputs))
        self._firing1 = np.zeros((1, self.n_rules))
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
        self.mf_type = np.full((n_pop, n_in, n_mf_in), -1, dtype=np.int64)
        self.mf_params = np.zeros((n_pop, n_in, n_mf_in, 4))
        self.rules = np.zeros((n_pop, self.n_rules, n_in + n_out + 1), dtype=np.int64)
        self.rules[:, :, -1] = 1
        self.rule_w = np.zeros((n_pop, self.n_rules))
        self.rule_gauss = np.zeros((n_pop, self.n_rules), dtype=np.bool_)
        # float32 samples halve the centroid's memory traffic (error ~1e-7 relative); the max-based
        # defuzzifiers (bisector, mom, som, lom) keep float64 so ties between rules are not created by rounding
        out_dtype = np.float32 if first.defuzz_method == "centroid" else np.float64
        self.out_mu = np.zeros((n_pop, n_out, n_mf_out if mamdani else 1, n_grid), dtype=out_dtype)
        self.grid = np.zeros((n_pop, n_out, 3, n_grid))
        self.sugeno = np.zeros((n_pop, n_out, 1 if mamdani else n_mf_out, n_in + 1))
        for p, member in enumerate(members):
            self._fill(p, member, mamdani)
        t = self.threads
        self._mu = np.zeros((t, n_in, n_mf_in))
        self._xs = np.zeros((t, n_in))
        self._fire = np.zeros((t, self.n_rules))
        self._agg = np.zeros((t, n_grid), dtype=out_dtype)
        self._cast = np.zeros((t, 1), dtype=out_dtype)
        self.blocks = _block_bounds(self.out_mu)
        # active rules (MF index, firing) in rows 0-1, per-block floor and best rule in rows 2-3
        self._act = np.zeros((t, 4, max(self.n_rules, self.blocks.shape[-1])))

    def _fill(self, p: int, member: FIS, mamdani: bool) -> None:
        n_in = member.n_inputs
        for i, var in enumerate(member.inputs):
            self.in_range[p, i] = var.range
            for k, mf in enumerate(var.mfs):
                self.mf_type[p, i, k] = MF_CODES[mf.type]
                self.mf_params[p, i, k, : len(mf.params)] = mf.params
                if mf.type == "gaussmf":
                    self.mf_params[p, i, k, 2] = 1.0 / mf.params[0]
        for r, rule in enumerate(member.rules):
            self.rules[p, r, :n_in] = rule.antecedent
            self.rules[p, r, n_in:-1] = rule.consequent
            self.rules[p, r, -1] = rule.connection
            self.rule_w[p, r] = rule.weight
            self.rule_gauss[p, r] = rule.connection == 1 and all(
                k >= 0 and (k == 0 or member.inputs[i].mfs[k - 1].type == "gaussmf")
                for i, k in enumerate(rule.antecedent))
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
               self.rule_w, self.rule_gauss, self.out_mu, self.blocks, self.grid, self.sugeno, out, firing, self._mu,
               self._xs, self._fire, self._agg, self._cast, self._act)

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
