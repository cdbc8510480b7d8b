"""Baselines: sign conventions on a circle both ways, distance held, d_dot estimator, invalid readings."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.commands.closed_loop import run_episode
from companion.core import baselines
from companion.core.config import ConfigError, Params
from companion.core.types import Measurement, Pose
from sim.scenarios import _with_start


def _circle(direction: str, radius: float = 3.0):
    return _with_start(
        {
            "name": f"circle-{direction}",
            "shape": {"type": "circle", "center": [0.0, 0.0], "radius": radius},
            "direction": direction,
        }
    )


class _Patched:
    """run_episode with baseline gains (closed_loop forwards kwargs to pf only)."""

    def __init__(self, monkeypatch):
        from companion.commands import closed_loop

        orig = closed_loop.make_controller

        def mk(name, params, seed, **kw):
            return orig(name, params, seed, **kw) if name == "pf" else baselines.make(name, params, seed=seed, **kw)

        monkeypatch.setattr(closed_loop, "make_controller", mk)


@pytest.mark.parametrize("name", ["sliding-mode", "pid-wall"])
@pytest.mark.parametrize("direction", ["ccw", "cw"])
def test_circle_both_directions_keep_side_and_distance(name, direction, monkeypatch):
    _Patched(monkeypatch)
    spec = _circle(direction)
    res = run_episode(
        spec, Params(), seed=3, controller=name, noise=0.1, controller_kwargs={"speed": 0.5}, stop_on_stall_s=30
    )
    s = res.summary
    assert s["collisions"] == 0
    assert s["laps"] >= 1.0  # progress counts only in the required direction
    rec = res.records[150:]  # after the approach from 1.2 m
    # the obstacle stays on the side the direction needs: ccw -> left (-1), cw -> right (+1)
    want = -1 if direction == "ccw" else 1
    sides = np.array([r.side for r in rec])
    assert np.mean(sides == want) > 0.99
    d = np.array([r.true_distance for r in rec])
    assert abs(np.median(d) - 1.4) < 0.15
    assert d.min() > 1.0 and d.max() < 1.9


def test_defaults_and_unknown_gain():
    p = Params()
    sm = baselines.make("sliding-mode", p)
    assert sm.gains.speed == baselines.DEFAULT_SPEED["sliding-mode"]
    assert sm.mu < sm.gains.speed  # the published condition mu = gamma delta < v
    assert sm.d_target == p.planner.d_des
    with pytest.raises(ConfigError):
        baselines.make("pid-wall", p, kp_typo=1.0)
    with pytest.raises(ConfigError):
        baselines.make("bogus", p)
    with pytest.raises(ConfigError):
        baselines.make("sliding-mode", p, speed=2.0)


@pytest.mark.parametrize("slope", [-0.5, 0.0, 0.3])
def test_rate_estimator_on_noisy_ramps(slope):
    rng = np.random.default_rng(7)
    est = baselines.DistanceRate(window=8, period=0.1)
    errs, vals = [], []
    for k in range(400):
        t = 0.1 * k
        truth = 2.0 + slope * t
        est.add(t, truth + rng.uniform(-0.1, 0.1))
        if k >= 8:
            errs.append(est.rate - slope)
            vals.append(est.value - truth)
    errs, vals = np.array(errs), np.array(vals)
    # unbiased on a ramp; spread as the docstring's formula: 0.058 / (0.1 * sqrt(42)) = 0.089 m/s
    assert abs(errs.mean()) < 0.02
    assert 0.06 < errs.std() < 0.12
    assert abs(vals.mean()) < 0.01 and vals.std() < 0.05


def test_rate_estimator_exact_without_noise_and_gaps():
    est = baselines.DistanceRate(window=5, period=0.1)
    assert est.rate == 0.0
    est.add(0.0, 1.0)
    assert est.rate == 0.0 and est.value == 1.0
    for k in range(1, 6):
        est.add(0.1 * k, 1.0 + 0.2 * 0.1 * k)
    assert est.rate == pytest.approx(0.2)
    est.add(0.5, 5.0)  # repeated stamp replaces, no division by zero
    assert math.isfinite(est.rate)
    est.add(10.0, 3.0)  # a gap restarts the fit
    assert est.rate == 0.0 and est.value == 3.0


def test_sliding_mode_sign_and_invalid_reading():
    p = Params()  # ccw: obstacle on the left
    sm = baselines.make("sliding-mode", p, speed=0.5)
    pose = Pose(0.0, 0.0, 0.0, 0.0, 0.5)
    # too far and receding: turn toward the obstacle (left, CCW, u > 0)
    for k in range(5):
        res = sm.step(Measurement(0.1 * k, 3.0 + 0.05 * k, -1), pose)
    assert res.setpoint.yaw_rate == pytest.approx(p.vehicle.yaw_rate_max)
    # too close and approaching: turn away (right)
    sm = baselines.make("sliding-mode", p, speed=0.5)
    for k in range(5):
        res = sm.step(Measurement(0.1 * k, 0.8 - 0.05 * k, -1), pose)
    assert res.setpoint.yaw_rate == pytest.approx(-p.vehicle.yaw_rate_max)
    # the speed ramps by at most accel_max per period
    assert res.setpoint.v == pytest.approx(0.5)
    sm2 = baselines.make("sliding-mode", p, speed=0.8)
    assert sm2.step(Measurement(0.0, 1.4, -1), Pose(0, 0, 0, 0, 0.0)).setpoint.v == pytest.approx(0.04)
    # invalid: stop (ramped), no turn
    res = sm.step(Measurement(1.0, math.nan, -1, False), pose)
    assert res.status == "invalid_measurement"
    assert res.setpoint.yaw_rate == 0.0 and res.setpoint.v == pytest.approx(0.46)


def test_pid_uses_measured_side_and_antiwindup():
    p = Params()
    pid = baselines.make("pid-wall", p, speed=0.5)
    pose = Pose(0.0, 0.0, 0.0, 0.0, 0.5)
    r_right = pid.step(Measurement(0.0, 3.0, +1), pose)
    assert r_right.setpoint.yaw_rate < 0  # too far, obstacle on the right: turn clockwise toward it
    pid = baselines.make("pid-wall", p, speed=0.5)
    r_left = pid.step(Measurement(0.0, 3.0, -1), pose)
    assert r_left.setpoint.yaw_rate > 0
    # saturated for a long time: the integral does not wind up
    for k in range(1, 500):
        pid.step(Measurement(0.1 * k, 5.0, -1), pose)
    assert abs(pid.gains.ki * pid.integral) <= pid.gains.i_max + 1e-12
    assert pid.integral == 0.0  # conditional integration: never integrated while saturated
