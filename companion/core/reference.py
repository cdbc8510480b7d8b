"""The slow, obviously correct twin of every compiled kernel: the same signatures (the same
bundles), the same results bit for bit.

There is one twin per kernel, and it serves twice. tests/test_kernels.py compares every kernel
against it on random and degenerate inputs, bit for bit; and ``BoundaryFollower(params, seed,
backend="numpy")`` runs the same estimator and planner drivers on these functions instead of
:mod:`companion.core.kernels`, which ``companion bench`` times side by side (tests/test_reference.py
checks that both backends choose the same setpoints). They are written for clarity, vectorised
with numpy where that is natural and per-particle Python where the algorithm is sequential
(extending a polyline); where the kernel's result depends on the order of its additions (the
sums over particles), the twin adds in the same order.
"""

from __future__ import annotations

import math

import numpy as np

from companion.core import kernels as _k
from companion.core import vehicle
from companion.core.kinematics import advance

DIST_QUANTILE, DIST_MIN_MEAN, DIST_ABS_MEAN = _k.DIST_QUANTILE, _k.DIST_MIN_MEAN, _k.DIST_ABS_MEAN
_MASK = (1 << 64) - 1
_GOLDEN, _MIX1, _MIX2 = 0x9E3779B97F4A7C15, 0xBF58476D1CE4E5B9, 0x94D049BB133111EB
_NORMAL_STREAM = 1 << 40


def _splitmix(z: int) -> int:
    z = (z + _GOLDEN) & _MASK
    z = ((z ^ (z >> 30)) * _MIX1) & _MASK
    z = ((z ^ (z >> 27)) * _MIX2) & _MASK
    return z ^ (z >> 31)


def rand_bits(key, i: int, k: int) -> int:
    return _splitmix((_splitmix(int(key) ^ _splitmix(i)) + k) & _MASK)


def _unit(z: int) -> float:
    return float((z >> 11) + 1) * (1.0 / 9007199254740992.0)


def rand_uniform(key, i: int, k: int) -> float:
    return _unit(rand_bits(key, i, k))


_ZIG_K = [int(v) for v in _k._ZIG_K]
_ZIG_W = [float(v) for v in _k._ZIG_W]
_ZIG_F = [float(v) for v in _k._ZIG_F]
_MANTISSA = (1 << 52) - 1


def rand_normal(key, i: int, k: int) -> float:
    """The ziggurat of ``kernels.rand_normal``, draw for draw."""
    z = rand_bits(key, i, _NORMAL_STREAM + k)
    state = z
    while True:
        layer, negative, mag = z & 0xFF, (z >> 8) & 1, (z >> 9) & _MANTISSA
        x = mag * _ZIG_W[layer]
        x = -x if negative else x
        if mag < _ZIG_K[layer]:
            return x
        if layer == 0:  # the tail beyond r
            while True:
                state = (state + _GOLDEN) & _MASK
                xx = -math.log(_unit(_splitmix(state))) / _k._ZIG_R
                state = (state + _GOLDEN) & _MASK
                yy = -math.log(_unit(_splitmix(state)))
                if yy + yy > xx * xx:
                    return -(_k._ZIG_R + xx) if negative else _k._ZIG_R + xx
        state = (state + _GOLDEN) & _MASK
        if _ZIG_F[layer] + (_ZIG_F[layer - 1] - _ZIG_F[layer]) * _unit(_splitmix(state)) < math.exp(-0.5 * x * x):
            return x
        state = (state + _GOLDEN) & _MASK
        z = _splitmix(state)


def wrap(a):
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def _arc_chord(kappa, heading, ds):
    half = 0.5 * kappa * ds
    length = ds * (1.0 - half * half / 6.0) if abs(half) < 1e-6 else 2.0 * math.sin(half) / kappa
    return length * math.cos(heading + half), length * math.sin(heading + half)


def nearest_on_polyline(xs, ys, qx, qy):
    """kernels.nearest_on_polyline: (squared distance, segment, fraction) of one polyline."""
    d2, j, t = nearest_many(xs[None, :], ys[None, :], qx, qy)
    return float(d2[0]), int(j[0]), float(t[0])


def nearest_many(px: np.ndarray, py: np.ndarray, qx, qy):
    """Nearest point of every polyline (rows) to one point: squared distance, segment, fraction."""
    ax, ay = px[:, :-1], py[:, :-1]
    ex, ey = px[:, 1:] - ax, py[:, 1:] - ay
    wx, wy = qx - ax, qy - ay
    ee = ex * ex + ey * ey
    with np.errstate(invalid="ignore", divide="ignore"):
        t = np.where(ee > 0.0, np.clip((wx * ex + wy * ey) / np.where(ee > 0.0, ee, 1.0), 0.0, 1.0), 0.0)
    dx, dy = wx - t * ex, wy - t * ey
    d2 = dx * dx + dy * dy
    j = np.argmin(d2, axis=1)  # first minimum, like the kernel's strict "<"
    rows = np.arange(px.shape[0])
    return d2[rows, j], j, t[rows, j]


def _walk_forward(hyp, i, start, key, ctr, fp):
    px, py, ph, pk = hyp
    kappa_step = fp.kappa_sd * math.sqrt(fp.d_step)
    kappa_max, d_step = fp.kappa_max, fp.d_step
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


def _walk_backward(hyp, i, start, key, ctr, fp):
    px, py, ph, pk = hyp
    kappa_step = fp.kappa_sd * math.sqrt(fp.d_step)
    kappa_max, d_step = fp.kappa_max, fp.d_step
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


def init_hypotheses(hyp, at, fp, key, max_tries, tried):
    """Same draws as kernels.init_hypotheses, one particle at a time."""
    px, py, ph, pk = hyp
    n, m = px.shape
    h = m // 2
    for i in range(n):
        ctr = 0
        for attempt in range(max_tries):
            d_lo = max(at.d_meas - fp.delta, 1e-3)
            d = d_lo + (at.d_meas + fp.delta - d_lo) * rand_uniform(key, i, ctr)
            a = math.pi * rand_uniform(key, i, ctr + 1)
            alpha = -a if at.side > 0 else a
            ux, uy = math.cos(at.theta + alpha), math.sin(at.theta + alpha)
            lo = max(-fp.kappa_max, -1.0 / d)
            kc = lo + (fp.kappa_max - lo) * rand_uniform(key, i, ctr + 2)
            ctr += 3
            px[i, h], py[i, h] = at.sx + d * ux, at.sy + d * uy
            ph[i, h] = math.atan2(-fp.gamma_trans * ux, fp.gamma_trans * uy)
            pk[i, h] = fp.gamma_trans * kc
            ctr = _walk_forward(hyp, i, h, key, ctr, fp)
            ctr = _walk_backward(hyp, i, h, key, ctr, fp)
            d2, _, _ = nearest_many(px[i : i + 1], py[i : i + 1], at.sx, at.sy)
            tried[i] = attempt + 1
            if d2[0] >= (d * (1.0 - 1e-9)) ** 2:
                break


def update_hypotheses(hyp, at, fp, key, out, scratch=None):
    """kernels.update_hypotheses (``scratch`` is the kernel's working memory, not needed here)."""
    px, py, ph, pk = hyp
    n, m = px.shape
    h = m // 2
    d2, j, t = nearest_many(px, py, at.sx, at.sy)
    j = j.copy()
    out.shifted[:] = (j > h) | (j < h - 1)
    for i in np.flatnonzero(j > h):  # moved forward: drop behind, extend ahead
        k = int(j[i] - h)
        for arr in hyp:
            arr[i, : m - k] = arr[i, k:].copy()
        _walk_forward(hyp, int(i), m - k - 1, key, 0, fp)
        j[i] -= k
    for i in np.flatnonzero(j < h - 1):  # moved backward
        k = int(h - 1 - j[i])
        for arr in hyp:
            arr[i, k:] = arr[i, : m - k].copy()
        _walk_backward(hyp, int(i), k, key, 0, fp)
        j[i] += k
    rows = np.arange(n)
    qx = px[rows, j] + t * (px[rows, j + 1] - px[rows, j])
    qy = py[rows, j] + t * (py[rows, j + 1] - py[rows, j])
    rx, ry = qx - at.sx, qy - at.sy
    d = np.sqrt(d2)
    cross = math.cos(at.theta) * ry - math.sin(at.theta) * rx
    est_side = np.where(cross > 0.0, -1, 1)
    out.d[:] = d
    out.kappa[:] = pk[rows, j]
    out.qx[:], out.qy[:] = qx, qy
    out.seg[:], out.frac[:] = j, t
    out.valid[:] = (np.abs(d - at.d_meas) <= fp.delta) & (est_side == at.side)


def resample_hypotheses(hyp, states, src, fresh_ahead, fp, key):
    m = hyp.px.shape[1]
    kappa_step = fp.kappa_sd * math.sqrt(fp.d_step)
    moved = np.flatnonzero(src != np.arange(src.size))
    for arr in (*hyp, states.d, states.kappa, states.qx, states.qy, states.seg, states.frac):
        arr[moved] = arr[src[moved]]
    if fresh_ahead:
        for i in moved:
            start = int(states.seg[i]) + 1
            if start < m - 1:
                kap = hyp.pk[i, start] + kappa_step * rand_normal(key, int(i), 0)
                hyp.pk[i, start] = min(max(kap, -fp.kappa_max), fp.kappa_max)
                _walk_forward(hyp, int(i), start, key, 1, fp)


def systematic_counts(cdf, u, out_counts):
    n = cdf.shape[0]
    positions = (u + np.arange(n)) / n
    out_counts[:] = np.bincount(np.searchsorted(cdf, positions, side="right").clip(0, n - 1), minlength=n)


def _in_order_sum(x) -> float:
    """Sum in index order, as the kernels' loops add (``np.sum`` adds pairwise)."""
    x = np.asarray(x, dtype=np.float64)
    return float(np.cumsum(x)[-1])


def likelihood_cdf(valid, d, d_meas, sigma, out_cdf) -> float:
    r = (d - d_meas) / sigma
    # math.exp, the C library's, as the kernel calls (numpy's vectorised exp may differ in the last bit)
    w = np.array([math.exp(-0.5 * (x * x)) if ok else 0.0 for x, ok in zip(r.tolist(), valid.tolist())])
    total = _in_order_sum(w)
    out_cdf[:] = np.cumsum(w / total) if total > 0.0 else w
    return total


def systematic_sources(cdf, u, out_src, counts=None) -> int:
    n = cdf.shape[0]
    counts = np.empty(n, dtype=np.int64)
    systematic_counts(cdf, u, counts)
    out_src[:] = np.arange(n)
    empty = np.flatnonzero(counts == 0)
    out_src[empty] = np.repeat(np.arange(n), np.maximum(counts - 1, 0))
    return int(empty.size)


def _bearing_vectors(qx, qy, sx, sy, theta):
    hx, hy = math.cos(theta), math.sin(theta)
    rx, ry = qx - sx, qy - sy
    r = np.sqrt(rx * rx + ry * ry)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(r > 0.0, (rx * hx + ry * hy) / r, hx), np.where(r > 0.0, (ry * hx - rx * hy) / r, -hy)


def _pseudo_angle(x, y):
    a = np.abs(x) + np.abs(y)
    with np.errstate(invalid="ignore", divide="ignore"):
        q = np.where(a > 0.0, y / a, 0.0)
    return np.where(x >= 0.0, q, np.where(y >= 0.0, (1.0 - q) + 1.0, -(1.0 + q) - 1.0))


def particle_summary(states, sx, sy, theta, out, scratch=None):
    d, kappa, qx, qy = states.d, states.kappa, states.qx, states.qy
    n = d.shape[0]
    bc, bs = _bearing_vectors(qx, qy, sx, sy, theta)
    c, s = _in_order_sum(bc) / n, _in_order_sum(bs) / n
    mean = math.atan2(s, c)
    mc, ms = math.cos(mean), math.sin(mean)
    x, y = bc * mc + bs * ms, bs * mc - bc * ms
    p = _pseudo_angle(x, y)
    out[0], out[1] = mean, math.hypot(c, s)
    lo, hi = np.argmin(p), np.argmax(p)  # the first extreme, as the kernel's strict comparisons
    out[2], out[3] = math.atan2(y[lo], x[lo]), math.atan2(y[hi], x[hi])
    for k, v in ((4, d), (6, kappa)):
        m = _in_order_sum(v) / n
        out[k], out[k + 1] = m, math.sqrt(_in_order_sum((v - m) * (v - m)) / n)
    out[8], out[9] = _in_order_sum(qx) / n, _in_order_sum(qy) / n


def _substep_length(pv, nv, a, h, v_max):
    """The trapezoid of the sub-step's speed, split where it saturates."""
    if a < 0.0 and pv + a * h < 0.0:
        return 0.5 * pv * pv / -a
    if a > 0.0 and pv + a * h > v_max:
        t1 = (v_max - pv) / a
        return 0.5 * (pv + v_max) * t1 + v_max * (h - t1)
    return 0.5 * (pv + nv) * h if (pv + nv) > 0.0 else 0.0


def rollout(start, acc, yaw, h, v_max, out):
    """Exact rollout with the scalar closed form of companion.core.kinematics, candidate by candidate."""
    c, s = acc.shape
    for ci in range(c):
        px_, py_, pt, pv = start
        out.xy[ci, 0] = px_, py_
        out.v[ci, 0], out.theta[ci, 0] = pv, pt
        for k in range(s):
            a = acc[ci, k]
            nx, ny, nt, nv = advance(px_, py_, pt, pv, a, yaw[ci, k], h, v_max)
            out.seg_len[ci, k] = _substep_length(pv, nv, a, h, v_max)
            px_, py_, pt, pv = nx, ny, nt, nv
            out.xy[ci, k + 1] = px_, py_
            out.v[ci, k + 1], out.theta[ci, k + 1] = pv, pt


def rollout_rows(start, acc, yaw, row, h, v_max, out):
    """Rollout of candidate ci with the yaw rates yaw[row[ci]]."""
    rollout(start, acc, yaw[row], h, v_max, out)


def rollout_model(start, model, plan, m, speeds, out, out_uw):
    """The vehicle model's rollout, candidate by candidate and period by period through
    ``vehicle.respond_fine`` (the step the SITL takes). With ``compensate``: the speed axis
    alone first (it does not depend on the yaw), then each period's desired rate bounded and
    divided by the yaw gain at the mean speed of the fine steps it acts on."""
    u_v, w_des, row, compensate = plan
    c_n, s_n = u_v.shape
    n_fine = s_n * m
    for ci in range(c_n):
        # from this fine step on every speed command acting is 0: at rest there, nothing moves
        moving = [j + 1 for j in range(model.speed_delay) if start.qv[j] != 0.0]
        moving += [(k + 1) * m + model.speed_delay for k in range(s_n) if u_v[ci, k] != 0.0]
        quiet = max(moving, default=0)
        if compensate:
            speeds = [float(start.s[vehicle.V])]
            v, r = start.s[vehicle.V], start.s[vehicle.R]
            for n in range(n_fine):
                if n >= quiet and v == 0.0 and r == 0.0:
                    speeds.append(0.0)
                    continue
                uv = start.qv[n] if n < model.speed_delay else u_v[ci, (n - model.speed_delay) // m]
                v, r = vehicle.speed_step(model, v, r, uv)
                speeds.append(v)
            for k in range(s_n):
                a = k * m + model.yaw_delay
                if a >= n_fine:
                    vm = speeds[n_fine]
                else:
                    b = min(a + m, n_fine)
                    acc = 0.0
                    for i in range(a, b):
                        acc += 0.5 * (speeds[i] + speeds[i + 1])
                    vm = acc / (b - a)
                g = vehicle.yaw_gain(model, vm)
                bd = vehicle.yaw_bound(model, vm)
                wd = min(max(w_des[row[ci], k], -bd), bd)
                u = wd / g if g > 1e-9 else 0.0
                out_uw[ci, k] = min(max(u, -model.yaw_cmd_max), model.yaw_cmd_max)
        else:
            out_uw[ci] = w_des[row[ci]]
        st = start.s.copy()
        qv, qw = start.qv.copy(), start.qw.copy()
        out.xy[ci, 0] = st[0], st[1]
        out.v[ci, 0], out.theta[ci, 0] = st[vehicle.V], st[vehicle.THETA]
        fine = np.empty((m, 10))
        zero = np.zeros((m, 2))
        for k in range(s_n):
            if k * m >= quiet and st[vehicle.V] == 0.0 and st[vehicle.R] == 0.0:  # at rest for good
                out.xy[ci, k + 1] = out.xy[ci, k]
                out.v[ci, k + 1], out.theta[ci, k + 1] = 0.0, out.theta[ci, k]
                out.seg_len[ci, k] = 0.0
                continue
            vehicle.respond_fine(model, st, (qv, qw), (u_v[ci, k], out_uw[ci, k]), zero, fine)
            out.xy[ci, k + 1] = st[0], st[1]
            out.v[ci, k + 1], out.theta[ci, k + 1] = st[vehicle.V], st[vehicle.THETA]
            length = 0.0
            for i in range(m):
                length += fine[i, 7]
            out.seg_len[ci, k] = length


def filter_profiles(raw, last, k, out):
    """First-order filter along each yaw-rate profile, column by column."""
    w = np.full(raw.shape[0], float(last))
    for j in range(raw.shape[1]):
        w += (raw[:, j] - w) * k
        out[:, j] = w


def check_safe_union(xy, seg_len, disks, out_safe):
    """Every sub-step inside at least one disk (the bound (|a - c| + |b - c| + L) / 2 <= r)."""
    ra = np.hypot(xy[:, :-1, 0, None] - disks.x, xy[:, :-1, 1, None] - disks.y)  # (C, S, D)
    rb = np.hypot(xy[:, 1:, 0, None] - disks.x, xy[:, 1:, 1, None] - disks.y)
    inside = 0.5 * (ra + rb + seg_len[:, :, None]) <= disks.r
    out_safe[:] = np.all(np.any(inside, axis=2), axis=1)


def check_safe_inward(xy, seg_len, disks, out_safe):
    """Also safe: inside one disk at every sub-step and ending no farther from its centre."""
    ra = np.hypot(xy[:, :-1, 0, None] - disks.x, xy[:, :-1, 1, None] - disks.y)  # (C, S, D)
    rb = np.hypot(xy[:, 1:, 0, None] - disks.x, xy[:, 1:, 1, None] - disks.y)
    within = np.all(0.5 * (ra + rb + seg_len[:, :, None]) <= disks.r, axis=1)  # (C, D)
    inward = rb[:, -1] <= ra[:, 0]
    out_safe[:] = out_safe | np.any(within & inward, axis=1)


def check_convergence(xy, geom, out_conv, out_maxd):
    out_maxd[:] = np.all(np.hypot(xy[:, :, 0] - geom.cx, xy[:, :, 1] - geom.cy) <= geom.d_max, axis=1)
    inside = (xy[:, :, 0] - geom.sx) * geom.tx + (xy[:, :, 1] - geom.sy) * geom.ty >= geom.d_dec
    entered = np.cumsum(inside, axis=1) > 0
    out_conv[:] = inside[:, -1] & ~np.any(entered & ~inside, axis=1)


def _in_kernel_order(e, weight):
    """The weighted mean over particles of e (K, N) as the kernel adds it: per block of
    ``_BLOCK`` particles eight interleaved partial sums (``kernels._lane_sum``), then the lanes
    and the block's tail in order, then the blocks in order, divided by the particle count."""
    k_count, n = e.shape
    acc = np.zeros(k_count)
    for i0 in range(0, n, _k._BLOCK):
        x = e[:, i0 : i0 + _k._BLOCK]
        body = x.shape[1] - x.shape[1] % _k._LANES
        # cumsum adds in order along its axis: each lane's partial sum, term by term
        part = np.cumsum(x[:, :body].reshape(k_count, -1, _k._LANES), axis=1)[:, -1] if body else None
        block = np.zeros(k_count)
        for lane in range(_k._LANES if body else 0):
            block = block + part[:, lane]
        for q in range(body, x.shape[1]):
            block = block + x[:, q]
        acc = acc + block
    return acc / int(weight.sum())


def prepare_queries(hyp, ox, oy, prep, out_bounds):
    """The kernel's layout: float32 points relative to the origin, transposed per block of
    particles (the last block padded with zero-length segments at the origin), r0 and the
    weights; the bounds with the kernel's order of additions."""
    px, py, seg0, frac0, weight = hyp
    f4, bl = np.float32, _k._BLOCK
    n, m = px.shape
    blocks = -(-n // bl)
    pad = blocks * bl - n
    for arr, src in ((prep.vx, px - ox), (prep.vy, py - oy)):
        full = np.concatenate([src.astype(f4), np.zeros((pad, m), f4)])  # (blocks * B, M)
        arr[:blocks] = full.reshape(blocks, bl, m).transpose(0, 2, 1)
    vx, vy = prep.vx[:blocks], prep.vy[:blocks]
    r0 = np.concatenate([seg0 + frac0, np.zeros(pad)])
    wf = np.concatenate([weight.astype(np.float64), np.zeros(pad)])
    prep.r0[:blocks], prep.wf[:blocks] = r0.reshape(blocks, bl), wf.reshape(blocks, bl)
    out_bounds[0] = float(np.abs(np.concatenate([vx.ravel(), vy.ravel()])).max())
    # per block of particles in index order, then the blocks in order
    parts = [_in_order_sum((weight * (seg0 + frac0))[i0 : i0 + bl]) for i0 in range(0, n, bl)]
    out_bounds[1] = _in_order_sum(parts) / int(weight.sum())


def _unlaid(arr, n):
    """(blocks, X, B) -> (n, X): the particles back along the first axis."""
    return arr.transpose(0, 2, 1).reshape(-1, arr.shape[1])[:n]


def boundary_queries(prep, d_step, q, out_c, out_e_mean, scratch=None):
    """The kernel's float32 arithmetic on the prepared layout, one query point at a time, and
    its order of additions for the mean progress: the same results bit for bit (``scratch`` is
    the kernel's working memory, not needed here)."""
    n, bl = prep.n, _k._BLOCK
    blocks = -(-n // bl)
    qx, qy, ox, oy = q
    f4 = np.float32
    vx, vy = _unlaid(prep.vx[:blocks], n), _unlaid(prep.vy[:blocks], n)
    ax, ay = vx[:, :-1], vy[:, :-1]
    ex, ey = vx[:, 1:] - ax, vy[:, 1:] - ay  # float32, as the kernel's edges
    ee = ex * ex + ey * ey
    with np.errstate(divide="ignore"):
        inv = np.where(ee > 0, f4(1.0) / ee, f4(0.0))
    r0 = prep.r0[:blocks].reshape(-1)[:n]
    weight = prep.wf[:blocks].reshape(-1)[:n]
    rows = np.arange(n)
    e = np.empty((qx.shape[0], n))
    for k in range(qx.shape[0]):
        wx, wy = f4(qx[k] - ox) - ax, f4(qy[k] - oy) - ay
        t = np.minimum(np.maximum((wx * ex + wy * ey) * inv, f4(0.0)), f4(1.0))
        dx, dy = wx - t * ex, wy - t * ey
        d2 = dx * dx + dy * dy
        j = np.argmin(d2, axis=1)  # first minimum, like the kernel's strict "<" (NaN-free input)
        out_c[k] = np.sqrt(d2[rows, j])
        e[k] = weight * ((j.astype(f4) + t[rows, j] - r0) * d_step)
    out_e_mean[:] = _in_kernel_order(e, weight)


def query_statistics(c, weight, stat, out_dist):
    mode, kq, d_des = stat
    c = c.astype(np.float64)  # as the kernel: float32 distances, float64 statistics
    n = int(weight.sum())
    if mode == DIST_QUANTILE:
        full = np.repeat(c, weight, axis=1)
        out_dist[:] = np.partition(full, kq, axis=1)[:, kq]
    else:  # the sums in index order, as the kernel adds them
        term = np.minimum(c, d_des) if mode == DIST_MIN_MEAN else np.abs(c - d_des)
        out_dist[:] = np.cumsum(weight * term, axis=1)[:, -1] / n


# --- the geofence (companion.core.fence) -----------------------------------------------------


def _segment_distance(ax, ay, bx, by, px, py):
    """Distance from p to the segment a-b: project, clip the projection to the segment."""
    ex, ey = bx - ax, by - ay
    ee = ex * ex + ey * ey
    t = 0.0
    if ee > 0.0:
        t = min(max(((px - ax) * ex + (py - ay) * ey) / ee, 0.0), 1.0)
    dx, dy = px - (ax + t * ex), py - (ay + t * ey)
    return math.sqrt(dx * dx + dy * dy)


def _inside_polygon(poly, px, py):
    """Even-odd rule: count the edges a horizontal ray from p to +x crosses."""
    inside = False
    for i in range(len(poly)):
        ax, ay = float(poly[i - 1][0]), float(poly[i - 1][1])
        bx, by = float(poly[i][0]), float(poly[i][1])
        if (ay > py) != (by > py) and px < ax + (py - ay) * (bx - ax) / (by - ay):
            inside = not inside
    return inside


def fence_clearance(px, py, zones):
    """The smallest zone term: inside an inclusion zone or outside an exclusion zone, + the
    distance to its edge, otherwise -; +inf without zones."""
    px, py = float(px), float(py)
    terms = []
    for p in range(len(zones.starts) - 1):
        poly = zones.vertices[zones.starts[p] : zones.starts[p + 1]]
        d = min(
            _segment_distance(
                float(poly[i - 1][0]), float(poly[i - 1][1]), float(poly[i][0]), float(poly[i][1]), px, py
            )
            for i in range(len(poly))
        )
        terms.append(d if _inside_polygon(poly, px, py) == bool(zones.poly_inclusion[p]) else -d)
    for k in range(len(zones.circles)):
        cx, cy, r = (float(v) for v in zones.circles[k])
        dx, dy = px - cx, py - cy
        d = math.sqrt(dx * dx + dy * dy)
        terms.append(r - d if zones.circle_inclusion[k] else d - r)
    return min(terms, default=math.inf)


def fence_clearances(xs, ys, zones, out):
    for i in range(len(xs)):
        out[i] = fence_clearance(xs[i], ys[i], zones)


def check_inside_fence(xy, seg_len, zones, margin, out_ok):
    """Every sub-step a-b (length L) of each path has (clearance(a) + clearance(b) - L) / 2 >= margin."""
    for ci in range(xy.shape[0]):
        c = [fence_clearance(p[0], p[1], zones) for p in xy[ci]]
        out_ok[ci] = all(0.5 * (c[k] + c[k + 1] - seg_len[ci, k]) >= margin for k in range(len(c) - 1))
