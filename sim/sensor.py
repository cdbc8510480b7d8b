"""Simulated minimum-distance sensor: distance to the nearest obstacle point and its side.

The reading is the true distance plus uniform noise in [-noise_bound, +noise_bound], clipped at 0
(companion/DESIGN.md §3: noise within the bound keeps the filter's guarantee, so ``noise_bound`` must be
<= the estimator's Delta_d_meas; that is the caller's choice and is not enforced here). The side is
the paper's Gamma_meas: +1 when the nearest point is right of the centre line, -1 left.
Map frame: x east, y north, heading CCW from east.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from protocols.errors import FieldError
from sim.shapes import Obstacle


@dataclass(frozen=True)
class SensorParams:
    noise_bound: float = 0.1  # m, half-width of the uniform noise; must be <= Delta_d_meas (0.4 m, Fig. 5)
    min_distance: float = 0.05  # m, readings below are invalid
    max_distance: float = 20.0  # m, readings beyond are invalid
    rate_hz: float = 10.0  # Hz, one reading per control period (0.1 s, paper section V)

    def __post_init__(self) -> None:
        for name in ("noise_bound", "min_distance", "max_distance", "rate_hz"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise FieldError(f"sensor.{name}", f"must be a finite number, got {v!r}")
        if self.noise_bound < 0 or self.min_distance < 0:
            raise FieldError("sensor.noise_bound" if self.noise_bound < 0 else "sensor.min_distance", "must be >= 0")
        if self.max_distance <= self.min_distance:
            raise FieldError("sensor.max_distance", f"must be > min_distance ({self.min_distance})")
        if self.rate_hz <= 0:
            raise FieldError("sensor.rate_hz", "must be > 0")


@dataclass(frozen=True)
class SensorReading:
    d_meas: float  # m, measured distance (>= 0)
    side: int  # +1 nearest point right of the centre line, -1 left (Gamma_meas)
    valid: bool  # d_meas within [min_distance, max_distance]
    true_distance: float  # m, for evaluation only


def side_of(x: float, y: float, theta: float, qx: float, qy: float) -> int:
    """+1 if (qx, qy) is right of the line through (x, y) along theta, -1 if left.
    A point exactly on the centre line (ahead or behind) counts as right."""
    cross = math.cos(theta) * (qy - y) - math.sin(theta) * (qx - x)
    return -1 if cross > 0.0 else 1


class RangeSensor:
    """Draws one uniform noise sample per reading from the injected generator, valid or not, so
    the noise sequence does not depend on the geometry."""

    def __init__(self, params: SensorParams, rng: np.random.Generator):
        self.params = params
        self.rng = rng

    def read(self, x: float, y: float, theta: float, obstacle: Obstacle) -> SensorReading:
        qx, qy, d, _ = obstacle.nearest(x, y)
        b = self.params.noise_bound
        noise = float(self.rng.uniform(-b, b)) if b > 0 else 0.0
        d_meas = max(0.0, d + noise)
        valid = self.params.min_distance <= d_meas <= self.params.max_distance
        return SensorReading(d_meas=d_meas, side=side_of(x, y, theta, qx, qy), valid=valid, true_distance=d)


# --- sector sensors (``--sensor proximity`` / ``obstacle-distance``; companion.mavlink.sectors) ----------

SECTOR_LAYOUTS = {
    # form: (number of sectors, width deg, centre of sector 0 deg clockwise from the heading)
    "proximity": (8, 45.0, 0.0),  # ArduPilot's proximity sectors, orientation = sector
    "obstacle-distance": (72, 5.0, 2.5),  # OBSTACLE_DISTANCE, 72 x 5 deg from 0 to 360, MAV_FRAME_BODY_FRD
}
BOUNDARY_SPACING_M = 0.01  # boundary sampled every 1 cm for the per-sector minimum


@dataclass(frozen=True)
class SectorSensorReading:
    """One sector set, body frame (bearings clockwise from the heading), and what it implies.

    ``d_meas``, ``side``, ``valid`` are the minimum derived by ``companion.mavlink.sectors.derive_minimum``
    (what the service will derive), so the SITL can use it like a :class:`SensorReading`."""

    distances: tuple  # (n,) m measured per sector; inf = nothing within max_distance
    true_min: tuple  # (n,) m true minimum inside each sector; inf = no boundary in the sector
    width_deg: float
    offset_deg: float
    d_meas: float
    side: int
    valid: bool
    true_distance: float  # m, the true minimum over all directions


class SectorSensor:
    """A 360-degree minimum-per-sector sensor: each sector reports the true minimum distance of
    the boundary inside it plus its own uniform noise in [-noise_bound, noise_bound] (one draw per
    sector per reading, valid or not, from the injected generator), clipped at 0. The minimum
    inside a sector comes from boundary points every ``BOUNDARY_SPACING_M`` and the exact nearest
    point (so the overall minimum is exact; a sector's own minimum is within ~1e-4 m at the
    distances flown)."""

    def __init__(self, params: SensorParams, rng: np.random.Generator, form: str, obstacle: Obstacle):
        if form not in SECTOR_LAYOUTS:
            raise FieldError("sensor", f"must be one of {sorted(SECTOR_LAYOUTS)}, got {form!r}")
        self.params = params
        self.rng = rng
        self.form = form
        self.n, self.width_deg, self.offset_deg = SECTOR_LAYOUTS[form]
        self._pts = obstacle.polyline(BOUNDARY_SPACING_M)

    def sector_of(self, bearing_cw: np.ndarray) -> np.ndarray:
        """Sector index of body bearings (rad, clockwise from the heading)."""
        k = np.floor((np.degrees(bearing_cw) - self.offset_deg) / self.width_deg + 0.5)
        return np.mod(k, self.n).astype(np.int64)

    def true_minima(self, x: float, y: float, theta: float, obstacle: Obstacle) -> tuple[np.ndarray, float]:
        dx, dy = self._pts[:, 0] - x, self._pts[:, 1] - y
        dist = np.hypot(dx, dy)
        bearing = theta - np.arctan2(dy, dx)  # clockwise from the heading
        mins = np.full(self.n, np.inf)
        np.minimum.at(mins, self.sector_of(bearing), dist)
        qx, qy, d, _ = obstacle.nearest(x, y)
        k = int(self.sector_of(np.array([theta - math.atan2(qy - y, qx - x)]))[0])
        mins[k] = min(mins[k], d)
        return mins, float(d)

    def read(self, x: float, y: float, theta: float, obstacle: Obstacle) -> SectorSensorReading:
        from companion.mavlink.sectors import derive_minimum

        mins, d = self.true_minima(x, y, theta, obstacle)
        b = self.params.noise_bound
        noise = self.rng.uniform(-b, b, self.n) if b > 0 else np.zeros(self.n)
        meas = np.maximum(0.0, mins + noise)
        meas = np.where(meas > self.params.max_distance, np.inf, meas)
        meas = np.round(meas * 100.0) / 100.0  # whole centimetres, as both messages carry them
        bearings = np.radians(self.offset_deg + np.arange(self.n) * self.width_deg)
        m = derive_minimum(
            meas,
            bearings,
            math.radians(self.width_deg),
            min_distance=self.params.min_distance,
            max_distance=self.params.max_distance,
        )
        return SectorSensorReading(
            tuple(float(v) for v in meas),
            tuple(float(v) for v in mins),
            self.width_deg,
            self.offset_deg,
            m.d,
            m.side,
            m.valid,
            d,
        )
