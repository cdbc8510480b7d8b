"""The vehicle model: how the vehicle answers a speed and yaw-rate command, one model for the
planner's rollouts and the built-in SITL's vehicle, so that the two cannot disagree.

Its parameters are ``VehicleParams`` (the TOML ``[vehicle]`` section, the names ``companion
identify`` writes); their defaults are the paper's ideal unicycle (eq. 1), which answers at once:
the speed goes to the command at up to u_v,max, the yaw rate is the command, clipped to
u_theta,max. For that vehicle :func:`respond` is eq. (1) integrated in closed form over the whole
period (``companion.core.kinematics``), exactly as the SITL always did, and the planner keeps
its own exact rollouts (``companion.core.kernels.rollout_rows``): nothing below runs.

Any other vehicle (``is_ideal`` False) steps on a fine grid of ``FINE_DT`` s. Per fine step, with
``u_v``, ``u_w`` the commands in force ``speed_delay_s`` and ``yaw_delay_s`` ago (the commands
still in flight are part of the state, :class:`ModelState`):

- speed: a reference ``r`` ramps toward ``clip(u_v, -reverse_speed_max, v_max)`` at ``accel_max`` while ``|r|``
  grows and ``decel_max`` while it shrinks (ArduRover's ATC_ACCEL_MAX / ATC_DECEL_MAX on its
  desired speed); the speed ``v`` follows ``r`` with the time constant ``speed_tau_s``:
  ``v += (r - v) (1 - exp(-FINE_DT / speed_tau_s))``;
- yaw rate: the target ``q = clip(g(v) u_w, -b(v), b(v))`` with the gain
  ``g(v) = min(|v| / yaw_gain_speed, 1)`` (1 when yaw_gain_speed is 0: ArduRover's Ackermann
  steering under MOT_SPD_SCA_BASE turns at about v / 1 m/s times the command, a curvature
  command) and the bound ``b(v) = min(yaw_rate_max, |v| / turn_radius_min,
  lateral_accel_max / |v|)`` (a bound that is 0 in the parameters is off); ``w`` follows ``q``
  with ``yaw_tau_s`` and is held within ``b(v)`` (the curvature and lateral-acceleration limits
  hold at every instant, also while the speed falls); the heading turns at ``w`` over the step.
  ``v`` in both is the step's mean speed. A car (turn_radius_min > 0) therefore cannot turn at
  standstill;
- course: the direction of motion ``c`` follows the heading with ``course_tau_s`` (kept within pi
  of it, :func:`relative_course`; a copter:
  ArduCopter turns the body-frame velocity target into north-east once, on receipt, and its
  velocity loop lags it, so the motion trails the heading in a turn); 0: ``c`` is the heading;
- position: an arc of length ``|v_mean| FINE_DT`` along the course, turning by the course's
  change over the step (exact for a constant speed and turn rate within the step), plus a
  disturbance velocity that only the SITL knows (a copter's wind, ``sim.vehicle_models``).

The model is the vehicle: the SITL's truth and the planner's prediction are this arithmetic, and
the planner rolls out its candidates with the same compiled step (:func:`rollout_model`), from the
state the vehicle is in, commands in flight included. What the model leaves out of a real vehicle
(ArduRover's speed overshoot, ArduCopter's yaw overshoot and its speed loss in turns, wind) is
the tracking error, bounded by ``tracking_error_m``: the planner shrinks every free disk by it
(why that keeps Prop. 4.1: ``companion.core.planner``'s docstring).

Frame: map frame, x east, y north, angles counter-clockwise from east (companion/DESIGN.md §2).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numba import njit, prange

from companion.core.config import VehicleParams
from companion.core.kinematics import advance

FINE_DT = 0.02  # s, the model's step (the delays are rounded to it); 5 per 0.1 s control period
REST_SNAP = 1e-3  # m/s: with the reference at 0, a speed below this is 0 (the lag never gets there; what
# it would still roll, at most REST_SNAP * speed_tau_s, is under half a millimetre)
IDEAL_SUBSTEPS = 10  # truth points per step of the ideal vehicle (its closed form has no fine steps)

# the VehicleParams fields that make the model (d0 is the planner's; the rest are the unicycle's)
MODEL_FIELDS = (
    "decel_max",
    "yaw_delay_s",
    "yaw_tau_s",
    "speed_delay_s",
    "speed_tau_s",
    "turn_radius_min",
    "lateral_accel_max",
    "yaw_gain_speed",
    "course_tau_s",
    "reverse_speed_max",
)


def is_ideal(vp: VehicleParams) -> bool:
    """The paper's unicycle: every model field at its default (decel_max 0 or equal to accel_max).
    rest_speed and tracking_error_m are not the response: they do not make it a lagged model."""
    default = VehicleParams()
    for name in MODEL_FIELDS:
        value, ideal = getattr(vp, name), getattr(default, name)
        if name == "decel_max" and value in (0.0, vp.accel_max):
            continue
        if value != ideal:
            return False
    return True


def car_like(vp: VehicleParams) -> bool:
    """A vehicle that cannot turn at standstill (a minimum turn radius or a yaw gain that scales
    with the speed): no turn in place, its rest moves are forward arcs."""
    return vp.turn_radius_min > 0.0 or vp.yaw_gain_speed > 0.0


def yaw_command_max(vp: VehicleParams) -> float:
    """The largest |yaw-rate command| the vehicle takes (rad/s). A yaw gain below 1 is made up by a
    larger command, up to the steering lock: yaw_gain_speed / turn_radius_min."""
    if vp.yaw_gain_speed > 0.0 and vp.turn_radius_min > 0.0:
        return max(vp.yaw_rate_max, vp.yaw_gain_speed / vp.turn_radius_min)
    return vp.yaw_rate_max


class Model(NamedTuple):
    """The model's constants as the compiled steps take them (:func:`model_of`)."""

    dt: float  # s, FINE_DT
    v_max: float  # m/s
    v_min: float  # m/s, -reverse_speed_max
    accel: float  # m/s^2, while |r| grows
    decel: float  # m/s^2, while |r| shrinks
    yaw_rate_max: float  # rad/s, bound on the yaw rate reached
    yaw_cmd_max: float  # rad/s, bound on the command taken
    speed_delay: int  # fine steps
    yaw_delay: int  # fine steps
    speed_alpha: float  # 1 - exp(-dt / speed_tau_s), 1: no lag
    yaw_alpha: float
    course_alpha: float
    turn_radius_min: float  # m, 0: none
    lateral_accel_max: float  # m/s^2, 0: none
    yaw_gain_speed: float  # m/s, 0: gain 1


def _alpha(tau: float) -> float:
    return 1.0 if tau <= 0.0 else -math.expm1(-FINE_DT / tau)


def model_of(vp: VehicleParams) -> Model:
    """The compiled steps' constants of ``vp``."""
    return Model(
        FINE_DT,
        float(vp.v_max),
        -float(vp.reverse_speed_max),
        float(vp.accel_max),
        float(vp.decel_max if vp.decel_max > 0.0 else vp.accel_max),
        float(vp.yaw_rate_max),
        float(yaw_command_max(vp)),
        int(round(vp.speed_delay_s / FINE_DT)),
        int(round(vp.yaw_delay_s / FINE_DT)),
        _alpha(vp.speed_tau_s),
        _alpha(vp.yaw_tau_s),
        _alpha(vp.course_tau_s),
        float(vp.turn_radius_min),
        float(vp.lateral_accel_max),
        float(vp.yaw_gain_speed),
    )


def fine_steps(dt: float) -> int:
    """Fine steps in ``dt`` seconds; ``dt`` must be a whole number of them."""
    n = int(round(dt / FINE_DT))
    if n < 1 or abs(n * FINE_DT - dt) > 1e-9:
        raise ValueError(f"a lagged vehicle model steps whole multiples of {FINE_DT} s, got dt = {dt}")
    return n


# ---------------------------------------------------------------------------------------------
# the state


# indices into the state vector
X, Y, THETA, V, W, R, COURSE = range(7)


@dataclass(frozen=True)
class ModelState:
    """The vehicle's state: ``s`` (7,) = x, y (m), heading theta (rad), speed v (m/s, along the
    course), yaw rate w (rad/s), speed reference r (m/s), course (rad, the direction of motion);
    the commands in flight, oldest first: speed ``qv`` (speed_delay,) and yaw rate ``qw``
    (yaw_delay,) fine-step commands still to act. The ideal vehicle has no queues and r = v."""

    s: np.ndarray
    qv: np.ndarray
    qw: np.ndarray

    @staticmethod
    def at(model: Model, x: float, y: float, theta: float, v: float = 0.0) -> ModelState:
        """At pose (x, y, theta) moving at v along the heading, turning at 0, nothing in flight
        but commands equal to v and 0 (as if held for long)."""
        return ModelState(
            np.array([x, y, theta, v, 0.0, v, theta]), np.full(model.speed_delay, v), np.zeros(model.yaw_delay)
        )

    def copy(self) -> ModelState:
        return ModelState(self.s.copy(), self.qv.copy(), self.qw.copy())


# ---------------------------------------------------------------------------------------------
# the compiled step


@njit(cache=True, nogil=True, inline="always")
def yaw_gain(model, v):
    """Steady yaw rate reached per unit of command at speed v."""
    if model.yaw_gain_speed > 0.0:
        return min(abs(v) / model.yaw_gain_speed, 1.0)
    return 1.0


@njit(cache=True, nogil=True, inline="always")
def yaw_bound(model, v):
    """The largest |yaw rate| at speed v: yaw_rate_max, |v| / turn_radius_min, a_lat / |v|."""
    b = model.yaw_rate_max
    av = abs(v)
    if model.turn_radius_min > 0.0:
        b = min(b, av / model.turn_radius_min)
    if model.lateral_accel_max > 0.0 and av > 0.0:
        b = min(b, model.lateral_accel_max / av)
    return b


@njit(cache=True, nogil=True, inline="always")
def _wrap(a):
    return (a + math.pi) % (2.0 * math.pi) - math.pi


@njit(cache=True, nogil=True, inline="always")
def speed_step(model, v, r, uv):
    """One fine step of the speed axis under the delayed command uv: (v, r) after it."""
    if uv > model.v_max:
        uv = model.v_max
    elif uv < model.v_min:
        uv = model.v_min
    grow = uv * r >= 0.0 and abs(uv) > abs(r)
    lim = (model.accel if grow else model.decel) * model.dt
    dr = uv - r
    if dr > lim:
        dr = lim
    elif dr < -lim:
        dr = -lim
    r2 = r + dr
    v2 = v + (r2 - v) * model.speed_alpha
    if r2 == 0.0 and abs(v2) < REST_SNAP:
        v2 = 0.0
    return v2, r2


@njit(cache=True, nogil=True)
def fine_step(model, state, u, e):
    """One fine step from ``state`` = (x, y, th, v, w, r, c) under the delayed commands u = (uv,
    uw) with the disturbance velocity e = (ex, ey) (m/s, map frame; 0 for the planner). Returns
    the state after it and the path length."""
    x, y, th, v, w, r, c = state
    uv, uw = u
    ex, ey = e
    dt = model.dt
    v2, r2 = speed_step(model, v, r, uv)
    vm = 0.5 * (v + v2)
    q = yaw_gain(model, vm) * uw
    b = yaw_bound(model, vm)
    if q > b:
        q = b
    elif q < -b:
        q = -b
    w2 = w + (q - w) * model.yaw_alpha
    # the bound holds at once (a car's curvature is its steering's whatever the speed does): a
    # rate that lagged behind a bound shrinking with the speed is cut to it
    if w2 > b:
        w2 = b
    elif w2 < -b:
        w2 = -b
    th2 = th + w2 * dt
    if model.course_alpha >= 1.0:
        c2 = th2
    else:
        c2 = c + (th2 - c) * model.course_alpha  # c within pi of th (relative_course)
    half = 0.5 * (c2 - c)
    length = vm * dt
    if abs(half) > 0.01:
        chord = length * math.sin(half) / half
    else:  # sin(h) / h to 2e-16 (the next term is h^6 / 5040)
        h2 = half * half
        chord = length * (1.0 - h2 / 6.0 + h2 * h2 / 120.0)
    mid = c + half
    x2 = x + chord * math.cos(mid)
    y2 = y + chord * math.sin(mid)
    seg = abs(length)
    if ex != 0.0 or ey != 0.0:
        x2 += ex * dt
        y2 += ey * dt
        seg += math.hypot(ex, ey) * dt
    return (x2, y2, th2, v2, w2, r2, c2), seg


@njit(cache=True, nogil=True, inline="always")
def _push(queue, u):
    """The command in flight that acts now (the queue's oldest; ``u`` itself with no delay), the
    queue shifted by one with ``u`` appended."""
    n = queue.shape[0]
    if n == 0:
        return u
    out = queue[0]
    for j in range(n - 1):
        queue[j] = queue[j + 1]
    queue[n - 1] = u
    return out


@njit(cache=True, nogil=True)
def respond_fine(model, s, queues, u, dist, out):
    """Hold the commands u = (uv, uw) for n = out.shape[0] fine steps from state s (7,) with the
    commands in flight ``queues`` = (qv, qw) (updated in place, oldest first) and the
    disturbance velocities dist (n, 2). Writes per fine step x, y, th, v, w, r, c, path length
    and the mid-step position into out (n, 10) and the final state into s."""
    qv, qw = queues
    uv, uw = u
    x, y, th, v, w, r, c = s[0], s[1], s[2], s[3], s[4], s[5], s[6]
    for i in range(out.shape[0]):
        dv = _push(qv, uv)
        dw = _push(qw, uw)
        x0, y0 = x, y
        (x, y, th, v, w, r, c), seg = fine_step(model, (x, y, th, v, w, r, c), (dv, dw), (dist[i, 0], dist[i, 1]))
        out[i, 0], out[i, 1], out[i, 2], out[i, 3], out[i, 4] = x, y, th, v, w
        out[i, 5], out[i, 6], out[i, 7] = r, c, seg
        out[i, 8], out[i, 9] = 0.5 * (x0 + x), 0.5 * (y0 + y)
    s[0], s[1], s[2], s[3], s[4], s[5], s[6] = x, y, th, v, w, r, c


def relative_course(theta: float, course: float, reference: float) -> float:
    """The course as the model carries it: within pi of the heading ``theta`` (both may be
    wrapped apart, e.g. theta just past -pi and the course just short of pi), keeping its lag
    behind ``reference``, the heading it was computed with: theta + wrap(course - reference)."""
    return theta + float(_wrap(course - reference))


def odometry_speed(v: float, theta: float, course: float) -> float:
    """The forward speed a speed estimate reports of a vehicle moving at v along ``course`` with
    heading ``theta``: the projection on the heading (as the service reads LOCAL_POSITION_NED),
    negative backing up."""
    return v * math.cos(theta - course)


def clip_command(vp: VehicleParams, v_cmd: float, w_cmd: float) -> tuple[float, float]:
    """The command as the vehicle takes it: speed in [-reverse_speed_max, v_max], yaw rate within
    :func:`yaw_command_max`; NaN or infinite counts as 0."""
    v = float(v_cmd) if math.isfinite(v_cmd) else 0.0
    w = float(w_cmd) if math.isfinite(w_cmd) else 0.0
    w_max = yaw_command_max(vp)
    return min(max(v, -vp.reverse_speed_max), vp.v_max), min(max(w, -w_max), w_max)


def respond(
    vp: VehicleParams,
    state: ModelState,
    v_cmd: float,
    w_cmd: float,
    dt: float,
    disturbance: np.ndarray | None = None,
) -> tuple[ModelState, np.ndarray]:
    """The vehicle's answer to holding ``v_cmd`` (m/s), ``w_cmd`` (rad/s) for ``dt`` s: the new
    state and the truth points along the way, (n, 2) m, the last one the new position.

    The ideal vehicle: speed reached at the constant acceleration clip((v_cmd - v) / dt,
    +-accel_max), yaw rate clip(w_cmd, +-yaw_rate_max), eq. (1) in closed form, 10 points. Any
    other: ``fine_steps(dt)`` steps of :func:`fine_step` (``disturbance``: (n, 2) m/s per fine step,
    or None), two points per step (mid and end). ``v_cmd``, ``w_cmd`` are clipped by
    :func:`clip_command` first."""
    v_cmd, w_cmd = clip_command(vp, v_cmd, w_cmd)
    s = state.s
    if is_ideal(vp):
        a = min(max((v_cmd - s[V]) / dt, -vp.accel_max), vp.accel_max)
        pts = np.empty((IDEAL_SUBSTEPS, 2))
        x = y = th = v = 0.0
        for k in range(1, IDEAL_SUBSTEPS + 1):
            x, y, th, v = advance(s[X], s[Y], s[THETA], s[V], a, w_cmd, dt * k / IDEAL_SUBSTEPS, vp.v_max)
            pts[k - 1] = x, y
        return ModelState(np.array([x, y, th, v, w_cmd, v, th]), state.qv, state.qw), pts
    model = model_of(vp)
    n = fine_steps(dt)
    if state.qv.shape[0] != model.speed_delay or state.qw.shape[0] != model.yaw_delay:
        raise ValueError("the state's commands in flight do not match the model's delays")
    out = np.empty((n, 10))
    dist = np.zeros((n, 2)) if disturbance is None else np.ascontiguousarray(disturbance, dtype=np.float64)
    new = state.copy()
    respond_fine(model, new.s, (new.qv, new.qw), (v_cmd, w_cmd), dist, out)
    pts = np.empty((2 * n, 2))
    pts[0::2] = out[:, 8:10]
    pts[1::2] = out[:, 0:2]
    return new, pts


# ---------------------------------------------------------------------------------------------
# the planner's rollout


class ModelPlan(NamedTuple):
    """The commands a rollout flies (:func:`rollout_model`): speed commands u_v (C, S), one per
    control period; yaw rates w_des (P, S), candidate ci taking row ``row[ci]`` (C,); with
    ``compensate`` those are the desired rates, turned into commands by :func:`_compensate`,
    otherwise they are the commands."""

    u_v: np.ndarray
    w_des: np.ndarray
    row: np.ndarray
    compensate: bool


class ModelStart(NamedTuple):
    """Where a rollout starts: the state vector s (7,) and the commands in flight qv, qw (oldest
    first), as :class:`ModelState`."""

    s: np.ndarray
    qv: np.ndarray
    qw: np.ndarray


@njit(cache=True, nogil=True, inline="always")
def _delayed(queue, u, ci, n, m, delay):
    """The command acting at fine step n of a rollout: still in flight (queue) or planned (u)."""
    if n < delay:
        return queue[n]
    return u[ci, (n - delay) // m]


@njit(cache=True, nogil=True, inline="always")
def quiet_from(start, u_v, ci, m, delay):
    """The fine step from which every speed command acting in candidate ci's rollout is 0 (the
    queue's last nonzero one has acted and its last nonzero planned one too)."""
    q = 0
    for j in range(start.qv.shape[0]):
        if start.qv[j] != 0.0:
            q = j + 1
    for k in range(u_v.shape[1] - 1, -1, -1):
        if u_v[ci, k] != 0.0:
            q = max(q, (k + 1) * m + delay)
            break
    return q


@njit(cache=True, nogil=True)
def _speeds(model, start, u_v, ci, m, speeds):
    """The fine-step speeds of candidate ci's speed commands ((S m + 1,) into ``speeds``): the
    speed axis does not depend on the yaw, so the yaw compensation can look ahead at them."""
    n_fine = u_v.shape[1] * m
    v, r = start.s[3], start.s[5]
    speeds[0] = v
    quiet = quiet_from(start, u_v, ci, m, model.speed_delay)
    for n in range(n_fine):
        if n >= quiet and v == 0.0 and r == 0.0:
            speeds[n + 1] = 0.0  # at rest for good
            continue
        v, r = speed_step(model, v, r, _delayed(start.qv, u_v, ci, n, m, model.speed_delay))
        speeds[n + 1] = v


@njit(cache=True, nogil=True)
def _compensate(model, w_des, row, ci, m, speeds, out_uw):
    """The yaw commands of candidate ci: each period's desired rate bounded by the model's bound
    at the speed while it acts (a yaw_delay later: the mean of ``speeds``, its fine-step speeds,
    over those steps) and divided by the yaw gain there, so the rate reached is the desired
    one where the vehicle can turn that fast."""
    s = out_uw.shape[1]
    n_fine = s * m
    for k in range(s):
        a = k * m + model.yaw_delay
        if a >= n_fine:
            vm = speeds[n_fine]
        else:
            b = min(a + m, n_fine)
            acc = 0.0
            for i in range(a, b):
                acc += 0.5 * (speeds[i] + speeds[i + 1])
            vm = acc / (b - a)
        g = yaw_gain(model, vm)
        bd = yaw_bound(model, vm)
        wd = w_des[row[ci], k]
        if wd > bd:
            wd = bd
        elif wd < -bd:
            wd = -bd
        u = wd / g if g > 1e-9 else 0.0
        if u > model.yaw_cmd_max:
            u = model.yaw_cmd_max
        elif u < -model.yaw_cmd_max:
            u = -model.yaw_cmd_max
        out_uw[ci, k] = u


@njit(cache=True, nogil=True, parallel=True)
def rollout_model(start, model, plan, m, speeds, out, out_uw):
    """Roll every candidate's commands ``plan`` (:class:`ModelPlan`; control periods of m fine
    steps) out through the model, from ``start`` (ModelStart).

    speeds     : (C, S m + 1) float64 work space: the fine-step speeds, computed once per
                 distinct row of u_v (eq. 8's turns share their speed commands) with ``compensate``.
    out      : Paths at the control periods: positions (C, S+1, 2), the path length of each
               period (C, S), speed and heading (C, S+1).
    out_uw   : (C, S) the yaw commands flown.

    Once a candidate is at rest for good (speed and reference 0, every speed command still to act
    0) its position cannot change: the remaining samples repeat it (path length 0, speed 0) and
    the heading is no longer integrated (out.theta keeps the heading of that moment).
    """
    out_xy, out_len, out_v, out_th = out.xy, out.seg_len, out.v, out.theta
    u_v, w_des, row, compensate = plan.u_v, plan.w_des, plan.row, plan.compensate
    c_n, s_n = u_v.shape
    same = np.empty(c_n, np.int64)  # the first candidate with the same speed commands
    distinct = np.empty(c_n, np.int64)
    n_distinct = 0
    if compensate:
        for ci in range(c_n):
            same[ci] = ci
            for j in range(n_distinct):
                cj = distinct[j]
                equal = True
                for k in range(s_n):
                    if u_v[ci, k] != u_v[cj, k]:
                        equal = False
                        break
                if equal:
                    same[ci] = cj
                    break
            if same[ci] == ci:
                distinct[n_distinct] = ci
                n_distinct += 1
        for j in prange(n_distinct):
            _speeds(model, start, u_v, distinct[j], m, speeds[distinct[j]])
    for ci in prange(c_n):
        if compensate:
            _compensate(model, w_des, row, ci, m, speeds[same[ci]], out_uw)
        else:
            for k in range(s_n):
                out_uw[ci, k] = w_des[row[ci], k]
        x, y, th, v = start.s[0], start.s[1], start.s[2], start.s[3]
        w, r, c = start.s[4], start.s[5], start.s[6]
        out_xy[ci, 0, 0] = x
        out_xy[ci, 0, 1] = y
        out_v[ci, 0] = v
        out_th[ci, 0] = th
        n = 0
        quiet = quiet_from(start, u_v, ci, m, model.speed_delay)
        for k in range(s_n):
            if n >= quiet and v == 0.0 and r == 0.0:
                out_xy[ci, k + 1, 0] = x
                out_xy[ci, k + 1, 1] = y
                out_v[ci, k + 1] = 0.0
                out_th[ci, k + 1] = th
                out_len[ci, k] = 0.0
                continue
            length = 0.0
            for _ in range(m):
                dv = _delayed(start.qv, u_v, ci, n, m, model.speed_delay)
                dw = _delayed(start.qw, out_uw, ci, n, m, model.yaw_delay)
                (x, y, th, v, w, r, c), seg = fine_step(model, (x, y, th, v, w, r, c), (dv, dw), (0.0, 0.0))
                length += seg
                n += 1
            out_xy[ci, k + 1, 0] = x
            out_xy[ci, k + 1, 1] = y
            out_v[ci, k + 1] = v
            out_th[ci, k + 1] = th
            out_len[ci, k] = length
