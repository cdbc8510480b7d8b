"""Obstacles of the simulated world: closed curves with exact nearest point, arc length and curvature.

Calling convention. Map frame: x east, y north, metres. Every obstacle is a closed curve oriented
counter-clockwise (the interior on the left), parametrised by arc length ``arc`` in
[0, perimeter). Signed curvature is positive where the boundary is convex (it bends left when
traversed CCW) and negative in concave stretches. ``nearest(x, y)`` returns the nearest boundary
point ``(qx, qy)``, the distance (>= 0, also for points inside) and its arc position.

Shapes:

- :class:`Circle`: arc 0 at the east-most point.
- :class:`RoundedPolygon`: straight edges joined by circular arcs of one ``corner_radius``; convex
  corners are rounded from inside (the arc's centre is inside), concave ones from outside (a
  fillet). Vertices may come in either order; they are made CCW keeping the first vertex first.
  Arc 0 is the middle of the straight part of the edge from the first vertex to the next (CCW).
  Nearest point: exact, per line segment and per arc (numba kernel).
- :class:`ClosedSpline`: the closed periodic cubic spline through ``points`` with chord-length
  parameters (C2). Arc 0 is the first point. Arc length by 8-point Gauss-Legendre on pieces of
  about 5 cm; nearest point: a rigorous branch-and-bound over the pieces (chord distance minus a
  bound on how far the curve leaves the chord) followed by safeguarded Newton on the spline
  parameter, so the result is the global nearest point to ~1e-12 m.

Because every shape is tangent-continuous, the vector from the nearest point to the query is along
the normal, so its side of the tangent tells inside from outside (``contains``). The kernels are in
:mod:`sim.geometry_kernels`; the obstacle files that describe the shapes are :mod:`sim.obstacles`'.
A shape that breaks a geometric rule raises :class:`ObstacleError` (``field``, ``rule``).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from protocols.errors import FieldError
from sim.geometry_kernels import (
    GL_W,
    GL_X,
    TWO_PI,
    first_self_intersection,
    polygon_eval,
    polygon_eval_many,
    polygon_nearest,
    polygon_nearest_many,
    spline_eval,
    spline_eval_many,
    spline_length,
    spline_nearest,
    spline_nearest_many,
)

_SPLINE_PIECE = 0.05  # m, target length of the spline's sampling pieces
_KAPPA_LIMIT = 1.0e4  # rad/m, above this the spline is treated as having a cusp (infinite curvature)


class ObstacleError(FieldError):
    """An obstacle file or shape broke a rule; ``field`` is dotted (``shape.radius``)."""


def _signed_area(P: np.ndarray) -> float:
    x, y = P[:, 0], P[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y))


class Obstacle:
    """A closed CCW boundary curve. Subclasses: Circle, RoundedPolygon, ClosedSpline."""

    perimeter: float  # m
    kind: str  # "circle" | "polygon" | "spline"
    max_abs_curvature: float  # rad/m

    # subclasses implement _nearest (scalar, with inside flag), _nearest_many_into, _eval, _eval_many
    def _nearest(self, x: float, y: float) -> tuple[float, float, float, float, bool]:
        raise NotImplementedError

    def _nearest_many(self, pts: np.ndarray):
        raise NotImplementedError

    def _eval(self, arc: float) -> tuple[float, float, float, float, float]:
        raise NotImplementedError

    def _eval_many(self, arcs: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def nearest(self, x: float, y: float) -> tuple[float, float, float, float]:
        """(qx, qy, distance, arc) of the nearest boundary point; distance >= 0 (also inside)."""
        qx, qy, d, s, _ = self._nearest(float(x), float(y))
        return qx, qy, d, s

    def nearest_many(self, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """pts (N,2) -> q (N,2) nearest points, dist (N,), arc (N,)."""
        q, d, s, _ = self._nearest_many(pts)
        return q, d, s

    def contains_many(self, pts: np.ndarray) -> np.ndarray:
        """pts (N,2) -> (N,) bool, strictly inside."""
        _, d, _, inside = self._nearest_many(pts)
        return inside & (d > 0.0)

    def contains(self, x: float, y: float) -> bool:
        """True when (x, y) is strictly inside the obstacle."""
        _, _, d, _, inside = self._nearest(float(x), float(y))
        return bool(inside and d > 0.0)

    def _wrap(self, arc: float) -> float:
        s = float(arc) % self.perimeter
        return 0.0 if s >= self.perimeter else s

    def point_at(self, arc: float) -> tuple[float, float]:
        x, y, _, _, _ = self._eval(self._wrap(arc))
        return x, y

    def tangent_at(self, arc: float) -> tuple[float, float]:
        """Unit tangent in the CCW direction."""
        _, _, tx, ty, _ = self._eval(self._wrap(arc))
        return tx, ty

    def curvature_at(self, arc: float) -> float:
        """Signed curvature (rad/m), > 0 where convex."""
        return self._eval(self._wrap(arc))[4]

    def frames_at(self, arcs: np.ndarray) -> np.ndarray:
        """arcs (N,) -> (N,5) columns x, y, tx, ty, kappa."""
        s = np.mod(np.asarray(arcs, dtype=np.float64).ravel(), self.perimeter)
        s[s >= self.perimeter] = 0.0
        return self._eval_many(np.ascontiguousarray(s))

    def polyline(self, ds: float = 0.05) -> np.ndarray:
        """(M,2) closed loop sampled every <= ds of arc, CCW, first point (arc 0) not repeated."""
        n = max(8, int(math.ceil(self.perimeter / ds)))
        return self.frames_at(np.arange(n) * (self.perimeter / n))[:, :2].copy()

    def to_dict(self) -> dict[str, Any]:
        raise NotImplementedError

    def __repr__(self) -> str:
        return f"{type(self).__name__}(perimeter={self.perimeter:.3f})"


class Circle(Obstacle):
    """Circle of ``radius`` (m) around ``center`` (m); arc 0 at the east-most point."""

    kind = "circle"

    def __init__(self, center, radius: float):
        self.cx, self.cy = (float(center[0]), float(center[1]))
        self.r = float(radius)
        if not (math.isfinite(self.cx) and math.isfinite(self.cy)):
            raise ObstacleError("shape.center", "must be two finite numbers")
        if not (math.isfinite(self.r) and self.r > 0):
            raise ObstacleError("shape.radius", f"must be a finite number > 0, got {radius}")
        self.perimeter = TWO_PI * self.r
        self.max_abs_curvature = 1.0 / self.r

    def _nearest(self, x, y):
        dx, dy = x - self.cx, y - self.cy
        rho = math.hypot(dx, dy)
        if rho == 0.0:
            return self.cx + self.r, self.cy, self.r, 0.0, True
        ang = math.atan2(dy, dx) % TWO_PI
        s = self.r * ang
        if s >= self.perimeter:
            s = 0.0
        return self.cx + self.r * dx / rho, self.cy + self.r * dy / rho, abs(rho - self.r), s, rho < self.r

    def _nearest_many(self, pts):
        pts = np.asarray(pts, dtype=np.float64).reshape(-1, 2)
        dx, dy = pts[:, 0] - self.cx, pts[:, 1] - self.cy
        rho = np.hypot(dx, dy)
        safe = np.where(rho > 0.0, rho, 1.0)
        ux = np.where(rho > 0.0, dx / safe, 1.0)
        uy = np.where(rho > 0.0, dy / safe, 0.0)
        q = np.column_stack((self.cx + self.r * ux, self.cy + self.r * uy))
        s = self.r * np.mod(np.arctan2(uy, ux), TWO_PI)
        s[s >= self.perimeter] = 0.0
        return q, np.abs(rho - self.r), s, rho < self.r

    def _eval(self, arc):
        a = arc / self.r
        c, s = math.cos(a), math.sin(a)
        return self.cx + self.r * c, self.cy + self.r * s, -s, c, 1.0 / self.r

    def _eval_many(self, arcs):
        a = arcs / self.r
        c, s = np.cos(a), np.sin(a)
        return np.column_stack((self.cx + self.r * c, self.cy + self.r * s, -s, c, np.full_like(a, 1.0 / self.r)))

    def to_dict(self):
        return {"type": "circle", "center": [self.cx, self.cy], "radius": self.r}


def _check_points(P: np.ndarray, field: str, minimum: int) -> np.ndarray:
    if P.ndim != 2 or P.shape[1] != 2:
        raise ObstacleError(field, "must be a list of [x, y] pairs")
    if not np.all(np.isfinite(P)):
        raise ObstacleError(field, "coordinates must be finite numbers")
    if len(P) >= 2 and np.array_equal(P[0], P[-1]):
        P = P[:-1]  # an explicitly closed list: the last point repeats the first
    if len(P) < minimum:
        raise ObstacleError(field, f"needs at least {minimum} distinct points for a closed shape, got {len(P)}")
    step = np.linalg.norm(np.roll(P, -1, axis=0) - P, axis=1)
    scale = max(1.0, float(np.abs(P).max()))
    bad = np.flatnonzero(step <= 1e-9 * scale)
    if bad.size:
        i = int(bad[0])
        raise ObstacleError(field, f"points {i} and {(i + 1) % len(P)} coincide; consecutive points must be distinct")
    if abs(_signed_area(P)) <= 1e-12 * scale * scale:
        raise ObstacleError(field, "the points enclose no area (all collinear); the shape must be a closed curve")
    return P


class RoundedPolygon(Obstacle):
    """Polygon with every corner rounded by a circular arc of ``corner_radius`` (m).

    A corner turning by phi (CCW positive) is cut back by r * tan(|phi| / 2) along both edges; the
    tangent lengths of the two corners of each edge must fit in it. Curvature is +1/r on convex
    corners, -1/r on concave ones (fillets), 0 on the straight parts.
    """

    kind = "polygon"

    def __init__(self, vertices, corner_radius: float):
        r = float(corner_radius)
        if not (math.isfinite(r) and r > 0):
            raise ObstacleError("shape.corner_radius", f"must be a finite number > 0, got {corner_radius}")
        V = _check_points(np.asarray(vertices, dtype=np.float64), "shape.vertices", 3)
        if _signed_area(V) < 0:
            V = np.vstack((V[:1], V[:0:-1]))  # make it CCW, keep the first vertex first
        n = len(V)
        i, j = first_self_intersection(np.ascontiguousarray(V))
        if i >= 0:
            raise ObstacleError(
                "shape.vertices",
                f"the polygon is self-intersecting: edge {i}-{(i + 1) % n} meets edge {j}-{(j + 1) % n}",
            )
        E = np.roll(V, -1, axis=0) - V
        L = np.linalg.norm(E, axis=1)
        U = E / L[:, None]
        Uin = np.roll(U, 1, axis=0)  # edge arriving at vertex k
        cross = Uin[:, 0] * U[:, 1] - Uin[:, 1] * U[:, 0]
        dot = np.einsum("ij,ij->i", Uin, U)
        phi = np.arctan2(cross, dot)  # turning angle at each vertex, CCW positive
        fold = np.flatnonzero(np.abs(np.abs(phi) - math.pi) < 1e-9)
        if fold.size:
            k = int(fold[0])
            raise ObstacleError(
                "shape.vertices", f"the polygon is self-intersecting: the edges at vertex {k} fold back onto each other"
            )
        tl = r * np.tan(np.abs(phi) / 2.0)  # tangent length at each vertex
        for k in range(n):
            k1 = (k + 1) % n
            need = tl[k] + tl[k1]
            if need > L[k] * (1 + 1e-9) + 1e-12:
                raise ObstacleError(
                    "shape.corner_radius",
                    f"{r} is too large: the rounded corners at vertices {k} and {k1} need {need:.4g} m of the "
                    f"{L[k]:.4g} m edge between them (use a corner_radius <= {r * L[k] / need:.4g})",
                )
        self.vertices = V
        self.corner_radius = r
        self.turning = phi
        rows: list[list[float]] = []
        s = 0.0

        def line(a, b):
            nonlocal s
            d = b - a
            ln = float(np.hypot(*d))
            u = d / ln if ln > 0 else U[0]
            rows.append([0.0, s, ln, a[0], a[1], u[0], u[1], 0.0])
            s += ln

        def corner(k):
            nonlocal s
            if abs(phi[k]) < 1e-12:
                return
            sg = 1.0 if phi[k] > 0 else -1.0
            t1 = V[k] - tl[k] * Uin[k]
            nl = np.array([-Uin[k, 1], Uin[k, 0]])
            c = t1 + sg * r * nl
            a0 = math.atan2(t1[1] - c[1], t1[0] - c[0])
            ln = r * abs(phi[k])
            rows.append([1.0, s, ln, c[0], c[1], r, a0, sg])
            s += ln

        mid = V[0] + U[0] * (tl[0] + 0.5 * (L[0] - tl[0] - tl[1 % n]))
        line(mid, V[1 % n] - tl[1 % n] * U[0])
        for k in range(1, n + 1):
            kk = k % n
            corner(kk)
            start = V[kk] + tl[kk] * U[kk]
            end = V[(kk + 1) % n] - tl[(kk + 1) % n] * U[kk] if kk != 0 else mid
            line(start, end)
        self._seg = np.ascontiguousarray(np.array(rows, dtype=np.float64))
        self.perimeter = float(s)
        self.max_abs_curvature = 1.0 / r if np.any(np.abs(phi) >= 1e-12) else 0.0
        # Safety net: with one corner radius for all corners, a part of the boundary that pokes into
        # a corner's rounding would need a width < 2 r, which the tangent-length rule already
        # refuses; this dense check guards that argument rather than a known case.
        dense = self.polyline(min(0.05, r / 4.0, self.perimeter / 64))
        i, j = first_self_intersection(dense)
        if i >= 0:
            raise ObstacleError(
                "shape.corner_radius",
                "the rounded boundary is self-intersecting: a rounded corner reaches another edge",
            )

    def _nearest(self, x, y):
        return polygon_nearest(x, y, self._seg, self.perimeter)

    def _nearest_many(self, pts):
        pts = np.ascontiguousarray(np.asarray(pts, dtype=np.float64).reshape(-1, 2))
        n = pts.shape[0]
        q, d, s, ins = np.empty((n, 2)), np.empty(n), np.empty(n), np.empty(n, dtype=np.bool_)
        polygon_nearest_many(pts, self._seg, self.perimeter, q, d, s, ins)
        return q, d, s, ins

    def _eval(self, arc):
        return polygon_eval(arc, self._seg)

    def _eval_many(self, arcs):
        out = np.empty((arcs.shape[0], 5))
        polygon_eval_many(arcs, self._seg, out)
        return out

    def to_dict(self):
        return {"type": "polygon", "vertices": self.vertices.tolist(), "corner_radius": self.corner_radius}


def _periodic_spline(P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Coefficients (n, 8) [ax, bx, cx, dx, ay, by, cy, dy] of the closed C2 cubic spline through
    P (n, 2) with chord-length parameters; segment i is a + b u + c u^2 + d u^3, u in [0, h[i]]."""
    n = len(P)
    D = np.roll(P, -1, axis=0) - P
    h = np.linalg.norm(D, axis=1)
    hp = np.roll(h, 1)
    A = np.zeros((n, n))
    idx = np.arange(n)
    A[idx, idx] = 2.0 * (hp + h)
    A[idx, (idx - 1) % n] += hp
    A[idx, (idx + 1) % n] += h
    slope = D / h[:, None]
    rhs = 6.0 * (slope - np.roll(slope, 1, axis=0))
    Mq = np.linalg.solve(A, rhs)  # second derivatives at the points
    M1 = np.roll(Mq, -1, axis=0)
    b = slope - h[:, None] * (2.0 * Mq + M1) / 6.0
    c = Mq / 2.0
    d = (M1 - Mq) / (6.0 * h[:, None])
    coef = np.column_stack((P[:, 0], b[:, 0], c[:, 0], d[:, 0], P[:, 1], b[:, 1], c[:, 1], d[:, 1]))
    return np.ascontiguousarray(coef), h


class ClosedSpline(Obstacle):
    """Closed periodic cubic spline through ``points`` (n >= 4, either order; made CCW)."""

    kind = "spline"

    def __init__(self, points):
        P = _check_points(np.asarray(points, dtype=np.float64), "shape.points", 4)
        if _signed_area(P) < 0:
            P = np.vstack((P[:1], P[:0:-1]))
        self._build(P)
        if _signed_area(self._S) < 0:  # the spline itself may wind the other way than its points
            self._build(np.vstack((P[:1], P[:0:-1])))
        self.points = self._P
        i, j = first_self_intersection(self._S)
        if i >= 0:
            raise ObstacleError(
                "shape.points",
                f"the spline is self-intersecting (near arc {self._parc[i]:.3f} m and {self._parc[j]:.3f} m)",
            )

    def _build(self, P: np.ndarray) -> None:
        coef, h = _periodic_spline(P)
        n = len(P)
        # pieces of ~_SPLINE_PIECE m, at least 8 per segment
        seg_len = np.array([spline_length(coef, i, 0.0, h[i], GL_X, GL_W) for i in range(n)])
        m = np.maximum(8, np.ceil(seg_len / _SPLINE_PIECE)).astype(np.int64)
        pseg = np.repeat(np.arange(n), m)
        frac = np.concatenate([np.arange(k) / k for k in m])
        step = np.repeat(h / m, m)
        pua = frac * np.repeat(h, m)
        pub = pua + step
        c = coef
        S = np.column_stack(
            (
                c[pseg, 0] + pua * (c[pseg, 1] + pua * (c[pseg, 2] + pua * c[pseg, 3])),
                c[pseg, 4] + pua * (c[pseg, 5] + pua * (c[pseg, 6] + pua * c[pseg, 7])),
            )
        )
        plen = np.array([spline_length(coef, int(i), a, b, GL_X, GL_W) for i, a, b in zip(pseg, pua, pub)])
        parc = np.concatenate(([0.0], np.cumsum(plen)))
        # curve-to-chord deviation bound per piece (7 interior samples, 1.5x margin)
        S1 = np.roll(S, -1, axis=0)
        E = S1 - S
        EE = np.maximum(np.einsum("ij,ij->i", E, E), 1e-300)
        sag = np.zeros(len(pseg))
        kmax = 0.0
        vmin = np.inf
        for f in np.linspace(0.0, 1.0, 9)[:-1]:
            u = pua + f * step
            x = c[pseg, 0] + u * (c[pseg, 1] + u * (c[pseg, 2] + u * c[pseg, 3]))
            y = c[pseg, 4] + u * (c[pseg, 5] + u * (c[pseg, 6] + u * c[pseg, 7]))
            t = np.clip(((x - S[:, 0]) * E[:, 0] + (y - S[:, 1]) * E[:, 1]) / EE, 0.0, 1.0)
            sag = np.maximum(sag, np.hypot(S[:, 0] + t * E[:, 0] - x, S[:, 1] + t * E[:, 1] - y))
            dx = c[pseg, 1] + u * (2 * c[pseg, 2] + 3 * c[pseg, 3] * u)
            dy = c[pseg, 5] + u * (2 * c[pseg, 6] + 3 * c[pseg, 7] * u)
            ddx = 2 * c[pseg, 2] + 6 * c[pseg, 3] * u
            ddy = 2 * c[pseg, 6] + 6 * c[pseg, 7] * u
            sp = np.hypot(dx, dy)
            vmin = min(vmin, float(sp.min()))
            with np.errstate(divide="ignore", invalid="ignore"):
                kap = np.abs(dx * ddy - dy * ddx) / sp**3
            kmax = max(kmax, float(np.nanmax(kap)) if np.all(np.isfinite(kap)) else np.inf)
        if not (vmin > 0.0 and kmax <= _KAPPA_LIMIT):
            raise ObstacleError(
                "shape.points",
                f"curvature must be finite: the spline has a cusp (|curvature| reaches {kmax:.3g} rad/m > "
                f"{_KAPPA_LIMIT:g})",
            )
        self._P = P
        self._coef = coef
        self._S = np.ascontiguousarray(S)
        self._pseg = np.ascontiguousarray(pseg)
        self._pua = np.ascontiguousarray(pua)
        self._pub = np.ascontiguousarray(pub)
        self._parc = np.ascontiguousarray(parc)  # M + 1 entries, last = perimeter
        self._sag = np.ascontiguousarray(sag * 1.5 + 1e-12)
        self.perimeter = float(parc[-1])
        self.max_abs_curvature = kmax

    def _nearest(self, x, y):
        return spline_nearest(
            x,
            y,
            self._coef,
            self._S,
            self._pseg,
            self._pua,
            self._pub,
            self._parc,
            self._sag,
            self.perimeter,
            GL_X,
            GL_W,
        )

    def _nearest_many(self, pts):
        pts = np.ascontiguousarray(np.asarray(pts, dtype=np.float64).reshape(-1, 2))
        n = pts.shape[0]
        q, d, s, ins = np.empty((n, 2)), np.empty(n), np.empty(n), np.empty(n, dtype=np.bool_)
        spline_nearest_many(
            pts,
            self._coef,
            self._S,
            self._pseg,
            self._pua,
            self._pub,
            self._parc,
            self._sag,
            self.perimeter,
            GL_X,
            GL_W,
            q,
            d,
            s,
            ins,
        )
        return q, d, s, ins

    def _eval(self, arc):
        return spline_eval(arc, self._coef, self._pseg, self._pua, self._pub, self._parc, GL_X, GL_W)

    def _eval_many(self, arcs):
        out = np.empty((arcs.shape[0], 5))
        spline_eval_many(arcs, self._coef, self._pseg, self._pua, self._pub, self._parc, GL_X, GL_W, out)
        return out

    def to_dict(self):
        return {"type": "spline", "points": self._P.tolist()}
