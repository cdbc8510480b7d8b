"""Compiled kernels of the estimator and planner, over plain C-contiguous arrays.

Calling convention (pynndescent style): every kernel takes typed arrays and scalars and writes
into preallocated outputs; nothing here allocates per particle, reads a clock, or touches global
random state. Randomness comes from a counter-based generator (SplitMix64) keyed by a 64-bit key
that the caller draws from its injected ``numpy.random.Generator``: the draw for particle ``i``,
number ``k`` is a pure function of ``(key, i, k)``, so results do not depend on thread scheduling.

Boundary hypotheses (structure of arrays, ``N`` particles, ``M = 2 H + 1`` points each):

    px, py : (N, M) float64  points of the polyline, map frame, m
    ph     : (N, M) float64  tangent heading at each point, rad
    pk     : (N, M) float64  signed curvature of the arc from point m to m+1, rad/m
                             (+ bends left when walking in increasing index)

Every polyline is oriented along the desired travel direction, so arc position grows with the
index and the progress e_i of eq. (4) is a difference of arc positions. Consecutive points are
joined by circular arcs of length ``d_step`` (the stored points are exact arc end points); the
distance queries use the chords between them.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from companion.kinematics import advance

_U64 = np.uint64
_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_MIX1 = np.uint64(0xBF58476D1CE4E5B9)
_MIX2 = np.uint64(0x94D049BB133111EB)
_TWO_PI = 2.0 * math.pi
_NORMAL_STREAM = 1 << 40  # counter offset of the normal draws
_CHUNKS = 64  # particle chunks of a parallel loop: enough to balance two cores, few scratch allocations


# ---------------------------------------------------------------------------------------------
# random numbers


@njit(cache=True, inline="always")
def _splitmix(z: np.uint64) -> np.uint64:
    z = z + _GOLDEN
    z = (z ^ (z >> _U64(30))) * _MIX1
    z = (z ^ (z >> _U64(27))) * _MIX2
    return z ^ (z >> _U64(31))


@njit(cache=True, inline="always")
def rand_uniform(key: np.uint64, i: int, k: int) -> float:
    """Uniform in (0, 1], a pure function of (key, i, k)."""
    z = _splitmix(_splitmix(key ^ _splitmix(_U64(i))) + _U64(k))
    return ((z >> _U64(11)) + _U64(1)) * (1.0 / 9007199254740992.0)


@njit(cache=True, inline="always")
def rand_normal(key: np.uint64, i: int, k: int) -> float:
    """Standard normal (Box-Muller) from a stream of uniforms separate from ``rand_uniform``'s."""
    u1 = rand_uniform(key, i, _NORMAL_STREAM + 2 * k)
    u2 = rand_uniform(key, i, _NORMAL_STREAM + 2 * k + 1)
    return math.sqrt(-2.0 * math.log(u1)) * math.cos(_TWO_PI * u2)


# ---------------------------------------------------------------------------------------------
# geometry


@njit(cache=True, inline="always")
def wrap(a: float) -> float:
    """Angle wrapped to [-pi, pi)."""
    return (a + math.pi) % _TWO_PI - math.pi


@njit(cache=True, inline="always")
def _arc_chord(kappa: float, heading: float, ds: float) -> tuple[float, float]:
    """Displacement along an arc of length ``ds`` and curvature ``kappa`` starting at ``heading``."""
    half = 0.5 * kappa * ds
    if abs(half) < 1e-6:
        length = ds * (1.0 - half * half / 6.0)
    else:
        length = 2.0 * math.sin(half) / kappa
    return length * math.cos(heading + half), length * math.sin(heading + half)


@njit(cache=True, nogil=True, inline="always")
def nearest_on_polyline_buf(xs, ys, qx, qy, d2buf, tbuf) -> tuple[float, int, float]:
    """:func:`nearest_on_polyline` with caller-provided scratch (``d2buf``, ``tbuf``: at least
    len(xs) - 1 floats each), so a loop over particles allocates nothing.

    Two passes: every segment's squared distance and fraction (branch-free, vectorised), then the
    first minimum. Same arithmetic and tie rule as the one-pass form.
    """
    m1 = xs.shape[0] - 1
    for j in range(m1):
        ax = xs[j]
        ay = ys[j]
        ex = xs[j + 1] - ax
        ey = ys[j + 1] - ay
        wx = qx - ax
        wy = qy - ay
        ee = ex * ex + ey * ey
        t = min(max((wx * ex + wy * ey) / ee, 0.0), 1.0) if ee > 0.0 else 0.0
        dx = wx - t * ex
        dy = wy - t * ey
        d2buf[j] = dx * dx + dy * dy
        tbuf[j] = t
    best = np.inf
    best_j = 0
    for j in range(m1):
        if d2buf[j] < best:
            best = d2buf[j]
            best_j = j
    return best, best_j, tbuf[best_j]


@njit(cache=True, nogil=True)
def nearest_on_polyline(xs: np.ndarray, ys: np.ndarray, qx: float, qy: float) -> tuple[float, int, float]:
    """Squared distance from (qx, qy) to the polyline, its segment index and fraction in [0, 1].

    Exact brute force over all segments; a zero-length segment is treated as its point. Ties go
    to the lowest index. A NaN query gives an infinite distance.
    """
    m1 = max(xs.shape[0] - 1, 1)
    return nearest_on_polyline_buf(xs, ys, qx, qy, np.empty(m1), np.zeros(m1))


# ---------------------------------------------------------------------------------------------
# boundary hypotheses: generation and extension


@njit(cache=True, nogil=True)
def _walk_forward(px, py, ph, pk, i, start, key, ctr, kappa_step, kappa_max, d_step):
    """Regenerate points start+1 .. M-1 of particle i from point ``start`` by the curvature random walk.

    Returns the updated draw counter.
    """
    m = px.shape[1]
    for k in range(start, m - 1):
        dx, dy = _arc_chord(pk[i, k], ph[i, k], d_step)
        px[i, k + 1] = px[i, k] + dx
        py[i, k + 1] = py[i, k] + dy
        ph[i, k + 1] = ph[i, k] + pk[i, k] * d_step
        kap = pk[i, k] + kappa_step * rand_normal(key, i, ctr)
        ctr += 1
        pk[i, k + 1] = min(max(kap, -kappa_max), kappa_max)
    return ctr


@njit(cache=True, nogil=True)
def _walk_backward(px, py, ph, pk, i, start, key, ctr, kappa_step, kappa_max, d_step):
    """Regenerate points start-1 .. 0 of particle i walking backward from point ``start``."""
    for k in range(start, 0, -1):
        kap = pk[i, k] + kappa_step * rand_normal(key, i, ctr)
        ctr += 1
        kap = min(max(kap, -kappa_max), kappa_max)
        pk[i, k - 1] = kap
        ph[i, k - 1] = ph[i, k] - kap * d_step
        dx, dy = _arc_chord(kap, ph[i, k - 1], d_step)
        px[i, k - 1] = px[i, k] - dx
        py[i, k - 1] = py[i, k] - dy
    return ctr


@njit(cache=True, parallel=True, nogil=True)
def init_hypotheses(
    px, py, ph, pk, sx, sy, theta, d_meas, side, delta, gamma_trans, kappa_max, kappa_sd, d_step, key, max_tries, tried
):
    """Draw every hypothesis from the first measurement (section III-A, initialisation).

    d_est ~ U[d_meas - delta, d_meas + delta] (kept > 1e-3), alpha ~ U on the measured side
    (right: (-pi, 0), left: (0, pi)), curvature at the nearest point ~ U on the values for which
    that point can be the nearest (convexity > -1/d_est), then the random walk both ways. A draw
    whose polyline comes nearer to the vehicle than d_est elsewhere is redrawn, up to
    ``max_tries`` times. ``tried`` (N,) int64 receives the number of draws used.
    """
    n, m = px.shape
    h = m // 2
    kappa_step = kappa_sd * math.sqrt(d_step)
    for i in prange(n):
        ctr = 0
        for attempt in range(max_tries):
            d_lo = max(d_meas - delta, 1e-3)
            d = d_lo + (d_meas + delta - d_lo) * rand_uniform(key, i, ctr)
            ctr += 1
            a = math.pi * rand_uniform(key, i, ctr)
            ctr += 1
            alpha = -a if side > 0 else a
            ux = math.cos(theta + alpha)
            uy = math.sin(theta + alpha)
            qx = sx + d * ux
            qy = sy + d * uy
            # convexity kappa_c = gamma_trans * kappa > -1/d: the boundary may not wrap around the vehicle
            lo = max(-kappa_max, -1.0 / d)
            kc = lo + (kappa_max - lo) * rand_uniform(key, i, ctr)
            ctr += 1
            px[i, h] = qx
            py[i, h] = qy
            ph[i, h] = math.atan2(-gamma_trans * ux, gamma_trans * uy)  # t = gamma (u_y, -u_x)
            pk[i, h] = gamma_trans * kc
            ctr = _walk_forward(px, py, ph, pk, i, h, key, ctr, kappa_step, kappa_max, d_step)
            ctr = _walk_backward(px, py, ph, pk, i, h, key, ctr, kappa_step, kappa_max, d_step)
            d2, _, _ = nearest_on_polyline(px[i], py[i], sx, sy)
            tried[i] = attempt + 1
            if d2 >= (d * (1.0 - 1e-9)) ** 2:
                break


@njit(cache=True, parallel=True, nogil=True)
def update_hypotheses(
    px, py, ph, pk, sx, sy, theta, d_meas, side, delta, kappa_max, kappa_sd, d_step, key,
    out_d, out_alpha, out_kappa, out_qx, out_qy, out_seg, out_frac, out_valid, out_shifted,
):
    """Measurement update of every hypothesis at the new vehicle position (section III-A).

    For each particle: nearest point of its polyline to (sx, sy); shift the polyline so that the
    nearest segment is one of the two around the centre point, extending with fresh random
    curvature on the side it moved toward (it always covers +-d_hor); then derive
    x_s = [alpha, d, kappa] and check it against (d_meas, side). Writes the per-particle outputs:
    distance, bearing relative to the heading, curvature, nearest point, segment index, fraction,
    validity (1 valid, 0 rejected) and whether the polyline was shifted and extended (1), which
    makes it differ from any copy it had.
    """
    n, m = px.shape
    h = m // 2
    kappa_step = kappa_sd * math.sqrt(d_step)
    hx = math.cos(theta)
    hy = math.sin(theta)
    chunks = min(_CHUNKS, n)
    for ch in prange(chunks):
        d2buf = np.empty(m - 1)
        tbuf = np.empty(m - 1)
        for i in range(ch * n // chunks, (ch + 1) * n // chunks):
            d2, j, t = nearest_on_polyline_buf(px[i], py[i], sx, sy, d2buf, tbuf)
            ctr = 0
            out_shifted[i] = 1 if (j > h or j < h - 1) else 0
            if j > h:
                k = j - h
                for q in range(m - k):
                    px[i, q] = px[i, q + k]
                    py[i, q] = py[i, q + k]
                    ph[i, q] = ph[i, q + k]
                    pk[i, q] = pk[i, q + k]
                ctr = _walk_forward(px, py, ph, pk, i, m - k - 1, key, ctr, kappa_step, kappa_max, d_step)
                j -= k
            elif j < h - 1:
                k = h - 1 - j
                for q in range(m - 1, k - 1, -1):
                    px[i, q] = px[i, q - k]
                    py[i, q] = py[i, q - k]
                    ph[i, q] = ph[i, q - k]
                    pk[i, q] = pk[i, q - k]
                ctr = _walk_backward(px, py, ph, pk, i, k, key, ctr, kappa_step, kappa_max, d_step)
                j += k
            qx = px[i, j] + t * (px[i, j + 1] - px[i, j])
            qy = py[i, j] + t * (py[i, j + 1] - py[i, j])
            rx = qx - sx
            ry = qy - sy
            d = math.sqrt(d2)
            cross = hx * ry - hy * rx
            est_side = -1 if cross > 0.0 else 1
            out_d[i] = d
            out_alpha[i] = wrap(math.atan2(ry, rx) - theta)
            out_kappa[i] = pk[i, j]
            out_qx[i] = qx
            out_qy[i] = qy
            out_seg[i] = j
            out_frac[i] = t
            out_valid[i] = 1 if (abs(d - d_meas) <= delta and est_side == side) else 0


@njit(cache=True, parallel=True, nogil=True)
def resample_hypotheses(px, py, ph, pk, seg, frac, src, fresh_ahead, kappa_max, kappa_sd, d_step, key):
    """Replace particle i by a copy of particle src[i] wherever src[i] != i.

    ``src`` must map every rejected particle to a surviving one (survivors map to themselves), so
    copies read rows that are never written in this call. With ``fresh_ahead`` the copy gets
    fresh random boundary beyond the end of its nearest segment.
    """
    n, m = px.shape
    kappa_step = kappa_sd * math.sqrt(d_step)
    for i in prange(n):
        s = src[i]
        if s == i:
            continue
        for q in range(m):
            px[i, q] = px[s, q]
            py[i, q] = py[s, q]
            ph[i, q] = ph[s, q]
            pk[i, q] = pk[s, q]
        seg[i] = seg[s]
        frac[i] = frac[s]
        if fresh_ahead:
            start = seg[i] + 1
            if start < m - 1:
                kap = pk[i, start] + kappa_step * rand_normal(key, i, 0)
                pk[i, start] = min(max(kap, -kappa_max), kappa_max)
                _walk_forward(px, py, ph, pk, i, start, key, 1, kappa_step, kappa_max, d_step)


@njit(cache=True, nogil=True)
def systematic_counts(cdf, u, out_counts):
    """How many of the N systematic positions (u + k) / N, k = 0..N-1, fall in each slot of the
    cumulative weights ``cdf`` (N,): slot i takes the positions p with cdf[i-1] <= p < cdf[i]
    (the last slot also those beyond the end). One merge of two sorted sequences, the same
    counts as ``bincount(searchsorted(cdf, positions, "right").clip(0, N - 1))``.
    """
    n = cdf.shape[0]
    out_counts[:] = 0
    j = 0
    for k in range(n):
        pos = (u + k) / n
        while j < n and cdf[j] <= pos:
            j += 1
        out_counts[min(j, n - 1)] += 1


# ---------------------------------------------------------------------------------------------
# planner


@njit(cache=True, parallel=True, nogil=True)
def rollout(x, y, theta, v, acc, yaw, h, v_max, out_xy, out_len, out_v, out_th):
    """Roll out every candidate's control sequence exactly (eq. 1).

    acc, yaw : (C, S) controls held over sub-steps of ``h`` seconds.
    out_xy   : (C, S+1, 2) positions, out_xy[:, 0] = start.
    out_len  : (C, S) path length travelled in each sub-step (speed is monotone within it).
    out_v, out_th : (C, S+1) speed and heading.
    """
    c, s = acc.shape
    for ci in prange(c):
        px_, py_, pt, pv = x, y, theta, v
        out_xy[ci, 0, 0] = px_
        out_xy[ci, 0, 1] = py_
        out_v[ci, 0] = pv
        out_th[ci, 0] = pt
        for k in range(s):
            nx, ny, nt, nv = advance(px_, py_, pt, pv, acc[ci, k], yaw[ci, k], h, v_max)
            # speed is linear (then constant) within a sub-step, so the length is its trapezoid,
            # split where it saturates; (v0 + v1) / 2 * h bounds it from above in every case
            out_len[ci, k] = 0.5 * (pv + nv) * h if (pv + nv) > 0.0 else 0.0
            if acc[ci, k] < 0.0 and pv + acc[ci, k] * h < 0.0:
                out_len[ci, k] = 0.5 * pv * pv / -acc[ci, k]
            elif acc[ci, k] > 0.0 and pv + acc[ci, k] * h > v_max:
                t1 = (v_max - pv) / acc[ci, k]
                out_len[ci, k] = 0.5 * (pv + v_max) * t1 + v_max * (h - t1)
            px_, py_, pt, pv = nx, ny, nt, nv
            out_xy[ci, k + 1, 0] = px_
            out_xy[ci, k + 1, 1] = py_
            out_v[ci, k + 1] = pv
            out_th[ci, k + 1] = pt


@njit(cache=True, nogil=True)
def check_constraints(xy, seg_len, sx, sy, safe_radius, tx, ty, d_dec, cx, cy, d_max, out_safe, out_conv, out_maxd):
    """Constraints of section III-B on every candidate path.

    Safety: every point of the continuous path lies in the disk of ``safe_radius`` around
    (sx, sy). Between samples a and b the path (length L) stays within
    (|a - s| + |b - s| + L) / 2 of s, so that bound is checked per sub-step.
    Convergence: from the first sample that enters the tightened half-disk
    {(p - s) . t >= d_dec} on, every sample stays in it, and the last (at rest) is in it.
    Maximum distance: |p - c| <= d_max at every sample (plus half a sub-step length).
    Writes boolean results per candidate.
    """
    c, s1, _ = xy.shape
    for ci in range(c):
        safe = True
        maxd = True
        r_prev = math.hypot(xy[ci, 0, 0] - sx, xy[ci, 0, 1] - sy)
        for k in range(s1 - 1):
            r_next = math.hypot(xy[ci, k + 1, 0] - sx, xy[ci, k + 1, 1] - sy)
            if 0.5 * (r_prev + r_next + seg_len[ci, k]) > safe_radius:
                safe = False
                break
            r_prev = r_next
        if safe:
            for k in range(s1):
                if math.hypot(xy[ci, k, 0] - cx, xy[ci, k, 1] - cy) > d_max:
                    maxd = False
                    break
        entered = False
        conv = True
        for k in range(s1):
            inside = (xy[ci, k, 0] - sx) * tx + (xy[ci, k, 1] - sy) * ty >= d_dec
            if inside:
                entered = True
            elif entered:
                conv = False
                break
        if not entered:
            conv = False
        out_safe[ci] = safe
        out_conv[ci] = conv
        out_maxd[ci] = maxd


@njit(cache=True, parallel=True, nogil=True)
def boundary_queries(px, py, seg0, frac0, d_step, qx, qy, out_c, out_e):
    """Distance c_i(p) and progress e_i(p) of eq. (4) for every query point and particle.

    qx, qy : (K,) query points (distinct planned positions).
    out_c  : (K, N) distance from each query point to each particle's polyline, m.
    out_e  : (K, N) arc advance of the nearest point along each particle's polyline relative to
             its current nearest point (seg0 + frac0), m.

    Exact brute force over every segment (same result as ``nearest_on_polyline`` per pair), laid
    out so the innermost loop runs over the query points of one segment: branch-free, contiguous,
    and vectorised by LLVM. Particles are split into chunks over the threads.
    """
    n, m = px.shape
    k_count = qx.shape[0]
    chunks = min(_CHUNKS, n)
    for ch in prange(chunks):
        best = np.empty(k_count)
        best_r = np.empty(k_count)
        for i in range(ch * n // chunks, (ch + 1) * n // chunks):
            best[:] = np.inf
            best_r[:] = 0.0
            for j in range(m - 1):
                ax = px[i, j]
                ay = py[i, j]
                ex = px[i, j + 1] - ax
                ey = py[i, j + 1] - ay
                ee = ex * ex + ey * ey
                inv = 1.0 / ee if ee > 0.0 else 0.0
                for k in range(k_count):
                    wx = qx[k] - ax
                    wy = qy[k] - ay
                    t = min(max((wx * ex + wy * ey) * inv, 0.0), 1.0)
                    dx = wx - t * ex
                    dy = wy - t * ey
                    d2 = dx * dx + dy * dy
                    if d2 < best[k]:
                        best[k] = d2
                        best_r[k] = j + t
            r0 = seg0[i] + frac0[i]
            for k in range(k_count):
                out_c[k, i] = math.sqrt(best[k])
                out_e[k, i] = (best_r[k] - r0) * d_step


@njit(cache=True, nogil=True)
def select_kth_row(row: np.ndarray, kth: int, scratch: np.ndarray) -> float:
    """The kth smallest of ``row`` (unchanged), exactly, in about one pass for small kth.

    A stride sample of the row gives a threshold that is very likely above the kth smallest;
    the values below it (a few times kth of them) go to ``scratch`` and are selected there. If
    the threshold was too low, fall back to selecting over a full copy.
    """
    n = row.shape[0]
    stride = 8
    m = (n + stride - 1) // stride
    if n < 256 or kth * 4 > n:
        scratch[:n] = row
        return select_kth(scratch[:n], kth)
    sample = np.empty(m)
    for q in range(m):
        sample[q] = row[q * stride]
    # a sample rank of about 1.5x the expected one plus a margin keeps the fallback rare
    rank = min(m - 1, int(1.5 * (kth + 1) / stride) + 8)
    threshold = select_kth(sample, rank)
    count = 0
    for q in range(n):  # branch-free: every value is written, only those below advance the count
        v = row[q]
        scratch[count] = v
        count += 1 if v <= threshold else 0
    if count > kth:
        return select_kth(scratch[:count], kth)
    scratch[:n] = row
    return select_kth(scratch[:n], kth)


@njit(cache=True, nogil=True)
def select_kth(a: np.ndarray, kth: int) -> float:
    """The kth smallest (0-based) of ``a``, reordering ``a`` in place (Hoare quickselect with a
    median-of-three pivot; numba's np.partition is several times slower). NaN-free input."""
    lo = 0
    hi = a.shape[0] - 1
    while hi > lo:
        mid = (lo + hi) >> 1
        # median of three to a[mid]
        if a[mid] < a[lo]:
            a[mid], a[lo] = a[lo], a[mid]
        if a[hi] < a[lo]:
            a[hi], a[lo] = a[lo], a[hi]
        if a[hi] < a[mid]:
            a[hi], a[mid] = a[mid], a[hi]
        pivot = a[mid]
        i = lo
        j = hi
        while i <= j:
            while a[i] < pivot:
                i += 1
            while pivot < a[j]:
                j -= 1
            if i <= j:
                a[i], a[j] = a[j], a[i]
                i += 1
                j -= 1
        if kth <= j:
            hi = j
        elif kth >= i:
            lo = i
        else:
            return a[kth]
    return a[kth]


DIST_QUANTILE = 0  # modes of query_statistics' distance statistic
DIST_MIN_MEAN = 1
DIST_ABS_MEAN = 2


@njit(cache=True, parallel=True, nogil=True)
def query_statistics(c, e, weight, mode, kq, d_des, out_e_mean, out_dist):
    """Per query point, over particles given as distinct hypotheses with multiplicities: the mean
    progress, and one distance statistic for eq. (4) or its variants:

    mode DIST_QUANTILE : the kq-th smallest distance, counting multiplicity (0-based);
    mode DIST_MIN_MEAN : mean of min(c, d_des) (the paper's term);
    mode DIST_ABS_MEAN : mean of |c - d_des|.

    c, e   : (K, U) distance and progress per query point and distinct hypothesis.
    weight : (U,) int64 multiplicities; their sum is the particle count N.
    """
    k_count, u = c.shape
    n = 0
    for q in range(u):
        n += weight[q]
    for k in prange(k_count):
        es = 0.0
        for q in range(u):
            es += weight[q] * e[k, q]
        out_e_mean[k] = es / n
        if mode == DIST_QUANTILE:
            if n == u:  # every hypothesis distinct: plain selection
                out_dist[k] = select_kth_row(c[k], kq, np.empty(u))
            else:
                order = np.argsort(c[k])
                acc = 0
                val = c[k, order[u - 1]]
                for q in range(u):
                    acc += weight[order[q]]
                    if acc > kq:
                        val = c[k, order[q]]
                        break
                out_dist[k] = val
        else:
            acc = 0.0
            for q in range(u):
                acc += weight[q] * (min(c[k, q], d_des) if mode == DIST_MIN_MEAN else abs(c[k, q] - d_des))
            out_dist[k] = acc / n
