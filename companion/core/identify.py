"""Vehicle response identification: delays, lags and limits of speed and yaw rate, from a log.

Pure (no I/O, no clock): the caller passes the commanded and the measured series as arrays and
gets a :class:`VehicleFit` back. ``companion identify`` (companion/commands/identify.py) reads
them from a recording; the response test (sim/response_test.py) flies a command sequence that
excites every term below.

The model, one per axis (speed ``v`` and yaw rate ``w``, map frame, CCW positive); ``u`` is the
command, held from one setpoint to the next (zero-order hold)::

    r(t)  = limit(gain * u(t - delay))   a pure delay, a gain, then the axis' limits
    y'(t) = (r(t) - y(t)) / tau          a first-order lag (tau = 0: y = r)

- speed: gain 1; ``limit`` is a rate limiter (``|r|`` grows by at most ``accel_max`` and shrinks
  by at most ``decel_max``, m/s^2, as ArduRover's ATC_ACCEL_MAX / ATC_DECEL_MAX limit its desired
  speed) and ``|r| <= v_max``;
- yaw rate: ``gain(|v|)``, the steady share of the command the vehicle reaches at its speed
  (:func:`yaw_gain`; 1 for a vehicle that follows, below 1 for ArduRover's Ackermann steering
  under 1 m/s), and ``|r| <= min(yaw_rate_max, lateral_accel_max / |v|, |v| / turn_radius_min)``
  (:func:`yaw_limit`), ``v`` the model's own speed; ``turn_radius_min = 0`` means the vehicle
  turns on the spot (no radius bound).

How each figure is found (all on a uniform grid of ``dt`` seconds, commands zero-order held and
averaged over each grid interval, odometry linearly interpolated):

- *steady windows*: every stretch where both commands stay constant for at least
  ``min_hold_s``; its last ``tail`` fraction is taken as settled. From them come the speed and
  turn limits: ``v_max`` (largest steady speed), ``yaw_rate_max`` (largest steady |w|),
  ``lateral_accel_max`` (largest steady |v w|), ``turn_radius_min`` (smallest steady |v| / |w|
  while moving, or 0 when the vehicle turned at standstill), and, per commanded speed, the yaw
  gain and any saturation (:func:`turn_levels`: a larger command getting a smaller share of
  itself is a ceiling, the same share is a gain). A limit *binds* when a saturation sits on it;
  a limit that never binds is the most the log showed (``binding`` False), reported but not
  applied in the model (clipping there would invent a saturation).
- *delay, tau* (both axes) and *accel_max, decel_max* (speed): least squares of the model's
  simulated response against the measurement (a full coarse grid, then finer ones around the
  best, every candidate simulated by a compiled kernel). An acceleration limit the fitted model
  never reaches is reported as the largest acceleration seen in the log instead (``binding``
  False).
- *rest_speed*: the 95th percentile of |v| while the speed command has been 0 for at least
  ``rest_hold_s`` and the model has come to rest (|v_model| < 5 mm/s).
- *yaw_gain_speed* (companion.core.vehicle's gain min(|v| / yaw_gain_speed, 1)): when the moving
  turn levels fall short of their commands (gain < 0.9 at the slowest), the median of
  v / gain over the levels below 1 (ArduRover's Ackermann steering: 1 m/s); 0 otherwise.
- *course_tau_s*: with the speed across the heading given (left positive), the median over the
  steady turns while moving of atan(trail / |v|) / |w|, trail the speed across the heading toward
  the outside of the turn (the direction of motion trailing the heading by a first-order lag:
  ArduCopter, 0.54 s); 0 when under 0.05 s.

The ``[vehicle]`` section (:meth:`VehicleFit.vehicle_section`) writes the model: a turn radius or
lateral-acceleration limit that never bound is written as 0 (off; the most the log showed goes in
the comment), except the smallest radius of a vehicle that did not turn at standstill (a car:
its steering lock is at most that); tracking_error_m is the planner's margin, not fitted.

Goodness: the RMS of the model's prediction from the commands alone (the speed that sets the yaw
gain and limits is the model's own) against the measurement, per axis, beside the RMS of the
ideal unicycle (``y = u``) on the same samples.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numba import njit
from numpy.typing import ArrayLike

#: the keys of the ``[vehicle]`` section ``companion identify`` writes (the vehicle model's names)
VEHICLE_KEYS = (
    "v_max",
    "accel_max",
    "decel_max",
    "yaw_rate_max",
    "yaw_delay_s",
    "yaw_tau_s",
    "speed_delay_s",
    "speed_tau_s",
    "turn_radius_min",
    "lateral_accel_max",
    "yaw_gain_speed",
    "course_tau_s",
    "reverse_speed_max",
    "rest_speed",
)
GAIN_SHORT = 0.9  # a turn level whose gain is below this falls short of its command (a car's yaw gain)
COURSE_LAG_MIN_S = 0.05  # s: a smaller fitted course lag is written as 0 (none)

FOLLOWED = 0.9  # a steady window followed its command when |y| >= FOLLOWED |u| (same sign)
TURN_CMD_MIN = 0.05  # rad/s: smaller yaw-rate commands are "not turning"
MOVING_MIN = 0.05  # m/s: steady speeds above this (and above 2x the rest speed) are "moving"
REVERSE_MASK_S = 5.0  # s after a negative speed command that the speed fit leaves out
REST_SETTLED = 0.005  # m/s: the model counts as at rest below this


class IdentifyError(ValueError):
    """The series cannot be identified (too short, no setpoints, no odometry): the reason."""


@dataclass(frozen=True)
class Grid:
    """Commands and measurements on one uniform time grid. Arrays are (N,)."""

    t: np.ndarray  # s
    u_v: np.ndarray  # m/s, speed command (zero-order hold)
    u_w: np.ndarray  # rad/s, yaw-rate command
    y_v: np.ndarray  # m/s, measured forward speed (linear interpolation)
    y_w: np.ndarray  # rad/s, measured yaw rate
    valid: np.ndarray  # bool: odometry on both sides within max_gap_s and the command fresh
    dt: float
    dropped: int = 0  # input rows left out (not finite, or out of time order)

    @property
    def n(self) -> int:
        return len(self.t)


@dataclass(frozen=True)
class SteadyWindow:
    """The settled tail of a stretch of constant commands."""

    t0: float
    t1: float
    v_cmd: float
    w_cmd: float
    v_mean: float
    w_mean: float

    @property
    def turning(self) -> bool:
        return abs(self.w_cmd) >= TURN_CMD_MIN

    @property
    def yaw_followed(self) -> bool:
        return self.w_cmd * self.w_mean > 0 and abs(self.w_mean) >= FOLLOWED * abs(self.w_cmd)

    @property
    def speed_followed(self) -> bool:
        return self.v_cmd * self.v_mean > 0 and abs(self.v_mean) >= FOLLOWED * abs(self.v_cmd)


@dataclass(frozen=True)
class AxisFit:
    """One axis' fitted response. ``rms``: model vs measurement on the fitted samples; ``rms_ideal``:
    the ideal unicycle (y = u) on the same samples; ``fit_percent``: 100 (1 - rms / std(y))."""

    delay_s: float
    tau_s: float
    rms: float
    rms_ideal: float
    fit_percent: float
    samples: int


@dataclass(frozen=True)
class Limit:
    """A fitted limit: its value (NaN: not measured in this log), whether the log shows it binding
    (False: the most the log showed: the vehicle may do more, or for turn_radius_min turn tighter;
    a turn on the spot counts as binding: 0 is then measured) and how it was found."""

    value: float
    binding: bool
    how: str


@dataclass
class VehicleFit:
    """What :func:`identify` found. ``series`` holds the grid and the model's response for plots:
    t, u_v, u_w, y_v, y_w, model_v, model_w, mask_v, mask_w."""

    speed: AxisFit
    yaw: AxisFit
    limits: dict[str, Limit]
    turned_at_standstill: bool | None  # None: the log has no turn command at standstill
    standstill_yaw_rate: float  # rad/s, the largest steady |w| while commanded to turn at rest
    speed_gain: float  # median steady v / v_cmd going straight (1: follows; NaN: no such window)
    reverse_ratio: float  # steady v / v_cmd under negative speed commands (NaN: none commanded)
    rest_yaw_rate: float  # rad/s, p95 |w| at rest, not turning (NaN: no such samples)
    heading_lag_s: float  # s of command the heading is behind its integral at the end of a turn from 0 (NaN: none)
    heading_lag_model_s: float  # the same for the fitted model (a first-order rate lag keeps delay + tau)
    lateral_speed: float  # m/s, p95 |velocity across the heading| on every fitted sample (NaN: not given)
    rest_lateral_speed: float  # m/s, the same at rest (drift: a copter in wind)
    rest_samples: int
    accel_seen: float  # m/s^2, largest acceleration (p99 of the smoothed derivative) in the log
    decel_seen: float
    windows: list[SteadyWindow]
    turn_levels: list[TurnLevel]
    moving_min: float  # m/s: steady speeds above this count as moving
    series: dict[str, np.ndarray] = field(repr=False)
    yaw_gain_speed: float = 0.0  # m/s, the speed below which the yaw gain is v / it (0: follows at every speed)
    course_tau_s: float = 0.0  # s, the course's lag behind the heading (0: none, or not given)
    dt: float = 0.02
    duration_s: float = 0.0
    dropped: int = 0

    def vehicle_section(self) -> dict[str, float | None]:
        """The ``[vehicle]`` keys (:data:`VEHICLE_KEYS`); None where the log could not tell."""
        lim = self.limits

        def val(x: float) -> float | None:
            return None if not math.isfinite(x) else float(x)

        out: dict[str, float | None] = {
            "v_max": val(lim["v_max"].value),
            "accel_max": val(lim["accel_max"].value),
            "decel_max": val(lim["decel_max"].value),
            "yaw_rate_max": val(lim["yaw_rate_max"].value),
            "yaw_delay_s": val(self.yaw.delay_s),
            "yaw_tau_s": val(self.yaw.tau_s),
            "speed_delay_s": val(self.speed.delay_s),
            "speed_tau_s": val(self.speed.tau_s),
            "turn_radius_min": val(lim["turn_radius_min"].value),
            "lateral_accel_max": val(lim["lateral_accel_max"].value),
            "yaw_gain_speed": val(self.yaw_gain_speed),
            "course_tau_s": val(self.course_tau_s),
            "reverse_speed_max": self.reverse_followed(),
            "rest_speed": val(lim["rest_speed"].value),
        }
        for key in self.switched_off():
            out[key] = 0.0
        if out["yaw_gain_speed"] and not out["turn_radius_min"]:
            out["yaw_gain_speed"] = 0.0  # (cannot happen: such a vehicle does not turn at standstill)
        return out

    def reverse_followed(self) -> float:
        """m/s: the fastest steady reverse command the vehicle followed (|v| >= FOLLOWED |v_cmd|,
        backing up); 0 when it never backed up as commanded (or was never asked to)."""
        backed = [
            abs(w.v_cmd)
            for w in self.windows
            if not w.turning and w.v_cmd < 0 and w.v_mean * w.v_cmd > 0 and abs(w.v_mean) >= FOLLOWED * abs(w.v_cmd)
        ]
        return float(max(backed, default=0.0))

    def switched_off(self) -> list[str]:
        """The turn limits the model leaves off (written 0): never seen binding, and not a car's
        smallest radius (a vehicle that did not turn at standstill keeps it as its lock)."""
        out = []
        lim = self.limits
        for key in ("turn_radius_min", "lateral_accel_max"):
            x = lim[key].value
            if not math.isfinite(x) or lim[key].binding or x == 0.0:
                continue
            if key == "turn_radius_min" and (self.turned_at_standstill is False or self.yaw_gain_speed > 0):
                continue
            out.append(key)
        return out


# --- the grid -----------------------------------------------------------------------------------


def _clean(t: np.ndarray, *cols: np.ndarray) -> tuple[np.ndarray, list[np.ndarray], int]:
    """Rows with finite values, sorted by time, duplicates of a time dropped (the last kept)."""
    t = np.asarray(t, dtype=float)
    cs = [np.asarray(c, dtype=float) for c in cols]
    for c in cs:
        if c.shape != t.shape:
            raise IdentifyError(f"series of different lengths: {t.shape} and {c.shape}")
    ok = np.isfinite(t)
    for c in cs:
        ok &= np.isfinite(c)
    dropped = int((~ok).sum())
    t, cs = t[ok], [c[ok] for c in cs]
    order = np.argsort(t, kind="stable")
    t, cs = t[order], [c[order] for c in cs]
    if len(t) > 1:
        keep = np.append(t[1:] != t[:-1], True)  # the last of equal times
        dropped += int((~keep).sum())
        t, cs = t[keep], [c[keep] for c in cs]
    return t, cs, dropped


def _interval_means(tc: np.ndarray, uc: np.ndarray, t: np.ndarray, timeout_s: float) -> np.ndarray:
    """The zero-order-held command (setpoints ``uc`` at times ``tc``, 0 once a setpoint is older
    than ``timeout_s``) averaged over each grid interval (t[i-1], t[i]]; the first sample is the
    first setpoint. With the model's update ``y[i] = y[i-1] + alpha (r[i] - y[i-1])`` this is the
    exact discretisation of a first-order lag, wherever inside an interval a setpoint arrives."""
    # the held command as breakpoints: each setpoint, and a 0 where the timeout strikes first
    ends = np.append(tc[1:], np.inf)
    timed_out = ends - tc > timeout_s
    bt = np.concatenate([tc, tc[timed_out] + timeout_s])
    bu = np.concatenate([uc, np.zeros(int(timed_out.sum()))])
    order = np.argsort(bt, kind="stable")
    bt, bu = bt[order], bu[order]
    keep = np.append(True, bu[1:] != bu[:-1])  # a repeated setpoint is no breakpoint
    bt, bu = bt[keep], bu[keep]
    # F(t) = integral of the held command from bt[0] to t (piecewise linear)
    cum = np.concatenate([[0.0], np.cumsum(bu[:-1] * np.diff(bt))])
    j = np.clip(np.searchsorted(bt, t, side="right") - 1, 0, len(bt) - 1)
    f = cum[j] + bu[j] * (t - bt[j])
    out = np.empty(len(t))
    out[0] = bu[0]
    out[1:] = np.diff(f) / np.diff(t)
    # exact constants stay exact (a steady window's command must compare equal to its setpoint)
    k = np.searchsorted(bt, t, side="right") - 1
    same = np.zeros(len(t), dtype=bool)
    same[1:] = k[1:] == k[:-1]
    out[same] = bu[j[same]]
    return out


def make_grid(
    t_cmd: np.ndarray,
    v_cmd: np.ndarray,
    w_cmd: np.ndarray,
    t_odo: np.ndarray,
    v_odo: np.ndarray,
    w_odo: np.ndarray,
    *,
    dt: float = 0.02,
    stale_s: float = 1.0,
    timeout_s: float = 3.0,
    max_gap_s: float = 0.5,
) -> Grid:
    """Commands (setpoint times, speed, yaw rate; (K,) each) and odometry (times, forward speed,
    yaw rate; (M,) each) on one uniform grid of ``dt`` s from the first setpoint to the last
    odometry sample (at most ``timeout_s`` after the last setpoint).

    A command older than ``timeout_s`` counts as 0 (ArduPilot's GUIDED and the built-in SITL stop
    after 3 s without a setpoint); samples whose command is older than ``stale_s`` or whose
    odometry has a gap longer than ``max_gap_s`` are marked not valid (kept in the simulation,
    left out of every fit)."""
    if not (math.isfinite(dt) and dt > 0):
        raise IdentifyError(f"dt must be a finite number > 0, got {dt}")
    tc, (vc, wc), d1 = _clean(t_cmd, v_cmd, w_cmd)
    to, (vo, wo), d2 = _clean(t_odo, v_odo, w_odo)
    if len(tc) < 2:
        raise IdentifyError(f"{len(tc)} usable setpoints: at least 2 are needed")
    if len(to) < 2:
        raise IdentifyError(f"{len(to)} usable odometry samples: at least 2 are needed")
    t0 = tc[0]
    t1 = min(to[-1], tc[-1] + timeout_s)
    if t1 - t0 < 10 * dt:
        raise IdentifyError(
            f"setpoints and odometry overlap for {max(t1 - t0, 0.0):.3f} s: too short to identify anything"
        )
    n = int(math.floor((t1 - t0) / dt)) + 1
    t = t0 + dt * np.arange(n)
    k = np.searchsorted(tc, t, side="right") - 1  # the latest setpoint at or before t (k >= 0)
    age = t - tc[k]
    u_v = _interval_means(tc, vc, t, timeout_s)
    u_w = _interval_means(tc, wc, t, timeout_s)
    y_v = np.interp(t, to, vo)
    y_w = np.interp(t, to, wo)
    j = np.searchsorted(to, t, side="right")
    before = to[np.clip(j - 1, 0, len(to) - 1)]
    after = to[np.clip(j, 0, len(to) - 1)]
    inside = (t >= to[0]) & (t <= to[-1])
    gap_ok = np.where(j < len(to), after - before, 0.0) <= max_gap_s
    valid = inside & gap_ok & (age <= stale_s)
    return Grid(t, u_v, u_w, y_v, y_w, valid, float(dt), d1 + d2)


# --- the model ----------------------------------------------------------------------------------


def _alpha(tau: np.ndarray, dt: float) -> np.ndarray:
    tau = np.asarray(tau, dtype=float)
    with np.errstate(divide="ignore", over="ignore"):
        return np.where(tau > 0, -np.expm1(-dt / np.where(tau > 0, tau, 1.0)), 1.0)


def simulate_speed(
    u: np.ndarray,
    dt: float,
    delay_s: np.ndarray | float,
    tau_s: np.ndarray | float,
    accel_max: np.ndarray | float = math.inf,
    decel_max: np.ndarray | float = math.inf,
    v_max: float = math.inf,
    y0: float = 0.0,
) -> np.ndarray:
    """Speed response of the model to the command ``u`` ((N,), on a grid of ``dt``) for K
    parameter sets at once (each argument a scalar or (K,)); returns (K, N). ``delay_s`` is rounded
    to whole steps; the rate limiter starts from ``y0``."""
    u = np.asarray(u, dtype=float)
    d, tau, acc, dec = np.broadcast_arrays(
        np.atleast_1d(np.asarray(delay_s, dtype=float)),
        np.atleast_1d(np.asarray(tau_s, dtype=float)),
        np.atleast_1d(np.asarray(accel_max, dtype=float)),
        np.atleast_1d(np.asarray(decel_max, dtype=float)),
    )
    steps = np.maximum(np.rint(d / dt).astype(np.int64), 0)
    a = _alpha(tau, dt)
    up, down = acc * dt, dec * dt
    n, kk = len(u), len(steps)
    out = np.empty((kk, n))
    r = np.full(kk, float(y0))
    y = np.full(kk, float(y0))
    vm = float(v_max)
    for i in range(n):
        target = u[np.maximum(i - steps, 0)]
        if vm < math.inf:
            target = np.clip(target, -vm, vm)
        step = np.where(np.abs(target) < np.abs(r), down, up)
        r = r + np.clip(target - r, -step, step)
        y = y + a * (r - y)
        out[:, i] = y
    return out


def yaw_limit(v: np.ndarray, yaw_rate_max: float, lateral_accel_max: float, turn_radius_min: float) -> np.ndarray:
    """The model's bound on |yaw rate| at speed ``v`` ((N,)): min(yaw_rate_max, a_lat / |v|,
    |v| / r_min); NaN limits are left out, r_min = 0 means no radius bound."""
    v = np.abs(np.asarray(v, dtype=float))
    lim = np.full(v.shape, math.inf)
    if math.isfinite(yaw_rate_max):
        lim = np.minimum(lim, yaw_rate_max)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        if math.isfinite(lateral_accel_max):
            lim = np.minimum(lim, np.where(v > 0, lateral_accel_max / np.where(v > 0, v, 1.0), math.inf))
        if math.isfinite(turn_radius_min) and turn_radius_min > 0:
            lim = np.minimum(lim, v / turn_radius_min)
    return lim


def model_yaw_bound(limits: dict[str, Limit], v: np.ndarray) -> np.ndarray:
    """:func:`yaw_limit` with the limits the log showed binding only: a limit never reached is the
    most the log showed, not a ceiling, and clipping at it would invent a saturation."""

    def b(key: str) -> float:
        lim = limits.get(key)
        return lim.value if lim is not None and lim.binding else math.nan

    return yaw_limit(v, b("yaw_rate_max"), b("lateral_accel_max"), b("turn_radius_min"))


def simulate_yaw(
    u: np.ndarray,
    dt: float,
    delay_s: np.ndarray | float,
    tau_s: np.ndarray | float,
    bound: np.ndarray | None = None,
    y0: float = 0.0,
    gain: np.ndarray | None = None,
) -> np.ndarray:
    """Yaw-rate response to the command ``u`` ((N,)) for K (delay, tau) pairs; ``bound`` ((N,)):
    the bound on |r| at each step (:func:`yaw_limit`), None for none; ``gain`` ((N,)): the steady
    yaw rate per unit command at each step (:func:`yaw_gain`, from the speed then), None for 1.
    Returns (K, N)."""
    u = np.asarray(u, dtype=float)
    d, tau = np.broadcast_arrays(
        np.atleast_1d(np.asarray(delay_s, dtype=float)), np.atleast_1d(np.asarray(tau_s, dtype=float))
    )
    steps = np.maximum(np.rint(d / dt).astype(np.int64), 0)
    a = _alpha(tau, dt)
    n, kk = len(u), len(steps)
    out = np.empty((kk, n))
    y = np.full(kk, float(y0))
    for i in range(n):
        target = u[np.maximum(i - steps, 0)]
        if gain is not None:
            target = target * gain[i]
        if bound is not None:
            target = np.clip(target, -bound[i], bound[i])
        y = y + a * (target - y)
        out[:, i] = y
    return out


# --- fitting ------------------------------------------------------------------------------------


def _rms(err: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """RMS over the masked samples of each row of err (K, N) -> (K,)."""
    m = mask.astype(float)
    cnt = max(m.sum(), 1.0)
    return np.sqrt(((err * err) * m).sum(axis=-1) / cnt)


def steady_windows(grid: Grid, min_hold_s: float = 1.5, tail: float = 0.5) -> list[SteadyWindow]:
    """The settled tails (last ``tail`` fraction) of the stretches of constant commands that last at
    least ``min_hold_s``, with at least 80 % valid samples."""
    u_v, u_w = grid.u_v, grid.u_w
    change = np.flatnonzero((np.diff(u_v) != 0) | (np.diff(u_w) != 0)) + 1
    starts = np.concatenate([[0], change])
    ends = np.concatenate([change, [grid.n]])
    out: list[SteadyWindow] = []
    for s, e in zip(starts, ends):
        dur = (e - s) * grid.dt
        if dur < min_hold_s:
            continue
        ws = e - max(int(round((e - s) * tail)), 2)
        sl = slice(ws, e)
        ok = grid.valid[sl]
        if ok.mean() < 0.8:
            continue
        out.append(
            SteadyWindow(
                float(grid.t[ws]),
                float(grid.t[e - 1]),
                float(u_v[s]),
                float(u_w[s]),
                float(grid.y_v[sl][ok].mean()),
                float(grid.y_w[sl][ok].mean()),
            )
        )
    return out


def _observed_accels(grid: Grid, smooth_s: float = 0.2) -> tuple[float, float]:
    """(largest acceleration, largest deceleration) of the measured speed, m/s^2: p99 of the
    derivative of the speed smoothed over ``smooth_s``, where |v| grows / shrinks."""
    k = max(int(round(smooth_s / grid.dt)), 1)
    v = np.convolve(grid.y_v, np.ones(k) / k, mode="same")
    dv = np.gradient(v, grid.dt)
    inner = grid.valid.copy()
    inner[: k + 1] = False
    inner[-k - 1 :] = False
    grow = inner & (v * dv > 0)
    shrink = inner & (v * dv < 0)
    acc = float(np.percentile(np.abs(dv[grow]), 99)) if grow.sum() >= 5 else math.nan
    dec = float(np.percentile(np.abs(dv[shrink]), 99)) if shrink.sum() >= 5 else math.nan
    return acc, dec


@njit(cache=True)
def _speed_rms_kernel(u, y, m, steps, alpha, up, down, v_max, y0):  # pragma: no cover - compiled
    """RMS over the masked samples of the speed model for K parameter sets (plain arrays: u, y, m
    (N,); steps int64 (K,); alpha, up, down (K,) with up/down = limit * dt). Same arithmetic as
    :func:`simulate_speed` (which the tests hold it to)."""
    n, kk = u.shape[0], steps.shape[0]
    out = np.empty(kk)
    cnt = 0.0
    for i in range(n):
        cnt += m[i]
    cnt = max(cnt, 1.0)
    for k in range(kk):
        r = y0
        yy = y0
        acc = 0.0
        s = steps[k]
        for i in range(n):
            j = i - s
            target = u[j] if j > 0 else u[0]
            if target > v_max:
                target = v_max
            elif target < -v_max:
                target = -v_max
            lim = down[k] if abs(target) < abs(r) else up[k]
            dr = target - r
            if dr > lim:
                dr = lim
            elif dr < -lim:
                dr = -lim
            r = r + dr
            yy = yy + alpha[k] * (r - yy)
            e = yy - y[i]
            acc += e * e * m[i]
        out[k] = math.sqrt(acc / cnt)
    return out


@njit(cache=True)
def _yaw_rms_kernel(u, y, m, bound, gain, steps, alpha, y0):  # pragma: no cover - compiled
    """RMS over the masked samples of the yaw-rate model for K (delay steps, alpha) pairs; bound
    (N,) the bound on |r| (inf: none), gain (N,) the command's gain. Same arithmetic as
    :func:`simulate_yaw`."""
    n, kk = u.shape[0], steps.shape[0]
    out = np.empty(kk)
    cnt = 0.0
    for i in range(n):
        cnt += m[i]
    cnt = max(cnt, 1.0)
    for k in range(kk):
        yy = y0
        acc = 0.0
        s = steps[k]
        for i in range(n):
            j = i - s
            target = (u[j] if j > 0 else u[0]) * gain[i]
            b = bound[i]
            if target > b:
                target = b
            elif target < -b:
                target = -b
            yy = yy + alpha[k] * (target - yy)
            e = yy - y[i]
            acc += e * e * m[i]
        out[k] = math.sqrt(acc / cnt)
    return out


def speed_rms(
    grid: Grid,
    mask: np.ndarray,
    delay_s: ArrayLike,
    tau_s: ArrayLike,
    accel_max: ArrayLike,
    decel_max: ArrayLike,
    v_max: float = math.inf,
) -> np.ndarray:
    """RMS (m/s) of the speed model against ``grid.y_v`` over ``mask`` for K parameter sets
    ((K,) arrays, broadcast): the compiled equivalent of ``simulate_speed`` + RMS."""
    d, tau, a, b = np.broadcast_arrays(
        *(np.atleast_1d(np.asarray(x, dtype=float)) for x in (delay_s, tau_s, accel_max, decel_max))
    )
    steps = np.ascontiguousarray(np.maximum(np.rint(d / grid.dt), 0).astype(np.int64))
    return _speed_rms_kernel(
        np.ascontiguousarray(grid.u_v, dtype=float),
        np.ascontiguousarray(grid.y_v, dtype=float),
        np.ascontiguousarray(mask, dtype=float),
        steps,
        np.ascontiguousarray(_alpha(tau, grid.dt)),
        np.ascontiguousarray(a * grid.dt),
        np.ascontiguousarray(b * grid.dt),
        float(v_max),
        float(grid.y_v[0]),
    )


def yaw_rms(
    grid: Grid,
    mask: np.ndarray,
    delay_s: ArrayLike,
    tau_s: ArrayLike,
    bound: np.ndarray | None,
    gain: np.ndarray | None = None,
) -> np.ndarray:
    """RMS (rad/s) of the yaw-rate model against ``grid.y_w`` over ``mask`` for K (delay, tau)."""
    d, tau = np.broadcast_arrays(*(np.atleast_1d(np.asarray(x, dtype=float)) for x in (delay_s, tau_s)))
    steps = np.ascontiguousarray(np.maximum(np.rint(d / grid.dt), 0).astype(np.int64))
    bnd = np.full(grid.n, math.inf) if bound is None else np.ascontiguousarray(bound, dtype=float)
    gn = np.ones(grid.n) if gain is None else np.ascontiguousarray(gain, dtype=float)
    return _yaw_rms_kernel(
        np.ascontiguousarray(grid.u_w, dtype=float),
        np.ascontiguousarray(grid.y_w, dtype=float),
        np.ascontiguousarray(mask, dtype=float),
        bnd,
        gn,
        steps,
        np.ascontiguousarray(_alpha(tau, grid.dt)),
        float(grid.y_w[0]),
    )


_TAUS = np.concatenate([[0.0], np.geomspace(0.02, 4.0, 14)])
_ACCELS = np.concatenate([np.geomspace(0.1, 20.0, 13), [math.inf]])


def _delays(max_delay_s: float, dt: float, step_s: float) -> np.ndarray:
    k = max(int(round(step_s / dt)), 1)
    return np.arange(0, int(round(max_delay_s / dt)) + 1, k) * dt


def _around(best: float, lo: float, hi: float, n: int, factor: float) -> np.ndarray:
    """n values from best / factor to best * factor (geometric) within [lo, hi]; around 0 or inf
    the low or high end of the range instead, keeping 0 or inf itself."""
    if best == 0:
        return np.concatenate([[0.0], np.geomspace(lo, lo * factor * factor, n - 1)])
    if not math.isfinite(best):
        return np.concatenate([np.geomspace(hi / (factor * factor), hi, n - 1), [math.inf]])
    return np.unique(np.clip(best * np.geomspace(1 / factor, factor, n), lo, hi))


def _delays_around(best: float, dt: float, half_width_s: float, max_delay_s: float) -> np.ndarray:
    lo = max(0.0, best - half_width_s)
    hi = min(max_delay_s, best + half_width_s)
    return np.arange(round(lo / dt), round(hi / dt) + 1) * dt


def _argmin_grid(fn, *axes: np.ndarray) -> tuple[list[float], float]:
    mesh = [a.ravel() for a in np.meshgrid(*axes, indexing="ij")]
    r = fn(*mesh)
    i = int(np.argmin(r))
    return [float(a[i]) for a in mesh], float(r[i])


def _fit_speed(grid: Grid, mask: np.ndarray, v_max: float, max_delay_s: float) -> tuple[list[float], float]:
    """(delay, tau, accel, decel), rms: a full coarse grid, then two rounds of finer grids."""

    def fn(d, t, a, b):
        return speed_rms(grid, mask, d, t, a, b, v_max)

    dt = grid.dt
    (d, t, a, b), r = _argmin_grid(fn, _delays(max_delay_s, dt, 0.04), _TAUS, _ACCELS, _ACCELS)
    for width, f_t, f_a, n in ((0.06, 1.5, 1.6, 9), (0.02, 1.15, 1.15, 7)):
        (d, t, a, b), r = _argmin_grid(
            fn,
            _delays_around(d, dt, width, max_delay_s),
            _around(t, 0.005, 8.0, n, f_t),
            _around(a, 0.02, 50.0, n, f_a),
            _around(b, 0.02, 50.0, n, f_a),
        )
    return [d, t, a, b], r


def _fit_yaw(
    grid: Grid, mask: np.ndarray, bound: np.ndarray, gain: np.ndarray, max_delay_s: float
) -> tuple[list[float], float]:
    """(delay, tau), rms: a coarse grid, then two finer ones."""

    def fn(d, t):
        return yaw_rms(grid, mask, d, t, bound, gain)

    dt = grid.dt
    (d, t), r = _argmin_grid(fn, _delays(max_delay_s, dt, 0.02), _TAUS)
    for width, f_t, n in ((0.06, 1.5, 15), (0.02, 1.1, 11)):
        (d, t), r = _argmin_grid(fn, _delays_around(d, dt, width, max_delay_s), _around(t, 0.005, 8.0, n, f_t))
    return [d, t], r


def _axis(delay: float, tau: float, model: np.ndarray, y: np.ndarray, u: np.ndarray, mask: np.ndarray) -> AxisFit:
    n = int(mask.sum())
    if n == 0:
        return AxisFit(math.nan, math.nan, math.nan, math.nan, math.nan, 0)
    err = float(np.sqrt(np.mean((model[mask] - y[mask]) ** 2)))
    ideal = float(np.sqrt(np.mean((u[mask] - y[mask]) ** 2)))
    spread = float(np.std(y[mask]))
    fit = 100.0 * (1.0 - err / spread) if spread > 0 else math.nan
    return AxisFit(delay, tau, err, ideal, fit, n)


def _recent(flag: np.ndarray, dt: float, span_s: float) -> np.ndarray:
    """True where ``flag`` was True at some sample within the last ``span_s`` (inclusive)."""
    idx = np.where(flag, np.arange(len(flag)), -(10**12))
    last = np.maximum.accumulate(idx)
    return (np.arange(len(flag)) - last) * dt <= span_s


def _held_zero_for(u: np.ndarray, dt: float) -> np.ndarray:
    """Seconds for which u has been exactly 0 at each sample (0 where u != 0)."""
    idx = np.where(u != 0, np.arange(len(u)), -1)
    last = np.maximum.accumulate(idx)
    return np.where(u == 0, (np.arange(len(u)) - last) * dt, 0.0)


@dataclass(frozen=True)
class TurnLevel:
    """The steady turns commanded at one speed: what each yaw-rate command reached.

    ``reached`` is the steady yaw rate along the command (|w| when turning the commanded way, < 0
    the wrong way). The level *saturates* when a larger command (by > 10 %) got a smaller share of
    itself (by > 10 %) than a smaller one: ``saturation`` is then the largest |w| reached (NaN
    otherwise); a share that stays the same is a gain. ``gain`` is the
    median reached / commanded of its windows below saturation (1 when every window saturates)."""

    v_cmd: float
    v_mean: float  # m/s, mean steady |v| of its windows
    commands: tuple[float, ...]  # rad/s, w_cmd of its windows, by ascending |w_cmd|
    reached: tuple[float, ...]  # rad/s
    gain: float
    saturation: float

    @property
    def follows(self) -> bool:
        return self.gain >= FOLLOWED and not math.isfinite(self.saturation)


def turn_levels(windows: list[SteadyWindow]) -> list[TurnLevel]:
    """The turning windows grouped by commanded speed (:class:`TurnLevel`), by ascending speed."""
    groups: dict[float, list[SteadyWindow]] = {}
    for w in windows:
        if w.turning:
            groups.setdefault(w.v_cmd, []).append(w)
    out = []
    for v_cmd in sorted(groups, key=abs):
        ws = sorted(groups[v_cmd], key=lambda w: (abs(w.w_cmd), w.w_cmd))
        cmds = [abs(w.w_cmd) for w in ws]
        got = [math.copysign(1.0, w.w_cmd) * w.w_mean for w in ws]
        top = max(got)
        sat = math.nan
        ratio = [g / c for g, c in zip(got, cmds)]
        # a ceiling, not a gain: a larger command (by > 10 %) got a smaller share of itself (by > 10 %)
        # (the smaller one followed at least a little: shares of about 0 are a gain of 0, a car at rest)
        if any(
            cmds[j] > 1.1 * cmds[i] and ratio[i] >= 0.1 and ratio[j] < 0.9 * ratio[i]
            for i in range(len(ws))
            for j in range(len(ws))
        ):
            sat = top
        below = [g / c for g, c in zip(got, cmds) if not (math.isfinite(sat) and g >= 0.9 * sat)]
        gain = float(np.median(below)) if below else 1.0
        out.append(
            TurnLevel(
                float(v_cmd),
                float(np.mean([abs(w.v_mean) for w in ws])),
                tuple(float(w.w_cmd) for w in ws),
                tuple(float(g) for g in got),
                gain,
                float(sat),
            )
        )
    return out


def yaw_gain(levels: list[TurnLevel], v: np.ndarray) -> np.ndarray:
    """The model's yaw-rate gain at speed ``v`` ((N,)): the measured levels' gains interpolated in
    |v| (constant beyond the first and last); 1 without levels. The standstill level counts too: a
    car's gain there is 0, and between it and the slowest moving level its yaw rate grows with its
    speed, as a car's does."""
    pts = sorted((lv.v_mean, lv.gain) for lv in levels if math.isfinite(lv.gain))
    if not pts:
        return np.ones(np.shape(v))
    return np.interp(np.abs(v), [p[0] for p in pts], [p[1] for p in pts])


def gain_speed(levels: list[TurnLevel], moving_min: float) -> float:
    """companion.core.vehicle's yaw_gain_speed (m/s) from the turn levels: when the slowest moving
    level falls short of its command (gain < GAIN_SHORT), the median of v / gain over the moving
    levels whose gain is below 1 (a gain of min(v / v_g, 1)); 0 when the vehicle follows."""
    moving = sorted(
        (lv for lv in levels if lv.v_mean >= moving_min and math.isfinite(lv.gain)), key=lambda lv: lv.v_mean
    )
    if not moving or moving[0].gain >= GAIN_SHORT:
        return 0.0
    ratios = [lv.v_mean / lv.gain for lv in moving if 0.0 < lv.gain < 1.0]
    return float(np.median(ratios)) if ratios else 0.0


def course_lag(windows: list[SteadyWindow], t: np.ndarray, v_lat: np.ndarray, moving_min: float) -> float:
    """companion.core.vehicle's course_tau_s (s): the median over the steady turns while moving of
    atan(trail / |mean v|) / |mean w|, trail the mean speed across the heading toward the outside
    of the turn (v_lat left positive: a first-order lag of the course behind the heading turning
    at w trails it by w tau); 0 under COURSE_LAG_MIN_S or without such turns."""
    lags = []
    for w in windows:
        if not w.turning or abs(w.v_mean) < moving_min or abs(w.w_mean) < 1e-3:
            continue
        inside = (t >= w.t0) & (t <= w.t1)
        if inside.sum() < 3:
            continue
        # trailing the heading: turning left (w > 0) the motion is right of the heading (v_lat < 0,
        # left positive); a constant offset of the speed across the heading (an estimator's bias)
        # has one sign whichever way the vehicle turns, and comes out as a lag of either sign
        trail = -float(np.mean(v_lat[inside])) * math.copysign(1.0, w.w_mean)
        lags.append(math.atan2(trail, abs(w.v_mean)) / abs(w.w_mean))
    if not lags:
        return 0.0
    lag = float(np.median(lags))
    return lag if lag >= COURSE_LAG_MIN_S else 0.0


def _turn_limits(
    windows: list[SteadyWindow], levels: list[TurnLevel], grid: Grid, moving_min: float
) -> tuple[dict[str, Limit], bool | None, float]:
    """yaw_rate_max, lateral_accel_max, turn_radius_min from the steady windows (or, without
    turning windows, from the samples), whether the vehicle turned at standstill and its largest
    |w| there. A limit binds when a saturated level (:func:`turn_levels`) sits within 10 % of it."""
    turning = [w for w in windows if w.turning]
    at_rest = [w for w in turning if w.v_cmd == 0 and abs(w.v_mean) < moving_min]
    moving = [w for w in turning if abs(w.v_mean) >= moving_min and abs(w.w_mean) > 1e-3]
    standstill_w = max((abs(w.w_mean) for w in at_rest), default=math.nan)
    turned: bool | None = None
    if at_rest:
        turned = any(w.w_cmd * w.w_mean > 0 and abs(w.w_mean) >= 0.5 * abs(w.w_cmd) for w in at_rest)
    sat = [(lv.v_mean, lv.saturation) for lv in levels if math.isfinite(lv.saturation)]
    sat_moving = [(v, w) for v, w in sat if v >= moving_min]
    how_w = "largest steady |yaw rate|"
    if turning:
        w_max = max(abs(w.w_mean) for w in turning)
    else:
        ok = grid.valid
        w_max = float(np.percentile(np.abs(grid.y_w[ok]), 99.5)) if ok.any() else math.nan
        how_w = "p99.5 of |yaw rate| (no steady turn in the log)"
    if moving:
        a_lat = max(abs(w.v_mean * w.w_mean) for w in moving)
        r_min = min(abs(w.v_mean) / abs(w.w_mean) for w in moving)
        how_a, how_r = "largest steady |v w|", "smallest steady |v| / |w| while moving"
    else:
        ok = grid.valid & (np.abs(grid.y_v) >= moving_min) & (np.abs(grid.y_w) >= TURN_CMD_MIN)
        if ok.sum() >= 10:
            a_lat = float(np.percentile(np.abs(grid.y_v[ok] * grid.y_w[ok]), 99.5))
            r_min = float(np.percentile(np.abs(grid.y_v[ok]) / np.abs(grid.y_w[ok]), 0.5))
            how_a, how_r = "p99.5 of |v w| (no steady turn)", "p0.5 of |v| / |w| (no steady turn)"
        else:
            a_lat = r_min = math.nan
            how_a = how_r = "no turn while moving in the log"

    def near(x: float, ref: float) -> bool:
        return math.isfinite(x) and math.isfinite(ref) and abs(x - ref) <= 0.1 * max(abs(ref), 1e-9)

    w_bind = any(near(w, w_max) for _, w in sat)
    a_bind = any(near(v * w, a_lat) for v, w in sat_moving)
    r_bind = any(near(v / w, r_min) for v, w in sat_moving if w > 0)
    if turned:
        r_min, how_r, r_bind = 0.0, "turned at standstill", True
    lim = {
        "yaw_rate_max": Limit(w_max, w_bind, how_w),
        "lateral_accel_max": Limit(a_lat, a_bind, how_a),
        "turn_radius_min": Limit(r_min, r_bind, how_r),
    }
    return lim, turned, standstill_w


@dataclass
class _SpeedFit:
    """The speed axis of :func:`identify`: its limits, its fitted delay and lag, the model's speed."""

    limits: dict[str, Limit]
    delay: float
    tau: float
    model_v: np.ndarray
    mask_v: np.ndarray
    gain: float
    reverse_ratio: float
    accel_seen: float
    decel_seen: float


def identify(
    t_cmd: np.ndarray,
    v_cmd: np.ndarray,
    w_cmd: np.ndarray,
    t_odo: np.ndarray,
    v_odo: np.ndarray,
    w_odo: np.ndarray,
    *,
    dt: float = 0.02,
    max_delay_s: float = 1.0,
    min_hold_s: float = 1.5,
    rest_hold_s: float = 3.0,
    v_lat_odo: np.ndarray | None = None,
) -> VehicleFit:
    """Fit the model of the module docstring. Commands: setpoint times (s), speed (m/s), yaw rate
    (rad/s, CCW), (K,) each; odometry: times (s, the same clock), forward speed (m/s, signed),
    yaw rate (rad/s, CCW), (M,) each. Raises :class:`IdentifyError` when nothing can be fitted.
    Stages: the speed axis (limits, then delay, lag and accelerations), the speed at rest, the
    yaw axis (gains and limits per speed, then delay and lag), the speed across the heading."""
    grid = make_grid(t_cmd, v_cmd, w_cmd, t_odo, v_odo, w_odo, dt=dt)
    if not grid.valid.any():
        raise IdentifyError("no sample has both a fresh setpoint and odometry around it")
    if np.all(grid.u_v == grid.u_v[0]) and np.all(grid.u_w == grid.u_w[0]):
        raise IdentifyError("the commands never change: there is no response to identify")
    windows = steady_windows(grid, min_hold_s)
    dt = grid.dt
    sp = _fit_speed_axis(grid, windows, max_delay_s)
    limits = sp.limits
    rest, rest_w, rest_mask = _fit_rest(grid, sp.model_v, rest_hold_s)
    limits["rest_speed"] = Limit(
        rest, True, f"p95 of |v| at rest ({int(rest_mask.sum())} samples)" if math.isfinite(rest) else "no rest"
    )

    # yaw: gains and limits from the turning windows, then delay / lag with the model's own speed
    moving_min = max(MOVING_MIN, 2.0 * rest if math.isfinite(rest) else 0.0)
    levels = turn_levels(windows)
    turn, turned, standstill_w = _turn_limits(windows, levels, grid, moving_min)
    limits.update(turn)
    bound = model_yaw_bound(limits, sp.model_v)
    gain = yaw_gain(levels, sp.model_v)
    mask_w = grid.valid
    (yd, yt), _ = _fit_yaw(grid, mask_w, bound, gain, max_delay_s)
    model_w = simulate_yaw(grid.u_w, dt, yd, yt, bound, float(grid.y_w[0]), gain)[0]
    lag_meas, lag_model = _heading_lags(grid, model_w, min_hold_s)
    lat, lat_rest, course_tau = _lateral_speeds(grid, t_odo, v_lat_odo, rest_mask, windows, moving_min)

    series = {"t": grid.t, "u_v": grid.u_v, "u_w": grid.u_w, "y_v": grid.y_v, "y_w": grid.y_w}
    series.update({"model_v": sp.model_v, "model_w": model_w, "mask_v": sp.mask_v, "mask_w": mask_w})
    return VehicleFit(
        speed=_axis(sp.delay, sp.tau, sp.model_v, grid.y_v, grid.u_v, sp.mask_v),
        yaw=_axis(yd, yt, model_w, grid.y_w, grid.u_w, mask_w),
        limits=limits,
        turned_at_standstill=turned,
        standstill_yaw_rate=standstill_w,
        speed_gain=sp.gain,
        reverse_ratio=sp.reverse_ratio,
        rest_yaw_rate=rest_w,
        heading_lag_s=lag_meas,
        heading_lag_model_s=lag_model,
        lateral_speed=lat,
        rest_lateral_speed=lat_rest,
        rest_samples=int(rest_mask.sum()),
        accel_seen=sp.accel_seen,
        decel_seen=sp.decel_seen,
        windows=windows,
        turn_levels=levels,
        moving_min=moving_min,
        yaw_gain_speed=gain_speed(levels, moving_min),
        course_tau_s=course_tau,
        series=series,
        dt=dt,
        duration_s=float(grid.t[-1] - grid.t[0]),
        dropped=grid.dropped,
    )


def _fit_speed_axis(grid: Grid, windows: list, max_delay_s: float) -> _SpeedFit:
    """The speed axis: v_max from the straight windows, then delay, lag and the acceleration and
    deceleration limits, each kept as a limit only where the response shows it binding."""
    dt = grid.dt
    straight = [w for w in windows if not w.turning and w.v_cmd != 0]
    reverse = [w for w in straight if w.v_cmd < 0]
    forward = [w for w in straight if w.v_cmd > 0]
    gains = [w.v_mean / w.v_cmd for w in forward if w.v_cmd >= 0.2]
    speed_gain = float(np.median(gains)) if gains else math.nan
    reverse_ratio = float(np.median([w.v_mean / w.v_cmd for w in reverse])) if reverse else math.nan
    if forward:
        v_top = max(abs(w.v_mean) for w in forward)
        short_v = [w for w in forward if not w.speed_followed and abs(w.v_mean) >= 0.9 * v_top]
        v_lim = Limit(v_top, bool(short_v), "largest steady forward speed")
    else:
        ok = grid.valid
        v_lim = Limit(float(np.percentile(np.abs(grid.y_v[ok]), 99.5)), False, "p99.5 of |v| (no steady speed)")
    mask_v = grid.valid & ~_recent(grid.u_v < 0, dt, REVERSE_MASK_S)
    if not mask_v.any():
        raise IdentifyError("no forward-speed samples to fit")
    v_clip = v_lim.value if v_lim.binding else math.inf
    (s_delay, s_tau, s_acc, s_dec), _ = _fit_speed(grid, mask_v, v_clip, max_delay_s)
    model_v = simulate_speed(grid.u_v, dt, s_delay, s_tau, s_acc, s_dec, v_clip, float(grid.y_v[0]))[0]
    acc_seen, dec_seen = _observed_accels(grid)

    active = _limiter_active_s(grid.u_v, dt, s_delay, s_acc, s_dec, v_clip)
    # what each limit is worth: the RMS without it (same delay and lag)
    rms_fit, rms_no_acc, rms_no_dec = speed_rms(
        grid, mask_v, [s_delay] * 3, [s_tau] * 3, [s_acc, math.inf, s_acc], [s_dec, s_dec, math.inf], v_clip
    )

    def accel_limit(fitted: float, seen: float, name: str, active_s: float, rms_without: float) -> Limit:
        # binding: the fitted limiter holds the response back for >= 0.5 s in all and leaving it
        # out costs >= 5 % of RMS (a planner that limits its own commands makes small ones)
        gain = 1.0 - rms_fit / rms_without if rms_without > 0 else 0.0
        if math.isfinite(fitted) and active_s >= 0.5 and gain >= 0.05:
            return Limit(fitted, True, f"fitted rate limit (active {active_s:.1f} s, {100 * gain:.0f} % of RMS)")
        return Limit(seen, False, f"largest {name} seen (no rate limit found in the response)")

    limits: dict[str, Limit] = {
        "v_max": v_lim,
        "accel_max": accel_limit(s_acc, acc_seen, "acceleration", active[0], float(rms_no_acc)),
        "decel_max": accel_limit(s_dec, dec_seen, "deceleration", active[1], float(rms_no_dec)),
    }
    return _SpeedFit(limits, s_delay, s_tau, model_v, mask_v, speed_gain, reverse_ratio, acc_seen, dec_seen)


def _fit_rest(grid: Grid, model_v: np.ndarray, rest_hold_s: float) -> tuple[float, float, np.ndarray]:
    """The speed and yaw rate the odometry reads at rest (p95 of |v|, |w| while the speed was
    commanded 0 for ``rest_hold_s`` and the model is at rest), and the rest samples' mask."""
    dt = grid.dt
    rest_mask = grid.valid & (_held_zero_for(grid.u_v, dt) >= rest_hold_s) & (np.abs(model_v) < REST_SETTLED)
    rest = float(np.percentile(np.abs(grid.y_v[rest_mask]), 95)) if rest_mask.sum() >= 5 else math.nan
    still = rest_mask & (_held_zero_for(grid.u_w, dt) >= rest_hold_s)
    rest_w = float(np.percentile(np.abs(grid.y_w[still]), 95)) if still.sum() >= 5 else math.nan
    return rest, rest_w, rest_mask


def _lateral_speeds(
    grid: Grid,
    t_odo: np.ndarray,
    v_lat_odo: np.ndarray | None,
    rest_mask: np.ndarray,
    windows: list[SteadyWindow],
    moving_min: float,
) -> tuple[float, float, float]:
    """p95 of the speed across the heading, over the log and at rest (NaN without it), and the
    course's lag behind the heading in steady turns (:func:`course_lag`; 0 without it)."""
    lat = lat_rest = math.nan
    course_tau = 0.0
    if v_lat_odo is not None:
        tl, (vl,), _ = _clean(t_odo, v_lat_odo)
        if len(tl) >= 2:
            signed = np.interp(grid.t, tl, vl)
            y_lat = np.abs(signed)
            lat = float(np.percentile(y_lat[grid.valid], 95))
            if rest_mask.sum() >= 5:
                lat_rest = float(np.percentile(y_lat[rest_mask], 95))
            course_tau = course_lag(windows, grid.t, signed, moving_min)
    return lat, lat_rest, course_tau


def _heading_lags(grid: Grid, model_w: np.ndarray, min_hold_s: float) -> tuple[float, float]:
    """How far the heading is behind the integral of the yaw-rate command at the end of each turn
    that starts from no turn (0 -> w, held >= ``min_hold_s``, and followed: the heading change
    reaches 80 % of the commanded one), in seconds of the command; the median over those turns,
    measured and the model's. An attitude loop that tracks a heading target (ArduCopter) catches
    up with an overshoot of the rate that a first-order rate model leaves out."""
    u, dt = grid.u_w, grid.dt
    change = np.flatnonzero(np.diff(u) != 0) + 1
    ends = np.append(change[1:], grid.n)
    meas, model = [], []
    for i, e in zip(change, ends):
        w = u[i]
        if u[i - 1] != 0 or abs(w) < TURN_CMD_MIN or (e - i) * dt < min_hold_s or not grid.valid[i:e].all():
            continue
        turned = float(np.sum(grid.y_w[i:e]) * dt)
        if turned / (w * (e - i) * dt) < 0.8:
            continue  # a vehicle that falls short of the rate: its heading lag only grows
        meas.append(-float(np.sum(grid.y_w[i:e] - u[i:e])) * dt / w)
        model.append(-float(np.sum(model_w[i:e] - u[i:e])) * dt / w)
    if not meas:
        return math.nan, math.nan
    return float(np.median(meas)), float(np.median(model))


def _limiter_active_s(
    u: np.ndarray, dt: float, delay: float, accel: float, decel: float, v_max: float
) -> tuple[float, float]:
    """Seconds during which the model's speed rate limiter (with the fitted delay and limits) holds
    its output back from the delayed command: (while |r| grows, while it shrinks)."""
    steps = max(int(round(delay / dt)), 0)
    target = np.concatenate([np.full(steps, u[0]), u])[: len(u)]
    if math.isfinite(v_max):
        target = np.clip(target, -v_max, v_max)
    r = float(target[0])
    grow = shrink = 0
    for x in target.tolist():
        shrinking = abs(x) < abs(r)
        step = (decel if shrinking else accel) * dt
        if abs(x - r) > step:
            r += math.copysign(step, x - r)
            if shrinking:
                shrink += 1
            else:
                grow += 1
        else:
            r = x
    return grow * dt, shrink * dt
