"""Compiled kernels against their plain-numpy twins (companion.core.reference) bit for bit, and
against the mathematics itself by brute force (the oracles below: fine integration, dense
sampling), degenerate inputs included."""

import math

import numpy as np
import pytest

from companion.core import kernels, reference
from companion.core.kinematics import advance

# ---------------------------------------------------------------------------------------------
# oracles: the mathematics by brute force, independent of the kernels' formulas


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


def integrate_paths(x, y, th, v, acc, yaw, h, v_max, steps=400):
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


def nearest_dense(xs, ys, qx, qy, per_segment=2000):
    """Distance from (qx, qy) to a polyline by dense sampling of every segment."""
    best = math.inf
    for j in range(len(xs) - 1):
        s = np.linspace(0.0, 1.0, per_segment)
        best = min(
            best, float(np.min(np.hypot(xs[j] + s * (xs[j + 1] - xs[j]) - qx, ys[j] + s * (ys[j + 1] - ys[j]) - qy)))
        )
    return best


# ---------------------------------------------------------------------------------------------


def test_nearest_on_polyline_equals_its_twin_and_the_dense_distance():
    rng = np.random.default_rng(0)
    for _ in range(200):
        m = rng.integers(2, 25)
        xs = np.cumsum(rng.normal(size=m))
        ys = np.cumsum(rng.normal(size=m))
        q = rng.normal(scale=3, size=2)
        got = kernels.nearest_on_polyline(xs, ys, q[0], q[1])
        assert got == reference.nearest_on_polyline(xs, ys, q[0], q[1])
        assert math.sqrt(got[0]) == pytest.approx(nearest_dense(xs, ys, q[0], q[1]), abs=2e-3)


def test_nearest_on_polyline_degenerate():
    # all points equal: zero-length segments act as the point
    xs = np.zeros(5)
    ys = np.zeros(5)
    d2, j, t = kernels.nearest_on_polyline(xs, ys, 3.0, 4.0)
    assert (d2, j, t) == (25.0, 0, 0.0)
    # query on the polyline
    xs = np.array([0.0, 1.0, 2.0])
    ys = np.array([0.0, 0.0, 0.0])
    d2, j, t = kernels.nearest_on_polyline(xs, ys, 1.5, 0.0)
    assert d2 == 0.0 and j == 1 and t == pytest.approx(0.5)
    # a NaN query never reports a finite distance as if it were valid
    d2, _, _ = kernels.nearest_on_polyline(xs, ys, math.nan, 0.0)
    assert not d2 < math.inf


@pytest.mark.parametrize(
    "v,a,w,t",
    [
        (0.5, 0.1, 0.8, 1.0),
        (0.0, 0.4, -0.8, 1.0),
        (0.8, 0.4, 0.3, 1.0),
        (0.3, -0.4, 0.8, 1.0),
        (0.2, 0.0, 0.0, 1.0),
        (0.5, 0.2, 1e-9, 1.0),
        (0.5, -0.4, 2.0, 3.0),
        (0.0, 0.0, 0.8, 1.0),
        (0.7, 0.4, -5.0, 0.5),
    ],
)
def test_advance_matches_fine_integration(v, a, w, t):
    got = advance(1.0, -2.0, 0.3, v, a, w, t, 0.8)
    ref = integrate(1.0, -2.0, 0.3, v, a, w, t, 0.8, steps=40000)
    assert got == pytest.approx(ref, abs=2e-6)


def test_random_streams_deterministic_and_uniform():
    key = np.uint64(12345)
    u = np.array([kernels.rand_uniform(key, 3, k) for k in range(20000)])
    assert u.min() > 0 and u.max() <= 1
    assert abs(u.mean() - 0.5) < 0.01
    z = np.array([kernels.rand_normal(key, 3, k) for k in range(20000)])
    assert abs(z.mean()) < 0.03 and abs(z.std() - 1) < 0.03
    assert [reference.rand_normal(key, 3, k) for k in range(2000)] == list(z[:2000])  # the twin, draw for draw
    # uniform and normal draws are separate streams, and (key, i, k) fixes the value
    assert kernels.rand_uniform(key, 3, 7) == u[7]
    assert kernels.rand_uniform(key, 4, 7) != u[7]
    assert abs(np.corrcoef(u[:10000], z[:10000])[0, 1]) < 0.05


def test_ziggurat_normal_is_standard_normal():
    """The ziggurat's draws against the normal CDF (Kolmogorov-Smirnov at the 0.1% level), its
    tail beyond r (0.026% of draws) and its rejection paths, also against the reference twin."""
    n = 400_000
    z = np.sort(np.array([kernels.rand_normal(np.uint64(2024), 11, k) for k in range(n)]))
    cdf = 0.5 * np.array([math.erfc(-v / math.sqrt(2.0)) for v in z])
    ks = max(np.max(np.arange(1, n + 1) / n - cdf), np.max(cdf - np.arange(n) / n))
    assert ks < 1.95 / math.sqrt(n)
    tail = int(np.sum(np.abs(z) > kernels._ZIG_R))
    expected = n * math.erfc(kernels._ZIG_R / math.sqrt(2.0))
    assert abs(tail - expected) < 4 * math.sqrt(expected) and tail > 0
    # the tables: x rises from the top layer to r, every layer has the same area
    k, w, f = kernels._ZIG_K, kernels._ZIG_W, kernels._ZIG_F
    x = w * 2.0**52
    assert np.all(np.diff(x[1:]) > 0) and x[-1] == pytest.approx(kernels._ZIG_R, rel=1e-15)
    areas = x[1:] * (f[:-1] - f[1:])
    assert np.allclose(areas, areas[0], rtol=1e-9)
    # draws that take the wedge test and the tail go the same way in the twin
    key = np.uint64(77)
    slow = [
        k_
        for k_ in range(20000)
        if (kernels.rand_bits(key, 5, kernels._NORMAL_STREAM + k_) >> np.uint64(9)) & kernels._MANTISSA
        >= k[int(kernels.rand_bits(key, 5, kernels._NORMAL_STREAM + k_) & np.uint64(0xFF))]
    ]
    assert len(slow) > 50
    assert [kernels.rand_normal(key, 5, k_) for k_ in slow] == [reference.rand_normal(key, 5, k_) for k_ in slow]


def test_rollout_matches_fine_integration_and_its_twin():
    rng = np.random.default_rng(1)
    c, s, h = 4, 12, 0.1
    acc = rng.uniform(-0.4, 0.4, size=(c, s))
    yaw = rng.uniform(-0.8, 0.8, size=(c, s))
    xy = np.empty((c, s + 1, 2))
    ln = np.empty((c, s))
    vv = np.empty((c, s + 1))
    th = np.empty((c, s + 1))
    kernels.rollout(kernels.Start(0.5, 0.2, 1.0, 0.3), acc, yaw, h, 0.8, kernels.Paths(xy, ln, vv, th))
    ref = integrate_paths(0.5, 0.2, 1.0, 0.3, acc, yaw, h, 0.8)
    np.testing.assert_allclose(xy, ref, atol=1e-6)
    twin = kernels.empty_paths(c, s)
    reference.rollout(kernels.Start(0.5, 0.2, 1.0, 0.3), acc, yaw, h, 0.8, twin)
    for a, b in zip((xy, ln, vv, th), twin):
        np.testing.assert_array_equal(a, b)
    # sub-step lengths: the chord never exceeds the reported path length
    chords = np.hypot(*np.diff(xy, axis=1).transpose(2, 0, 1))
    assert np.all(chords <= ln + 1e-12)
    assert np.all(vv >= 0) and np.all(vv <= 0.8 + 1e-12)


def test_rollout_of_shared_profiles_equals_the_rollout_of_each_candidate():
    """rollout_rows (each profile's series computed once, shared by the candidates that fly it)
    gives the paths of rollout on the expanded yaw rates, bit for bit, as the reference does."""
    from companion.core import reference

    rng = np.random.default_rng(5)
    p, s, h = 5, 70, 0.1
    yaw = np.repeat(rng.uniform(-0.8, 0.8, size=(p, 7)), 10, axis=1)
    yaw[1] = 0.8 * np.cumsum(rng.uniform(-0.05, 0.05, size=s))  # a filtered profile: a new rate every sub-step
    row = np.array([0, 3, 1, 1, 4, 2, 0, 3, 1])
    acc = rng.uniform(-0.4, 0.4, size=(row.size, s))
    acc[2, 30:] = -0.4  # brakes to rest
    outs = []
    for kern, fn, args in (
        (kernels, "rollout", (acc, yaw[row])),
        (kernels, "rollout_rows", (acc, yaw, row)),
        (reference, "rollout_rows", (acc, yaw, row)),
    ):
        out = (
            np.empty((row.size, s + 1, 2)),
            np.empty((row.size, s)),
            np.empty((row.size, s + 1)),
            np.empty((row.size, s + 1)),
        )
        getattr(kern, fn)(kernels.Start(0.5, 0.2, 1.0, 0.3), *args, h, 0.8, kernels.Paths(*out))
        outs.append(out)
    for other in outs[1:]:
        for a, b in zip(outs[0], other):
            np.testing.assert_array_equal(a, b)


def test_union_safety_check_equals_the_reference():
    """The compiled union check (the disk of the last sub-step tried first) and the reference's
    (every disk for every sub-step) agree on paths that wander in and out of several disks."""
    from companion.core import reference

    rng = np.random.default_rng(6)
    c, s = 60, 40
    xy = np.cumsum(rng.normal(scale=0.05, size=(c, s + 1, 2)), axis=1)
    ln = np.hypot(*np.diff(xy, axis=1).transpose(2, 0, 1)) * rng.uniform(1.0, 1.2, size=(c, s))
    for m in (0, 1, 6):
        dx, dy = rng.normal(scale=0.3, size=m), rng.normal(scale=0.3, size=m)
        dr = rng.uniform(0.2, 0.8, size=m)
        got, want = np.empty(c, dtype=np.bool_), np.empty(c, dtype=np.bool_)
        kernels.check_safe_union(xy, ln, kernels.Disks(dx, dy, dr), got)
        reference.check_safe_union(xy, ln, kernels.Disks(dx, dy, dr), want)
        np.testing.assert_array_equal(got, want)
        if m == 6:
            assert 0 < got.sum() < c  # neither vacuous nor all-failing


def test_profile_filter_equals_the_reference():
    from companion.core import reference

    raw = np.random.default_rng(7).uniform(-0.8, 0.8, size=(11, 70))
    got, want = np.empty_like(raw), np.empty_like(raw)
    kernels.filter_profiles(raw, 0.3, 0.04, got)
    reference.filter_profiles(raw, 0.3, 0.04, want)
    np.testing.assert_array_equal(got, want)
    assert abs(got[0, 0] - (0.3 + (raw[0, 0] - 0.3) * 0.04)) < 1e-15


def test_safety_check_covers_the_continuous_path():
    """A candidate that passes the sampled check has every finely integrated point in the disk."""
    rng = np.random.default_rng(2)
    h, s = 0.1, 30
    passed = 0
    for trial in range(60):
        acc = np.repeat(rng.uniform(-0.4, 0.4, size=(1, 3)), 10, axis=1)
        yaw = np.repeat(rng.uniform(-0.8, 0.8, size=(1, 3)), 10, axis=1)
        v0 = rng.uniform(0, 0.8)
        xy = np.empty((1, s + 1, 2))
        ln = np.empty((1, s))
        vv = np.empty((1, s + 1))
        th = np.empty((1, s + 1))
        kernels.rollout(kernels.Start(0.0, 0.0, 0.0, v0), acc, yaw, h, 0.8, kernels.Paths(xy, ln, vv, th))
        radius = rng.uniform(0.3, 2.5)
        safe = np.empty(1, dtype=np.bool_)
        kernels.check_safe_union(xy, ln, kernels.Disks(np.zeros(1), np.zeros(1), np.array([radius])), safe)
        fine = integrate_paths(
            0.0, 0.0, 0.0, v0, np.repeat(acc, 10, axis=1), np.repeat(yaw, 10, axis=1), h / 10, 0.8, steps=20
        )
        inside = bool(np.all(np.hypot(fine[0, :, 0], fine[0, :, 1]) <= radius + 1e-12))
        if safe[0]:
            passed += 1
            assert inside, f"trial {trial}: sampled check passed but the path leaves the disk"
    assert passed > 5  # the check is not vacuous


def test_convergence_constraint_semantics():
    # straight path along +x from the origin; tangent t = +x; d_dec = 0.1
    xy = np.zeros((3, 4, 2))
    xy[0, :, 0] = [0.0, 0.2, 0.4, 0.5]  # enters and stays: ok
    xy[1, :, 0] = [0.0, 0.2, 0.0, 0.0]  # enters then leaves: refused
    xy[2, :, 0] = [0.0, 0.05, 0.08, 0.09]  # never enters: refused
    conv, maxd = np.empty(3, dtype=np.bool_), np.empty(3, dtype=np.bool_)
    kernels.check_convergence(xy, kernels.Convergence(0.0, 0.0, 1.0, 0.0, 0.1, 0.0, 0.0, 10.0), conv, maxd)
    assert list(conv) == [True, False, False] and maxd.all()
    # max distance: c far away refuses all
    kernels.check_convergence(xy, kernels.Convergence(0.0, 0.0, 1.0, 0.0, 0.1, 100.0, 0.0, 10.0), conv, maxd)
    assert not maxd.any()


def _boundary_queries(kern, distinct, d_step, queries, c, e_mean, chunks=1, rows=None):
    """prepare_queries then boundary_queries of backend ``kern`` (buffers for ``rows`` >= K query
    points in ``chunks`` chunks); returns the bounds prepare_queries reports."""
    n, m = distinct.px.shape
    prep, scratch = kernels.query_buffers(n, m, rows or queries.qx.shape[0], chunks)
    bounds = np.empty(2)
    kern.prepare_queries(distinct, queries.ox, queries.oy, prep, bounds)
    kern.boundary_queries(prep._replace(n=n), d_step, queries, c, e_mean, scratch)
    return bounds


def _query_case(rng, n=30, m=11, k=7, offset=(0.0, 0.0)):
    px = np.cumsum(rng.uniform(0.1, 0.3, size=(n, m)), axis=1) + offset[0]
    py = rng.normal(scale=0.2, size=(n, m)) + rng.normal(size=(n, 1)) + offset[1]
    seg0 = rng.integers(0, m - 1, size=n).astype(np.int64)
    frac0 = rng.uniform(size=n)
    q = rng.normal(size=(k, 2)) + [1.0 + offset[0], offset[1]]
    return px, py, seg0, frac0, q


@pytest.mark.parametrize("offset", [(0.0, 0.0), (1.0e4, -2.0e4)])
def test_boundary_queries_match_float64_to_float32_accuracy(offset):
    """The kernel works in float32 relative to a local origin (the vehicle), so its distances and
    progress agree with the float64 brute force to a few float32 ulps of the local coordinates
    (~5e-7 m at 4 m), even 20 km from the map origin."""
    px, py, seg0, frac0, q = _query_case(np.random.default_rng(3), offset=offset)
    c = np.empty((7, 30), dtype=np.float32)
    e_mean = np.empty(7)
    _boundary_queries(
        kernels,
        kernels.Distinct(px, py, seg0, frac0, np.ones(30, dtype=np.int64)),
        0.2,
        kernels.Queries(q[:, 0].copy(), q[:, 1].copy(), offset[0], offset[1]),
        c,
        e_mean,
    )
    for k in range(7):  # float64: the nearest point of every polyline, then its arc advance
        d2, j, t = reference.nearest_many(px, py, q[k, 0], q[k, 1])
        np.testing.assert_allclose(c[k], np.sqrt(d2), rtol=0, atol=2e-6)
        assert e_mean[k] == pytest.approx(np.mean((j + t - seg0 - frac0) * 0.2), abs=2e-6)


def test_boundary_queries_weight_the_mean_progress_by_multiplicity():
    """A hypothesis standing for w particles counts w times, over several blocks of particles."""
    rng = np.random.default_rng(4)
    px, py, seg0, frac0, q = _query_case(rng, n=700, k=5)
    w = rng.integers(1, 4, size=700).astype(np.int64)
    c = np.empty((5, 700), dtype=np.float32)
    e_mean = np.empty(5)
    queries = kernels.Queries(q[:, 0].copy(), q[:, 1].copy(), 1.0, 0.0)
    bounds = _boundary_queries(kernels, kernels.Distinct(px, py, seg0, frac0, w), 0.2, queries, c, e_mean, chunks=2)
    rep = np.repeat(np.arange(700), w)
    c_full = np.empty((5, rep.size), dtype=np.float32)
    e_full = np.empty(5)
    full = kernels.Distinct(px[rep], py[rep], seg0[rep], frac0[rep], np.ones(rep.size, dtype=np.int64))
    bounds_full = _boundary_queries(kernels, full, 0.2, queries, c_full, e_full)
    np.testing.assert_array_equal(c_full, c[:, rep])
    np.testing.assert_allclose(e_mean, e_full, rtol=1e-12, atol=1e-12)
    # the bounds: the polylines' reach from the origin and the particles' mean arc position
    assert bounds[0] == bounds_full[0] == np.abs(np.concatenate([px - 1.0, py]).astype(np.float32)).max()
    assert bounds[1] == pytest.approx(bounds_full[1], rel=1e-12)
    assert bounds[1] == pytest.approx(np.average(seg0 + frac0, weights=w), rel=1e-12)


def test_boundary_queries_equal_the_reference_bit_for_bit():
    """Same float32 operations in the same order: identical distances, also on curled polylines
    where two far-apart parts of one hypothesis are nearly equally near, and the same mean
    progress, added in the same order (blocks, lanes, weights)."""
    from companion.core import reference

    rng = np.random.default_rng(5)
    n, m, k = 700, 21, 40
    heading = np.cumsum(rng.uniform(-1.0, 1.0, size=(n, m)), axis=1)  # up to 1 rad per 0.2 m step
    px = np.cumsum(0.2 * np.cos(heading), axis=1) + 3.0
    py = np.cumsum(0.2 * np.sin(heading), axis=1) - 1.0
    seg0 = rng.integers(0, m - 1, size=n).astype(np.int64)
    frac0 = rng.uniform(size=n)
    weight = rng.integers(1, 4, size=n).astype(np.int64)
    q = rng.normal(scale=1.5, size=(k, 2)) + [3.0, -1.0]
    out = []
    for kern, chunks in ((kernels, 1), (kernels, 3), (reference, 1)):  # and whatever the chunks (threads)
        c = np.empty((k, n), dtype=np.float32)
        e_mean = np.empty(k)
        bounds = _boundary_queries(
            kern,
            kernels.Distinct(px, py, seg0, frac0, weight),
            0.2,
            kernels.Queries(q[:, 0].copy(), q[:, 1].copy(), 3.1, -0.9),
            c,
            e_mean,
            chunks=chunks,
            rows=k + 3,  # the scratch may be taller than needed
        )
        out.append((c, e_mean, bounds))
    for other in out[1:]:
        for a, b in zip(out[0], other):
            np.testing.assert_array_equal(a, b)


def test_query_statistics_matches_numpy_with_multiplicities():
    rng = np.random.default_rng(4)
    c = rng.uniform(0, 3, size=(5, 40))
    for w in (rng.integers(1, 6, size=40).astype(np.int64), np.ones(40, dtype=np.int64)):
        full_c = np.repeat(c, w, axis=1)  # the particle set the distinct hypotheses stand for
        dist = np.empty(5)
        for kq in (0, 10, int(w.sum()) - 1):
            kernels.query_statistics(c, w, kernels.DistanceStatistic(kernels.DIST_QUANTILE, kq, 1.4), dist)
            np.testing.assert_array_equal(dist, np.sort(full_c, axis=1)[:, kq])
        kernels.query_statistics(c, w, kernels.DistanceStatistic(kernels.DIST_MIN_MEAN, -1, 1.4), dist)
        np.testing.assert_allclose(dist, np.minimum(full_c, 1.4).mean(axis=1))
        kernels.query_statistics(c, w, kernels.DistanceStatistic(kernels.DIST_ABS_MEAN, -1, 1.4), dist)
        np.testing.assert_allclose(dist, np.abs(full_c - 1.4).mean(axis=1))
    # the twin, bit for bit, in every mode
    c32 = c.astype(np.float32)
    w = rng.integers(1, 6, size=40).astype(np.int64)
    for mode, kq in ((kernels.DIST_QUANTILE, 37), (kernels.DIST_MIN_MEAN, -1), (kernels.DIST_ABS_MEAN, -1)):
        got, want = np.empty(5), np.empty(5)
        kernels.query_statistics(c32, w, kernels.DistanceStatistic(mode, kq, 1.4), got)
        reference.query_statistics(c32, w, kernels.DistanceStatistic(mode, kq, 1.4), want)
        np.testing.assert_array_equal(got, want)
    # degenerate: one particle
    dist = np.empty(1)
    one = kernels.DistanceStatistic(kernels.DIST_QUANTILE, 0, 1.4)
    kernels.query_statistics(np.full((1, 1), 2.0), np.ones(1, dtype=np.int64), one, dist)
    assert dist[0] == 2.0


def test_select_kth_matches_sort():
    rng = np.random.default_rng(5)
    for n in (1, 2, 3, 10, 101, 5000):
        for data in (rng.uniform(size=n), np.full(n, 0.7), np.round(rng.uniform(size=n), 1), np.arange(n, 0, -1.0)):
            for k in {0, n // 10, n // 2, n - 1}:
                assert kernels.select_kth(data.copy(), k, np.empty(n)) == np.sort(data)[k]


def _quickselect_adversary(n: int) -> np.ndarray:
    """A permutation of 0..n-1 on which a median-of-three quickselect for the minimum removes
    only two values per pass (McIlroy's lazy adversary: the pivot candidates of each pass get the
    largest values not yet given, every other value is fixed at the end below them)."""
    val = [None] * n
    top = n
    cur = list(range(n))  # positions in the range still searched, in order (the split is stable)
    while len(cur) > 3:
        cand = [cur[0], cur[len(cur) >> 1], cur[-1]]
        for p in cand:
            if val[p] is None:
                top -= 1
                val[p] = top
        pivot = sorted(val[p] for p in cand)[1]
        cur = [p for p in cur if val[p] is None or val[p] < pivot]
    rest = [p for p in range(n) if val[p] is None]
    for v, p in enumerate(rest):
        val[p] = v
    return np.array(val, dtype=np.float64)


def test_select_kth_survives_an_adversarial_order():
    """About n / 2 passes without the guard; after 64 the rest is sorted, still exact."""
    data = _quickselect_adversary(3000)
    assert sorted(data) == list(range(3000))
    for k in (0, 1, 5):
        assert kernels.select_kth(data.copy(), k, np.empty(3000)) == k
    row = data.astype(np.float32)
    assert kernels.select_kth_row(row, 0, np.empty((2, 3000), np.float32)) == 0.0


def test_select_kth_row_matches_sort_and_keeps_the_row():
    rng = np.random.default_rng(6)
    for dtype in (np.float64, np.float32):  # the planner's distances are float32
        for n in (10, 255, 256, 1000, 1023, 1024, 4999, 5000):
            for data in (
                rng.uniform(size=n),
                np.full(n, 0.3),
                np.round(rng.uniform(size=n), 2),
                np.sort(rng.uniform(size=n))[::-1].copy(),
                np.sort(rng.uniform(size=n)),
                np.tile(rng.uniform(size=16), n // 16 + 1)[:n],  # periodic: fools a stride sample
                rng.permutation(np.concatenate([np.full(n // 2, 0.05), rng.uniform(size=n - n // 2) ** 8])),
            ):  # skewed, half of it tied
                data = data.astype(dtype)
                for k in {0, n // 10, n // 4, n // 2, n - 1}:
                    row = data.copy()
                    assert kernels.select_kth_row(row, k, np.empty((2, n), dtype)) == np.sort(data)[k]
                    assert np.array_equal(row, data)


def test_systematic_counts_matches_searchsorted():
    from companion.core import reference

    rng = np.random.default_rng(5)
    for trial in range(200):
        n = int(rng.integers(1, 300))
        w = rng.random(n) * (rng.random(n) < 0.6)  # many zero weights: repeated cdf values
        if not w.sum() > 0:
            w[0] = 1.0
        cdf = np.cumsum(w / w.sum())
        if trial % 7 == 0:
            cdf[-1] = 1.0 - 1e-12  # rounding short of 1: the last positions fall beyond the end
        u = float(rng.random())
        fast = np.empty(n, dtype=np.int64)
        slow = np.empty(n, dtype=np.int64)
        kernels.systematic_counts(cdf, u, fast)
        reference.systematic_counts(cdf, u, slow)
        assert np.array_equal(fast, slow) and fast.sum() == n


def test_estimator_moments_and_resampling_kernels_equal_the_reference():
    """The summary, the likelihood weights and the systematic sources: bit for bit the
    reference's (both add in index order and call the C library's exp, cos and sin), and the
    moments agree with numpy's own to rounding."""
    from companion.core import reference

    rng = np.random.default_rng(8)
    for n in (1, 7, 300, 5000):
        alpha = rng.uniform(-np.pi, np.pi, size=n) * rng.uniform(0.05, 1.0)
        d, kappa = rng.uniform(0.5, 2.5, size=n), rng.normal(scale=2.0, size=n)
        sx, sy, theta = 40.0, -7.0, 2.5
        qx, qy = sx + d * np.cos(alpha + theta), sy + d * np.sin(alpha + theta)  # the points alpha is the bearing of
        qx[-1], qy[-1] = sx, sy  # one at the vehicle: its bearing counts as atan2(0, 0) - theta
        alpha[-1] = (-theta + np.pi) % (2 * np.pi) - np.pi
        valid = (rng.uniform(size=n) < 0.7).astype(np.uint8)
        valid[0] = 1
        got = []
        for kern in (kernels, reference):
            m = np.empty(10)
            states = kernels.ParticleStates(
                d, kappa, qx, qy, *np.zeros((2, n), dtype=np.int64), *np.zeros((2, n), np.uint8)
            )
            kern.particle_summary(states, sx, sy, theta, m, np.full((2, n + 3), np.nan))  # scratch may be longer
            cdf = np.empty(n)
            total = kern.likelihood_cdf(valid, d, 1.4, 0.2, cdf)
            src = np.empty(n, dtype=np.int64)
            moved = kern.systematic_sources(cdf, 0.37, src, np.empty(n, dtype=np.int64))
            got.append((m, total, cdf, src, moved))
        (m, total, cdf, src, moved), (m2, total2, cdf2, src2, moved2) = got
        np.testing.assert_array_equal(m, m2)
        assert total == total2 and moved == moved2
        np.testing.assert_array_equal(cdf, cdf2)
        np.testing.assert_array_equal(src, src2)
        mean = np.arctan2(np.sin(alpha).mean(), np.cos(alpha).mean())
        dev = (alpha - mean + np.pi) % (2 * np.pi) - np.pi
        np.testing.assert_allclose(
            m[[0, 2, 3, 4, 5, 6, 7, 8, 9]],
            [mean, dev.min(), dev.max(), d.mean(), d.std(), kappa.mean(), kappa.std(), qx.mean(), qy.mean()],
            rtol=1e-12,
            atol=1e-12,
        )
        # every overwritten slot copies a slot that keeps its particle
        kept = src == np.arange(n)
        assert moved == np.count_nonzero(~kept) and kept[src].all()


def _filter_case(n=300, m=21, seed=9):
    """A filter's arrays (hypotheses, states) and its parameters, as the estimator lays them out."""
    hyp = kernels.Hypotheses(*np.zeros((4, n, m)))
    states = kernels.ParticleStates(
        *np.zeros((4, n)), np.zeros(n, np.int64), np.zeros(n), np.zeros(n, np.uint8), np.zeros(n, np.uint8)
    )
    return hyp, states, kernels.FilterParams(0.4, 5.0, 5.0, 0.2, 1)


def _copy(bundle):
    return type(bundle)(*(a.copy() for a in bundle))


def test_filter_kernels_equal_their_twins_bit_for_bit():
    """init_hypotheses, update_hypotheses (with polylines shifted and extended both ways) and
    resample_hypotheses (with fresh boundary ahead): the hypotheses, the particles' states and
    the draws used, bit for bit against companion.core.reference."""
    rng = np.random.default_rng(10)
    hyp, states, fp = _filter_case()
    n = hyp.px.shape[0]
    twin_hyp, twin_states = _copy(hyp), _copy(states)
    tried, twin_tried = np.zeros(n, np.int64), np.zeros(n, np.int64)
    at = kernels.Reading(1.0, -2.0, 0.7, 1.1, -1)
    kernels.init_hypotheses(hyp, at, fp, np.uint64(123), 50, tried)
    reference.init_hypotheses(twin_hyp, at, fp, np.uint64(123), 50, twin_tried)
    np.testing.assert_array_equal(tried, twin_tried)
    assert tried.max() > 1  # some draws were redrawn
    for step, (dx, dy) in enumerate(((0.3, 0.1), (-0.5, -0.2), (0.05, 0.0))):  # forward, back, hardly moved
        at = kernels.Reading(1.0 + dx, -2.0 + dy, 0.7 + 0.1 * step, 1.0 + 0.1 * step, -1)
        scratch = kernels.nearest_scratch(hyp.px.shape[1], 1 + step)  # and whatever the chunks (threads)
        kernels.update_hypotheses(hyp, at, fp, np.uint64(7 + step), states, scratch)
        reference.update_hypotheses(twin_hyp, at, fp, np.uint64(7 + step), twin_states)
        for a, b in zip((*hyp, *states), (*twin_hyp, *twin_states)):
            np.testing.assert_array_equal(a, b)
        assert states.shifted.any() and not states.shifted.all() and states.valid.any() and not states.valid.all()
    src = np.arange(n)
    survivors = np.flatnonzero(states.valid)
    rejected = np.flatnonzero(states.valid == 0)
    src[rejected] = survivors[rng.integers(0, survivors.size, size=rejected.size)]
    for fresh in (False, True):
        kernels.resample_hypotheses(hyp, states, src, fresh, fp, np.uint64(99))
        reference.resample_hypotheses(twin_hyp, twin_states, src, fresh, fp, np.uint64(99))
        for a, b in zip((*hyp, *states), (*twin_hyp, *twin_states)):
            np.testing.assert_array_equal(a, b)
    assert np.array_equal(states.d[rejected], states.d[src[rejected]])  # the copies carry their state


def test_convergence_kernel_equals_its_twin():
    rng = np.random.default_rng(11)
    xy = np.cumsum(rng.normal(0.0, 0.1, (80, 31, 2)), axis=1)
    for geom in (
        kernels.Convergence(0.0, 0.0, 0.6, 0.8, 0.1, 0.5, 0.5, 1.5),
        kernels.Convergence(0.1, -0.1, -1.0, 0.0, 0.05, 0.0, 0.0, 10.0),
    ):
        got, want = [np.empty(80, np.bool_) for _ in range(2)], [np.empty(80, np.bool_) for _ in range(2)]
        kernels.check_convergence(xy, geom, *got)
        reference.check_convergence(xy, geom, *want)
        np.testing.assert_array_equal(got[0], want[0])
        np.testing.assert_array_equal(got[1], want[1])
        assert got[0].any() and not got[0].all()  # the draw tests both outcomes
