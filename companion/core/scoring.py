"""Eq. (4) evaluated lazily: only the candidates that can still be the cheapest are scored.

The planner needs the cheapest feasible candidate (first index among equal costs, as
``np.argmin``), not every candidate's cost. Scoring one planned position costs one boundary
query per distinct hypothesis, so :class:`CostEvaluator` scores candidates in rounds, best
first, and stops as soon as every candidate not yet scored has a lower bound on its cost above
the cheapest cost found: such a candidate cannot be the cheapest, so it is never scored and its
cost stays +inf. The choice is the one full scoring makes, and so is the cost of every
candidate scored (tests/test_scoring.py checks both on noisy closed-loop runs).

With the compiled kernels the loop runs as one call, :func:`kernels.score_lazily`; the class's
own loop in Python (``Planner.compiled_scoring = False``, and the numpy backend) is its twin,
step for step (tests/test_scoring.py compares the two: every cost, every period).

Calling convention: one evaluator per control period, built from the positions eq. (4) sums
over, ``pts`` (C, j_max, 2) (the ends of the planning steps), the first-step speed changes
(C,) and the hypotheses; :meth:`CostEvaluator.cheapest` fills a cost array (C,) in place.

Why each piece is exact (companion/DESIGN.md §10):

- A position's terms (mean progress, distance statistic) do not depend on which other positions
  share the kernel call (each query point is computed on its own, the mean progress summed in
  the same order), and a candidate's cost is the same 7-term sum ``values[rows].sum(axis=1)``
  whatever rows are gathered with it. So scoring a subset, in any number of calls, gives each
  candidate the cost that scoring all of them gives.
- The bound on a position p not yet scored (eq. 4's term ``-P(p) + D(p)``):
  ``D(p) >= D(p') - gamma1 * (|p - p'| + eps)`` for every scored p', and ``D(p) >= D_floor``;
  ``-P(p) >= -P_max``. Both parts are shown at :meth:`CostEvaluator._bound_from` and
  :meth:`CostEvaluator._progress_ceiling`. A candidate's bound is the sum of its positions'
  (the scored ones' exact values, the others' bounds) minus the speed reward, less a margin for
  the rounding of that sum; it is at most the cost that scoring would give.
- Pruning: a candidate whose bound exceeds the cheapest scored cost C* (strictly) costs more
  than C*, so it is neither the minimum nor tied with it; every candidate that can be the
  first minimum is scored, so ``argmin`` over the costs is the full-scoring argmin.
"""

from __future__ import annotations

import math
import time
from typing import TYPE_CHECKING, Any

import numpy as np

from companion.core import kernels

if TYPE_CHECKING:
    from companion.core.types import HypothesisArrays

# positions per kernel call, at most: the (K, U) distance matrix is preallocated at this height
QUERY_ROWS = 64
# candidates scored per round after the seeds, the lowest bound first: one at a time scores the
# fewest positions (each round also costs a kernel call, about one position at 5000 particles)
ROUND = 1
# float32 rounding of a distance relative to the coordinates' reach L (m): a computed distance is
# within ~70 u L of the exact distance to the (rounded) polyline, u = 2^-24; 2^-14 (L + 1) m holds
# it with a factor of more than 10 (companion/DESIGN.md §10)
_EPS_PER_M = 2.0**-14
# rounding of a 7-term float64 cost sum and of the progress ceiling (both far below 1e-9)
_SUM_MARGIN = 1e-6
_NO_WEIGHTS = np.empty(0)  # score_lazily's "every progress weight 1"


class PointTerms:
    """The boundary queries' outputs and working memory for up to QUERY_ROWS positions and
    ``n`` hypotheses of ``m`` points: the (QUERY_ROWS, n) distance matrix, the per-position
    terms, the hypotheses' layout (laid out once per period, read by every query of it) and
    the kernel's scratch, allocated once per planner and reused every period (reallocated only
    for a larger particle count)."""

    def __init__(self, n: int, m: int):
        self.n, self.m = -1, m
        self.ensure(n)

    def ensure(self, n: int) -> None:
        if n <= self.n:
            return
        self.n = n
        self.c = np.empty((QUERY_ROWS, max(n, 1)), dtype=np.float32)
        self.progress = np.empty(QUERY_ROWS)
        self.dist = np.empty(QUERY_ROWS)
        self.bounds = np.empty(2)
        self.prepared, self.scratch = kernels.query_buffers(n, self.m, QUERY_ROWS, _chunks())


def _chunks() -> int:
    """The kernels' parallel chunks: one per thread of numba's pool (its size, which the
    threads in use never exceed)."""
    import numba

    return int(numba.config.NUMBA_NUM_THREADS)  # type: ignore[attr-defined]


class CostEvaluator:
    """Eq. (4) of one period's candidates, scored on demand.

    pts      : (C, J, 2) positions each candidate's cost sums over (J = j_max), m, map frame.
    first_dv : (C,) first-step speed changes (m/s).
    origin   : the vehicle (every candidate's start): the queries' local origin.
    progress_weight : (C,) >= 0, the weight of each candidate's progress term (eq. 4 has 1;
               planner.reverse_recovers gives a car's backing candidates 0), or None (all 1).
    extra_cost : (C,) added to each candidate's cost (planner.reverse_recovers' heading term), or None.
    """

    def __init__(
        self,
        planner: Any,
        pts: np.ndarray,
        first_dv: np.ndarray,
        hyp: HypothesisArrays,
        origin: tuple[float, float],
        terms: PointTerms,
        progress_weight: np.ndarray | None = None,
        extra_cost: np.ndarray | None = None,
    ):
        self.planner = planner
        pl = planner.params.planner
        self.gamma1 = pl.gamma1
        c, j, _ = pts.shape
        # distinct positions (a trajectory at rest repeats its last one); as complex numbers the
        # sort is the same lexicographic (x, y) order as np.unique(axis=0), several times faster
        flat = np.ascontiguousarray(pts).reshape(-1, 2).view(np.complex128).reshape(-1)
        self.uniq, inverse = np.unique(flat, return_inverse=True)
        self.rows = inverse.reshape(c, j)  # (C, J) each candidate's positions among the distinct ones
        self.ux, self.uy = np.ascontiguousarray(self.uniq.real), np.ascontiguousarray(self.uniq.imag)
        self.reward = pl.gamma2 * first_dv / pl.dt_plan  # eq. (4)'s speed term, subtracted
        if extra_cost is not None:
            self.reward = self.reward - extra_cost  # exact per candidate, so the bounds hold as they are
        k = self.uniq.shape[0]
        self.value = np.zeros(k)  # -P(p) + D(p) of the scored positions
        self.known = np.zeros(k, dtype=np.bool_)
        self.scored = np.zeros(c, dtype=np.bool_)
        self.lower = np.full(k, -np.inf)  # bound on D(p) from the scored positions
        self.dterm = np.zeros(k)  # D(p) of the scored positions
        self.prog = np.zeros(k)  # P(p) of the scored positions
        self.pw = None if progress_weight is None else np.asarray(progress_weight, dtype=float)
        self.hyp = hyp
        self.origin = origin
        self.terms = terms
        n = hyp.px.shape[0]
        self.n = n
        rep = hyp.representatives
        if rep.size == n:
            self.distinct = kernels.Distinct(hyp.px, hyp.py, hyp.seg, hyp.frac, hyp.counts)
        else:
            self.distinct = kernels.Distinct(hyp.px[rep], hyp.py[rep], hyp.seg[rep], hyp.frac[rep], hyp.counts)
        terms.ensure(rep.size)
        if pl.distance_quantile is not None:
            self.stat = kernels.DistanceStatistic(
                kernels.DIST_QUANTILE, min(int(pl.distance_quantile * (n - 1)), n - 1), pl.d_des
            )
        else:
            mode = kernels.DIST_MIN_MEAN if pl.distance_cost == "paper" else kernels.DIST_ABS_MEAN
            self.stat = kernels.DistanceStatistic(mode, -1, pl.d_des)
        # the lowest value the distance term can take: 0 for |c - d_des|, -gamma1 d_des for
        # -gamma1 min(c, d_des) (c >= 0)
        self.d_floor = -pl.gamma1 * pl.d_des if pl.distance_cost == "paper" else 0.0
        self.reach = float(np.abs(self.uniq - complex(*origin)).max()) if k else 0.0
        self.gap: np.ndarray | None = None  # (K, K) distances between the positions, when first needed
        self.prepared: kernels.PreparedHypotheses | None = None  # laid out before the first query or bound
        self.eps = math.inf  # set then (the layout measures the polylines' reach)
        self.p_max = math.inf
        # the loop compiled (kernels.score_lazily) with the compiled kernels; False: this class's own
        # (also for a horizon longer than the sums the kernel repeats numpy's rounding of)
        self.compiled = planner.kern is kernels and planner.compiled_scoring and j <= kernels.NUMPY_SUM_MAX

    # -----------------------------------------------------------------------------------------

    def cheapest(self, cost: np.ndarray, members: np.ndarray, seeds: np.ndarray, exhaustive: bool = False) -> None:
        """Score, into ``cost`` (C,), the candidates in ``seeds`` and every candidate in
        ``members`` (both (C,) bool) that can be the cheapest member: ``argmin`` over the
        members' costs then equals full scoring's; the others keep their entry (+inf).
        ``exhaustive``: score every member (the reference the tests compare with).

        With the compiled kernels the whole loop runs in :func:`kernels.score_lazily`; this
        method's own loop (``self.compiled = False``, and the numpy backend) is its twin."""
        self._prepare()
        if self.compiled:
            self._cheapest_compiled(cost, members, seeds, exhaustive)
            return
        if exhaustive:
            self.score(cost, (members | seeds) & ~self.scored)
            return
        self.score(cost, seeds & ~self.scored)
        while True:
            rest = members & ~self.scored
            if not rest.any():
                return
            done = members & self.scored
            idx = np.flatnonzero(rest)
            bound = self.bounds(idx)
            if done.any():
                best = cost[done].min()
                keep = bound <= best
                idx, bound = idx[keep], bound[keep]
                if idx.size == 0:
                    return
            pick = idx[np.argsort(bound, kind="stable")[:ROUND]]
            mask = np.zeros_like(rest)
            mask[pick] = True
            self.score(cost, mask)

    def _cheapest_compiled(self, cost: np.ndarray, members: np.ndarray, seeds: np.ndarray, exhaustive: bool) -> None:
        planner, terms = self.planner, self.terms
        pl = planner.params.planner
        state = kernels.LazyCosts(
            self.ux,
            self.uy,
            self.rows,
            self.reward,
            self.pw if self.pw is not None else _NO_WEIGHTS,
            self.value,
            self.known,
            self.lower,
            self.dterm,
            self.prog,
            self.scored,
        )
        numbers = kernels.LazyTerms(
            float(self.gamma1),
            float(pl.d_des),
            int(pl.distance_cost == "paper"),
            float(self.d_floor),
            float(self.eps),
            float(self.p_max),
            float(planner.params.estimator.d_step),
            _SUM_MARGIN,
            float(self.origin[0]),
            float(self.origin[1]),
        )
        assert self.prepared is not None  # (cheapest laid the hypotheses out)
        t0 = time.perf_counter()
        queries = kernels.LazyQueries(
            self.prepared, self.distinct.weight, self.stat, terms.c, terms.progress, terms.dist, terms.scratch
        )
        queried = kernels.score_lazily(state, numbers, cost, members, seeds, bool(exhaustive), queries)
        planner.query_seconds += time.perf_counter() - t0
        planner.queries += queried * self.distinct.px.shape[0]

    def score(self, cost: np.ndarray, mask: np.ndarray) -> None:
        """Exact eq. (4) of the candidates in ``mask`` into ``cost``."""
        if not mask.any():
            return
        self._prepare()
        rows = self.rows[mask]
        need = np.unique(rows)
        self._evaluate(need[~self.known[need]])
        # the same gather-then-sum as scoring every candidate at once: each row's sum is its own
        if self.pw is None:
            cost[mask] = self.value[rows].sum(axis=1) - self.reward[mask]
        else:  # D - w P per position (w = 1: the same float sum as -P + D)
            cost[mask] = (self.dterm[rows] - self.pw[mask][:, None] * self.prog[rows]).sum(axis=1) - self.reward[mask]
        self.scored |= mask

    def bounds(self, idx: np.ndarray) -> np.ndarray:
        """A lower bound on the cost of each candidate in ``idx`` (not yet scored), at most the
        cost that scoring gives it."""
        if self.pw is None:
            point = np.where(self.known, self.value, np.maximum(self.lower, self.d_floor) - self.p_max)
            total = point[self.rows[idx]].sum(axis=1) - self.reward[idx]
        else:  # -w P >= -w P_max for w >= 0
            d_part = np.where(self.known, self.dterm, np.maximum(self.lower, self.d_floor))
            p_part = np.where(self.known, self.prog, self.p_max)
            rows = self.rows[idx]
            w = self.pw[idx][:, None]
            # (w = 0 adds nothing, also where no position is scored yet and P_max is still +inf)
            p_term = np.multiply(w, p_part[rows], out=np.zeros(rows.shape), where=w > 0.0)
            total = (d_part[rows] - p_term).sum(axis=1) - self.reward[idx]
        return total - _SUM_MARGIN * (1.0 + np.abs(total))

    # -----------------------------------------------------------------------------------------

    def _evaluate(self, which: np.ndarray) -> None:
        """Boundary queries of the distinct positions ``which`` (indices), QUERY_ROWS per call."""
        for lo in range(0, which.size, QUERY_ROWS):
            part = which[lo : lo + QUERY_ROWS]
            self._query(part)
            self._bound_from(part)

    def _prepare(self) -> None:
        """Lay the hypotheses out for every query of the period (once, before the first query
        or bound: the layout gives the queries' rounding eps and the progress ceiling)."""
        if self.prepared is not None:
            return
        planner, terms = self.planner, self.terms
        t0 = time.perf_counter()
        planner.kern.prepare_queries(self.distinct, self.origin[0], self.origin[1], terms.prepared, terms.bounds)
        planner.query_seconds += time.perf_counter() - t0
        self.prepared = terms.prepared._replace(n=self.distinct.px.shape[0])
        self.eps = _EPS_PER_M * (max(float(terms.bounds[0]), self.reach) + 1.0)
        self.p_max = self._progress_ceiling(float(terms.bounds[1]))

    def _query(self, part: np.ndarray) -> None:
        planner, terms = self.planner, self.terms
        pl = planner.params.planner
        k = part.size
        u = self.distinct.px.shape[0]
        c = terms.c[:k, :u]
        progress, dist = terms.progress[:k], terms.dist[:k]
        pts = self.uniq[part]
        queries = kernels.Queries(
            np.ascontiguousarray(pts.real), np.ascontiguousarray(pts.imag), self.origin[0], self.origin[1]
        )
        t0 = time.perf_counter()
        planner.kern.boundary_queries(
            self.prepared, planner.params.estimator.d_step, queries, c, progress, terms.scratch
        )
        planner.query_seconds += time.perf_counter() - t0
        planner.queries += k * u
        planner.kern.query_statistics(c, self.distinct.weight, self.stat, dist)
        if self.stat.mode == kernels.DIST_QUANTILE:
            dist_term = (
                -pl.gamma1 * np.minimum(dist, pl.d_des)
                if pl.distance_cost == "paper"
                else pl.gamma1 * np.abs(dist - pl.d_des)
            )
        else:
            dist_term = (-pl.gamma1 if self.stat.mode == kernels.DIST_MIN_MEAN else pl.gamma1) * dist
        self.value[part] = -progress + dist_term
        self.dterm[part] = dist_term
        self.prog[part] = progress
        self.known[part] = True

    def _bound_from(self, part: np.ndarray) -> None:
        """Tighten the bound on D at every position with the scored positions ``part``.

        D(p) = gamma1 * g(s(p)) with s the distance statistic over the particles (a quantile
        or a mean of c_i(p), or of min(c_i, d_des)) and g 1-Lipschitz (|s - d_des|, -min(s, d_des)
        or +-s). Each c_i is a distance to a fixed set, the polyline as the kernel rounds it
        (its vertices, edges and their float32 rounding are the same for every query), so it
        is 1-Lipschitz in p; a quantile or a mean of 1-Lipschitz functions is 1-Lipschitz (in
        the sup norm of the values). The computed c_i differs from that exact distance by the
        float32 rounding of the query point and of the arithmetic, well below eps (see
        _EPS_PER_M). Hence |D(p) - D(p')| <= gamma1 (|p - p'| + eps)."""
        if part.size == 0:
            return
        if self.gap is None:
            # (np.hypot: the same rounding as the compiled loop's math.hypot; numpy's complex abs differs)
            self.gap = self.gamma1 * (
                np.hypot(self.ux[:, None] - self.ux[None, :], self.uy[:, None] - self.uy[None, :]) + self.eps
            )
        from_part = (self.dterm[part] - self.gap[:, part]).max(axis=1)
        np.maximum(self.lower, from_part, out=self.lower)

    def _progress_ceiling(self, mean_r0: float) -> float:
        """P_max >= the mean progress at any position: particle i's term is
        w_i (r_i(p) - r0_i) d_step with r_i(p) (segment + fraction) at most M - 1, the end of
        its polyline, so the mean is at most d_step (M - 1 - mean r0). The kernel's float
        arithmetic is monotone in r_i(p) and its sum differs from the exact one by far less
        than the margin."""
        m = self.hyp.px.shape[1]
        return self.planner.params.estimator.d_step * ((m - 1) - mean_r0) + _SUM_MARGIN
