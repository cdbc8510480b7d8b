"""The virtual rangefinder (``companion sim --attach``) against this project's SITL standing in for
an external vehicle: it follows the vehicle's pose, its DISTANCE_SENSOR (component 158) is routed to
another client of the vehicle, and its ground truth matches the vehicle's."""

from __future__ import annotations

import math
import time

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as m2
from test_sitl_support import make_world, wait_for

from protocols.mavlink_contract import VIRTUAL_RANGEFINDER_COMPONENT_ID
from sim.attach import VirtualRangefinder
from sim.scenarios import get_scenario
from sim.sitl import SitlVehicle


def test_virtual_rangefinder_follows_the_external_vehicle():
    # the stand-in vehicle streams no rangefinder of its own: DISTANCE_SENSOR interval -1
    with (
        SitlVehicle(world=make_world(1), listen="udpin:127.0.0.1:0", speedup=10.0, intervals_ms={132: -1}) as sitl,
        VirtualRangefinder(f"udpout:127.0.0.1:{sitl.port}", get_scenario("simple"), seed=3) as vr,
    ):
        gcs = mavutil.mavlink_connection(f"udpout:127.0.0.1:{sitl.port}", source_system=255, source_component=190)
        gcs.mav.heartbeat_send(m2.MAV_TYPE_GCS, m2.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        ds = gcs.recv_match(type="DISTANCE_SENSOR", blocking=True, timeout=5)
        assert ds is not None
        assert (ds.get_srcSystem(), ds.get_srcComponent()) == (sitl.sysid, VIRTUAL_RANGEFINDER_COMPONENT_ID)
        assert ds.orientation in (2, 6) and ds.signal_quality == 0
        # pose streams were requested at the sensor rate
        assert sitl.link.interval_ms(m2.MAVLINK_MSG_ID_LOCAL_POSITION_NED) == 100
        # drive the vehicle a little, then let it stop
        gcs.mav.command_long_send(sitl.sysid, 1, 176, 0, 1, 15, 0, 0, 0, 0, 0)
        gcs.mav.command_long_send(sitl.sysid, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
        assert wait_for(lambda: sitl.armed and sitl.mode == "GUIDED")
        start = sitl.time_s
        while sitl.time_s - start < 2.0:
            gcs.mav.set_position_target_local_ned_send(
                0, sitl.sysid, 1, 8, 0x05C7, 0, 0, 0, 0.5, 0, 0, 0, 0, 0, 0, -0.3
            )
            time.sleep(0.01)
        gcs.mav.command_long_send(sitl.sysid, 1, 400, 0, 0, 0, 0, 0, 0, 0, 0)
        assert wait_for(lambda: not sitl.armed and sitl.truth().v == 0.0)
        t_stop = sitl.time_s
        assert wait_for(lambda: vr.truth().time_boot_ms >= t_stop * 1000 + 200, timeout=5)
        st, at = sitl.truth(), vr.truth()
        assert math.hypot(st.x - at.x, st.y - at.y) < 1e-4  # float32 on the wire
        assert at.distance == pytest.approx(st.distance, abs=1e-4)
        assert abs(at.d_meas - at.distance) <= 0.1 + 1e-9  # SensorParams noise bound
        assert at.readings >= 20 and vr.counters.readings_sent == at.readings
        # readings follow the vehicle clock: one per 0.1 s of vehicle time
        span_s = (at.time_boot_ms - 0) / 1000.0
        assert at.readings <= span_s * 10 + 2
        gcs.close()


class _NullLink:
    stream = False

    def __init__(self):
        self.sent = 0

    def send(self, packet: bytes) -> None:
        self.sent += 1


def _circle_spec(direction: str):
    from sim.obstacles import parse_obstacle

    return parse_obstacle(
        {"name": "c", "shape": {"type": "circle", "center": [0.0, 0.0], "radius": 1.0}, "direction": direction}
    )


@pytest.mark.parametrize("direction", ["ccw", "cw"])
def test_virtual_rangefinder_counts_laps_and_clearance_from_the_poses(direction):
    """Lap progress, lap time, min clearance and readings below d0 from a known external path: a
    circle of radius 2.2 m around a 1 m circle (1.2 m clearance), once in the obstacle's direction,
    then one pose 0.2 m from it."""
    from protocols import frames

    vr = VirtualRangefinder("udpin:127.0.0.1:0", _circle_spec(direction), laps=1.0, target_system=1)
    vr._link = _NullLink()
    sgn = 1.0 if direction == "ccw" else -1.0
    t_ms = 0
    for _ in range(5):  # standing still first: no progress, not moving
        vr._yaw = 0.0
        vr._on_pose(t_ms, *frames.map_to_ned_xy(2.2, 0.0))
        t_ms += 100
    n = 400  # one lap in 40 s of vehicle time
    for k in range(1, n + 11):
        a = sgn * 2.0 * math.pi * k / n
        vr._on_pose(t_ms, *frames.map_to_ned_xy(2.2 * math.cos(a), 2.2 * math.sin(a)))
        t_ms += 100
    s = vr.summary()
    assert s["laps"] == pytest.approx((n + 10) / n, abs=1e-6)
    assert s["min_clearance"] == pytest.approx(1.2, abs=1e-6) and s["collisions"] == 0
    assert s["first_ms"] == 0 and s["moving_ms"] == 600  # the second step is the first >= 0.05 m away
    assert abs(s["lap_done_ms"] - (500 + (n - 1) * 100)) <= 100  # k = n closes the lap (float rounding: +-1)
    assert s["lap_time_s"] == pytest.approx((s["lap_done_ms"] - 600) / 1000.0)
    assert vr._link.sent == s["readings"] == n + 15
    vr._on_pose(t_ms, *frames.map_to_ned_xy(1.2, 0.0))
    s = vr.summary()
    assert s["collisions"] == 1 and s["min_clearance"] == pytest.approx(0.2, abs=1e-6)


def test_virtual_rangefinder_reports_the_longest_stall_after_the_first_movement():
    """Standing 8 s before moving (the arming wait: not a stall), then round the circle with a 5 s
    halt half way: the longest stall is the halt, plus the time the last 0.05 m took before it."""
    from protocols import frames

    vr = VirtualRangefinder("udpin:127.0.0.1:0", _circle_spec("ccw"), laps=1.0, target_system=1)
    vr._link = _NullLink()
    vr._yaw = 0.0
    t_ms, n = 0, 400
    for _ in range(80):
        vr._on_pose(t_ms, *frames.map_to_ned_xy(2.2, 0.0))
        t_ms += 100
    for k in range(1, n + 11):
        a = 2.0 * math.pi * k / n
        for _ in range(50 if k == n // 2 else 1):  # 5 s at the same pose half way
            vr._on_pose(t_ms, *frames.map_to_ned_xy(2.2 * math.cos(a), 2.2 * math.sin(a)))
            t_ms += 100
    s = vr.summary()
    step = 2.0 * math.pi / n  # m of the 1 m circle's arc per 0.1 s
    assert s["laps"] >= 1.0
    assert 4.9 <= s["max_stall_s"] <= 4.9 + 0.1 * math.ceil(0.05 / step) + 1e-6, s["max_stall_s"]


def test_place_start_puts_the_scenario_start_at_the_vehicle_pose():
    """--place-start 0,0,353: the vehicle at its local origin heading 353 deg is at the scenario's
    start pose (1.2 m out, obstacle on the left for ccw); driving along that heading advances the lap."""
    from protocols import frames

    spec = get_scenario("complex")
    vr = VirtualRangefinder("udpin:127.0.0.1:0", spec, place_start=(0.0, 0.0, 353.0), target_system=1, seed=0)
    vr._link = _NullLink()
    vr._yaw = math.radians(353.0)
    heading = frames.yaw_ned_to_heading(vr._yaw)
    for k in range(11):  # 1 m along the heading, 0.1 m per reading
        x, y = 0.1 * k * math.cos(heading), 0.1 * k * math.sin(heading)
        vr._on_pose(100 * k, *frames.map_to_ned_xy(x, y))
        if k == 0:
            t0 = vr.truth()
            assert (t0.x, t0.y) == pytest.approx((spec.start.x, spec.start.y), abs=1e-9)
            assert t0.theta == pytest.approx(spec.start.theta, abs=1e-9)
            assert t0.distance == pytest.approx(1.2, abs=1e-6) and t0.side == -1  # left: ccw
    s = vr.summary()
    assert s["progress_m"] == pytest.approx(1.0, abs=0.05) and s["min_clearance"] == pytest.approx(1.2, abs=1e-3)
    with pytest.raises(ValueError):
        VirtualRangefinder("udpin:127.0.0.1:0", spec, place_start=(0.0, math.nan, 0.0))
