"""Lazy scoring (companion.core.scoring) against full scoring.

Every period of noisy closed-loop runs is planned twice from the same planner state: with the
pruning (candidates whose lower bound exceeds a cost found are never scored) and exhaustively
(every candidate that can be chosen scored). The chosen candidate, the setpoint and every cost
the pruned planner reports must be the exhaustive one's, and each candidate it left unscored
must cost more than the chosen one. The runs cover the defaults (the turn chosen at the held
speed), the paper's literal planner, the unfiltered turns and starts at rest beside a wall, and
the pruning must actually leave candidates unscored.
"""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest

from companion.core import kernels, scoring
from companion.core.config import Params, with_overrides
from companion.core.planner import Planner

FAST = {"estimator.n_particles": 200}


def _checked_plan(monkeypatch, seen):
    plan = Planner.plan

    def checked(self, *args):
        ref = copy.copy(self)  # the same state (the kernels module and the buffers are shared, not copied)
        for name, value in vars(self).items():
            if name not in ("kern", "_terms"):
                setattr(ref, name, copy.deepcopy(value))
        ref.exhaustive = True
        sp_ref, d_ref = plan(ref, *args)
        queries = self.queries
        sp, diag = plan(self, *args)
        assert sp == sp_ref
        assert diag.chosen == d_ref.chosen
        scored = np.isfinite(diag.candidate_cost)
        np.testing.assert_array_equal(diag.candidate_cost[scored], d_ref.candidate_cost[scored])
        left = ~scored & np.isfinite(d_ref.candidate_cost)
        if left.any():
            assert (d_ref.candidate_cost[left] > d_ref.candidate_cost[d_ref.chosen]).all()
        seen["periods"] += 1
        seen["left"] += int(left.sum())
        seen["queries"] += self.queries - queries
        seen["queries_ref"] += ref.queries - queries
        return sp, diag

    monkeypatch.setattr(Planner, "plan", checked)


@pytest.mark.parametrize(
    "make, scenario, seed",
    [
        (lambda: with_overrides(Params(), FAST), "complex", 1),
        (lambda: with_overrides(Params(), FAST), "wall", 2),
        (lambda: with_overrides(Params.paper_literal(), FAST), "ellipse", 3),
        (lambda: with_overrides(Params.unfiltered(), FAST), "rounded-l", 4),
        (lambda: with_overrides(Params(), {**FAST, "planner.distance_quantile": None}), "circle", 5),
    ],
)
def test_pruned_scoring_chooses_what_full_scoring_chooses(monkeypatch, make, scenario, seed):
    from companion.commands.closed_loop import run_episode
    from sim.scenarios import get_scenario

    seen = {"periods": 0, "left": 0, "queries": 0, "queries_ref": 0}
    _checked_plan(monkeypatch, seen)
    res = run_episode(get_scenario(scenario), make(), seed=seed, max_time=9.0, noise=0.1)
    assert res.summary["collisions"] == 0
    assert seen["periods"] > 60, seen
    assert seen["left"] > 0 and seen["queries"] < seen["queries_ref"], seen


def test_pruned_scoring_at_rest_beside_a_wall(monkeypatch):
    """Starts at rest, facing the wall at several headings: the turns in place, the escape and
    the recovery moves are scored lazily too (the plain argmin over the pool)."""
    from dataclasses import replace

    from companion.commands.closed_loop import run_episode
    from sim.scenarios import get_scenario

    seen = {"periods": 0, "left": 0, "queries": 0, "queries_ref": 0}
    _checked_plan(monkeypatch, seen)
    base = get_scenario("wall")
    assert base.start is not None
    for turn in (0.0, 60.0, 120.0):
        spec = replace(base, start=replace(base.start, theta=base.start.theta + math.radians(turn)))
        res = run_episode(spec, with_overrides(Params(), FAST), seed=7, max_time=4.0, noise=0.1)
        assert res.summary["collisions"] == 0
    assert seen["periods"] > 60 and seen["left"] > 0, seen


def test_the_bound_is_below_every_cost():
    """CostEvaluator.bounds is at most the cost scoring gives, for every candidate, after any
    set of positions has been scored (here: random hypotheses and random planned positions)."""
    rng = np.random.default_rng(11)
    params = with_overrides(Params(), {"estimator.n_particles": 500})
    planner = Planner(params)
    n, m = 500, 21
    heading = np.cumsum(rng.uniform(-0.6, 0.6, size=(n, m)), axis=1) + rng.uniform(0, 6.3, size=(n, 1))
    px = np.cumsum(0.2 * np.cos(heading), axis=1) + rng.normal(scale=0.5, size=(n, 1)) + 1.0
    py = np.cumsum(0.2 * np.sin(heading), axis=1) + rng.normal(scale=0.5, size=(n, 1))
    seg = rng.integers(8, 11, size=n).astype(np.int64)
    frac = rng.uniform(size=n)
    from companion.core.planner import HypothesisArrays

    hyp = HypothesisArrays(px, py, seg, frac, np.arange(n), np.ones(n, dtype=np.int64))
    for trial in range(6):
        c = 30
        steps = rng.normal(scale=0.3, size=(c, planner.S, 2))
        if trial % 2:
            steps *= 0.05  # positions close together: the Lipschitz bound bites
        xy = np.concatenate([np.zeros((c, 1, 2)), np.cumsum(steps, axis=1)], axis=1)
        dv = rng.choice([-0.4, -0.2, 0.0, 0.2, 0.4], size=c)
        exact = planner.costs(xy, dv, hyp)
        ev = planner.evaluator(xy, dv, hyp)
        cost = np.full(c, np.inf)
        for first in rng.permutation(c)[:4]:
            mask = np.zeros(c, dtype=np.bool_)
            mask[first] = True
            ev.score(cost, mask)
            rest = np.flatnonzero(~ev.scored)
            assert (ev.bounds(rest) <= exact[rest]).all()
        np.testing.assert_array_equal(cost[ev.scored], exact[ev.scored])


def test_the_buffers_are_allocated_once():
    """The distance matrix and the kernel's scratch are the planner's own, reused every period
    (their addresses do not change over a run), and hold QUERY_ROWS positions."""
    from companion.commands.closed_loop import run_episode
    from sim.scenarios import get_scenario

    params = with_overrides(Params(), FAST)
    seen = []
    plan = Planner.plan

    def watched(self, *args):
        out = plan(self, *args)
        t = self._terms
        seen.append((t.c.ctypes.data, t.prepared.vx.ctypes.data, t.scratch.best.ctypes.data))
        assert t.c.shape == (scoring.QUERY_ROWS, 200) and t.scratch.best.shape[-1] == 2 * scoring.QUERY_ROWS * 256
        return out

    Planner.plan = watched
    try:
        run_episode(get_scenario("simple"), params, seed=0, max_time=3.0)
    finally:
        Planner.plan = plan
    assert len(seen) > 20 and len(set(seen)) == 1


def test_query_buffers_are_sized_for_blocks_and_chunks():
    prep, s = kernels.query_buffers(1000, 21, 64, 2)
    assert prep.vx.shape == (4, 21, 256) and prep.r0.shape == (4, 256)
    assert s.seg.shape == (2, 3, 20, 256) and s.best.shape == (2, 2 * 64 * 256) and s.e_part.shape == (4, 64)


@pytest.mark.parametrize(
    "model, scenario, seed, overrides",
    [
        ("unicycle", "complex", 1, {}),
        ("unicycle", "ellipse", 3, {"planner.distance_quantile": None}),
        ("rover", "wall", 4, {}),  # a car: the backing candidates' progress weights
        ("quad", "rounded-l", 2, {}),
    ],
)
def test_the_compiled_loop_is_its_python_twin(model, scenario, seed, overrides):
    """kernels.score_lazily against CostEvaluator's own loop, from the same planner state every
    period of noisy closed-loop runs: the same setpoint, every candidate's cost (the scored ones
    and which are left at +inf) and the same number of boundary queries."""
    from companion.commands.closed_loop import run_episode
    from sim.scenarios import get_scenario
    from sim.vehicle_models import with_model

    seen = {"periods": 0, "scored": 0}
    plan = Planner.plan

    def twinned(self, *args):
        ref = copy.copy(self)
        for name, value in vars(self).items():
            if name not in ("kern", "_terms"):
                setattr(ref, name, copy.deepcopy(value))
        ref.compiled_scoring = False
        before = self.queries
        sp_ref, d_ref = plan(ref, *args)
        sp, diag = plan(self, *args)
        assert sp == sp_ref
        np.testing.assert_array_equal(diag.candidate_cost, d_ref.candidate_cost)
        assert self.queries - before == ref.queries - before
        seen["periods"] += 1
        seen["scored"] += int(np.isfinite(diag.candidate_cost).sum())
        return sp, diag

    params = with_overrides(Params(), {**FAST, **overrides})
    if model != "unicycle":
        params = with_model(params, model)
    Planner.plan = twinned
    try:
        res = run_episode(get_scenario(scenario), params, seed=seed, max_time=12.0, noise=0.1)
    finally:
        Planner.plan = plan
    assert res.summary["collisions"] == 0
    assert seen["periods"] > 80 and seen["scored"] > seen["periods"], seen


def test_numpy_sum_is_numpys():
    """The compiled loop's cost sums round as numpy's row sums do, for every horizon it takes."""
    rng = np.random.default_rng(3)
    for j in (1, 2, 7, 8, 9, 15, 16, 17, 64, kernels.NUMPY_SUM_MAX):
        a = rng.normal(size=(400, j)) * 10.0 ** rng.integers(-4, 5, size=(400, j))
        got = np.array([kernels._numpy_sum(np.ascontiguousarray(row), j) for row in a])
        np.testing.assert_array_equal(got, a.sum(axis=1))
