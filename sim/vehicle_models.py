"""The built-in SITL's vehicles, after ArduPilot's SITL models, and a copter's wind.

Each preset is a ``VehicleParams`` (``companion.core.vehicle``'s model, which the planner shares):
the response ``companion identify`` fitted on ArduPilot's own SITL (ArduPilot 2598e9d4b2, the
response test of ``sim.response_test``, ``--speedup 1``; the limits the planner plans with,
v_max 0.8 m/s and yaw_rate_max 0.8 rad/s, are Fig. 5's, which the fits did not see binding):

- ``unicycle``: the paper's ideal vehicle (eq. 1), the default; every test and figure before the
  vehicle model flew it.
- ``rover``: ArduRover ``--model rover`` (Ackermann, rover.parm). Speed: delay 0.16 s, lag 0.17 s,
  0.64 / 0.85 m/s^2 (ATC_ACCEL_MAX ramp, SIM_Rover's plant). Yaw: delay 0.14 s, lag 0.19 s, and
  below MOT_SPD_SCA_BASE = 1 m/s a yaw rate of v / 1 m/s times the command (the steering's I term
  is held under 1 m/s: measured 0.33 / 0.60 / 0.76 at 0.3 / 0.6 / 0.8 m/s), so it steers like a
  curvature command and does not turn at standstill; the steering lock at TURN_RADIUS 0.9 m. It
  backs up (GUIDED takes a negative speed: 0.99 of -0.3 m/s measured), keeping the yaw rate's
  sign (AP_MotorsUGV reverses the steering when backing up).
- ``rover-skid``: ArduRover ``--model rover-skid`` (rover.parm, rover-skid.parm): speed delay
  0.08 s, lag 0.125 s, 0.91 / 1.02 m/s^2; yaw delay 0.12 s, lag 0.18 s; turns on the spot.
- ``quad``: ArduCopter ``--model quad`` at 3 m (copter.parm; PX4's identity flies it too): speed
  delay 0.08 s, lag 0.38 s (the square-root shaper and PSC_VELXY), decel 1.92 m/s^2; yaw delay
  0.22 s, lag 0.095 s; the direction of motion trails the heading with a 0.54 s lag (ArduCopter
  turns the body-frame velocity target into north-east on receipt and its velocity loop lags it:
  in steady turns the motion is w x 0.48-0.59 s behind the heading, 0.32 m/s across it at
  0.8 m/s and 0.8 rad/s); turns on the spot. Left out: the 5-8 % of speed it loses in a turn.

``rest_speed`` is what ArduPilot's EKF read at rest (p95); the SITL's odometry reads a uniform
draw below it there. ``tracking_error_m`` is the planner's bound on the model's error over one
backup: on the built-in SITL the model is the vehicle, up to the link's float32 pose and, with
wind, the wind's bound (:meth:`Wind.displacement_bound`); against ArduPilot what the model leaves
out (ArduRover's speed overshoot, ArduCopter's yaw overshoot and speed loss in turns).

Wind (copters): ``Wind(speed, direction_deg, turbulence, seed)``. ArduCopter's velocity loop takes
a steady wind with its I term, so what remains is the transient after each gust: the gust (an
Ornstein-Uhlenbeck process per axis, std ``turbulence``, correlation ``GUST_TAU_S``, clipped at 3
std) less the controller's estimate of the wind (lagging it by ``INTEGRAL_TAU_S``) pushes the
vehicle (gain ``COUPLING``, through the velocity loop's ``VELOCITY_TAU_S``), and the position loop
(PSC_POSXY_P 1: ``POSITION_TAU_S``) pulls it back onto the integrated velocity target; the
position error is bounded by ``MAX_OFFSET_M`` per m/s of turbulence. Calibrated on ArduCopter SITL
with SIM_WIND_SPD 3, SIM_WIND_TURB 1 (the hovering vehicle's true speed, p95: 0.017 m/s without
wind, 0.025 m/s with it; the response fits' speed RMS 0.038 against 0.040 m/s).
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from companion.core.config import ConfigError, Params, VehicleParams

UNICYCLE = VehicleParams()

# Sources: `companion identify` (companion.core.identify) on the response test (sim.response_test)
# flown against ArduPilot 2598e9d4b2's SITL at --speedup 1, one run per vehicle; "param" is a
# value the SITL vehicle answered over PARAM_REQUEST_READ in that run.
ROVER = replace(
    UNICYCLE,
    accel_max=0.642,  # fit: the ATC_ACCEL_MAX 1 m/s^2 ramp and SIM_Rover's lag averaged (fit 91 %)
    decel_max=0.847,  # fit, as accel_max
    yaw_delay_s=0.14,  # fit (with the yaw gain below): delay 0.14 s
    yaw_tau_s=0.19,  # fit: lag 0.19 s
    speed_delay_s=0.16,  # fit: delay 0.16 s
    speed_tau_s=0.17,  # fit: lag 0.17 s
    turn_radius_min=0.9,  # param TURN_RADIUS 0.9 m (the smallest turn seen, 1.16 m, never needed full lock)
    yaw_gain_speed=1.0,  # fit: steady yaw gain 0.33 / 0.60 / 0.76 at 0.3 / 0.6 / 0.8 m/s, ~v / 1 m/s
    # (MOT_SPD_SCA_BASE 1 m/s); 0.003 rad/s at standstill: no turn there
    reverse_speed_max=0.3,  # measured: 0.99 of a -0.3 m/s command (the fastest reverse asked)
    rest_speed=0.03,  # measured: |v| at rest p95 0.0302 m/s, never exactly 0
    tracking_error_m=0.02,  # the planner's bound (not fitted): the link's float32 pose and rounding
)

ROVER_SKID = replace(
    UNICYCLE,
    accel_max=0.909,  # fit: the 1 m/s^2 ramp on SIM_Rover's skid plant (fit 95 %)
    decel_max=1.02,  # fit
    yaw_delay_s=0.12,  # fit: delay 0.12 s
    yaw_tau_s=0.183,  # fit: lag 0.18 s; yaw gain 1.00 at every speed, turns on the spot
    speed_delay_s=0.08,  # fit: delay 0.08 s
    speed_tau_s=0.125,  # fit: lag 0.125 s
    rest_speed=0.038,  # measured: |v| at rest p95 0.0384 m/s
    tracking_error_m=0.02,  # the planner's bound, as the rover's
)

QUAD = replace(
    UNICYCLE,
    # fit: no acceleration limit seen binding (0.42 m/s^2 the most, in the square-root shaper's
    # linear part; WPNAV_ACCEL 2.5 m/s^2 is ArduCopter's); the fitted deceleration serves both
    accel_max=1.92,
    decel_max=1.92,  # fit: 1.92 m/s^2
    yaw_delay_s=0.22,  # fit: delay 0.22 s
    yaw_tau_s=0.0945,  # fit: lag 0.09 s
    speed_delay_s=0.08,  # fit: delay 0.08 s
    speed_tau_s=0.384,  # fit: lag 0.38 s (0.40 s with SIM_WIND_SPD 3, SIM_WIND_TURB 1)
    # fit: the direction of motion trails the heading in steady turns (the speed across the
    # heading reached 0.24 m/s p95 over the run, 0.32 m/s at 0.8 m/s and 0.8 rad/s)
    course_tau_s=0.54,
    rest_speed=0.03,  # measured: |v| hovering p95 0.0291 m/s (0.035 in wind)
    tracking_error_m=0.02,  # the planner's bound; --wind adds the wind's (with_wind)
)

MODELS: dict[str, VehicleParams] = {
    "unicycle": UNICYCLE,
    "rover": ROVER,
    "rover-skid": ROVER_SKID,
    "quad": QUAD,
}
COPTERS = frozenset({"quad"})  # the models that fly (wind applies to them)


def names() -> list[str]:
    return list(MODELS)


def get_model(name: str) -> VehicleParams:
    """The preset ``name``; ConfigError naming the known ones otherwise."""
    if name not in MODELS:
        raise ConfigError("--model", f"unknown vehicle model {name!r} (known: {', '.join(MODELS)})")
    return MODELS[name]


def with_model(params: Params, name: str) -> Params:
    """``params`` flying the preset ``name``: its response and limits replace the [vehicle]
    section's, d0 is kept (the planner's, not the vehicle's)."""
    vp = replace(get_model(name), d0=params.vehicle.d0)
    return replace(params, vehicle=vp)


def with_wind(params: Params, wind: tuple[float, float, float]) -> Params:
    """``params`` told of the wind (speed, direction, turbulence): tracking_error_m grows by the
    wind's bound (:meth:`Wind.displacement_bound`), the most it can move the vehicle off the
    model's path."""
    bound = Wind(*wind, seed=0).displacement_bound()
    vp = replace(params.vehicle, tracking_error_m=params.vehicle.tracking_error_m + bound)
    return replace(params, vehicle=vp)


# ---------------------------------------------------------------------------------------------
# wind

GUST_TAU_S = 0.5  # s, correlation time of the gusts
INTEGRAL_TAU_S = 1.0  # s, the velocity loop's I term (PSC_VELXY_I 1) catching up with the wind
VELOCITY_TAU_S = 0.38  # s, the velocity loop's lag (the quad's speed_tau_s)
POSITION_TAU_S = 1.0  # s, the position loop (PSC_POSXY_P 1) pulling the vehicle back
COUPLING = 0.05  # share of the unrejected wind that reaches the vehicle's velocity (calibrated)
MAX_OFFSET_M = 0.02  # m per m/s of turbulence: the position error is clipped here (a bound, calibrated)


def parse_wind(text: str) -> tuple[float, float, float]:
    """``SPEED[,DIR_DEG[,TURB]]`` -> (speed m/s, direction deg the wind comes from, turbulence m/s)."""
    parts = [p.strip() for p in str(text).split(",")]
    try:
        vals = [float(p) for p in parts]
    except ValueError:
        vals = []
    if not 1 <= len(vals) <= 3 or not all(math.isfinite(v) for v in vals):
        raise ConfigError("--wind", f"must be SPEED[,DIR_DEG[,TURB]] (numbers), got {text!r}")
    speed = vals[0]
    direction = vals[1] if len(vals) > 1 else 180.0
    turb = vals[2] if len(vals) > 2 else 0.0
    if speed < 0 or turb < 0:
        raise ConfigError("--wind", f"speed and turbulence must be >= 0, got {text!r}")
    return speed, direction % 360.0, turb


class Wind:
    """A copter's wind: the velocity the gusts push the vehicle by, fine step by fine step (see
    the module docstring). ``speed`` m/s from ``direction_deg`` (compass, the way ArduPilot's
    SIM_WIND_DIR reads), ``turbulence`` the gusts' std in m/s; ``seed`` seeds its own generator."""

    def __init__(self, speed: float, direction_deg: float, turbulence: float, seed: int):
        self.speed = float(speed)
        self.direction_deg = float(direction_deg)
        self.turbulence = float(turbulence)
        # map frame: the wind blows toward direction + 180 deg (compass), x east, y north
        to = math.radians(self.direction_deg + 180.0)
        self.mean = np.array([self.speed * math.sin(to), self.speed * math.cos(to)])
        self._rng = np.random.default_rng([int(seed), 0x57D])
        self._gust = np.zeros(2)
        self._estimate = self.mean.copy()  # the I term took the steady wind before engaging
        self._push = np.zeros(2)
        self._offset = np.zeros(2)

    def describe(self) -> str:
        return f"wind {self.speed:g} m/s from {self.direction_deg:g} deg, turbulence {self.turbulence:g} m/s"

    def displacement_bound(self) -> float:
        """m: how far the wind can move the vehicle off the model's path over any time (twice the
        clipped position error): the tracking error it needs."""
        return 2.0 * MAX_OFFSET_M * self.turbulence

    def velocities(self, n: int, dt: float) -> np.ndarray:
        """The next n fine steps of dt s: the disturbance velocity (n, 2), m/s, map frame."""
        out = np.zeros((n, 2))
        sigma = self.turbulence
        if sigma <= 0.0:
            return out
        a_g = math.exp(-dt / GUST_TAU_S)
        noise = sigma * math.sqrt(1.0 - a_g * a_g)
        a_i = -math.expm1(-dt / INTEGRAL_TAU_S)
        a_v = -math.expm1(-dt / VELOCITY_TAU_S)
        cap = 3.0 * sigma
        limit = MAX_OFFSET_M * sigma
        for i in range(n):
            self._gust = np.clip(a_g * self._gust + noise * self._rng.standard_normal(2), -cap, cap)
            wind = self.mean + self._gust
            self._estimate += (wind - self._estimate) * a_i
            self._push += (COUPLING * (wind - self._estimate) - self._push) * a_v
            before = self._offset.copy()
            off = self._offset + (self._push - self._offset / POSITION_TAU_S) * dt
            r = math.hypot(off[0], off[1])
            if r > limit:
                off *= limit / r
            self._offset = off
            out[i] = (off - before) / dt
        return out
