"""The closed loop in one process: simulated world + controller, no MAVLink.

``run_episode`` is what ``companion simulate``, the campaigns and the tests call. Per control
period: read the simulated sensor, hand the reading and the (exact) odometry pose to the
controller, apply its setpoint to the simulated unicycle for one period. Observers (recorder,
telemetry, progress bar) get every step through ``on_step``; they never change the loop.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from companion.core.config import Params
from companion.core.types import Measurement, Pose, StepResult
from protocols.frames import wrap_pi


class Controller(Protocol):
    name: str

    def step(self, meas: Measurement, pose: Pose) -> StepResult: ...


@dataclass
class StepRecord:
    """One row of the trace (true state at the start of the period and what was commanded)."""

    t: float
    x: float
    y: float
    theta: float
    v: float
    yaw_rate: float
    d_meas: float
    side: int
    valid: bool
    true_distance: float
    true_alpha: float
    progress_m: float
    curvature: float  # true boundary curvature at the nearest point, signed so + = convex
    near_concave: bool  # the nearest point is within CONCAVE_REACH_M of a concave part of the boundary
    v_cmd: float
    yaw_rate_cmd: float
    status: str
    update_ms: float
    alpha_err: float  # rad, |mean estimated bearing - true bearing|, NaN without estimate
    in_spread: float  # 1 if the true bearing lies in the particles' range, 0 if not, NaN without estimate
    straight_side: int = -1  # index of the straight side holding the nearest point (straight_sides), -1 elsewhere


@dataclass
class EpisodeResult:
    summary: dict[str, Any]
    records: list[StepRecord] = field(repr=False)
    obstacle_polyline: np.ndarray = field(repr=False)


def bearing_check(estimate, truth, x: float, y: float, theta: float) -> tuple[float, float, float]:
    """(true bearing of the nearest point, |mean estimated bearing - true| in rad, 1.0 if the true
    bearing lies in the particles' bearing range else 0.0); NaNs without an estimate."""
    true_alpha = wrap_pi(math.atan2(truth.nearest_y - y, truth.nearest_x - x) - theta)
    if estimate is None:
        return true_alpha, math.nan, math.nan
    e = estimate
    rel = wrap_pi(true_alpha - e.alpha_mean)
    inside = (e.alpha_min - e.alpha_mean) - 1e-9 <= rel <= (e.alpha_max - e.alpha_mean) + 1e-9
    return true_alpha, abs(wrap_pi(e.alpha_mean - true_alpha)), 1.0 if inside else 0.0


def make_controller(name: str, params: Params, seed: int, **kwargs: Any) -> Controller:
    """Controllers behind the one step interface: ``pf`` (this project) and the baselines."""
    if name == "pf":
        from companion.core.controller import BoundaryFollower

        return BoundaryFollower(params, seed=seed, **kwargs)
    from companion.core import baselines  # issue 7

    return baselines.make(name, params, seed=seed, **kwargs)


def run_episode(
    spec,
    params: Params,
    *,
    seed: int = 0,
    laps: float = 1.0,
    controller: str = "pf",
    noise: float = 0.1,
    max_time: float | None = None,
    on_step: Callable[[Measurement, Pose, StepResult, Any], None] | None = None,
    stop_on_stall_s: float | None = None,
    controller_kwargs: dict | None = None,
    world_wrapper: Callable[[Any], Any] | None = None,
    wind: tuple[float, float, float] | None = None,
) -> EpisodeResult:
    """Run one closed-loop episode on obstacle ``spec`` (sim.obstacles.ObstacleSpec). The world's
    vehicle is ``params.vehicle`` (the planner is told the true model); ``wind`` = (speed m/s,
    direction deg, turbulence m/s) pushes a copter (sim.vehicle_models.Wind, seeded by ``seed``).

    world_wrapper : ``f(World) -> world-like`` (same ``read_sensor``/``state``/``step``/``truth``),
        e.g. ``companion.commands.faults`` injecting sensor and odometry faults; truth stays the world's."""
    from sim.sensor import SensorParams
    from sim.world import World

    direction = spec.direction
    if params.direction != direction:
        from dataclasses import replace

        params = replace(params, direction=direction)
    disturbance = None
    if wind is not None:
        from sim.vehicle_models import Wind

        disturbance = Wind(*wind, seed=seed)
    world = World(spec, params.vehicle, SensorParams(noise_bound=noise), seed=seed, disturbance=disturbance)
    if world_wrapper is not None:
        world = world_wrapper(world)
    ctrl = make_controller(controller, params, seed, **(controller_kwargs or {}))
    dt = params.planner.control_period
    perimeter = world.obstacle.perimeter
    if max_time is None:
        max_time = 120.0 + laps * perimeter / 0.1
    concave_at = concave_neighbourhood(world.obstacle)
    side_at = straight_sides(world.obstacle)
    records: list[StepRecord] = []
    wall0 = time.perf_counter()
    target = laps * perimeter
    last_gain_t, last_gain_p = 0.0, 0.0
    while True:
        truth = world.truth()
        if truth.progress_m >= target or truth.t >= max_time - 1e-9:
            break
        if stop_on_stall_s and truth.t - last_gain_t > stop_on_stall_s:
            break
        reading = world.read_sensor()
        st = world.state
        meas = Measurement(st.t, reading.d_meas, reading.side, reading.valid)
        pose = Pose(st.t, st.x, st.y, st.theta, st.odometry_speed)
        res = ctrl.step(meas, pose)
        if on_step is not None:
            on_step(meas, pose, res, truth)
        true_alpha, err, spread = bearing_check(res.estimate, truth, st.x, st.y, st.theta)
        records.append(
            StepRecord(
                t=st.t,
                x=st.x,
                y=st.y,
                theta=st.theta,
                v=st.v,
                yaw_rate=st.yaw_rate,
                d_meas=reading.d_meas,
                side=reading.side,
                valid=reading.valid,
                true_distance=truth.distance,
                true_alpha=true_alpha,
                progress_m=truth.progress_m,
                curvature=world.obstacle.curvature_at(truth.arc),
                near_concave=concave_at(truth.arc),
                v_cmd=res.setpoint.v,
                yaw_rate_cmd=res.setpoint.yaw_rate,
                status=res.status,
                update_ms=res.timings_ms.get("update", math.nan),
                alpha_err=err,
                in_spread=spread,
                straight_side=side_at(truth.arc),
            )
        )
        world.step(res.setpoint.v, res.setpoint.yaw_rate, dt)
        if truth.progress_m > last_gain_p + 0.05:
            last_gain_t, last_gain_p = truth.t, truth.progress_m
    wall = time.perf_counter() - wall0
    truth = world.truth()
    summary = summarize(records, truth, perimeter, wall, ctrl, params, laps)
    summary.update({"scenario": spec.name, "seed": seed, "controller": controller, "noise_m": noise})
    return EpisodeResult(summary, records, world.obstacle.polyline(0.05))


CONCAVE_REACH_M = 2.0  # arc distance from a concave stretch within which the vehicle is "at a concave corner"


def concave_neighbourhood(obstacle, reach: float = CONCAVE_REACH_M, ds: float = 0.05):
    """Function arc -> True where the boundary within ``reach`` of arc length is concave somewhere."""
    n = max(int(obstacle.perimeter / ds), 8)
    arcs = np.arange(n) * (obstacle.perimeter / n)
    concave = np.array([obstacle.curvature_at(a) < -1e-6 for a in arcs])
    if concave.any():
        w = int(math.ceil(reach / (obstacle.perimeter / n)))
        padded = np.concatenate([concave[-w:], concave, concave[:w]])
        window = np.convolve(padded.astype(int), np.ones(2 * w + 1, dtype=int), mode="valid") > 0
    else:
        window = concave
    step = obstacle.perimeter / n
    return lambda arc: bool(window[int(arc / step) % n])


STRAIGHT_KAPPA = 0.05  # rad/m: |curvature| at or below this is a straight stretch (speeds, standoff)
STRAIGHT_SIDE_MIN_M = 0.5  # m of arc: shorter straight runs (a spline's inflection) are not a side (crossings)


def straight_sides(obstacle, ds: float = 0.05, min_len: float = STRAIGHT_SIDE_MIN_M) -> Callable[[float], int]:
    """Function arc -> index of the straight side that holds it, or -1. A side is a maximal run of
    boundary with |curvature| <= STRAIGHT_KAPPA and at least ``min_len`` of arc; sides are numbered
    in order of arc from the first curved point after arc 0, so a run through arc 0 is one side (the
    last). A boundary straight everywhere (not a closed curve) is side 0."""
    n = max(int(obstacle.perimeter / ds), 8)
    step = obstacle.perimeter / n
    straight = np.array([abs(obstacle.curvature_at(k * step)) <= STRAIGHT_KAPPA for k in range(n)])
    index = np.full(n, -1, dtype=np.int64)
    if straight.all():
        index[:] = 0
    elif straight.any():
        first = int(np.argmin(straight))  # a curved sample: scanned from there, no run wraps unseen
        order = (first + np.arange(n + 1)) % n  # ends on the curved sample again: the last run closes
        side, run = 0, []
        for k in order:
            if straight[k]:
                run.append(k)
                continue
            if len(run) * step >= min_len:
                index[run] = side
                side += 1
            run = []
    return lambda arc: int(index[int(arc / step) % n])


APPROACH_BAND_M = 0.1  # m: the approach ends when the true distance first comes this close to d_des ...
APPROACH_MAX_S = 15.0  # s: ... or this long after the first control step, whichever is first
CROSSING_BAND_M = 0.02  # m: a crossing of d_des goes from beyond this on one side to beyond it on the other


def approach_end(t: np.ndarray, err: np.ndarray) -> int:
    """Index of the first record after the approach: the first whose true distance is within
    APPROACH_BAND_M of d_des (``err`` = distance - d_des), or the first at least APPROACH_MAX_S
    after the first record, whichever comes first; ``len(t)`` when neither comes."""
    if t.size == 0:
        return 0
    near = np.flatnonzero(np.abs(err) <= APPROACH_BAND_M)
    late = int(np.searchsorted(t, t[0] + APPROACH_MAX_S - 1e-9, side="left"))
    return min(int(near[0]) if near.size else t.size, late)


def crossings(err: np.ndarray, band: float = CROSSING_BAND_M) -> int:
    """How often ``err`` (distance - d_des) passes from beyond +band to beyond -band or back
    (values within the band keep the side last seen beyond it: noise about d_des is not counted)."""
    count, sign = 0, 0
    for e in err:
        s = 1 if e > band else (-1 if e < -band else 0)
        if s and sign and s != sign:
            count += 1
        if s:
            sign = s
    return count


def side_visit_crossings(err: np.ndarray, side: np.ndarray) -> list[int]:
    """:func:`crossings` of each visit of a straight side: a maximal run of consecutive records with
    the same side index >= 0 (records off every side, index -1, end a visit; a side passed on two
    laps, or at the start and the end of one, is two visits)."""
    visits: list[int] = []
    start = 0
    for i in range(1, side.size + 1):
        if i == side.size or side[i] != side[start]:
            if side[start] >= 0:
                visits.append(crossings(err[start:i]))
            start = i
    return visits


def standoff_statistics(
    t: np.ndarray,
    distance: np.ndarray,
    d_des: float,
    straight: np.ndarray,
    convex: np.ndarray,
    concave: np.ndarray,
    side: np.ndarray,
) -> dict[str, Any]:
    """The standoff after the approach (:func:`approach_end`): RMS of true distance - ``d_des`` and
    the 95th percentile of its absolute value over the lap and per stretch (the boolean masks
    ``straight``, ``convex``, ``concave``, as the stretch speeds classify the records), the mean
    signed error, the farthest inside d_des at concave corners, and the crossings of d_des per visit
    of a straight side (``side``: :func:`straight_sides` index per record; :func:`side_visit_crossings`).
    A figure without records (no approach end, a stretch never met, no straight side) is NaN."""
    t = np.asarray(t, dtype=float)
    err = np.asarray(distance, dtype=float) - d_des
    k = approach_end(t, err)
    e = err[k:]
    straight, convex, concave = (np.asarray(m, dtype=bool)[k:] for m in (straight, convex, concave))

    def rms(mask: np.ndarray | None = None) -> float:
        x = e if mask is None else e[mask]
        return float(np.sqrt(np.mean(x * x))) if x.size else math.nan

    def p95(mask: np.ndarray | None = None) -> float:
        x = e if mask is None else e[mask]
        return float(np.percentile(np.abs(x), 95)) if x.size else math.nan

    visits = side_visit_crossings(e, np.asarray(side, dtype=np.int64)[k:])
    return {
        "standoff_target_m": float(d_des),
        "standoff_approach_s": float(t[k] - t[0]) if k < t.size else math.nan,
        "standoff_rms_m": rms(),
        "standoff_p95_m": p95(),
        "standoff_mean_m": float(e.mean()) if e.size else math.nan,
        "standoff_straight_rms_m": rms(straight),
        "standoff_straight_p95_m": p95(straight),
        "standoff_convex_rms_m": rms(convex),
        "standoff_convex_p95_m": p95(convex),
        "standoff_concave_rms_m": rms(concave),
        "standoff_concave_p95_m": p95(concave),
        "standoff_concave_inside_m": float(max(-e[concave].min(), 0.0)) if concave.any() else math.nan,
        "crossings_per_side_max": max(visits) if visits else math.nan,
        "crossings_per_side_mean": float(np.mean(visits)) if visits else math.nan,
        "crossings_side_visits": len(visits),
    }


def _pct(values: np.ndarray, q: float) -> float:
    values = values[np.isfinite(values)]
    return float(np.percentile(values, q)) if values.size else math.nan


def longest_stall(t: np.ndarray, progress: np.ndarray, eps: float = 0.05) -> float:
    """Longest time (s) over which progress along the boundary grew by less than ``eps`` metres."""
    best = 0.0
    i = 0
    for j in range(len(t)):
        while progress[j] - progress[i] >= eps:
            i += 1
        best = max(best, t[j] - t[i])
    return float(best)


def summarize(records, truth, perimeter, wall, ctrl, params: Params, laps_target: float) -> dict[str, Any]:
    t = np.array([r.t for r in records])
    v = np.array([r.v for r in records])
    kappa = np.array([r.curvature for r in records])
    concave = np.array([r.near_concave for r in records], dtype=bool)
    upd = np.array([r.update_ms for r in records])
    err = np.array([r.alpha_err for r in records])
    spread = np.array([r.in_spread for r in records])
    prog = np.array([r.progress_m for r in records])
    lap_time = math.nan
    if records and truth.progress_m >= perimeter * min(laps_target, 1.0):
        # from the first control step: through MAVLink (demo) the vehicle stands still, reading
        # the same range, until the service's first setpoint, which comes after a handshake of
        # wall-clock length; in the closed loop the first step is at t = 0
        k = int(np.searchsorted(prog, perimeter, side="left"))
        lap_time = (float(t[min(k, len(t) - 1)]) if k < len(t) else float(truth.t)) - float(t[0])

    def mean_where(mask, x=v):
        return float(x[mask].mean()) if mask.any() else math.nan

    # the speed the safe disk allows: sqrt(2 u_sp R), R = d_meas - delta_d_meas - d0 of the
    # period's reading (0 without a valid one)
    d_meas = np.array([r.d_meas if r.valid else math.nan for r in records], dtype=float)
    radius = d_meas - params.estimator.delta_d_meas - params.vehicle.d0
    bound = np.sqrt(2.0 * params.planner.u_sp * np.clip(np.nan_to_num(radius, nan=0.0), 0.0, None))
    # smoothness: mean |change of the yaw-rate command| per second, deg/s^2
    w_cmd = np.array([r.yaw_rate_cmd for r in records], dtype=float)
    dt = params.planner.control_period
    tv = float(np.degrees(np.abs(np.diff(w_cmd)).mean() / dt)) if w_cmd.size > 1 else 0.0
    straight = ~concave & (np.abs(kappa) <= STRAIGHT_KAPPA)
    convex = ~concave & (kappa > STRAIGHT_KAPPA)
    distance = np.array([r.true_distance for r in records], dtype=float)
    sides = np.array([r.straight_side for r in records], dtype=np.int64)
    d_target = float(getattr(ctrl, "d_target", params.planner.d_des))  # a baseline's own target, pf's d_des

    s = {
        "laps": float(truth.laps),
        "progress_m": float(truth.progress_m),
        "perimeter_m": float(perimeter),
        "min_clearance_m": float(truth.min_clearance),
        "collisions": int(truth.collisions),
        "sim_time_s": float(truth.t),
        "wall_time_s": float(wall),
        "updates": len(records),
        "update_ms_p50": _pct(upd, 50),
        "update_ms_p99": _pct(upd, 99),
        "mean_speed_mps": float(v.mean()) if v.size else 0.0,
        "lap_time_s": lap_time,
        "depletions": int(getattr(ctrl, "depletions", 0)),
        "fallbacks": int(getattr(ctrl, "fallbacks", 0)),
        "recoveries": int(getattr(getattr(ctrl, "planner", None), "recoveries", 0)),
        "alpha_error_deg_p50": math.degrees(_pct(err, 50)),
        "alpha_error_deg_p95": math.degrees(_pct(err, 95)),
        "truth_in_spread": float(np.nanmean(spread)) if np.isfinite(spread).any() else math.nan,
        "max_stall_s": longest_stall(t, prog) if len(t) else 0.0,
        # adaptive speed: at concave corners (nearest point within 2 m of arc of a concave stretch)
        # against straight and convex stretches away from them
        "speed_concave_mps": mean_where(concave),
        "speed_straight_mps": mean_where(straight),
        "speed_convex_mps": mean_where(convex),
        # beside each, the mean of the bound sqrt(2 u_sp R) that the safe disk allows there
        "speed_bound_concave_mps": mean_where(concave, bound),
        "speed_bound_straight_mps": mean_where(straight, bound),
        "speed_bound_convex_mps": mean_where(convex, bound),
        "yaw_rate_tv_dps2": tv,
        "particles": params.estimator.n_particles,
        "log_path": None,
    }
    s.update(standoff_statistics(t, distance, d_target, straight, convex, concave, sides))
    return s
