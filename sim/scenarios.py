"""Scenario library and a seeded random obstacle generator.

Every scenario is a function ``() -> ObstacleSpec`` whose start pose is 1.2 m out from arc 0 along
the outward normal, heading along the travel direction (``default_start``), and whose boundary
keeps |curvature| <= kappa_max = 5 rad/m (paper Fig. 5).

- ``simple``: convex, like the paper's Fig. 7: an ellipse-like spline 6 x 4.4 m; perimeter ~16.4 m,
  a lap at d_des = 1.4 m is ~25 m of path.
- ``complex``: like Fig. 8: a rounded polygon (corner radius 0.5 m) with three concave corners,
  perimeter ~48 m.
- ``circle`` (r = 3 m), ``ellipse`` (12 x 4 m spline), ``rounded-l`` (an L with one concave
  corner), ``wall`` (12 x 0.4 m stadium), ``small-circle`` (r = 0.5 m, followed clockwise).

``random_obstacle(seed)`` draws star-shaped obstacles for campaigns (see its docstring for the
rules every draw satisfies).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from sim.obstacles import ObstacleSpec, StartPose, default_start, parse_obstacle
from sim.shapes import ObstacleError

KAPPA_MAX = 5.0  # rad/m, paper Fig. 5
START_DISTANCE = 1.2  # m from the boundary
NOTCH_CLEARANCE = 1.0  # m, radius of the disk that must roll around the outside of random obstacles


def _with_start(data: dict) -> ObstacleSpec:
    spec = parse_obstacle(data)
    return ObstacleSpec(spec.name, spec.obstacle, default_start(spec, START_DISTANCE), spec.direction)


def _ellipse_points(a: float, b: float, n: int) -> list[list[float]]:
    return [[a * math.cos(t), b * math.sin(t)] for t in np.arange(n) * (2 * math.pi / n)]


def simple() -> ObstacleSpec:
    return _with_start({"name": "simple", "shape": {"type": "spline", "points": _ellipse_points(3.0, 2.2, 12)}})


def complex_() -> ObstacleSpec:
    vertices = [[0, 0], [10, 0], [10, 4], [7, 4], [7, 7], [11, 7], [11, 11], [3, 11], [3, 6], [0, 6]]
    return _with_start({"name": "complex", "shape": {"type": "polygon", "vertices": vertices, "corner_radius": 0.5}})


def circle() -> ObstacleSpec:
    return _with_start({"name": "circle", "shape": {"type": "circle", "center": [0.0, 0.0], "radius": 3.0}})


def ellipse() -> ObstacleSpec:
    return _with_start({"name": "ellipse", "shape": {"type": "spline", "points": _ellipse_points(6.0, 2.0, 24)}})


def rounded_l() -> ObstacleSpec:
    vertices = [[0, 0], [6, 0], [6, 2], [2, 2], [2, 6], [0, 6]]
    return _with_start({"name": "rounded-l", "shape": {"type": "polygon", "vertices": vertices, "corner_radius": 0.5}})


def wall() -> ObstacleSpec:
    vertices = [[-6.0, -0.2], [6.0, -0.2], [6.0, 0.2], [-6.0, 0.2]]
    return _with_start({"name": "wall", "shape": {"type": "polygon", "vertices": vertices, "corner_radius": 0.2}})


def small_circle() -> ObstacleSpec:
    return _with_start(
        {"name": "small-circle", "shape": {"type": "circle", "center": [0.0, 0.0], "radius": 0.5}, "direction": "cw"}
    )


SCENARIOS: dict[str, Callable[[], ObstacleSpec]] = {
    "simple": simple,
    "complex": complex_,
    "circle": circle,
    "ellipse": ellipse,
    "rounded-l": rounded_l,
    "wall": wall,
    "small-circle": small_circle,
}


def get_scenario(name: str) -> ObstacleSpec:
    try:
        make = SCENARIOS[name]
    except (KeyError, TypeError):
        raise ObstacleError("scenario", f"unknown scenario {name!r} (known: {', '.join(SCENARIOS)})") from None
    return make()


# ---------------------------------------------------------------------------------------------
# random obstacles


def exterior_reach_ok(spec: ObstacleSpec, radius: float = NOTCH_CLEARANCE, ds: float = 0.05) -> bool:
    """True when a disk of ``radius`` (m) rolls around the outside touching every boundary point:
    the disk tangent at each sampled point, on the outward side, holds no obstacle point. This
    bounds concave curvature by 1/radius and rules out notches narrower than 2 * radius."""
    ob = spec.obstacle
    n = max(16, int(math.ceil(ob.perimeter / ds)))
    f = ob.frames_at(np.arange(n) * (ob.perimeter / n))
    centres = f[:, :2] + radius * np.column_stack((f[:, 3], -f[:, 2]))
    _, d, _ = ob.nearest_many(centres)
    return bool(np.all(d >= radius * (1.0 - 1e-6)))


def clean_start(spec: ObstacleSpec, arc: float, distance: float = START_DISTANCE) -> StartPose | None:
    """Start pose ``distance`` out from ``arc`` if no other part of the boundary is closer, else None."""
    ob = spec.obstacle
    x, y, tx, ty, _ = ob.frames_at(np.array([arc]))[0]
    px, py = x + distance * ty, y - distance * tx
    _, _, d, _ = ob.nearest(px, py)
    if d < distance - 1e-6 or ob.contains(px, py):
        return None
    if spec.direction == "cw":
        tx, ty = -tx, -ty
    return StartPose(float(px), float(py), math.atan2(ty, tx))


def _star_radii(rng: np.random.Generator, n: int, r0: float) -> tuple[np.ndarray, np.ndarray]:
    ang = (np.arange(n) + rng.uniform(-0.2, 0.2, n)) * (2 * math.pi / n)
    rad = r0 * (1.0 + rng.uniform(-0.15, 0.15, n))
    notches = rng.choice(n, size=int(rng.integers(1, max(2, n // 3) + 1)), replace=False)
    rad[notches] *= rng.uniform(0.55, 0.8, notches.size)  # inward dents make the concave stretches
    return ang, rad


def random_obstacle(seed: int, max_tries: int = 500) -> ObstacleSpec:
    """A seeded star-shaped obstacle (spline or rounded polygon) that satisfies the paper's
    assumptions, for campaigns. Every draw is checked, and redrawn until it holds:

    - |curvature| <= 5 rad/m everywhere (kappa_max, Fig. 5);
    - at least one concave stretch (signed curvature < -0.02 rad/m somewhere);
    - exterior reach >= 1.0 m (``exterior_reach_ok``): a 1 m disk rolls around the outside touching
      every point, so concave stretches have a radius of curvature >= 1 m and no notch is narrower
      than 2 m, room for a vehicle keeping ~1 m off the wall (polygons therefore use
      corner_radius >= 1 m, which rounds their concave corners to >= 1 m);
    - size (largest bounding-box side) in [3, 15] m;
    - start 1.2 m out along the outward normal with no other boundary point closer, heading along
      the travel direction; the direction is drawn ccw or cw.
    """
    rng = np.random.default_rng(seed)
    for _ in range(max_tries):
        kind = "spline" if rng.random() < 0.5 else "polygon"
        r0 = rng.uniform(2.0, 6.5)
        direction = "ccw" if rng.random() < 0.5 else "cw"
        if kind == "spline":
            n = int(rng.integers(7, 13))
            ang, rad = _star_radii(rng, n, r0)
            pts = np.column_stack((rad * np.cos(ang), rad * np.sin(ang)))
            shape = {"type": "spline", "points": np.round(pts, 4).tolist()}
        else:
            n = int(rng.integers(5, 10))
            ang, rad = _star_radii(rng, n, r0)
            pts = np.column_stack((rad * np.cos(ang), rad * np.sin(ang)))
            shape = {
                "type": "polygon",
                "vertices": np.round(pts, 4).tolist(),
                "corner_radius": round(float(rng.uniform(1.0, 1.5)), 3),
            }
        try:
            spec = parse_obstacle({"name": f"random-{seed}", "shape": shape, "direction": direction})
        except ObstacleError:
            continue
        ob = spec.obstacle
        box = ob.polyline(0.1)
        size = float(np.max(box.max(axis=0) - box.min(axis=0)))
        if not 3.0 <= size <= 15.0 or ob.max_abs_curvature > KAPPA_MAX:
            continue
        kap = ob.frames_at(np.linspace(0.0, ob.perimeter, 2000, endpoint=False))[:, 4]
        if kap.min() >= -0.02 or not exterior_reach_ok(spec):
            continue
        start = None
        for k in rng.permutation(64):
            start = clean_start(spec, k * ob.perimeter / 64)
            if start is not None:
                break
        if start is None:
            continue
        return ObstacleSpec(spec.name, ob, start, direction)
    raise RuntimeError(f"random_obstacle({seed}): no valid obstacle in {max_tries} draws")  # pragma: no cover
