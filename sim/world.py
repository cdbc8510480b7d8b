"""The simulated world: one obstacle, the vehicle (companion.core.vehicle's model, eq. (1)'s
unicycle by default), the range sensor, and the truth.

Calling convention (a driver owns the clock): ``step(v_cmd, yaw_rate_cmd, dt)`` holds the commands
for ``dt`` seconds and advances the vehicle by ``companion.core.vehicle.respond``, the response the
planner's rollouts use too (the unicycle exactly, in closed form; a lagged model on its fine grid,
with a disturbance such as a copter's wind, ``sim.vehicle_models.Wind``, that only the world
knows); ``read_sensor()`` takes a reading at the current state; ``truth()`` reports what the
vehicle cannot know. Map frame: x east, y north, heading CCW from east.

Truth bookkeeping, evaluated at the response's points inside every step (the unicycle's 10
equally spaced instants, a lagged model's mid and end of each fine step: the path, not only step
ends): ``min_clearance`` is the smallest true distance, ``collisions`` counts the steps during which
the distance fell below d0, and ``progress_m`` accumulates the arc advance of the nearest point
(each advance wrapped into [-perimeter/2, perimeter/2), so the arc wrap and the jumps at concave
corners are unwrapped), positive in the travel direction.

Odometry: the state's ``odometry_speed`` is what a speed estimate reads: the speed along the
heading (a copter slipping in a turn reads less than it moves), and at rest, for a model with
``rest_speed`` > 0, a seeded draw in [0, rest_speed) (ArduPilot's EKF never reads exactly 0).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from companion.core import vehicle as model
from companion.core.config import VehicleParams
from protocols.frames import wrap_pi
from sim.obstacles import ObstacleSpec, StartPose, default_start
from sim.sensor import RangeSensor, SensorParams, SensorReading, side_of

SUBSTEPS = model.IDEAL_SUBSTEPS  # truth checks per step of the unicycle


class Disturbance(Protocol):
    """What pushes the vehicle off the model's path (a copter's wind, ``sim.vehicle_models.Wind``)."""

    def velocities(self, n: int, dt: float) -> np.ndarray: ...


@dataclass
class VehicleState:
    t: float  # s, simulated time
    x: float  # m, east
    y: float  # m, north
    theta: float  # rad, CCW from east, wrapped to [-pi, pi)
    v: float  # m/s, forward speed in [0, v_max] (along the course; down to -reverse_speed_max backing up)
    yaw_rate: float  # rad/s, applied over the last step
    course: float | None = None  # rad, direction of motion when it is not the heading (a copter's slip)
    v_odo: float | None = None  # m/s, what the odometry reads when it is not v (slip, the rest reading)

    @property
    def odometry_speed(self) -> float:
        """The forward speed a speed estimate reports (m/s)."""
        return self.v if self.v_odo is None else self.v_odo

    @property
    def direction_of_motion(self) -> float:
        return self.theta if self.course is None else self.course


@dataclass(frozen=True)
class Truth:
    t: float  # s
    x: float  # m
    y: float  # m
    theta: float  # rad
    v: float  # m/s
    distance: float  # m, true distance to the obstacle
    nearest_x: float  # m
    nearest_y: float  # m
    arc: float  # m, arc position of the nearest point, [0, perimeter)
    side: int  # +1 right, -1 left of the centre line
    progress_m: float  # m, unwrapped arc advance since start, positive in the travel direction
    laps: float  # progress_m / perimeter
    min_clearance: float  # m, smallest true distance so far (sub-step resolution)
    collisions: int  # steps during which the true distance fell below d0
    altitude: float = 0.0  # m above home (copters; 0 for a ground vehicle)


def _finite_or_zero(u: float) -> float:
    u = float(u)
    return u if math.isfinite(u) else 0.0


class World:
    """One vehicle around one obstacle. ``seed`` seeds the sensor noise (np.random.default_rng)."""

    def __init__(
        self,
        spec: ObstacleSpec,
        vehicle: VehicleParams,
        sensor: SensorParams,
        seed: int,
        start: StartPose | None = None,
        disturbance: Disturbance | None = None,
    ):
        """``disturbance``: an object whose ``velocities(n, dt)`` gives the (n, 2) m/s the vehicle
        is pushed by over the next n fine steps (``sim.vehicle_models.Wind``); lagged models only."""
        self.spec = spec
        self.vehicle = vehicle
        self.sensor_params = sensor
        self.obstacle = spec.obstacle
        self.direction = 1 if spec.direction == "ccw" else -1
        pose = start or spec.start or default_start(spec)
        self.start = pose
        self.state = VehicleState(
            t=0.0, x=float(pose.x), y=float(pose.y), theta=wrap_pi(float(pose.theta)), v=0.0, yaw_rate=0.0
        )
        self._sensor = RangeSensor(sensor, np.random.default_rng(seed))
        self._seed = seed
        self._ideal = model.is_ideal(vehicle)
        if disturbance is not None and self._ideal:
            raise ValueError("a disturbance needs a lagged vehicle model (the unicycle has no fine steps)")
        self._disturbance = disturbance
        self._model = model.ModelState.at(model.model_of(vehicle), self.state.x, self.state.y, self.state.theta)
        # the odometry's reading at rest (vehicle.rest_speed): a stream of its own, so the
        # sensor's draws do not depend on it
        self._odo_rng = np.random.default_rng([seed, 0x0D0]) if vehicle.rest_speed > 0 else None
        # m/s, map frame: the velocity the odometry reports when it is not v along the heading
        # (None: it is); the telemetry's LOCAL_POSITION_NED carries it
        self.velocity: tuple[float, float] | None = None
        qx, qy, d, arc = self.obstacle.nearest(self.state.x, self.state.y)
        self._near = (qx, qy, d, arc)
        self._progress = 0.0
        self._min_clearance = d
        self._collisions = 0  # counts steps; the start pose itself is not a step
        # copters' simple vertical model (step_vertical): altitude above home, climb rate (up)
        self.altitude = 0.0
        self.climb = 0.0

    def step_vertical(self, climb_cmd: float, dt: float) -> None:
        """Copters: hold the climb command (m/s, up positive) for ``dt`` s. No vertical inertia:
        the climb rate is the command (NaN counts as 0) and the altitude never goes below the
        ground (0). The horizontal unicycle is :meth:`step`'s; the obstacle is a vertical wall, so
        the altitude changes neither the distance nor the truth bookkeeping."""
        c = _finite_or_zero(climb_cmd)
        alt = self.altitude + c * float(dt)
        if alt <= 0.0:
            alt, c = 0.0, 0.0
        self.altitude, self.climb = alt, c

    def step(self, v_cmd: float, yaw_rate_cmd: float, dt: float) -> None:
        """Hold the commands for ``dt`` s (``companion.core.vehicle.respond``). The unicycle: the
        speed command is clipped to [0, v_max] and reached by the constant acceleration
        clip((v_cmd - v) / dt, +-accel_max); the yaw rate is clipped to +-yaw_rate_max. A lagged
        model: ``dt`` a whole number of its fine steps. NaN or infinite commands count as 0."""
        dt = float(dt)
        if not (math.isfinite(dt) and dt > 0.0):
            raise ValueError(f"dt must be a finite number > 0, got {dt}")
        vp = self.vehicle
        s = self.state
        dist = None
        if self._disturbance is not None:
            dist = self._disturbance.velocities(model.fine_steps(dt), model.FINE_DT)
        new, pts = model.respond(vp, self._model, v_cmd, yaw_rate_cmd, dt, dist)
        q, dist_true, arcs = self.obstacle.nearest_many(pts)
        per = self.obstacle.perimeter
        prev = self._near[3]
        for arc in arcs:
            da = (arc - prev + 0.5 * per) % per - 0.5 * per
            self._progress += self.direction * da
            prev = arc
        self._min_clearance = min(self._min_clearance, float(dist_true.min()))
        if float(dist_true.min()) < vp.d0:
            self._collisions += 1
        self._near = (float(q[-1, 0]), float(q[-1, 1]), float(dist_true[-1]), float(arcs[-1]))
        st = new.s
        heading = float(st[model.THETA])
        st[model.THETA] = wrap_pi(heading)
        if self._ideal:
            self._model = new
            self.state = VehicleState(
                t=s.t + dt, x=float(st[0]), y=float(st[1]), theta=float(st[2]), v=float(st[3]), yaw_rate=float(st[4])
            )
            return
        st[model.COURSE] = model.relative_course(float(st[model.THETA]), float(st[model.COURSE]), heading)
        self._model = new
        v, theta, course = float(st[model.V]), float(st[model.THETA]), float(st[model.COURSE])
        v_odo = None
        push = (0.0, 0.0) if dist is None else (float(dist[-1, 0]), float(dist[-1, 1]))
        self.velocity = None
        if vp.course_tau_s > 0.0 or push != (0.0, 0.0):
            vx, vy = v * math.cos(course) + push[0], v * math.sin(course) + push[1]
            self.velocity = (vx, vy)
            v_odo = (
                model.odometry_speed(v, theta, course)
                if push == (0.0, 0.0)
                else vx * math.cos(theta) + vy * math.sin(theta)
            )
        if self._odo_rng is not None and v == 0.0:
            v_odo = float(self._odo_rng.uniform(0.0, vp.rest_speed))
            self.velocity = (v_odo * math.cos(theta), v_odo * math.sin(theta))
        self.state = VehicleState(
            t=s.t + dt,
            x=float(st[model.X]),
            y=float(st[model.Y]),
            theta=theta,
            v=v,
            yaw_rate=float(st[model.W]),
            course=course if vp.course_tau_s > 0.0 else None,
            v_odo=v_odo,
        )

    @property
    def model_state(self) -> model.ModelState:
        """The vehicle's full state (commands in flight included), for tests that check the
        planner's prediction against it."""
        return self._model.copy()

    def read_sensor(self) -> SensorReading:
        s = self.state
        return self._sensor.read(s.x, s.y, s.theta, self.obstacle)

    def read_sectors(self, form: str):
        """A sector-sensor reading (``sim.sensor.SectorSensor``: proximity or obstacle-distance) at
        the current state. Its noise comes from a generator of its own, seeded like the range
        sensor's, so the distance form's draws are unchanged."""
        from sim.sensor import SectorSensor

        sensors = self.__dict__.setdefault("_sector_sensors", {})
        if form not in sensors:
            sensors[form] = SectorSensor(self.sensor_params, np.random.default_rng(self._seed), form, self.obstacle)
        s = self.state
        return sensors[form].read(s.x, s.y, s.theta, self.obstacle)

    def truth(self) -> Truth:
        s = self.state
        qx, qy, d, arc = self._near
        return Truth(
            t=s.t,
            x=s.x,
            y=s.y,
            theta=s.theta,
            v=s.v,
            distance=d,
            nearest_x=qx,
            nearest_y=qy,
            arc=arc,
            side=side_of(s.x, s.y, s.theta, qx, qy),
            progress_m=self._progress,
            laps=self._progress / self.obstacle.perimeter,
            min_clearance=self._min_clearance,
            collisions=self._collisions,
            altitude=self.altitude,
        )
