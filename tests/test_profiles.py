"""Vehicle profiles (companion.mavlink.profiles) and the SITL's copter and PX4 identities
(sim.vehicle_protocol), the vehicle side driven in memory by a client codec and by a simple
vertical model stepped by hand (no sockets)."""

from __future__ import annotations

import math

import pytest
from pymavlink.dialects.v20 import common as m2

from companion.core.config import VehicleParams
from companion.mavlink.link import CompanionLink, LinkConfig
from companion.mavlink.profiles import VehicleProfile, altitude_hold_vz, select_profile
from protocols import mavlink_contract as mc
from sim.vehicle_protocol import VehicleLink, VehicleLinkConfig
from sim.vehicle_telemetry import RangeReading, VehicleSnapshot

PEER = ("client", 1)
READ = RangeReading(1.23, +1, True)


# --- profiles --------------------------------------------------------------------------------


def test_profile_from_heartbeat_and_overrides():
    assert select_profile(m2.MAV_AUTOPILOT_ARDUPILOTMEGA, m2.MAV_TYPE_GROUND_ROVER).key == "ardupilot-rover"
    assert select_profile(m2.MAV_AUTOPILOT_ARDUPILOTMEGA, m2.MAV_TYPE_QUADROTOR).key == "ardupilot-copter"
    assert select_profile(m2.MAV_AUTOPILOT_ARDUPILOTMEGA, m2.MAV_TYPE_HEXAROTOR).key == "ardupilot-copter"
    assert select_profile(m2.MAV_AUTOPILOT_PX4, m2.MAV_TYPE_QUADROTOR).key == "px4-copter"
    assert select_profile(m2.MAV_AUTOPILOT_PX4, m2.MAV_TYPE_GROUND_ROVER).key == "px4-rover"
    assert (
        select_profile(m2.MAV_AUTOPILOT_ARDUPILOTMEGA, m2.MAV_TYPE_QUADROTOR, vehicle_override="rover").key
        == "ardupilot-rover"
    )
    assert (
        select_profile(m2.MAV_AUTOPILOT_ARDUPILOTMEGA, m2.MAV_TYPE_QUADROTOR, autopilot_override="px4").key
        == "px4-copter"
    )
    with pytest.raises(ValueError):
        select_profile(None, None, vehicle_override="plane")


def test_mode_tables():
    rover, copter, px4 = (
        VehicleProfile("ardupilot", "rover"),
        VehicleProfile("ardupilot", "copter"),
        VehicleProfile("px4", "copter"),
    )
    assert rover.in_control_mode(15) and not rover.in_control_mode(4)
    assert copter.in_control_mode(4) and not copter.in_control_mode(15)  # 15 is AUTOTUNE on a copter
    assert copter.mode_name(15) == "AUTOTUNE" and copter.mode_name(9) == "LAND"
    assert px4.control_mode == 6 << 16 and px4.in_control_mode(6 << 16)
    assert mc.px4_mode_name((4 << 16) | (3 << 24)) == "AUTO.LOITER" and mc.px4_mode_name(3 << 16) == "POSCTL"
    assert mc.px4_mode_parts(mc.PX4_MODE_TAKEOFF) == (4, 2)
    assert px4.set_mode_params() == (1.0, 6.0, 0.0)  # base (custom mode enabled), main, sub
    assert copter.set_mode_params() == (1.0, 4.0)
    assert px4.set_mode_params(mc.PX4_MODE_LOITER) == (1.0, 4.0, 3.0)


def test_altitude_hold_term():
    assert altitude_hold_vz(3.0, 3.0) == 0.0
    assert altitude_hold_vz(2.8, 3.0) == pytest.approx(-0.2)  # too low: climb (NED vz negative)
    assert altitude_hold_vz(5.0, 3.0) == 0.5  # clipped
    assert altitude_hold_vz(None, 3.0) == 0.0 and altitude_hold_vz(2.0, 3.0, gain=0.0) == 0.0


def test_companion_link_reads_copter_and_px4_heartbeats():
    ap = m2.MAVLink(None, srcSystem=1, srcComponent=1)
    for autopilot, vtype, mode, name, control in (
        (m2.MAV_AUTOPILOT_ARDUPILOTMEGA, m2.MAV_TYPE_QUADROTOR, 4, "GUIDED", True),
        (m2.MAV_AUTOPILOT_ARDUPILOTMEGA, m2.MAV_TYPE_QUADROTOR, 15, "AUTOTUNE", False),
        (m2.MAV_AUTOPILOT_ARDUPILOTMEGA, m2.MAV_TYPE_GROUND_ROVER, 15, "GUIDED", True),
        (m2.MAV_AUTOPILOT_PX4, m2.MAV_TYPE_QUADROTOR, 6 << 16, "OFFBOARD", True),
        (m2.MAV_AUTOPILOT_PX4, m2.MAV_TYPE_QUADROTOR, mc.PX4_MODE_LOITER, "AUTO.LOITER", False),
    ):
        link = CompanionLink(LinkConfig())
        ev = link.receive_datagram(bytes(ap.heartbeat_encode(vtype, autopilot, 129, mode, 4, 3).pack(ap)), 0.0)
        assert ev[0].mode_name == name and ev[0].guided is control, (autopilot, vtype, mode)
    # LOCAL_POSITION_NED z is down: altitude = -z
    link = CompanionLink(LinkConfig(autopilot="px4", vehicle_type="copter"))
    assert link.profile.key == "px4-copter"  # both overrides: fixed before any heartbeat
    link.receive_datagram(bytes(ap.local_position_ned_encode(100, 1, 2, -2.5, 0, 0, -0.3).pack(ap)), 0.0)
    assert link.altitude_m == 2.5 and link.climb_mps == pytest.approx(0.3)
    # PX4 take-off: MIS_TAKEOFF_ALT first, then NAV_TAKEOFF with param7 NaN (AMSL in PX4)
    rx = m2.MAVLink(None)
    msgs = rx.parse_buffer(link.takeoff(4.0))
    assert [m.get_type() for m in msgs] == ["PARAM_SET", "COMMAND_LONG"]
    assert msgs[0].param_id == "MIS_TAKEOFF_ALT" and msgs[0].param_value == 4.0
    assert msgs[1].command == m2.MAV_CMD_NAV_TAKEOFF and math.isnan(msgs[1].param7)
    ard = CompanionLink(LinkConfig(autopilot="ardupilot", vehicle_type="copter"))
    (m,) = rx.parse_buffer(ard.takeoff(3.0))
    assert m.command == m2.MAV_CMD_NAV_TAKEOFF and m.param7 == 3.0
    (m,) = rx.parse_buffer(ard.setpoint(10, 0.5, 0.1, vz=-0.2))
    assert (m.coordinate_frame, m.type_mask, m.vx, m.vz) == (8, 0x05C7, 0.5, pytest.approx(-0.2))


# --- the SITL identities, in memory ----------------------------------------------------------


class Copter:
    """A VehicleLink of one identity, a client codec, and a vertical model stepped by hand."""

    def __init__(self, autopilot: str, vehicle_type: str = "copter"):
        self.link = VehicleLink(VehicleLinkConfig(autopilot=autopilot, vehicle_type=vehicle_type), VehicleParams())
        self.cli = m2.MAVLink(None, srcSystem=255, srcComponent=190)
        self.rx = m2.MAVLink(None)
        self.now = 0
        self.alt = 0.0
        self.climb = 0.0
        self.msgs: list = []

    def send(self, msg):
        data = msg.pack(self.cli)
        self.cli.seq = (self.cli.seq + 1) % 256
        self.link.receive_datagram(bytes(data), PEER, self.now)
        self._drain()

    def _drain(self):
        for _, pkt in self.link.packets_to_send():
            self.msgs.extend(self.rx.parse_buffer(pkt) or [])

    def cmd(self, command, *params):
        p = list(params) + [0.0] * (7 - len(params))
        self.send(self.cli.command_long_encode(1, 1, command, 0, *p))
        return next(m.result for m in reversed(self.msgs) if m.get_type() == "COMMAND_ACK" and m.command == command)

    def setpoint(self, vx=0.0, vz=0.0):
        self.send(
            self.cli.set_position_target_local_ned_encode(self.now, 1, 1, 8, 0x05C7, 0, 0, 0, vx, 0, vz, 0, 0, 0, 0, 0)
        )

    def period(self, dt=0.1):
        snap = VehicleSnapshot(0.0, 0.0, 0.0, 0.0, 0.0, self.alt, self.climb)
        self.link.queue_periodic(snap, READ, self.now)
        self._drain()
        self.link.update(self.now, self.alt, self.climb)
        climb = self.link.climb_command(self.now, dt)
        self.alt = max(0.0, self.alt + climb * dt)
        self.climb = climb if self.alt > 0 else 0.0
        self.now += int(dt * 1000)
        self._drain()

    def last(self, mtype):
        return next(m for m in reversed(self.msgs) if m.get_type() == mtype)


def test_ardupilot_copter_identity_takeoff_hover_land():
    c = Copter("ardupilot")
    c.period()
    hb = c.last("HEARTBEAT")
    assert (hb.type, hb.autopilot, hb.custom_mode) == (
        m2.MAV_TYPE_QUADROTOR,
        m2.MAV_AUTOPILOT_ARDUPILOTMEGA,
        0,
    )  # STABILIZE
    assert c.cmd(m2.MAV_CMD_DO_SET_MODE, 1, 15) == m2.MAV_RESULT_FAILED  # AUTOTUNE: not flown by this SITL
    assert c.cmd(m2.MAV_CMD_DO_SET_MODE, 1, 4) == m2.MAV_RESULT_ACCEPTED and c.link.mode_name == "GUIDED"
    assert c.cmd(m2.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 3.0) == m2.MAV_RESULT_FAILED  # not armed
    assert c.cmd(m2.MAV_CMD_COMPONENT_ARM_DISARM, 1) == m2.MAV_RESULT_ACCEPTED
    assert c.cmd(m2.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 3.0) == m2.MAV_RESULT_ACCEPTED
    assert c.cmd(m2.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 3.0) == m2.MAV_RESULT_FAILED  # already taking off
    assert not c.link.expects_setpoints  # lockstep does not wait on a take-off
    for _ in range(40):
        c.period()
    assert c.alt == pytest.approx(3.0) and c.link.phase == "flying" and c.link.expects_setpoints
    c.period()
    lpn, gpi, ess = c.last("LOCAL_POSITION_NED"), c.last("GLOBAL_POSITION_INT"), c.last("EXTENDED_SYS_STATE")
    assert lpn.z == pytest.approx(-3.0) and lpn.vz == 0.0 and gpi.relative_alt == 3000
    assert ess.landed_state == m2.MAV_LANDED_STATE_IN_AIR
    # a velocity setpoint with vz: the climb command (NED vz -0.5 = up 0.5 m/s), clipped to climb_max
    c.setpoint(0.4, vz=-0.5)
    assert c.link.command(c.now) == (pytest.approx(0.4), 0.0) and c.link.climb_command(c.now, 0.1) == pytest.approx(0.5)
    c.setpoint(0.0, vz=0.0)
    # no setpoint for the GUIDED timeout: hover (no climb, no motion)
    for _ in range(35):
        c.period()
    assert c.link.command(c.now) == (0.0, 0.0) and c.link.climb_command(c.now, 0.1) == 0.0
    alt = c.alt
    # LAND: descend at LAND_SPEED, disarm at touchdown
    assert c.cmd(m2.MAV_CMD_DO_SET_MODE, 1, 9) == m2.MAV_RESULT_ACCEPTED
    for _ in range(int(alt / 0.05) + 20):
        c.period()
    assert c.alt == pytest.approx(0.0, abs=1e-9) and not c.link.armed and c.link.phase == "landed"
    assert c.link.counters.auto_disarms == 1


def test_copter_disarms_after_disarm_delay_on_the_ground():
    c = Copter("ardupilot")
    c.period()
    c.cmd(m2.MAV_CMD_DO_SET_MODE, 1, 4)
    c.cmd(m2.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    for _ in range(99):  # 9.9 s
        c.period()
    assert c.link.armed
    for _ in range(3):
        c.period()
    assert not c.link.armed and c.link.counters.auto_disarms == 1
    assert any(m.get_type() == "STATUSTEXT" and "DISARM_DELAY" in m.text for m in c.msgs)


def _px4_armed_in_air(c: Copter) -> None:
    c.period()
    hb = c.last("HEARTBEAT")
    assert (hb.autopilot, hb.custom_mode) == (m2.MAV_AUTOPILOT_PX4, mc.PX4_MODE_LOITER)
    assert c.cmd(m2.MAV_CMD_COMPONENT_ARM_DISARM, 1) == m2.MAV_RESULT_ACCEPTED
    if c.link.profile.multicopter:
        c.send(c.cli.param_set_encode(1, 1, b"MIS_TAKEOFF_ALT", 4.0, m2.MAV_PARAM_TYPE_REAL32))
        nan = math.nan
        assert c.cmd(m2.MAV_CMD_NAV_TAKEOFF, nan, nan, nan, nan, nan, nan, nan) == m2.MAV_RESULT_ACCEPTED
        assert c.link.mode == mc.PX4_MODE_TAKEOFF
        for _ in range(50):
            c.period()
        assert c.alt == pytest.approx(4.0) and c.link.mode == mc.PX4_MODE_LOITER  # AUTO.TAKEOFF ends in Hold


@pytest.mark.parametrize("vehicle_type", ["copter", "rover"])
def test_px4_offboard_needs_proof_of_life_and_drops_out_on_loss(vehicle_type):
    c = Copter("px4", vehicle_type)
    _px4_armed_in_air(c)
    # no setpoint stream: OFFBOARD refused (PX4's proof of life)
    assert c.cmd(m2.MAV_CMD_DO_SET_MODE, 1, 6, 0) == m2.MAV_RESULT_TEMPORARILY_REJECTED
    assert c.link.counters.offboard_refused == 1 and c.link.mode == mc.PX4_MODE_LOITER
    # PX4's OffboardChecks: a setpoint older than COM_OF_LOSS_T (1 s) is not enough, one within it is
    c.setpoint()
    for _ in range(11):
        c.period()
    assert c.cmd(m2.MAV_CMD_DO_SET_MODE, 1, 6, 0) == m2.MAV_RESULT_TEMPORARILY_REJECTED
    assert c.link.counters.offboard_refused == 2
    c.setpoint()
    c.period()
    assert c.cmd(m2.MAV_CMD_DO_SET_MODE, 1, 6, 0) == m2.MAV_RESULT_ACCEPTED
    assert c.link.engaged and c.link.mode_name == "OFFBOARD"
    c.setpoint(0.5)
    assert c.link.command(c.now)[0] == pytest.approx(0.5)
    # the stream stops: out of OFFBOARD after COM_OF_LOSS_T (1 s), into Hold
    for _ in range(10):
        c.period()
    assert c.link.mode_name == "OFFBOARD"
    for _ in range(2):
        c.period()
    assert c.link.mode == mc.PX4_MODE_LOITER and c.link.counters.offboard_lost == 1
    assert c.link.command(c.now) == (0.0, 0.0)
    # after the loss the same rule: the last setpoint is 1.2 s old -> refused; a fresh one -> accepted
    assert c.cmd(m2.MAV_CMD_DO_SET_MODE, 1, 6, 0) == m2.MAV_RESULT_TEMPORARILY_REJECTED
    c.setpoint()
    assert c.cmd(m2.MAV_CMD_DO_SET_MODE, 1, 6, 0) == m2.MAV_RESULT_ACCEPTED


# --- the service against the SITL's identities, over UDP (failsafes from the SITL's truth) ---------


def _rig(autopilot: str, vehicle_type: str, **kw):
    from test_service_support import Rig

    return Rig(sitl_kw=dict(autopilot=autopilot, vehicle_type=vehicle_type), **kw)


def test_copter_takes_off_follows_at_altitude_hovers_when_the_sensor_stops_and_lands_on_exit():
    from test_service_support import command, gcs

    rig = _rig("ardupilot", "copter", land_on_exit=True)
    with rig:
        rig.engaged_and_moving()
        assert rig.service.link.profile.key == "ardupilot-copter"
        assert rig.sitl.mode == "GUIDED" and rig.sitl.counters["takeoffs"] == 1
        assert rig.sitl.altitude_m == pytest.approx(3.0, abs=0.3)
        # sensor silent: zero horizontal speed, hovering at the altitude (not the GUIDED timeout)
        rig.tap.drop_out.add(132)
        rig.wait(lambda: rig.state == "sensor_stale", 30, "sensor_stale")
        rig.wait_sim(rig.sitl.time_s + 3.0)
        tr = rig.sitl.truth()
        assert tr.v < 0.02 and tr.altitude == pytest.approx(3.0, abs=0.3) and rig.sitl.armed
        assert rig.sitl.counters["setpoint_timeouts"] == 0
        rig.tap.drop_out.discard(132)
        rig.wait(lambda: rig.state == "commanding", 30, "commanding again")
        # another client switches to LOITER: an override; the service stops commanding
        c = gcs(rig.sitl.port)
        try:
            assert command(c, rig.sitl.sysid, m2.MAV_CMD_DO_SET_MODE, 1, 5) == m2.MAV_RESULT_ACCEPTED
            rig.wait(lambda: rig.state == "override", 10, "override")
            rig.wait_sim(rig.sitl.time_s + 0.5)  # what was in flight has arrived
            accepted = rig.sitl.counters["setpoints_accepted"]
            rig.wait_sim(rig.sitl.time_s + 2.0)
            assert rig.sitl.counters["setpoints_accepted"] == accepted and rig.sitl.truth().v < 0.02
            assert rig.sitl.mode == "LOITER" and rig.state == "override"
            assert command(c, rig.sitl.sysid, m2.MAV_CMD_DO_SET_MODE, 1, 4) == m2.MAV_RESULT_ACCEPTED  # hand back
            rig.wait(lambda: rig.state == "commanding", 10, "commanding after GUIDED")
        finally:
            c.close()
        rig.service.request_stop()
        rig.thread.join(10.0)
        # --land-on-exit: LAND, touchdown, disarmed
        rig.wait(lambda: not rig.sitl.armed, 30, "landed and disarmed")
        assert rig.sitl.altitude_m == pytest.approx(0.0, abs=1e-6) and rig.sitl.mode == "LAND"
        tr = rig.sitl.truth()
        assert tr.collisions == 0 and tr.min_clearance >= 0.3


@pytest.mark.parametrize("vehicle_type", ["copter", "rover"])
def test_px4_offboard_engagement_and_its_failsafes(vehicle_type):
    from test_service_support import command, gcs

    with _rig("px4", vehicle_type) as rig:
        rig.engaged_and_moving()
        assert rig.service.link.profile.key == f"px4-{vehicle_type}"
        assert rig.sitl.mode == "OFFBOARD" and rig.sitl.counters["offboard_refused"] == 0  # streamed first
        if vehicle_type == "copter":
            assert rig.sitl.altitude_m == pytest.approx(3.0, abs=0.3)
        # the link goes quiet both ways: PX4 leaves OFFBOARD after COM_OF_LOSS_T, into Hold
        rig.tap.drop_in.add(84)
        rig.wait(lambda: rig.sitl.counters["offboard_lost"] == 1, 30, "offboard lost")
        assert rig.sitl.mode == "AUTO.LOITER"
        rig.tap.drop_in.discard(84)
        # the service saw the mode go away: an override (never re-engages by itself)
        rig.wait(lambda: rig.state == "override", 10, "override")
        rig.wait_sim(rig.sitl.time_s + 2.0)
        assert rig.sitl.mode == "AUTO.LOITER" and rig.sitl.truth().v < 0.02
        # the pilot hands back OFFBOARD: accepted (the service streams hold setpoints) -> commanding
        c = gcs(rig.sitl.port)
        try:
            assert command(c, rig.sitl.sysid, m2.MAV_CMD_DO_SET_MODE, 1, 6) == m2.MAV_RESULT_ACCEPTED
        finally:
            c.close()
        rig.wait(lambda: rig.state == "commanding", 10, "commanding after OFFBOARD")
        rig.wait(lambda: rig.sitl.truth().v > 0.1, 60, "moving again")
        tr = rig.sitl.truth()
        assert tr.collisions == 0 and tr.min_clearance >= 0.3


@pytest.mark.parametrize(
    "identity,form",
    [
        (["--vehicle", "copter"], "proximity"),
        (["--autopilot", "px4", "--vehicle", "copter"], "obstacle-distance"),
        (["--autopilot", "px4", "--vehicle", "rover"], "distance"),
    ],
)
def test_demo_laps_simple_with_each_identity_and_form(tmp_path, capsys, identity, form):
    """Every identity and every sensor form laps ``simple`` safely (the other library scenarios:
    README, "Copter, PX4 and the sensor forms")."""
    import json

    from companion.cli import main

    rc = main(
        [
            "demo",
            "--json",
            "--scenario",
            "simple",
            "--particles",
            "300",
            "--no-zenoh",
            "--no-log",
            "--plot",
            str(tmp_path / "p.png"),
            "--sensor",
            form,
            *identity,
        ]
    )
    assert rc == 0
    s = json.loads(capsys.readouterr().out)
    assert s["laps"] >= 1.0 and s["collisions"] == 0 and s["min_clearance_m"] >= 0.3
    assert s["profile"] == ("px4-" if "px4" in identity else "ardupilot-") + identity[-1]
    assert s["sensor"] == form and s["incomplete_sector_sets"] >= 0  # > 0 only if UDP dropped a sector
    if identity[-1] == "copter":
        assert s["altitude_samples"] == s["updates"]
        assert s["altitude_max_error_m"] <= 0.3 and s["altitude_target_m"] == 3.0
    else:
        assert "altitude_max_error_m" not in s


def test_stream_intervals_of_each_identity_and_sensor_form():
    c = Copter("ardupilot")
    assert c.cmd(m2.MAV_CMD_SET_MESSAGE_INTERVAL, 245, 500_000) == m2.MAV_RESULT_ACCEPTED  # EXTENDED_SYS_STATE
    assert c.link.interval_ms(245) == 500
    assert c.cmd(m2.MAV_CMD_SET_MESSAGE_INTERVAL, 132, 50_000) == m2.MAV_RESULT_ACCEPTED
    assert c.link.interval_ms(132) == 50
    r = Copter("ardupilot", "rover")
    assert r.cmd(m2.MAV_CMD_SET_MESSAGE_INTERVAL, 245, 500_000) == m2.MAV_RESULT_FAILED  # a rover has none
    o = Copter("ardupilot", "rover")
    o.link = VehicleLink(VehicleLinkConfig(sensor_form="obstacle-distance"), VehicleParams())
    assert o.cmd(m2.MAV_CMD_SET_MESSAGE_INTERVAL, 330, 200_000) == m2.MAV_RESULT_ACCEPTED  # the rangefinder slot
    assert o.link.interval_ms(132) == 200


@pytest.mark.parametrize("autopilot", ["ardupilot", "px4"])
def test_copter_link_lost_hovers_then_recovers_or_is_an_override(autopilot):
    """No vehicle heartbeat for 3 s: the service stops commanding (one zero setpoint); the copter
    hovers (ArduCopter: its GUIDED timeout; PX4: out of OFFBOARD after COM_OF_LOSS_T, into Hold).
    Heartbeats back: ArduCopter still in GUIDED -> commanding with a fresh estimator; PX4 in Hold
    -> an override (the service never takes OFFBOARD back by itself)."""
    with _rig(autopilot, "copter") as rig:
        rig.engaged_and_moving()
        rig.tap.drop_out.add(0)  # HEARTBEAT
        rig.wait(lambda: rig.state == "link_lost", 30, "link_lost")
        rig.wait_sim(rig.sitl.time_s + 0.5)  # what was in flight has arrived
        accepted = rig.sitl.counters["setpoints_accepted"]
        rig.wait_sim(rig.sitl.time_s + 4.0)
        assert rig.sitl.counters["setpoints_accepted"] == accepted  # nothing commanded while lost
        tr = rig.sitl.truth()
        assert tr.v < 0.05 and tr.altitude == pytest.approx(3.0, abs=0.3) and rig.sitl.armed  # hovering
        if autopilot == "px4":
            assert rig.sitl.mode == "AUTO.LOITER" and rig.sitl.counters["offboard_lost"] == 1
        rig.tap.drop_out.discard(0)
        if autopilot == "px4":
            rig.wait(lambda: rig.state == "override", 10, "override")
        else:
            rig.wait(lambda: rig.state == "commanding", 10, "commanding after the link returns")
            # the service counts the reset when it handles the transition, just after the state
            # changed (this test reads both from another thread): wait for it, then it is exactly one
            rig.wait(lambda: rig.service.stats.controller_resets >= 1, 5, "a fresh estimator after the link returns")
            assert rig.service.stats.controller_resets == 1
            rig.wait(lambda: rig.sitl.truth().v > 0.1, 60, "moving again")
        tr = rig.sitl.truth()
        assert tr.collisions == 0 and tr.min_clearance >= 0.3


def test_px4_copter_lockstep_demo_is_reproducible(tmp_path, capsys):
    """Two PX4-copter demos command the same sequence: the take-off, the hold-setpoint stream and the
    switch to OFFBOARD take a scheduling-dependent time, during which the vehicle does not move
    horizontally and the SITL repeats its reading (sim.sitl: only a moving setpoint ends that)."""
    from companion.cli import main
    from companion.telemetry.logreader import read_messages

    def run(name):
        import json

        assert (
            main(
                [
                    "demo",
                    "--json",
                    "--scenario",
                    "rounded-l",
                    "--particles",
                    "300",
                    "--max-time",
                    "30",
                    "--no-zenoh",
                    "--log-dir",
                    str(tmp_path / name),
                    "--plot",
                    str(tmp_path / f"{name}.png"),
                    "--autopilot",
                    "px4",
                    "--vehicle",
                    "copter",
                ]
            )
            == 0
        )
        log = json.loads(capsys.readouterr().out)["log_path"]
        sp = [x.decode() for x in read_messages(log, topics=["setpoint"]).messages]
        moving = [i for i, m in enumerate(sp) if m["v"] != 0.0 or m["yaw_rate"] != 0.0]
        return [(m["v"], m["yaw_rate"]) for m in sp[moving[0] :]] if moving else []

    a, b = run("a"), run("b")
    n = min(len(a), len(b))
    assert n > 100 and a[:n] == b[:n]
