"""``companion run`` as a process (SIGTERM: last zero setpoint, exit 0) and waiting for the pilot."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

from pymavlink.dialects.v20 import common as m2
from test_service_support import Rig, command, gcs

from sim.sensor import SensorParams
from sim.sitl import SitlVehicle
from sim.wiretap import WireTap


def test_sigterm_sends_a_last_zero_setpoint_and_exits_0(tmp_path):
    sitl = SitlVehicle(
        scenario="simple",
        seed=2,
        listen="udpin:127.0.0.1:0",
        lockstep=True,
        lockstep_timeout_s=0.25,
        sensor=SensorParams(noise_bound=0.1),
    )
    tap = WireTap(sitl.transport)
    sitl.transport = tap
    setpoints = []
    parser = m2.MAVLink(None)

    def observe(frame: bytes) -> None:
        for m in parser.parse_buffer(frame) or []:
            if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED":
                setpoints.append((m.vx, m.yaw_rate))

    tap.observe_in = observe
    url = sitl.url
    with sitl:
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "companion",
                "run",
                "--connect",
                url,
                "--engage",
                "--particles",
                "200",
                "--no-zenoh",
                "--log-dir",
                str(tmp_path),
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            env=env,
            cwd=tmp_path,
        )
        try:
            end = time.monotonic() + 90
            while time.monotonic() < end and not (sitl.counters["setpoints_accepted"] > 20 and sitl.truth().v > 0.1):
                assert proc.poll() is None, proc.stdout.read()
                time.sleep(0.05)
            assert sitl.truth().v > 0.1, "the service never got the vehicle moving"
            proc.send_signal(signal.SIGTERM)
            out, _ = proc.communicate(timeout=30)
        finally:
            if proc.poll() is None:
                proc.kill()
        assert proc.returncode == 0, out
        time.sleep(0.3)
        assert setpoints[-1] == (0.0, 0.0)
        assert sitl.link.command(sitl.t_ms) == (0.0, 0.0)  # the vehicle is commanded to stop
        assert "stopped: last zero setpoint sent" in out
        assert "commanding" in out
        logs = list(tmp_path.glob("*.mcap"))
        assert logs, "a log was written"
        from companion.telemetry import logreader

        rec = logreader.read_messages(logs[0])  # closed properly after SIGTERM
        assert rec.complete and any(m.topic == "mavlink/out" for m in rec.messages)


def test_without_engage_it_waits_for_the_pilot():
    with Rig(engage=False) as rig:
        rig.wait(lambda: rig.state == "waiting_for_pilot", 20, "waiting_for_pilot")
        time.sleep(1.0)
        assert rig.sitl.mode == "HOLD" and not rig.sitl.armed  # never engages by itself
        assert rig.service.stats.setpoints == 0
        c = gcs(rig.sitl.port)
        try:
            assert command(c, rig.sitl.sysid, m2.MAV_CMD_DO_SET_MODE, 1, 15) == m2.MAV_RESULT_ACCEPTED
            assert command(c, rig.sitl.sysid, m2.MAV_CMD_COMPONENT_ARM_DISARM, 1) == m2.MAV_RESULT_ACCEPTED
            rig.engaged_and_moving()
        finally:
            c.close()
        assert rig.service.stats.controller_resets == 0
