"""Baseline boundary followers behind the controller step interface: the literature's law and the
first thing an engineer would write.

Both hold a constant forward speed and a fixed target distance, use only the minimum-distance
reading (and, for ``pid-wall``, its side), and have no safety logic of their own: no safe disk, no
braking near the wall. Collisions are reported by the campaign as they happen. They are the honest
comparison the paper's introduction argues against ("a fixed vehicle speed and set distance").

Calling convention (the same as ``companion.core.controller.BoundaryFollower``)::

    ctrl = make("sliding-mode", params, seed=0, speed=0.4)
    res = ctrl.step(meas, pose)       # once per control period (params.planner.control_period)
    res.setpoint.v, res.setpoint.yaw_rate

``meas`` is a ``Measurement`` (d in m, side +1 right / -1 left), ``pose`` a ``Pose`` in the map
frame (x east, y north, heading CCW from east). The setpoint is the forward speed to reach by the
end of the period (rate-limited here by ``vehicle.accel_max``) and the yaw rate in rad/s, map frame,
CCW positive, clipped to ``vehicle.yaw_rate_max``.

``sliding-mode``: Matveev, Teimoori & Savkin, "A method for guidance and control of an autonomous
vehicle in problems of border patrolling and obstacle avoidance", Automatica 47(3):515-524, 2011;
restated in Hoy, Matveev & Savkin, "Algorithms for collision-free navigation of mobile robots in
complex cluttered environments: a survey", Robotica 33(3):463-497, 2015, and in Matveev, Savkin, Hoy
& Wang, "Safe Robot Navigation Among Moving and Steady Obstacles" (Elsevier 2016), Ch. 5 and
Sec. 9.3. The law, at constant speed v::

    u = Gamma * u_max * sgn( d_dot + chi(d - d_target) )
    chi(z) = gamma * z            for |z| <= delta
             mu * sgn(z)          otherwise,        mu = gamma * delta < v

What was checked against the published text (Sec. 9.3 of the book, which recalls the Ch. 5 / 2011
law): the switching surface d_dot + chi(d - d_target) = 0 with chi linear with saturation; the
requirement mu <= v "for the sliding mode to be realistic" (on a rigid body |d_dot| <= v, so the
surface is reachable only if |chi| < v); and the geometric meaning: in sliding mode
d_dot = -chi(d - d_target), so the velocity makes an obtuse angle with the outward normal when
d > d_target (approach) and an acute one when d < d_target (retreat), and with |z| > delta the
vehicle approaches at the constant rate mu (an equiangular spiral). The equations themselves were
lost in the transcripts available here, so the sign of the turn (Gamma) is derived below, not
copied, and tested on a circle in both directions (tests/test_baselines.py). The theorem's
condition on (gamma, delta) against the boundary's curvature (Theorem 4.1 in Ch. 5: both small
enough, more freedom at larger distances) is not checked at run time; the defaults below keep
gamma small.

Sign derivation. Let alpha be the bearing of the nearest point relative to the heading (CCW
positive; the paper's Gamma_meas = +1, right, is alpha < 0). On a locally straight boundary
d_dot = -v cos(alpha) and, with yaw rate u (CCW), alpha_dot = -u, so d(d_dot)/dt = -v sin(alpha) u.
Travelling counter-clockwise (Gamma_trans = +1) keeps the obstacle on the LEFT, alpha ~ +pi/2,
sin(alpha) > 0: turning left (u > 0) makes d_dot decrease. To drive s = d_dot + chi(d - d_target)
to zero, u must have the sign of s: u = +u_max sgn(s). Clockwise (obstacle on the RIGHT,
sin(alpha) < 0) flips it. Hence u = Gamma_trans * u_max * sgn(s), with Gamma_trans the paper's +1
ccw / -1 cw (``params.gamma_trans``). The law uses the distance only, as published; the measured
side is not used.

d_dot estimate (the law needs it; the sensor gives d only). ``DistanceRate``: an ordinary
least-squares line through the last ``window`` valid readings against their own timestamps; d_dot
is its slope, and the law's d is the line's value at the latest time (less noisy than the raw
reading, and unbiased on a ramp). For readings with independent noise of standard deviation sigma
taken every h seconds, the slope's standard deviation is sigma / (h sqrt(sum_i (i - i_mean)^2)); with
the simulated sensor's uniform +-0.1 m noise (sigma = 0.1 / sqrt(3) = 0.058 m), h = 0.1 s and the
default window of 8 readings that is 0.089 m/s (against 0.82 m/s for a two-point difference),
with a lag of about half the 0.7 s window where d(t) bends. Readings older than
``window * period * 1.5`` are dropped, so a gap restarts the fit instead of bridging it.

Invalid readings (out of range, NaN, side not +-1): command a stop (zero speed, reached at
accel_max, and zero yaw rate), as companion/DESIGN.md §9 asks for a stale or invalid
rangefinder; the rate estimate keeps its valid history and resumes with the next valid reading.

``pid-wall``: a PID on the distance error e = d - d_target with the measured side's sign, at
constant speed: u = -side * (kp e + ki integral(e) + kd d_dot), side +1 right (turning toward an
obstacle on the right is clockwise, u < 0). On a straight wall the error obeys
e'' = -v (kp e + kd e' + ki integral e), so kp = 0.6 rad/s/m and kd = 1.5 rad/s/(m/s) give a damped
response (omega_n = sqrt(v kp) = 0.55 rad/s, zeta = v kd / (2 omega_n) = 0.68 at 0.5 m/s; zeta 0.53
at 0.3 m/s, 0.87 at 0.8 m/s). The integral carries the steady turn of a curved boundary
(u = v / (r + d) around a circle of radius r); anti-windup: it is clamped to |ki I| <= i_max and
frozen while the output is saturated in the direction the error pushes it (conditional
integration). The derivative is the slope of ``DistanceRate`` (derivative on the filtered
measurement, not on the error, so no kick when the target changes).

Speeds: the defaults (``DEFAULT_SPEED``) are the fastest constant speeds with zero collisions over
the campaign's obstacle set, found with ``companion campaign --tune-speed``.
"""

from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import dataclass, fields, replace
from typing import Any

from companion.core.config import ConfigError, Params
from companion.core.types import Measurement, Pose, Setpoint, StepResult

# Fastest constant speeds (m/s) with zero collisions over the whole tuning set, found by
# `companion campaign --tune-speed`: random_obstacle(i), i < 100,
# and every library scenario with 10 noise seeds, noise 0.1 m. The random set alone allows v_max
# (0.8) for both; the binding scenarios are complex (sliding-mode 0.45; pid-wall 0.34) and
# rounded-l (sliding-mode 0.60; pid-wall 0.275).
DEFAULT_SPEED = {"sliding-mode": 0.45, "pid-wall": 0.275}


class DistanceRate:
    """Least-squares slope of the last ``window`` valid readings (d_dot, m/s) and the fitted d.

    ``add(t, d)`` with t in s and d in m; ``rate`` and ``value`` are the slope and the line's value
    at the latest t. With fewer than two readings the rate is 0 and the value the last reading.
    """

    def __init__(self, window: int = 8, period: float = 0.1):
        if not isinstance(window, int) or window < 2:
            raise ConfigError("baseline.window", f"must be an integer >= 2, got {window!r}")
        self.window = window
        self.max_age = window * period * 1.5  # s: older readings are dropped (a gap restarts the fit)
        self._t: deque[float] = deque(maxlen=window)
        self._d: deque[float] = deque(maxlen=window)
        self.rate = 0.0
        self.value = math.nan

    def reset(self) -> None:
        self._t.clear()
        self._d.clear()
        self.rate, self.value = 0.0, math.nan

    def add(self, t: float, d: float) -> None:
        while self._t and t - self._t[0] > self.max_age:
            self._t.popleft()
            self._d.popleft()
        if self._t and t <= self._t[-1]:  # repeated or out-of-order stamp: replace, never divide by 0
            self._t.pop()
            self._d.pop()
        self._t.append(float(t))
        self._d.append(float(d))
        n = len(self._t)
        if n < 2:
            self.rate, self.value = 0.0, float(d)
            return
        tm = sum(self._t) / n
        dm = sum(self._d) / n
        stt = sum((ti - tm) ** 2 for ti in self._t)
        std = sum((ti - tm) * (di - dm) for ti, di in zip(self._t, self._d))
        self.rate = std / stt
        self.value = dm + self.rate * (self._t[-1] - tm)


def chi(z: float, gamma: float, delta: float) -> float:
    """Linear function with saturation: gamma z for |z| <= delta, else gamma delta sgn z (m/s)."""
    if abs(z) <= delta:
        return gamma * z
    return math.copysign(gamma * delta, z)


def _sgn(x: float) -> float:
    return 1.0 if x > 0 else (-1.0 if x < 0 else 0.0)


def _usable(meas: Measurement) -> bool:
    return bool(meas.valid) and math.isfinite(meas.d) and meas.side in (-1, 1)


def _ramp(v_now: float, v_target: float, accel_max: float, dt: float) -> float:
    """Speed to reach by the end of the period: toward v_target by at most accel_max * dt."""
    step = accel_max * dt
    return min(max(v_target, v_now - step), v_now + step)


def _invalid_step(pose: Pose, accel_max: float, dt: float, step: int, t0: float) -> StepResult:
    """The step on a reading that cannot be used: brake toward rest, no turn."""
    sp = Setpoint(_ramp(pose.v, 0.0, accel_max, dt), 0.0)
    return StepResult(
        sp, None, None, "invalid_measurement", {"update": (time.perf_counter() - t0) * 1e3}, {"step": step}
    )


@dataclass(frozen=True)
class SlidingModeGains:
    """Gains of the sliding-mode law (Matveev, Teimoori & Savkin 2011)."""

    speed: float = DEFAULT_SPEED["sliding-mode"]  # m/s, constant forward speed v
    d_target: float | None = (
        None  # m, distance to hold; None: planner.d_des (1.4 m, Fig. 5) for a like-for-like comparison
    )
    gamma: float = 0.5  # 1/s, slope of chi: in sliding mode d - d_target decays as exp(-gamma t)
    mu_fraction: float = 0.5  # mu = gamma * delta = mu_fraction * v (< v, the published condition)
    window: int = 8  # readings in the d_dot least-squares fit (0.7 s at 10 Hz)


@dataclass(frozen=True)
class PidWallGains:
    """Gains of the PID wall follower (derivation in the module docstring)."""

    speed: float = DEFAULT_SPEED["pid-wall"]  # m/s, constant forward speed
    d_target: float | None = None  # m; None: planner.d_des (1.4 m)
    kp: float = 0.6  # rad/s per m of distance error
    ki: float = 0.05  # rad/s per m*s of integrated error
    kd: float = 1.5  # rad/s per m/s of d_dot (on the filtered measurement)
    i_max: float = 0.5  # rad/s, clamp on the integral term's contribution (anti-windup)
    window: int = 8  # readings in the d_dot least-squares fit


def _validate_common(prefix: str, speed: float, params: Params) -> None:
    if not (isinstance(speed, (int, float)) and math.isfinite(speed) and 0 < speed <= params.vehicle.v_max):
        raise ConfigError(
            f"{prefix}.speed", f"must be in (0, vehicle.v_max = {params.vehicle.v_max}] m/s, got {speed!r}"
        )


class SlidingModeFollower:
    """Constant-speed sliding-mode boundary follower (module docstring: law, signs, d_dot)."""

    name = "sliding-mode"

    def __init__(self, params: Params, seed: int = 0, **kw: Any):
        self.params = params
        self.gains = replace(SlidingModeGains(), **kw)
        g = self.gains
        _validate_common("sliding-mode", g.speed, params)
        if not 0 < g.mu_fraction < 1:
            raise ConfigError("sliding-mode.mu_fraction", f"must be in (0, 1) so that mu < v, got {g.mu_fraction}")
        if not g.gamma > 0:
            raise ConfigError("sliding-mode.gamma", f"must be > 0, got {g.gamma}")
        self.d_target = float(g.d_target if g.d_target is not None else params.planner.d_des)
        self.mu = g.mu_fraction * g.speed  # m/s
        self.delta = self.mu / g.gamma  # m
        self.dt = params.planner.control_period
        self.rate = DistanceRate(g.window, self.dt)
        self.steps = 0
        self.depletions = 0  # no filter; present so campaign summaries have the field
        self.fallbacks = 0  # no fallback trajectory; stops on invalid readings are counted in `stops`
        self.stops = 0

    def step(self, meas: Measurement, pose: Pose) -> StepResult:
        t0 = time.perf_counter()
        self.steps += 1
        vp = self.params.vehicle
        if not _usable(meas):
            self.stops += 1
            return _invalid_step(pose, vp.accel_max, self.dt, self.steps, t0)
        self.rate.add(meas.t, meas.d)
        s = self.rate.rate + chi(self.rate.value - self.d_target, self.gains.gamma, self.delta)
        u = self.params.gamma_trans * vp.yaw_rate_max * _sgn(s)
        sp = Setpoint(_ramp(pose.v, self.gains.speed, vp.accel_max, self.dt), u)
        extra = {"step": self.steps, "d_dot": self.rate.rate, "d_fit": self.rate.value, "surface": s}
        return StepResult(sp, None, None, "ok", {"update": (time.perf_counter() - t0) * 1e3}, extra)


class PidWallFollower:
    """Constant-speed PID on the distance error with the measured side's sign."""

    name = "pid-wall"

    def __init__(self, params: Params, seed: int = 0, **kw: Any):
        self.params = params
        self.gains = replace(PidWallGains(), **kw)
        g = self.gains
        _validate_common("pid-wall", g.speed, params)
        for name in ("kp", "ki", "kd", "i_max"):
            if getattr(g, name) < 0:
                raise ConfigError(f"pid-wall.{name}", f"must be >= 0, got {getattr(g, name)}")
        self.d_target = float(g.d_target if g.d_target is not None else params.planner.d_des)
        self.dt = params.planner.control_period
        self.rate = DistanceRate(g.window, self.dt)
        self.integral = 0.0  # m*s
        self.steps = 0
        self.depletions = 0
        self.fallbacks = 0
        self.stops = 0

    def step(self, meas: Measurement, pose: Pose) -> StepResult:
        t0 = time.perf_counter()
        self.steps += 1
        g, vp = self.gains, self.params.vehicle
        if not _usable(meas):
            self.stops += 1
            return _invalid_step(pose, vp.accel_max, self.dt, self.steps, t0)
        self.rate.add(meas.t, meas.d)
        e = self.rate.value - self.d_target  # m, > 0 too far: turn toward the obstacle
        i_term = g.ki * self.integral
        toward = g.kp * e + i_term + g.kd * self.rate.rate  # rad/s toward the obstacle
        u_max = vp.yaw_rate_max
        saturated = abs(toward) >= u_max and _sgn(toward) == _sgn(e)
        if not saturated and g.ki > 0:
            # conditional integration, then clamp (anti-windup)
            self.integral += e * self.dt
            lim = g.i_max / g.ki
            self.integral = min(max(self.integral, -lim), lim)
        toward = min(max(toward, -u_max), u_max)
        u = -meas.side * toward  # side +1 (right): toward is clockwise, u < 0
        sp = Setpoint(_ramp(pose.v, g.speed, vp.accel_max, self.dt), u)
        extra = {"step": self.steps, "d_dot": self.rate.rate, "d_fit": self.rate.value, "integral": self.integral}
        return StepResult(sp, None, None, "ok", {"update": (time.perf_counter() - t0) * 1e3}, extra)


CONTROLLERS = {"sliding-mode": SlidingModeFollower, "pid-wall": PidWallFollower}
GAINS = {"sliding-mode": SlidingModeGains, "pid-wall": PidWallGains}


def make(name: str, params: Params, seed: int = 0, **kw: Any):
    """A baseline controller by name. ``kw`` sets gains (``speed``, ``d_target``, ...); unknown
    names raise ConfigError."""
    try:
        cls = CONTROLLERS[name]
    except KeyError:
        raise ConfigError("controller", f"unknown controller {name!r} (known: pf, {', '.join(CONTROLLERS)})") from None
    known = {f.name for f in fields(GAINS[name])}
    bad = sorted(set(kw) - known)
    if bad:
        raise ConfigError(f"{name}.{bad[0]}", f"unknown gain (known: {', '.join(sorted(known))})")
    kw = {k: v for k, v in kw.items() if v is not None or k == "d_target"}
    return cls(params, seed=seed, **kw)
