"""The particle filter: initialisation, consistency on walls and circles, depletion, determinism."""

import math
from dataclasses import replace

import numpy as np
import pytest

from companion.commands.consistency import PRIOR_SPREAD, scripted_run
from companion.core import kernels
from companion.core.config import FIG5_KAPPA_SD, EstimatorParams, Params
from companion.core.estimator import BoundaryEstimator
from sim.shapes import Circle, RoundedPolygon


def _side(x, y, th, qx, qy):
    return -1 if math.cos(th) * (qy - y) - math.sin(th) * (qx - x) > 0 else 1


def test_initialisation_respects_measurement_side_and_nearest_point():
    p = EstimatorParams(n_particles=2000)
    est = BoundaryEstimator(p, gamma_trans=1, rng=np.random.default_rng(0))
    est.initialize(0.0, 0.0, 0.3, 1.0, side=-1)
    d = np.empty(est.n)
    for i in range(est.n):
        d2, j, t = kernels.nearest_on_polyline(est.px[i], est.py[i], 0.0, 0.0)
        d[i] = math.sqrt(d2)
        # the centre point is the hypothesis' nearest point (a boundary wrapping tighter cannot be nearest)
        assert math.hypot(est.px[i, est.half], est.py[i, est.half]) <= d[i] + 1e-9
    assert np.all(d >= 1.0 - 0.4 - 1e-9) and np.all(d <= 1.0 + 0.4 + 1e-9)
    bearing = np.arctan2(est.py[:, est.half], est.px[:, est.half]) - 0.3
    assert np.all(np.sin(bearing) > -1e-9)  # left of the heading
    # the hypotheses cover the whole measured side, not one direction
    assert np.ptp(np.mod(bearing, 2 * np.pi)) > 0.9 * np.pi
    # curvature bound holds at every point
    assert np.all(np.abs(est.pk) <= p.kappa_max + 1e-12)
    # consecutive points are d_step apart along arcs (chord slightly shorter)
    chord = np.hypot(np.diff(est.px, axis=1), np.diff(est.py, axis=1))
    assert np.all(chord <= p.d_step + 1e-9) and np.all(chord > 0.5 * p.d_step)


def _scripted_run(obstacle, x, y, th, v, w, gamma, seconds=40.0, noise=0.1, n=1000, seed=0, params=None):
    return scripted_run(
        obstacle,
        x,
        y,
        th,
        v,
        w,
        gamma,
        seconds=seconds,
        noise=noise,
        seed=seed,
        params=params or EstimatorParams(n_particles=n),
    )


def test_consistent_on_a_straight_wall():
    wall = RoundedPolygon([[-60, -1], [60, -1], [60, 0], [-60, 0]], corner_radius=0.2)
    errs, hits, est = _scripted_run(wall, -10.0, 1.2, 0.0, 0.4, 0.0, gamma=-1)  # wall on the right: clockwise
    assert hits.mean() >= 0.95
    assert np.median(errs) < PRIOR_SPREAD / 2
    assert est.depletions == 0


def test_straighter_hypotheses_halve_the_bearing_error_on_a_straight_wall():
    """estimator.kappa_sd: the default 1.5 rad/m^2 against Fig. 5's 5 (README "Estimator
    consistency": 9.6 against 16.7 degrees p50 at 5000 particles; 9.6-9.7 against 16.6-17.2 at
    1000 over seeds 0-2)."""
    wall = RoundedPolygon([[-60, -1], [60, -1], [60, 0], [-60, 0]], corner_radius=0.2)
    errs = {}
    for kappa_sd in (EstimatorParams().kappa_sd, FIG5_KAPPA_SD):
        e, hits, est = _scripted_run(
            wall, -10.0, 1.2, 0.0, 0.4, 0.0, gamma=-1, params=EstimatorParams(n_particles=1000, kappa_sd=kappa_sd)
        )
        assert hits.mean() >= 0.95 and est.depletions == 0
        errs[kappa_sd] = np.median(e)
    assert EstimatorParams().kappa_sd < FIG5_KAPPA_SD
    assert errs[EstimatorParams().kappa_sd] < 0.75 * errs[FIG5_KAPPA_SD]


def _straight_wall_bias(sigma: float) -> tuple[float, float]:
    """Mean distance error (m) and bearing lag (deg) of the estimate while moving 0.06 m per update
    along the wall y = 0 at 1.4 m with exact readings (1000 particles, Fig. 5's kappa_sd, after 50
    updates). With the default kappa_sd (1.5) the lag varies from seed to seed (7-17 degrees)."""
    p = EstimatorParams(n_particles=1000, likelihood_sigma=sigma, kappa_sd=FIG5_KAPPA_SD)
    est = BoundaryEstimator(p, gamma_trans=1, rng=np.random.default_rng(0))
    d_err, alpha = [], []
    for k in range(250):
        e = est.update(0.06 * k, 1.4, 0.0, 1.4, 1)
        assert not e.depleted
        if k >= 50:
            d_err.append(e.d_mean - 1.4)
            alpha.append(e.alpha_mean)
    return float(np.mean(d_err)), float(-90.0 - np.degrees(np.mean(alpha)))


def test_moving_along_a_wall_the_estimate_lags_and_reads_far_less_with_the_default_likelihood():
    """The hypotheses bending away just behind the vehicle stay consistent with the minimum
    distance for a while: the estimated nearest point trails the vehicle and reads too far. The
    default likelihood width (0.1 m) keeps both smaller than the previous 0.2 m (README
    "Departures": +0.041 m / 17 deg against +0.074 m / 24 deg at 5000 particles)."""
    bias, lag = _straight_wall_bias(EstimatorParams().likelihood_sigma)
    wide_bias, wide_lag = _straight_wall_bias(0.2)
    assert 0.0 < bias < 0.055 and 0.0 < lag < 20.0
    assert wide_bias > bias + 0.02 and wide_lag > lag + 4.0


@pytest.mark.parametrize("radius", [1.0, 3.0, 10.0])
def test_consistent_on_circles(radius):
    r = radius + 1.2
    v = 0.4
    errs, hits, _ = _scripted_run(Circle([0, 0], radius), r, 0.0, math.pi / 2, v, v / r, gamma=1)
    assert hits.mean() >= 0.95
    assert np.median(errs) < PRIOR_SPREAD / 2


def test_depletion_reinitialises_and_counts():
    est = BoundaryEstimator(EstimatorParams(n_particles=500), gamma_trans=1, rng=np.random.default_rng(1))
    est.update(0.0, 0.0, 0.0, 1.0, -1)
    e = est.update(0.0, 0.0, 0.0, 6.0, 1)  # an impossible jump: no hypothesis explains it
    assert e.depleted and est.depletions == 1
    assert abs(e.d_mean - 6.0) <= 0.4 + 1e-9
    assert e.valid_particles > 0


def test_same_seed_same_estimates():
    circle = Circle([0, 0], 2.0)
    a = _scripted_run(circle, 3.2, 0.0, math.pi / 2, 0.4, 0.4 / 3.2, 1, seconds=8, seed=4)[2]
    b = _scripted_run(circle, 3.2, 0.0, math.pi / 2, 0.4, 0.4 / 3.2, 1, seconds=8, seed=4)[2]
    np.testing.assert_array_equal(a.px, b.px)
    np.testing.assert_array_equal(a.alpha, b.alpha)


def test_paper_literal_filter_also_consistent():
    """The paper's hard-bound filter (no soft weighting) covers the truth too, with a wider spread."""
    p = replace(Params.paper_literal().estimator, n_particles=1000)
    assert not p.fresh_ahead and p.likelihood_sigma == 0.0 and p.kappa_sd == FIG5_KAPPA_SD
    errs, hits, _ = _scripted_run(Circle([0, 0], 3.0), 4.2, 0.0, math.pi / 2, 0.4, 0.4 / 4.2, 1, params=p)
    assert hits.mean() >= 0.95
