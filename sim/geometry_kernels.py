"""The geometry kernels of the obstacle shapes (numba, plain arrays in, tuples out): the exact
nearest point, and position, unit tangent and signed curvature at an arc length, for a rounded
polygon (``polygon_*``: its straight edges and corner arcs as rows of a (K, 8) table) and for a
closed cubic spline (``spline_*``: its coefficients and its sampling pieces); the spline's arc
length by 8-point Gauss-Legendre; and the self-intersection test of a closed polyline. The shapes
that own these tables are in :mod:`sim.shapes`.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

TWO_PI = 2.0 * math.pi
GL_X, GL_W = np.polynomial.legendre.leggauss(8)  # 8-point Gauss-Legendre nodes and weights on [-1, 1]


@njit(cache=True)
def _wrap_2pi(a):
    return a - TWO_PI * math.floor(a / TWO_PI)


@njit(cache=True)
def polygon_nearest(px, py, seg, perimeter):
    """Nearest point on a rounded polygon. ``seg`` (K, 8) rows:
    line: [0, s0, L, ax, ay, ux, uy, 0]; arc: [1, s0, L, cx, cy, r, a0, sigma].
    Returns (qx, qy, dist, arc, inside)."""
    best = np.inf
    bqx = bqy = bs = btx = bty = 0.0
    for k in range(seg.shape[0]):
        s0 = seg[k, 1]
        L = seg[k, 2]
        if seg[k, 0] == 0.0:
            ax, ay, ux, uy = seg[k, 3], seg[k, 4], seg[k, 5], seg[k, 6]
            t = (px - ax) * ux + (py - ay) * uy
            t = min(max(t, 0.0), L)
            qx = ax + t * ux
            qy = ay + t * uy
            d2 = (px - qx) ** 2 + (py - qy) ** 2
            if d2 < best:
                best, bqx, bqy, bs, btx, bty = d2, qx, qy, s0 + t, ux, uy
        else:
            cx, cy, r, a0, sg = seg[k, 3], seg[k, 4], seg[k, 5], seg[k, 6], seg[k, 7]
            dx = px - cx
            dy = py - cy
            rho = math.sqrt(dx * dx + dy * dy)
            delta = _wrap_2pi(sg * (math.atan2(dy, dx) - a0))
            if delta * r > L:
                continue  # the arc's ends are the neighbouring lines' ends
            ang = a0 + sg * delta
            ca = math.cos(ang)
            sa = math.sin(ang)
            d2 = (rho - r) ** 2
            if d2 < best:
                best, bqx, bqy, bs, btx, bty = d2, cx + r * ca, cy + r * sa, s0 + r * delta, -sg * sa, sg * ca
    if bs >= perimeter:
        bs -= perimeter
    inside = btx * (py - bqy) - bty * (px - bqx) > 0.0
    return bqx, bqy, math.sqrt(best), bs, inside


@njit(cache=True)
def polygon_nearest_many(pts, seg, perimeter, q, dist, arc, inside):
    for i in range(pts.shape[0]):
        qx, qy, d, s, ins = polygon_nearest(pts[i, 0], pts[i, 1], seg, perimeter)
        q[i, 0] = qx
        q[i, 1] = qy
        dist[i] = d
        arc[i] = s
        inside[i] = ins


@njit(cache=True)
def polygon_eval(s, seg):
    """(x, y, tx, ty, kappa) at arc ``s`` in [0, perimeter)."""
    k = np.searchsorted(seg[:, 1], s, side="right") - 1
    k = min(max(k, 0), seg.shape[0] - 1)
    t = min(max(s - seg[k, 1], 0.0), seg[k, 2])
    if seg[k, 0] == 0.0:
        return seg[k, 3] + t * seg[k, 5], seg[k, 4] + t * seg[k, 6], seg[k, 5], seg[k, 6], 0.0
    cx, cy, r, a0, sg = seg[k, 3], seg[k, 4], seg[k, 5], seg[k, 6], seg[k, 7]
    ang = a0 + sg * t / r
    ca = math.cos(ang)
    sa = math.sin(ang)
    return cx + r * ca, cy + r * sa, -sg * sa, sg * ca, sg / r


@njit(cache=True)
def polygon_eval_many(s, seg, out):
    for i in range(s.shape[0]):
        x, y, tx, ty, kap = polygon_eval(s[i], seg)
        out[i, 0] = x
        out[i, 1] = y
        out[i, 2] = tx
        out[i, 3] = ty
        out[i, 4] = kap


@njit(cache=True)
def spline_pos(c, i, u):
    return (
        c[i, 0] + u * (c[i, 1] + u * (c[i, 2] + u * c[i, 3])),
        c[i, 4] + u * (c[i, 5] + u * (c[i, 6] + u * c[i, 7])),
    )


@njit(cache=True)
def spline_d1(c, i, u):
    return c[i, 1] + u * (2.0 * c[i, 2] + 3.0 * c[i, 3] * u), c[i, 5] + u * (2.0 * c[i, 6] + 3.0 * c[i, 7] * u)


@njit(cache=True)
def spline_d2(c, i, u):
    return 2.0 * c[i, 2] + 6.0 * c[i, 3] * u, 2.0 * c[i, 6] + 6.0 * c[i, 7] * u


@njit(cache=True)
def spline_length(c, i, ua, ub, glx, glw):
    """Arc length of spline segment ``i`` between parameters ua and ub (Gauss-Legendre)."""
    half = 0.5 * (ub - ua)
    mid = 0.5 * (ub + ua)
    acc = 0.0
    for k in range(glx.shape[0]):
        dx, dy = spline_d1(c, i, mid + half * glx[k])
        acc += glw[k] * math.sqrt(dx * dx + dy * dy)
    return acc * half


@njit(cache=True)
def spline_nearest(px, py, c, S, pseg, pua, pub, parc, sag, perimeter, glx, glw):
    """Global nearest point on a sampled spline. S (M,2) samples; piece j joins S[j] and S[j+1]
    (cyclic) and is segment pseg[j] for u in [pua[j], pub[j]]; parc[j] is the arc at S[j]; sag[j]
    bounds the distance of the curve piece from its chord. Returns (qx, qy, dist, arc, inside)."""
    M = S.shape[0]
    ub2 = np.inf
    for j in range(M):
        d2 = (S[j, 0] - px) ** 2 + (S[j, 1] - py) ** 2
        if d2 < ub2:
            ub2 = d2
    ubd = math.sqrt(ub2)
    best = np.inf
    bj = 0
    bu = 0.0
    for j in range(M):
        j1 = j + 1 if j + 1 < M else 0
        ax, ay = S[j, 0], S[j, 1]
        ex, ey = S[j1, 0] - ax, S[j1, 1] - ay
        ee = ex * ex + ey * ey
        t = ((px - ax) * ex + (py - ay) * ey) / ee if ee > 0.0 else 0.0
        t = min(max(t, 0.0), 1.0)
        dc = math.sqrt((ax + t * ex - px) ** 2 + (ay + t * ey - py) ** 2)
        if dc - sag[j] > ubd:
            continue
        i = pseg[j]
        a = pua[j]
        b = pub[j]
        # g(u) = (r(u) - p) . r'(u); a minimum inside the piece is a root with g(a) < 0 < g(b)
        xa, ya = spline_pos(c, i, a)
        dxa, dya = spline_d1(c, i, a)
        ga = (xa - px) * dxa + (ya - py) * dya
        xb, yb = spline_pos(c, i, b)
        dxb, dyb = spline_d1(c, i, b)
        gb = (xb - px) * dxb + (yb - py) * dyb
        cand_u = a
        cand_d2 = (xa - px) ** 2 + (ya - py) ** 2
        db2 = (xb - px) ** 2 + (yb - py) ** 2
        if db2 < cand_d2:
            cand_u, cand_d2 = b, db2
        if ga < 0.0 and gb > 0.0:
            lo, hi = a, b
            u = a + (b - a) * (-ga) / (gb - ga)
            for _ in range(60):
                x, y = spline_pos(c, i, u)
                dx, dy = spline_d1(c, i, u)
                ddx, ddy = spline_d2(c, i, u)
                g = (x - px) * dx + (y - py) * dy
                if g < 0.0:
                    lo = u
                else:
                    hi = u
                gp = dx * dx + dy * dy + (x - px) * ddx + (y - py) * ddy
                un = u - g / gp if gp > 0.0 else 0.5 * (lo + hi)
                if not (lo < un < hi):
                    un = 0.5 * (lo + hi)
                if abs(un - u) <= 1e-15 * (1.0 + abs(u)) or hi - lo <= 1e-15 * (1.0 + abs(u)):
                    u = un
                    break
                u = un
            x, y = spline_pos(c, i, u)
            d2 = (x - px) ** 2 + (y - py) ** 2
            if d2 < cand_d2:
                cand_u, cand_d2 = u, d2
        if cand_d2 < best:
            best, bj, bu = cand_d2, j, cand_u
    i = pseg[bj]
    qx, qy = spline_pos(c, i, bu)
    tx, ty = spline_d1(c, i, bu)
    arc = parc[bj] + spline_length(c, i, pua[bj], bu, glx, glw)
    if arc >= perimeter:
        arc -= perimeter
    inside = tx * (py - qy) - ty * (px - qx) > 0.0
    return qx, qy, math.sqrt(best), arc, inside


@njit(cache=True)
def spline_nearest_many(pts, c, S, pseg, pua, pub, parc, sag, perimeter, glx, glw, q, dist, arc, inside):
    for k in range(pts.shape[0]):
        qx, qy, d, s, ins = spline_nearest(pts[k, 0], pts[k, 1], c, S, pseg, pua, pub, parc, sag, perimeter, glx, glw)
        q[k, 0] = qx
        q[k, 1] = qy
        dist[k] = d
        arc[k] = s
        inside[k] = ins


@njit(cache=True)
def spline_eval(s, c, pseg, pua, pub, parc, glx, glw):
    """(x, y, tx, ty, kappa) at arc ``s`` in [0, perimeter); parc has the perimeter appended."""
    M = pseg.shape[0]
    j = np.searchsorted(parc, s, side="right") - 1
    j = min(max(j, 0), M - 1)
    i = pseg[j]
    a = pua[j]
    b = pub[j]
    target = s - parc[j]
    u = a + (b - a) * target / (parc[j + 1] - parc[j])
    for _ in range(30):
        f = spline_length(c, i, a, u, glx, glw) - target
        dx, dy = spline_d1(c, i, u)
        un = u - f / math.sqrt(dx * dx + dy * dy)
        un = min(max(un, a), b)
        if abs(un - u) <= 1e-15 * (1.0 + abs(u)):
            u = un
            break
        u = un
    x, y = spline_pos(c, i, u)
    dx, dy = spline_d1(c, i, u)
    ddx, ddy = spline_d2(c, i, u)
    sp = math.sqrt(dx * dx + dy * dy)
    return x, y, dx / sp, dy / sp, (dx * ddy - dy * ddx) / sp**3


@njit(cache=True)
def spline_eval_many(s, c, pseg, pua, pub, parc, glx, glw, out):
    for k in range(s.shape[0]):
        x, y, tx, ty, kap = spline_eval(s[k], c, pseg, pua, pub, parc, glx, glw)
        out[k, 0] = x
        out[k, 1] = y
        out[k, 2] = tx
        out[k, 3] = ty
        out[k, 4] = kap


@njit(cache=True)
def _orient(ax, ay, bx, by, cx, cy):
    return (bx - ax) * (cy - ay) - (by - ay) * (cx - ax)


@njit(cache=True)
def _on_seg(ax, ay, bx, by, px, py):
    return min(ax, bx) <= px <= max(ax, bx) and min(ay, by) <= py <= max(ay, by)


@njit(cache=True)
def first_self_intersection(P):
    """First pair (i, j) of non-adjacent edges of the closed loop P (M,2) that touch or cross,
    or (-1, -1). Edge i joins P[i] and P[(i+1) % M]. O(M^2) with a bounding-box reject."""
    M = P.shape[0]
    for i in range(M):
        i1 = (i + 1) % M
        ax, ay, bx, by = P[i, 0], P[i, 1], P[i1, 0], P[i1, 1]
        xmin, xmax = min(ax, bx), max(ax, bx)
        ymin, ymax = min(ay, by), max(ay, by)
        for j in range(i + 2, M):
            if i == 0 and j == M - 1:
                continue
            j1 = (j + 1) % M
            cx, cy, dx, dy = P[j, 0], P[j, 1], P[j1, 0], P[j1, 1]
            if max(cx, dx) < xmin or min(cx, dx) > xmax or max(cy, dy) < ymin or min(cy, dy) > ymax:
                continue
            o1 = _orient(ax, ay, bx, by, cx, cy)
            o2 = _orient(ax, ay, bx, by, dx, dy)
            o3 = _orient(cx, cy, dx, dy, ax, ay)
            o4 = _orient(cx, cy, dx, dy, bx, by)
            if ((o1 > 0 and o2 < 0) or (o1 < 0 and o2 > 0)) and ((o3 > 0 and o4 < 0) or (o3 < 0 and o4 > 0)):
                return i, j
            if (
                (o1 == 0 and _on_seg(ax, ay, bx, by, cx, cy))
                or (o2 == 0 and _on_seg(ax, ay, bx, by, dx, dy))
                or (o3 == 0 and _on_seg(cx, cy, dx, dy, ax, ay))
                or (o4 == 0 and _on_seg(cx, cy, dx, dy, bx, by))
            ):
                return i, j
    return -1, -1
