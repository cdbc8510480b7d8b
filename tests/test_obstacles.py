"""Obstacles: exact nearest point against a brute-force reference, arc length, curvature, the
obstacle-file format and every rule it enforces."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from sim.geometry_kernels import first_self_intersection
from sim.obstacles import default_start, load_obstacle, parse_obstacle
from sim.shapes import Circle, ClosedSpline, ObstacleError, RoundedPolygon

L_VERTS = [[0, 0], [6, 0], [6, 2], [2, 2], [2, 6], [0, 6]]


def ellipse_points(a, b, n):
    t = np.arange(n) * (2 * math.pi / n)
    return np.column_stack((a * np.cos(t), b * np.sin(t))).tolist()


SHAPES = {
    "circle": lambda: Circle([1.0, -2.0], 3.0),
    "polygon-l": lambda: RoundedPolygon(L_VERTS, 0.5),
    "polygon-cw-input": lambda: RoundedPolygon(L_VERTS[::-1], 0.8),
    "polygon-triangle": lambda: RoundedPolygon([[0, 0], [5, 0], [1, 3]], 0.3),
    "spline-ellipse": lambda: ClosedSpline(ellipse_points(6.0, 2.0, 16)),
    "spline-dented": lambda: ClosedSpline([[3, 0], [2, 2], [0, 1.2], [-2, 2], [-3, 0], [-2, -2], [0, -3], [2, -2]]),
}


def naive_nearest(loop: np.ndarray, p: np.ndarray) -> float:
    """Obviously correct reference: distance from p to a dense closed polyline (point-to-segment)."""
    a = loop
    e = np.roll(loop, -1, axis=0) - a
    t = np.clip(np.einsum("ij,ij->i", p - a, e) / np.einsum("ij,ij->i", e, e), 0.0, 1.0)
    return float(np.min(np.linalg.norm(a + t[:, None] * e - p, axis=1)))


def random_points(ob, n, seed, margin=3.0):
    loop = ob.polyline(0.1)
    lo, hi = loop.min(axis=0) - margin, loop.max(axis=0) + margin
    return np.random.default_rng(seed).uniform(lo, hi, (n, 2))


@pytest.mark.parametrize("name", SHAPES)
def test_nearest_matches_brute_force(name):
    ob = SHAPES[name]()
    loop = ob.polyline(0.0005)  # sagitta <= kappa ds^2 / 8 ~ 1e-7 m
    pts = random_points(ob, 150, seed=7)
    inside_seen = 0
    for p in pts:
        qx, qy, d, arc = ob.nearest(*p)
        ref = naive_nearest(loop, p)
        assert abs(d - ref) < 2e-6, (p, d, ref)
        assert d == pytest.approx(math.hypot(p[0] - qx, p[1] - qy), abs=1e-12)
        assert 0.0 <= arc < ob.perimeter
        assert np.allclose(ob.point_at(arc), (qx, qy), atol=1e-9)
        inside_seen += ob.contains(*p)
    assert 0 < inside_seen < len(pts)  # the sample really covers inside and outside


@pytest.mark.parametrize("name", SHAPES)
def test_nearest_many_equals_scalar(name):
    ob = SHAPES[name]()
    pts = random_points(ob, 60, seed=3)
    q, d, arc = ob.nearest_many(pts)
    assert q.shape == (60, 2) and d.shape == (60,) and arc.shape == (60,)
    for k, p in enumerate(pts):
        qx, qy, dk, ak = ob.nearest(*p)
        assert (q[k, 0], q[k, 1], d[k], arc[k]) == pytest.approx((qx, qy, dk, ak), abs=1e-12)
    assert np.array_equal(ob.contains_many(pts), [ob.contains(*p) for p in pts])


@pytest.mark.parametrize("name", SHAPES)
def test_arc_parametrisation_consistent(name):
    ob = SHAPES[name]()
    rng = np.random.default_rng(11)
    h = 1e-4
    for s in rng.uniform(0, ob.perimeter, 40):
        x, y = ob.point_at(s)
        qx, qy, d, arc = ob.nearest(x, y)
        assert d < 1e-9
        assert min(abs(arc - s), ob.perimeter - abs(arc - s)) < 1e-7
        # arc length: a short step along the curve moves by its length
        x2, y2 = ob.point_at(s + h)
        assert math.hypot(x2 - x, y2 - y) == pytest.approx(h, rel=1e-5)
        # unit tangent is the derivative of point_at, pointing CCW
        tx, ty = ob.tangent_at(s)
        assert math.hypot(tx, ty) == pytest.approx(1.0, abs=1e-12)
        assert ((x2 - x) / h, (y2 - y) / h) == pytest.approx((tx, ty), abs=1e-3)
        # outward normal (right of the tangent) points out of the obstacle
        assert not ob.contains(x + 0.01 * ty, y - 0.01 * tx)
        assert ob.contains(x - 0.01 * ty, y + 0.01 * tx)
    # arc wraps around the perimeter
    assert ob.point_at(ob.perimeter + 0.3) == pytest.approx(ob.point_at(0.3), abs=1e-9)
    assert ob.point_at(-0.3) == pytest.approx(ob.point_at(ob.perimeter - 0.3), abs=1e-9)


@pytest.mark.parametrize("name", SHAPES)
def test_curvature_is_turning_rate_and_bounded(name):
    ob = SHAPES[name]()
    f = ob.frames_at(np.linspace(0, ob.perimeter, 4001)[:-1])
    # total turning of a simple CCW closed curve is +2 pi
    ang = np.unwrap(np.arctan2(f[:, 3], f[:, 2]))
    total = ang[-1] - ang[0] + math.remainder(math.atan2(f[0, 3], f[0, 2]) - ang[-1], 2 * math.pi)
    assert total == pytest.approx(2 * math.pi, abs=1e-6)
    assert np.max(np.abs(f[:, 4])) <= ob.max_abs_curvature * (1 + 1e-6) + 1e-12
    # curvature = d(tangent angle)/ds where smooth
    rng = np.random.default_rng(5)
    h = 1e-5
    for s in rng.uniform(0, ob.perimeter, 20):
        k0 = ob.curvature_at(s)
        if abs(ob.curvature_at(s + h) - k0) > 1e-9 or abs(ob.curvature_at(s - h) - k0) > 1e-9 and ob.kind == "polygon":
            continue  # a junction between a line and an arc
        t1, t2 = ob.tangent_at(s - h), ob.tangent_at(s + h)
        dang = math.atan2(t1[0] * t2[1] - t1[1] * t2[0], t1[0] * t2[0] + t1[1] * t2[1])
        assert dang / (2 * h) == pytest.approx(k0, rel=1e-3, abs=1e-6)


def test_circle_exact():
    c = Circle([1.0, 2.0], 3.0)
    assert c.perimeter == pytest.approx(2 * math.pi * 3.0)
    assert c.nearest(1.0, 7.0) == pytest.approx((1.0, 5.0, 2.0, 3.0 * math.pi / 2))
    assert c.nearest(2.0, 2.0) == pytest.approx((4.0, 2.0, 2.0, 0.0))  # inside: distance still >= 0
    assert c.contains(2.0, 2.0) and not c.contains(4.5, 2.0) and not c.contains(4.0, 2.0)
    assert c.curvature_at(1.0) == pytest.approx(1 / 3)
    assert c.nearest(1.0, 2.0)[2] == pytest.approx(3.0)  # the centre: any point, at distance r


def test_rounded_polygon_perimeter_analytic():
    r = 0.5
    # rectangle a x b: every corner turns 90 degrees
    rect = RoundedPolygon([[0, 0], [4, 0], [4, 3], [0, 3]], r)
    assert rect.perimeter == pytest.approx(2 * (4 + 3) - 8 * r + 2 * math.pi * r, abs=1e-12)
    # L: 5 convex and 1 concave right-angle corner; each cuts 2r and adds r*pi/2
    L = RoundedPolygon(L_VERTS, r)
    assert L.perimeter == pytest.approx(24 - 6 * (2 * r - r * math.pi / 2), abs=1e-12)
    # general: edges - sum 2 r tan(|phi|/2) + r sum |phi|
    tri = RoundedPolygon([[0, 0], [5, 0], [1, 3]], 0.3)
    V = np.array([[0, 0], [5, 0], [1, 3]], float)
    edges = np.linalg.norm(np.roll(V, -1, 0) - V, axis=1).sum()
    ang = [math.atan2(3, 1), math.atan2(3, 4), 0.0]
    ang[2] = math.pi - ang[0] - ang[1]  # interior angles
    phi = [math.pi - a for a in ang]
    assert sum(phi) == pytest.approx(2 * math.pi)
    assert tri.perimeter == pytest.approx(
        edges - sum(2 * 0.3 * math.tan(p / 2) for p in phi) + 0.3 * sum(phi), abs=1e-12
    )


def test_rounded_polygon_corners_and_contains():
    L = RoundedPolygon(L_VERTS, 0.5)
    assert L.contains(1.0, 1.0)
    assert not L.contains(4.0, 4.0)  # in the L's notch
    assert not L.contains(0.05, 0.05)  # cut off by the rounded convex corner at (0, 0)
    assert L.contains(2.1, 2.1)  # filled in by the concave corner's fillet
    assert not L.contains(7.0, 1.0)
    # signed curvature: +1/r on convex corners, -1/r on the concave one, 0 on edges
    f = L.frames_at(np.linspace(0, L.perimeter, 5000, endpoint=False))
    assert set(np.round(np.unique(f[:, 4]), 12)) == {-2.0, 0.0, 2.0}
    _, _, d, arc = L.nearest(2.5, 2.5)  # near the concave corner, outside
    assert L.curvature_at(arc) == pytest.approx(-2.0)
    # the nearest point to the fillet centre (2.5, 2.5) is the whole fillet at distance r
    assert d == pytest.approx(0.5, abs=1e-12)
    # arc 0 is the middle of the first edge, the vertex order of the input does not matter
    assert L.point_at(0.0) == pytest.approx((3.0, 0.0))
    L2 = RoundedPolygon(L_VERTS[:1] + L_VERTS[:0:-1], 0.5)
    assert L2.perimeter == pytest.approx(L.perimeter)
    assert L2.to_dict()["vertices"] == [[float(a), float(b)] for a, b in L_VERTS]


def test_spline_interpolates_points_and_approximates_ellipse():
    pts = ellipse_points(6.0, 2.0, 32)
    sp = ClosedSpline(pts)
    q, d, _ = sp.nearest_many(np.array(pts))
    assert np.max(d) < 1e-9
    ramanujan = math.pi * (3 * 8 - math.sqrt((18 + 2) * (6 + 6)))
    assert sp.perimeter == pytest.approx(ramanujan, rel=1e-3)
    assert sp.point_at(0.0) == pytest.approx((6.0, 0.0), abs=1e-12)
    # clockwise input and an explicitly closed list give the same curve
    sp2 = ClosedSpline(pts[:1] + pts[:0:-1] + pts[:1])
    assert sp2.perimeter == pytest.approx(sp.perimeter, rel=1e-12)


def test_polyline_closed_ccw():
    for make in SHAPES.values():
        ob = make()
        loop = ob.polyline(0.05)
        assert loop.shape[1] == 2 and len(loop) >= ob.perimeter / 0.05
        assert not np.allclose(loop[0], loop[-1])
        x, y = loop[:, 0], loop[:, 1]
        assert np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y) > 0  # CCW
        assert np.allclose(loop[0], ob.point_at(0.0))


def test_self_intersection_kernel():
    square = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], float)
    assert first_self_intersection(square) == (-1, -1)
    bowtie = np.array([[0, 0], [1, 1], [1, 0], [0, 1]], float)
    assert first_self_intersection(bowtie)[0] >= 0
    touching = np.array([[0, 0], [2, 0], [2, 2], [1, 0], [0, 2]], float)  # vertex on an edge
    assert first_self_intersection(touching)[0] >= 0


# ---------------------------------------------------------------------------------------------
# obstacle files


def test_parse_and_round_trip():
    data = {
        "name": "l",
        "shape": {"type": "polygon", "vertices": L_VERTS, "corner_radius": 0.5},
        "start": {"x": 3.0, "y": -1.2, "heading_deg": 90.0},
        "direction": "cw",
    }
    spec = parse_obstacle(data)
    assert spec.name == "l" and spec.direction == "cw" and spec.obstacle.kind == "polygon"
    assert spec.start.theta == pytest.approx(0.0)  # compass 90 = east
    back = parse_obstacle(json.loads(json.dumps(spec.to_dict())))
    assert back.to_dict() == spec.to_dict()
    assert parse_obstacle({"shape": {"type": "circle", "center": [0, 0], "radius": 1}}).direction == "ccw"


def test_default_start():
    spec = parse_obstacle({"shape": {"type": "circle", "center": [0, 0], "radius": 2}})
    st = default_start(spec, 1.2)
    assert (st.x, st.y, st.theta) == pytest.approx((3.2, 0.0, math.pi / 2))
    spec_cw = parse_obstacle({"shape": {"type": "circle", "center": [0, 0], "radius": 2}, "direction": "cw"})
    assert default_start(spec_cw).theta == pytest.approx(-math.pi / 2)


def test_load_obstacle_file(tmp_path):
    p = tmp_path / "o.json"
    p.write_text(json.dumps({"shape": {"type": "spline", "points": ellipse_points(3, 2, 8)}}))
    spec = load_obstacle(p)
    assert spec.name == "o" and spec.obstacle.kind == "spline"


CIRCLE = {"type": "circle", "center": [0, 0], "radius": 1.0}
BAD = {
    "radius zero": ({"shape": {**CIRCLE, "radius": 0}}, "shape.radius"),
    "radius negative": ({"shape": {**CIRCLE, "radius": -1}}, "shape.radius"),
    "radius NaN": ({"shape": {**CIRCLE, "radius": float("nan")}}, "shape.radius"),
    "radius string": ({"shape": {**CIRCLE, "radius": "1"}}, "shape.radius"),
    "center one number": ({"shape": {**CIRCLE, "center": [0]}}, "shape.center"),
    "missing shape": ({"name": "x"}, "shape"),
    "unknown shape type": ({"shape": {"type": "hexagon"}}, "shape.type"),
    "unknown top key": ({"shape": CIRCLE, "colour": "red"}, "colour"),
    "unknown shape key": ({"shape": {**CIRCLE, "height": 2}}, "shape.height"),
    "unknown start key": ({"shape": CIRCLE, "start": {"x": 3, "y": 0, "heading_deg": 0, "z": 1}}, "start.z"),
    "start missing heading": ({"shape": CIRCLE, "start": {"x": 3, "y": 0}}, "start.heading_deg"),
    "bad direction": ({"shape": CIRCLE, "direction": "up"}, "direction"),
    "start inside": ({"shape": CIRCLE, "start": {"x": 0.2, "y": 0, "heading_deg": 0}}, "start"),
    "start on boundary": ({"shape": CIRCLE, "start": {"x": 1.0, "y": 0, "heading_deg": 0}}, "start"),
    "start inside polygon fillet": (
        {
            "shape": {"type": "polygon", "vertices": L_VERTS, "corner_radius": 0.5},
            "start": {"x": 2.05, "y": 2.05, "heading_deg": 0},
        },
        "start",
    ),
    "polygon two vertices": (
        {"shape": {"type": "polygon", "vertices": [[0, 0], [1, 0]], "corner_radius": 0.1}},
        "shape.vertices",
    ),
    "polygon closed list of two": (
        {"shape": {"type": "polygon", "vertices": [[0, 0], [1, 0], [0, 0]], "corner_radius": 0.1}},
        "shape.vertices",
    ),
    "polygon open": (
        {"shape": {"type": "polygon", "vertices": L_VERTS, "corner_radius": 0.1, "closed": False}},
        "shape.closed",
    ),
    "polygon self-intersecting": (
        {"shape": {"type": "polygon", "vertices": [[0, 0], [2, 2], [2, 0], [0, 2]], "corner_radius": 0.1}},
        "shape.vertices",
    ),
    "polygon folds back": (
        {"shape": {"type": "polygon", "vertices": [[0, 0], [2, 0], [2, 2], [2, 1]], "corner_radius": 0.1}},
        "shape.vertices",
    ),
    "polygon collinear": (
        {"shape": {"type": "polygon", "vertices": [[0, 0], [1, 0], [2, 0]], "corner_radius": 0.1}},
        "shape.vertices",
    ),
    "polygon repeated vertex": (
        {"shape": {"type": "polygon", "vertices": [[0, 0], [1, 0], [1, 0], [0, 1]], "corner_radius": 0.1}},
        "shape.vertices",
    ),
    "corner radius zero": (
        {"shape": {"type": "polygon", "vertices": L_VERTS, "corner_radius": 0}},
        "shape.corner_radius",
    ),
    "corner radius too large": (
        {"shape": {"type": "polygon", "vertices": L_VERTS, "corner_radius": 1.01}},
        "shape.corner_radius",
    ),
    "spline three points": ({"shape": {"type": "spline", "points": [[0, 0], [1, 0], [0, 1]]}}, "shape.points"),
    "spline open": ({"shape": {"type": "spline", "points": ellipse_points(3, 2, 8), "closed": False}}, "shape.closed"),
    "spline self-intersecting": (
        {
            "shape": {
                "type": "spline",
                "points": [[0, 0], [2, 1], [4, 0], [2, -1], [0, 0.001], [-2, 1], [-4, 0], [-2, -1]],
            }
        },
        "shape.points",
    ),
    "spline cusp": ({"shape": {"type": "spline", "points": [[0, 0], [2, -0.001], [4, 0], [2, 0.001]]}}, "shape.points"),
    "spline repeated point": (
        {"shape": {"type": "spline", "points": [[0, 0], [1, 0], [1, 0], [1, 1], [0, 1]]}},
        "shape.points",
    ),
    "spline point not a pair": (
        {"shape": {"type": "spline", "points": [[0, 0], [1, 0], [1, 1, 1], [0, 1]]}},
        "shape.points.2",
    ),
}


@pytest.mark.parametrize("case", BAD)
def test_bad_obstacle_rejected_naming_the_field(case):
    data, field = BAD[case]
    with pytest.raises(ObstacleError) as exc:
        parse_obstacle(data)
    assert exc.value.field == field, str(exc.value)
    assert exc.value.rule and str(exc.value).startswith(field)


def test_bad_json_files(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text('{"shape": {"type": "circle", ')
    with pytest.raises(ObstacleError, match="not valid JSON"):
        load_obstacle(bad)
    nan = tmp_path / "nan.json"
    nan.write_text('{"shape": {"type": "circle", "center": [0, 0], "radius": NaN}}')
    with pytest.raises(ObstacleError, match="not valid JSON"):
        load_obstacle(nan)
    with pytest.raises(ObstacleError, match="cannot read"):
        load_obstacle(tmp_path / "missing.json")
    arr = tmp_path / "arr.json"
    arr.write_text("[1, 2]")
    with pytest.raises(ObstacleError) as exc:
        load_obstacle(arr)
    assert str(arr) in exc.value.rule
    inval = tmp_path / "inval.json"
    inval.write_text(json.dumps({"shape": {**CIRCLE, "radius": -2}}))
    with pytest.raises(ObstacleError) as exc:
        load_obstacle(inval)
    assert exc.value.field == "shape.radius"
