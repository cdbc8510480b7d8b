"""Independent clients fly the SITL's multicopter identities: MAVSDK (written for PX4) the PX4
one (discover, arm, take off, offboard, velocity-body), pymavlink's ``mavutil`` the ArduCopter one
(mode mapping by vehicle type, GUIDED, arm, MAV_CMD_NAV_TAKEOFF). Outcomes from the SITL's truth.

MAVSDK runs in a subprocess so that a crash of its native library cannot take pytest down."""

from __future__ import annotations

import json
import math
import subprocess
import sys
import time

import pytest
from pymavlink import mavutil
from test_sitl_support import make_world

from sim.sitl import SitlVehicle

PX4_CLIENT = r"""
import json, math, sys, time
from mavsdk import Mavsdk, Configuration, ComponentType
from mavsdk.plugins.telemetry import Telemetry, FlightMode
from mavsdk.plugins.action import Action
from mavsdk.plugins.offboard import Offboard, VelocityBodyYawspeed

url = sys.argv[1]
out = {}
m = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
m.add_any_connection(url)
system = m.first_autopilot(10.0)
out["discovered"] = system is not None
if system is None:
    print(json.dumps(out)); sys.exit(0)
tel, act, off = Telemetry(system), Action(system), Offboard(system)
def wait(pred, t=10.0):
    end = time.time() + t
    while time.time() < end:
        try:
            if pred(): return True
        except Exception: pass
        time.sleep(0.05)
    return False
out["mode_hold"] = wait(lambda: tel.flight_mode() == FlightMode.HOLD)  # AUTO.LOITER
try:
    act.set_takeoff_altitude(3.0); out["set_alt"] = "ok"
except Exception as e:
    out["set_alt"] = repr(e)
try:
    act.arm(); out["arm"] = "ok"
except Exception as e:
    out["arm"] = repr(e)
try:
    act.takeoff(); out["takeoff"] = "ok"
except Exception as e:
    out["takeoff"] = repr(e)
out["mode_takeoff"] = wait(lambda: tel.flight_mode() == FlightMode.TAKEOFF, 5.0)
out["climbed"] = wait(lambda: tel.position().relative_altitude_m > 2.9 and tel.flight_mode() == FlightMode.HOLD, 15.0)
out["in_air"] = wait(lambda: tel.in_air(), 5.0)
out["alt_takeoff"] = tel.position().relative_altitude_m
# MAVSDK's usual sequence: one setpoint, then start at once (PX4 needs one within COM_OF_LOSS_T)
off.set_velocity_body(VelocityBodyYawspeed(0.0, 0.0, 0.0, 0.0))
try:
    off.start(); out["offboard_start"] = "ok"
except Exception as e:
    out["offboard_start"] = repr(e)
out["mode_offboard"] = wait(lambda: tel.flight_mode() == FlightMode.OFFBOARD)
t0 = time.time()
while time.time() - t0 < 2.0:
    off.set_velocity_body(VelocityBodyYawspeed(0.6, 0.0, 0.0, -20.0))  # 0.6 m/s, turning left (CCW)
    time.sleep(0.05)
pv = tel.position_velocity_ned()
out["vel"] = [pv.velocity.north_m_s, pv.velocity.east_m_s]
out["alt_flying"] = tel.position().relative_altitude_m
print(json.dumps(out), flush=True)
import os
os._exit(0)
"""


def _mavsdk_available() -> str | None:
    r = subprocess.run(
        [sys.executable, "-c", "import mavsdk; from mavsdk import Mavsdk"], capture_output=True, text=True, timeout=60
    )
    return None if r.returncode == 0 else (r.stderr.strip().splitlines() or ["import failed"])[-1]


def test_mavsdk_flies_the_px4_identity(tmp_path):
    reason = _mavsdk_available()
    if reason is not None:
        pytest.skip(f"mavsdk cannot run here: {reason}")
    script = tmp_path / "mavsdk_px4.py"
    script.write_text(PX4_CLIENT)
    with SitlVehicle(
        world=make_world(1), listen="udpin:127.0.0.1:0", speedup=1.0, autopilot="px4", vehicle_type="copter"
    ) as sitl:
        r = subprocess.run(
            [sys.executable, str(script), f"udpout://127.0.0.1:{sitl.port}"],
            capture_output=True,
            text=True,
            timeout=120,
        )
        lines = [ln for ln in r.stdout.splitlines() if ln.startswith("{")]
        assert lines, f"MAVSDK client printed nothing (rc {r.returncode}): {r.stderr[-2000:]}"
        out = json.loads(lines[-1])
        tr = sitl.truth()
        c = sitl.counters
        start = sitl.world.start
    assert out["discovered"] and out["mode_hold"], out
    assert c["offboard_refused"] == 0, out  # MAVSDK's sequence is accepted the first time
    assert out["set_alt"] == "ok" and out["arm"] == "ok" and out["takeoff"] == "ok", out
    assert out["mode_takeoff"] and out["climbed"] and out["in_air"], out
    assert out["alt_takeoff"] == pytest.approx(3.0, abs=0.05)  # MIS_TAKEOFF_ALT, set by MAVSDK
    assert out["offboard_start"] == "ok" and out["mode_offboard"], out
    assert math.hypot(*out["vel"]) == pytest.approx(0.6, abs=0.05)
    assert out["alt_flying"] == pytest.approx(3.0, abs=0.05)  # at a steady altitude
    assert tr.v == pytest.approx(0.6, abs=1e-5) and tr.altitude == pytest.approx(3.0, abs=0.05)
    assert math.remainder(tr.theta - start.theta, 2 * math.pi) > 0.3  # yawspeed -20 deg/s NED: left
    assert c["takeoffs"] == 1 and c["setpoints_accepted"] > 10 and c["setpoints_bad_mask"] == 0


def test_mavutil_flies_the_copter_identity_through_guided_takeoff():
    """pymavlink's own client: it recognises a copter from the HEARTBEAT (its mode mapping for
    MAV_TYPE_QUADROTOR has GUIDED = 4), sets the mode, arms, takes off with NAV_TAKEOFF."""
    with SitlVehicle(world=make_world(1), listen="udpin:127.0.0.1:0", speedup=4.0, vehicle_type="copter") as sitl:
        m = mavutil.mavlink_connection(f"udpout:127.0.0.1:{sitl.port}", source_system=255, source_component=190)
        try:
            m.mav.heartbeat_send(6, 8, 0, 0, 0)
            hb = m.wait_heartbeat(timeout=5)
            assert hb is not None and m.flightmode == "STABILIZE"
            assert m.mode_mapping()["GUIDED"] == 4 and m.mode_mapping()["LAND"] == 9

            def ack(cmd, timeout=3.0):
                end = time.monotonic() + timeout
                while time.monotonic() < end:
                    a = m.recv_match(type="COMMAND_ACK", blocking=True, timeout=0.2)
                    if a is not None and a.command == cmd:
                        return a.result
                raise AssertionError(f"no COMMAND_ACK for {cmd}")

            m.set_mode("GUIDED")
            assert ack(176) == 0  # pymavlink sends MAV_CMD_DO_SET_MODE
            m.arducopter_arm()
            assert ack(400) == 0
            m.mav.command_long_send(m.target_system, m.target_component, 22, 0, 0, 0, 0, 0, 0, 0, 2.5)
            assert ack(22) == 0
            end = time.monotonic() + 10
            alt = 0.0
            while time.monotonic() < end and alt < 2.49:
                g = m.recv_match(type="GLOBAL_POSITION_INT", blocking=True, timeout=0.5)
                if g is not None:
                    alt = g.relative_alt / 1000.0
            assert alt == pytest.approx(2.5, abs=0.01)
            ess = m.recv_match(type="EXTENDED_SYS_STATE", blocking=True, timeout=3)
            assert ess is not None and ess.landed_state == 2  # MAV_LANDED_STATE_IN_AIR
            hb = m.recv_match(type="HEARTBEAT", blocking=True, timeout=3)
            assert m.flightmode == "GUIDED" and m.motors_armed()
            # and back down: LAND mode by name, touchdown, disarmed
            m.set_mode("LAND")
            assert sitl.wait_until(lambda s: not s.armed, 15.0)
            assert sitl.altitude_m == pytest.approx(0.0, abs=1e-6)
        finally:
            m.close()
