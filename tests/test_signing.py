"""MAVLink 2 signing (companion.mavlink.signing): key files, the in-memory pair, and end to end over UDP:
a signed SITL + signed service fly; an unsigned pymavlink client can neither arm nor command the
signed SITL; a captured signed setpoint replayed later is refused; the signed service refuses an
unsigned vehicle."""

from __future__ import annotations

import hashlib
import math
import subprocess
import sys
import threading
import time
from dataclasses import replace

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as m2

from companion.commands.closed_loop import make_controller
from companion.core.config import Params, with_overrides
from companion.mavlink.link import CompanionLink, LinkConfig
from companion.mavlink.service import CompanionService, ServiceConfig
from companion.mavlink.signing import key_from_text, load_key, timestamp_at
from companion.mavlink.transport import Transport
from protocols.errors import FieldError
from sim.sensor import SensorParams
from sim.sitl import SitlVehicle
from sim.vehicle_protocol import VehicleLink, VehicleLinkConfig
from sim.vehicle_telemetry import RangeReading, VehicleSnapshot
from sim.wiretap import WireTap

KEY = hashlib.sha256(b"test key").digest()
OTHER = hashlib.sha256(b"another key").digest()


# --- key files ----------------------------------------------------------------------------------


def test_key_file_hex_or_passphrase(tmp_path):
    hexkey = "00112233445566778899aabbccddeeff" * 2
    assert key_from_text(hexkey + "\n") == bytes.fromhex(hexkey)
    assert key_from_text("  my passphrase\n") == hashlib.sha256(b"my passphrase").digest()  # MAVProxy's derivation
    with pytest.raises(FieldError) as e:
        key_from_text("\n")
    assert e.value.field == "signing-key"
    with pytest.raises(FieldError):
        load_key(tmp_path / "missing.key")


@pytest.mark.parametrize("cmd", [["sim", "--duration", "1"], ["run", "--duration", "1", "--no-log", "--no-zenoh"]])
def test_cli_unreadable_key_file_exits_2_with_one_line(cmd, tmp_path):
    r = subprocess.run(
        [sys.executable, "-m", "companion", *cmd, "--signing-key", str(tmp_path / "none.key")],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 2, r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "signing-key" in lines[0]


def test_timestamp_units_are_10us_since_2015():
    assert timestamp_at(1420070400.0) == 0
    assert timestamp_at(1420070401.0) == 100_000


# --- in memory ----------------------------------------------------------------------------------


def _vehicle(key=KEY, now=1.7e9) -> VehicleLink:
    v = VehicleLink(VehicleLinkConfig(signing_key=key), now_unix=now)
    v.queue_periodic(VehicleSnapshot(0, 0, 0, 0, 0), RangeReading(1.0, 1, True), 0)
    v.packets_to_send()
    return v


def test_pair_signed_both_ways_and_unsigned_refused():
    v = _vehicle()
    c = CompanionLink(LinkConfig(signing_key=KEY), now_unix=1.7e9)
    v.queue_periodic(VehicleSnapshot(0, 0, 0, 0, 0), RangeReading(1.0, 1, True), 1000)
    events = [e for _, p in v.packets_to_send() for e in c.receive_datagram(p, 0.0)]
    assert any(type(e).__name__ == "VehicleHeartbeat" for e in events) and c.counters.signature_refused == 0
    assert v.receive_datagram(c.arm(True), "svc", 1000) and v.armed
    # unsigned and wrongly signed commands: refused, counted
    v2 = _vehicle()
    unsigned = CompanionLink(LinkConfig())
    wrong = CompanionLink(LinkConfig(signing_key=OTHER), now_unix=1.7e9)
    for link in (unsigned, wrong):
        assert v2.receive_datagram(link.arm(True), "x", 1000) == []
        assert v2.receive_datagram(link.set_mode(15), "x", 1000) == []
    assert not v2.armed and v2.mode_name == "HOLD"
    assert v2.counters.commands_refused_signature == 4 and v2.counters.commands == 0
    assert v2.signing.counters.unsigned == 2 and v2.signing.counters.bad_signature == 2
    # the companion refuses an unsigned vehicle
    plain = VehicleLink(VehicleLinkConfig())
    plain.queue_periodic(VehicleSnapshot(0, 0, 0, 0, 0), RangeReading(1.0, 1, True), 0)
    c2 = CompanionLink(LinkConfig(signing_key=KEY))
    events = [e for _, p in plain.packets_to_send() for e in c2.receive_datagram(p, 0.0)]
    assert events == [] and c2.counters.signature_refused > 0 and not c2.vehicle_seen


def test_replayed_frames_refused_same_or_new_source():
    v = _vehicle()
    v.set_mode(15)
    v.set_armed(True)
    c = CompanionLink(LinkConfig(signing_key=KEY), now_unix=1.7e9)
    sp = c.setpoint(0, 0.5, 0.0)
    assert any(type(e).__name__ == "SetpointAccepted" for e in v.receive_datagram(sp, "svc", 0))
    for peer in ("svc", "attacker"):  # same UDP source, and a new one (one stream table for all parsers)
        assert not any(type(e).__name__ == "SetpointAccepted" for e in v.receive_datagram(sp, peer, 100))
    assert v.signing.counters.replayed == 2 and v.counters.setpoints_refused_signature == 2
    # a frame signed a minute and more before the vehicle's clock (a fresh stream): refused too
    old = CompanionLink(LinkConfig(signing_key=KEY, compid=192), now_unix=1.7e9 - 120)
    assert v.receive_datagram(old.setpoint(0, 0.5, 0.0), "late", 200) == [] and v.signing.counters.replayed == 3


def test_forged_future_timestamp_does_not_lock_out_the_real_stream():
    # pymavlink's own check stores the stream timestamp before checking the signature; ours does not
    v = _vehicle()
    v.set_mode(15)
    v.set_armed(True)
    forger = CompanionLink(LinkConfig(signing_key=OTHER), now_unix=1.7e9 + 3600 * 24)  # same ids, wrong key
    v.receive_datagram(forger.setpoint(0, 1.0, 0.0), "x", 0)
    real = CompanionLink(LinkConfig(signing_key=KEY), now_unix=1.7e9)
    assert any(type(e).__name__ == "SetpointAccepted" for e in v.receive_datagram(real.setpoint(0, 0.4, 0.0), "svc", 0))


# --- end to end over UDP ----------------------------------------------------------------------------


class SignedRig:
    """SITL (lockstep) and service with keys (either may be None), over UDP loopback."""

    def __init__(self, sitl_key=KEY, service_key=KEY, particles=300):
        self.sitl = SitlVehicle(
            scenario="simple",
            seed=1,
            listen="udpin:127.0.0.1:0",
            lockstep=True,
            lockstep_timeout_s=0.25,
            sensor=SensorParams(noise_bound=0.1),
            signing_key=sitl_key,
        )
        self.tap = WireTap(self.sitl.transport)
        self.sitl.transport = self.tap
        params = replace(
            with_overrides(Params(), {"estimator.n_particles": particles}), direction=self.sitl.world.spec.direction
        )
        self.controller = make_controller("pf", params, 1)
        cfg = ServiceConfig(
            link=LinkConfig(sysid=1, target_system=1, signing_key=service_key), engage=True, status_s=math.inf
        )
        self.transport = Transport(self.sitl.url, source_system=1, source_component=191)
        self.lines: list[str] = []
        self.service = CompanionService(cfg, self.controller, self.transport, console=self.lines.append)
        self.thread = threading.Thread(target=self.service.run, daemon=True)

    def __enter__(self):
        self.sitl.start()
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self.service.request_stop()
        self.thread.join(10)
        self.sitl.stop()
        self.transport.close()

    def wait(self, pred, timeout=60.0, what=""):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if pred():
                return
            time.sleep(0.01)
        raise AssertionError(
            f"timed out: {what}; state {self.service.engagement.state}, {self.lines[-4:]}, sitl {self.sitl.counters}"
        )


def _unsigned_client(port: int):
    c = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=255, source_component=190)
    c.mav.heartbeat_send(m2.MAV_TYPE_GCS, m2.MAV_AUTOPILOT_INVALID, 0, 0, 0)
    return c


def test_signed_loop_flies_and_unsigned_client_cannot_command():
    with SignedRig() as rig:
        rig.wait(lambda: rig.service.engagement.state.value == "commanding", 60, "commanding")
        rig.wait(lambda: rig.sitl.truth().v > 0.15, 60, "moving")
        assert rig.service.link.counters.signature_refused == 0
        assert rig.sitl.counters["signature_refused"] == 0
        c = _unsigned_client(rig.sitl.port)
        try:
            for _ in range(10):  # disarm, HOLD, a full-speed setpoint: all unsigned
                c.mav.command_long_send(1, 1, m2.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 0, 0, 0, 0, 0, 0)
                c.mav.command_long_send(1, 1, m2.MAV_CMD_DO_SET_MODE, 0, 1, 4, 0, 0, 0, 0, 0)
                c.mav.set_mode_send(1, 1, 4)
                c.mav.set_position_target_local_ned_send(0, 1, 1, 8, 0x05C7, 0, 0, 0, 2.0, 0, 0, 0, 0, 0, 0, 1.0)
                time.sleep(0.02)
            assert c.recv_match(type="COMMAND_ACK", blocking=True, timeout=0.5) is None  # never answered
            rig.wait(lambda: rig.sitl.counters["commands_refused_signature"] >= 30, 10, "commands refused")
            rig.wait(lambda: rig.sitl.counters["setpoints_refused_signature"] >= 10, 10, "setpoints refused")
            assert rig.sitl.armed and rig.sitl.mode == "GUIDED"
            assert rig.service.engagement.state.value == "commanding"
            # the unsigned client still receives the vehicle's signed telemetry (signing authenticates, not encrypts)
            assert c.recv_match(type="HEARTBEAT", blocking=True, timeout=3) is not None
        finally:
            c.close()
        t = rig.sitl.truth()
        assert t.collisions == 0 and t.min_clearance >= 0.3


def test_unsigned_client_cannot_arm_a_signed_sitl():
    sitl = SitlVehicle(scenario="simple", listen="udpin:127.0.0.1:0", speedup=20.0, signing_key=KEY)
    with sitl:
        c = _unsigned_client(sitl.port)
        try:
            for _ in range(20):
                c.mav.command_long_send(1, 1, m2.MAV_CMD_DO_SET_MODE, 0, 1, 15, 0, 0, 0, 0, 0)
                c.mav.command_long_send(1, 1, m2.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
                time.sleep(0.05)
            assert sitl.wait_until(lambda s: s.counters["commands_refused_signature"] >= 40, 5)
            assert not sitl.armed and sitl.mode == "HOLD" and sitl.counters["commands"] == 0
        finally:
            c.close()


def test_captured_signed_setpoint_replayed_later_is_refused():
    captured: list[bytes] = []

    def observe(frame: bytes) -> None:
        if len(frame) > 10 and frame[0] == 0xFD and frame[7] == 84 and len(captured) < 5:
            captured.append(bytes(frame))

    with SignedRig() as rig:
        rig.tap.observe_in = observe
        rig.wait(lambda: rig.sitl.truth().v > 0.15, 60, "moving")
        rig.wait(lambda: len(captured) == 5, 10, "captured setpoints")
        accepted = rig.sitl.counters["setpoints_accepted"]
        replayed = rig.sitl.link.signing.counters.replayed
        import socket

        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            for frame in captured * 4:
                s.sendto(frame, ("127.0.0.1", rig.sitl.port))
                time.sleep(0.01)
        finally:
            s.close()
        rig.wait(lambda: rig.sitl.link.signing.counters.replayed >= replayed + 20, 10, "replays refused")
        assert rig.sitl.counters["setpoints_refused_signature"] >= 20
        # the service's own setpoints keep being accepted
        rig.wait(lambda: rig.sitl.counters["setpoints_accepted"] > accepted + 10, 30, "service still accepted")


def test_signed_service_refuses_an_unsigned_vehicle():
    with SignedRig(sitl_key=None, service_key=KEY) as rig:
        rig.wait(lambda: rig.service.link.counters.signature_refused > 30, 30, "refused input")
        assert not rig.service.link.vehicle_seen
        assert rig.service.engagement.state.value == "waiting_for_vehicle"
        assert rig.sitl.counters["setpoints_accepted"] == 0 and not rig.sitl.armed


def test_demo_with_signing_key_completes(tmp_path):
    key = tmp_path / "key.txt"
    key.write_text("a passphrase for the demo\n")
    import json

    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "companion",
            "demo",
            "--scenario",
            "simple",
            "--particles",
            "300",
            "--laps",
            "0.2",
            "--no-zenoh",
            "--no-log",
            "--json",
            "--signing-key",
            str(key),
            "--plot",
            str(tmp_path / "p.png"),
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout.strip().splitlines()[-1])
    assert s["collisions"] == 0 and s["laps"] >= 0.2 and s["setpoints_accepted"] > 50
