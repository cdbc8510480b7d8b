"""MAVSDK (the native C++ core of the ``mavsdk`` Python package) drives the SITL over UDP.

MAVSDK runs in a subprocess so that a crash of its native library cannot take pytest down. It must
discover the vehicle, read position, attitude, flight mode and the distance sensor, arm, start
offboard (MAVSDK maps it to GUIDED on ArduPilot) and move the vehicle with velocity-body commands.
"""

from __future__ import annotations

import json
import math
import socket
import subprocess
import sys

import pytest
from test_sitl_support import make_world

from sim.sitl import SitlVehicle

CLIENT = r"""
import json, math, sys, time
from mavsdk import Mavsdk, Configuration, ComponentType
from mavsdk.plugins.telemetry import Telemetry, FlightMode
from mavsdk.plugins.action import Action
from mavsdk.plugins.offboard import Offboard, VelocityBodyYawspeed

url = sys.argv[1]
out = {}
m = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
out["add_connection"] = str(m.add_any_connection(url))
system = m.first_autopilot(10.0)
out["discovered"] = system is not None
if system is None:
    print(json.dumps(out)); sys.exit(0)
tel, act, off = Telemetry(system), Action(system), Offboard(system)
def wait(pred, t=5.0):
    end = time.time() + t
    while time.time() < end:
        try:
            if pred(): return True
        except Exception: pass
        time.sleep(0.05)
    return False
out["mode_hold"] = wait(lambda: tel.flight_mode() == FlightMode.HOLD)
out["pos_ok"] = wait(lambda: not math.isnan(tel.position_velocity_ned().position.north_m))
pv = tel.position_velocity_ned()
out["pos0"] = [pv.position.north_m, pv.position.east_m]
out["ds_ok"] = wait(lambda: tel.distance_sensor().current_distance_m > 0)
out["ds"] = tel.distance_sensor().current_distance_m
out["yaw_deg"] = tel.attitude_euler().yaw_deg
try:
    act.arm(); out["arm"] = "ok"
except Exception as e:
    out["arm"] = repr(e)
out["armed"] = wait(lambda: tel.armed())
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
out["pos1"] = [pv.position.north_m, pv.position.east_m]
print(json.dumps(out), flush=True)
import os
os._exit(0)
"""


def _mavsdk_available() -> str | None:
    r = subprocess.run(
        [sys.executable, "-c", "import mavsdk; from mavsdk import Mavsdk"], capture_output=True, text=True, timeout=60
    )
    return None if r.returncode == 0 else (r.stderr.strip().splitlines() or ["import failed"])[-1]


_REASON = _mavsdk_available()
pytestmark = pytest.mark.skipif(_REASON is not None, reason=f"mavsdk cannot run here: {_REASON}")


def _free_udp_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def _run_client(tmp_path, url: str) -> dict:
    script = tmp_path / "mavsdk_client.py"
    script.write_text(CLIENT)
    r = subprocess.run([sys.executable, str(script), url], capture_output=True, text=True, timeout=90)
    lines = [ln for ln in r.stdout.splitlines() if ln.startswith("{")]
    assert lines, f"MAVSDK client printed nothing (rc {r.returncode}): {r.stderr[-2000:]}"
    return json.loads(lines[-1])


def _check(out: dict, sitl: SitlVehicle) -> None:
    assert out["discovered"], out
    assert out["mode_hold"] and out["pos_ok"] and out["ds_ok"], out
    start = sitl.world.start
    assert out["pos0"] == pytest.approx([start.y, start.x], abs=1e-3)  # NED north = map y
    assert out["ds"] == pytest.approx(1.2, abs=0.11)  # default start 1.2 m from the boundary, noise 0.1
    assert math.remainder(math.radians(out["yaw_deg"]) - (math.pi / 2 - start.theta), 2 * math.pi) == pytest.approx(
        0, abs=1e-3
    )
    assert out["arm"] == "ok" and out["armed"], out
    assert out["offboard_start"] == "ok" and out["mode_offboard"], out
    assert math.hypot(*out["vel"]) == pytest.approx(0.6, abs=0.05)
    tr = sitl.truth()
    assert tr.v == pytest.approx(0.6, abs=1e-5)
    turned = math.remainder(tr.theta - start.theta, 2 * math.pi)
    assert turned > 0.3  # MAVSDK yawspeed -20 deg/s (NED) is a left (counter-clockwise) turn
    assert sitl.counters["setpoints_accepted"] > 10 and sitl.counters["setpoints_bad_mask"] == 0


def test_mavsdk_udpout_to_sitl_server(tmp_path):
    with SitlVehicle(world=make_world(1), listen="udpin:127.0.0.1:0", speedup=1.0) as sitl:
        out = _run_client(tmp_path, f"udpout://127.0.0.1:{sitl.port}")
        _check(out, sitl)


def test_sitl_pushes_to_mavsdk_udpin(tmp_path):
    port = _free_udp_port()
    with SitlVehicle(world=make_world(1), connect=[f"udpout:127.0.0.1:{port}"], speedup=1.0) as sitl:
        out = _run_client(tmp_path, f"udpin://127.0.0.1:{port}")
        _check(out, sitl)
