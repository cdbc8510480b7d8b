"""Scenario library and random obstacles: loadable, within the paper's assumptions, clean starts."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from sim.obstacles import parse_obstacle
from sim.scenarios import KAPPA_MAX, SCENARIOS, exterior_reach_ok, get_scenario, random_obstacle
from sim.shapes import ObstacleError


def check_start(spec, distance=1.2):
    """Start outside, exactly `distance` from the whole boundary, heading along the travel direction."""
    ob, st = spec.obstacle, spec.start
    assert st is not None
    assert not ob.contains(st.x, st.y)
    qx, qy, d, arc = ob.nearest(st.x, st.y)
    assert d == pytest.approx(distance, abs=1e-6)  # so no other part of the boundary is closer than 1.2 m
    tx, ty = ob.tangent_at(arc)
    sign = 1 if spec.direction == "ccw" else -1
    assert math.cos(st.theta) * tx * sign + math.sin(st.theta) * ty * sign > 0.999


def dense_curvature(ob, n=20000):
    return ob.frames_at(np.linspace(0, ob.perimeter, n, endpoint=False))[:, 4]


@pytest.mark.parametrize("name", SCENARIOS)
def test_scenario_loads_within_assumptions(name):
    spec = get_scenario(name)
    assert spec.name == name
    check_start(spec)
    kap = dense_curvature(spec.obstacle)
    assert np.max(np.abs(kap)) <= KAPPA_MAX + 1e-9
    assert spec.obstacle.max_abs_curvature <= KAPPA_MAX + 1e-9
    back = parse_obstacle(json.loads(json.dumps(spec.to_dict())))
    assert back.obstacle.perimeter == pytest.approx(spec.obstacle.perimeter, rel=1e-12)
    assert (back.start.x, back.start.y, back.start.theta) == pytest.approx(
        (spec.start.x, spec.start.y, spec.start.theta), abs=1e-9
    )
    assert back.direction == spec.direction


def test_scenario_shapes():
    simple = get_scenario("simple").obstacle
    assert np.all(dense_curvature(simple) > 0)  # convex, like Fig. 7
    assert 20.0 <= simple.perimeter + 2 * math.pi * 1.4 <= 30.0  # a lap at d_des is ~25 m of path
    complex_ = get_scenario("complex").obstacle
    assert complex_.kind == "polygon" and 40.0 <= complex_.perimeter <= 70.0
    assert complex_.corner_radius >= 0.3
    assert np.sum(complex_.turning < 0) >= 3  # concave corners, like Fig. 8
    assert get_scenario("circle").obstacle.perimeter == pytest.approx(6 * math.pi)
    assert get_scenario("rounded-l").obstacle.turning.min() < 0
    assert get_scenario("small-circle").direction == "cw"
    assert get_scenario("small-circle").obstacle.r == 0.5
    wall = get_scenario("wall").obstacle
    loop = wall.polyline(0.001)
    assert np.ptp(loop[:, 0]) == pytest.approx(12.0, abs=1e-3) and np.ptp(loop[:, 1]) == pytest.approx(0.4, abs=1e-3)


def test_unknown_scenario():
    with pytest.raises(ObstacleError) as exc:
        get_scenario("moon")
    assert exc.value.field == "scenario" and "simple" in exc.value.rule


def test_random_obstacle_deterministic():
    assert random_obstacle(7).to_dict() == random_obstacle(7).to_dict()
    assert random_obstacle(7).to_dict() != random_obstacle(8).to_dict()


def test_random_obstacles_valid_for_50_seeds():
    kinds, directions = set(), set()
    for seed in range(50):
        spec = random_obstacle(seed)
        ob = spec.obstacle
        kinds.add(ob.kind)
        directions.add(spec.direction)
        kap = dense_curvature(ob, 4000)
        assert np.max(np.abs(kap)) <= KAPPA_MAX + 1e-9
        assert kap.min() < 0  # some concave stretch
        assert exterior_reach_ok(spec)
        loop = ob.polyline(0.05)
        assert 3.0 <= np.max(np.ptp(loop, axis=0)) <= 15.0
        check_start(spec)
        back = parse_obstacle(json.loads(json.dumps(spec.to_dict())))  # a valid obstacle file
        assert back.obstacle.perimeter == pytest.approx(ob.perimeter, rel=1e-12)
    assert kinds == {"spline", "polygon"} and directions == {"ccw", "cw"}


def test_exterior_reach_rejects_a_narrow_notch():
    # a U with a 1 m wide slot: a vehicle keeping 1 m off the wall cannot enter it
    spec = parse_obstacle(
        {
            "shape": {
                "type": "polygon",
                "corner_radius": 0.2,
                "vertices": [[0, 0], [5, 0], [5, 4], [3, 4], [3, 1], [2, 1], [2, 4], [0, 4]],
            }
        }
    )
    assert not exterior_reach_ok(spec)
    assert exterior_reach_ok(get_scenario("circle"))
