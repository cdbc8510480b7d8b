"""Values that cross the core's boundary: what goes into a control step and what comes out.

All in the map frame (x east, y north, heading CCW from east), SI units, times in seconds on the
injected clock (simulated, recorded or the vehicle's time_boot_ms / 1000).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np


@dataclass(frozen=True)
class Measurement:
    """One rangefinder reading: minimum distance and the side of the nearest point."""

    t: float  # s
    d: float  # m, d_meas
    side: int  # +1 right, -1 left (paper's Gamma_meas)
    valid: bool = True


@dataclass(frozen=True)
class Pose:
    """Vehicle pose and forward speed from odometry, at the time of a measurement."""

    t: float  # s
    x: float  # m, east
    y: float  # m, north
    theta: float  # rad, CCW from east
    v: float  # m/s, forward speed (along the heading; negative backing up)


@dataclass(frozen=True)
class Setpoint:
    """Forward speed to reach by the end of the control period, and yaw rate held over it."""

    v: float  # m/s
    yaw_rate: float  # rad/s, map frame (CCW positive)

    @staticmethod
    def stop() -> Setpoint:
        return Setpoint(0.0, 0.0)


@dataclass(frozen=True)
class Estimate:
    """Summary of the particle filter after an update (section III-A)."""

    alpha_mean: float  # rad, bearing of the nearest point relative to the heading (circular mean)
    alpha_std: float  # rad, circular spread
    alpha_min: float  # rad, extremes of the particles' bearings (relative to alpha_mean, unwrapped)
    alpha_max: float  # rad
    d_mean: float  # m
    d_std: float  # m
    kappa_mean: float  # rad/m, signed curvature at the nearest point (+ = bends left along travel)
    kappa_std: float  # rad/m
    valid_particles: int  # particles that matched this measurement before resampling
    depletions: int  # total re-initialisations so far
    depleted: bool  # this update re-initialised the filter
    nearest_mean_x: float  # m, c: mean of the particles' nearest points
    nearest_mean_y: float  # m


@dataclass
class PlanDiagnostics:
    """What the planner considered and chose (sections III-B to III-D)."""

    safe_radius: float  # m, d_meas - Delta_d_meas - d0
    line_angle: float  # rad, map-frame angle of the convergence dividing line (theta + mean alpha)
    candidate_first_dv: np.ndarray  # (C,) m/s, speed change over the first planning step
    candidate_lambda: np.ndarray  # (C,) Lambda of eq. (8) (NaN for rotate-in-place/recovery)
    candidate_cost: np.ndarray  # (C,) eq. (4) cost, +inf where infeasible or not scored (cannot be chosen)
    candidate_feasible: np.ndarray  # (C,) bool
    candidate_paths: np.ndarray  # (C, S, 2) m, planned positions at the path samples
    chosen: int  # index into candidates, -1 when the fallback was used
    chosen_path: np.ndarray  # (S', 2) m, the trajectory being executed
    fallback: bool  # no candidate feasible: previous trajectory shifted by one period
    recovery: bool  # the recovery move was used
    # the geofence (companion.core.fence, Planner.set_fence) removed every candidate that was
    # otherwise feasible: the vehicle is stopping (or stopped) at the fence
    fence_limited: bool = False
    latency_s: float = 0.0  # s, the reading-to-setpoint delay the safe disks accounted for (Planner.latency_margin)


@dataclass
class StepResult:
    """Output of one control step."""

    setpoint: Setpoint
    estimate: Estimate | None
    plan: PlanDiagnostics | None
    status: str  # "ok", "fallback", "depleted", "invalid_measurement", "stale", ...
    timings_ms: dict[str, float] = field(default_factory=dict)  # estimator/planner wall times
    extra: dict[str, Any] = field(default_factory=dict)


@dataclass
class HypothesisArrays:
    """What the cost needs of the estimator: polylines (N, M), nearest segment/fraction (N,),
    and the distinct hypotheses: representative indices (U,) and their multiplicities (U,)."""

    px: np.ndarray
    py: np.ndarray
    seg: np.ndarray
    frac: np.ndarray
    representatives: np.ndarray
    counts: np.ndarray
