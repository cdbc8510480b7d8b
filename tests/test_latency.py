"""The reading-to-setpoint delay in the planner's safety margin (Planner.latency_s).

A late setpoint shrinks every certifying disk by Planner.latency_margin: with a delay the
certified candidates are a subset of those without it (never more), fewer once the margin
bites, and without a delay the plans are exactly those of a planner that never heard of it.
The live service feeds it its running p99 (never in lockstep), the plan message records it and
``replay --verify`` plans with it.
"""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest

from companion.core.config import Params, with_overrides
from companion.core.planner import Planner

FAST = {"estimator.n_particles": 200}


def test_the_margin_grows_with_the_delay_and_the_speed():
    planner = Planner(Params())
    assert planner.latency_margin(0.5) == 0.0  # no delay: no margin
    margins = []
    for lat in (0.005, 0.015, 0.05):
        planner.latency_s = lat
        m = [planner.latency_margin(v) for v in (0.0, 0.3, 0.8)]
        assert m[0] < m[1] < m[2]
        margins.append(m)
        veh, pl = planner.params.vehicle, planner.params.planner
        # at least the distance flown meanwhile at the speed it has, bounded with v_max
        assert m[1] >= lat * 0.3 and planner.latency_margin(5.0) == pytest.approx(m[2])
        # and the heading and speed it can change meanwhile, over the short backup
        h = pl.control_period
        expect = lat * (min(0.3 + veh.accel_max * lat, veh.v_max) + veh.accel_max * (h + veh.v_max / pl.u_sp))
        expect += lat * veh.yaw_rate_max * (veh.v_max * h + veh.v_max**2 / (2 * pl.u_sp))
        assert m[1] == pytest.approx(expect)
    assert all(a < b for a, b in zip(np.array(margins)[:-1].ravel(), np.array(margins)[1:].ravel()))
    planner.latency_s = 0.015
    assert planner.latency_margin(0.3, at_rest=True) > planner.latency_margin(0.3)  # a turn in place first


@pytest.mark.parametrize("scenario, make", [("wall", Params), ("complex", Params), ("ellipse", Params.paper_literal)])
def test_a_delay_certifies_fewer_candidates_never_more(monkeypatch, scenario, make):
    """Every period of a noisy run certified three times from the same planner state, with no
    delay and with 20 ms and 100 ms: each delay's safe candidates (the certified ones) are among
    the undelayed ones' (and the longer delay's among the shorter's), and the margin removes
    some over the run. (The feasible set is not monotone by itself: eq. (8)'s unfiltered turns
    are admitted only when no filtered turn is feasible, planner.yaw_smoothing_fallback.)"""
    from companion.commands.closed_loop import run_episode
    from sim.scenarios import get_scenario

    seen = {"periods": 0, "fewer": 0}
    plan = Planner.plan

    def checked(self, x, y, theta, v, d_meas, est, hyp):
        out = {}
        for lat in (0.0, 0.02, 0.1):
            ref = copy.copy(self)
            for name, value in vars(self).items():
                if name not in ("kern", "_terms"):
                    setattr(ref, name, copy.deepcopy(value))
            ref.latency_s = lat
            s = ref.situation(x, y, theta, v, d_meas, est)
            cand = ref.candidates(s.start.v, s.tangent_heading, s.away_heading, theta, s.safe_radius, s.escape)
            cert = ref.certify(s, cand, ref.rollout(s, cand.acc, cand))
            out[lat] = cert
        for lat in (0.02, 0.1):
            assert not (out[lat].safe & ~out[0.0].safe).any()
        assert not (out[0.1].safe & ~out[0.02].safe).any()
        seen["periods"] += 1
        seen["fewer"] += int(out[0.1].safe.sum() < out[0.0].safe.sum())
        return plan(self, x, y, theta, v, d_meas, est, hyp)

    monkeypatch.setattr(Planner, "plan", checked)
    res = run_episode(get_scenario(scenario), with_overrides(make(), FAST), seed=3, max_time=8.0)
    assert res.summary["collisions"] == 0
    assert seen["periods"] > 40 and seen["fewer"] > 0, seen


def _delayed(monkeypatch, lat: float) -> None:
    """Every controller built from now on plans with a delay of ``lat`` s."""
    from companion.core import controller as ctl

    original = ctl.BoundaryFollower.reset

    def with_delay(self):
        original(self)
        self.planner.latency_s = lat

    monkeypatch.setattr(ctl.BoundaryFollower, "reset", with_delay)


def test_no_delay_leaves_the_disks_and_a_delay_stays_safe(monkeypatch):
    """latency_s = 0 certifies with the reading's own disks (radius d_meas - delta - d0); a run
    planned with a 50 ms margin (its setpoints applied at once, so only the margin acts) keeps
    the true distance above d0."""
    from companion.commands.closed_loop import run_episode
    from companion.core.types import Estimate
    from sim.scenarios import get_scenario

    params = with_overrides(Params(), FAST)
    est = Estimate(0.0, 0.1, -0.2, 0.2, 1.2, 0.05, 0.0, 0.1, 200, 0, False, 1.2, 0.0)
    planner = Planner(params)
    s = planner.situation(0.0, 0.0, 0.0, 0.4, 1.3, est)
    assert s.disks.r[0] == 1.3 - params.estimator.delta_d_meas - params.vehicle.d0 == s.safe_radius
    planner = Planner(params)
    planner.latency_s = 0.05
    s = planner.situation(0.0, 0.0, 0.0, 0.4, 1.3, est)
    assert s.disks.r[0] == pytest.approx(s.safe_radius - planner.latency_margin(0.4))
    _delayed(monkeypatch, 0.05)
    res = run_episode(get_scenario("simple"), params, seed=1, max_time=8.0)
    assert res.summary["collisions"] == 0 and res.summary["min_clearance_m"] >= params.vehicle.d0


def test_replay_verifies_a_run_planned_with_a_delay(tmp_path, monkeypatch):
    """The plan messages record the delay and replay --verify plans with it: a log made with a
    20 ms margin verifies, setpoint for setpoint."""
    from companion.commands.replay import verify
    from tests.test_replay import simulate_log

    with monkeypatch.context() as mp:
        _delayed(mp, 0.02)
        path = simulate_log(tmp_path, "--scenario", "simple", "--particles", "200", "--seed", "2", "--max-time", "3")
    r = verify.verify(path)
    assert r["verified"] and r["setpoints"] >= 25, r["first_divergence"]


def test_the_service_feeds_its_running_p99_and_never_in_lockstep():
    from companion.core.controller import BoundaryFollower
    from companion.mavlink.service import LATENCY_MIN_SAMPLES, CompanionService, ServiceConfig, ServiceStats

    for lockstep in (False, True):
        svc = CompanionService.__new__(CompanionService)
        svc.config = ServiceConfig(lockstep=lockstep)
        svc.controller = BoundaryFollower(with_overrides(Params(), FAST))
        svc.stats = ServiceStats()
        for i in range(LATENCY_MIN_SAMPLES - 1):
            svc.stats.service_latency_ms.add(4.0 + 0.01 * i)
        svc._account_latency()
        assert svc.controller.planner.latency_s == 0.0  # too few samples yet
        svc.stats.service_latency_ms.add(30.0)
        svc._account_latency()
        p99 = svc.stats.service_latency_ms.percentile(99.0)
        assert svc.controller.planner.latency_s == pytest.approx(p99 * 1e-3)
        assert 0.004 < svc.controller.planner.latency_s <= 0.030
    # the hot path calls it only live (ServiceConfig.latency_margin and not lockstep): checked
    # through the config it reads
    assert ServiceConfig().latency_margin and not ServiceConfig(latency_margin=False).latency_margin


def test_the_plan_message_records_the_delay():
    """A plan planned with a delay carries ``latency_s`` (valid against the schema); without a
    delay the message is what it was (no field)."""
    from companion.telemetry.messages import messages_from_step
    from protocols import topics as T
    from tests.test_telemetry import make_step

    m, p, res = make_step(3)
    msgs = dict(messages_from_step("v1", 300, m, p, res, visual=False))
    assert "latency_s" not in msgs["plan"]
    res.plan.latency_s = 0.012
    msgs = dict(messages_from_step("v1", 300, m, p, res, visual=False))
    assert msgs["plan"]["latency_s"] == 0.012
    T.validate("plan", msgs["plan"])
    assert math.isfinite(T.decode(T.encode("plan", msgs["plan"]))["latency_s"])


@pytest.mark.parametrize("name", ["rover", "rover-skid", "quad"])
def test_at_rest_under_a_stop_the_margin_holds_for_a_late_plan_and_is_smaller(name):
    """Held at rest (the last command a stop, its yaw settled): a backup flown L late, the stop
    and the last yaw command held meanwhile, stays within latency_margin(held=True) of the
    backup as planned at every fine step (each vehicle model, turning in place before or not,
    every yaw command at the bound), and that margin is under the one that counts the whole
    horizon. A car does not turn at standstill, so its late backup is the planned one exactly."""
    from companion.core import vehicle as vm
    from sim.vehicle_models import with_model

    params = with_model(with_overrides(Params(), FAST), name)
    veh, pl = params.vehicle, params.planner
    model = vm.model_of(veh)
    h = pl.control_period
    n_fine = vm.fine_steps(h)
    w_cmd_max = vm.yaw_command_max(veh)

    def fly(state, commands, lead=()):
        """Positions (fine step by fine step) of ``commands`` [(v, w) per period], after ``lead``
        fine steps [(v, w)] that are not recorded."""
        st = state.copy()
        out = []
        for v, w in lead:
            st, _ = vm.respond(veh, st, v, w, vm.FINE_DT)
        out.append(st.s[:2].copy())
        for v, w in commands:
            for _ in range(n_fine):
                st, _ = vm.respond(veh, st, v, w, vm.FINE_DT)
                out.append(st.s[:2].copy())
        return np.array(out)

    worst = 0.0
    for w_prev in (-w_cmd_max, 0.0, 0.6 * w_cmd_max):
        state = vm.ModelState.at(model, 1.0, -2.0, 0.7, 0.0)
        for _ in range(40):  # 4 s under the stop: settled
            state, _ = vm.respond(veh, state, 0.0, w_prev, h)
        planner = Planner(params)
        planner._predicted, planner._last_speed, planner._last_cmd_w = state.copy(), 0.0, w_prev
        start, resting, _ = planner._model_start(*state.s[:3], 0.0)
        assert resting and planner._held_at_rest(start, resting)
        for lat_steps in (1, 2, 5):
            lat = lat_steps * vm.FINE_DT
            planner.latency_s = lat
            margin = planner.latency_margin(0.0, True, True, start)
            assert 0.0 < margin < planner.latency_margin(0.0, True)
            for c1 in (0.05, 0.4, veh.v_max):
                for w1 in (-w_cmd_max, 0.0, 0.5, w_cmd_max):
                    for turn_first in (0, 5):
                        speeds = [max(c1 - pl.u_sp * h * j, 0.0) for j in range(planner.S - turn_first)]
                        cmds = [(0.0, w1)] * turn_first + [(v, w1) for v in speeds]
                        planned = fly(state, cmds)
                        late = fly(state, cmds, lead=[(0.0, w_prev)] * lat_steps)
                        gap = float(np.hypot(*(late - planned).T).max())
                        worst = max(worst, gap / margin)
                        assert gap <= margin, (w_prev, lat, c1, w1, turn_first, gap, margin)
    if vm.car_like(veh):
        assert worst == 0.0  # a car does not turn at standstill: the late plan is the plan, L later
    else:
        assert worst > 0.05  # the attack reaches the bound's scale: it is not vacuous
