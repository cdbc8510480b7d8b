"""Particle filter over local boundary hypotheses (paper section III-A).

Model/driver split (as in Chopin's ``particles``): the hypotheses and their kernels live in
:mod:`companion.core.kernels`; this module is the driver that initialises, updates, resamples and
summarises. Each particle is one hypothesis of the boundary near the nearest obstacle point: a
polyline of ``M = 2 d_hor / d_step + 1`` points in the map (odometry) frame. Its state
x_s = [alpha_est, d_est, kappa_est] is derived from it at every update.

Because the hypotheses live in the odometry frame, the odometry (Delta s, Delta theta) of eq. (3)
enters as the new vehicle pose; nothing is transformed per particle.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from companion.core import kernels
from companion.core.config import EstimatorParams
from companion.core.types import Estimate


def _chunks() -> int:
    """The kernels' parallel chunks: one per thread of numba's pool (its size)."""
    import numba

    return int(numba.config.NUMBA_NUM_THREADS)  # type: ignore[attr-defined]


@dataclass
class ParticleView:
    """Per-particle results of the last update (read-only views for the planner).

    All (N,) arrays: nearest point (qx, qy), distance d, bearing alpha (rad, relative to the
    heading), curvature kappa, nearest segment index and fraction.
    """

    qx: np.ndarray
    qy: np.ndarray
    d: np.ndarray
    alpha: np.ndarray
    kappa: np.ndarray
    seg: np.ndarray
    frac: np.ndarray


class BoundaryEstimator:
    """The particle filter. ``rng`` is the only source of randomness (it draws kernel keys)."""

    def __init__(self, params: EstimatorParams, gamma_trans: int, rng: np.random.Generator, kern=kernels):
        self.kern = kern  # companion.core.kernels (compiled) or companion.core.reference (plain numpy)
        self.params = params
        self.gamma_trans = int(gamma_trans)
        self.rng = rng
        n = params.n_particles
        self.half = int(round(params.d_hor / params.d_step))
        m = 2 * self.half + 1
        self.px = np.zeros((n, m))
        self.py = np.zeros((n, m))
        self.ph = np.zeros((n, m))
        self.pk = np.zeros((n, m))
        self.d = np.zeros(n)
        self.kappa = np.zeros(n)
        self.qx = np.zeros(n)
        self.qy = np.zeros(n)
        self.seg = np.zeros(n, dtype=np.int64)
        self.frac = np.zeros(n)
        self.valid = np.zeros(n, dtype=np.uint8)
        self.shifted = np.zeros(n, dtype=np.uint8)
        # the kernels' bundles: views of the arrays above, written in place
        self.hypotheses = kernels.Hypotheses(self.px, self.py, self.ph, self.pk)
        self.states = kernels.ParticleStates(
            self.d, self.kappa, self.qx, self.qy, self.seg, self.frac, self.valid, self.shifted
        )
        self.filter_params = kernels.FilterParams(
            float(params.delta_d_meas),
            float(params.kappa_max),
            float(params.kappa_sd),
            float(params.d_step),
            self.gamma_trans,
        )
        # identity of each hypothesis: copies share it until they are extended, so the planner can
        # evaluate every distinct hypothesis once, weighted by its count (exactly the same cost).
        # Kept only without fresh_ahead: with it every copy is extended at once, all are distinct.
        self.ident = np.arange(n, dtype=np.int64)
        self._next_ident = n
        self._tried = np.zeros(n, dtype=np.int64)
        # working memory of the update, allocated once (nothing per particle is allocated per update)
        self._scratch = kernels.nearest_scratch(m, _chunks())
        self._src = np.empty(n, dtype=np.int64)
        self._cdf = np.empty(n)
        self._counts = np.empty(n, dtype=np.int64)
        self._bearings = np.empty((2, n))
        self._moments = np.empty(10)
        self._all = np.arange(n, dtype=np.int64)  # every particle: its own representative
        self._ones = np.ones(n, dtype=np.int64)
        self.initialized = False
        self.depletions = 0
        self.updates = 0
        self.pose = (0.0, 0.0, 0.0)  # vehicle pose of the last update: the bearings are seen from it

    @property
    def n(self) -> int:
        return self.px.shape[0]

    def _key(self) -> np.uint64:
        return np.uint64(self.rng.integers(0, 2**63 - 1, dtype=np.int64))

    # -----------------------------------------------------------------------------------------

    def initialize(self, x: float, y: float, theta: float, d_meas: float, side: int) -> None:
        """Draw all hypotheses from one measurement (the first, or after depletion)."""
        at = kernels.Reading(float(x), float(y), float(theta), float(d_meas), int(side))
        self.kern.init_hypotheses(self.hypotheses, at, self.filter_params, self._key(), 50, self._tried)
        self._fresh_idents(np.ones(self.n, dtype=bool))
        self.initialized = True

    def update(self, x: float, y: float, theta: float, d_meas: float, side: int) -> Estimate:
        """One measurement update at the vehicle pose (x, y, theta); returns the summary.

        Depletion (no hypothesis consistent with the reading) re-initialises from the reading,
        counts it and flags it in the returned estimate.
        """
        p = self.params
        depleted = False
        if not self.initialized:
            self.initialize(x, y, theta, d_meas, side)
        n_valid = self._measure(x, y, theta, d_meas, side)
        if n_valid == 0:
            self.depletions += 1
            depleted = True
            self.initialize(x, y, theta, d_meas, side)
            n_valid = self._measure(x, y, theta, d_meas, side)
        valid_before = n_valid
        src = self._resample_map(d_meas, n_valid)
        if src is not None:
            self.kern.resample_hypotheses(
                self.hypotheses, self.states, src, bool(p.fresh_ahead), self.filter_params, self._key()
            )
            if not p.fresh_ahead:
                moved = np.flatnonzero(src != np.arange(self.n))
                self.ident[moved] = self.ident[src[moved]]
        self.updates += 1
        self.pose = (float(x), float(y), float(theta))
        return self.summary(valid_before, depleted)

    def _resample_map(self, d_meas: float, n_valid: int) -> np.ndarray | None:
        """Source index for every particle (survivors map to themselves), or None if unchanged.

        Paper: rejected particles become copies of uniformly drawn valid ones. With
        ``likelihood_sigma`` > 0 the valid ones are weighted by a Gaussian of the range residual
        and the copies are drawn by systematic resampling; a particle drawn at least once keeps
        its slot, so the map still sends every overwritten slot to a kept particle.
        """
        sigma = self.params.likelihood_sigma
        src = self._src
        src[:] = self._all
        if sigma <= 0.0:
            if not 0 < n_valid < self.n:
                return None
            survivors = np.flatnonzero(self.valid)
            rejected = np.flatnonzero(self.valid == 0)
            src[rejected] = survivors[self.rng.integers(0, n_valid, size=rejected.size)]
            return src
        cdf = self._cdf
        total = self.kern.likelihood_cdf(self.valid, self.d, float(d_meas), float(sigma), cdf)
        if not total > 0.0:
            return None
        moved = self.kern.systematic_sources(cdf, self.rng.random(), src, self._counts)
        return src if moved else None

    def _measure(self, x: float, y: float, theta: float, d_meas: float, side: int) -> int:
        at = kernels.Reading(float(x), float(y), float(theta), float(d_meas), int(side))
        self.kern.update_hypotheses(self.hypotheses, at, self.filter_params, self._key(), self.states, self._scratch)
        if not self.params.fresh_ahead:
            self._fresh_idents(self.shifted != 0)
        return int(np.count_nonzero(self.valid))

    def _fresh_idents(self, mask: np.ndarray) -> None:
        k = int(np.count_nonzero(mask))
        if k:
            self.ident[mask] = np.arange(self._next_ident, self._next_ident + k)
            self._next_ident += k

    def distinct(self) -> tuple[np.ndarray, np.ndarray]:
        """Indices of one representative per distinct hypothesis, and how many particles share it."""
        if self.params.fresh_ahead:  # every copy got fresh boundary: all hypotheses are distinct
            return self._all, self._ones  # (shared, read only)
        _, first, counts = np.unique(self.ident, return_index=True, return_counts=True)
        return first, counts.astype(np.int64)

    # -----------------------------------------------------------------------------------------

    def summary(self, valid_particles: int, depleted: bool) -> Estimate:
        """Moments at the pose of the last update (``self.pose``)."""
        m = self._moments
        self.kern.particle_summary(self.states, *self.pose, m, self._bearings)
        mean, r = float(m[0]), min(float(m[1]), 1.0)
        return Estimate(
            alpha_mean=mean,
            alpha_std=math.sqrt(max(-2.0 * math.log(max(r, 1e-300)), 0.0)),
            alpha_min=mean + float(m[2]),
            alpha_max=mean + float(m[3]),
            d_mean=float(m[4]),
            d_std=float(m[5]),
            kappa_mean=float(m[6]),
            kappa_std=float(m[7]),
            valid_particles=int(valid_particles),
            depletions=self.depletions,
            depleted=depleted,
            nearest_mean_x=float(m[8]),
            nearest_mean_y=float(m[9]),
        )

    @property
    def alpha(self) -> np.ndarray:
        """(N,) bearing of each particle's nearest point seen from the vehicle at the last update,
        relative to its heading, rad in [-pi, pi) (computed on demand: the update needs only its
        side, and the estimate's moments come from the unit vectors)."""
        x, y, theta = self.pose
        return (np.arctan2(self.qy - y, self.qx - x) - theta + math.pi) % (2.0 * math.pi) - math.pi

    def view(self) -> ParticleView:
        return ParticleView(self.qx, self.qy, self.d, self.alpha, self.kappa, self.seg, self.frac)

    def hypotheses_sample(self, k: int) -> np.ndarray:
        """(min(k, N), M, 2) polylines of an evenly spaced subset, for telemetry and plots."""
        idx = np.linspace(0, self.n - 1, num=min(k, self.n)).astype(np.int64)
        return np.stack([self.px[idx], self.py[idx]], axis=-1)
