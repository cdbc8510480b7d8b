"""Receding-horizon planner (paper sections III-B to III-D).

Each control period :meth:`Planner.plan` runs six stages, each named by the paper's word:

1. ``candidates``: the control sequences of eq. (7) and (8), plus rotate-in-place candidates at
   rest (Assumption 3.1);
2. ``rollout``: each rolled out exactly (eq. 1);
3. ``certify``: the three constraints, the safe disk (on each candidate's backup), the
   convergence half-disk and the maximum distance d_max; with a geofence (:meth:`Planner.set_fence`)
   the backup must also stay inside it by a margin, on its whole continuous path
   (companion.core.fence), as it must stay inside the safe disks;
4. ``score``: eq. (4) over the particles' boundary hypotheses, for the feasible candidates;
5. ``select``: the cheapest;
6. ``commit``: its first control period is commanded and its backup stored. When none is
   feasible the planner keeps executing the previous backup, shifted by one period; it stays
   inside the free space that certified it and ends at rest, so it is safe (Prop. 4.1).

The backup (companion/DESIGN.md §4 and §5). In the paper a candidate is its own backup: the
whole candidate must stay in the current reading's safe disk. By default (planner.short_commit)
the backup is the candidate's first control period followed by braking at u_sp, and it may use
the disks that the readings of the last metres of path proved free as well (planner.memory_m;
planner.memory_inward certifies, besides, a backup inside one of them without the margin that
ends no farther from its centre). When a side flip reverses the travel direction at speed
(planner.reverse_in_motion), the candidates are judged as holding their speed, so the vehicle
turns around without stopping; the backups are unchanged.

Time grid: candidates are control sequences over S = j_max * n sub-steps of h = control_period
seconds (n = dt_plan / control_period), so the first sub-step is exactly what is executed and
the fallback shift is one sub-step. Costs are evaluated at the planning-step ends j = 1..j_max.

The vehicle model (companion.core.vehicle). For the paper's unicycle (the default) the rollouts
are eq. (1) in closed form, as above. For any other vehicle each candidate is the command
sequence the planner would send: speed commands (the planned speed at the end of each period)
and yaw-rate commands (the profile's rate bounded at the speed flown by the curvature and
lateral-acceleration limits and divided by the yaw gain there, so a car's command makes up its
gain up to its steering lock). These are flown through the model from the state the vehicle is
in: the pose and speed measured, and the yaw rate, speed reference, course lag and the commands
still in flight (the delays) from the model run forward with the planner's own setpoints. The
realised paths are what the constraints, eq. (4) and the backups see; a backup (the first
period's commands, then braking commands at u_sp with the first yaw command held) is flown
through the model too, so its braking includes the delays and lags. A car-like vehicle
(turn_radius_min > 0 or yaw_gain_speed > 0) gets no rotate-in-place moves at rest: its rest
moves are forward arcs up to its steering lock. The nominal plans start from the last speed
command (what the vehicle is settling to); the vehicle is at rest when that command and every
one in flight are 0, the model's reference is 0 and the speed reads below vehicle.rest_speed.

Safety with a vehicle model (Prop. 4.1). The paper's argument, as this planner uses it: every
period the vehicle flies the first period of a certified backup, or (the fallback) the next
period of the last one; a backup is certified when its path lies, at sub-step resolution
(kernels.check_safe_union's chord bound over each period's path length), in the union of disks
of radius d_meas - Delta_d_meas - d0 around the poses of readings (shrunk for odometry drift);
any point in such a disk is at least d_true - |p - c| >= (d_meas - Delta_d_meas) - (d_meas -
Delta_d_meas - d0) = d0 from the obstacle; and every backup ends at rest, so falling back keeps
the vehicle inside the free space that certified it. With a model the certified path is the
model's prediction of the backup's commands, from the state the planner believes. Let
vehicle.tracking_error_m = e bound how far the vehicle, flown by a backup's commands (and then
held at rest), gets from that prediction at any instant after the backup is certified. Every
disk is shrunk by e before the check, so each predicted point p lies in some disk of radius r -
e around c, the true position q within e of p lies in the disk of radius r, and q is >= d0 from
the obstacle. Nothing else in the argument used the unicycle: the fallback still flies a
certified backup's remaining commands (its prediction started from the state at its
certification, commands in flight included, so the same bound e applies), every backup still
ends at rest (its speed commands brake to 0 and the model's speed follows them to 0), and
convergence, d_max and eq. (4) are liveness, judged on the same predictions. What e must cover:
on the built-in SITL with the planner told the true model, the float32 pose of the MAVLink link
and, for a copter in wind, the wind's bound (sim.vehicle_models.Wind, which clips the offset the
gusts can cause); in the closed loop without wind the prediction is the vehicle, bit for bit
(e = 0 suffices). Against a real autopilot, what the first-order model leaves out (overshoots,
a copter's speed loss in turns), the speed read within rest_speed of the model's (taken as the
model's), and a setpoint the vehicle never received; the guard of a vehicle that does not
follow (issue 31) is what checks the bound in flight. tests/test_model_safety.py attacks the
argument with the fitted lags and turn radius and with twice the fitted lags.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from companion.core import kernels
from companion.core import vehicle as vmodel
from companion.core.config import Params
from companion.core.fence import FenceZones
from companion.core.scoring import CostEvaluator, PointTerms
from companion.core.types import Estimate, HypothesisArrays, PlanDiagnostics, Setpoint

_REST_SPEED = 1e-3  # m/s: below this the vehicle is "at rest" and rotate-in-place candidates are added
_REST_OFFSETS = np.radians([-60.0, -30.0, 0.0, 30.0, 60.0])
_ESCAPE_OFFSETS = np.radians([-30.0, 0.0, 30.0])  # at rest, around the heading to the roomiest past disk
_MEMORY_SPACING = 0.1  # m of path between the past disks kept (planner.memory_m)


def _tile(a: np.ndarray, n: int) -> np.ndarray:
    """``a`` repeated ``n`` times along its first axis (np.tile of its rows, without its overhead)."""
    return np.concatenate([a] * n)


@dataclass
class CandidateSet:
    """Control sequences of all candidates. acc, yaw: (C, S); first_dv, lam, unfiltered: (C,);
    the distinct yaw-rate profiles (P, S) and each candidate's row in them (C,):
    yaw = profiles[row]."""

    acc: np.ndarray
    yaw: np.ndarray
    first_dv: np.ndarray
    lam: np.ndarray  # eq. (8)'s Lambda, NaN for the moves at rest
    unfiltered: np.ndarray  # True for eq. (8)'s unfiltered turns (planner.yaw_smoothing_fallback)
    profiles: np.ndarray
    row: np.ndarray
    # with a vehicle model (not the unicycle): the commands each candidate sends, speed and yaw
    # rate per control period (C, S), set by Planner.rollout
    cmd_v: np.ndarray | None = None
    cmd_w: np.ndarray | None = None
    # (C,) True for the candidates that back up (planner.reverse_moves); None: none does
    reverse: np.ndarray | None = None


Paths = kernels.Paths  # rolled-out candidates: xy (C, S+1, 2), seg_len (C, S), v and theta (C, S+1)


@dataclass
class Situation:
    """What this period's plan starts from: the pose (``start``: v clipped to [0, v_max], 0 when
    planned from rest), the reading's safe radius, the convergence line at angle ``line``
    through the vehicle with the constraints' geometry (the travel direction along the line,
    d_dec, the estimated nearest point, d_max), and the disks a backup may use (the current
    reading's first)."""

    start: kernels.Start
    safe_radius: float
    line: float
    geometry: kernels.Convergence
    disks: kernels.Disks
    escape: tuple[float, float] | None  # (heading, room in m) toward the roomiest past disk, at rest
    # with a vehicle model: the state the rollouts start from (commands in flight included) and
    # whether the vehicle is at rest; ``start.v`` is then the speed the nominal plans start from
    # (the last speed command: what the vehicle is settling to)
    model: vmodel.ModelStart | None = None
    resting: bool | None = None

    @property
    def at_rest(self) -> bool:
        return self.start.v < _REST_SPEED if self.resting is None else self.resting

    @property
    def tangent_heading(self) -> float:
        return math.atan2(self.geometry.ty, self.geometry.tx)

    @property
    def away_heading(self) -> float:
        return math.atan2(-math.sin(self.line), -math.cos(self.line))


@dataclass
class Backups:
    """Each candidate's backup, the trajectory that certifies it: its controls acc, yaw (C, S)
    and paths. ``flown``: these are what the fallback flies (False: checked straight, see
    :meth:`Planner.backups`)."""

    acc: np.ndarray
    yaw: np.ndarray
    paths: Paths
    flown: bool
    cmd_v: np.ndarray | None = None  # with a vehicle model: the speed commands (C, S); yaw holds the yaw commands


@dataclass
class Certificate:
    """The constraints' verdict on every candidate (C,), the backups that certified them, and
    the paths eq. (4) scores (the candidates, or after a reversal the candidates holding their
    speed)."""

    safe: np.ndarray
    feasible: np.ndarray
    pool: np.ndarray  # the candidates scored: the feasible ones, or the recovery moves
    recovery: bool
    backups: Backups
    scored: Paths
    fence_limited: bool = False  # the fence alone left no candidate feasible (a stop at the fence)


class Planner:
    def __init__(self, params: Params, kern: Any = kernels):
        self.kern = kern  # companion.core.kernels (compiled) or companion.core.reference (plain numpy)
        self.params = params
        pl = params.planner
        self.h = pl.control_period
        self.n_sub = int(round(pl.dt_plan / pl.control_period))
        self.S = pl.j_max * self.n_sub
        # eq. (8): u_theta(j) = u_theta,max * sgn(Lambda) * sat_0^1(|Lambda| - j), held per planning step
        self._lams = np.asarray(pl.lambdas, dtype=np.float64)
        steps = np.arange(pl.j_max)
        turn = (
            params.vehicle.yaw_rate_max
            * np.sign(self._lams)[:, None]
            * np.clip(np.abs(self._lams)[:, None] - steps[None, :], 0.0, 1.0)
        )
        self._yaw_moving = np.repeat(turn, self.n_sub, axis=1)  # (L, S), the same every period
        # the vehicle model (companion.core.vehicle): the unicycle keeps eq. (1)'s exact rollouts
        veh = params.vehicle
        self.ideal = vmodel.is_ideal(veh)
        self.model = vmodel.model_of(veh)
        self.car = vmodel.car_like(veh)
        # a car that backs up (planner.reverse_moves)
        self.reverses = self.car and veh.reverse_speed_max > 0.0 and params.planner.reverse_moves
        self.m = 1 if self.ideal else vmodel.fine_steps(self.h)  # fine steps per control period
        self._predicted: vmodel.ModelState | None = None  # the model's state after the last command
        self._last_cmd_w = 0.0  # the yaw-rate command sent last (the filter starts from the rate wanted)
        self._last_yaw = 0.0  # the yaw rate commanded last period (the yaw filter starts from it)
        self._last_speed = 0.0  # the speed commanded last period (planner.rest_speed)
        self._last_lam = math.nan  # the turn chosen last: scored first this period (it prunes the most)
        self._last_dv = math.nan  # the first-step change chosen last: its candidate is scored first too
        # certified disks of past readings (planner.memory_m)
        # (centre x, y, radius, odometer and unexplained displacement at the reading)
        self._memory: list[tuple[float, float, float, float, float]] = []
        self._recent: tuple[float, float, float, float, float] | None = None
        self._odometer = 0.0
        self._unexplained = 0.0  # m: sum of the pose's displacements its speed and heading do not explain
        self._last_pose: tuple[float, float, float, float] | None = None
        self._periods = 1  # control periods since the last plan (fallbacks on invalid readings between)
        # the probational trajectory being executed: planned speeds (S+1,), yaw rates (S,), path (S+1, 2)
        self._prev_v: np.ndarray | None = None
        self._prev_yaw: np.ndarray | None = None
        self._prev_xy: np.ndarray | None = None
        self._prev_k = 0
        self.fallbacks = 0
        self.recoveries = 0
        self.reversals = 0  # periods planned by planner.reverse_in_motion
        # work counters for the benchmark: point-to-boundary queries and the time spent on them
        self.queries = 0
        self.query_seconds = 0.0
        # the geofence (set_fence): every backup stays inside it by fence_margin; kept over reset()
        self.fence: FenceZones | None = None
        self.fence_margin = 0.0
        self.fence_stops = 0  # periods in which the fence alone left no candidate feasible
        # eq. (4)'s buffers, sized by the particle count (companion.core.scoring)
        est = params.estimator
        self._terms = PointTerms(est.n_particles, 2 * int(round(est.d_hor / est.d_step)) + 1)
        self.exhaustive = False  # True: score every candidate that can be chosen (no pruning; for checks)
        # False: the lazy scoring's loop in Python (CostEvaluator's own), the compiled one's twin
        self.compiled_scoring = True
        # s: the measured delay from a reading's arrival to its setpoint leaving, set by the live
        # service (its running p99); the certifying disks shrink by latency_margin. 0 in simulate,
        # lockstep and replay of those: the plans are then exactly those without it.
        self.latency_s = 0.0

    def set_fence(self, zones: FenceZones | None, margin_m: float = 0.0) -> None:
        """Hold every plan to the fence ``zones`` (map frame; None or empty: no fence): the backup
        that certifies a candidate must stay inside it by ``margin_m`` m along its whole continuous
        path (companion.core.fence), as it must stay inside the safe disks; the fallback then flies
        a backup that is inside, so the vehicle stops at the fence rather than cross it."""
        self.fence = None if zones is None or zones.empty else zones
        self.fence_margin = float(margin_m)

    def reset(self) -> None:
        self._prev_v = self._prev_yaw = self._prev_xy = None
        self._prev_k = 0
        self._last_yaw = 0.0
        self._last_speed = 0.0
        self._last_lam = math.nan
        self._predicted = None
        self._last_cmd_w = 0.0
        self._last_dv = math.nan
        self._memory.clear()
        self._recent = None
        self._last_pose = None
        self._periods = 1

    # -----------------------------------------------------------------------------------------
    # the plan

    def plan(
        self, x: float, y: float, theta: float, v: float, d_meas: float, est: Estimate, hyp: HypothesisArrays
    ) -> tuple[Setpoint, PlanDiagnostics]:
        """Choose the next setpoint. ``hyp`` gives the polylines and the nearest-point views."""
        s = self.situation(x, y, theta, v, d_meas, est)
        cand = self.candidates(
            s.start.v, s.tangent_heading, s.away_heading, theta, s.safe_radius, s.escape, at_rest=s.resting
        )
        paths = self.rollout(s, cand.acc, cand)
        cert = self.certify(s, cand, paths)
        cost = self.score(s, cand, cert, hyp)
        chosen = self.select(cost)
        return self.commit(s, cand, cert, cost, chosen)

    def situation(self, x: float, y: float, theta: float, v: float, d_meas: float, est: Estimate) -> Situation:
        """The pose, the reading's safe disk (d_meas - Delta_d_meas - d0), the convergence line
        (theta + mean alpha) and the disks a backup may use (recorded for the next periods)."""
        params = self.params
        pl, veh = params.planner, params.vehicle
        v_measured = v
        v = min(max(v, 0.0), veh.v_max)
        safe_radius = d_meas - params.estimator.delta_d_meas - veh.d0
        line = theta + est.alpha_mean
        g = params.gamma_trans
        tx, ty = g * math.sin(line), -g * math.cos(line)  # travel direction along the boundary
        model_start, resting, unexplained = None, None, None
        if not self.ideal:
            model_start, resting, unexplained = self._model_start(x, y, theta, v_measured)
            v = 0.0 if resting else min(max(self._last_speed, -veh.reverse_speed_max), veh.v_max)
        elif v < veh.rest_speed and self._last_speed == 0.0:
            # asked to stop and about stopped: at rest (vehicle.rest_speed), also for the past
            # disks, which then count any movement of the pose as unexplained
            v = 0.0
        escape = None
        if pl.short_commit and pl.memory_m > 0.0:
            disks = kernels.Disks(*self._memory_disks(x, y, theta, v, safe_radius, unexplained))
            escape = self._escape(x, y, *disks)
        else:
            disks = kernels.Disks(np.array([x]), np.array([y]), np.array([safe_radius]))
        if self.latency_s > 0.0:
            # the setpoint is late: the disks certify the backups shrunk by what the delay can
            # displace them (latency_margin); the candidates, the escape and the disks kept for
            # the next periods are the reading's own
            if self.ideal:
                held = v == 0.0 and self._last_speed == 0.0
            else:
                held = self._held_at_rest(model_start, bool(resting))
            disks = disks._replace(r=disks.r - self.latency_margin(v, v < _REST_SPEED, held, model_start))
        geometry = kernels.Convergence(x, y, tx, ty, pl.d_dec, est.nearest_mean_x, est.nearest_mean_y, pl.d_max)
        return Situation(
            kernels.Start(x, y, theta, v), safe_radius, line, geometry, disks, escape, model_start, resting
        )

    def _model_start(self, x: float, y: float, theta: float, v: float) -> tuple[vmodel.ModelStart, bool, float | None]:
        """With a vehicle model: the state the rollouts start from, whether the vehicle is at rest,
        and how far the pose is from where the model put it (m; None before the first command).

        The pose (x, y, theta) is measured; the speed too, unless it reads within rest_speed of
        the model's (the odometry's noise: then the model's); the yaw rate, the speed
        reference, the course's lag behind the heading and the commands in flight are the
        model's, run forward with the planner's own commands (:meth:`_advance_model`). At rest:
        the last speed command and every one still in flight 0, the reference at 0 and the speed
        below rest_speed (or 1 mm/s); the speed is then 0."""
        veh = self.params.vehicle
        pred = self._predicted
        if pred is None:
            st = vmodel.ModelState.at(self.model, x, y, theta, max(v, 0.0))
            unexplained = None
        else:
            st = pred.copy()
            p = st.s
            unexplained = math.hypot(x - p[vmodel.X], y - p[vmodel.Y])
            # the course keeps its lag behind the heading (as the vehicle carries it)
            course = vmodel.relative_course(theta, float(p[vmodel.COURSE]), float(p[vmodel.THETA]))
            odo = float(p[vmodel.V])
            if veh.course_tau_s > 0.0:
                odo = vmodel.odometry_speed(odo, theta, course)
            if not abs(v - odo) <= veh.rest_speed:
                slip = math.cos(theta - course)
                p[vmodel.V] = v / slip if veh.course_tau_s > 0.0 and slip > 0.5 else v
            p[vmodel.X], p[vmodel.Y], p[vmodel.THETA], p[vmodel.COURSE] = x, y, theta, course
        p = st.s
        p[vmodel.V] = min(max(p[vmodel.V], -veh.reverse_speed_max), veh.v_max)
        resting = (
            self._last_speed == 0.0
            and not st.qv.any()
            and p[vmodel.R] == 0.0
            and abs(p[vmodel.V]) < max(veh.rest_speed, _REST_SPEED)
        )
        if resting:
            p[vmodel.V] = 0.0
        return vmodel.ModelStart(p, st.qv, st.qw), resting, unexplained

    def _held_at_rest(self, start: vmodel.ModelStart | None, resting: bool) -> bool:
        """latency_margin's ``held`` with a vehicle model: at rest (the model's prediction, no
        speed command in flight) and its yaw settled under the last yaw command (every one in
        flight equal to it, the yaw rate within 1e-4 rad/s of what it gives at standstill), so
        that holding it through a delay only turns the vehicle, at a steady rate."""
        if not resting or start is None:
            return False
        w_cmd = vmodel.clip_command(self.params.vehicle, 0.0, self._last_cmd_w)[1]
        if start.qw.size and not bool(np.all(start.qw == w_cmd)):
            return False
        bound = float(vmodel.yaw_bound(self.model, 0.0))
        steady = min(max(float(vmodel.yaw_gain(self.model, 0.0)) * w_cmd, -bound), bound)
        return abs(float(start.s[vmodel.W]) - steady) <= 1e-4

    def _advance_model(self, start: vmodel.ModelState, setpoint: Setpoint) -> None:
        """The model's state one control period after ``start`` under ``setpoint``: where the
        vehicle will be when the next reading comes (the same step as the SITL's)."""
        v_cmd, w_cmd = vmodel.clip_command(self.params.vehicle, setpoint.v, setpoint.yaw_rate)
        new = start.copy()
        out = np.empty((self.m, 10))
        vmodel.respond_fine(self.model, new.s, (new.qv, new.qw), (v_cmd, w_cmd), np.zeros((self.m, 2)), out)
        self._predicted = new

    def latency_margin(
        self, v: float, at_rest: bool = False, held: bool = False, start: vmodel.ModelStart | None = None
    ) -> float:
        """How far (m) a reading-to-setpoint delay of ``latency_s`` can move a backup away from
        where it was certified: each disk's radius shrinks by it, so a late setpoint shrinks the
        safe disk instead of being a silent risk (companion/DESIGN.md §5).

        The plan starts from the pose of the reading, but its setpoint reaches the vehicle L =
        latency_s later; meanwhile the vehicle flies the previous setpoint, and every later
        setpoint is late by the same L (the path is the same, in time shifted by L). At the
        switch the vehicle is within v_bar L of the planned start (v_bar = min(v + a L, v_max),
        a = accel_max), its speed within a L and its heading within w L (w = yaw_rate_max).
        Flown with the same controls from there, the backup's position at any time differs
        from the planned one by at most the start offset, plus the integral of the speed
        difference (at most a L over the backup's duration T), plus the heading offset times
        the path length l (|v' e(th') - v e(th)| <= |v' - v| + v |th' - th|). So the margin is

            L (v_bar + a T + w l),

        with T and l bounded over every backup: with planner.short_commit moving, one control
        period h then braking at u_sp (T <= h + v_max / u_sp, l <= v_max h + v_max^2 / (2 u_sp));
        at rest (a turn in place may precede it) or without short_commit (the whole candidate),
        T <= the horizon S h, and without short_commit l <= v_max S h. A backup inside a disk
        shrunk by the margin is, so displaced, inside the disk: with a delay the certified set
        can only shrink (tests/test_latency.py). 0 when latency_s is 0, so the plans are those
        of a planner without it bit for bit (simulate, lockstep, replay).

        ``held``: at rest under a stop (the last speed command 0; with a vehicle model none in
        flight, the reference at 0 and the yaw settled under the last yaw command,
        :meth:`_held_at_rest`). Through the delay the vehicle keeps that stop, so the plan is
        flown L later from where it starts, up to what the vehicle creeps at rest
        (rest_speed L), with no speed difference and a heading turned by at most w L (the yaw
        rate is steady, so the difference stays that); a direction of motion that lags the
        heading (vehicle.course_tau_s, ``start`` the model's state) moves meanwhile by at most
        L (|theta - course| + w L) / course_tau_s, and the course stays between the heading and
        itself after. The margin is L rest_speed plus the larger turn times l. This is what
        lets a vehicle that stopped near a wall move again: the bound above counts a T of the
        whole horizon at rest (0.17 m for ArduCopter's 1.92 m/s^2 at a 12 ms delay), more than
        the disk it has there (tests/test_latency.py attacks the held bound with each vehicle model)."""
        lat = self.latency_s
        if lat <= 0.0:
            return 0.0
        pl, veh = self.params.planner, self.params.vehicle
        h, v_max, a, u = self.h, veh.v_max, veh.accel_max, pl.u_sp
        horizon = self.S * h
        duration = h + v_max / u if (pl.short_commit and not at_rest) else horizon
        length = v_max * h + v_max * v_max / (2.0 * u) if pl.short_commit else v_max * horizon
        if held:
            turn = veh.yaw_rate_max * lat
            if start is not None and veh.course_tau_s > 0.0:
                lag = abs(float(kernels.wrap(start.s[vmodel.THETA] - start.s[vmodel.COURSE])))
                turn = max(turn, lat * (lag + turn) / veh.course_tau_s)
            return lat * (max(v, 0.0) + veh.rest_speed) + turn * length
        v_bar = min(max(v, 0.0) + a * lat, v_max)
        return lat * (v_bar + a * duration + veh.yaw_rate_max * length)

    # -----------------------------------------------------------------------------------------
    # candidates

    def yaw_profiles(self) -> tuple[np.ndarray, np.ndarray]:
        """Yaw-rate sequences of eq. (8)'s turns (L, S) and their Lambda (L,), the same every period."""
        return self._yaw_moving, self._lams

    def first_step_changes(self, v: float, v_top: float | None = None) -> np.ndarray:
        """Speed changes over the first planning step: eq. (7) plus the configured extras, up to
        ``v_top`` (v_max; backing up, reverse_speed_max)."""
        pl, veh = self.params.planner, self.params.vehicle
        top = veh.v_max if v_top is None else v_top
        up = min(pl.u_sp * pl.dt_plan, top - v)
        down = -min(pl.u_sp * pl.dt_plan, v)
        dvs = [up, down] + [min(max(dv, -v), top - v) for dv in pl.extra_first_dv]
        out: list[float] = []
        for dv in dvs:
            if all(abs(dv - o) > 1e-9 for o in out):
                out.append(dv)
        return np.array(out)

    def candidates(
        self,
        v: float,
        tangent_heading: float,
        away_heading: float,
        theta: float,
        safe_radius: float = math.inf,
        escape: tuple[float, float] | None = None,
        at_rest: bool | None = None,
    ) -> CandidateSet:
        """Every candidate of this period: every (first-step change, turn) pair (eq. 7, 8), and
        at rest the rotate-then-perturb moves; ``escape`` = (heading, room in m) adds, at rest,
        those toward the past disk with the most room (planner.memory_m). ``at_rest``: None
        for v below 1 mm/s. A car-like vehicle (companion.core.vehicle.car_like) cannot turn in
        place: its rest moves are forward arcs (:meth:`_rest_arcs`)."""
        pl = self.params.planner
        n, S = self.n_sub, self.S
        backing = v < 0.0  # backing up (planner.reverse_moves): eq. (7) mirrored, on |v|
        speed = -v if backing else v
        dvs = self.first_step_changes(speed, self.params.vehicle.reverse_speed_max if backing else None)
        yaw, lams, unfiltered = self._turn_profiles(speed, safe_radius)
        # first-step change major: acc (D, S) x yaw (L, S)
        acc = np.full((dvs.size, S), -pl.u_sp)
        acc[:, :n] = (dvs / pl.dt_plan)[:, None]
        if backing and pl.reverse_recovers:
            # the way out of a reverse brakes at u_sp (its speed clips at 0): spread over the
            # planning step, each period's replan would take another h / dt_plan of what is
            # left, and the car would creep backwards for tens of seconds before it is at rest
            acc[np.abs(dvs + speed) < 1e-12, :n] = -pl.u_sp
        L = lams.size
        moving = CandidateSet(
            np.repeat(acc, L, axis=0),
            _tile(yaw, dvs.size),
            np.repeat(-dvs if backing else dvs, L),  # a faster reverse is a loss of speed in eq. (4)
            _tile(lams, dvs.size),
            _tile(unfiltered, dvs.size),
            yaw,
            _tile(np.arange(L), dvs.size),
            reverse=np.full(dvs.size * L, True) if backing else None,
        )
        if not (v < _REST_SPEED if at_rest is None else at_rest):
            return moving
        reverse = None
        if self.car:
            rest_acc, rest_yaw = self._rest_arcs(safe_radius - self.params.vehicle.tracking_error_m)
            if self.reverses:
                forward = len(rest_acc)
                rest_acc, rest_yaw = rest_acc + rest_acc, rest_yaw + rest_yaw
                reverse = np.zeros(dvs.size * L + len(rest_acc), dtype=np.bool_)
                reverse[dvs.size * L + forward :] = True
        else:
            rest_acc, rest_yaw = self._rest_moves(tangent_heading, away_heading, theta, safe_radius, escape)
        k = len(rest_acc)
        return CandidateSet(
            np.concatenate([moving.acc, rest_acc]),
            np.concatenate([moving.yaw, rest_yaw]),
            np.concatenate([moving.first_dv, np.zeros(k)]),
            np.concatenate([moving.lam, np.full(k, np.nan)]),
            np.concatenate([moving.unfiltered, np.zeros(k, dtype=np.bool_)]),
            np.concatenate([yaw, rest_yaw]),
            np.concatenate([moving.row, L + np.arange(k)]),
            reverse=reverse,
        )

    def _turn_profiles(self, v: float, safe_radius: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The moving candidates' yaw-rate profiles (P, S), their Lambda and whether each is one
        of eq. (8)'s unfiltered turns (P,): eq. (8)'s turns, or with planner.yaw_smoothing_s
        their filtered form, then (planner.yaw_smoothing_fallback) eq. (8)'s own besides."""
        pl, veh = self.params.planner, self.params.vehicle
        raw, lams = self.yaw_profiles()  # read only: eq. (8)'s profiles are shared between periods
        yaw = raw.copy()
        if pl.yaw_smoothing_s <= 0.0:
            return yaw, lams, np.zeros(lams.size, dtype=np.bool_)
        # the first control period turns toward the profile's rate by h / tau of the way, tau
        # scaled by v / v_max: what a lag costs is the distance flown meanwhile, so at low speed
        # (a corner, near a wall) the turn is hardly delayed
        tau = pl.yaw_smoothing_s * v / veh.v_max
        if pl.yaw_smoothing_room_m > 0.0:
            # near a wall (a small safe disk) the filter opens: a turn that waits costs room
            tau *= min(max(safe_radius, 0.0) / pl.yaw_smoothing_room_m, 1.0)
        k = min(self.h / tau, 1.0) if tau > 0.0 else 1.0
        if pl.yaw_smoothing_profile:
            self.kern.filter_profiles(raw, self._last_yaw, k, yaw)  # along the whole profile
        else:
            yaw[:, 0] = self._last_yaw + (yaw[:, 0] - self._last_yaw) * k
        if pl.yaw_smoothing_fallback and k < 1.0:
            return np.concatenate([yaw, raw]), np.concatenate([lams, lams]), np.repeat([False, True], lams.size)
        return yaw, lams, np.zeros(lams.size, dtype=np.bool_)

    def _rest_moves(
        self,
        tangent_heading: float,
        away_heading: float,
        theta: float,
        safe_radius: float,
        escape: tuple[float, float] | None,
    ) -> tuple[list[np.ndarray], list[np.ndarray]]:
        """At rest (Assumption 3.1): rotate in place toward a heading, then equal and opposite
        accelerations (a forward perturbation). Returns the controls acc, yaw (S,) of each."""
        pl, veh = self.params.planner, self.params.vehicle
        n, S = self.n_sub, self.S
        acc_list, yaw_list = [], []
        bases = [(tangent_heading, _REST_OFFSETS, safe_radius), (away_heading, _REST_OFFSETS, safe_radius)]
        if escape is not None:
            bases.append((escape[0], _ESCAPE_OFFSETS, escape[1]))
        for base, offsets, room in bases:
            for off in offsets:
                dpsi = kernels.wrap(base + off - theta)
                n_rot = int(math.ceil(abs(dpsi) / (veh.yaw_rate_max * self.h) - 1e-9))
                # the paper's perturbation (u_sp), half of it, and one sized to fit the safe disk
                # (it travels u dt^2, so near a wall it can still move; planner.fit_perturbation)
                fit = min(max(0.8 * room / pl.dt_plan**2, 0.01 * pl.u_sp), pl.u_sp)
                for u in (pl.u_sp, 0.5 * pl.u_sp, fit) if pl.fit_perturbation else (pl.u_sp,):
                    acc = np.full(S, -u)
                    yaw = np.zeros(S)
                    if n_rot:
                        acc[:n_rot] = 0.0
                        yaw[:n_rot] = dpsi / (n_rot * self.h)
                    acc[n_rot : n_rot + n] = u
                    acc_list.append(acc)
                    yaw_list.append(yaw)
        return acc_list, yaw_list

    def _rest_arcs(self, room: float) -> tuple[list[np.ndarray], list[np.ndarray]]:
        """At rest, for a vehicle that cannot turn in place: forward arcs, the paper's
        perturbation (u_sp for one planning step, then -u_sp), half of it and one sized to the
        safe disk, each straight and along arcs of curvature +-1/2 and +-1 of the steering
        lock's. Their yaw rates are curvature times the planned speed; the commands come from
        the model's rollout (its yaw gain and bound at the speed flown). acc, yaw (S,) of each."""
        pl = self.params.planner
        n, S = self.n_sub, self.S
        kappa_max = 1.0 / max(self.params.vehicle.turn_radius_min, 1e-9)
        fit = min(max(0.8 * room / pl.dt_plan**2, 0.01 * pl.u_sp), pl.u_sp)
        acc_list, yaw_list = [], []
        for u in (pl.u_sp, 0.5 * pl.u_sp, fit) if pl.fit_perturbation else (pl.u_sp,):
            acc = np.full(S, -u)
            acc[:n] = u
            speed = np.clip(np.concatenate([[0.0], np.cumsum(acc) * self.h]), 0.0, None)
            mean_speed = 0.5 * (speed[:-1] + speed[1:])
            for share in (-1.0, -0.5, 0.0, 0.5, 1.0):
                acc_list.append(acc)
                yaw_list.append(share * kappa_max * mean_speed)
        return acc_list, yaw_list

    # -----------------------------------------------------------------------------------------
    # rollout

    def rollout(self, s: Situation, acc: np.ndarray, cand: CandidateSet) -> Paths:
        """The candidates flown with the controls ``acc`` and their yaw rates (eq. 1), each
        profile's series computed once (eq. 8's turns are shared by every first-step change).
        With a vehicle model: the candidates are the commands the planner would send, speed
        ``speed_commands(acc)`` and yaw rate the profile's rate bounded and compensated at the
        speed flown (companion.core.vehicle.rollout_model), flown through the model from the
        state the vehicle is in; the commands are stored in ``cand``."""
        out = kernels.empty_paths(acc.shape[0], self.S)
        if self.ideal:
            self.kern.rollout_rows(s.start, acc, cand.profiles, cand.row, self.h, self.params.vehicle.v_max, out)
            return out
        cmd_v = self.speed_commands(s.start.v, acc, cand.reverse)
        cmd_w = np.empty_like(cmd_v)
        self._roll_model(s, vmodel.ModelPlan(cmd_v, cand.profiles, cand.row, True), out, cmd_w)
        if acc is cand.acc:
            cand.cmd_v, cand.cmd_w = cmd_v, cmd_w
        return out

    def speed_commands(self, v0: float, acc: np.ndarray, reverse: np.ndarray | None = None) -> np.ndarray:
        """The speed commands (C, S) of the controls acc (C, S): the planned speed at the end of
        each control period, from v0, within [0, v_max]; the rows marked ``reverse`` (C,) are
        speeds backing up, acc their magnitude's change, from |v0|, within [0, reverse_speed_max].
        Below 1 mm/s a command is 0."""
        veh = self.params.vehicle
        if reverse is None:
            mag = np.clip(v0 + np.cumsum(acc, axis=1) * self.h, 0.0, veh.v_max)
        else:
            top = np.where(reverse, veh.reverse_speed_max, veh.v_max)[:, None]
            mag = np.clip(abs(v0) + np.cumsum(acc, axis=1) * self.h, 0.0, top)
        # a speed under 1 mm/s is a stop: eq. (7)'s braking, re-planned every period, only halves
        # its way to 0 (the planner counts as at rest only after a command of exactly 0)
        mag[mag < _REST_SPEED] = 0.0
        return mag if reverse is None else np.where(reverse[:, None], -mag, mag)

    def _roll_model(self, s: Situation, plan: vmodel.ModelPlan, out: Paths, cmd_w: np.ndarray) -> None:
        """``plan`` flown through the model from the situation's model state (out, and the yaw
        commands flown into cmd_w)."""
        assert s.model is not None
        speeds = np.empty((plan.u_v.shape[0] if plan.compensate else 0, self.S * self.m + 1))
        self.kern.rollout_model(s.model, self.model, plan, self.m, speeds, out, cmd_w)

    # -----------------------------------------------------------------------------------------
    # certify

    def certify(self, s: Situation, cand: CandidateSet, paths: Paths) -> Certificate:
        """The three constraints: each candidate's backup in certified free space (safety), the
        candidate itself in the convergence half-disk and within d_max of the estimated nearest
        point. Then which candidates eq. (4) scores: the feasible ones (the unfiltered turns
        only when no filtered one is), or at rest with none feasible the recovery moves."""
        pl = self.params.planner
        backups = self.backups(s, cand, paths)
        safe = self.safe(s, backups.paths)
        disk_safe = safe
        if self.fence is not None:
            safe = safe & self.inside_fence(s, cand, backups)
        conv, maxd = self.converges(s, paths)
        scored = paths
        if pl.short_commit and pl.reverse_in_motion and not s.at_rest and safe.any() and not (conv & maxd).any():
            # the travel direction reversed (a side flip between two walls about equally near):
            # no candidate that brakes after its first planning step can come back past the
            # vehicle, so judge the same candidates as holding their speed after it; the
            # backups, which alone certify safety, are unchanged
            held_acc = cand.acc.copy()
            held_acc[:, self.n_sub :] = 0.0
            held = self.rollout(s, held_acc, cand)
            conv_h, maxd_h = self.converges(s, held)
            if (safe & conv_h & maxd_h).any():
                scored, conv, maxd = held, conv_h, maxd_h
                self.reversals += 1
        if pl.reverse_recovers and cand.reverse is not None:
            conv = conv | cand.reverse  # backing up is a recovery move: it need not converge
        feasible = safe & conv & maxd
        fence_limited = self.fence is not None and not feasible.any() and bool((disk_safe & conv & maxd).any())
        if (feasible & ~cand.unfiltered).any():
            feasible &= ~cand.unfiltered  # the unfiltered turns only when no filtered candidate is feasible
        pool, recovery = feasible, False
        if not feasible.any() and pl.recovery and (s.at_rest or s.start.v < 0.0):
            # at rest (or backing up, planner.reverse_moves) with no convergent move: allow a
            # safe move that ignores convergence (recovery)
            pool = safe & maxd & (np.abs(scored.xy[:, -1] - [s.start.x, s.start.y]).sum(axis=1) > 1e-6)
            recovery = bool(pool.any())
        if fence_limited:
            self.fence_stops += 1
        return Certificate(safe, feasible, pool, recovery, backups, scored, fence_limited)

    def backups(self, s: Situation, cand: CandidateSet, paths: Paths) -> Backups:
        """Each candidate's backup. In the paper the candidate is its own backup. With
        planner.short_commit it is the candidate's first control period, then braking at u_sp
        at once: with the past disks checked as flown (the first period's yaw rate held while
        braking); without them checked straight, since a straight path from the vehicle passes
        the disk check iff its length fits and any turn at the same speeds stays within that
        length of the start, so the backup flown (which keeps turning) is inside the safe disk
        too."""
        pl = self.params.planner
        if not self.ideal:
            return self._model_backups(s, cand, paths)
        if not pl.short_commit:
            return Backups(cand.acc, cand.yaw, paths, True)
        acc = np.full_like(cand.acc, -pl.u_sp)
        acc[:, 0] = cand.acc[:, 0]
        if pl.memory_m <= 0.0:
            yaw = np.zeros_like(cand.yaw)
            return Backups(acc, yaw, self.rollout_controls(s, acc, yaw), False)
        yaw = np.repeat(cand.yaw[:, :1], self.S, axis=1)
        if pl.memory_inward and s.at_rest:
            # at rest a turn in place moves nothing, so a backup that only turns would certify a
            # plan that cannot go on: the backup follows the candidate through its turn in place
            # and its first moving period, then brakes
            self._through_turn_in_place(cand, acc, yaw)
        return Backups(acc, yaw, self.rollout_controls(s, acc, yaw), True)

    def _model_backups(self, s: Situation, cand: CandidateSet, paths: Paths) -> Backups:
        """With a vehicle model, each backup is a command sequence flown through the model, so
        its braking includes the delays and lags: the candidate's first period's commands (what
        is sent), then speed commands braking at u_sp with the first yaw command held (for a
        car, about the same curvature). At rest with planner.memory_inward it follows the
        candidate through its turn in place and its first moving period. In the paper's form
        (no short commitment) the candidate is its own backup."""
        pl = self.params.planner
        assert cand.cmd_v is not None and cand.cmd_w is not None
        if not pl.short_commit:
            return Backups(cand.acc, cand.cmd_w, paths, True, cand.cmd_v)
        acc = np.full_like(cand.acc, -pl.u_sp)
        acc[:, 0] = cand.acc[:, 0]
        cmd_v = self.speed_commands(s.start.v, acc, cand.reverse)
        cmd_w = np.repeat(cand.cmd_w[:, :1], self.S, axis=1)
        if pl.memory_m > 0.0 and pl.memory_inward and s.at_rest:
            moving = cand.acc > 0.0
            first = np.where(moving.any(axis=1), np.argmax(moving, axis=1), 0)
            for c in np.flatnonzero(first):
                r = first[c]
                cmd_v[c, : r + 1] = cand.cmd_v[c, : r + 1]
                cmd_w[c, : r + 1] = cand.cmd_w[c, : r + 1]
                cmd_w[c, r + 1 :] = cand.cmd_w[c, r]
                brake = np.clip(abs(cand.cmd_v[c, r]) - pl.u_sp * self.h * np.arange(1, self.S - r), 0.0, None)
                cmd_v[c, r + 1 :] = np.copysign(brake, cand.cmd_v[c, r])
        out = kernels.empty_paths(acc.shape[0], self.S)
        flown_w = np.empty_like(cmd_w)
        self._roll_model(s, vmodel.ModelPlan(cmd_v, cmd_w, np.arange(acc.shape[0]), False), out, flown_w)
        return Backups(acc, flown_w, out, True, cmd_v)

    def rollout_controls(self, s: Situation, acc: np.ndarray, yaw: np.ndarray) -> Paths:
        """Trajectories flown with their own controls acc, yaw (C, S), row by row (the backups)."""
        out = kernels.empty_paths(acc.shape[0], self.S)
        self.kern.rollout(s.start, acc, yaw, self.h, self.params.vehicle.v_max, out)
        return out

    def safe(self, s: Situation, backups: Paths) -> np.ndarray:
        """Safety: each backup inside the union of the disks proved free (the current reading's,
        and with planner.memory_m the past readings'), memory_margin_m inside them; with
        planner.memory_inward also inside one of them without the margin and ending no farther
        from its centre than it starts."""
        pl = self.params.planner
        memory = pl.short_commit and pl.memory_m > 0.0
        safe = np.empty(backups.xy.shape[0], dtype=np.bool_)
        free = s.disks
        if self.params.vehicle.tracking_error_m > 0.0:
            # the vehicle stays within tracking_error_m of the model's path: every disk shrinks by it
            free = free._replace(r=free.r - self.params.vehicle.tracking_error_m)
        disks = free._replace(r=free.r - pl.memory_margin_m) if memory else free
        self.kern.check_safe_union(backups.xy, backups.seg_len, disks, safe)
        if memory and pl.memory_inward:
            self.kern.check_safe_inward(backups.xy, backups.seg_len, free, safe)
        return safe

    def inside_fence(self, s: Situation, cand: CandidateSet, backups: Backups) -> np.ndarray:
        """The geofence: each backup as flown inside it by fence_margin on its whole continuous path
        (companion.core.fence.check_inside_fence). A backup checked straight against the disk (a
        turn stays within its length of the start) is flown turning, its first period's yaw rate
        held, and the fence is no disk: that one is rolled out as flown for this check."""
        assert self.fence is not None
        flown = backups.paths
        if not backups.flown:
            flown = self.rollout_controls(s, backups.acc, np.repeat(cand.yaw[:, :1], self.S, axis=1))
        inside = np.empty(flown.xy.shape[0], dtype=np.bool_)
        self.kern.check_inside_fence(flown.xy, flown.seg_len, self.fence, self.fence_margin, inside)
        return inside

    def converges(self, s: Situation, paths: Paths) -> tuple[np.ndarray, np.ndarray]:
        """Convergence (the half-disk toward the travel direction, less the d_dec strip) and the
        maximum distance d_max from the estimated nearest point, of every path."""
        c = paths.xy.shape[0]
        conv, maxd = np.empty(c, dtype=np.bool_), np.empty(c, dtype=np.bool_)
        self.kern.check_convergence(paths.xy, s.geometry, conv, maxd)
        return conv, maxd

    def _through_turn_in_place(self, cand: CandidateSet, acc_b: np.ndarray, yaw_b: np.ndarray) -> None:
        """At rest: each backup (acc_b, yaw_b: (C, S), braking after the first sub-step) made to
        follow its candidate up to and including the first sub-step that accelerates (the
        sub-steps before it turn in place), then brake holding that sub-step's yaw rate."""
        moving = cand.acc > 0.0
        first = np.where(moving.any(axis=1), np.argmax(moving, axis=1), 0)
        for c in np.flatnonzero(first):
            r = first[c]
            acc_b[c, : r + 1] = cand.acc[c, : r + 1]
            yaw_b[c, : r + 1] = cand.yaw[c, : r + 1]
            yaw_b[c, r + 1 :] = cand.yaw[c, r]

    # -----------------------------------------------------------------------------------------
    # score, select

    def score(self, s: Situation, cand: CandidateSet, cert: Certificate, hyp: HypothesisArrays) -> np.ndarray:
        """Eq. (4) of the candidates in the pool that can be chosen, +inf elsewhere (C,). With
        planner.steer_at_hold (moving, some candidate that holds its speed feasible) only those
        of the turn it chooses can be. Candidates are scored lazily (companion.core.scoring):
        one whose lower bound exceeds a cost already found is never scored (+inf); the choice
        and every scored cost are those of scoring them all (``self.exhaustive``)."""
        cost = np.full(cand.acc.shape[0], np.inf)
        pool = cert.pool
        if not pool.any():
            return cost
        weight = self._progress_weight(cand)
        extra = None if weight is None else self._reverse_heading_cost(s, cand, cert.scored)
        ev = self.evaluator(cert.scored.xy, cand.first_dv, hyp, weight, extra)
        hold = pool & (np.abs(cand.first_dv) < 1e-9) & ~np.isnan(cand.lam)
        if self.params.planner.steer_at_hold and not s.at_rest and hold.any():
            self._steer_at_hold(cost, pool, hold, cand, ev)
        else:
            # the last period's choice first: usually (about) the cheapest, so its cost prunes the most
            ev.cheapest(cost, pool, pool & self._last_choice(cand), self.exhaustive)
            if np.isfinite(cost).any():  # only the next period's first guess
                best = int(np.argmin(cost))
                self._last_lam, self._last_dv = cand.lam[best], cand.first_dv[best]
        return cost

    def _last_choice(self, cand: CandidateSet) -> np.ndarray:
        """(C,) the candidate with the last period's turn and the first-step change nearest the
        last period's (the changes follow the speed), a guess at this period's choice."""
        out = np.zeros(cand.lam.shape[0], dtype=np.bool_)
        same = np.flatnonzero(cand.lam == self._last_lam)
        if same.size and math.isfinite(self._last_dv):
            out[same[np.argmin(np.abs(cand.first_dv[same] - self._last_dv))]] = True
        return out

    def evaluator(
        self,
        xy: np.ndarray,
        first_dv: np.ndarray,
        hyp: HypothesisArrays,
        progress_weight: np.ndarray | None = None,
        extra_cost: np.ndarray | None = None,
    ) -> CostEvaluator:
        """Eq. (4) of the paths xy (C, S+1, 2) on demand: the positions it sums over are the
        ends of the planning steps."""
        pts = xy[:, self.n_sub :: self.n_sub][:, : self.params.planner.j_max]  # (C, j_max, 2)
        origin = (float(xy[0, 0, 0]), float(xy[0, 0, 1]))
        return CostEvaluator(self, pts, first_dv, hyp, origin, self._terms, progress_weight, extra_cost)

    def _reverse_heading_cost(self, s: Situation, cand: CandidateSet, paths: Paths) -> np.ndarray:
        """planner.reverse_recovers: what a move that backs up is for, turning the car toward
        the boundary's tangent so that it can drive on: gamma1 * turn_radius_min per radian of
        heading error at its end (the sideways metres a car needs to take out that error);
        0 for the others (C,)."""
        assert cand.reverse is not None
        err = np.abs(np.angle(np.exp(1j * (paths.theta[:, -1] - s.tangent_heading))))
        weight = self.params.planner.gamma1 * self.params.vehicle.turn_radius_min
        return np.where(cand.reverse, weight * err, 0.0)

    def _progress_weight(self, cand: CandidateSet) -> np.ndarray | None:
        """planner.reverse_recovers: eq. (4)'s progress counts 0 for the candidates that back up,
        1 for the others; None when every weight is 1."""
        if cand.reverse is None or not self.params.planner.reverse_recovers or not cand.reverse.any():
            return None
        return np.where(cand.reverse, 0.0, 1.0)

    def _steer_at_hold(
        self,
        cost: np.ndarray,
        pool: np.ndarray,
        hold: np.ndarray,
        cand: CandidateSet,
        ev: CostEvaluator,
    ) -> None:
        """planner.steer_at_hold: the turn is the one eq. (4) prefers among the feasible
        candidates that hold the speed (``hold``), the first-step change then the best feasible
        one with that turn, so which changes of speed the noisy reading's disk allows no longer
        swings the turn. Only those candidates are scored (each candidate's cost is its own,
        whatever else is scored with it); the feasible ones with other turns keep an infinite
        cost. The last period's turn is scored first, with the last period's choice (usually
        the turn is kept, and their costs then prune the most)."""
        # with it the last period's whole choice, usually the next stage's cheapest (one kernel call)
        ev.cheapest(
            cost, hold, pool & ((hold & (cand.lam == self._last_lam)) | self._last_choice(cand)), self.exhaustive
        )
        lam = cand.lam[hold][np.argmin(cost[hold])]
        cost[cand.lam != lam] = np.inf
        ev.cheapest(cost, pool & (cand.lam == lam), np.zeros_like(pool), self.exhaustive)
        best = int(np.argmin(cost))
        self._last_lam, self._last_dv = lam, cand.first_dv[best]

    @staticmethod
    def select(cost: np.ndarray) -> int:
        """The cheapest candidate, -1 when none is feasible."""
        return int(np.argmin(cost)) if np.isfinite(cost).any() else -1

    # -----------------------------------------------------------------------------------------
    # commit

    def commit(
        self, s: Situation, cand: CandidateSet, cert: Certificate, cost: np.ndarray, chosen: int
    ) -> tuple[Setpoint, PlanDiagnostics]:
        """Command the chosen candidate's first control period and store its backup, the
        trajectory executed from now on if nothing else is feasible; or, with none chosen, fly
        the next period of the stored one (the fallback)."""
        if chosen >= 0:
            v_b, yaw_b, xy_b = self._backup_flown(s, cand, cert.backups, chosen)
            self._prev_v, self._prev_yaw, self._prev_xy = v_b, yaw_b, xy_b
            self._prev_k = 1  # next period starts at sample 1 of this trajectory
            if cert.recovery:
                self.recoveries += 1
            if self.ideal:
                setpoint = Setpoint(float(v_b[1]), float(cand.yaw[chosen, 0]))
            else:
                assert cand.cmd_w is not None
                setpoint = Setpoint(float(v_b[1]), float(cand.cmd_w[chosen, 0]))
            chosen_path = xy_b
        else:
            self.fallbacks += 1
            setpoint, chosen_path = self._fallback_step()
        self._last_yaw = setpoint.yaw_rate
        self._last_speed = setpoint.v
        if not self.ideal:
            assert s.model is not None
            if chosen >= 0:
                # the yaw filter goes on from the rate the plan wanted, not the compensated command
                self._last_yaw = float(cand.yaw[chosen, 0])
            self._last_cmd_w = setpoint.yaw_rate
            self._advance_model(vmodel.ModelState(s.model.s, s.model.qv, s.model.qw), setpoint)
        diag = PlanDiagnostics(
            safe_radius=s.safe_radius,
            line_angle=s.line,
            candidate_first_dv=cand.first_dv,
            candidate_lambda=cand.lam,
            candidate_cost=cost,
            candidate_feasible=cert.feasible,
            candidate_paths=cert.scored.xy,
            chosen=chosen,
            chosen_path=chosen_path,
            fallback=chosen < 0,
            recovery=cert.recovery,
            fence_limited=cert.fence_limited,
            latency_s=self.latency_s,
        )
        return setpoint, diag

    def _backup_flown(
        self, s: Situation, cand: CandidateSet, b: Backups, chosen: int
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The chosen candidate's backup as flown, speeds (S+1,), yaw rates (S,), path (S+1, 2):
        the one certified, or, when that was checked straight, the same controls with the first
        period's yaw rate held. With a vehicle model: the speed commands after the start's
        speed (S+1,), the yaw commands (S,) and the path as the model flies them."""
        if b.cmd_v is not None:
            return np.concatenate([[s.start.v], b.cmd_v[chosen]]), b.yaw[chosen].copy(), b.paths.xy[chosen].copy()
        if b.flown:
            return b.paths.v[chosen].copy(), b.yaw[chosen].copy(), b.paths.xy[chosen].copy()
        yaw = np.full((1, self.S), cand.yaw[chosen, 0])
        flown = self.rollout_controls(s, b.acc[chosen : chosen + 1], yaw)
        return flown.v[0].copy(), yaw[0].copy(), flown.xy[0].copy()

    def _fallback_step(self) -> tuple[Setpoint, np.ndarray]:
        if self._prev_v is None or self._prev_yaw is None or self._prev_xy is None or self._prev_k >= self.S:
            return Setpoint.stop(), np.zeros((1, 2))
        k = self._prev_k
        self._prev_k += 1
        return Setpoint(float(self._prev_v[k + 1]), float(self._prev_yaw[k])), self._prev_xy[k:]

    def fallback_setpoint(self) -> tuple[Setpoint, np.ndarray]:
        """Next setpoint of the previous trajectory (used also while measurements are invalid)."""
        self.fallbacks += 1
        self._periods += 1
        sp, path = self._fallback_step()
        self._last_yaw = sp.yaw_rate
        self._last_speed = sp.v
        if not self.ideal and self._predicted is not None:
            self._last_cmd_w = sp.yaw_rate
            self._advance_model(self._predicted, sp)
        return sp, path

    # -----------------------------------------------------------------------------------------
    # the past readings' disks (planner.memory_m)

    def _memory_disks(
        self, x: float, y: float, theta: float, v: float, safe_radius: float, unexplained: float | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The disks a backup may use: the current reading's first, then the newest past one, then
        one per _MEMORY_SPACING of path (its largest) over the last memory_m metres. Each past
        disk is shrunk by memory_drift per metre travelled since it and by every displacement
        the reported pose made that its reported speed and heading do not explain (an odometry
        jump). With a vehicle model, ``unexplained`` is how far the pose is from where the model
        put it (its own prediction replaces the speeds' and headings'). Records the current one
        for the next periods."""
        pl = self.params.planner
        if self._last_pose is not None:
            px, py, pth, pv = self._last_pose
            dxy = (x - px, y - py)
            self._odometer += math.hypot(*dxy)
            if unexplained is not None:
                self._unexplained += unexplained
            else:
                # the displacement the speeds and headings predict over the periods since (the
                # exact motion differs from it by under 1e-4 m per period)
                mid = pth + 0.5 * kernels.wrap(theta - pth)
                run = 0.5 * (pv + v) * self.h * self._periods
                self._unexplained += math.hypot(dxy[0] - run * math.cos(mid), dxy[1] - run * math.sin(mid))
        self._last_pose = (x, y, theta, v)
        self._periods = 1
        keep = max(int(round(pl.memory_m / _MEMORY_SPACING)), 1)
        # the odometer sums the reported displacements, which the drift itself can shorten by
        # up to memory_drift per metre (and each period's chord is shorter than its arc by
        # under 0.1%): the true distance is at most odometer / (1 - memory_drift - 0.001)
        drift_per_m = pl.memory_drift / (1.0 - pl.memory_drift - 1e-3)
        dx, dy, dr = [x], [y], [safe_radius]
        for mx, my, mr, odo, jumps in ([self._recent] if self._recent else []) + self._memory[::-1]:
            r = mr - drift_per_m * (self._odometer - odo) - (self._unexplained - jumps)
            if r > 0.0:
                dx.append(mx)
                dy.append(my)
                dr.append(r)
        if safe_radius > 0.0:
            disk = (x, y, safe_radius, self._odometer, self._unexplained)
            self._recent = disk  # the newest disk, kept whatever the spacing
            if self._memory and self._odometer - self._memory[-1][3] < _MEMORY_SPACING:
                if safe_radius > self._memory[-1][2]:  # the same stretch: keep its largest disk
                    self._memory[-1] = disk
            else:
                self._memory.append(disk)
        del self._memory[:-keep]
        return np.array(dx), np.array(dy), np.array(dr)

    @staticmethod
    def _escape(x: float, y: float, dx: np.ndarray, dy: np.ndarray, dr: np.ndarray) -> tuple[float, float] | None:
        """Heading toward the centre of the past disk that holds the vehicle with the most room
        ahead on that heading (its radius + the distance to its centre), and that room; None
        when no past disk holds the vehicle away from its centre."""
        best = None
        for cx, cy, r in zip(dx[1:], dy[1:], dr[1:]):
            dist = math.hypot(cx - x, cy - y)
            if dist < r and dist > 1e-3 and (best is None or r + dist > best[1]):
                best = (math.atan2(cy - y, cx - x), r + dist)
        return best

    # -----------------------------------------------------------------------------------------
    # eq. (4)

    def costs(self, xy: np.ndarray, first_dv: np.ndarray, hyp: HypothesisArrays) -> np.ndarray:
        """Eq. (4) for candidate paths xy (C, S+1, 2) with first-step speed changes (C,), every one."""
        cost = np.full(xy.shape[0], np.inf)
        every = np.ones(xy.shape[0], dtype=np.bool_)
        self.evaluator(xy, first_dv, hyp).cheapest(cost, every, every, exhaustive=True)
        return cost
