"""Sector sensors (companion.mavlink.sectors, sim.sensor.SectorSensor): the minimum and side derived from
ArduPilot proximity sectors and OBSTACLE_DISTANCE, against the true geometry, and the stated bound."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as m2

from companion.core.config import VehicleParams
from companion.mavlink.link import CompanionLink, LinkConfig
from companion.mavlink.sectors import (
    PROXIMITY_WIDTH,
    QUANTISATION_M,
    derive_minimum,
    effective_delta_d_meas,
    proximity_bearings,
    sector_side,
)
from sim.scenarios import SCENARIOS, get_scenario
from sim.sensor import SectorSensor, SensorParams, side_of
from sim.vehicle_protocol import VehicleLink, VehicleLinkConfig
from sim.vehicle_telemetry import RangeReading

DEG = math.pi / 180.0


def test_sector_sides():
    b = proximity_bearings()
    assert [sector_side(x, PROXIMITY_WIDTH / 2) for x in b] == [0, +1, +1, +1, 0, -1, -1, -1]
    # 72 x 5 deg centred on the heading: the elements at 0 and 180 deg straddle, the rest do not
    sides = [sector_side(i * 5 * DEG, 2.5 * DEG) for i in range(72)]
    assert sides[0] == 0 and sides[36] == 0 and set(sides[1:36]) == {+1} and set(sides[37:]) == {-1}


def test_derive_minimum_rules():
    far = [5.0] * 8
    d = list(far)
    d[2] = 1.0  # right
    m = derive_minimum(d, proximity_bearings(), PROXIMITY_WIDTH, min_distance=0.05, max_distance=20)
    assert (m.d, m.side, m.side_known, m.sector, m.valid) == (1.0, +1, True, 2, True)
    assert m.bearing_error == pytest.approx(22.5 * DEG)
    d = list(far)
    d[0], d[7] = 1.0, 1.2  # ahead, the left neighbour nearer: guessed left
    m = derive_minimum(d, proximity_bearings(), PROXIMITY_WIDTH, min_distance=0.05, max_distance=20)
    assert (m.d, m.side, m.side_known, m.valid) == (1.0, -1, False, True)
    d[7], d[1] = 5.0, 1.2  # ahead, the right neighbour nearer: right
    assert derive_minimum(d, proximity_bearings(), PROXIMITY_WIDTH, min_distance=0.05, max_distance=20).side == +1
    d = list(far)
    d[4], d[3] = 1.0, 1.1  # behind, the back-right neighbour nearer: right
    assert derive_minimum(d, proximity_bearings(), PROXIMITY_WIDTH, min_distance=0.05, max_distance=20).side == +1
    d[3], d[5] = 5.0, 1.1  # behind, back-left nearer: left
    assert derive_minimum(d, proximity_bearings(), PROXIMITY_WIDTH, min_distance=0.05, max_distance=20).side == -1
    # nothing in range in some sectors: they constrain nothing
    d = [math.inf] * 8
    d[6] = 2.0
    m = derive_minimum(d, proximity_bearings(), PROXIMITY_WIDTH, min_distance=0.05, max_distance=20)
    assert (m.d, m.side, m.valid) == (2.0, -1, True)
    # an unknown sector, a reading below min_distance, or a gap in coverage: not a certified minimum
    known = [True] * 8
    known[3] = False
    assert not derive_minimum(
        far, proximity_bearings(), PROXIMITY_WIDTH, min_distance=0.05, max_distance=20, known=known
    ).valid
    assert not derive_minimum(
        [0.01] + far[1:], proximity_bearings(), PROXIMITY_WIDTH, min_distance=0.05, max_distance=20
    ).valid
    assert not derive_minimum(
        far[:7], proximity_bearings()[:7], PROXIMITY_WIDTH, min_distance=0.05, max_distance=20
    ).valid
    assert not derive_minimum(
        [math.inf] * 8, proximity_bearings(), PROXIMITY_WIDTH, min_distance=0.05, max_distance=20
    ).valid


def _poses(spec, rng, n):
    """Random poses 0.35 .. 3 m from the boundary, random headings."""
    ob = spec.obstacle
    pts = ob.polyline(0.05)
    out = []
    while len(out) < n:
        i = rng.integers(len(pts))
        nx, ny = rng.normal(size=2)
        r = rng.uniform(0.35, 3.0)
        x, y = pts[i, 0] + r * nx / math.hypot(nx, ny), pts[i, 1] + r * ny / math.hypot(nx, ny)
        if ob.nearest(x, y)[2] < 0.35 or ob.contains(x, y):
            continue
        out.append((x, y, rng.uniform(-math.pi, math.pi)))
    return out


@pytest.mark.parametrize("form", ["proximity", "obstacle-distance"])
@pytest.mark.parametrize("scenario", sorted(SCENARIOS))
def test_derived_minimum_against_the_truth_and_the_stated_bound(form, scenario):
    """The derived minimum is within the sensor's bound b + 0.005 m (cm rounding) of the true one;
    the true nearest point lies within half a sector's width of the chosen sector's centre whenever
    that sector holds it; a known side is the true side there."""
    spec = get_scenario(scenario)
    rng = np.random.default_rng(7)
    b = 0.1
    sensor = SectorSensor(SensorParams(noise_bound=b), np.random.default_rng(3), form, spec.obstacle)
    exact = SectorSensor(SensorParams(noise_bound=0.0), np.random.default_rng(3), form, spec.obstacle)
    bound = effective_delta_d_meas(b)
    assert bound == pytest.approx(b + QUANTISATION_M)
    worst, worst_exact, same_sector, side_checked = 0.0, 0.0, 0, 0
    for x, y, th in _poses(spec, rng, 60):
        qx, qy, d_true, _ = spec.obstacle.nearest(x, y)
        r = sensor.read(x, y, th, spec.obstacle)
        assert r.valid
        worst = max(worst, abs(r.d_meas - d_true))
        e = exact.read(x, y, th, spec.obstacle)
        worst_exact = max(worst_exact, abs(e.d_meas - d_true))
        # the sector holding the true nearest point, and the chosen (smallest) one of the exact sensor
        true_bearing = th - math.atan2(qy - y, qx - x)
        k_true = int(exact.sector_of(np.array([true_bearing]))[0])
        k = int(np.argmin(e.distances))
        # whichever sector wins holds a boundary point within the rounding (exact) / 2 x the bound
        # (noisy) of the true minimum: the bearing it gives is that point's
        mins, _ = exact.true_minima(x, y, th, spec.obstacle)
        assert mins[k] <= d_true + 2 * QUANTISATION_M + 1e-3
        assert mins[int(np.argmin(r.distances))] <= d_true + 2 * bound + 1e-3
        if k == k_true:
            same_sector += 1
            centre = math.radians(exact.offset_deg + k * exact.width_deg)
            off = math.remainder(true_bearing - centre, 2 * math.pi)
            assert abs(off) <= math.radians(exact.width_deg) / 2 + 1e-9
            if sector_side(centre, math.radians(exact.width_deg) / 2) != 0:
                assert e.side == side_of(x, y, th, qx, qy)
                side_checked += 1
    assert worst <= bound + 1e-3, worst  # 1e-3: the boundary sampled every 1 cm (sim.sensor)
    assert worst_exact <= QUANTISATION_M + 1e-3, worst_exact
    assert same_sector >= 10 and side_checked >= 5, (same_sector, side_checked)


def _sector_frames(form: str, sectors_m, tbm: int = 1000):
    v = VehicleLink(VehicleLinkConfig(sensor_form=form), VehicleParams())
    return [bytes(m.pack(v._mav)) for m in v.encode_sectors(RangeReading(0, 1, True, tuple(sectors_m)), tbm)]


def test_link_derives_readings_from_proximity_and_obstacle_distance():
    d8 = [3.0, 2.5, 0.84, 2.0, 4.0, math.inf, 5.0, 6.0]
    link = CompanionLink(LinkConfig(sensor_form="proximity"))
    frames = _sector_frames("proximity", d8)
    assert len(frames) == 8
    events = []
    for f in frames[:7]:
        events += link.receive_datagram(f, 0.0)
    assert events == []  # a set completes with its 8th sector
    (r,) = link.receive_datagram(frames[7], 0.0)
    assert (r.d, r.side, r.valid, r.orientation, r.side_known) == (0.84, +1, True, 2, True)
    # a set that misses a sector: invalid (the missing one could hold the nearest point)
    frames = _sector_frames("proximity", d8, tbm=1100)
    ev = []
    for f in frames[:5]:
        ev += link.receive_datagram(f, 0.0)
    ev += link.receive_datagram(_sector_frames("proximity", d8, tbm=1200)[0], 0.0)
    assert len(ev) == 1 and not ev[0].valid and link.counters.incomplete_sector_sets == 1
    # in the distance form, proximity sectors (ids 10..17) are not side readings, even the one at
    # YAW_90: it is the minimum of its own sector only
    plain = CompanionLink(LinkConfig())
    got = [e for f in _sector_frames("proximity", d8) for e in plain.receive_datagram(f, 0.0)]
    assert plain.counters.not_side_readings == 8 and got == []

    d72 = [5.0] * 72
    d72[60] = 1.23  # 300 deg: left
    link = CompanionLink(LinkConfig(sensor_form="obstacle-distance"))
    (frame,) = _sector_frames("obstacle-distance", d72)
    (r,) = link.receive_datagram(frame, 0.0)
    assert (r.d, r.side, r.valid, r.time_boot_ms) == (1.23, -1, True, 1000)
    assert r.bearing_error == pytest.approx(2.5 * DEG)


def test_obstacle_distance_unknown_elements_and_earth_frame():
    ap = m2.MAVLink(None, srcSystem=1, srcComponent=1)

    def od(dist, frame=m2.MAV_FRAME_BODY_FRD, t_us=2_000_000, offset=0.0):
        return bytes(ap.obstacle_distance_encode(t_us, 0, dist, 5, 5, 2000, 5.0, offset, frame).pack(ap))

    link = CompanionLink(LinkConfig(sensor_form="obstacle-distance"))
    dist = [500] * 72
    dist[10] = 65535  # unknown
    (r,) = link.receive_datagram(od(dist), 0.0)
    assert not r.valid
    # 3-degree elements: 72 of them cover only 216 deg -> not a certified minimum
    bad = bytes(
        ap.obstacle_distance_encode(3_000_000, 0, [500] * 72, 3, 5, 2000, 3.0, 0.0, m2.MAV_FRAME_BODY_FRD).pack(ap)
    )
    (r,) = link.receive_datagram(bad, 0.0)
    assert not r.valid
    # earth frame (index 0 = north): with the vehicle heading east (yaw 90 deg), an obstacle to the
    # south (180 deg) is on its right
    link.receive_datagram(bytes(ap.local_position_ned_encode(4000, 0, 0, 0, 0, 0, 0).pack(ap)), 0.0)
    link.receive_datagram(bytes(ap.attitude_encode(4000, 0, 0, math.pi / 2, 0, 0, 0).pack(ap)), 0.0)
    dist = [900] * 72
    dist[36] = 150
    (r,) = link.receive_datagram(od(dist, m2.MAV_FRAME_LOCAL_NED, 4_000_000), 0.0)
    assert (r.d, r.side, r.valid, r.side_known) == (1.5, +1, True, True)


# Laps with each sector form: tests/test_profiles.py::test_demo_laps_simple_with_each_identity_and_form


def test_side_hysteresis_keeps_the_side_within_the_margin():
    d = [5.0] * 8
    d[2], d[6] = 1.00, 0.95  # two walls within the noise: the left reads nearer
    args = dict(min_distance=0.05, max_distance=20)
    assert derive_minimum(d, proximity_bearings(), PROXIMITY_WIDTH, **args).side == -1
    m = derive_minimum(d, proximity_bearings(), PROXIMITY_WIDTH, prefer_side=+1, side_margin=0.21, **args)
    assert (m.side, m.side_known, m.d) == (+1, True, 0.95)  # the distance stays the global minimum
    d[6] = 0.70  # beyond the margin: the side flips
    m = derive_minimum(d, proximity_bearings(), PROXIMITY_WIDTH, prefer_side=+1, side_margin=0.21, **args)
    assert (m.side, m.d) == (-1, 0.70)
