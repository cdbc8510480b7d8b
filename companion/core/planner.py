"""Receding-horizon planner (paper sections III-B to III-D).

Each control period it builds the candidate trajectories (eq. 7, 8, and rotate-in-place
candidates at rest), rolls them out exactly (eq. 1), keeps those that satisfy the three
constraints (safe disk, convergence half-disk, maximum distance), scores them with eq. (4) over
the particles' boundary hypotheses and commands the first control period of the best. When none
is feasible it keeps executing the previous probational trajectory, shifted by one period; that
trajectory stays inside the previous safe disk and ends at rest, so it is safe (Prop. 4.1).

By default (planner.short_commit, planner.memory_m; README "The short commitment and the past
readings' disks") a candidate is certified by its backup, its first control period followed by
braking, which must stay inside the union of the current reading's disk and those of the
readings of the last metres of path (or, planner.memory_inward, inside one of them without the
margin and ending no farther from its centre); the fallback flies the stored backup. When a
side flip reverses the travel direction at speed (planner.reverse_in_motion), the candidates are
judged as holding their speed, so the vehicle turns around without stopping; backups unchanged.

Time grid: candidates are control sequences over S = j_max * n sub-steps of h = control_period
seconds (n = dt_plan / control_period), so the first sub-step is exactly what is executed and
the fallback shift is one sub-step. Costs are evaluated at the planning-step ends j = 1..j_max.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from companion.core import kernels
from companion.core.config import Params
from companion.core.types import Estimate, PlanDiagnostics, Setpoint

_REST_SPEED = 1e-3  # m/s: below this the vehicle is "at rest" and rotate-in-place candidates are added
_REST_OFFSETS = np.radians([-60.0, -30.0, 0.0, 30.0, 60.0])
_ESCAPE_OFFSETS = np.radians([-30.0, 0.0, 30.0])  # at rest, around the heading to the roomiest past disk
_MEMORY_SPACING = 0.1  # m of path between the past disks kept (planner.memory_m)


def _tile(a: np.ndarray, n: int) -> np.ndarray:
    """``a`` repeated ``n`` times along its first axis (np.tile of its rows, without its overhead)."""
    return np.concatenate([a] * n)


@dataclass
class CandidateSet:
    """Control sequences of all candidates. acc, yaw: (C, S); first_dv, lam: (C,)."""

    acc: np.ndarray
    yaw: np.ndarray
    first_dv: np.ndarray
    lam: np.ndarray
    unfiltered: np.ndarray | None = None  # (C,) True for eq. (8)'s unfiltered turns (planner.yaw_smoothing_fallback)
    # the distinct yaw-rate profiles (P, S) and each candidate's row in them (C,): yaw = profiles[row]
    profiles: np.ndarray | None = None
    row: np.ndarray | None = None


class Planner:
    def __init__(self, params: Params, kern=kernels):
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
        self._last_yaw = 0.0  # the yaw rate commanded last period (the yaw filter starts from it)
        self._last_speed = 0.0  # the speed commanded last period (planner.rest_speed)
        self._last_lam = math.nan  # the turn planner.steer_at_hold chose last (a guess for this period's)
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

    def reset(self) -> None:
        self._prev_v = self._prev_yaw = self._prev_xy = None
        self._prev_k = 0
        self._last_yaw = 0.0
        self._last_speed = 0.0
        self._last_lam = math.nan
        self._memory.clear()
        self._recent = None
        self._last_pose = None
        self._periods = 1

    def yaw_profiles(self) -> tuple[np.ndarray, np.ndarray]:
        """Yaw-rate sequences of eq. (8)'s turns (L, S) and their Lambda (L,), the same every period."""
        return self._yaw_moving, self._lams

    # -----------------------------------------------------------------------------------------
    # candidates

    def first_step_changes(self, v: float) -> np.ndarray:
        """Speed changes over the first planning step: eq. (7) plus the configured extras."""
        pl, veh = self.params.planner, self.params.vehicle
        up = min(pl.u_sp * pl.dt_plan, veh.v_max - v)
        down = -min(pl.u_sp * pl.dt_plan, v)
        dvs = [up, down] + [min(max(dv, -v), veh.v_max - v) for dv in pl.extra_first_dv]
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
    ) -> CandidateSet:
        """Every candidate of this period; ``escape`` = (heading, room in m) adds, at rest, the
        rotate-then-perturb moves toward the past disk with the most room (planner.memory_m)."""
        pl, veh = self.params.planner, self.params.vehicle
        n, S = self.n_sub, self.S
        dvs = self.first_step_changes(v)
        # every (first-step change, profile) pair, first-step change major: acc (D, S) x yaw (L, S)
        acc = np.full((dvs.size, S), -pl.u_sp)
        acc[:, :n] = (dvs / pl.dt_plan)[:, None]
        raw, lams = self.yaw_profiles()  # read only: eq. (8)'s profiles are shared between periods
        yaw_moving = raw.copy()
        unfiltered = None
        if pl.yaw_smoothing_s > 0.0:
            # the first control period turns toward the profile's rate by h / tau of the way,
            # tau scaled by v / v_max: what a lag costs is the distance flown meanwhile, so at
            # low speed (a corner, near a wall) the turn is hardly delayed
            tau = pl.yaw_smoothing_s * v / veh.v_max
            if pl.yaw_smoothing_room_m > 0.0:
                # near a wall (a small safe disk) the filter opens: a turn that waits costs room
                tau *= min(max(safe_radius, 0.0) / pl.yaw_smoothing_room_m, 1.0)
            k = min(self.h / tau, 1.0) if tau > 0.0 else 1.0
            if pl.yaw_smoothing_profile:
                # the same filter along the whole profile (planner.yaw_smoothing_profile)
                self.kern.filter_profiles(raw, self._last_yaw, k, yaw_moving)
            else:
                yaw_moving[:, 0] = self._last_yaw + (yaw_moving[:, 0] - self._last_yaw) * k
            if pl.yaw_smoothing_fallback and k < 1.0:
                # eq. (8)'s unfiltered turns besides (planner.yaw_smoothing_fallback)
                yaw_moving = np.concatenate([yaw_moving, raw])
                unfiltered = np.repeat([False, True], lams.size)
                lams = np.concatenate([lams, lams])
        moving = CandidateSet(
            np.repeat(acc, lams.size, axis=0),
            _tile(yaw_moving, dvs.size),
            np.repeat(dvs, lams.size),
            _tile(lams, dvs.size),
        )
        moving.profiles, moving.row = yaw_moving, _tile(np.arange(lams.size), dvs.size)
        if unfiltered is not None:
            moving.unfiltered = _tile(unfiltered, dvs.size)
        if v >= _REST_SPEED:
            return moving
        acc_list, yaw_list, dv_list, lam_list = [], [], [], []
        # Assumption 3.1: rotate in place, then equal and opposite accelerations (a forward perturbation)
        bases = [(tangent_heading, _REST_OFFSETS, safe_radius), (away_heading, _REST_OFFSETS, safe_radius)]
        if escape is not None:
            bases.append((escape[0], _ESCAPE_OFFSETS, escape[1]))
        for base, offsets, room in bases:
            for off in offsets:
                dpsi = kernels.wrap(base + off - theta)
                n_rot = int(math.ceil(abs(dpsi) / (veh.yaw_rate_max * self.h) - 1e-9))
                # the paper's perturbation (u_sp), half of it, and one sized to fit the safe disk
                # (it travels u dt^2, so near a wall it can still move; see README "Departures")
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
                    dv_list.append(0.0)
                    lam_list.append(np.nan)
        none = np.zeros(len(acc_list), dtype=np.bool_)
        unfiltered = None if moving.unfiltered is None else np.concatenate([moving.unfiltered, none])
        profiles = row = None
        if moving.row is not None:
            profiles = np.concatenate([moving.profiles, yaw_list])
            row = np.concatenate([moving.row, moving.profiles.shape[0] + np.arange(len(yaw_list))])
        return CandidateSet(
            np.concatenate([moving.acc, acc_list]),
            np.concatenate([moving.yaw, yaw_list]),
            np.concatenate([moving.first_dv, dv_list]),
            np.concatenate([moving.lam, lam_list]),
            unfiltered,
            profiles,
            row,
        )

    def _rollout_yaw(self, x, y, theta, v, acc, cand: CandidateSet, xy, seg_len, vv, th) -> None:
        """Roll out the candidates with the controls ``acc`` and their yaw rates, each profile's
        series computed once (eq. 8's turns are shared by every first-step change)."""
        self.kern.rollout_rows(
            x, y, theta, v, acc, cand.profiles, cand.row, self.h, self.params.vehicle.v_max, xy, seg_len, vv, th
        )

    # -----------------------------------------------------------------------------------------

    def plan(
        self, x: float, y: float, theta: float, v: float, d_meas: float, est: Estimate, hyp: HypothesisArrays
    ) -> tuple[Setpoint, PlanDiagnostics]:
        """Choose the next setpoint. ``hyp`` gives the polylines and the nearest-point views."""
        params = self.params
        pl, veh = params.planner, params.vehicle
        g = params.gamma_trans
        v = min(max(v, 0.0), veh.v_max)
        safe_radius = d_meas - params.estimator.delta_d_meas - veh.d0
        line = theta + est.alpha_mean
        ux, uy = math.cos(line), math.sin(line)
        tx, ty = g * uy, -g * ux  # travel direction along the boundary
        tangent_heading = math.atan2(ty, tx)
        away_heading = math.atan2(-uy, -ux)
        memory = pl.short_commit and pl.memory_m > 0.0
        escape = None
        if v < pl.rest_speed and self._last_speed == 0.0:
            # asked to stop and about stopped: at rest (planner.rest_speed), also for the past
            # disks, which then count any movement of the pose as unexplained
            v = 0.0
        if memory:
            dx, dy, dr = self._memory_disks(x, y, theta, v, safe_radius)
            escape = self._escape(x, y, dx, dy, dr)
        cand = self.candidates(v, tangent_heading, away_heading, theta, safe_radius, escape)
        C = cand.acc.shape[0]
        xy = np.empty((C, self.S + 1, 2))
        seg_len = np.empty((C, self.S))
        vv = np.empty((C, self.S + 1))
        th = np.empty((C, self.S + 1))
        self._rollout_yaw(x, y, theta, v, cand.acc, cand, xy, seg_len, vv, th)
        safe = np.empty(C, dtype=np.bool_)
        conv = np.empty(C, dtype=np.bool_)
        maxd = np.empty(C, dtype=np.bool_)
        if pl.short_commit:
            # the backup: the candidate's first control period, then braking at u_sp at once;
            # it alone must stay in certified free space, the candidate itself is judged by
            # convergence, d_max and eq. (4). With the past disks it is checked as flown (the
            # first period's yaw rate held while braking) against the union of the current
            # disk and the past ones (_memory_disks). Without, it is checked straight: a
            # straight path from the vehicle passes the disk check iff its length fits, and any
            # turn at the same speeds stays within that length of the start, so the backup
            # flown (which keeps turning) is inside the safe disk too.
            acc_b = np.full_like(cand.acc, -pl.u_sp)
            acc_b[:, 0] = cand.acc[:, 0]
            yaw_b = np.repeat(cand.yaw[:, :1], self.S, axis=1) if memory else np.zeros_like(cand.yaw)
            if memory and pl.memory_inward and v < _REST_SPEED:
                # at rest a turn in place moves nothing, so a backup that only turns would
                # certify a plan that cannot go on: the backup follows the candidate through
                # its turn in place and its first moving period, then brakes
                self._through_turn_in_place(cand, acc_b, yaw_b)
            xy_b, len_b, vv_b, th_b = np.empty_like(xy), np.empty_like(seg_len), np.empty_like(vv), np.empty_like(th)
            self.kern.rollout(x, y, theta, v, acc_b, yaw_b, self.h, veh.v_max, xy_b, len_b, vv_b, th_b)
            unused = np.empty(C, dtype=np.bool_)
            if memory:
                self.kern.check_safe_union(xy_b, len_b, dx, dy, dr - pl.memory_margin_m, safe)
                if pl.memory_inward:
                    self.kern.check_safe_inward(xy_b, len_b, dx, dy, dr, safe)
            else:
                self.kern.check_constraints(
                    xy_b,
                    len_b,
                    x,
                    y,
                    safe_radius,
                    tx,
                    ty,
                    pl.d_dec,
                    est.nearest_mean_x,
                    est.nearest_mean_y,
                    math.inf,
                    safe,
                    unused,
                    unused,
                )
            self.kern.check_constraints(
                xy,
                seg_len,
                x,
                y,
                math.inf,
                tx,
                ty,
                pl.d_dec,
                est.nearest_mean_x,
                est.nearest_mean_y,
                pl.d_max,
                unused,
                conv,
                maxd,
            )
        else:
            self.kern.check_constraints(
                xy,
                seg_len,
                x,
                y,
                safe_radius,
                tx,
                ty,
                pl.d_dec,
                est.nearest_mean_x,
                est.nearest_mean_y,
                pl.d_max,
                safe,
                conv,
                maxd,
            )
        feasible = safe & conv & maxd
        if pl.short_commit and pl.reverse_in_motion and v >= _REST_SPEED and safe.any() and not (conv & maxd).any():
            # the travel direction reversed (a side flip between two walls about equally near):
            # no candidate that brakes after its first planning step can come back past the
            # vehicle, so judge the same candidates as holding their speed after it; the
            # backups, which alone certify safety, are unchanged
            acc_h = cand.acc.copy()
            acc_h[:, self.n_sub :] = 0.0
            xy_h, len_h, vv_h, th_h = np.empty_like(xy), np.empty_like(seg_len), np.empty_like(vv), np.empty_like(th)
            self._rollout_yaw(x, y, theta, v, acc_h, cand, xy_h, len_h, vv_h, th_h)
            self.kern.check_constraints(
                xy_h,
                len_h,
                x,
                y,
                math.inf,
                tx,
                ty,
                pl.d_dec,
                est.nearest_mean_x,
                est.nearest_mean_y,
                pl.d_max,
                unused,
                conv,
                maxd,
            )
            if (safe & conv & maxd).any():
                xy, seg_len = xy_h, len_h
                feasible = safe & conv & maxd
                self.reversals += 1
        if cand.unfiltered is not None and (feasible & ~cand.unfiltered).any():
            # the unfiltered turns only when no filtered candidate is feasible
            feasible &= ~cand.unfiltered
        cost = np.full(C, np.inf)
        recovery = False
        pool = feasible
        if not feasible.any() and pl.recovery and v < _REST_SPEED:
            # at rest with no convergent move: allow a safe move that ignores convergence (recovery)
            pool = safe & maxd & (np.abs(xy[:, -1] - [x, y]).sum(axis=1) > 1e-6)
            recovery = bool(pool.any())
        if pool.any():
            if (
                pl.steer_at_hold
                and v >= _REST_SPEED
                and (hold := pool & (np.abs(cand.first_dv) < 1e-9) & ~np.isnan(cand.lam)).any()
            ):
                # the turn is the one eq. (4) prefers among the feasible candidates that hold the
                # speed, the first-step change then the best feasible one with that turn: which
                # changes of speed the noisy reading's disk allows no longer swings the turn. Only
                # those candidates are scored (each candidate's cost is its own, whatever else is
                # scored with it); the feasible ones with other turns keep an infinite cost.
                # The other changes of the last period's turn are scored with them (usually the
                # turn is kept, and one call of the cost kernel costs less than two)
                guess = pool & ~hold & (cand.lam == self._last_lam)
                self._score(cost, hold | guess, cand, xy, hyp)
                lam = cand.lam[hold][np.argmin(cost[hold])]
                cost[(hold | guess) & (cand.lam != lam)] = np.inf
                rest = pool & ~hold & ~guess & (cand.lam == lam)
                if rest.any():
                    self._score(cost, rest, cand, xy, hyp)
                self._last_lam = lam
            else:
                self._score(cost, pool, cand, xy, hyp)
        chosen = int(np.argmin(cost)) if np.isfinite(cost).any() else -1
        fallback = chosen < 0
        if not fallback:
            # the trajectory executed from now on if nothing else is feasible: the backup
            if memory:
                self._prev_v, self._prev_yaw, self._prev_xy = (
                    vv_b[chosen].copy(),
                    yaw_b[chosen].copy(),
                    xy_b[chosen].copy(),
                )
            elif pl.short_commit:
                yaw_b = np.full((1, self.S), cand.yaw[chosen, 0])
                xy_b, len_b, vv_b, th_b = (
                    np.empty((1, self.S + 1, 2)),
                    np.empty((1, self.S)),
                    np.empty((1, self.S + 1)),
                    np.empty((1, self.S + 1)),
                )
                self.kern.rollout(
                    x, y, theta, v, acc_b[chosen : chosen + 1], yaw_b, self.h, veh.v_max, xy_b, len_b, vv_b, th_b
                )
                self._prev_v, self._prev_yaw, self._prev_xy = vv_b[0].copy(), yaw_b[0].copy(), xy_b[0].copy()
            else:
                self._prev_v = vv[chosen].copy()
                self._prev_yaw = cand.yaw[chosen].copy()
                self._prev_xy = xy[chosen].copy()
            self._prev_k = 1  # next period starts at sample 1 of this trajectory
            if recovery:
                self.recoveries += 1
            setpoint = Setpoint(float(self._prev_v[1]), float(cand.yaw[chosen, 0]))
            chosen_path = self._prev_xy
        else:
            self.fallbacks += 1
            setpoint, chosen_path = self._fallback_step()
        self._last_yaw = setpoint.yaw_rate
        self._last_speed = setpoint.v
        diag = PlanDiagnostics(
            safe_radius=safe_radius,
            line_angle=line,
            candidate_first_dv=cand.first_dv,
            candidate_lambda=cand.lam,
            candidate_cost=cost,
            candidate_feasible=feasible,
            candidate_paths=xy,
            chosen=chosen,
            chosen_path=chosen_path,
            fallback=fallback,
            recovery=recovery,
        )
        return setpoint, diag

    def _score(
        self, cost: np.ndarray, mask: np.ndarray, cand: CandidateSet, xy: np.ndarray, hyp: HypothesisArrays
    ) -> None:
        """cost[mask] = eq. (4) of those candidates."""
        cost[mask] = self.costs(xy[mask], cand.first_dv[mask], hyp)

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

    def _memory_disks(
        self, x: float, y: float, theta: float, v: float, safe_radius: float
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The disks a backup may use: the current reading's first, then the newest past one, then
        one per _MEMORY_SPACING of path (its largest) over the last memory_m metres. Each past
        disk is shrunk by memory_drift per metre travelled since it and by every displacement
        the reported pose made that its reported speed and heading do not explain (an odometry
        jump). Records the current one for the next periods."""
        pl = self.params.planner
        if self._last_pose is not None:
            px, py, pth, pv = self._last_pose
            dxy = (x - px, y - py)
            self._odometer += math.hypot(*dxy)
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

    def _fallback_step(self) -> tuple[Setpoint, np.ndarray]:
        if self._prev_v is None or self._prev_k >= self.S:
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
        return sp, path

    # -----------------------------------------------------------------------------------------

    def costs(self, xy: np.ndarray, first_dv: np.ndarray, hyp: HypothesisArrays) -> np.ndarray:
        """Eq. (4) for candidate paths xy (C, S+1, 2) with first-step speed changes (C,)."""
        pl = self.params.planner
        pts = xy[:, self.n_sub :: self.n_sub][:, : pl.j_max]  # (C, j_max, 2): the ends of the planning steps
        # distinct positions (a trajectory at rest repeats its last one); as complex numbers the
        # sort is the same lexicographic (x, y) order as np.unique(axis=0), several times faster
        flat = np.ascontiguousarray(pts).reshape(-1, 2).view(np.complex128).reshape(-1)
        uniq_c, inverse = np.unique(flat, return_inverse=True)
        uniq = uniq_c.view(np.float64).reshape(-1, 2)
        inverse = inverse.reshape(-1)
        n = hyp.px.shape[0]
        k = uniq.shape[0]
        rep, weight = hyp.representatives, hyp.counts
        if rep.size == n:
            px, py, seg, frac = hyp.px, hyp.py, hyp.seg, hyp.frac
        else:
            px, py, seg, frac = hyp.px[rep], hyp.py[rep], hyp.seg[rep], hyp.frac[rep]
        c = np.empty((k, rep.size), dtype=np.float32)
        progress = np.empty(k)
        ox, oy = xy[0, 0]  # every candidate starts at the vehicle: the queries' local origin
        t0 = time.perf_counter()
        self.kern.boundary_queries(
            px,
            py,
            seg,
            frac,
            weight,
            self.params.estimator.d_step,
            np.ascontiguousarray(uniq[:, 0]),
            np.ascontiguousarray(uniq[:, 1]),
            float(ox),
            float(oy),
            c,
            progress,
        )
        self.query_seconds += time.perf_counter() - t0
        self.queries += k * rep.size
        if pl.distance_quantile is not None:
            mode, kq = kernels.DIST_QUANTILE, min(int(pl.distance_quantile * (n - 1)), n - 1)
        else:
            mode, kq = (kernels.DIST_MIN_MEAN if pl.distance_cost == "paper" else kernels.DIST_ABS_MEAN), -1
        dist = np.empty(k)
        self.kern.query_statistics(c, weight, mode, kq, pl.d_des, dist)
        if mode == kernels.DIST_QUANTILE:
            dist_term = (
                -pl.gamma1 * np.minimum(dist, pl.d_des)
                if pl.distance_cost == "paper"
                else pl.gamma1 * np.abs(dist - pl.d_des)
            )
        else:
            dist_term = (-pl.gamma1 if mode == kernels.DIST_MIN_MEAN else pl.gamma1) * dist
        per_point = (-progress + dist_term)[inverse].reshape(pts.shape[0], pts.shape[1])
        return per_point.sum(axis=1) - pl.gamma2 * first_dv / pl.dt_plan


@dataclass
class HypothesisArrays:
    """What the cost needs of the estimator: polylines (N, M), nearest segment/fraction (N,),
    and the distinct hypotheses: representative indices (U,) and their multiplicities (U,)."""

    px: np.ndarray
    py: np.ndarray
    seg: np.ndarray
    frac: np.ndarray
    representatives: np.ndarray
    counts: np.ndarray
