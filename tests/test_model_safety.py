"""Prop. 4.1 with a vehicle model (companion.core.planner, "Safety with a vehicle model"),
attacked with the worst lag and turn radius.

The built-in SITL's world (sim.world.World) flies the Ackermann ``rover`` (the widest turns: a
0.9 m steering lock and a yaw rate that falls with the speed) and the ``quad`` (the longest lags:
0.22 s of yaw delay, a 0.38 s speed lag, the motion trailing the heading), and each with every
delay and time constant doubled (the planner told the true lags); the odometry reads its rest
noise at rest. Straight at a wall from several headings, along a wall into a concave corner,
and at speed into a burst of eight dropped readings; every reading over-estimates the true
distance by exactly delta_d_meas (the wall on the edge of the disk the reading proves free) and
every 7th is dropped (the fallback flies the previous backup, lags and commands in flight
included). The true distance, checked at the world's sub-step resolution (the middle and end of
every 20 ms step of the model), must never fall below d0.
"""

from __future__ import annotations

import math
from dataclasses import replace

import pytest

from companion.core import vehicle as vm
from companion.core.config import Params, VehicleParams, with_overrides
from companion.core.controller import BoundaryFollower
from companion.core.types import Measurement, Pose
from sim import vehicle_models as models
from sim.obstacles import parse_obstacle
from sim.sensor import SensorParams
from sim.world import World


def doubled(vp: VehicleParams) -> VehicleParams:
    """Every delay and time constant twice the fitted one."""
    return replace(
        vp,
        yaw_delay_s=2 * vp.yaw_delay_s,
        yaw_tau_s=2 * vp.yaw_tau_s,
        speed_delay_s=2 * vp.speed_delay_s,
        speed_tau_s=2 * vp.speed_tau_s,
        course_tau_s=2 * vp.course_tau_s,
    )


VEHICLES = {
    "rover": models.ROVER,
    "quad": models.QUAD,
    "rover-2x-lags": doubled(models.ROVER),
    "quad-2x-lags": doubled(models.QUAD),
}

# a straight wall: the top side y = 0 of a 40 x 40 m block; a concave corner where the wall y = 0
# meets the wall x = -3 rising from it
WALL = {"shape": {"type": "polygon", "vertices": [[-20, -40], [20, -40], [20, 0], [-20, 0]], "corner_radius": 0.5}}
CORNER = {
    "shape": {
        "type": "polygon",
        "vertices": [[-10, -10], [10, -10], [10, 0], [-3, 0], [-3, 10], [-10, 10]],
        "corner_radius": 0.2,
    }
}


def _spec(shape: dict, x: float, y: float, heading_deg: float):
    """The obstacle with its start pose; heading_deg counter-clockwise from east (map frame)."""
    compass = (90.0 - heading_deg) % 360.0
    return parse_obstacle({**shape, "start": {"x": x, "y": y, "heading_deg": compass}, "direction": "ccw"})


def _fly(vp: VehicleParams, spec, *, drop_every: int = 7, burst_at_speed: float = math.inf, steps: int = 220):
    """Closed loop on the built-in world: readings = truth + delta_d_meas, every ``drop_every``-th
    dropped, eight in a row the first time the speed reaches ``burst_at_speed``. Returns the
    world's truth, the highest speed, the speed at the burst and the fallbacks."""
    params = with_overrides(models.with_model(Params(), "unicycle"), {"estimator.n_particles": 200})
    params = replace(params, vehicle=replace(vp, d0=params.vehicle.d0))
    delta, h = params.estimator.delta_d_meas, params.planner.control_period
    world = World(spec, params.vehicle, SensorParams(noise_bound=0.0), seed=1)
    ctrl = BoundaryFollower(params, seed=2, timing=False)
    burst_v, burst_left, top = None, 0, 0.0
    for k in range(steps):
        st, truth = world.state, world.truth()
        dropped = bool(drop_every) and k % drop_every == drop_every - 1
        if burst_v is None and abs(st.v) >= burst_at_speed:
            burst_v, burst_left = st.v, 8
        if burst_left:
            burst_left -= 1
            dropped = True
        meas = Measurement(st.t, truth.distance + delta, truth.side, valid=not dropped)
        res = ctrl.step(meas, Pose(st.t, st.x, st.y, st.theta, st.odometry_speed))
        world.step(res.setpoint.v, res.setpoint.yaw_rate, h)
        top = max(top, abs(world.state.v))
    return world.truth(), top, burst_v, ctrl.fallbacks


@pytest.mark.parametrize("name", list(VEHICLES))
@pytest.mark.parametrize("heading_deg", [-60.0, -20.0])
def test_straight_at_a_wall_with_readings_at_the_error_bound(name, heading_deg):
    vp = VEHICLES[name]
    truth, top, _, fallbacks = _fly(vp, _spec(WALL, 0.0, 2.5, heading_deg))
    assert truth.collisions == 0 and truth.min_clearance >= vp.d0, f"true distance {truth.min_clearance:.3f} m"
    assert fallbacks > 0 and top > 0.1  # it moved, and the dropped readings were answered by backups
    # the attack brought it close. Not a car facing the wall from rest: no forward arc within its
    # steering lock is feasible there, and it backs away (observed, 2.5 m from the wall at -60 and
    # -90 degrees); at -20 degrees it drives in
    if heading_deg == -20.0 or not vm.car_like(vp):
        assert truth.min_clearance < vp.d0 + 0.6


@pytest.mark.parametrize("name", list(VEHICLES))
def test_along_a_wall_into_a_concave_corner(name):
    vp = VEHICLES[name]
    truth, top, _, _ = _fly(vp, _spec(CORNER, 5.0, 1.4, 180.0), steps=300)
    assert truth.collisions == 0 and truth.min_clearance >= vp.d0, f"true distance {truth.min_clearance:.3f} m"
    assert top > 0.3


@pytest.mark.parametrize("name", list(VEHICLES))
def test_a_burst_of_dropped_readings_at_speed(name):
    """Eight readings dropped in a row the first time the speed reaches 0.5 m/s (the car: 0.25
    m/s, about the most it reaches under this attack, much of it backing up), heading 30 deg into
    the wall: the stored backup, flown through the lags, brakes to rest inside the free space."""
    vp = VEHICLES[name]
    at = 0.25 if vm.car_like(vp) else 0.5
    truth, top, burst_v, _ = _fly(vp, _spec(WALL, 0.0, 3.0, -30.0), drop_every=0, burst_at_speed=at)
    assert burst_v is not None, f"never reached {at} m/s (max {top:.3f})"
    assert truth.collisions == 0 and truth.min_clearance >= vp.d0, f"true distance {truth.min_clearance:.3f} m"


# ---------------------------------------------------------------------------------------------
# the closed loop of `companion simulate` (closed_loop.run_episode) on every preset

CLOSED_LOOP = {
    "unicycle": ("unicycle", None),
    "rover": ("rover", None),
    "rover-skid": ("rover-skid", None),
    "quad": ("quad", None),
    "quad-wind": ("quad", (3.0, 180.0, 1.0)),  # ArduPilot's SIM_WIND_SPD 3, SIM_WIND_TURB 1
}


@pytest.mark.parametrize("obstacle", ["rounded-l", "u-shape"])
@pytest.mark.parametrize("name", list(CLOSED_LOOP))
def test_simulate_keeps_d0_on_every_preset(name, obstacle):
    """`companion simulate`'s loop (the built-in world flies the preset, the planner is told it,
    sensor noise 0.1 m) for 35 s of vehicle time, on two concave obstacles (an L and the U of
    tests/obstacles): the true distance at the world's sub-step resolution never below d0, and
    it went some way round."""
    from companion.commands.closed_loop import run_episode
    from sim.obstacles import load_obstacle
    from sim.scenarios import get_scenario

    model, wind = CLOSED_LOOP[name]
    params = with_overrides(models.with_model(Params(), model), {"estimator.n_particles": 300})
    if wind is not None:
        params = models.with_wind(params, wind)
    spec = load_obstacle(f"tests/obstacles/{obstacle}.json") if obstacle == "u-shape" else get_scenario(obstacle)
    s = run_episode(spec, params, seed=3, max_time=35.0, wind=wind).summary
    assert s["collisions"] == 0 and s["min_clearance_m"] >= params.vehicle.d0, s["min_clearance_m"]
    assert s["progress_m"] > 3.0, s["progress_m"]


def test_a_car_backs_up_to_turn_not_to_travel():
    """The Ackermann rover preset on `complex` for 80 s: it reaches the notch too fast to take its
    corner, stops, backs away and turns. With planner.reverse_recovers it backs less than 2 m in
    all and drives on nose first (more than 30 m of boundary in the 80 s). Without it (observed
    on the same run: 7.3 m backed, 21 m of boundary) backing along the boundary earned as much
    progress as driving it, and it backed on. The true distance stays above d0."""
    from companion.commands.closed_loop import run_episode
    from sim.scenarios import get_scenario

    params = with_overrides(models.with_model(Params(), "rover"), {"estimator.n_particles": 1000})
    assert params.planner.reverse_recovers
    backed = [0.0]

    def on_step(meas, pose, res, truth):
        backed[0] += max(-pose.v, 0.0) * params.planner.control_period

    s = run_episode(get_scenario("complex"), params, seed=0, max_time=80.0, on_step=on_step).summary
    assert s["collisions"] == 0 and s["min_clearance_m"] >= params.vehicle.d0, s["min_clearance_m"]
    print(f"backed {backed[0]:.2f} m, progress {s['progress_m']:.1f} m in 80 s")
    assert backed[0] < 2.0 and s["progress_m"] > 30.0, (backed[0], s["progress_m"])
