"""The vehicle model (companion.core.vehicle) that the planner and the built-in SITL share: the
unicycle unchanged, each lagged model's response (delays, lags, the yaw gain and steering lock,
the course's lag), the SITL's step and the planner's rollout equal bit for bit, the compiled
rollout equal to its twin, and the planner's own prediction equal to the world it flies in."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from companion.core import kernels, reference
from companion.core import vehicle as vm
from companion.core.config import ConfigError, Params, VehicleParams, from_dict, with_overrides, without_retired
from companion.core.kinematics import advance
from sim import vehicle_models as models

LAGGED = ["rover", "rover-skid", "quad"]


def _commands(seed: int, n: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    v = np.clip(np.cumsum(rng.normal(0.0, 0.08, n)) + 0.3, 0.0, 0.8)
    v[-8:] = 0.0
    w = np.repeat(rng.uniform(-1.0, 1.0, (n + 4) // 5), 5)[:n]
    return v, w


def test_the_default_vehicle_is_the_ideal_unicycle():
    vp = VehicleParams()
    assert vm.is_ideal(vp) and not vm.car_like(vp)
    assert vm.is_ideal(replace(vp, decel_max=vp.accel_max, rest_speed=0.03, tracking_error_m=0.05))
    for name in LAGGED:
        assert not vm.is_ideal(models.get_model(name))
    assert vm.car_like(models.ROVER) and not vm.car_like(models.ROVER_SKID) and not vm.car_like(models.QUAD)


def test_the_unicycle_steps_as_eq_1_in_closed_form():
    vp = VehicleParams()
    st = vm.ModelState.at(vm.model_of(vp), 1.0, -2.0, 0.4, 0.3)
    new, pts = vm.respond(vp, st, 0.9, -3.0, 0.1)  # speed and yaw rate clipped, accel limited
    a = min(max((0.8 - 0.3) / 0.1, -0.4), 0.4)
    want = advance(1.0, -2.0, 0.4, 0.3, a, -0.8, 0.1, 0.8)
    assert tuple(new.s[:4]) == tuple(want) and new.s[vm.W] == -0.8
    assert pts.shape == (vm.IDEAL_SUBSTEPS, 2) and tuple(pts[-1]) == tuple(want[:2])


@pytest.mark.parametrize("name", LAGGED)
def test_the_sitl_step_and_the_planners_rollout_are_the_same_arithmetic(name):
    """respond() period by period (what sim.world steps) and rollout_model (what the planner
    rolls out), from a state with commands in flight: the same positions, bit for bit; the
    compiled kernel equals its numpy twin, with and without the yaw compensation."""
    vp = models.get_model(name)
    model = vm.model_of(vp)
    st = vm.ModelState.at(model, 0.5, 1.5, -2.0, 0.0)
    for v, w in zip(*_commands(1, 6)):  # commands in flight, a yaw rate and a reference under way
        st, _ = vm.respond(vp, st, v, w, 0.1)
    cv, cw = _commands(2, 40)
    world = st
    xy = []
    for v, w in zip(cv, cw):
        world, pts = vm.respond(vp, world, v, w, 0.1)
        xy.append(world.s[:2].copy())
        assert np.array_equal(pts[-1], world.s[:2])
    start = vm.ModelStart(st.s.copy(), st.qv.copy(), st.qw.copy())
    m = vm.fine_steps(0.1)
    outs = []
    for compensate in (False, True):
        for kern in (kernels, reference):
            out, uw = kernels.empty_paths(1, 40), np.empty((1, 40))
            plan = vm.ModelPlan(cv[None], cw[None], np.array([0]), compensate)
            kern.rollout_model(start, model, plan, m, np.empty((1, 401)), out, uw)
            outs.append((out, uw))
    (a, ua), (b, ub), (c, uc), (d, ud) = outs
    np.testing.assert_array_equal(a.xy[0, 1:], np.array(xy))
    np.testing.assert_array_equal(ua[0], cw)
    for x, y in ((a, b), (c, d)):
        for f in ("xy", "seg_len", "v", "theta"):
            np.testing.assert_array_equal(getattr(x, f), getattr(y, f))
    np.testing.assert_array_equal(uc, ud)


def _steady(vp: VehicleParams, v_cmd: float, w_cmd: float, seconds: float = 6.0):
    st = vm.ModelState.at(vm.model_of(vp), 0.0, 0.0, 0.0, 0.0)
    for _ in range(int(round(seconds / 0.1))):
        st, _ = vm.respond(vp, st, v_cmd, w_cmd, 0.1)
    return st


def test_the_ackermann_rover_steers_like_a_curvature_command_and_does_not_turn_at_standstill():
    vp = models.ROVER
    assert _steady(vp, 0.0, 0.8).s[vm.W] == 0.0  # no turn at standstill
    for v in (0.3, 0.6):  # yaw rate = command * v / 1 m/s, within the steering lock v / 0.9 m
        st = _steady(vp, v, 0.8)
        assert st.s[vm.V] == pytest.approx(v, abs=1e-6)
        assert st.s[vm.W] == pytest.approx(0.8 * v / vp.yaw_gain_speed, rel=1e-6)
    st = _steady(vp, 0.3, 5.0)  # commanded past the lock: it turns at the lock
    assert st.s[vm.W] == pytest.approx(0.3 / vp.turn_radius_min, rel=1e-6)
    assert vm.yaw_command_max(vp) == pytest.approx(1.0 / 0.9)


def test_a_skid_rover_and_the_quad_turn_on_the_spot():
    for vp in (models.ROVER_SKID, models.QUAD):
        assert _steady(vp, 0.0, 0.8).s[vm.W] == pytest.approx(0.8, rel=1e-9)


@pytest.mark.parametrize("name", LAGGED)
def test_delays_are_whole_fine_steps_and_the_lags_are_first_order(name):
    vp = models.get_model(name)
    model = vm.model_of(vp)
    st = vm.ModelState.at(model, 0.0, 0.0, 0.0, 0.0)
    out = np.empty((100, 10))
    s = st.s.copy()
    vm.respond_fine(model, s, (st.qv.copy(), st.qw.copy()), (0.05, 0.4), np.zeros((100, 2)), out)
    first_v = int(np.argmax(out[:, vm.V] > 0))
    first_w = int(np.argmax(out[:, vm.W] > 0))
    # a car turns only once it moves
    assert first_v == model.speed_delay
    assert first_w == max(model.yaw_delay, model.speed_delay if vm.car_like(vp) else 0)
    assert model.speed_delay == round(vp.speed_delay_s / vm.FINE_DT)
    # after the delay the yaw rate closes (1 - alpha) of the gap per fine step (0.05 m/s: no ramp limit)
    w = out[first_w:, vm.W]
    gap = 0.4 * vm.yaw_gain(model, 0.05) - w
    if vp.yaw_gain_speed == 0:
        np.testing.assert_allclose(gap[6:9] / gap[5:8], 1.0 - model.yaw_alpha, rtol=1e-9)


def test_the_quads_motion_trails_its_heading_in_a_turn():
    """course_tau_s: at 0.8 m/s and 0.8 rad/s the direction of motion lags the heading by about
    w tau_c, so the speed across the heading is v sin(w tau_c): ArduCopter's 0.32 m/s in its steady turns."""
    st = _steady(models.QUAD, 0.8, 0.8, 10.0)
    lag = vm._wrap(st.s[vm.THETA] - st.s[vm.COURSE])
    alpha = vm.model_of(models.QUAD).course_alpha  # the discrete lag's steady state: w dt (1 / alpha - 1)
    assert lag == pytest.approx(0.8 * vm.FINE_DT * (1.0 / alpha - 1.0), rel=1e-6)
    assert lag == pytest.approx(0.8 * models.QUAD.course_tau_s, rel=0.03)
    assert 0.8 * math.sin(lag) == pytest.approx(0.32, abs=0.02)  # ArduCopter: 0.32 m/s across the heading
    assert vm.odometry_speed(0.8, st.s[vm.THETA], st.s[vm.COURSE]) < 0.8


def test_a_lagged_model_steps_only_whole_fine_steps():
    with pytest.raises(ValueError, match="whole multiples"):
        vm.respond(models.QUAD, vm.ModelState.at(vm.model_of(models.QUAD), 0, 0, 0), 0.3, 0.0, 0.05 + 0.003)


@pytest.mark.parametrize(
    "key,value,rule",
    [
        ("vehicle.yaw_delay_s", -0.1, ">= 0"),
        ("vehicle.speed_delay_s", 1.5, "<= 1.0"),
        ("vehicle.course_tau_s", float("nan"), "finite"),
        ("vehicle.yaw_gain_speed", 1.0, "turn_radius_min"),
        ("vehicle.rest_speed", 0.9, "v_max"),
        ("vehicle.tracking_error_m", -0.01, ">= 0"),
        ("vehicle.decel_max", 0.3, None),  # below u_sp: planner.u_sp is named
    ],
)
def test_the_models_fields_are_validated(key, value, rule):
    with pytest.raises(ConfigError) as exc:
        with_overrides(Params(), {key: value})
    if rule is None:
        assert exc.value.field == "planner.u_sp"
    else:
        assert exc.value.field == key and rule in str(exc.value)


def test_rest_speed_moved_from_the_planner_to_the_vehicle():
    """A recording made before the move replays with its value in the new place; a TOML file
    that names the old place is told where it went."""
    recorded = Params.paper_literal().to_dict()
    del recorded["vehicle"]["rest_speed"]
    recorded["planner"]["rest_speed"] = 0.05
    p = from_dict(without_retired(recorded), Params.paper_literal())
    assert p.vehicle.rest_speed == 0.05
    with pytest.raises(ConfigError, match="moved to vehicle.rest_speed"):
        with_overrides(Params(), {"planner.rest_speed": 0.05})


def test_identifys_keys_are_the_models_fields():
    from companion.core.identify import VEHICLE_KEYS

    model_keys = {f for f in VehicleParams.__dataclass_fields__} - {"d0", "tracking_error_m"}
    assert set(VEHICLE_KEYS) == model_keys


@pytest.mark.parametrize("name", LAGGED)
def test_the_planners_prediction_is_the_world_it_flies_in(name):
    """Closed loop on the built-in world with the model (the loop of closed_loop.run_episode):
    after every period the state the planner predicted, commands in flight included, is the
    world's, bit for bit, angles up to the world's wrapping; so the tracking error is 0 there."""
    from companion.core.controller import BoundaryFollower
    from companion.core.types import Measurement, Pose
    from sim.scenarios import get_scenario
    from sim.sensor import SensorParams
    from sim.world import World

    params = with_overrides(models.with_model(Params(), name), {"estimator.n_particles": 100})
    world = World(get_scenario("simple"), params.vehicle, SensorParams(), seed=0)
    ctrl = BoundaryFollower(params, seed=0, timing=False)
    moved = 0.0
    for _ in range(120):
        r, st = world.read_sensor(), world.state
        res = ctrl.step(
            Measurement(st.t, r.d_meas, r.side, r.valid), Pose(st.t, st.x, st.y, st.theta, st.odometry_speed)
        )
        world.step(res.setpoint.v, res.setpoint.yaw_rate, params.planner.control_period)
        p, w = ctrl.planner._predicted, world.model_state
        assert p is not None
        np.testing.assert_array_equal(p.qv, w.qv)
        np.testing.assert_array_equal(p.qw, w.qw)
        keep = [vm.X, vm.Y, vm.V, vm.W, vm.R]
        np.testing.assert_array_equal(p.s[keep], w.s[keep])
        assert vm._wrap(p.s[vm.THETA]) == pytest.approx(w.s[vm.THETA], abs=1e-12)
        moved = max(moved, world.state.v)
    assert moved > 0.3  # it flew


# ---------------------------------------------------------------------------------------------
# a slow, obvious twin of the model, written from companion.core.vehicle's docstring


class _Twin:
    """The lagged model step by step in plain Python: the commands in flight as lists, the
    speed reference ramped, first-order lags, the yaw target bounded, the position integrated
    along an exact arc of the course (x += L (sin c2 - sin c) / (c2 - c), ...)."""

    def __init__(self, vp: VehicleParams, x: float, y: float, theta: float):
        self.vp = vp
        self.dt = vm.FINE_DT
        self.qv = [0.0] * round(vp.speed_delay_s / self.dt)
        self.qw = [0.0] * round(vp.yaw_delay_s / self.dt)
        self.x, self.y, self.th, self.c = x, y, theta, theta
        self.v = self.w = self.r = 0.0

    def _lag(self, tau: float) -> float:
        return 1.0 if tau == 0 else 1.0 - math.exp(-self.dt / tau)

    def bound(self, v: float) -> float:
        vp, b = self.vp, self.vp.yaw_rate_max
        if vp.turn_radius_min > 0:
            b = min(b, abs(v) / vp.turn_radius_min)
        if vp.lateral_accel_max > 0 and v != 0:
            b = min(b, vp.lateral_accel_max / abs(v))
        return b

    def step(self, uv: float, uw: float) -> None:
        vp, dt = self.vp, self.dt
        self.qv.append(uv)
        self.qw.append(uw)
        uv, uw = self.qv.pop(0), self.qw.pop(0)
        target = min(max(uv, -vp.reverse_speed_max), vp.v_max)
        growing = target * self.r >= 0 and abs(target) > abs(self.r)
        rate = vp.accel_max if growing or vp.decel_max == 0 else vp.decel_max
        r = self.r + min(max(target - self.r, -rate * dt), rate * dt)
        v = self.v + (r - self.v) * self._lag(vp.speed_tau_s)
        if r == 0 and abs(v) < vm.REST_SNAP:
            v = 0.0
        v_mean = 0.5 * (self.v + v)
        gain = min(abs(v_mean) / vp.yaw_gain_speed, 1.0) if vp.yaw_gain_speed > 0 else 1.0
        b = self.bound(v_mean)
        q = min(max(gain * uw, -b), b)
        w = min(max(self.w + (q - self.w) * self._lag(vp.yaw_tau_s), -b), b)
        th = self.th + w * dt
        c = th if vp.course_tau_s == 0 else self.c + (th - self.c) * self._lag(vp.course_tau_s)
        length = v_mean * dt
        if abs(c - self.c) > 1e-9:
            k = length / (c - self.c)
            self.x += k * (math.sin(c) - math.sin(self.c))
            self.y -= k * (math.cos(c) - math.cos(self.c))
        else:
            self.x += length * math.cos(self.c)
            self.y += length * math.sin(self.c)
        self.v, self.r, self.w, self.th, self.c = v, r, w, th, c


def _ragged(seed: int, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Commands that exercise every limit: speed steps up and down (and backwards), yaw-rate
    steps past every bound, stops held long enough to come to rest."""
    rng = np.random.default_rng(seed)
    v = np.repeat(rng.choice([0.0, 0.1, 0.3, 0.8, 1.5, -0.2, -0.5], (n + 9) // 10), 10)[:n]
    w = np.repeat(rng.uniform(-2.0, 2.0, (n + 3) // 4), 4)[:n]
    v[:15] = 0.0  # a turn command at standstill first
    w[:15] = 0.8
    return v, w


@pytest.mark.parametrize("name", LAGGED)
def test_the_model_matches_its_slow_obvious_twin(name):
    vp = models.get_model(name)
    st = vm.ModelState.at(vm.model_of(vp), 0.3, -1.2, 2.9)  # near pi: the heading wraps on the way
    twin = _Twin(vp, 0.3, -1.2, 2.9)
    for v_cmd, w_cmd in zip(*_ragged(3, 400)):
        st, _ = vm.respond(vp, st, v_cmd, w_cmd, 0.1)
        uv, uw = vm.clip_command(vp, v_cmd, w_cmd)
        for _ in range(5):
            twin.step(uv, uw)
        got = st.s
        assert got[vm.V] == pytest.approx(twin.v, abs=1e-12) and got[vm.R] == pytest.approx(twin.r, abs=1e-12)
        assert got[vm.W] == pytest.approx(twin.w, abs=1e-12)
        assert got[vm.THETA] == pytest.approx(twin.th, abs=1e-9) and got[vm.COURSE] == pytest.approx(twin.c, abs=1e-9)
        assert (got[vm.X], got[vm.Y]) == (pytest.approx(twin.x, abs=1e-9), pytest.approx(twin.y, abs=1e-9))
    assert abs(twin.x - 0.3) + abs(twin.y + 1.2) > 5.0  # it went somewhere


@pytest.mark.parametrize("name", LAGGED)
def test_every_presets_limits_hold_at_every_fine_step(name):
    """Ragged commands (past every limit, backwards, turning at standstill): per 20 ms step the
    speed within [-reverse_speed_max, v_max], the reference growing at most accel_max and
    shrinking at most decel_max, the yaw rate within yaw_rate_max, |v| / turn_radius_min and
    lateral_accel_max / |v| at the step's mean speed; a car never turns at standstill."""
    vp = models.get_model(name)
    model = vm.model_of(vp)
    st = vm.ModelState.at(model, 0.0, 0.0, 0.0)
    dec = vp.decel_max or vp.accel_max
    worst = {"v": 0.0, "back": 0.0, "w": 0.0}
    for v_cmd, w_cmd in zip(*_ragged(4, 600)):
        uv, uw = vm.clip_command(vp, v_cmd, w_cmd)
        out = np.empty((5, 10))
        prev_v, prev_r = st.s[vm.V], st.s[vm.R]
        vm.respond_fine(model, st.s, (st.qv, st.qw), (uv, uw), np.zeros((5, 2)), out)
        for v, w, r in out[:, [vm.V, vm.W, vm.R]]:
            assert -vp.reverse_speed_max - 1e-12 <= v <= vp.v_max + 1e-12
            grow = abs(r) > abs(prev_r) and r * prev_r >= 0
            limit = (vp.accel_max if grow else dec) * vm.FINE_DT
            assert abs(r - prev_r) <= limit + 1e-12
            v_mean = 0.5 * (v + prev_v)
            bound = vp.yaw_rate_max
            if vp.turn_radius_min > 0:
                bound = min(bound, abs(v_mean) / vp.turn_radius_min)
            if vp.lateral_accel_max > 0 and v_mean != 0:
                bound = min(bound, vp.lateral_accel_max / abs(v_mean))
            assert abs(w) <= bound + 1e-12
            if vm.car_like(vp) and v == 0.0 and prev_v == 0.0:
                assert w == 0.0
            worst["v"], worst["back"], worst["w"] = max(worst["v"], v), min(worst["back"], v), max(worst["w"], abs(w))
            prev_v, prev_r = v, r
    assert worst["v"] == pytest.approx(vp.v_max, abs=1e-3)  # the commands reached the limits
    assert worst["back"] == pytest.approx(-vp.reverse_speed_max, abs=1e-3)
    assert worst["w"] > 0.5 * vp.yaw_rate_max


def test_a_lateral_acceleration_limit_bounds_the_turn_at_speed():
    vp = replace(models.ROVER_SKID, lateral_accel_max=0.3)
    st = _steady(vp, 0.8, 0.8)
    assert st.s[vm.W] == pytest.approx(0.3 / 0.8, rel=1e-9)
    assert _steady(vp, 0.2, 0.8).s[vm.W] == pytest.approx(0.8, rel=1e-9)  # 0.3 / 0.2 > yaw_rate_max
