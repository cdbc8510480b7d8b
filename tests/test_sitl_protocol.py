"""The vehicle's MAVLink state machine, connected to a client codec in memory (no sockets)."""

from __future__ import annotations

import math

import pytest
from pymavlink.dialects.v20 import common as m2

from companion.core.config import VehicleParams
from sim.vehicle_protocol import CommandAnswered, VehicleLink, VehicleLinkConfig
from sim.vehicle_state import ArmedChanged, ModeChanged, SetpointAccepted
from sim.vehicle_telemetry import RangeReading, VehicleSnapshot

PEER = ("client", 1)
SNAP = VehicleSnapshot(1.0, 2.0, 0.3, 0.4, 0.1)
READ = RangeReading(1.23, +1, True)


class Pair:
    """A client codec and the vehicle link, wired in memory."""

    def __init__(self, sysid: int = 1, **cfg):
        self.link = VehicleLink(VehicleLinkConfig(sysid=sysid, **cfg), VehicleParams())
        self.cli = m2.MAVLink(None, srcSystem=255, srcComponent=190)
        self.rx = m2.MAVLink(None)
        self.now = 0

    def send(self, msg, peer=PEER):
        data = msg.pack(self.cli)
        self.cli.seq = (self.cli.seq + 1) % 256
        return self.link.receive_datagram(bytes(data), peer, self.now)

    def received(self):
        out = []
        for _, pkt in self.link.packets_to_send():
            out.extend(self.rx.parse_buffer(pkt) or [])
        return out

    def cmd(self, command, *params, target=1):
        p = list(params) + [0.0] * (7 - len(params))
        return self.send(self.cli.command_long_encode(target, 1, command, 0, *p))

    def period(self, reading=READ):
        self.link.queue_periodic(SNAP, reading, self.now)
        msgs = self.received()
        self.now += 100
        return msgs

    def setpoint(self, vx, yaw_rate, *, frame=m2.MAV_FRAME_BODY_NED, mask=0x05C7, target=1, t=None):
        return self.send(
            self.cli.set_position_target_local_ned_encode(
                self.now if t is None else t, target, 1, frame, mask, 0, 0, 0, vx, 0, 0, 0, 0, 0, 0, yaw_rate
            )
        )

    def engage(self):
        self.period()
        self.cmd(m2.MAV_CMD_DO_SET_MODE, m2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 15)
        self.cmd(m2.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        assert self.link.engaged


def acks(msgs):
    return [(m.command, m.result) for m in msgs if m.get_type() == "COMMAND_ACK"]


def test_identity_and_streams():
    p = Pair(sysid=7)
    msgs = p.period()
    types = [m.get_type() for m in msgs]
    for t in ("HEARTBEAT", "SYS_STATUS", "DISTANCE_SENSOR", "LOCAL_POSITION_NED", "ATTITUDE"):
        assert t in types
    hb = next(m for m in msgs if m.get_type() == "HEARTBEAT")
    assert (hb.type, hb.autopilot, hb.custom_mode) == (m2.MAV_TYPE_GROUND_ROVER, m2.MAV_AUTOPILOT_ARDUPILOTMEGA, 4)
    assert hb.base_mode & m2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED and not hb.base_mode & m2.MAV_MODE_FLAG_SAFETY_ARMED
    assert hb.system_status == m2.MAV_STATE_STANDBY
    assert all(m.get_srcSystem() == 7 and m.get_srcComponent() == 1 for m in msgs)
    ds = next(m for m in msgs if m.get_type() == "DISTANCE_SENSOR")
    assert (ds.current_distance, ds.orientation, ds.signal_quality, ds.id) == (123, 2, 0, 0)
    assert ds.type == m2.MAV_DISTANCE_SENSOR_LASER and (ds.min_distance, ds.max_distance) == (5, 2000)
    lp = next(m for m in msgs if m.get_type() == "LOCAL_POSITION_NED")
    # map (x east 1, y north 2), heading 0.3 rad CCW from east -> NED x north 2, y east 1
    assert (lp.x, lp.y) == pytest.approx((2.0, 1.0))
    assert (lp.vx, lp.vy) == pytest.approx((0.4 * math.sin(0.3), 0.4 * math.cos(0.3)), abs=1e-6)
    att = next(m for m in msgs if m.get_type() == "ATTITUDE")
    assert att.yaw == pytest.approx(math.pi / 2 - 0.3, abs=1e-6) and att.yawspeed == pytest.approx(-0.1)
    assert {m.time_boot_ms for m in msgs if hasattr(m, "time_boot_ms")} == {0}
    # next period: heartbeat not due again (1 Hz), pose and range are (10 Hz)
    types2 = [m.get_type() for m in p.period()]
    assert "HEARTBEAT" not in types2 and "DISTANCE_SENSOR" in types2


def test_invalid_reading_is_flagged():
    p = Pair()
    ds = [m for m in p.period(RangeReading(30.0, -1, False)) if m.get_type() == "DISTANCE_SENSOR"][0]
    assert ds.signal_quality == 1 and ds.orientation == 6 and ds.current_distance == 3000


def test_modes_and_arming_answer_like_ardupilot():
    p = Pair()
    ev = p.cmd(m2.MAV_CMD_COMPONENT_ARM_DISARM, 1)  # no reading yet: pre-arm failure
    assert CommandAnswered(400, m2.MAV_RESULT_FAILED) in ev and not p.link.armed
    assert any(m.get_type() == "STATUSTEXT" and "PreArm" in m.text for m in p.received())
    p.period()
    ev = p.cmd(m2.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    assert ArmedChanged(True) in ev and p.link.armed
    assert acks(p.received()) == [(400, m2.MAV_RESULT_ACCEPTED)]
    assert CommandAnswered(400, m2.MAV_RESULT_UNSUPPORTED) in p.cmd(400, 2)
    ev = p.cmd(m2.MAV_CMD_DO_SET_MODE, m2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 15)
    assert ModeChanged(15, "GUIDED") in ev and p.link.engaged
    assert CommandAnswered(176, m2.MAV_RESULT_FAILED) in p.cmd(176, 1, 10)  # AUTO without a mission
    assert CommandAnswered(176, m2.MAV_RESULT_FAILED) in p.cmd(176, 1, 99)
    assert CommandAnswered(176, m2.MAV_RESULT_UNSUPPORTED) in p.cmd(176, 0, 4)
    assert p.link.mode_name == "GUIDED"
    p.received()
    ev = p.send(p.cli.set_mode_encode(1, m2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4))
    assert ModeChanged(4, "HOLD") in ev
    assert acks(p.received()) == [(m2.MAVLINK_MSG_ID_SET_MODE, m2.MAV_RESULT_ACCEPTED)]
    p.now += 1000  # next HEARTBEAT due (1 Hz)
    hb = next(m for m in p.period() if m.get_type() == "HEARTBEAT")
    assert (
        hb.base_mode & m2.MAV_MODE_FLAG_SAFETY_ARMED and hb.custom_mode == 4 and hb.system_status == m2.MAV_STATE_ACTIVE
    )
    assert CommandAnswered(31000, m2.MAV_RESULT_UNSUPPORTED) in p.cmd(31000)
    # addressed to another system: ignored, no answer
    assert p.cmd(400, 0, target=9) == [] or not any(isinstance(e, CommandAnswered) for e in p.cmd(400, 0, target=9))
    assert p.link.armed and p.link.counters.other_target >= 1


def test_setpoints_gated_clipped_and_timed_out():
    p = Pair()
    p.period()
    assert not any(isinstance(e, SetpointAccepted) for e in p.setpoint(0.5, 0.0))
    assert p.link.counters.setpoints_not_engaged == 1
    p.engage()
    ev = p.setpoint(0.5, -0.3, t=4242)
    sp = next(e for e in ev if isinstance(e, SetpointAccepted))
    assert (sp.time_boot_ms, sp.v, sp.yaw_rate) == (4242, pytest.approx(0.5), pytest.approx(0.3))  # NED -> map sign
    assert p.link.command(p.now) == (pytest.approx(0.5), pytest.approx(0.3))
    p.setpoint(99.0, 1e30)
    assert p.link.command(p.now) == (0.8, -0.8) and p.link.counters.setpoints_clipped == 1
    p.setpoint(-3.0, 0.0, mask=0x05E7, frame=m2.MAV_FRAME_BODY_OFFSET_NED)
    assert p.link.command(p.now) == (0.0, 0.0)
    p.setpoint(0.4, 0.0)
    before = p.link.command(p.now)
    for bad in (dict(frame=m2.MAV_FRAME_LOCAL_NED), dict(mask=0x0DF8), dict(target=2), dict(target=0)):
        p.setpoint(0.1, 0.1, **bad)
    p.setpoint(float("nan"), 0.1)
    p.setpoint(0.1, float("inf"))
    assert p.link.command(p.now) == before
    c = p.link.counters
    assert (c.setpoints_bad_frame, c.setpoints_bad_mask, c.setpoints_nonfinite) == (1, 1, 2)
    assert c.other_target >= 2
    # timeout: 3 s of simulated time without a setpoint -> zero
    assert p.link.command(p.now + 2999) == before
    assert p.link.command(p.now + 3001) == (0.0, 0.0) and p.link.counters.setpoint_timeouts == 1
    # disarm -> zero at once
    p.setpoint(0.4, 0.0)
    p.cmd(400, 0)
    assert p.link.command(p.now) == (0.0, 0.0)


def test_message_interval_request_message_params_timesync():
    p = Pair()
    p.period()
    assert CommandAnswered(511, m2.MAV_RESULT_ACCEPTED) in p.cmd(511, 132, -1)
    assert CommandAnswered(511, m2.MAV_RESULT_FAILED) in p.cmd(511, 77, 100000)
    assert CommandAnswered(511, m2.MAV_RESULT_ACCEPTED) in p.cmd(511, 30, 500000)
    p.received()
    got = [m.get_type() for _ in range(10) for m in p.period()]
    assert got.count("DISTANCE_SENSOR") == 0 and got.count("ATTITUDE") == 2 and got.count("LOCAL_POSITION_NED") == 10
    p.cmd(511, 132, 0)  # back to the default
    assert [m.get_type() for m in p.period()].count("DISTANCE_SENSOR") == 1
    p.cmd(510, 30)
    mi = [m for m in p.received() if m.get_type() == "MESSAGE_INTERVAL"]
    assert mi and mi[0].interval_us == 500000
    assert CommandAnswered(512, m2.MAV_RESULT_ACCEPTED) in p.cmd(512, 148)
    assert CommandAnswered(512, m2.MAV_RESULT_FAILED) in p.cmd(512, 9999)
    p.link.flush_requests(SNAP, READ, p.now)
    av = [m for m in p.received() if m.get_type() == "AUTOPILOT_VERSION"]
    assert av and av[0].capabilities & m2.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    p.send(p.cli.param_request_list_encode(1, 1))
    params = [m for m in p.received() if m.get_type() == "PARAM_VALUE"]
    assert params and {m.param_count for m in params} == {len(params)}
    assert any(m.param_id == "SYSID_THISMAV" and m.param_value == 1 for m in params)
    p.send(p.cli.timesync_encode(0, 12345))
    ts = [m for m in p.received() if m.get_type() == "TIMESYNC"]
    assert ts and ts[0].ts1 == 12345


def test_garbage_truncation_and_bad_crc_are_counted():
    p = Pair()
    p.period()
    good = bytes(p.cli.heartbeat_encode(6, 8, 0, 0, 0).pack(p.cli))
    p.link.receive_datagram(b"\x00\x01garbage\xff" * 10, PEER, 0)
    p.link.receive_datagram(good[:7], PEER, 0)  # truncated
    bad = bytearray(good)
    bad[-1] ^= 0xFF
    p.link.receive_datagram(bytes(bad), PEER, 0)
    # an unknown message id with a plausible header
    p.link.receive_datagram(b"\xfd\x01\x00\x00\x00\xff\xbe\x39\x30\x00\x00\x00\x00", PEER, 0)
    c = p.link.counters
    assert c.bad_frames >= 2 and c.truncated >= 1
    # the parser recovered: a good frame after all that still goes through
    p.engage()
    assert any(isinstance(e, SetpointAccepted) for e in p.setpoint(0.3, 0.0))


def test_routing_forwards_broadcasts_only_to_other_peers():
    p = Pair()
    ds = p.cli.distance_sensor_encode(0, 5, 2000, 100, 0, 0, 2, 255)
    p.send(ds, peer=("a", 1))
    out = p.link.packets_to_send()
    assert [d for d, _ in out] == [("except", ("a", 1))]
    p.setpoint(0.1, 0.0)  # addressed to the vehicle: not routed
    assert not any(isinstance(d, tuple) and d[0] == "except" for d, _ in p.link.packets_to_send())
