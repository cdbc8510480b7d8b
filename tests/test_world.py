"""World: exact kinematics with limits, sensor noise and side, truth bookkeeping."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.core.config import VehicleParams
from companion.core.kinematics import advance
from protocols.errors import FieldError
from sim.obstacles import ObstacleSpec, StartPose, parse_obstacle
from sim.sensor import RangeSensor, SensorParams
from sim.shapes import Circle
from sim.world import World

VP = VehicleParams()


def circle_spec(r=3.0, direction="ccw", start=None):
    return ObstacleSpec("c", Circle([0.0, 0.0], r), start, direction)


def test_step_agrees_with_kinematics_and_clips():
    w = World(circle_spec(), VP, SensorParams(), seed=0, start=StartPose(5.0, 0.0, 1.0))
    s0 = w.state
    w.step(0.3, 0.2, 0.1)  # wants 3 m/s^2: clipped to accel_max
    ref = advance(5.0, 0.0, 1.0, 0.0, VP.accel_max, 0.2, 0.1, VP.v_max)
    s = w.state
    assert (s.x, s.y, s.theta, s.v) == pytest.approx(ref, abs=1e-12)
    assert s.t == pytest.approx(0.1) and s.yaw_rate == 0.2 and s0.t == 0.0
    w.step(0.06, 5.0, 0.5)  # reachable speed, yaw rate clipped
    ref2 = advance(*ref, (0.06 - ref[3]) / 0.5, VP.yaw_rate_max, 0.5, VP.v_max)
    assert (w.state.x, w.state.y, w.state.v) == pytest.approx((ref2[0], ref2[1], 0.06), abs=1e-12)
    assert w.state.yaw_rate == VP.yaw_rate_max
    assert -math.pi <= w.state.theta < math.pi


def test_speed_limits_and_bad_commands():
    w = World(circle_spec(), VP, SensorParams(), seed=0, start=StartPose(6.0, 0.0, 0.0))
    for _ in range(40):
        w.step(100.0, -100.0, 0.1)
    assert w.state.v == pytest.approx(VP.v_max) and w.state.yaw_rate == -VP.yaw_rate_max
    before = w.state
    w.step(float("nan"), float("inf"), 0.1)  # NaN speed -> 0 (decelerate), inf yaw rate -> 0
    assert w.state.yaw_rate == 0.0
    assert w.state.v == pytest.approx(VP.v_max - VP.accel_max * 0.1)
    assert w.state.theta == pytest.approx(before.theta)
    for _ in range(30):
        w.step(-5.0, 0.0, 0.1)
    assert w.state.v == 0.0
    with pytest.raises(ValueError):
        w.step(0.1, 0.0, 0.0)
    with pytest.raises(ValueError):
        w.step(0.1, 0.0, float("nan"))


def test_progress_unwraps_over_full_laps_on_a_circle():
    r, R = 3.0, 4.2
    for direction, sign in (("ccw", 1), ("cw", -1)):
        start = StartPose(R, 0.0, math.pi / 2 * sign)
        w = World(circle_spec(r, direction), VP, SensorParams(), seed=1, start=start)
        polar = 0.0
        last = 0.0
        for _ in range(900):  # ~2 laps at 0.8 m/s on a 26 m circle
            w.step(VP.v_max, sign * w.state.v / R, 0.1)
            ang = math.atan2(w.state.y, w.state.x)
            polar += math.remainder(ang - last, 2 * math.pi)
            last = ang
            tr = w.truth()
            assert tr.progress_m == pytest.approx(r * polar * sign, abs=1e-6)
        assert tr.laps > 1.5  # crossed the arc wrap at least once
        assert tr.laps == pytest.approx(tr.progress_m / (2 * math.pi * r))
        assert tr.collisions == 0 and tr.min_clearance > 0.5
    # following ccw around an obstacle whose travel direction is cw counts as negative progress
    w = World(circle_spec(r, "cw"), VP, SensorParams(), seed=1, start=StartPose(R, 0.0, math.pi / 2))
    for _ in range(100):
        w.step(VP.v_max, w.state.v / R, 0.1)
    assert w.truth().progress_m < -5.0


def test_min_clearance_on_sub_steps_and_collisions_counted():
    # drive straight at the circle from 1.2 m: the clearance falls continuously to 0 and below
    w = World(circle_spec(1.0), VP, SensorParams(), seed=0, start=StartPose(2.2, 0.0, math.pi))
    ends = []
    below = 0
    x, y, th, v = 2.2, 0.0, math.pi, 0.0
    for _ in range(40):
        a = min(max((VP.v_max - v) / 0.1, -VP.accel_max), VP.accel_max)
        sub = [advance(x, y, th, v, a, 0.0, 0.1 * k / 10, VP.v_max) for k in range(1, 11)]
        below += any(abs(math.hypot(p[0], p[1]) - 1.0) < VP.d0 for p in sub)
        x, y, th, v = sub[-1]
        w.step(VP.v_max, 0.0, 0.1)
        ends.append(w.truth().distance)
    tr = w.truth()
    assert tr.collisions == below > 0
    # passing through the circle: the true distance at the crossing is ~0, on a sub-step
    assert tr.min_clearance < 0.01 and tr.min_clearance <= min(ends)
    # a tangential pass whose closest approach falls inside a step: from rest at 0.4 m/s^2 the
    # vehicle crosses x = 0 (clearance 0.5 m) after 0.71 s and ends the 1 s step at x = 0.1
    w = World(circle_spec(1.0), VP, SensorParams(), seed=0, start=StartPose(-0.1, -1.5, 0.0))
    w.step(VP.v_max, 0.0, 1.0)
    tr = w.truth()
    assert w.state.x == pytest.approx(0.1)
    assert tr.distance == pytest.approx(math.hypot(0.1, 1.5) - 1.0)
    assert tr.min_clearance == pytest.approx(0.5, abs=1e-5) and tr.min_clearance < tr.distance - 0.003


def test_truth_fields_and_side_convention():
    # circle at the origin, vehicle south of it heading east: the obstacle is on the left
    w = World(circle_spec(1.0), VP, SensorParams(noise_bound=0.0), seed=0, start=StartPose(0.0, -2.0, 0.0))
    tr = w.truth()
    assert (tr.nearest_x, tr.nearest_y, tr.distance) == pytest.approx((0.0, -1.0, 1.0))
    assert tr.arc == pytest.approx(1.5 * math.pi)
    assert tr.side == -1 and w.read_sensor().side == -1
    w2 = World(circle_spec(1.0), VP, SensorParams(noise_bound=0.0), seed=0, start=StartPose(0.0, -2.0, math.pi))
    assert w2.truth().side == 1 and w2.read_sensor().side == 1
    rd = w2.read_sensor()
    assert rd.d_meas == pytest.approx(1.0) and rd.valid and rd.true_distance == pytest.approx(1.0)


def test_world_uses_spec_start_then_default():
    spec = parse_obstacle(
        {"shape": {"type": "circle", "center": [0, 0], "radius": 2}, "start": {"x": 0, "y": -3, "heading_deg": 90}}
    )
    w = World(spec, VP, SensorParams(), seed=0)
    assert (w.state.x, w.state.y, w.state.theta) == pytest.approx((0.0, -3.0, 0.0))
    w = World(circle_spec(2.0, "cw"), VP, SensorParams(), seed=0)
    assert (w.state.x, w.state.y, w.state.theta) == pytest.approx((3.2, 0.0, -math.pi / 2))
    assert w.direction == -1 and w.truth().progress_m == 0.0


def test_sensor_noise_bounded_deterministic_and_clipped():
    ob = Circle([0.0, 0.0], 1.0)
    b = 0.1
    sensor = RangeSensor(SensorParams(noise_bound=b), np.random.default_rng(42))
    err = np.array([sensor.read(0.0, -2.0, 0.0, ob).d_meas - 1.0 for _ in range(4000)])
    assert np.all(np.abs(err) <= b)
    assert err.min() < -0.9 * b and err.max() > 0.9 * b  # uses the whole bound
    again = RangeSensor(SensorParams(noise_bound=b), np.random.default_rng(42))
    assert [again.read(0.0, -2.0, 0.0, ob).d_meas - 1.0 for _ in range(50)] == pytest.approx(list(err[:50]), abs=0)
    # close to the wall the reading is clipped at 0 and invalid below min_distance
    close = RangeSensor(SensorParams(noise_bound=0.2), np.random.default_rng(0))
    rs = [close.read(0.0, -1.02, 0.0, ob) for _ in range(500)]
    assert min(r.d_meas for r in rs) == 0.0
    assert all(r.valid == (r.d_meas >= 0.05) for r in rs)
    far = RangeSensor(SensorParams(noise_bound=0.0, max_distance=5.0), np.random.default_rng(0)).read(
        0.0, -7.0, 0.0, ob
    )
    assert not far.valid and far.d_meas == pytest.approx(6.0)


def test_world_sensor_deterministic_by_seed():
    def readings(seed):
        w = World(circle_spec(), VP, SensorParams(), seed=seed)
        out = []
        for _ in range(30):
            w.step(0.5, 0.1, 0.1)
            out.append(w.read_sensor().d_meas)
        return out

    assert readings(3) == readings(3)
    assert readings(3) != readings(4)


def test_sensor_params_validated():
    with pytest.raises(FieldError, match="sensor.noise_bound"):
        SensorParams(noise_bound=-0.1)
    with pytest.raises(FieldError, match="sensor.max_distance"):
        SensorParams(min_distance=2.0, max_distance=1.0)
