"""Compiled kernels of the estimator and planner, over plain C-contiguous arrays.

Calling convention (pynndescent style): every kernel takes typed arrays and scalars, grouped in
a few named bundles (the ``NamedTuple`` classes below: the hypotheses, the reading, the
filter's parameters, the particles' states, a rollout's paths, the constraint geometry...), and
writes into preallocated outputs; nothing here allocates per particle, reads a clock, or
touches global random state. ``companion.core.reference`` is the plain-numpy twin of every
kernel, with the same signatures, which the tests compare bit for bit.

A parallel kernel binds the arrays it writes to local names before its ``prange`` loop: numba
drops writes made through a named tuple's attribute inside a parallel loop (numba issues 5872,
7135), also in a helper inlined there; helpers that write through a bundle are never inlined.

Randomness comes from a counter-based generator (SplitMix64) keyed by a 64-bit key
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
from typing import NamedTuple

import numpy as np
from numba import njit, prange

from companion.core.fence import check_inside_fence  # noqa: F401  (the planner's fence check, either backend)
from companion.core.kinematics import advance_series, series
from companion.core.vehicle import rollout_model  # noqa: F401  (the vehicle model's rollout: a planner kernel)

_U64 = np.uint64
_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_MIX1 = np.uint64(0xBF58476D1CE4E5B9)
_MIX2 = np.uint64(0x94D049BB133111EB)
_TWO_PI = 2.0 * math.pi
_NORMAL_STREAM = 1 << 40  # counter offset of the normal draws
_BLOCK = 256  # particles per block of the transposed loops: their scratch stays in L1/L2


# ---------------------------------------------------------------------------------------------
# the bundles the kernels take


class Hypotheses(NamedTuple):
    """The boundary hypotheses: px, py, ph, pk (N, M) float64 (see the module docstring)."""

    px: np.ndarray
    py: np.ndarray
    ph: np.ndarray
    pk: np.ndarray


class Reading(NamedTuple):
    """Where a filter step is taken: the vehicle at (sx, sy) m heading theta rad, the reading
    d_meas m with the side of its nearest point (+1 right, -1 left: Gamma_meas)."""

    sx: float
    sy: float
    theta: float
    d_meas: float
    side: int


class FilterParams(NamedTuple):
    """The particle filter's scalar parameters: the bound delta (m) on the range error, the
    obstacle prior's curvature walk (kappa_max rad/m, kappa_sd rad/m^2 per sqrt(m), d_step m)
    and the travel direction gamma_trans (+1 ccw, -1 cw)."""

    delta: float
    kappa_max: float
    kappa_sd: float
    d_step: float
    gamma_trans: int


class ParticleStates(NamedTuple):
    """What an update derives from each hypothesis at the vehicle, all (N,): the distance d and
    curvature kappa at its nearest point (qx, qy), that point's segment seg (int64) and
    fraction frac, valid (uint8: 1 consistent with the reading) and shifted (uint8: 1 when the
    polyline was recentred and extended, so it differs from any copy it had)."""

    d: np.ndarray
    kappa: np.ndarray
    qx: np.ndarray
    qy: np.ndarray
    seg: np.ndarray
    frac: np.ndarray
    valid: np.ndarray
    shifted: np.ndarray


class NearestScratch(NamedTuple):
    """Working memory of :func:`update_hypotheses`, one slice per parallel chunk (T of them): a
    block's transposed points vx, vy (T, M, B) float64 and the nearest so far d2, j (int64), t
    (T, 2, B). Allocated once (:func:`nearest_scratch`)."""

    vx: np.ndarray
    vy: np.ndarray
    d2: np.ndarray
    j: np.ndarray
    t: np.ndarray


def nearest_scratch(m: int, chunks: int) -> NearestScratch:
    t, b = max(chunks, 1), _BLOCK
    return NearestScratch(
        np.empty((t, m, b)),
        np.empty((t, m, b)),
        np.empty((t, 2, b)),
        np.empty((t, 2, b), dtype=np.int64),
        np.empty((t, 2, b)),
    )


class Start(NamedTuple):
    """Where the rollouts start: position x, y (m), heading theta (rad), speed v (m/s)."""

    x: float
    y: float
    theta: float
    v: float


class Paths(NamedTuple):
    """Rolled-out trajectories (C candidates, S sub-steps): positions xy (C, S+1, 2), the path
    length of each sub-step seg_len (C, S), speed v and heading theta (C, S+1)."""

    xy: np.ndarray
    seg_len: np.ndarray
    v: np.ndarray
    theta: np.ndarray


def empty_paths(c: int, s: int) -> Paths:
    """Output buffers for ``c`` rollouts of ``s`` sub-steps."""
    return Paths(np.empty((c, s + 1, 2)), np.empty((c, s)), np.empty((c, s + 1)), np.empty((c, s + 1)))


class Disks(NamedTuple):
    """Disks known to be free of obstacles: centres x, y and radii r (D,), m."""

    x: np.ndarray
    y: np.ndarray
    r: np.ndarray


class Convergence(NamedTuple):
    """The geometry of the convergence and maximum-distance constraints: the vehicle at
    (sx, sy), the travel direction (tx, ty) along the dividing line, the strip d_dec, the
    estimated nearest point (cx, cy) and d_max (m)."""

    sx: float
    sy: float
    tx: float
    ty: float
    d_dec: float
    cx: float
    cy: float
    d_max: float


class Distinct(NamedTuple):
    """The distinct hypotheses the cost queries: polylines px, py (U, M), the nearest segment
    seg (int64) and fraction frac at the vehicle, and how many particles each stands for,
    weight (int64), all (U,)."""

    px: np.ndarray
    py: np.ndarray
    seg: np.ndarray
    frac: np.ndarray
    weight: np.ndarray


class Queries(NamedTuple):
    """Query points qx, qy (K,) m and the local origin (ox, oy) of their float32 arithmetic."""

    qx: np.ndarray
    qy: np.ndarray
    ox: float
    oy: float


class DistanceStatistic(NamedTuple):
    """Which distance statistic eq. (4) takes over the particles: mode (DIST_QUANTILE,
    DIST_MIN_MEAN or DIST_ABS_MEAN), kq the quantile's rank (0-based; unused by the means),
    d_des (m)."""

    mode: int
    kq: int
    d_des: float


class PreparedHypotheses(NamedTuple):
    """The distinct hypotheses laid out once per period for the boundary queries
    (:func:`prepare_queries`), in blocks of B particles (the last one padded with zero-length
    segments at the origin): the points relative to the query origin, transposed (particles
    along the last axis), vx, vy (blocks, M, B) float32; each particle's current arc position
    seg + frac, r0, and multiplicity, wf, (blocks, B) float64; and how many
    particles are laid out, n. The arrays have the planner's capacity; ``n`` says what is used.
    (The segments are derived from the points again by every query call, into its scratch:
    storing them too would more than double what each call reads, at 100,000 particles from
    main memory.)"""

    vx: np.ndarray
    vy: np.ndarray
    r0: np.ndarray
    wf: np.ndarray
    n: int


class QueryScratch(NamedTuple):
    """Working memory of :func:`boundary_queries`, one slice per chunk of blocks (T chunks, run in
    parallel): the block's segments, edge vectors and 1 / |edge|^2 (0 for a zero-length one),
    seg (T, 3, M-1, B) float32, the nearest so far, best and best_r (T, 2 K B) float32 (viewed
    (2, K, B); K the most query points per call), the block's progress terms e (T, B) float64;
    and per block the progress partial sums e_part (blocks, K) float64. Allocated once
    (:func:`query_buffers`)."""

    seg: np.ndarray
    best: np.ndarray
    best_r: np.ndarray
    e: np.ndarray
    e_part: np.ndarray


class LazyCosts(NamedTuple):
    """One period's lazy evaluation of eq. (4) (companion.core.scoring.CostEvaluator's state,
    shared with it and updated in place): the distinct positions ux, uy (K,) m; each candidate's
    positions rows (C, J) int64; the speed reward (C,) (subtracted); the progress weight pw (C,)
    (empty: every weight 1); per position its value -P + D, known (bool), the lower bound on D,
    D and P (K,); which candidates are scored (C,) bool."""

    ux: np.ndarray
    uy: np.ndarray
    rows: np.ndarray
    reward: np.ndarray
    pw: np.ndarray
    value: np.ndarray
    known: np.ndarray
    lower: np.ndarray
    dterm: np.ndarray
    prog: np.ndarray
    scored: np.ndarray


class LazyTerms(NamedTuple):
    """The numbers eq. (4)'s terms and bounds use: gamma1, d_des, paper (1: the distance term
    is -gamma1 min(s, d_des), 0: gamma1 |s - d_des|; the means use their own sign), d_floor
    (the least distance term), eps (the queries' rounding, m), p_max (the progress ceiling),
    d_step, the margin of a rounded cost sum, and the queries' origin (ox, oy), the vehicle."""

    gamma1: float
    d_des: float
    paper: int
    d_floor: float
    eps: float
    p_max: float
    d_step: float
    sum_margin: float
    ox: float
    oy: float


class LazyQueries(NamedTuple):
    """What the lazy loop's boundary queries take: the period's layout ``prep``
    (PreparedHypotheses), the distinct hypotheses' multiplicities ``weight`` (U,) int64, the
    distance statistic ``stat`` (DistanceStatistic), the outputs out_c (QUERY_ROWS, >= U)
    float32, out_e and out_dist (QUERY_ROWS,), and the queries' ``scratch`` (QueryScratch)."""

    prep: PreparedHypotheses
    weight: np.ndarray
    stat: DistanceStatistic
    out_c: np.ndarray
    out_e: np.ndarray
    out_dist: np.ndarray
    scratch: QueryScratch


def query_buffers(n: int, m: int, k: int, chunks: int) -> tuple[PreparedHypotheses, QueryScratch]:
    """The layout and the scratch for up to ``n`` hypotheses of ``m`` points and ``k`` query
    points per call, in ``chunks`` parallel chunks (numba's thread pool size: one per thread)."""
    t, b = max(chunks, 1), _BLOCK
    blocks = max((n + _BLOCK - 1) // _BLOCK, 1)
    prep = PreparedHypotheses(
        np.zeros((blocks, m, b), np.float32),
        np.zeros((blocks, m, b), np.float32),
        np.zeros((blocks, b)),
        np.zeros((blocks, b)),
        0,
    )
    scratch = QueryScratch(
        np.empty((t, 3, max(m - 1, 1), b), np.float32),
        np.empty((t, 2 * k * b), np.float32),
        np.empty((t, 2 * k * b), np.float32),
        np.empty((t, b)),
        np.empty((blocks, k)),
    )
    return prep, scratch


# ---------------------------------------------------------------------------------------------
# random numbers


@njit(cache=True, inline="always")
def _splitmix(z: np.uint64) -> np.uint64:
    z = z + _GOLDEN
    z = (z ^ (z >> _U64(30))) * _MIX1
    z = (z ^ (z >> _U64(27))) * _MIX2
    return z ^ (z >> _U64(31))


@njit(cache=True, inline="always")
def rand_bits(key: np.uint64, i: int, k: int) -> np.uint64:
    """64 random bits, a pure function of (key, i, k)."""
    return _splitmix(_splitmix(key ^ _splitmix(_U64(i))) + _U64(k))


@njit(cache=True, inline="always")
def _unit(z: np.uint64) -> float:
    """The top 53 bits of ``z`` as a uniform in (0, 1]."""
    return ((z >> _U64(11)) + _U64(1)) * (1.0 / 9007199254740992.0)


@njit(cache=True, inline="always")
def rand_uniform(key: np.uint64, i: int, k: int) -> float:
    """Uniform in (0, 1], a pure function of (key, i, k)."""
    return _unit(rand_bits(key, i, k))


def ziggurat_tables(layers: int = 256, r: float = 3.6541528853610088):
    """Marsaglia & Tsang's ziggurat for the standard normal (J. Stat. Softw. 5(8), 2000), in the
    256-layer, 52-bit form that numpy's legacy generator uses (its tables agree with these to
    within 1e-14): layer i > 0 is the box under the density f(x) = exp(-x^2 / 2) reaching out to
    x[i] between the heights f(x[i]) and f(x[i-1]) (x[0] = 0, x[255] = r), layer 0 the base strip
    with the tail; all of area v. Returns (k, w, f): acceptance thresholds on the 52-bit
    magnitude, the scale from it to x, and the density at each x[i]."""
    m = float(1 << 52)
    v = r * math.exp(-0.5 * r * r) + math.sqrt(0.5 * math.pi) * math.erfc(r / math.sqrt(2.0))
    k = np.zeros(layers, dtype=np.uint64)
    w = np.zeros(layers)
    f = np.zeros(layers)
    x = r
    q = v / math.exp(-0.5 * x * x)
    k[0] = np.uint64((x / q) * m)
    w[0] = q / m
    w[layers - 1] = x / m
    f[0] = 1.0
    f[layers - 1] = math.exp(-0.5 * x * x)
    for i in range(layers - 2, 0, -1):
        inner = math.sqrt(-2.0 * math.log(v / x + math.exp(-0.5 * x * x)))
        k[i + 1] = np.uint64((inner / x) * m)
        x = inner
        f[i] = math.exp(-0.5 * x * x)
        w[i] = x / m
    return k, w, f


_ZIG_R = 3.6541528853610088
_ZIG_K, _ZIG_W, _ZIG_F = ziggurat_tables(r=_ZIG_R)
_MANTISSA = np.uint64((1 << 52) - 1)


@njit(cache=True, inline="always")
def _zig_decode(z: np.uint64):
    """One ziggurat draw from 64 bits: (layer, magnitude, negative, x); 8 bits pick the layer,
    one the sign, 52 the magnitude."""
    layer = z & _U64(0xFF)
    mag = (z >> _U64(9)) & _MANTISSA
    negative = (z >> _U64(8)) & _U64(1)
    x = mag * _ZIG_W[layer]
    return layer, mag, negative, -x if negative else x


@njit(cache=True, inline="always")
def rand_normal(key: np.uint64, i: int, k: int) -> float:
    """Standard normal, a pure function of (key, i, k), from a stream of bits separate from
    ``rand_uniform``'s: the ziggurat method, so 99% of the draws cost one 64-bit number, a table
    look-up and a compare."""
    z = rand_bits(key, i, _NORMAL_STREAM + k)
    layer, mag, negative, x = _zig_decode(z)
    if mag < _ZIG_K[layer]:
        return x
    return _normal_rejected(z, layer, negative, x)


@njit(cache=True, nogil=True)
def _normal_rejected(z: np.uint64, layer, negative, x) -> float:
    """The rest of the ziggurat when the draw ``z`` (decoded: ``layer``, ``negative``, ``x``) fell
    outside its layer's inner box: the tail beyond r (Marsaglia 1964), the wedge test, or a fresh
    draw. Further bits come from a SplitMix64 sequence started at ``z``."""
    state = z
    while True:
        if layer == 0:
            while True:
                state += _GOLDEN
                xx = -math.log(_unit(_splitmix(state))) / _ZIG_R
                state += _GOLDEN
                yy = -math.log(_unit(_splitmix(state)))
                if yy + yy > xx * xx:
                    return -(_ZIG_R + xx) if negative else _ZIG_R + xx
        state += _GOLDEN
        if _ZIG_F[layer] + (_ZIG_F[layer - 1] - _ZIG_F[layer]) * _unit(_splitmix(state)) < math.exp(-0.5 * x * x):
            return x
        state += _GOLDEN
        layer, mag, negative, x = _zig_decode(_splitmix(state))
        if mag < _ZIG_K[layer]:
            return x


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
def _segment_d2(ax, ay, bx, by, qx, qy) -> tuple[float, float]:
    """Squared distance from (qx, qy) to the segment from (ax, ay) to (bx, by), and the fraction
    in [0, 1] of its nearest point (a zero-length segment is its point)."""
    ex = bx - ax
    ey = by - ay
    wx = qx - ax
    wy = qy - ay
    ee = ex * ex + ey * ey
    t = min(max((wx * ex + wy * ey) / ee, 0.0), 1.0) if ee > 0.0 else 0.0
    dx = wx - t * ex
    dy = wy - t * ey
    return dx * dx + dy * dy, t


@njit(cache=True, nogil=True)
def nearest_on_polyline(xs: np.ndarray, ys: np.ndarray, qx: float, qy: float) -> tuple[float, int, float]:
    """Squared distance from (qx, qy) to the polyline, its segment index and fraction in [0, 1].

    Exact brute force over all segments; a zero-length segment is treated as its point. Ties go
    to the lowest index. A NaN query gives an infinite distance. Two passes: every segment's
    squared distance and fraction (branch-free, vectorised), then the first minimum.
    """
    m1 = xs.shape[0] - 1
    d2buf = np.empty(max(m1, 1))
    tbuf = np.zeros(max(m1, 1))
    for j in range(m1):
        d2buf[j], tbuf[j] = _segment_d2(xs[j], ys[j], xs[j + 1], ys[j + 1], qx, qy)
    best = np.inf
    best_j = 0
    for j in range(m1):
        if d2buf[j] < best:
            best = d2buf[j]
            best_j = j
    return best, best_j, tbuf[best_j]


@njit(cache=True, nogil=True, inline="always")
def _transpose_block(px, py, block, origin, out_x, out_y):
    """Points of the particles of ``block`` (i0, w: i0 .. i0 + w - 1) relative to ``origin``
    (ox, oy), transposed into the first w columns of ``out_x``, ``out_y`` (M, >= w) of the
    caller's dtype: the particles along the last axis, the vector lanes."""
    i0, w = block
    ox, oy = origin
    m = out_x.shape[0]
    body = w - w % 8
    for b0 in range(0, body, 8):  # eight particles at a time: their rows stay in L1 while each is read
        for j in range(m):
            for u in range(8):
                out_x[j, b0 + u] = px[i0 + b0 + u, j] - ox
                out_y[j, b0 + u] = py[i0 + b0 + u, j] - oy
    for b in range(body, w):
        for j in range(m):
            out_x[j, b] = px[i0 + b, j] - ox
            out_y[j, b] = py[i0 + b, j] - oy


# ---------------------------------------------------------------------------------------------
# boundary hypotheses: generation and extension


@njit(cache=True, nogil=True)
def _walk_forward(hyp, i, start, key, ctr, fp):
    """Regenerate points start+1 .. M-1 of hypothesis i from point ``start`` by the curvature
    random walk of the prior ``fp`` (FilterParams). Returns the updated draw counter."""
    px, py, ph, pk = hyp.px, hyp.py, hyp.ph, hyp.pk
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


@njit(cache=True, nogil=True)
def _walk_backward(hyp, i, start, key, ctr, fp):
    """Regenerate points start-1 .. 0 of hypothesis i walking backward from point ``start``."""
    px, py, ph, pk = hyp.px, hyp.py, hyp.ph, hyp.pk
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


@njit(cache=True, parallel=True, nogil=True)
def init_hypotheses(hyp, at, fp, key, max_tries, tried):
    """Draw every hypothesis (Hypotheses) from one reading ``at`` (Reading), section III-A's
    initialisation, with the filter's parameters ``fp`` (FilterParams).

    d_est ~ U[d_meas - delta, d_meas + delta] (kept > 1e-3), alpha ~ U on the measured side
    (right: (-pi, 0), left: (0, pi)), curvature at the nearest point ~ U on the values for which
    that point can be the nearest (convexity > -1/d_est), then the random walk both ways. A draw
    whose polyline comes nearer to the vehicle than d_est elsewhere is redrawn, up to
    ``max_tries`` times. ``tried`` (N,) int64 receives the number of draws used.
    """
    px, py, ph, pk = hyp.px, hyp.py, hyp.ph, hyp.pk
    sx, sy, theta, d_meas, side = at.sx, at.sy, at.theta, at.d_meas, at.side
    delta, kappa_max, gamma_trans = fp.delta, fp.kappa_max, fp.gamma_trans
    n, m = px.shape
    h = m // 2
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
            ctr = _walk_forward(hyp, i, h, key, ctr, fp)
            ctr = _walk_backward(hyp, i, h, key, ctr, fp)
            d2, _, _ = nearest_on_polyline(px[i], py[i], sx, sy)
            tried[i] = attempt + 1
            if d2 >= (d * (1.0 - 1e-9)) ** 2:
                break


@njit(cache=True, nogil=True)
def _nearest_block(hyp, at, block, scratch, c):
    """:func:`nearest_on_polyline` of the particles of ``block`` (i0, w: i0 .. i0+w-1) to the
    reading's position, the particles along the vector lanes: the block's points are transposed
    once, then each segment is one branch-free pass over the block. The same arithmetic and tie
    rule (first minimum) per particle. Works in chunk ``c``'s slice of ``scratch``
    (NearestScratch). Returns the squared distances, segments and fractions (the first w of each)."""
    px, py, qx, qy = hyp.px, hyp.py, at.sx, at.sy
    i0, w = block
    vx, vy, d2s, js, ts = scratch.vx[c], scratch.vy[c], scratch.d2[c], scratch.j[c], scratch.t[c]
    m = px.shape[1]
    _transpose_block(px, py, block, (0.0, 0.0), vx, vy)
    # segment 0 as the first nearest (a NaN query keeps it, as nearest_on_polyline does), then
    # the nearest so far in two buffers that the segments read and write in turn, selected in
    # registers and stored unconditionally (no masked stores: see boundary_queries)
    for b in range(w):
        d2, t = _segment_d2(vx[0, b], vy[0, b], vx[1, b], vy[1, b], qx, qy)
        d2s[1, b] = d2 if d2 < np.inf else np.inf
        js[1, b] = 0
        ts[1, b] = t
    for j in range(1, m - 1):
        ax_, ay_, bx_, by_ = vx[j], vy[j], vx[j + 1], vy[j + 1]
        cur_d2, cur_j, cur_t = d2s[j & 1], js[j & 1], ts[j & 1]
        new_d2, new_j, new_t = d2s[(j + 1) & 1], js[(j + 1) & 1], ts[(j + 1) & 1]
        for b in range(w):
            d2, t = _segment_d2(ax_[b], ay_[b], bx_[b], by_[b], qx, qy)
            c_d2 = cur_d2[b]
            c_j = cur_j[b]
            c_t = cur_t[b]
            closer = d2 < c_d2
            n_d2 = d2 if closer else c_d2
            n_j = j if closer else c_j
            n_t = t if closer else c_t
            new_d2[b] = n_d2
            new_j[b] = n_j
            new_t[b] = n_t
    last = (m - 1) & 1
    return d2s[last], js[last], ts[last]


@njit(cache=True, nogil=True)
def _recentre(hyp, i, j, key, fp) -> int:
    """Shift hypothesis i's polyline so that its nearest segment j becomes one of the two around
    the centre point, extending it with fresh random curvature on the side it moved toward.
    Returns the nearest segment's new index."""
    px, py, ph, pk = hyp.px, hyp.py, hyp.ph, hyp.pk
    m = px.shape[1]
    h = m // 2
    if j > h:
        k = j - h
        for q in range(m - k):
            px[i, q] = px[i, q + k]
            py[i, q] = py[i, q + k]
            ph[i, q] = ph[i, q + k]
            pk[i, q] = pk[i, q + k]
        _walk_forward(hyp, i, m - k - 1, key, 0, fp)
        return j - k
    if j < h - 1:
        k = h - 1 - j
        for q in range(m - 1, k - 1, -1):
            px[i, q] = px[i, q - k]
            py[i, q] = py[i, q - k]
            ph[i, q] = ph[i, q - k]
            pk[i, q] = pk[i, q - k]
        _walk_backward(hyp, i, k, key, 0, fp)
        return j + k
    return j


@njit(cache=True, parallel=True, nogil=True)
def update_hypotheses(hyp, at, fp, key, out, scratch):
    """Measurement update of every hypothesis (Hypotheses) at the new vehicle position and reading
    ``at`` (Reading), section III-A; ``out`` (ParticleStates) receives each particle's state.

    For each particle: nearest point of its polyline to (sx, sy); shift the polyline so that the
    nearest segment is one of the two around the centre point, extending with fresh random
    curvature on the side it moved toward (it always covers +-d_hor); then derive
    x_s = [alpha, d, kappa] and check it against (d_meas, side) within fp.delta. The bearing
    alpha is the angle of the nearest point seen from the vehicle; only its side is needed here,
    so no angle is computed (``particle_summary`` and the estimator derive it). ``scratch``
    (NearestScratch, :func:`nearest_scratch`): the blocks' working memory, one per chunk.
    """
    n = hyp.px.shape[0]
    blocks = (n + _BLOCK - 1) // _BLOCK
    chunks = scratch.vx.shape[0]
    for c in prange(chunks):  # the blocks dealt round-robin, each chunk in its own scratch
        for blk in range(c, blocks, chunks):
            i0 = blk * _BLOCK
            block = (i0, min(n, i0 + _BLOCK) - i0)
            near = _nearest_block(hyp, at, block, scratch, c)
            _update_block(hyp, at, fp, key, block, near, out)


@njit(cache=True, nogil=True)
def _update_block(hyp, at, fp, key, block, near, out):
    """The per-particle part of :func:`update_hypotheses` for ``block`` (i0, w), from the block's
    nearest points ``near`` (squared distances, segments, fractions; :func:`_nearest_block`)
    (not inlined: it writes through the bundles)."""
    px, py, pk = hyp.px, hyp.py, hyp.pk
    i0, w = block
    b_d2, b_j, b_t = near
    h = px.shape[1] // 2
    hx = math.cos(at.theta)
    hy = math.sin(at.theta)
    sx, sy, d_meas, side, delta = at.sx, at.sy, at.d_meas, at.side, fp.delta
    out_d, out_kappa, out_qx, out_qy = out.d, out.kappa, out.qx, out.qy
    out_seg, out_frac, out_valid, out_shifted = out.seg, out.frac, out.valid, out.shifted
    for b in range(w):
        i = i0 + b
        d2, j, t = b_d2[b], b_j[b], b_t[b]
        shifted = j > h or j < h - 1
        out_shifted[i] = 1 if shifted else 0
        if shifted:  # about one particle in ten per update: kept out of line
            j = _recentre(hyp, i, j, key, fp)
        qx = px[i, j] + t * (px[i, j + 1] - px[i, j])
        qy = py[i, j] + t * (py[i, j + 1] - py[i, j])
        rx = qx - sx
        ry = qy - sy
        d = math.sqrt(d2)
        cross = hx * ry - hy * rx
        est_side = -1 if cross > 0.0 else 1
        out_d[i] = d
        out_kappa[i] = pk[i, j]
        out_qx[i] = qx
        out_qy[i] = qy
        out_seg[i] = j
        out_frac[i] = t
        out_valid[i] = 1 if (abs(d - d_meas) <= delta and est_side == side) else 0


@njit(cache=True, parallel=True, nogil=True)
def resample_hypotheses(hyp, states, src, fresh_ahead, fp, key):
    """Replace particle i (its hypothesis and its state d, kappa, qx, qy, seg, frac) by a copy of
    particle src[i] wherever src[i] != i.

    ``src`` must map every rejected particle to a surviving one (survivors map to themselves), so
    copies read rows that are never written in this call. With ``fresh_ahead`` the copy gets
    fresh random boundary beyond the end of its nearest segment.
    """
    px, py, ph, pk = hyp.px, hyp.py, hyp.ph, hyp.pk
    d, kappa, qx, qy, seg, frac = states.d, states.kappa, states.qx, states.qy, states.seg, states.frac
    n, m = px.shape
    kappa_step = fp.kappa_sd * math.sqrt(fp.d_step)
    kappa_max = fp.kappa_max
    for i in prange(n):
        s = src[i]
        if s == i:
            continue
        # with fresh_ahead the walk from point seg + 1 (when there is one) rewrites every point
        # after it (position, heading, curvature): only the points up to it are copied
        upto = seg[s] + 2 if (fresh_ahead and seg[s] + 1 < m - 1) else m
        for q in range(upto):
            px[i, q] = px[s, q]
            py[i, q] = py[s, q]
            ph[i, q] = ph[s, q]
            pk[i, q] = pk[s, q]
        d[i], kappa[i], qx[i], qy[i] = d[s], kappa[s], qx[s], qy[s]
        seg[i] = seg[s]
        frac[i] = frac[s]
        if fresh_ahead:
            start = seg[i] + 1
            if start < m - 1:
                kap = pk[i, start] + kappa_step * rand_normal(key, i, 0)
                pk[i, start] = min(max(kap, -kappa_max), kappa_max)
                _walk_forward(hyp, i, start, key, 1, fp)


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


@njit(cache=True, nogil=True)
def likelihood_cdf(valid, d, d_meas, sigma, out_cdf) -> float:
    """Cumulative normalised weights of the soft measurement weighting: particle i weighs
    exp(-((d_i - d_meas) / sigma)^2 / 2) if valid, else 0. Returns the total weight; ``out_cdf``
    is meaningful only when it is > 0. Sums run in index order."""
    n = d.shape[0]
    total = 0.0
    for i in range(n):
        r = (d[i] - d_meas) / sigma
        w = math.exp(-0.5 * (r * r)) if valid[i] != 0 else 0.0
        out_cdf[i] = w
        total += w
    acc = 0.0
    for i in range(n):
        acc += out_cdf[i] / total
        out_cdf[i] = acc
    return total


@njit(cache=True, nogil=True)
def systematic_sources(cdf, u, out_src, counts) -> int:
    """Source slot of every particle after systematic resampling at offset ``u`` in [0, 1): a
    slot drawn at least once keeps its particle (maps to itself); the slots drawn zero times
    take, in index order, the extra copies of the slots drawn more than once, in index order.
    Returns the number of slots overwritten. ``counts`` (N,) int64 is scratch (the draws per slot)."""
    n = cdf.shape[0]
    systematic_counts(cdf, u, counts)
    donor = 0
    spare = counts[0] - 1 if n else 0  # extra copies the current donor still has to give
    moved = 0
    for i in range(n):
        out_src[i] = i
        if counts[i] == 0:
            while spare <= 0:
                donor += 1
                spare = counts[donor] - 1
            out_src[i] = donor
            spare -= 1
            moved += 1
    return moved


@njit(cache=True, nogil=True)
def particle_summary(states, sx, sy, theta, out, scratch):
    """Moments of the particle states (ParticleStates) for the estimate, sums in index order,
    seen from the vehicle at (sx, sy) heading theta. ``out`` (10,):
    circular mean bearing, mean resultant length, smallest and largest bearing deviation from
    the mean (in (-pi, pi]), mean and standard deviation of d, of kappa, mean nearest point x, y.

    A particle's bearing is the direction of its nearest point (qx, qy) seen from the vehicle at
    (sx, sy), relative to the heading theta, taken as a unit vector (a nearest point at the
    vehicle itself counts as bearing -theta, as atan2(0, 0) - theta). The extreme deviations are
    found by comparing a pseudo-angle (monotone in the angle, no trigonometric call), then one
    atan2 each. ``scratch`` (2, >= N) float64 holds the bearings' unit vectors.
    """
    d, kappa, qx, qy = states.d, states.kappa, states.qx, states.qy
    n = d.shape[0]
    hx = math.cos(theta)
    hy = math.sin(theta)
    vc = scratch[0, :n]
    vs = scratch[1, :n]
    c = 0.0
    s = 0.0
    for i in range(n):
        vc[i], vs[i] = _bearing_vector(qx[i] - sx, qy[i] - sy, hx, hy)
        c += vc[i]
        s += vs[i]
    c /= n
    s /= n
    mean = math.atan2(s, c)
    mc = math.cos(mean)
    ms = math.sin(mean)
    p_lo = np.inf
    p_hi = -np.inf
    i_lo = 0
    i_hi = 0
    for i in range(n):
        p = _pseudo_angle(vc[i] * mc + vs[i] * ms, vs[i] * mc - vc[i] * ms)
        if p < p_lo:
            p_lo = p
            i_lo = i
        if p > p_hi:
            p_hi = p
            i_hi = i
    out[0] = mean
    out[1] = math.hypot(c, s)
    for k, i in ((2, i_lo), (3, i_hi)):
        out[k] = math.atan2(vs[i] * mc - vc[i] * ms, vc[i] * mc + vs[i] * ms)
    out[4], out[5] = _mean_std(d)
    out[6], out[7] = _mean_std(kappa)
    out[8] = _mean(qx)
    out[9] = _mean(qy)


@njit(cache=True, nogil=True, inline="always")
def _bearing_vector(rx, ry, hx, hy) -> tuple[float, float]:
    """Unit vector of the map-frame offset (rx, ry) in the vehicle frame of heading (hx, hy)."""
    r = math.sqrt(rx * rx + ry * ry)
    if r > 0.0:
        return (rx * hx + ry * hy) / r, (ry * hx - rx * hy) / r
    return hx, -hy


@njit(cache=True, nogil=True, inline="always")
def _pseudo_angle(x, y) -> float:
    """A number in (-2, 2] increasing with atan2(y, x) (the angle's quadrant and the slope)."""
    a = abs(x) + abs(y)
    if a == 0.0:
        return 0.0
    q = y / a  # in [-1, 1], increasing with the angle on x >= 0
    if x >= 0.0:
        return q
    return (1.0 - q) + 1.0 if y >= 0.0 else -(1.0 + q) - 1.0


@njit(cache=True, nogil=True, inline="always")
def _mean(x) -> float:
    acc = 0.0
    for i in range(x.shape[0]):
        acc += x[i]
    return acc / x.shape[0]


@njit(cache=True, nogil=True, inline="always")
def _mean_std(x) -> tuple[float, float]:
    m = _mean(x)
    acc = 0.0
    for i in range(x.shape[0]):
        r = x[i] - m
        acc += r * r
    return m, math.sqrt(acc / x.shape[0])


# ---------------------------------------------------------------------------------------------
# planner


@njit(cache=True, inline="always")
def _substep_length(pv, nv, a, h, v_max):
    """Path length of a sub-step from speed pv to nv at acceleration a: speed is linear (then
    constant) within it, so the length is its trapezoid, split where it saturates;
    (pv + nv) / 2 * h bounds it from above in every case."""
    length = 0.5 * (pv + nv) * h if (pv + nv) > 0.0 else 0.0
    if a < 0.0 and pv + a * h < 0.0:
        length = 0.5 * pv * pv / -a
    elif a > 0.0 and pv + a * h > v_max:
        t1 = (v_max - pv) / a
        length = 0.5 * (pv + v_max) * t1 + v_max * (h - t1)
    return length


@njit(cache=True, nogil=True)
def rollout(start, acc, yaw, h, v_max, out):
    """Roll out every candidate's control sequence exactly (eq. 1) from ``start`` (Start), with the
    arithmetic of ``kinematics.advance`` sub-step by sub-step (its series computed once per held
    yaw rate).

    acc, yaw : (C, S) controls held over sub-steps of ``h`` seconds.
    out      : Paths: positions (C, S+1, 2), out.xy[:, 0] = start; the path length travelled in
               each sub-step (C, S) (speed is monotone within it); speed and heading (C, S+1).
    """
    rollout_rows(start, acc, yaw, np.arange(acc.shape[0]), h, v_max, out)


@njit(cache=True, parallel=True, nogil=True)
def rollout_rows(start, acc, yaw, row, h, v_max, out):
    """:func:`rollout` of candidate ci with the yaw rates yaw[row[ci]] (yaw: (P, S) profiles,
    row: (C,) indices): the series of each profile are computed once, per held yaw rate, and
    shared by the candidates that fly it (eq. 8's turns at every first-step change). The same
    arithmetic as :func:`rollout`, so the same paths bit for bit."""
    out_xy, out_len, out_v, out_th = out.xy, out.seg_len, out.v, out.theta
    x, y, theta, v = start.x, start.y, start.theta, start.v
    p, s = yaw.shape
    e1 = np.empty((p, s), np.complex128)
    e2 = np.empty((p, s), np.complex128)
    for r in prange(p):
        w_held = yaw[r, 0]
        a1, a2 = series(w_held, h)
        for k in range(s):
            if yaw[r, k] != w_held:  # the yaw rate is held over whole planning steps: few changes
                w_held = yaw[r, k]
                a1, a2 = series(w_held, h)
            e1[r, k] = a1
            e2[r, k] = a2
    for ci in prange(acc.shape[0]):
        r = row[ci]
        px_, py_, pt, pv = x, y, theta, v
        out_xy[ci, 0, 0] = px_
        out_xy[ci, 0, 1] = py_
        out_v[ci, 0] = pv
        out_th[ci, 0] = pt
        for k in range(s):
            nx, ny, nt, nv = advance_series(px_, py_, pt, pv, acc[ci, k], yaw[r, k], h, v_max, e1[r, k], e2[r, k])
            out_len[ci, k] = _substep_length(pv, nv, acc[ci, k], h, v_max)
            px_, py_, pt, pv = nx, ny, nt, nv
            out_xy[ci, k + 1, 0] = px_
            out_xy[ci, k + 1, 1] = py_
            out_v[ci, k + 1] = pv
            out_th[ci, k + 1] = pt


@njit(cache=True, nogil=True)
def filter_profiles(raw, last, k, out):
    """First-order filter along each yaw-rate profile (planner.yaw_smoothing_profile):
    w_0 = last, w_j = w_(j-1) + (raw[:, j] - w_(j-1)) * k, out[:, j] = w_j. raw, out: (P, S)."""
    p, s = raw.shape
    for r in range(p):
        w = last
        for j in range(s):
            w += (raw[r, j] - w) * k
            out[r, j] = w


@njit(cache=True, nogil=True, inline="always")
def _substep_in_disk(xy, seg_len, ci, k, disks, i) -> bool:
    ra = math.hypot(xy[ci, k, 0] - disks.x[i], xy[ci, k, 1] - disks.y[i])
    rb = math.hypot(xy[ci, k + 1, 0] - disks.x[i], xy[ci, k + 1, 1] - disks.y[i])
    return 0.5 * (ra + rb + seg_len[ci, k]) <= disks.r[i]


@njit(cache=True, nogil=True, parallel=True)
def check_safe_union(xy, seg_len, disks, out_safe):
    """Safety against a union of certified disks (Disks): every sub-step of each path (xy
    (C, S+1, 2), seg_len (C, S)) lies inside at least one of them. Between samples a and b the
    path (length L) stays within (|a - c| + |b - c| + L) / 2 of any point c, so that bound is
    checked against each disk's radius per sub-step: the continuous path is covered, not only
    its samples. The union of disks each proved free is free, so such a path keeps the distance
    the radii keep. The disk that held the last sub-step is tried first (the answer is the same
    in any order). Writes one boolean per path."""
    c, s1, _ = xy.shape
    m = disks.x.shape[0]
    for ci in prange(c):
        safe = True
        last = 0
        for k in range(s1 - 1):
            inside = m > 0 and _substep_in_disk(xy, seg_len, ci, k, disks, last)
            if not inside:
                for i in range(m):
                    if i != last and _substep_in_disk(xy, seg_len, ci, k, disks, i):
                        inside = True
                        last = i
                        break
            if not inside:
                safe = False
                break
        out_safe[ci] = safe


@njit(cache=True, nogil=True)
def check_safe_inward(xy, seg_len, disks, out_safe):
    """Sets ``out_safe`` also for the paths that lie in one certified disk (every sub-step within
    its radius, bounded as :func:`check_safe_union` bounds it) and end no farther from its centre
    than they start: a vehicle stopped near a disk's edge may still turn in place or move inward
    (planner.memory_inward). Paths already safe are left as they are."""
    dx, dy, dr = disks.x, disks.y, disks.r
    c, s1, _ = xy.shape
    m = dx.shape[0]
    for ci in range(c):
        if out_safe[ci]:
            continue
        for i in range(m):
            r0 = math.hypot(xy[ci, 0, 0] - dx[i], xy[ci, 0, 1] - dy[i])
            if math.hypot(xy[ci, s1 - 1, 0] - dx[i], xy[ci, s1 - 1, 1] - dy[i]) > r0:
                continue
            inside = True
            ra = r0
            for k in range(s1 - 1):
                rb = math.hypot(xy[ci, k + 1, 0] - dx[i], xy[ci, k + 1, 1] - dy[i])
                if 0.5 * (ra + rb + seg_len[ci, k]) > dr[i]:
                    inside = False
                    break
                ra = rb
            if inside:
                out_safe[ci] = True
                break


@njit(cache=True, nogil=True, parallel=True)
def check_convergence(xy, geom, out_conv, out_maxd):
    """The convergence and maximum-distance constraints of section III-B on every path (xy
    (C, S+1, 2)), with the geometry ``geom`` (Convergence); safety is :func:`check_safe_union`.

    Convergence: from the first sample that enters the tightened half-disk
    {(p - s) . t >= d_dec} on, every sample stays in it, and the last (at rest) is in it.
    Maximum distance: |p - c| <= d_max at every sample. Writes one boolean per path for each.
    """
    sx, sy, tx, ty, d_dec, cx, cy, d_max = geom
    c, s1, _ = xy.shape
    for ci in prange(c):
        maxd = True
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
        out_conv[ci] = conv
        out_maxd[ci] = maxd


_LANES = 8  # independent partial sums of _lane_sum


@njit(cache=True, nogil=True, inline="always")
def _lane_sum(x) -> float:
    """Sum of ``x`` as eight interleaved partial sums, added in order at the end: the additions
    pipeline (and vectorise) instead of each waiting for the last, in a fixed order."""
    part = np.zeros(_LANES)
    body = x.shape[0] - x.shape[0] % _LANES
    for q0 in range(0, body, _LANES):
        for lane in range(_LANES):
            part[lane] += x[q0 + lane]
    acc = 0.0
    for lane in range(_LANES):
        acc += part[lane]
    for q in range(body, x.shape[0]):
        acc += x[q]
    return acc


@njit(cache=True, nogil=True, inline="always")
def _block_edges(vx, vy, seg):
    """Per segment j of a transposed block (vx, vy (M, w) float32) its edge vector and
    1 / |edge|^2 (0 for a zero-length segment) into seg (3, M-1, w), contiguous passes."""
    zero = np.float32(0.0)
    one = np.float32(1.0)
    for j in range(seg.shape[1]):
        ax_, ay_, bx_, by_ = vx[j], vy[j], vx[j + 1], vy[j + 1]
        sex, sey, sinv = seg[0, j], seg[1, j], seg[2, j]
        for b in range(vx.shape[1]):
            ex = bx_[b] - ax_[b]
            ey = by_[b] - ay_[b]
            ee = ex * ex + ey * ey
            sex[b] = ex
            sey[b] = ey
            sinv[b] = one / ee if ee > zero else zero


@njit(cache=True, nogil=True, inline="always")
def _block_nearest(vx, vy, seg, lqx, lqy, best, best_r) -> int:
    """The hot loop: for every query point (lqx, lqy (K,) float32) and particle of a block, the
    nearest squared distance over its segments and its arc position (segment + fraction), with
    the arithmetic of ``nearest_on_polyline`` (first minimum wins). best, best_r (2, K, w): two
    buffers that the segments read and write in turn (with one buffer updated in place the
    compiler turns the update into masked vector stores, which AMD's Zen 1 and 2 cores
    microcode: the loop ran 2-3x slower on a Zen 1 host). Returns the buffer written last."""
    zero = np.float32(0.0)
    one = np.float32(1.0)
    s_count, w = seg.shape[1], vx.shape[1]
    for j in range(s_count):
        sax, say, sex, sey, sinv = vx[j], vy[j], seg[0, j], seg[1, j], seg[2, j]
        jf = np.float32(j)
        src, dst = j & 1, (j + 1) & 1
        for k in range(lqx.shape[0]):
            x = lqx[k]
            y = lqy[k]
            bk, nbk = best[src, k], best[dst, k]
            brk, nbrk = best_r[src, k], best_r[dst, k]
            for b in range(w):
                wx = x - sax[b]
                wy = y - say[b]
                ex = sex[b]
                ey = sey[b]
                t = min(max((wx * ex + wy * ey) * sinv[b], zero), one)
                dx = wx - t * ex
                dy = wy - t * ey
                d2 = dx * dx + dy * dy
                cur = bk[b]  # both loaded, selected in registers, stored unconditionally
                cur_r = brk[b]
                closer = d2 < cur
                nd = d2 if closer else cur
                nr = (jf + t) if closer else cur_r
                nbk[b] = nd
                nbrk[b] = nr
    return s_count & 1


@njit(cache=True, parallel=True, nogil=True)
def prepare_queries(hyp, ox, oy, prep, out_bounds):
    """Lay the distinct hypotheses ``hyp`` (Distinct, U of them) out for :func:`boundary_queries`
    relative to the origin (ox, oy), into ``prep`` (PreparedHypotheses of capacity >= U; its
    ``n`` is the caller's to set): the same float32 points and segments every query of the
    period reads, computed once.

    out_bounds : (2,) what bounds the costs of positions not queried (companion.core.scoring):
             the largest |coordinate| of the float32 points relative to the origin (m), and the
             weighted mean of the particles' current arc positions seg + frac (summed per block
             in order, then over the blocks in order).
    """
    px, py, seg0, frac0, weight = hyp.px, hyp.py, hyp.seg, hyp.frac, hyp.weight
    p_vx, p_vy, p_r0, p_wf = prep.vx, prep.vy, prep.r0, prep.wf
    n, m = px.shape
    blocks = (n + _BLOCK - 1) // _BLOCK
    reach_part = np.zeros(blocks)
    r_part = np.zeros(blocks)
    for blk in prange(blocks):
        i0 = blk * _BLOCK
        w = min(n, i0 + _BLOCK) - i0
        vx, vy, r0, wf = p_vx[blk], p_vy[blk], p_r0[blk], p_wf[blk]
        _transpose_block(px, py, (i0, w), (ox, oy), vx, vy)
        for j in range(m):  # padding: zero-length segments at the origin, weight 0
            for b in range(w, _BLOCK):
                vx[j, b] = 0.0
                vy[j, b] = 0.0
        reach = 0.0
        rsum = 0.0
        for b in range(_BLOCK):
            r0[b] = seg0[i0 + b] + frac0[i0 + b] if b < w else 0.0
            wf[b] = weight[i0 + b] if b < w else 0.0
        for b in range(w):
            rsum += wf[b] * r0[b]
        lane = np.zeros(_BLOCK, np.float32)  # the running maximum per particle
        for j in range(m):
            rx, ry = vx[j], vy[j]
            for b in range(_BLOCK):  # selects only: the loop vectorises
                ax_, ay_ = abs(rx[b]), abs(ry[b])
                a = ax_ if ax_ > ay_ else ay_
                lane[b] = lane[b] if lane[b] > a else a
        for b in range(_BLOCK):
            reach = max(reach, float(lane[b]))
        reach_part[blk] = reach
        r_part[blk] = rsum
    total = 0
    for i in range(n):
        total += weight[i]
    reach = 0.0
    rsum = 0.0
    for blk in range(blocks):
        reach = max(reach, reach_part[blk])
        rsum += r_part[blk]
    out_bounds[0] = reach
    out_bounds[1] = rsum / total


@njit(cache=True, parallel=True, nogil=True)
def boundary_queries(prep, d_step, q, out_c, out_e_mean, scratch):
    """Distance c_i(p) of eq. (4) for every query point and particle, and the progress e_i(p)
    averaged over the particles.

    prep   : PreparedHypotheses (:func:`prepare_queries`), the distinct hypotheses with their
             multiplicities (weights sum to the particle count), laid out relative to the
             queries' origin.
    q      : Queries, the points (K,) (distinct planned positions, map frame, m) and the local
             origin (the vehicle position, the one ``prep`` was laid out for): the arithmetic is
             float32 relative to it.
    out_c  : (K, U) float32 distance from each query point to each hypothesis' polyline, m.
    out_e_mean : (K,) weighted mean over the particles of the arc advance of the nearest point
             along each polyline relative to its current nearest point (seg + frac), m. Summed
             per block of particles, eight partial sums each, then over the blocks in order: the
             same result whatever the thread count.
    scratch : QueryScratch (:func:`query_buffers`) for at least K query points and U
             hypotheses: nothing is allocated per block.

    Exact brute force over every segment with the arithmetic of ``nearest_on_polyline`` (first
    minimum wins), in float32 on coordinates relative to the origin: within the 10 m planning
    disk a distance is within about 1e-6 m of the float64 one. The reference backend repeats
    the same float32 operations, so both give identical results. Particles are taken in blocks,
    their segments laid out with the particles along the last axis, so the innermost loop runs
    over the particles of one segment for one query point: branch-free, contiguous, eight
    float32 lanes per vector instruction. The blocks are dealt round-robin to the scratch's
    chunks (one per thread), each working in its own slice of the scratch.
    """
    p_vx, p_vy, p_r0, p_wf, n = prep.vx, prep.vy, prep.r0, prep.wf, prep.n
    s_seg, s_best, s_best_r, s_e, e_part = scratch.seg, scratch.best, scratch.best_r, scratch.e, scratch.e_part
    k_count = q.qx.shape[0]
    blocks = (n + _BLOCK - 1) // _BLOCK
    chunks = s_best.shape[0]
    lqx = np.empty(k_count, np.float32)
    lqy = np.empty(k_count, np.float32)
    for k in range(k_count):
        lqx[k] = q.qx[k] - q.ox
        lqy[k] = q.qy[k] - q.oy
    for t in prange(chunks):
        for blk in range(t, blocks, chunks):
            i0 = blk * _BLOCK
            w = min(n, i0 + _BLOCK) - i0
            best = s_best[t, : 2 * k_count * _BLOCK].reshape((2, k_count, _BLOCK))
            best_r = s_best_r[t, : 2 * k_count * _BLOCK].reshape((2, k_count, _BLOCK))
            for k in range(k_count):
                for b in range(_BLOCK):
                    best[0, k, b] = np.inf
                    best_r[0, k, b] = 0.0
            vx, vy, seg = p_vx[blk], p_vy[blk], s_seg[t]
            _block_edges(vx, vy, seg)
            last = _block_nearest(vx, vy, seg, lqx, lqy, best, best_r)
            r0, wf = p_r0[blk], p_wf[blk]
            e = s_e[t, :w]
            for k in range(k_count):
                for b in range(w):
                    out_c[k, i0 + b] = np.sqrt(best[last, k, b])
                    e[b] = wf[b] * ((best_r[last, k, b] - r0[b]) * d_step)
                e_part[blk, k] = _lane_sum(e)
    total = 0.0
    for blk in range(blocks):
        for b in range(min(n, (blk + 1) * _BLOCK) - blk * _BLOCK):
            total += p_wf[blk, b]
    for k in range(k_count):
        acc = 0.0
        for blk in range(blocks):
            acc += e_part[blk, k]
        out_e_mean[k] = acc / total


@njit(cache=True, nogil=True)
def select_kth_row(row: np.ndarray, kth: int, scratch: np.ndarray) -> float:
    """The kth smallest of ``row`` (unchanged), exactly, in about two passes over it.

    ``scratch`` is (2, n) of the row's dtype. A stride sample brackets the kth smallest between
    two of its order statistics (lo, hi), 2 standard deviations of the sample rank either side.
    A vectorised pass counts the values below lo and up to hi; if the kth lies in the bracket,
    one branch-free pass copies the values inside it (a few hundred) to scratch, where the
    answer is selected. A bracket that missed (1% of the planner's rows; more where periodic
    data fools the sample) falls back to selecting in a copy of the whole row.
    """
    n = row.shape[0]
    lt, gt = scratch[0], scratch[1]
    stride = 16
    m = (n + stride - 1) // stride
    if n < 1024:
        lt[:n] = row
        return select_kth(lt[:n], kth, gt)
    expect = (kth + 0.5) * m / n
    margin = 2.0 * math.sqrt(max(expect * (1.0 - expect / m), 1.0)) + 1.0
    r_lo = max(int(expect - margin), 0)
    r_hi = min(int(expect + margin) + 1, m - 1)
    for q in range(m):
        lt[q] = row[q * stride]
    lo = select_kth(lt[:m], r_lo, gt)
    for q in range(m):  # the selection reordered the sample: take it again (it is in cache)
        lt[q] = row[q * stride]
    hi = select_kth(lt[:m], r_hi, gt)
    below, upto = _count_brackets(row, lo, hi)
    if not below <= kth < upto:
        lt[:n] = row
        return select_kth(lt[:n], kth, gt)
    count = 0
    for q in range(n):  # every value is written, only those in [lo, hi] advance the count
        v = row[q]
        lt[count] = v
        count += 1 if (v >= lo and v <= hi) else 0
    return select_kth(lt[:count], kth - below, gt)


@njit(cache=True, nogil=True, inline="always")
def _count_brackets(row, lo, hi) -> tuple[int, int]:
    """How many values of ``row`` lie below ``lo``, and how many at or below ``hi`` (one
    vectorised pass: two compares and two 32-bit counts per value)."""
    below = np.int32(0)
    upto = np.int32(0)
    for q in range(row.shape[0]):
        v = row[q]
        below += np.int32(v < lo)
        upto += np.int32(v <= hi)
    return int(below), int(upto)


@njit(cache=True, nogil=True)
def select_kth(a: np.ndarray, kth: int, spare: np.ndarray) -> float:
    """The kth smallest (0-based) of ``a``; reorders ``a`` and overwrites ``spare`` (at least as
    long). NaN-free input.

    Quickselect without data-dependent branches: each pass splits the values around a
    median-of-three pivot, writing every value both to the next slot of the lesser ones
    (compacted in place at the front of ``a``) and to the next slot of the greater ones (at the
    front of ``spare``), and advancing the one it belongs to; values equal to the pivot are
    dropped, so every pass shrinks the range and ties cost nothing. Slots written are never
    ahead of the value being read, so both compactions are safe in place. After an unlucky run
    of passes (an adversarial order) the rest is sorted instead.
    """
    length = a.shape[0]
    in_spare = False
    passes = 0
    while True:
        src = spare if in_spare else a
        x = src[0]
        y = src[length >> 1]
        z = src[length - 1]
        pivot = max(min(x, y), min(max(x, y), z))
        n_lt = 0
        n_gt = 0
        for i in range(length):
            v = src[i]
            a[n_lt] = v
            spare[n_gt] = v
            n_lt += 1 if v < pivot else 0
            n_gt += 1 if v > pivot else 0
        if kth < n_lt:
            length = n_lt
            in_spare = False
        elif kth >= length - n_gt:
            kth -= length - n_gt
            length = n_gt
            in_spare = True
        else:
            return pivot
        passes += 1
        if passes > 64:
            rest = np.sort((spare if in_spare else a)[:length])
            return rest[kth]


DIST_QUANTILE = 0  # modes of query_statistics' distance statistic
DIST_MIN_MEAN = 1
DIST_ABS_MEAN = 2


@njit(cache=True, parallel=True, nogil=True)
def query_statistics(c, weight, stat, out_dist):
    """Per query point, over particles given as distinct hypotheses with multiplicities, one
    distance statistic for eq. (4) or its variants (``stat``: DistanceStatistic):

    mode DIST_QUANTILE : the kq-th smallest distance, counting multiplicity (0-based);
    mode DIST_MIN_MEAN : mean of min(c, d_des) (the paper's term);
    mode DIST_ABS_MEAN : mean of |c - d_des|.

    c      : (K, U) distance per query point and distinct hypothesis.
    weight : (U,) int64 multiplicities; their sum is the particle count N.
    """
    mode, kq, d_des = stat.mode, stat.kq, stat.d_des
    k_count, u = c.shape
    n = 0
    for q in range(u):
        n += weight[q]
    for k in prange(k_count):
        if mode == DIST_QUANTILE:
            if n == u:  # every hypothesis distinct: plain selection
                out_dist[k] = select_kth_row(c[k], kq, np.empty((2, u), c.dtype))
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


# ---------------------------------------------------------------------------------------------
# eq. (4) scored lazily, the whole loop compiled (companion.core.scoring)


@njit(cache=True, nogil=True)
def _numpy_sum(a, n) -> float:
    """``a[:n].sum()`` as numpy computes it for n <= 128 (NUMPY_SUM_MAX): from 0, in eight
    partial sums once n >= 8 (numpy's pairwise_sum below its block size), so a cost summed here
    is bit for bit the one numpy's ``values[rows].sum(axis=1)`` gives."""
    if n < 8:
        res = 0.0
        for i in range(n):
            res += a[i]
        return 0.0 + res
    r = np.empty(8)
    for j in range(8):
        r[j] = a[j]
    i = 8
    while i < n - (n % 8):
        for j in range(8):
            r[j] += a[i + j]
        i += 8
    res = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]))
    while i < n:
        res += a[i]
        i += 1
    return 0.0 + res


NUMPY_SUM_MAX = 128  # the longest sum _numpy_sum repeats (numpy recurses beyond it)


@njit(cache=True, nogil=True)
def _lazy_score(st, tm, cost, mask, qb, need, buf) -> int:
    """Exact eq. (4) of the candidates in ``mask`` (C,) bool into ``cost``: the positions they
    need that are not known yet are queried (in increasing index, QUERY_ROWS-sized calls: each
    position's terms are its own whatever shares its call) and tighten the bound on every
    position; then each candidate's cost is the sum of its positions' terms. Returns how many
    positions were queried."""
    c_count, j_count = st.rows.shape
    k_count = st.ux.shape[0]
    rows_cap = qb.out_c.shape[0]
    any_mask = False
    for c in range(c_count):
        if mask[c]:
            any_mask = True
            for j in range(j_count):
                need[st.rows[c, j]] = True
    if not any_mask:
        return 0
    part = np.empty(rows_cap, np.int64)
    queried = 0
    k = 0
    while k < k_count:
        width = 0
        while k < k_count and width < rows_cap:
            if need[k] and not st.known[k]:
                part[width] = k
                width += 1
            need[k] = False
            k += 1
        if width:
            _lazy_query(st, tm, part[:width], qb)
            queried += width
    for c in range(c_count):
        if not mask[c]:
            continue
        if st.pw.shape[0] == 0:
            for j in range(j_count):
                buf[j] = st.value[st.rows[c, j]]
        else:
            for j in range(j_count):
                r = st.rows[c, j]
                buf[j] = st.dterm[r] - st.pw[c] * st.prog[r]
        cost[c] = _numpy_sum(buf, j_count) - st.reward[c]
        st.scored[c] = True
    return queried


@njit(cache=True, nogil=True)
def _lazy_query(st, tm, part, qb) -> None:
    """The boundary queries of the positions ``part`` (indices), their terms, and the bound
    they give on every position: lower[i] = max(lower[i], max_p D(p) - gamma1 (|i - p| + eps))
    (scoring.CostEvaluator._bound_from shows why it holds)."""
    prep, stat, out_e, out_dist = qb.prep, qb.stat, qb.out_e, qb.out_dist
    k = part.shape[0]
    u = prep.n
    qx = np.empty(k)
    qy = np.empty(k)
    for q in range(k):
        qx[q] = st.ux[part[q]]
        qy[q] = st.uy[part[q]]
    queries = Queries(qx, qy, tm.ox, tm.oy)
    c = qb.out_c[:k, :u]
    boundary_queries(prep, tm.d_step, queries, c, out_e[:k], qb.scratch)
    query_statistics(c, qb.weight, stat, out_dist[:k])
    g = tm.gamma1
    for q in range(k):
        dist = out_dist[q]
        if stat.mode == DIST_QUANTILE:
            if tm.paper:
                term = -g * (tm.d_des if dist > tm.d_des else dist)
            else:
                term = g * abs(dist - tm.d_des)
        else:
            term = (-g if stat.mode == DIST_MIN_MEAN else g) * dist
        i = part[q]
        st.value[i] = -out_e[q] + term
        st.dterm[i] = term
        st.prog[i] = out_e[q]
        st.known[i] = True
    for i in range(st.ux.shape[0]):
        best = -np.inf
        for q in range(k):
            p = part[q]
            gap = g * (math.hypot(st.ux[i] - st.ux[p], st.uy[i] - st.uy[p]) + tm.eps)
            v = st.dterm[p] - gap
            if v > best:
                best = v
        if best > st.lower[i]:
            st.lower[i] = best


@njit(cache=True, nogil=True)
def _lazy_bound(st, tm, c, buf) -> float:
    """A lower bound on candidate c's cost (scoring.CostEvaluator.bounds: the scored positions'
    exact terms, the others' bounds, summed as its cost is, less the rounding margin)."""
    j_count = st.rows.shape[1]
    if st.pw.shape[0] == 0:
        for j in range(j_count):
            r = st.rows[c, j]
            if st.known[r]:
                buf[j] = st.value[r]
            else:
                buf[j] = max(st.lower[r], tm.d_floor) - tm.p_max
    else:
        w = st.pw[c]
        for j in range(j_count):
            r = st.rows[c, j]
            d_part = st.dterm[r] if st.known[r] else max(st.lower[r], tm.d_floor)
            p_part = st.prog[r] if st.known[r] else tm.p_max
            buf[j] = d_part - (w * p_part if w > 0.0 else 0.0)
    total = _numpy_sum(buf, j_count) - st.reward[c]
    return total - tm.sum_margin * (1.0 + abs(total))


@njit(cache=True, nogil=True)
def score_lazily(st, tm, cost, members, seeds, exhaustive, qb) -> int:
    """scoring.CostEvaluator.cheapest compiled: into ``cost`` (C,), the candidates in ``seeds``
    and every member (``members``: both (C,) bool) that can be the cheapest member, scored one
    per round, the lowest bound first (the first such candidate among equal bounds), until every
    member not scored has a bound above the cheapest member's cost; ``exhaustive``: every member.
    ``st`` (LazyCosts) is updated in place; ``tm``: LazyTerms; ``qb``: LazyQueries, what
    :func:`boundary_queries` and :func:`query_statistics` take. Returns how many positions were
    queried.

    Its twin is CostEvaluator's own loop in Python (the same steps, the same float operations:
    tests/test_scoring.py compares them)."""
    c_count, j_count = st.rows.shape
    need = np.zeros(st.ux.shape[0], np.bool_)
    buf = np.empty(j_count)
    mask = np.zeros(c_count, np.bool_)
    for c in range(c_count):
        mask[c] = (seeds[c] or (exhaustive and members[c])) and not st.scored[c]
    queried = _lazy_score(st, tm, cost, mask, qb, need, buf)
    if exhaustive:
        return queried
    while True:
        any_rest = False
        any_done = False
        best = np.inf
        for c in range(c_count):
            if members[c]:
                if st.scored[c]:
                    any_done = True
                    if best == best and not cost[c] >= best:  # numpy's min: a NaN wins
                        best = cost[c]
                else:
                    any_rest = True
        if not any_rest:
            return queried
        pick = -1
        pick_bound = np.inf
        for c in range(c_count):
            if not members[c] or st.scored[c]:
                continue
            b = _lazy_bound(st, tm, c, buf)
            if any_done and not b <= best:
                continue
            if pick < 0 or b < pick_bound or (pick_bound != pick_bound and b == b):
                pick, pick_bound = c, b
        if pick < 0:
            return queried
        mask[:] = False
        mask[pick] = True
        queried += _lazy_score(st, tm, cost, mask, qb, need, buf)
