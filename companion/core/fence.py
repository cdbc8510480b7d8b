"""Geofence geometry in the map frame: inclusion and exclusion zones, the fence's signed clearance
at a point, and the test that a planned path stays inside the fence with a margin.

The zones are what an autopilot's fence holds (the mission protocol's ``MAV_MISSION_TYPE_FENCE``
items, companion/DESIGN.md §6): polygons and circles, each an inclusion zone (the vehicle must stay
inside it) or an exclusion zone (it must stay outside). As ArduPilot's fence does by default
(``AC_PolyFence_loader::breached``, FENCE_OPTIONS without INCLUSION_UNION), the vehicle must be
inside *every* inclusion zone and outside every exclusion zone. Polygons are read with the
even-odd rule (a self-intersecting polygon is what its crossings make of it).

Signed clearance (m) of a point p, :func:`clearance`: the smallest over the zones of

- inclusion polygon: +distance from p to the polygon's edges when p is inside, -distance outside;
- exclusion polygon: the opposite;
- inclusion circle (centre c, radius r): r - |p - c|; exclusion circle: |p - c| - r;

and +inf without any zone. It is positive inside the fence, negative outside, and 1-Lipschitz in
p (each zone's term is, and so is their minimum).

The path test, :func:`check_inside_fence`, is the continuous-path bound of the planner's safe-disk
check (``companion.core.kernels.check_constraints``) with the fence's clearance in place of the
disk's: between two samples a and b of a path of length L every point p of the path has
|p - a| + |p - b| <= L, so by the Lipschitz bound its clearance is at least
(clearance(a) + clearance(b) - L) / 2. A path passes when that bound is at least ``margin`` on
every sub-step, and then every point of the continuous path is inside the fence by ``margin``.
(For the safe disk, clearance is r - |p - s| and the same bound reads (|a - s| + |b - s| + L) / 2
<= r.)

Calling convention (as in ``companion.core.kernels``): the kernels take C-contiguous arrays and a
named bundle, the fence (:class:`FenceZones`, a ``NamedTuple`` that numba types), and write into
preallocated outputs:

    vertices         : (V, 2) float64  every polygon's vertices one after another, m, map frame
    starts           : (P + 1,) int64  polygon p is vertices[starts[p]:starts[p + 1]]
    poly_inclusion   : (P,) bool       True for an inclusion polygon
    circles          : (K, 3) float64  centre x, centre y, radius (m)
    circle_inclusion : (K,) bool       True for an inclusion circle

``companion.core.reference`` holds the slow, obvious twins (same names and signatures); the tests
compare them bit for bit (plain IEEE arithmetic in the same order, square roots only, no fastmath).
``companion.core.kernels`` re-exports :func:`check_inside_fence`, so the planner finds it on either
backend.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from typing import NamedTuple

import numpy as np
from numba import njit, prange


@njit(cache=True, nogil=True, inline="always")
def _segment_distance(ax: float, ay: float, bx: float, by: float, px: float, py: float) -> float:
    """Distance from p to the segment a-b (its projection clipped to the segment)."""
    ex, ey = bx - ax, by - ay
    ee = ex * ex + ey * ey
    t = 0.0
    if ee > 0.0:
        t = ((px - ax) * ex + (py - ay) * ey) / ee
        if t < 0.0:
            t = 0.0
        elif t > 1.0:
            t = 1.0
    dx = px - (ax + t * ex)
    dy = py - (ay + t * ey)
    return math.sqrt(dx * dx + dy * dy)


@njit(cache=True, nogil=True)
def fence_clearance(px, py, zones) -> float:
    """Signed clearance (m) of the point (px, py) to the fence ``zones`` (FenceZones): > 0 inside,
    < 0 outside, +inf without zones (module docstring)."""
    vertices, starts, poly_inclusion = zones.vertices, zones.starts, zones.poly_inclusion
    circles, circle_inclusion = zones.circles, zones.circle_inclusion
    out = math.inf
    for p in range(starts.shape[0] - 1):
        i0, i1 = starts[p], starts[p + 1]
        inside = False
        dmin = math.inf
        j = i1 - 1
        for i in range(i0, i1):
            ax, ay = vertices[j, 0], vertices[j, 1]
            bx, by = vertices[i, 0], vertices[i, 1]
            if (ay > py) != (by > py):  # the edge crosses the horizontal line through p
                xc = ax + (py - ay) * (bx - ax) / (by - ay)
                if px < xc:
                    inside = not inside
            d = _segment_distance(ax, ay, bx, by, px, py)
            if d < dmin:
                dmin = d
            j = i
        s = dmin if inside == poly_inclusion[p] else -dmin
        if s < out:
            out = s
    for k in range(circles.shape[0]):
        dx, dy = px - circles[k, 0], py - circles[k, 1]
        d = math.sqrt(dx * dx + dy * dy)
        s = circles[k, 2] - d if circle_inclusion[k] else d - circles[k, 2]
        if s < out:
            out = s
    return out


@njit(cache=True, nogil=True)
def fence_clearances(xs, ys, zones, out) -> None:
    """``out[i] = fence_clearance(xs[i], ys[i], zones)`` for (n,) arrays."""
    for i in range(xs.shape[0]):
        out[i] = fence_clearance(xs[i], ys[i], zones)


@njit(cache=True, nogil=True, parallel=True)
def check_inside_fence(xy, seg_len, zones, margin, out_ok):
    """For every path of ``xy`` (C, S + 1, 2) with sub-step lengths ``seg_len`` (C, S): True in
    ``out_ok`` (C,) when (clearance(a) + clearance(b) - L) / 2 >= ``margin`` on every sub-step a-b of
    length L, so that the whole continuous path is inside the fence ``zones`` by ``margin`` (module
    docstring). Without zones every path passes."""
    c, s1, _ = xy.shape
    ok_out = out_ok  # bound before prange (writes through a bundle are dropped there)
    for ci in prange(c):
        ok = True
        ca = fence_clearance(xy[ci, 0, 0], xy[ci, 0, 1], zones)
        for k in range(s1 - 1):
            cb = fence_clearance(xy[ci, k + 1, 0], xy[ci, k + 1, 1], zones)
            if 0.5 * (ca + cb - seg_len[ci, k]) < margin:
                ok = False
                break
            ca = cb
        ok_out[ci] = ok


class FenceError(ValueError):
    """A zone that cannot be a fence (fewer than 3 vertices, a radius <= 0, a value not finite)."""


class FenceZones(NamedTuple):
    """A fence in the map frame, as the kernels take it (module docstring for the arrays).

    Build it with :meth:`from_shapes`; an empty fence (no zone) lets every path through."""

    vertices: np.ndarray
    starts: np.ndarray
    poly_inclusion: np.ndarray
    circles: np.ndarray
    circle_inclusion: np.ndarray

    @classmethod
    def from_shapes(
        cls,
        polygons: Iterable[tuple[bool, Sequence[Sequence[float]]]] = (),
        circles: Iterable[tuple[bool, float, float, float]] = (),
    ) -> FenceZones:
        """``polygons``: (inclusion, [(x, y), ...] with at least 3 vertices, m); ``circles``:
        (inclusion, centre x, centre y, radius > 0). Raises :class:`FenceError` on a zone that
        cannot be one."""
        verts: list[np.ndarray] = []
        starts = [0]
        pin: list[bool] = []
        for k, (inclusion, pts) in enumerate(polygons):
            a = np.asarray(pts, dtype=np.float64).reshape(-1, 2) if len(pts) else np.empty((0, 2))
            if a.shape[0] < 3:
                raise FenceError(f"polygon {k}: needs at least 3 vertices, got {a.shape[0]}")
            if not np.isfinite(a).all():
                raise FenceError(f"polygon {k}: a vertex is not finite")
            verts.append(a)
            starts.append(starts[-1] + a.shape[0])
            pin.append(bool(inclusion))
        circ: list[tuple[float, float, float]] = []
        cin: list[bool] = []
        for k, (inclusion, cx, cy, r) in enumerate(circles):
            if not (math.isfinite(cx) and math.isfinite(cy) and math.isfinite(r)):
                raise FenceError(f"circle {k}: centre or radius not finite")
            if r <= 0.0:
                raise FenceError(f"circle {k}: radius must be > 0 m, got {r}")
            circ.append((float(cx), float(cy), float(r)))
            cin.append(bool(inclusion))
        return cls(
            np.ascontiguousarray(np.concatenate(verts) if verts else np.empty((0, 2))),
            np.asarray(starts, dtype=np.int64),
            np.asarray(pin, dtype=np.bool_),
            np.ascontiguousarray(np.asarray(circ, dtype=np.float64).reshape(-1, 3)),
            np.asarray(cin, dtype=np.bool_),
        )

    @property
    def n_polygons(self) -> int:
        return int(self.starts.shape[0] - 1)

    @property
    def n_circles(self) -> int:
        return int(self.circles.shape[0])

    @property
    def empty(self) -> bool:
        return self.n_polygons == 0 and self.n_circles == 0

    def polygon(self, p: int) -> np.ndarray:
        """(n, 2) vertices of polygon ``p``."""
        return self.vertices[self.starts[p] : self.starts[p + 1]]

    def clearance(self, x: float, y: float) -> float:
        """Signed clearance (m) of the point (x, y): > 0 inside the fence."""
        return float(fence_clearance(float(x), float(y), self))

    def clearances(self, xy: np.ndarray) -> np.ndarray:
        """Signed clearances (n,) of the points ``xy`` (n, 2)."""
        a = np.ascontiguousarray(np.asarray(xy, dtype=np.float64).reshape(-1, 2))
        out = np.empty(a.shape[0])
        fence_clearances(np.ascontiguousarray(a[:, 0]), np.ascontiguousarray(a[:, 1]), self, out)
        return out

    def paths_inside(self, xy: np.ndarray, seg_len: np.ndarray, margin: float) -> np.ndarray:
        """(C,) bool: the continuous paths ``xy`` (C, S + 1, 2), sub-step lengths ``seg_len``
        (C, S), stay inside by ``margin`` m (:func:`check_inside_fence`)."""
        out = np.empty(xy.shape[0], dtype=np.bool_)
        check_inside_fence(xy, seg_len, self, float(margin), out)
        return out

    def outlines(self, circle_points: int = 64) -> list[tuple[bool, np.ndarray]]:
        """Every zone as (inclusion, (n, 2) closed outline, m): the polygons' vertices and the
        circles sampled at ``circle_points`` points; for drawing."""
        out: list[tuple[bool, np.ndarray]] = []
        for p in range(self.n_polygons):
            out.append((bool(self.poly_inclusion[p]), self.polygon(p).copy()))
        a = np.linspace(0.0, 2.0 * math.pi, circle_points, endpoint=False)
        for k in range(self.n_circles):
            cx, cy, r = self.circles[k]
            out.append((bool(self.circle_inclusion[k]), np.column_stack([cx + r * np.cos(a), cy + r * np.sin(a)])))
        return out

    def same_as(self, other: FenceZones | None) -> bool:
        """The same zones (bit for bit)."""
        if other is None:
            return False
        return all(np.array_equal(a, b) for a, b in zip(self, other))


EMPTY = FenceZones.from_shapes()
