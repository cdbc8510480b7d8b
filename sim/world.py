"""The simulated world: one obstacle, the unicycle of eq. (1), the range sensor, and the truth.

Calling convention (a driver owns the clock): ``step(v_cmd, yaw_rate_cmd, dt)`` holds the commands
for ``dt`` seconds and advances the vehicle exactly (``companion.core.kinematics.advance``, closed-form,
no sub-stepping error); ``read_sensor()`` takes a reading at the current state; ``truth()`` reports
what the vehicle cannot know. Map frame: x east, y north, heading CCW from east.

Truth bookkeeping, evaluated at 10 equally spaced instants inside every step (the exact path, not
only step ends): ``min_clearance`` is the smallest true distance, ``collisions`` counts the steps
during which the distance fell below d0, and ``progress_m`` accumulates the arc advance of the
nearest point (each advance wrapped into [-perimeter/2, perimeter/2), so the arc wrap and the jumps
at concave corners are unwrapped), positive in the travel direction.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from companion.core.config import VehicleParams
from companion.core.kinematics import advance
from protocols.frames import wrap_pi
from sim.obstacles import ObstacleSpec, StartPose, default_start
from sim.sensor import RangeSensor, SensorParams, SensorReading, side_of

SUBSTEPS = 10  # truth checks per step


@dataclass
class VehicleState:
    t: float  # s, simulated time
    x: float  # m, east
    y: float  # m, north
    theta: float  # rad, CCW from east, wrapped to [-pi, pi)
    v: float  # m/s, forward speed in [0, v_max]
    yaw_rate: float  # rad/s, applied over the last step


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
    ):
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
        """Hold the commands for ``dt`` s. The speed command is clipped to [0, v_max] and reached by
        the constant acceleration clip((v_cmd - v) / dt, +-accel_max); the yaw rate is clipped to
        +-yaw_rate_max; NaN or infinite commands count as 0."""
        dt = float(dt)
        if not (math.isfinite(dt) and dt > 0.0):
            raise ValueError(f"dt must be a finite number > 0, got {dt}")
        vp = self.vehicle
        s = self.state
        v_cmd = min(max(_finite_or_zero(v_cmd), 0.0), vp.v_max)
        w = min(max(_finite_or_zero(yaw_rate_cmd), -vp.yaw_rate_max), vp.yaw_rate_max)
        a = min(max((v_cmd - s.v) / dt, -vp.accel_max), vp.accel_max)
        pts = np.empty((SUBSTEPS, 2))
        for k in range(1, SUBSTEPS + 1):
            x, y, th, v = advance(s.x, s.y, s.theta, s.v, a, w, dt * k / SUBSTEPS, vp.v_max)
            pts[k - 1] = x, y
        q, dist, arcs = self.obstacle.nearest_many(pts)
        per = self.obstacle.perimeter
        prev = self._near[3]
        for arc in arcs:
            da = (arc - prev + 0.5 * per) % per - 0.5 * per
            self._progress += self.direction * da
            prev = arc
        self._min_clearance = min(self._min_clearance, float(dist.min()))
        if float(dist.min()) < vp.d0:
            self._collisions += 1
        self._near = (float(q[-1, 0]), float(q[-1, 1]), float(dist[-1]), float(arcs[-1]))
        self.state = VehicleState(t=s.t + dt, x=float(x), y=float(y), theta=wrap_pi(float(th)), v=float(v), yaw_rate=w)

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
