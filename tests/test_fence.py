"""The geofence kernels (companion.core.fence) against their twins in companion.core.reference, bit
for bit, and against oracles that share nothing with them: the continuous-path bound against
finely integrated paths, the clearance against dense sampling and the winding number."""

from __future__ import annotations

import math

import numpy as np
import pytest
from test_kernels import integrate_paths, nearest_dense

from companion.core import fence, kernels, reference
from companion.core.fence import FenceError, FenceZones

SQUARE = [(-10.0, -10.0), (10.0, -10.0), (10.0, 10.0), (-10.0, 10.0)]
# a concave "U" (its notch from y = 0 up), clockwise, to exercise the even-odd rule on concave edges
U = [(-6.0, -6.0), (-6.0, 6.0), (-2.0, 6.0), (-2.0, 0.0), (2.0, 0.0), (2.0, 6.0), (6.0, 6.0), (6.0, -6.0)]


def _zones(rng: np.random.Generator):
    """A random fence: an inclusion polygon, an exclusion polygon, circles of both kinds."""
    k = int(rng.integers(3, 9))
    ang = np.sort(rng.uniform(0, 2 * math.pi, size=k))
    rad = rng.uniform(6.0, 12.0, size=k)
    incl = [(float(r * math.cos(a)), float(r * math.sin(a))) for r, a in zip(rad, ang)]
    cx, cy = rng.uniform(-3, 3, size=2)
    excl = [(float(cx + x), float(cy + y)) for x, y in [(-1, -1), (1.5, -0.5), (0.5, 1.2)]]
    polygons = [(True, incl), (False, excl)]
    circles = [(True, 0.0, 0.0, float(rng.uniform(8, 14))), (False, float(rng.uniform(-4, 4)), 2.0, 1.0)]
    return polygons, circles


def test_clearance_equals_its_twin_bit_for_bit():
    rng = np.random.default_rng(11)
    for _ in range(20):
        polygons, circles = _zones(rng)
        fz = FenceZones.from_shapes(polygons, circles)
        pts = rng.uniform(-15, 15, size=(300, 2))
        got = fz.clearances(pts)
        want = np.array([reference.fence_clearance(x, y, fz) for x, y in pts])
        np.testing.assert_array_equal(got, want)
        twin = np.empty(len(pts))
        reference.fence_clearances(pts[:, 0], pts[:, 1], fz, twin)
        np.testing.assert_array_equal(got, twin)
        assert (got > 0).any() and (got < 0).any()  # points on both sides


def test_clearance_of_shapes_with_known_answers():
    sq = FenceZones.from_shapes([(True, SQUARE)])
    assert sq.clearance(0.0, 0.0) == 10.0
    assert sq.clearance(9.0, 0.0) == 1.0
    assert sq.clearance(12.0, 0.0) == -2.0
    assert sq.clearance(13.0, 14.0) == -5.0  # nearest: the corner (10, 10)
    hole = FenceZones.from_shapes([(True, SQUARE), (False, [(-1, -1), (1, -1), (1, 1), (-1, 1)])])
    assert hole.clearance(0.0, 0.0) == -1.0  # inside the exclusion
    assert hole.clearance(3.0, 0.0) == 2.0
    u = FenceZones.from_shapes([(True, U)])
    assert u.clearance(0.0, 3.0) == -2.0  # in the notch: outside, 2 m from its walls
    assert u.clearance(0.0, -3.0) == 3.0
    circ = FenceZones.from_shapes(circles=[(True, 1.0, 2.0, 5.0), (False, 1.0, 2.0, 1.0)])
    assert circ.clearance(4.0, 2.0) == 2.0
    assert circ.clearance(1.5, 2.0) == -0.5
    # every inclusion zone must hold the point (ArduPilot's default, the intersection)
    two = FenceZones.from_shapes([(True, SQUARE)], [(True, 20.0, 0.0, 12.0)])
    assert two.clearance(9.0, 0.0) == 1.0 and two.clearance(0.0, 0.0) == -8.0
    assert fence.EMPTY.empty and fence.EMPTY.clearance(1e9, -1e9) == math.inf


def test_path_test_equals_its_twin_bit_for_bit():
    rng = np.random.default_rng(5)
    c, s = 64, 30
    outcomes = set()
    for _ in range(8):
        polygons, circles = _zones(rng)
        fz = FenceZones.from_shapes(polygons, circles)
        acc = np.repeat(rng.uniform(-0.4, 0.4, size=(c, 3)), 10, axis=1)
        yaw = np.repeat(rng.uniform(-0.8, 0.8, size=(c, 3)), 10, axis=1)
        paths = kernels.empty_paths(c, s)
        x0, y0 = rng.uniform(-6, 6, size=2)
        kernels.rollout(kernels.Start(float(x0), float(y0), float(rng.uniform(-3, 3)), 0.8), acc, yaw, 0.1, 0.8, paths)
        xy, ln = paths.xy, paths.seg_len
        for margin in (0.0, 0.5, 2.0):
            got = fz.paths_inside(xy, ln, margin)
            want = np.empty(c, dtype=np.bool_)
            reference.check_inside_fence(xy, ln, fz, margin, want)
            np.testing.assert_array_equal(got, want)
            via = np.empty(c, dtype=np.bool_)
            kernels.check_inside_fence(xy, ln, fz, margin, via)  # the planner's name for it
            np.testing.assert_array_equal(got, via)
            outcomes.update(got.tolist())
    assert outcomes == {True, False}
    assert fence.EMPTY.paths_inside(xy, ln, 1.0).all()
    empty = np.empty(c, dtype=np.bool_)
    reference.check_inside_fence(xy, ln, fence.EMPTY, 1.0, empty)
    assert empty.all()


def test_a_path_that_passes_stays_inside_by_the_margin_everywhere():
    """The bound covers the continuous path: finely integrated points of every passing path have
    clearance >= margin (and the check is neither vacuous nor all-failing)."""
    rng = np.random.default_rng(3)
    fz = FenceZones.from_shapes([(True, U)], [(False, 3.5, -2.0, 0.8)])
    h, s, margin = 0.1, 30, 0.4
    passed = failed = 0
    for _ in range(80):
        acc = np.repeat(rng.uniform(-0.4, 0.4, size=(1, 3)), 10, axis=1)
        yaw = np.repeat(rng.uniform(-0.8, 0.8, size=(1, 3)), 10, axis=1)
        x0, y0, th0, v0 = rng.uniform(-5, 5), rng.uniform(-5, -1), rng.uniform(-3, 3), rng.uniform(0, 0.8)
        paths = kernels.empty_paths(1, s)
        kernels.rollout(kernels.Start(x0, y0, th0, v0), acc, yaw, h, 0.8, paths)
        if not fz.paths_inside(paths.xy, paths.seg_len, margin)[0]:
            failed += 1
            continue
        passed += 1
        # 8 points per sub-step by fine integration (not the kernel's closed form)
        fine = integrate_paths(x0, y0, th0, v0, np.repeat(acc, 8, axis=1), np.repeat(yaw, 8, axis=1), h / 8, 0.8, 40)
        worst = float(fz.clearances(fine[0]).min())
        assert worst >= margin - 1e-9, (worst, x0, y0, th0, v0)
    assert passed > 10 and failed > 10, (passed, failed)


def test_clearance_against_an_independent_geometry():
    """Inside by the winding number, distance by dense sampling of the edges (not the projection)."""
    rng = np.random.default_rng(9)
    fz = FenceZones.from_shapes([(True, U)])
    poly = np.array(U + [U[0]])
    for x, y in rng.uniform(-8, 8, size=(200, 2)):
        d = nearest_dense(poly[:, 0], poly[:, 1], x, y, per_segment=4000)
        ang = np.arctan2(poly[:, 1] - y, poly[:, 0] - x)
        winding = np.sum((np.diff(ang) + math.pi) % (2 * math.pi) - math.pi) / (2 * math.pi)
        inside = abs(winding) > 0.5
        want = d if inside else -d
        assert abs(fz.clearance(x, y) - want) < 2e-3


@pytest.mark.parametrize(
    "polygons,circles,match",
    [
        ([(True, [(0, 0), (1, 0)])], [], "at least 3 vertices"),
        ([(True, [(0, 0), (1, 0), (math.nan, 1)])], [], "not finite"),
        ([], [(True, 0.0, 0.0, 0.0)], "radius must be > 0"),
        ([], [(False, 0.0, math.inf, 1.0)], "not finite"),
    ],
)
def test_zones_that_cannot_be_a_fence_are_refused(polygons, circles, match):
    with pytest.raises(FenceError, match=match):
        FenceZones.from_shapes(polygons, circles)


def test_outlines_and_identity():
    fz = FenceZones.from_shapes([(True, SQUARE)], [(False, 1.0, 1.0, 2.0)])
    out = fz.outlines(circle_points=16)
    assert [inc for inc, _ in out] == [True, False]
    assert out[0][1].shape == (4, 2) and out[1][1].shape == (16, 2)
    np.testing.assert_allclose(np.hypot(out[1][1][:, 0] - 1, out[1][1][:, 1] - 1), 2.0)
    assert fz.same_as(FenceZones.from_shapes([(True, SQUARE)], [(False, 1.0, 1.0, 2.0)]))
    assert not fz.same_as(FenceZones.from_shapes([(True, SQUARE)], [(False, 1.0, 1.0, 2.5)]))
    assert not fz.same_as(None)


def _closed_loop(backend: str, steps: int, particles: int):
    from dataclasses import replace

    from companion.core.config import Params
    from companion.core.controller import BoundaryFollower
    from companion.core.types import Measurement, Pose
    from sim.scenarios import get_scenario
    from sim.sensor import SensorParams
    from sim.world import World

    spec = get_scenario("simple")
    params = replace(Params(), direction=spec.direction)
    params = replace(params, estimator=replace(params.estimator, n_particles=particles))
    world = World(spec, params.vehicle, SensorParams(noise_bound=0.1), seed=1)
    ctrl = BoundaryFollower(params, 1, backend=backend)
    # an inclusion rectangle whose north edge (y = 2 m) cuts the boundary's path (which reaches y ~ 4)
    fz = FenceZones.from_shapes([(True, [(-10.0, -10.0), (10.0, -10.0), (10.0, 2.0), (-10.0, 2.0)])])
    ctrl.set_fence(fz, 0.5)
    out = []
    for _ in range(steps):
        st = world.state
        r = world.read_sensor()
        res = ctrl.step(Measurement(st.t, r.d_meas, r.side, r.valid), Pose(st.t, st.x, st.y, st.theta, st.v))
        out.append((st.x, st.y, st.v, res.setpoint.v, res.setpoint.yaw_rate, bool(res.plan and res.plan.fence_limited)))
        world.step(res.setpoint.v, res.setpoint.yaw_rate, 0.1)
    return fz, out, world.truth(), ctrl


def test_the_planner_never_commits_past_the_fence_and_stops_at_it():
    """The certify stage holds every backup inside the fence by the margin: the vehicle (the exact
    unicycle of the world) follows the boundary up to the fence, stops there, inside by the margin,
    and the plans say that the fence alone stopped it; the fence survives a reset."""
    fz, out, truth, ctrl = _closed_loop("numba", 400, 300)
    worst = min(fz.clearance(x, y) for x, y, *_ in out)
    # within u_sp h^2 / 8 = 0.5 mm: the plan brakes at u_sp and stops inside its last sub-step, the
    # vehicle (the setpoint contract) reaches the commanded 0 at the period's end, twice as far
    assert worst >= 0.5 - 0.4 * 0.1**2 / 8, worst
    assert any(lim for *_, lim in out) and out[-1][2] < 1e-3  # stopped, by the fence
    assert truth.min_clearance >= 0.3 and truth.collisions == 0
    assert ctrl.planner.fence_stops > 0
    ctrl.reset()
    assert ctrl.planner.fence is fz and ctrl.planner.fence_margin == 0.5


def test_both_backends_choose_the_same_setpoints_at_the_fence():
    _, a, _, _ = _closed_loop("numba", 60, 40)
    _, b, _, _ = _closed_loop("numpy", 60, 40)
    assert [r[3:] for r in a] == [r[3:] for r in b]
