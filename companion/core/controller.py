"""One control step of the boundary follower: measurement and pose in, setpoint and diagnostics out.

This is the pure core that the closed loop (``simulate``), the MAVLink service (``run``,
``demo``) and ``replay --verify`` all call the same way. No I/O, no clock: time arrives in the
inputs; randomness comes from one ``numpy.random.Generator`` seeded once.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from companion.core import kernels, reference
from companion.core.config import Params
from companion.core.estimator import BoundaryEstimator
from companion.core.planner import HypothesisArrays, Planner
from companion.core.types import Measurement, Pose, StepResult

_BACKENDS = {"numba": kernels, "numpy": reference}  # the compiled kernels and their numpy twins


class BoundaryFollower:
    """Particle-filter estimator + receding-horizon planner (Hoy & Ahmad, ICCA 2014).

    ``step`` is called once per control period with the latest measurement and the pose at its
    time. The same seed and the same inputs give the same setpoints.
    """

    name = "pf"

    def __init__(
        self, params: Params, seed: int = 0, *, timing: bool = True, hypotheses_sample: int = 0, backend: str = "numba"
    ):
        """backend: "numba" (compiled kernels) or "numpy" (their twins, for checks and bench)."""
        if backend not in _BACKENDS:
            raise ValueError(f"backend must be 'numba' or 'numpy', got {backend!r}")
        self.kern = _BACKENDS[backend]
        self.backend = backend
        self.params = params
        self.seed = int(seed)
        self.timing = timing
        self.hypotheses_sample = int(hypotheses_sample)
        self.fence = None  # companion.core.fence.FenceZones (set_fence), kept over reset()
        self.fence_margin = 0.0
        self.reset()

    def reset(self) -> None:
        """Forget everything (fresh estimator), e.g. after a link loss."""
        self.rng = np.random.default_rng(self.seed)
        self.estimator = BoundaryEstimator(self.params.estimator, self.params.gamma_trans, self.rng, self.kern)
        self.planner = Planner(self.params, self.kern)
        self.planner.set_fence(self.fence, self.fence_margin)
        self.steps = 0

    def set_fence(self, zones, margin_m: float = 0.0) -> None:
        """Keep every plan inside the geofence ``zones`` (a ``companion.core.fence.FenceZones`` in
        the map frame, or None for none) by ``margin_m`` m (``Planner.set_fence``); kept over
        :meth:`reset`. Call between steps."""
        self.fence = zones
        self.fence_margin = float(margin_m)
        self.planner.set_fence(zones, margin_m)

    @property
    def depletions(self) -> int:
        return self.estimator.depletions

    @property
    def fallbacks(self) -> int:
        return self.planner.fallbacks

    def step(self, meas: Measurement, pose: Pose) -> StepResult:
        self.steps += 1
        if not meas.valid or not np.isfinite(meas.d) or meas.side not in (-1, 1):
            # no usable reading: keep to the last probational trajectory, which ends at rest
            # inside the last safe disk (the stop that stays safe)
            sp, path = self.planner.fallback_setpoint()
            return StepResult(sp, None, None, "invalid_measurement", {}, {"path": path, "step": self.steps})
        clock = time.perf_counter if self.timing else (lambda: 0.0)
        t0 = clock()
        est = self.estimator.update(pose.x, pose.y, pose.theta, meas.d, meas.side)
        t1 = clock()
        e = self.estimator
        rep, counts = e.distinct()
        hyp = HypothesisArrays(e.px, e.py, e.seg, e.frac, rep, counts)
        sp, plan = self.planner.plan(pose.x, pose.y, pose.theta, pose.v, meas.d, est, hyp)
        t2 = clock()
        status = (
            "depleted" if est.depleted else ("fallback" if plan.fallback else ("recovery" if plan.recovery else "ok"))
        )
        extra: dict[str, Any] = {"step": self.steps}
        if self.hypotheses_sample:
            extra["hypotheses"] = e.hypotheses_sample(self.hypotheses_sample)
        return StepResult(
            setpoint=sp,
            estimate=est,
            plan=plan,
            status=status,
            timings_ms={"estimator": (t1 - t0) * 1e3, "planner": (t2 - t1) * 1e3, "update": (t2 - t0) * 1e3},
            extra=extra,
        )


def warm_up(params: Params) -> None:
    """Load (or compile) every kernel once on a throwaway controller of a few particles, so the
    first real reading is answered in milliseconds instead of after the cache load (and a lockstep
    SITL never times out waiting for it)."""
    from dataclasses import replace

    small = replace(params, estimator=replace(params.estimator, n_particles=16))
    ctrl = BoundaryFollower(small, seed=0, timing=False)
    for k in range(3):
        ctrl.step(Measurement(0.1 * k, 1.2, 1), Pose(0.1 * k, 0.0, 0.02 * k, 0.0, 0.2))
    # the cost kernels run only when some candidate is feasible: call them directly too
    e = ctrl.estimator
    rep, counts = e.distinct()
    hyp = HypothesisArrays(e.px, e.py, e.seg, e.frac, rep, counts)
    path = np.zeros((1, ctrl.planner.S + 1, 2))
    ctrl.planner.costs(path, np.zeros(1), hyp)
    hyp_copies = HypothesisArrays(e.px, e.py, e.seg, e.frac, rep[:-1], np.r_[counts[:-2], counts[-2:].sum()])
    ctrl.planner.costs(path, np.zeros(1), hyp_copies)  # the weighted branch (copies present)
