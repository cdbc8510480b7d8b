"""The short commitment (planner.short_commit) and the past readings' disks (planner.memory_m)
against Prop. 4.1.

A candidate is certified by its backup only: one control period of its controls, then braking at
u_sp. These tests attack that argument: a straight wall, the vehicle started toward it at every
heading, every reading over-estimating the distance by exactly delta_d_meas (the range error at
its bound, so the wall sits on the edge of the disk d_meas - delta_d_meas that the reading
proves free), readings dropped (the fallback executes the previous backup), and a burst of
dropped readings at the highest speed reached (the fallback taken at full speed). The true
distance, checked at 20 points per period, must never fall below d0.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.core.config import FIG5_KAPPA_SD, Params, with_overrides
from companion.core.controller import BoundaryFollower
from companion.core.kinematics import advance_py
from companion.core.types import Measurement, Pose

FAST = {"estimator.n_particles": 200}
# Params.unfiltered(): eq. (8)'s turns chosen jointly with the first-step change, Fig. 5's kappa_sd (the defaults
# filter the turns along whole profiles, open the filter near walls, keep the unfiltered turns for when none of
# the filtered is feasible, choose the turn at the held speed and draw straighter hypotheses)
UNFILTERED = {
    **FAST,
    "planner.yaw_smoothing_s": 0.0,
    "planner.yaw_smoothing_profile": False,
    "planner.yaw_smoothing_fallback": False,
    "planner.steer_at_hold": False,
    "planner.yaw_smoothing_room_m": 0.0,
    "estimator.kappa_sd": FIG5_KAPPA_SD,
}


def _fly(
    params: Params,
    heading_deg: float,
    *,
    drop_every: int = 0,
    burst_at_speed: float = math.inf,
    steps: int = 250,
    seed: int = 0,
    odometry_drift: float = 0.0,
):
    """Fly toward the wall y = 0 from (0, 2.5) at the given heading (0 = along +x, the wall
    on the right, so counter-clockwise travel is along -x); the reading is the true distance + delta_d_meas. With
    ``odometry_drift`` the pose handed to the controller is off by that much per metre flown,
    away from the wall (so the past disks look nearer the wall than they are). Returns (min true
    distance, max speed, speed at which the fallback ran during the burst, fallbacks)."""
    veh, pl = params.vehicle, params.planner
    delta = params.estimator.delta_d_meas
    ctrl = BoundaryFollower(params, seed=seed, timing=False)
    x, y, th, v = 0.0, 2.5, math.radians(heading_deg), 0.0
    dt = pl.control_period
    min_d, max_v, burst_v, burst_left, after = y, 0.0, None, 0, 0
    odometer = 0.0
    for k in range(steps):
        if burst_v is not None and burst_left == 0:
            after += 1
            if after > 30:  # the burst's backup has long come to rest
                break
        side = 1 if math.sin(-math.pi / 2 - th) < 0 else -1  # nearest point (x, 0): right (+1) or left (-1)
        dropped = (drop_every and k % drop_every == drop_every - 1) or burst_left > 0
        if burst_left == 0 and burst_v is None and v >= burst_at_speed:
            burst_left, burst_v, dropped = 8, v, True
        if burst_left:
            burst_left -= 1
        meas = Measurement(k * dt, y + delta, side, valid=not dropped)
        res = ctrl.step(meas, Pose(k * dt, x, y + odometry_drift * odometer, th, v))
        a = min(max((res.setpoint.v - v) / dt, -veh.accel_max), veh.accel_max)
        w = min(max(res.setpoint.yaw_rate, -veh.yaw_rate_max), veh.yaw_rate_max)
        for j in range(1, 21):
            _, yj, _, _ = advance_py(x, y, th, v, a, w, dt * j / 20, veh.v_max)
            min_d = min(min_d, yj)
        x1, y1, th, v1 = advance_py(x, y, th, v, a, w, dt, veh.v_max)
        odometer += 0.5 * (v + v1) * dt
        x, y, v = x1, y1, v1
        max_v = max(max_v, v)
    return min_d, max_v, burst_v, ctrl.fallbacks


NO_MEMORY = {**UNFILTERED, "planner.memory_m": 0.0}


def test_unfiltered_overrides_are_the_preset():
    assert with_overrides(Params(), UNFILTERED) == with_overrides(Params.unfiltered(), FAST)


@pytest.mark.parametrize(
    "overrides",
    [UNFILTERED, NO_MEMORY, FAST],
    ids=["unfiltered", "current-disk-only", "defaults"],
)
@pytest.mark.parametrize("heading_deg", [0.0, -60.0, -90.0, 180.0 + 45.0])
def test_wall_at_the_edge_of_the_safe_disk_with_dropped_readings(heading_deg, overrides):
    params = with_overrides(Params(), overrides)
    min_d, max_v, _, fallbacks = _fly(params, heading_deg, drop_every=7, steps=160)
    assert min_d >= params.vehicle.d0, f"true distance {min_d:.3f} m below d0"
    assert fallbacks > 0  # the dropped readings were answered by the previous backup


@pytest.mark.parametrize("overrides", [UNFILTERED, FAST], ids=["unfiltered", "defaults"])
@pytest.mark.parametrize("heading_deg", [0.0, -45.0])
def test_fallback_taken_at_full_speed(heading_deg, overrides):
    """Eight readings dropped in a row the first time the speed exceeds 0.6 m/s (faster than the
    0.45 m/s the paper's one-second commitment allows at this distance): the backup brakes to
    rest inside the last safe disk."""
    params = with_overrides(Params(), overrides)
    min_d, max_v, burst_v, _ = _fly(params, heading_deg, burst_at_speed=0.6, steps=300)
    assert burst_v is not None and burst_v >= 0.6, f"never reached 0.6 m/s (max {max_v:.3f})"
    assert min_d >= params.vehicle.d0, f"true distance {min_d:.3f} m below d0"


def test_backup_fits_the_safe_disk_at_its_bound():
    """R = 0.7 m: below the speed where h v + v^2 / (2 u_sp) = R a candidate that keeps its
    speed is certified and its backup stays in the disk; above it by more than one period's
    braking (u_sp h) none is, and the planner falls back."""
    params = with_overrides(
        Params(), NO_MEMORY
    )  # the straight-path certification (with past disks the flown, turning path is checked)
    pl, veh = params.planner, params.vehicle
    delta = params.estimator.delta_d_meas
    h, u = pl.control_period, pl.u_sp
    d_meas = 1.4
    radius = d_meas - delta - veh.d0
    v_bound = (-h + math.sqrt(h * h + 2.0 * radius / u)) * u
    assert 0.70 < v_bound < 0.72  # the 0.71 m/s
    for v, feasible in ((v_bound - 0.01, True), (v_bound + u * h + 0.02, False)):
        ctrl = BoundaryFollower(params, seed=1, timing=False)
        for k in range(6):  # settle the filter on the wall y = 0, on the left, flying along -x (counter-clockwise)
            res = ctrl.step(Measurement(k * h, d_meas, -1), Pose(k * h, -v * h * k, 1.0, math.pi, v))
        plan = res.plan
        if feasible:
            assert not plan.fallback and plan.chosen >= 0
            x0, y0 = -v * h * 5, 1.0
            path = plan.chosen_path
            assert np.hypot(path[:, 0] - x0, path[:, 1] - y0).max() <= radius + 1e-9
            # a candidate that keeps (or raises) its speed is certified; which one eq. (4) picks
            # is the cost's business
            assert (plan.candidate_feasible & (plan.candidate_first_dv >= -1e-12)).any()
        else:
            assert plan.fallback and not plan.candidate_feasible.any()


@pytest.mark.parametrize(
    "overrides", [UNFILTERED, NO_MEMORY, FAST], ids=["unfiltered", "current-disk-only", "defaults"]
)
@pytest.mark.parametrize("heading_deg", [-90.0, -60.0])
def test_fallback_at_full_speed_straight_at_the_wall(heading_deg, overrides):
    """The tightest case: 0.7 m/s (above the paper's 0.45 m/s cap) heading at the wall, the wall
    on the edge of the proven disk (reading = truth + delta_d_meas) and only 0.65 m of safe radius,
    so only a candidate that slows in its first period is certified; then every reading is
    dropped and the backup is flown to rest. The true distance must stay >= d0 (it ends near it).
    (With the past disks the backup is checked as flown, turning, so a sharp turn away may be
    certified at full speed instead.)"""
    params = with_overrides(Params(), overrides)
    veh, pl = params.vehicle, params.planner
    delta, dt = params.estimator.delta_d_meas, pl.control_period
    # From one reading the estimator draws the wall's bearing at random, and the convergence
    # constraint follows that draw: the seed is one whose draw admits a convergent candidate,
    # so that the case tests the certified backup (every seed has certified ones), not the stop
    # without a plan. The defaults' straighter hypotheses (kappa_sd) draw differently.
    ctrl = BoundaryFollower(params, seed=3 if overrides is FAST else 2, timing=False)
    x, y, th, v = 0.0, 0.95, math.radians(heading_deg), 0.7
    side = 1 if math.sin(-math.pi / 2 - th) < 0 else -1
    min_d = y
    for k in range(40):
        res = ctrl.step(Measurement(k * dt, y + delta, side, valid=(k == 0)), Pose(k * dt, x, y, th, v))
        if k == 0:
            assert not res.plan.fallback, "a certified candidate exists at 0.7 m/s with R = 0.65 m"
            if overrides is NO_MEMORY:
                assert res.setpoint.v < 0.7  # checked straight, it has to slow
        a = min(max((res.setpoint.v - v) / dt, -veh.accel_max), veh.accel_max)
        w = min(max(res.setpoint.yaw_rate, -veh.yaw_rate_max), veh.yaw_rate_max)
        for j in range(1, 21):
            min_d = min(min_d, advance_py(x, y, th, v, a, w, dt * j / 20, veh.v_max)[1])
        x, y, th, v = advance_py(x, y, th, v, a, w, dt, veh.v_max)
    assert v == 0.0  # the backup ended at rest
    assert min_d >= veh.d0, f"true distance {min_d:.3f} m below d0"
    assert min_d < veh.d0 + 0.35  # the attack did bring it close


@pytest.mark.parametrize("heading_deg", [0.0, -60.0, -90.0])
def test_past_disks_with_odometry_drift_at_its_bound(heading_deg):
    """planner.memory_m: the pose drifts by memory_drift per metre flown, in the direction that
    makes the past disks look nearer the wall than they are; readings at the range-error bound,
    every 7th dropped. The margin each past disk loses (memory_drift per metre since its reading)
    must cover the drift: the true distance stays >= d0."""
    params = with_overrides(Params(), UNFILTERED)
    min_d, _, _, _ = _fly(params, heading_deg, drop_every=7, steps=200, odometry_drift=params.planner.memory_drift)
    assert min_d >= params.vehicle.d0, f"true distance {min_d:.3f} m below d0"


def _approach_then_stop(params: Params):
    """Fly along +x at 0.5 m/s closing in on the wall y = 0 from 1.4 m to about 0.68 m, every
    reading over-reading by the noise bound 0.1 m, then stand still there reading 0.1 m short:
    the current reading proves no room at all (0.58 - 0.4 - 0.3 < 0). Returns the last result."""
    ctrl = BoundaryFollower(params, seed=4, timing=False)
    h, n = params.planner.control_period, 30
    step = 0.5 * h
    slope = math.atan2(0.65 - 1.4, n * step)
    res = None
    for k in range(n + 10):
        f = min(k, n - 1) / n
        x, y = step * min(k, n - 1), 1.4 + (0.65 - 1.4) * f  # it stops where its last reading was taken
        moving = k < n
        reading = y + 0.1 if moving else y - 0.1
        res = ctrl.step(Measurement(k * h, reading, 1), Pose(k * h, x, y, slope, 0.5 if moving else 0.0))
    return res


def test_past_disks_let_a_vehicle_move_where_the_current_reading_proves_nothing():
    """With only the current reading the planner can but fall back; with the past disks it finds
    certified moves, and the chosen backup keeps the true distance above d0."""
    alone = _approach_then_stop(with_overrides(Params(), NO_MEMORY))
    assert alone.plan.safe_radius < 0 and not alone.plan.candidate_feasible.any() and alone.plan.fallback
    res = _approach_then_stop(with_overrides(Params(), UNFILTERED))
    plan = res.plan
    assert plan.safe_radius < 0 and plan.candidate_feasible.any() and not plan.fallback
    assert plan.chosen_path[:, 1].min() >= Params().vehicle.d0


def test_union_of_disks_kernel_against_its_twin():
    from companion.core import kernels, reference

    rng = np.random.default_rng(5)
    xy = np.cumsum(rng.normal(0.0, 0.05, (40, 31, 2)), axis=1)
    seg = np.hypot(*np.diff(xy, axis=1).transpose(2, 0, 1))
    dx, dy, dr = rng.normal(0, 0.3, 6), rng.normal(0, 0.3, 6), rng.uniform(0.1, 0.8, 6)
    a, b = np.empty(40, np.bool_), np.empty(40, np.bool_)
    kernels.check_safe_union(xy, seg, kernels.Disks(dx, dy, dr), a)
    reference.check_safe_union(xy, seg, kernels.Disks(dx, dy, dr), b)
    np.testing.assert_array_equal(a, b)
    assert a.any() and not a.all()  # the draw tests both outcomes
    # a path inside no single disk but across two overlapping ones is inside their union
    path = np.array([[[0.0, 0.0], [0.5, 0.0], [1.0, 0.0]]])
    seg1 = np.array([[0.5, 0.5]])
    one = np.empty(1, np.bool_)
    kernels.check_safe_union(path, seg1, kernels.Disks(np.array([0.0]), np.array([0.0]), np.array([0.6])), one)
    assert not one[0]
    two = kernels.Disks(np.array([0.0, 1.0]), np.array([0.0, 0.0]), np.array([0.6, 0.6]))
    kernels.check_safe_union(path, seg1, two, one)
    assert one[0]


def test_inward_kernel_against_its_twin():
    """planner.memory_inward's check: inside one disk at every sub-step (no margin) and ending no
    farther from its centre than it starts; paths already certified stay certified."""
    from companion.core import kernels, reference

    rng = np.random.default_rng(6)
    xy = np.cumsum(rng.normal(0.0, 0.03, (60, 21, 2)), axis=1)
    xy[:10] = xy[:10, :1]  # turns in place: zero-length paths
    seg = np.hypot(*np.diff(xy, axis=1).transpose(2, 0, 1))
    dx, dy, dr = rng.normal(0, 0.3, 5), rng.normal(0, 0.3, 5), rng.uniform(0.2, 0.9, 5)
    start = rng.random(60) < 0.2
    a, b = start.copy(), start.copy()
    kernels.check_safe_inward(xy, seg, kernels.Disks(dx, dy, dr), a)
    reference.check_safe_inward(xy, seg, kernels.Disks(dx, dy, dr), b)
    np.testing.assert_array_equal(a, b)
    assert np.all(a[start]) and (a & ~start).any() and not a.all()  # the draw tests every outcome
    # at 0.55 m from the centre of a 0.6 m disk: moving 0.1 m inward passes, outward or past the edge does not
    one = np.zeros(1, np.bool_)
    for end, want in (((0.45, 0.0), True), ((0.59, 0.0), False), ((0.55, 0.0), True), ((0.5, 0.3), False)):
        path = np.array([[[0.55, 0.0], end]])
        one[0] = False
        disk = kernels.Disks(np.zeros(1), np.zeros(1), np.array([0.6]))
        kernels.check_safe_inward(path, np.hypot(*(path[0, 1] - path[0, 0]))[None, None], disk, one)
        assert one[0] == want, (end, want)


def test_an_odometry_jump_shrinks_every_past_disk_by_its_size():
    """A pose that jumps (a glitch, a position reset) moves every past disk by the jump as seen
    from the vehicle; the displacement its speed and heading do not explain is taken off each."""
    from companion.core.planner import Planner

    pl = Planner(with_overrides(Params(), FAST))
    for k in range(21):  # 0.5 m/s along +x, each pose where its speed says; every disk 0.5 m
        _, _, before = pl._memory_disks(0.05 * k, 1.2, 0.0, 0.5, 0.5)
    _, _, after = pl._memory_disks(0.05 * 21, 1.2 - 0.3, 0.0, 0.5, 0.5)  # jumped 0.3 m toward the wall
    assert before.size > 3 and np.all(before[1:] > 0.44)  # consistent poses: only the drift margin (<= 1 m back)
    assert after.size > 3 and np.all(after[1:] <= 0.5 - 0.3 + 1e-9)  # every past disk recorded at 0.5 m


def _stopped_at_a_past_disks_edge(params: Params):
    """Head almost straight at the wall y = 0 (80 deg below +x) at 0.5 m/s from 1.5 m, the
    readings over by the noise bound 0.1 m until 1.05 m and 0.35 m short from there (their disks
    prove nothing), and stop at 0.66 m: the vehicle is inside the disk of its last useful reading
    (0.43 m after the drift margin, 0.40 m away) but not 0.05 m (memory_margin_m) inside it, as
    in ``companion demo --seed 4`` at the notch. Returns the controller and the stop pose."""
    ctrl = BoundaryFollower(params, seed=2, timing=False)
    h = params.planner.control_period
    th = math.radians(-80.0)
    x, y, k = 0.0, 1.5, 0
    while y > 0.66 + 1e-9:
        reading = y + 0.1 if y >= 1.05 else y - 0.35
        ctrl.step(Measurement(k * h, reading, 1), Pose(k * h, x, y, th, 0.5))
        run = min(0.5 * h, (y - 0.66) / -math.sin(th))
        x, y, k = x + run * math.cos(th), y + run * math.sin(th), k + 1
    return ctrl, (x, y, th), k


def _from_the_stop(params: Params, speed_error: float = 0.0):
    """From the stop of :func:`_stopped_at_a_past_disks_edge`, 100 periods with every reading
    0.1 m short; the pose's speed reads ``speed_error`` above the truth from the second period on.
    Returns the min true distance (20 points per period), the farthest it got from the stop and
    the fallbacks in those periods."""
    veh, h = params.vehicle, params.planner.control_period
    ctrl, (x, y, th), k0 = _stopped_at_a_past_disks_edge(params)
    v, stop, min_d, moved, fallbacks = 0.0, (x, y), y, 0.0, ctrl.fallbacks
    for k in range(k0, k0 + 100):
        side = 1 if math.sin(-math.pi / 2 - th) < 0 else -1
        res = ctrl.step(Measurement(k * h, y - 0.1, side), Pose(k * h, x, y, th, v + (speed_error if k > k0 else 0.0)))
        a = min(max((res.setpoint.v - v) / h, -veh.accel_max), veh.accel_max)
        w = min(max(res.setpoint.yaw_rate, -veh.yaw_rate_max), veh.yaw_rate_max)
        for j in range(1, 21):
            min_d = min(min_d, advance_py(x, y, th, v, a, w, h * j / 20, veh.v_max)[1])
        x, y, th, v = advance_py(x, y, th, v, a, w, h, veh.v_max)
        moved = max(moved, math.hypot(x - stop[0], y - stop[1]))
    return min_d, moved, ctrl.fallbacks - fallbacks


@pytest.mark.parametrize("inward", [True, False], ids=["inward", "margin-only"])
def test_stopped_at_the_edge_of_a_past_disk_it_turns_and_moves_back_inside(inward):
    """planner.memory_inward: at rest where no disk holds the vehicle with the margin to spare,
    every reading 0.1 m short (the current disk proves nothing), a backup that stays in one
    disk and ends no farther from its centre is certified, so the vehicle turns in place and
    moves on through the space it came from (creeping: every reading stays short); the true
    distance stays >= d0 (checked at 20 points per period). Without it the vehicle hardly moves."""
    params = with_overrides(Params(), {**FAST, "planner.memory_inward": inward})
    veh = params.vehicle
    min_d, moved, _ = _from_the_stop(params)
    assert min_d >= veh.d0, f"true distance {min_d:.3f} m below d0"
    if inward:
        assert moved >= 0.2, f"moved only {moved:.3f} m in 10 s"
    else:
        assert moved < 0.05  # a few millimetres on the rare certified move


@pytest.mark.parametrize("rest_speed", [0.05, 0.0], ids=["rest-speed", "exact-rest"])
def test_a_speed_estimate_that_never_reads_zero_still_lets_it_plan_from_rest(rest_speed):
    """vehicle.rest_speed: as ArduPilot reports it, the speed in the pose reads 0.02 m/s above
    the truth (0.02 m/s parked), from the first period after the stop on (the stop itself is
    placed, not braked to: the first period at rest reads 0 and is planned from rest, so the
    last setpoint asks for speed 0). Stopped at the edge of a past disk (as above), the vehicle
    still turns in place and moves back inside, the true distance >= d0; with the exact test
    alone (rest_speed 0) it never plans from rest again and sits in the fallback for good, as
    ArduPilot's skid-steering Rover did in `complex`'s notch."""
    params = with_overrides(Params(), {**FAST, "vehicle.rest_speed": rest_speed})
    veh = params.vehicle
    min_d, moved, fallbacks = _from_the_stop(params, speed_error=0.02)
    assert min_d >= veh.d0, f"true distance {min_d:.3f} m below d0"
    if rest_speed > 0:
        assert moved >= 0.2, f"moved only {moved:.3f} m in 10 s"
    else:
        assert moved < 0.05 and fallbacks >= 90, (moved, fallbacks)


def _corridor_distance(x: float, y: float) -> tuple[float, float, float]:
    """A corridor: the wall y = 0 and, above it, a wall at y = 2.9 for x >= -2 that steps down
    to y = 1.6 for x < -2. Returns (distance, nearest x, nearest y)."""
    best = (y, x, 0.0)
    for (ax, ay), (bx, by) in (((-2.0, 2.9), (50.0, 2.9)), ((-2.0, 1.6), (-2.0, 2.9)), ((-50.0, 1.6), (-2.0, 1.6))):
        dx, dy = bx - ax, by - ay
        f = min(max(((x - ax) * dx + (y - ay) * dy) / (dx * dx + dy * dy), 0.0), 1.0)
        px, py = ax + f * dx, ay + f * dy
        d = math.hypot(x - px, y - py)
        if d < best[0]:
            best = (d, px, py)
    return best


@pytest.mark.parametrize("smooth", [False, True], ids=["unfiltered", "defaults"])
@pytest.mark.parametrize("reverse", [True, False], ids=["reverse-in-motion", "brake-and-turn"])
def test_a_side_flip_at_speed_reverses_the_travel_direction_safely(reverse, smooth):
    """planner.reverse_in_motion: flying counter-clockwise along the wall y = 0 (on its left) at
    about 0.6 m/s into a corridor whose upper wall steps down to 1.6 m, the step becomes the
    nearer boundary at speed: the reading's side flips and the travel direction reverses.
    Every reading over-estimates the distance by delta_d_meas (the nearer wall on the edge of
    the disk the reading proves free), every 7th is dropped. The true distance to both walls,
    checked at 20 points per period, stays >= d0 while the vehicle turns back east; with the
    switch the turn is planned with the candidates judged as holding their speed, without it
    never."""
    params = with_overrides(Params(), {**(FAST if smooth else UNFILTERED), "planner.reverse_in_motion": reverse})
    veh, h, delta = params.vehicle, params.planner.control_period, params.estimator.delta_d_meas
    ctrl = BoundaryFollower(params, seed=3, timing=False)
    x, y, th, v = 1.0, 1.2, math.pi, 0.0
    min_d, sides, v_max, turned = math.inf, set(), 0.0, False
    for k in range(250):
        d, nx, ny = _corridor_distance(x, y)
        side = 1 if math.sin(math.atan2(ny - y, nx - x) - th) < 0 else -1  # right (+1) or left (-1)
        sides.add(side)
        res = ctrl.step(Measurement(k * h, d + delta, side, valid=k % 7 != 6), Pose(k * h, x, y, th, v))
        a = min(max((res.setpoint.v - v) / h, -veh.accel_max), veh.accel_max)
        w = min(max(res.setpoint.yaw_rate, -veh.yaw_rate_max), veh.yaw_rate_max)
        for j in range(1, 21):
            xj, yj, _, _ = advance_py(x, y, th, v, a, w, h * j / 20, veh.v_max)
            min_d = min(min_d, _corridor_distance(xj, yj)[0])
        x, y, th, v = advance_py(x, y, th, v, a, w, h, veh.v_max)
        v_max = max(v_max, v)
        if sides == {-1, 1} and math.cos(th) > 0.7:  # flipped, then heading east: turned around
            turned = True
            break
    assert min_d >= veh.d0, f"true distance {min_d:.3f} m below d0"
    # (with the filtered turns it weaves in and reaches 0.42 m/s before the step, not 0.5)
    assert v_max > (0.4 if smooth else 0.5) and turned, (
        "the vehicle never reached speed, never saw the side flip or never turned around"
    )
    assert (ctrl.planner.reversals > 0) == reverse


def test_the_yaw_filter_runs_along_whole_profiles_and_the_unfiltered_turns_come_after():
    """planner.yaw_smoothing_profile: each moving candidate's profile is the first-order filter,
    started at the last command, of eq. (8)'s profile; planner.yaw_smoothing_fallback: eq. (8)'s
    own profiles follow, flagged, so the planner takes them only when no filtered one is
    feasible."""
    from companion.core.planner import Planner

    params = with_overrides(Params(), FAST)
    pl, veh = params.planner, params.vehicle
    planner = Planner(params)
    planner._last_yaw = 0.3
    v = 0.6
    cand = planner.candidates(v, 0.0, math.pi / 2, 0.0)
    raw, lams = planner.yaw_profiles()
    k = pl.control_period / (pl.yaw_smoothing_s * v / veh.v_max)
    want = np.empty_like(raw)
    w = np.full(raw.shape[0], 0.3)
    for j in range(raw.shape[1]):
        w = w + (raw[:, j] - w) * k
        want[:, j] = w
    L = lams.size
    np.testing.assert_allclose(cand.yaw[:L], want, atol=1e-12)
    np.testing.assert_array_equal(cand.yaw[L : 2 * L], raw)
    assert not cand.unfiltered[:L].any() and cand.unfiltered[L : 2 * L].all()
    assert np.abs(np.diff(cand.yaw[:L], axis=1)).max() <= k * 2 * veh.yaw_rate_max + 1e-12
    # at rest the filter is open (tau scales with v): no second set
    rest = planner.candidates(0.0, 0.0, math.pi / 2, 0.0)
    assert not rest.unfiltered.any()
    # planner.yaw_smoothing_room_m: with a safe radius below it, tau shrinks in proportion
    near = planner.candidates(v, 0.0, math.pi / 2, 0.0, safe_radius=0.4 * pl.yaw_smoothing_room_m)
    k_near = min(k / 0.4, 1.0)
    np.testing.assert_allclose(near.yaw[:L, 0], 0.3 + (raw[:, 0] - 0.3) * k_near, atol=1e-12)


def test_the_turn_is_chosen_at_the_held_speed(monkeypatch):
    """planner.steer_at_hold: on a noisy run along the wall scenario, every period's choice is
    the joint choice restricted to the turn (Lambda) that eq. (4) prefers among the feasible
    candidates holding their speed; the same planner state without the switch serves as the
    reference, and the costs it reports are the reference's. The restriction must bite at
    least once."""
    import copy

    from companion.commands.closed_loop import run_episode
    from companion.core.planner import Planner
    from sim.scenarios import get_scenario

    params = with_overrides(Params(), FAST)
    joint = with_overrides(params, {"planner.steer_at_hold": False})
    plan = Planner.plan
    seen = {"checked": 0, "differs": 0}

    def checked(self, *args):
        ref = copy.copy(self)  # the same state (the kernels module is shared, not copied)
        for name, value in vars(self).items():
            if name != "kern":
                setattr(ref, name, copy.deepcopy(value))
        ref.params = joint
        ref.exhaustive = True  # the reference scores every feasible candidate (no bound prunes)
        _, d_ref = plan(ref, *args)
        sp, diag = plan(self, *args)
        cost, feas, dv, lam = (
            d_ref.candidate_cost,
            d_ref.candidate_feasible,
            d_ref.candidate_first_dv,
            d_ref.candidate_lambda,
        )
        hold = feas & np.isfinite(cost) & (np.abs(dv) < 1e-9) & ~np.isnan(lam)
        if args[3] >= 1e-3 and hold.any():
            best = lam[hold][np.argmin(cost[hold])]
            allowed = np.where(np.isfinite(cost) & (lam == best), cost, np.inf)
            assert diag.chosen == int(np.argmin(allowed))
            # only the held speed's candidates and the chosen turn's are scored, each to the cost
            # it has when every feasible candidate is scored; of the chosen turn's, those left
            # unscored (companion.core.scoring's bounds) cost more than the chosen one
            scored = np.isfinite(diag.candidate_cost)
            np.testing.assert_array_equal(diag.candidate_cost[scored], cost[scored])
            assert (allowed[~scored & np.isfinite(allowed)] > allowed[diag.chosen]).all()
            seen["checked"] += 1
            seen["differs"] += int(diag.chosen != d_ref.chosen)
        return sp, diag

    monkeypatch.setattr(Planner, "plan", checked)
    res = run_episode(get_scenario("wall"), params, seed=0, max_time=12.0)
    assert res.summary["collisions"] == 0
    assert seen["checked"] > 50 and seen["differs"] > 0, seen
