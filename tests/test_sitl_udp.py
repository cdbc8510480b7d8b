"""The SITL over UDP loopback, driven by pymavlink's mavutil (an independent MAVLink client)."""

from __future__ import annotations

import math
import os
import random
import socket
import subprocess
import sys
import time

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as m2
from test_sitl_support import make_world, wait_for

from sim.sitl import SitlVehicle

MASK = 0x05C7


def client(port: int, sysid: int = 255, compid: int = 190):
    c = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=sysid, source_component=compid)
    c.mav.heartbeat_send(m2.MAV_TYPE_GCS, m2.MAV_AUTOPILOT_INVALID, 0, 0, 0)  # client sends first
    return c


def ack(c, command, timeout=3.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        m = c.recv_match(type="COMMAND_ACK", blocking=True, timeout=0.2)
        if m is not None and m.command == command:
            return m.result
    raise AssertionError(f"no COMMAND_ACK for {command}")


def command(c, target, cmd, p1=0.0, p2=0.0, tries=3):
    """COMMAND_LONG with retries, as ground stations do over lossy UDP. Returns the MAV_RESULT."""
    for _ in range(tries):
        c.mav.command_long_send(target, 1, cmd, 0, p1, p2, 0, 0, 0, 0, 0)
        try:
            return ack(c, cmd, timeout=1.0)
        except AssertionError:
            continue
    raise AssertionError(f"no COMMAND_ACK for {cmd} after {tries} tries")


def setpoint(c, target, vx, yaw_rate_ned, t_ms=0, mask=MASK, frame=m2.MAV_FRAME_BODY_NED):
    c.mav.set_position_target_local_ned_send(t_ms, target, 1, frame, mask, 0, 0, 0, vx, 0, 0, 0, 0, 0, 0, yaw_rate_ned)


@pytest.fixture
def sitl():
    with SitlVehicle(world=make_world(seed=1), listen="udpin:127.0.0.1:0", speedup=10.0) as s:
        yield s


def test_pymavlink_client_flies_the_vehicle(sitl):
    c = client(sitl.port)
    hb = c.wait_heartbeat(timeout=5)
    assert hb is not None and hb.get_srcSystem() == sitl.sysid
    assert c.mode_mapping()["GUIDED"] == 15 and c.flightmode == "HOLD"
    ds = c.recv_match(type="DISTANCE_SENSOR", blocking=True, timeout=3)
    tr = sitl.truth()
    assert ds is not None and ds.orientation in (2, 6) and ds.min_distance == 5 and ds.max_distance == 2000
    assert abs(ds.current_distance / 100 - tr.distance) <= 0.1 + 0.02  # noise bound 0.1 m, plus motion
    c.set_mode("GUIDED")
    assert ack(c, m2.MAV_CMD_DO_SET_MODE) == m2.MAV_RESULT_ACCEPTED
    c.mav.command_long_send(sitl.sysid, 1, m2.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
    assert ack(c, m2.MAV_CMD_COMPONENT_ARM_DISARM) == m2.MAV_RESULT_ACCEPTED
    assert wait_for(lambda: sitl.armed and sitl.mode == "GUIDED")
    hb = c.recv_match(type="HEARTBEAT", blocking=True, timeout=3)
    assert wait_for(lambda: c.recv_match(type="HEARTBEAT", blocking=True, timeout=1) and c.motors_armed(), 3)
    assert c.flightmode == "GUIDED"
    # forward at 0.5 m/s turning clockwise (NED yaw rate +0.2 -> map -0.2) for 3 simulated s
    t0 = sitl.truth()
    start = sitl.time_s
    while sitl.time_s - start < 3.0:
        setpoint(c, sitl.sysid, 0.5, 0.2)
        time.sleep(0.01)
    t1 = sitl.truth()
    assert t1.v == pytest.approx(0.5, abs=1e-6)
    turned = math.remainder(t1.theta - t0.theta, 2 * math.pi)
    assert turned < -0.3  # clockwise in the map frame
    assert math.hypot(t1.x - t0.x, t1.y - t0.y) > 0.8
    while True:  # skip telemetry queued in the socket before the move
        lp = c.recv_match(type="LOCAL_POSITION_NED", blocking=True, timeout=2)
        if lp.time_boot_ms >= round(t1.t * 1000) - 100:
            break
    assert math.hypot(lp.vx, lp.vy) == pytest.approx(0.5, abs=0.05)
    # setpoints stop -> after the 3 s timeout the vehicle brakes to rest
    assert wait_for(lambda: sitl.truth().v == 0.0, timeout=3)
    assert sitl.counters["setpoint_timeouts"] == 1
    c.close()


def test_bad_input_is_ignored_counted_and_limits_hold(sitl):
    c = client(sitl.port)
    c.wait_heartbeat(timeout=5)
    assert command(c, sitl.sysid, m2.MAV_CMD_DO_SET_MODE, 1, 15) == m2.MAV_RESULT_ACCEPTED
    assert command(c, sitl.sysid, m2.MAV_CMD_COMPONENT_ARM_DISARM, 1) == m2.MAV_RESULT_ACCEPTED
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rng = random.Random(7)
    codec = m2.MAVLink(None, srcSystem=42, srcComponent=1)
    good = bytes(
        codec.set_position_target_local_ned_encode(0, sitl.sysid, 1, 8, MASK, 0, 0, 0, 0.3, 0, 0, 0, 0, 0, 0, 0).pack(
            codec
        )
    )
    for i in range(300):
        kind = i % 6
        if kind == 0:
            pkt = bytes(rng.getrandbits(8) for _ in range(rng.randint(1, 300)))
        elif kind == 1:
            pkt = good[: rng.randint(1, len(good) - 1)]
        elif kind == 2:
            b = bytearray(good)
            b[rng.randint(10, len(b) - 1)] ^= 0x5A
            pkt = bytes(b)
        elif kind == 3:  # for another system
            pkt = bytes(
                codec.set_position_target_local_ned_encode(
                    0, sitl.sysid + 1, 1, 8, MASK, 0, 0, 0, 0.8, 0, 0, 0, 0, 0, 0, 0.8
                ).pack(codec)
            )
        elif kind == 4:  # NaN / inf
            pkt = bytes(
                codec.set_position_target_local_ned_encode(
                    0, sitl.sysid, 1, 8, MASK, 0, 0, 0, float("nan"), 0, 0, 0, 0, 0, 0, float("inf")
                ).pack(codec)
            )
        else:  # absurd
            pkt = bytes(
                codec.set_position_target_local_ned_encode(
                    0, sitl.sysid, 1, 8, MASK, 0, 0, 0, 1e9 * rng.choice((1, -1)), 0, 0, 0, 0, 0, 0, -1e9
                ).pack(codec)
            )
        raw.sendto(pkt, ("127.0.0.1", sitl.port))
        if i % 20 == 0:
            time.sleep(0.01)
            tr = sitl.truth()
            assert 0.0 <= tr.v <= 0.8 + 1e-9 and abs(sitl.world.state.yaw_rate) <= 0.8 + 1e-9
    raw.close()
    time.sleep(0.3)
    assert sitl.running and sitl.error is None
    cn = sitl.counters
    assert cn["bad_frames"] >= 40 and cn["truncated"] >= 20
    assert cn["other_target"] >= 50 and cn["setpoints_nonfinite"] >= 50 and cn["setpoints_clipped"] >= 50
    # still answers a normal client
    assert command(c, sitl.sysid, m2.MAV_CMD_COMPONENT_ARM_DISARM, 0) == m2.MAV_RESULT_ACCEPTED
    c.close()


def test_two_instances_do_not_interfere():
    with (
        SitlVehicle(world=make_world(1), instance=0, sysid=11, listen="udpin:127.0.0.1:0", speedup=10) as a,
        SitlVehicle(world=make_world(2), instance=1, sysid=11, listen="udpin:127.0.0.1:0", speedup=10) as b,
    ):
        assert (a.sysid, b.sysid) == (11, 12) and a.port != b.port
        ca, cb = client(a.port), client(b.port)
        ha, hb = ca.wait_heartbeat(timeout=5), cb.wait_heartbeat(timeout=5)
        assert (ha.get_srcSystem(), hb.get_srcSystem()) == (11, 12)
        for c, s in ((ca, a), (cb, b)):
            assert command(c, s.sysid, 176, 1, 15) == 0
            assert command(c, s.sysid, 400, 1) == 0
        # drive only A; commands for A's sysid sent to B's port are ignored by B
        start = a.time_s
        while a.time_s - start < 1.5:
            setpoint(ca, a.sysid, 0.6, 0.0)
            setpoint(cb, a.sysid, 0.6, 0.0)
            time.sleep(0.01)
        assert a.truth().v > 0.3 and b.truth().v == 0.0
        assert b.counters["other_target"] > 0 and b.counters["setpoints_accepted"] == 0
        ca.close()
        cb.close()


def _lockstep_run(seed: int, steps: int):
    """A trivial lockstep client: answer each DISTANCE_SENSOR with a setpoint carrying its stamp."""
    with SitlVehicle(world=make_world(seed), listen="udpin:127.0.0.1:0", lockstep=True) as s:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.settimeout(2.0)
        codec = m2.MAVLink(None, srcSystem=s.sysid, srcComponent=191)
        parser = m2.MAVLink(None)

        def send(msg):
            sock.sendto(bytes(msg.pack(codec)), ("127.0.0.1", s.port))
            codec.seq = (codec.seq + 1) % 256

        send(codec.heartbeat_encode(18, 8, 0, 0, 0))
        engaged = False
        answered = 0
        t_wall = None
        t_sim0 = None
        done = False
        while not done:
            data, _ = sock.recvfrom(65535)
            for m in parser.parse_buffer(data) or []:
                if m.get_type() != "DISTANCE_SENSOR":
                    continue
                if not engaged:
                    send(codec.command_long_encode(s.sysid, 1, 176, 0, 1, 15, 0, 0, 0, 0, 0))
                    send(codec.command_long_encode(s.sysid, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0))
                    engaged = True
                    continue
                if t_wall is None:
                    t_wall, t_sim0 = time.perf_counter(), m.time_boot_ms
                k = (m.time_boot_ms - t_sim0) // 100  # commands depend only on steps since engaging
                if k == steps:  # the state after the last answered step; the SITL now waits for us
                    done = True
                    break
                vx = 0.2 + 0.5 * ((k * 7919) % 13) / 13  # deterministic in the reading's stamp
                yr = 0.6 * math.sin(k / 9.0)
                send(
                    codec.set_position_target_local_ned_encode(
                        m.time_boot_ms, s.sysid, 1, 8, MASK, 0, 0, 0, vx, 0, 0, 0, 0, 0, 0, yr
                    )
                )
                answered += 1
        truth = s.truth()
        c = s.counters
        wall = time.perf_counter() - t_wall
        sim = steps * 0.1
        sock.close()
    return truth, c, answered / wall, sim / wall, t_sim0


def test_lockstep_is_reproducible_and_fast():
    steps = 300
    t1, c1, rate1, rtf1, s01 = _lockstep_run(5, steps)
    t2, c2, rate2, rtf2, s02 = _lockstep_run(5, steps)
    # engaging may land on a different idle period in each run (5 ms idle waits); the vehicle is at
    # rest until then, so the truth after the same commands must be bit-identical
    assert c1["lockstep_timeouts"] == 0 and c1["lockstep_matched"] >= steps - 1
    assert (t1.x, t1.y, t1.theta, t1.v, t1.distance, t1.progress_m) == (
        t2.x,
        t2.y,
        t2.theta,
        t2.v,
        t2.distance,
        t2.progress_m,
    )
    assert t1.t - s01 / 1000 == pytest.approx(t2.t - s02 / 1000)
    print(
        f"\nlockstep: {rate1:.0f} / {rate2:.0f} steps/s, real-time factor {rtf1:.1f}x / {rtf2:.1f}x "
        f"(sensor period 0.1 s, trivial client)"
    )


def test_cli_runs_and_rejects_bad_obstacle(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text('{"shape": {"type": "circle", "radius": -1, "center": [0, 0]}}')
    env = dict(os.environ)
    r = subprocess.run(
        [sys.executable, "-m", "companion", "sim", "--obstacle", str(bad)],
        capture_output=True,
        text=True,
        timeout=60,
        env=env,
    )
    assert r.returncode == 2 and "error" in r.stderr
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "companion",
            "sim",
            "--scenario",
            "simple",
            "--listen",
            "udpin:127.0.0.1:0",
            "--lockstep",
            "--duration",
            "2",
            "--json",
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 0, r.stderr
    first = r.stdout.splitlines()[0]
    assert "listening on udpin:127.0.0.1:" in first and "sysid 1" in first
