"""Minimum distance and side from sector sensors: ArduPilot proximity sectors and OBSTACLE_DISTANCE.

Pure functions, no I/O (``companion.mavlink.link`` feeds them). Body frame, as the paper's measurement:
a sector's direction ``bearing`` is measured clockwise from the vehicle's heading, radians, like
MAVLink's MAV_SENSOR_ROTATION_YAW_* and OBSTACLE_DISTANCE angles; its width is ``width``.

Forms (``--sensor``):

- ``proximity``: ArduPilot re-streams its proximity sensor as 8 DISTANCE_SENSOR messages,
  orientation = sector 0..7 (MAV_SENSOR_ROTATION_NONE .. YAW_315), sector k centred at k * 45 deg
  clockwise from the heading, 45 deg wide, each the minimum inside its sector (companion/DESIGN.md §6).
- ``obstacle-distance``: OBSTACLE_DISTANCE (330): ``distances[72]`` in cm, element i centred at
  ``angle_offset + i * increment`` deg (``increment_f`` when non-zero, else ``increment``),
  clockwise; in MAV_FRAME_BODY_FRD relative to the heading, in MAV_FRAME_LOCAL_NED /
  MAV_FRAME_GLOBAL relative to north (the caller converts with the vehicle's yaw).
  UINT16_MAX = unknown (not measured), ``max_distance + 1`` = nothing within range.

Validity (safety first): the derived reading is a certified minimum only when the sectors cover
the whole circle and none is unknown; a sector set with a gap, an unknown element or a reading
below ``min_distance`` is invalid (the service then holds: sensor_stale). A sector reporting
"nothing within range" constrains nothing (its minimum is beyond ``max_distance``).

The error bound that remains (stated, and checked in ``tests/test_sectors.py`` against the true
minimum):

- Range. If every sector reports the minimum inside it within the sensor's bound ``b``
  (``r_k`` in ``[m_k - b, m_k + b]``), the smallest report is within ``b`` of the true minimum
  ``min_k m_k``: the sector holding the true nearest point reports at most ``d + b``, and no sector
  reports below ``d - b``. So a sector's angular width adds **no** range error to the minimum;
  what is added is the centimetre rounding of both messages (``QUANTISATION_M``, 0.005 m). The
  bound the estimator must trust is :func:`effective_delta_d_meas` = ``b + 0.005`` m; the
  service checks that the configured Delta_d_meas is not below it for the sensor bound it is told
  (the safety disk d_meas - Delta_d_meas - d0 then still lies inside the obstacle-free disk).
  A source that reports one ray per sector (not its minimum) is **not** covered: a convex obstacle
  between two rays is missed entirely, an unbounded error; use minimum-per-sector sources.
- Bearing. The nearest point lies inside the chosen sector: within ``width / 2`` of its centre
  (22.5 deg for proximity sectors, 2.5 deg for 72 x 5 deg). With noise, a sector whose true
  minimum is within ``2 b`` of the global one can win instead; its bearing is then that sector's.
- Side (the paper's Gamma_meas, +1 right, -1 left). Exact when the chosen sector lies entirely on
  one side of the centre line (proximity sectors 1-3 right, 5-7 left). A sector that straddles
  the heading or the tail (proximity sectors 0 and 4, the OBSTACLE_DISTANCE elements containing
  0 or 180 deg) has no side: :func:`derive_minimum` then gives the side of the nearer of the two
  neighbouring sectors and says so (``side_known`` False; counted by the link as
  ``side_guessed``); ``companion.mavlink.link`` keeps the last side that was known instead whenever there
  is one, and ``companion.mavlink.service`` gives the filter the side of its own mean bearing (the
  reading then constrains the range only). The SITL's OBSTACLE_DISTANCE centres its elements at
  2.5 + 5 i deg, so none straddles.
- Side hysteresis (``side_margin``, ``--sector-side-margin``): in a concave corner two walls read
  within the noise of each other and the noisy minimum flips sides from reading to reading, which
  rejects the filter's particles again and again. Measured on ``complex`` (5000 particles, noise
  0.1 m, 72 x 5 deg, 2026-12-17): without it the vehicle stalled in the notch (0.34 laps in
  400 s, 18 depletions); with a margin of 2 b + 0.01 = 0.21 m it lapped in 160.3 s (1 depletion).
  The distance reported stays the global minimum, so the safety disk is unchanged. The side feeds
  only the filter's particle rejection, never the safety disk, so a wrong guess can cost a
  re-initialisation (a depletion), not safety.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

QUANTISATION_M = 0.005  # half a centimetre: both messages carry whole cm
UINT16_MAX = 65535
PROXIMITY_SECTORS = 8
PROXIMITY_WIDTH = 2.0 * math.pi / PROXIMITY_SECTORS  # 45 deg


@dataclass(frozen=True)
class SectorMinimum:
    """What a sector set says about the nearest obstacle point."""

    d: float  # m, the smallest sector distance (inf when no sector sees anything)
    side: int  # +1 right, -1 left (guessed from the neighbours when not side_known)
    side_known: bool  # False: the chosen sector straddles the heading or the tail
    bearing: float  # rad, centre of the chosen sector, clockwise from the heading, [-pi, pi)
    bearing_error: float  # rad, half the chosen sector's width: the nearest point is within it
    sector: int  # index of the chosen sector (-1 if none)
    valid: bool  # a certified minimum (full coverage, nothing unknown, within [min, max])


def effective_delta_d_meas(sensor_bound_m: float) -> float:
    """The Delta_d_meas a sector form needs: the sensor's own bound plus the cm rounding (m)."""
    return float(sensor_bound_m) + QUANTISATION_M


def _wrap(a):
    return (np.asarray(a, dtype=float) + math.pi) % (2.0 * math.pi) - math.pi


def sector_side(bearing: float, half_width: float) -> int:
    """+1 if the sector [bearing +- half_width] (clockwise from the heading) lies entirely right
    of the centre line, -1 entirely left, 0 if it straddles the heading or the tail."""
    b = float(_wrap(bearing))
    lo, hi = b - half_width, b + half_width
    eps = 1e-9
    if lo >= -eps and hi <= math.pi + eps:
        return +1
    if lo >= -math.pi - eps and hi <= eps:
        return -1
    return 0


def derive_minimum(
    distances_m,
    bearings,
    width: float,
    *,
    min_distance: float,
    max_distance: float,
    known=None,
    prefer_side: int | None = None,
    side_margin: float = 0.0,
) -> SectorMinimum:
    """Minimum distance, side and bearing of a sector set.

    distances_m : (n,) m; ``inf`` (or anything > max_distance) = nothing within range.
    bearings : (n,) rad, sector centres clockwise from the heading. width : rad, each sector's.
    known : (n,) bool or None (all known); an unknown sector makes the set invalid.
    prefer_side, side_margin : side hysteresis. When a sector entirely on ``prefer_side`` reads
    within ``side_margin`` m of the minimum, that side is reported (the distance stays the global
    minimum). Two walls within the noise of each other (a concave corner) then do not flip the
    side at every reading; with ``side_margin`` = 2 b + 0.01 m a flip needs more than the noise can
    explain, and a filter whose Delta_d_meas >= side_margin + b still holds the preferred wall.
    Coverage: the n sectors must span the full circle (n * width >= 2 pi, within 1e-6)."""
    d = np.asarray(distances_m, dtype=float)
    b = _wrap(bearings)
    n = d.size
    kn = np.ones(n, dtype=bool) if known is None else np.asarray(known, dtype=bool)
    covered = n > 0 and n * width >= 2.0 * math.pi - 1e-6
    unknown = bool((~kn).any()) or bool(np.isnan(d).any())
    too_close = bool((kn & (d < min_distance)).any())
    in_range = kn & np.isfinite(d) & (d <= max_distance)
    if n == 0 or not in_range.any():
        return SectorMinimum(math.inf, +1, False, 0.0, width / 2, -1, False)
    dd = np.where(in_range, d, np.inf)
    k = int(np.argmin(dd))
    side = sector_side(float(b[k]), width / 2)
    side_known = side != 0
    if not side_known:
        # straddles the heading or the tail: take the side of the nearer neighbour (by bearing)
        order = np.argsort(b)
        pos = int(np.nonzero(order == k)[0][0])
        left_n, right_n = order[(pos - 1) % n], order[(pos + 1) % n]  # counter-clockwise, clockwise
        dl, dr = dd[left_n], dd[right_n]
        ahead = abs(float(b[k])) < math.pi / 2
        # ahead: the clockwise neighbour is on the right; behind, the clockwise one is on the left
        cw_side = +1 if ahead else -1
        side = cw_side if dr <= dl else -cw_side
    if prefer_side in (-1, +1) and side_margin > 0 and side != prefer_side:
        pref = [i for i in range(n) if np.isfinite(dd[i]) and sector_side(float(b[i]), width / 2) == prefer_side]
        if pref:
            i = min(pref, key=lambda j: dd[j])
            if dd[i] <= dd[k] + side_margin:
                side, side_known = prefer_side, True
    valid = covered and not unknown and not too_close
    return SectorMinimum(float(dd[k]), int(side), side_known, float(b[k]), width / 2, k, valid)


def proximity_bearings() -> np.ndarray:
    """Centres of ArduPilot's 8 proximity sectors: orientation k -> k * 45 deg clockwise."""
    return np.arange(PROXIMITY_SECTORS) * PROXIMITY_WIDTH


def obstacle_distance_geometry(n: int, increment_deg: float, angle_offset_deg: float) -> tuple[np.ndarray, float]:
    """(bearings (n,) rad clockwise from the 0-reference, width rad) of OBSTACLE_DISTANCE elements."""
    width = math.radians(increment_deg)
    return np.radians(angle_offset_deg + np.arange(n) * increment_deg), width


def obstacle_distance_elements(
    distances_cm, max_distance_cm: int, increment: int, increment_f: float
) -> tuple[np.ndarray, np.ndarray, float, int]:
    """Decode OBSTACLE_DISTANCE's array: (distances m with inf = nothing in range, known mask,
    increment deg, number of elements used). Elements beyond 360 deg of coverage are not used;
    a message with no increment covers nothing."""
    inc = float(increment_f) if increment_f and math.isfinite(increment_f) and increment_f > 0 else float(increment)
    raw = np.asarray(distances_cm, dtype=np.int64)
    if not inc > 0:
        return np.zeros(0), np.zeros(0, dtype=bool), 0.0, 0
    n = min(raw.size, int(math.floor(360.0 / inc + 1e-9)))
    raw = raw[:n]
    known = raw != UINT16_MAX
    d = np.where(raw > max_distance_cm, np.inf, raw / 100.0)
    return d, known, inc, n
