"""Slow, obviously correct twins of the compiled kernels (stumpy-style ``naive.py``).

Each function does the textbook thing in plain Python floats, with no shortcuts, so that the
kernels in ``companion.core.kernels`` can be checked against it.
"""

from __future__ import annotations

import math

import numpy as np


def nearest_on_polyline(xs, ys, qx, qy):
    """(squared distance, segment, fraction): project onto every segment, keep the first minimum."""
    best = (math.inf, 0, 0.0)
    for j in range(len(xs) - 1):
        ax, ay, bx, by = float(xs[j]), float(ys[j]), float(xs[j + 1]), float(ys[j + 1])
        ex, ey = bx - ax, by - ay
        ee = ex * ex + ey * ey
        t = 0.0 if ee == 0 else min(1.0, max(0.0, ((qx - ax) * ex + (qy - ay) * ey) / ee))
        px, py = ax + t * ex, ay + t * ey
        d2 = (qx - px) ** 2 + (qy - py) ** 2
        if d2 < best[0]:
            best = (d2, j, t)
    return best


def nearest_dense(xs, ys, qx, qy, per_segment=2000):
    """Distance by dense sampling of every segment (independent of the projection formula)."""
    best = math.inf
    for j in range(len(xs) - 1):
        s = np.linspace(0.0, 1.0, per_segment)
        px = xs[j] + s * (xs[j + 1] - xs[j])
        py = ys[j] + s * (ys[j + 1] - ys[j])
        best = min(best, float(np.min(np.hypot(px - qx, py - qy))))
    return best


def integrate(x, y, th, v, a, w, t, v_max, steps=20000):
    """Unicycle of eq. (1) by tiny midpoint steps with the speed clipped to [0, v_max]."""
    h = t / steps
    for _ in range(steps):
        v_mid = min(max(v + 0.5 * a * h, 0.0), v_max)
        th_mid = th + 0.5 * w * h
        x += v_mid * math.cos(th_mid) * h
        y += v_mid * math.sin(th_mid) * h
        v = min(max(v + a * h, 0.0), v_max)
        th += w * h
    return x, y, th, v


def rollout(x, y, th, v, acc, yaw, h, v_max, steps=400):
    """Positions (C, S+1, 2) of each candidate by :func:`integrate` per sub-step."""
    c, s = acc.shape
    out = np.zeros((c, s + 1, 2))
    for ci in range(c):
        px, py, pt, pv = x, y, th, v
        out[ci, 0] = px, py
        for k in range(s):
            px, py, pt, pv = integrate(px, py, pt, pv, acc[ci, k], yaw[ci, k], h, v_max, steps)
            out[ci, k + 1] = px, py
    return out


def path_inside_disk(path_fine, sx, sy, radius):
    """True when every point of a finely sampled path lies in the disk."""
    return bool(np.all(np.hypot(path_fine[:, 0] - sx, path_fine[:, 1] - sy) <= radius + 1e-12))


def boundary_queries(px, py, seg0, frac0, d_step, qxy):
    """c (K, N) and e_sum (K,) of eq. (4) by :func:`nearest_on_polyline` per particle and point."""
    k_count, n = qxy.shape[0], px.shape[0]
    c = np.zeros((k_count, n))
    e = np.zeros(k_count)
    for k in range(k_count):
        for i in range(n):
            d2, j, t = nearest_on_polyline(px[i], py[i], qxy[k, 0], qxy[k, 1])
            c[k, i] = math.sqrt(d2)
            e[k] += ((j + t) - (seg0[i] + frac0[i])) * d_step
    return c, e


def eq4_cost(c, e_sum_per_point, n, first_dv, dt_plan, gamma1, gamma2, d_des, mode, quantile):
    """Eq. (4) for one candidate: c (j_max, N) distances, e (j_max,) summed progress."""
    total = 0.0
    for j in range(c.shape[0]):
        prog = e_sum_per_point[j] / n
        if quantile is None:
            if mode == "paper":
                dist = -gamma1 * sum(min(ci, d_des) for ci in c[j]) / n
            else:
                dist = gamma1 * sum(abs(ci - d_des) for ci in c[j]) / n
        else:
            srt = sorted(c[j])
            cq = srt[min(int(quantile * (n - 1)), n - 1)]
            dist = -gamma1 * min(cq, d_des) if mode == "paper" else gamma1 * abs(cq - d_des)
        total += -prog + dist
    return total - gamma2 * first_dv / dt_plan


# --- the geofence (companion.core.fence) -----------------------------------------------------


def segment_distance(ax, ay, bx, by, px, py):
    """Distance from p to the segment a-b: project, clip the projection to the segment."""
    ex, ey = bx - ax, by - ay
    ee = ex * ex + ey * ey
    t = 0.0
    if ee > 0.0:
        t = min(max(((px - ax) * ex + (py - ay) * ey) / ee, 0.0), 1.0)
    dx, dy = px - (ax + t * ex), py - (ay + t * ey)
    return math.sqrt(dx * dx + dy * dy)


def inside_polygon(poly, px, py):
    """Even-odd rule: count the edges a horizontal ray from p to +x crosses."""
    inside = False
    n = len(poly)
    for i in range(n):
        ax, ay = float(poly[i - 1][0]), float(poly[i - 1][1])
        bx, by = float(poly[i][0]), float(poly[i][1])
        if (ay > py) != (by > py) and px < ax + (py - ay) * (bx - ax) / (by - ay):
            inside = not inside
    return inside


def fence_clearance(polygons, circles, px, py):
    """Signed clearance of p: the smallest zone term (inside an inclusion zone or outside an
    exclusion zone: + the distance to its edge; otherwise -), +inf without zones.
    polygons: [(inclusion, [(x, y), ...])]; circles: [(inclusion, cx, cy, r)]."""
    terms = []
    for inclusion, poly in polygons:
        n = len(poly)
        d = min(
            segment_distance(float(poly[i - 1][0]), float(poly[i - 1][1]), float(poly[i][0]), float(poly[i][1]), px, py)
            for i in range(n)
        )
        terms.append(d if inside_polygon(poly, px, py) == inclusion else -d)
    for inclusion, cx, cy, r in circles:
        dx, dy = px - cx, py - cy
        d = math.sqrt(dx * dx + dy * dy)
        terms.append(r - d if inclusion else d - r)
    return min(terms, default=math.inf)


def path_inside_fence(polygons, circles, path, seg_len, margin):
    """Every sub-step a-b (length L) of ``path`` (S + 1, 2) has (clearance(a) + clearance(b) - L) / 2
    >= margin."""
    c = [fence_clearance(polygons, circles, float(p[0]), float(p[1])) for p in path]
    return all(0.5 * (c[k] + c[k + 1] - seg_len[k]) >= margin for k in range(len(path) - 1))
