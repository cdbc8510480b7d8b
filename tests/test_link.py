"""The companion's sans-IO link as a connected pair in memory with the SITL's sans-IO vehicle side
(no sockets), its filtering of bad and foreign input, and the engagement table."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as m2

from companion.core.config import VehicleParams
from companion.mavlink.engagement import TABLE, Engagement, Event, State
from companion.mavlink.link import (
    CommandAck,
    CompanionLink,
    DistanceReading,
    LinkConfig,
    VehicleHeartbeat,
)
from protocols import frames
from protocols.mavlink_frames import split_frames
from sim.vehicle_protocol import VehicleLink, VehicleLinkConfig
from sim.vehicle_state import SetpointAccepted
from sim.vehicle_telemetry import RangeReading, VehicleSnapshot

PEER = ("companion", 0)


class Pair:
    """CompanionLink <-> VehicleLink, bytes carried by hand."""

    def __init__(self, sysid: int = 1):
        self.vehicle = VehicleLink(VehicleLinkConfig(sysid=sysid, route=False), VehicleParams())
        self.companion = CompanionLink(LinkConfig(sysid=sysid, target_system=sysid))
        self.now_ms = 0
        self.vehicle_events: list = []

    def vehicle_tick(self, snap: VehicleSnapshot, reading: RangeReading | None) -> list:
        self.vehicle.queue_periodic(snap, reading, self.now_ms)
        return self.deliver_to_companion()

    def deliver_to_companion(self) -> list:
        events = []
        for _dest, packet in self.vehicle.packets_to_send():
            events += self.companion.receive_datagram(packet, self.now_ms / 1000.0)
        return events

    def to_vehicle(self, data: bytes) -> list:
        events = []
        for frame in split_frames(data):
            events += self.vehicle.receive_datagram(frame, PEER, self.now_ms)
        self.vehicle_events += events
        return events


SNAP = VehicleSnapshot(x=2.0, y=5.0, theta=0.3, v=0.5, yaw_rate=0.1)
READ = RangeReading(d=1.37, side=-1, valid=True)


def test_pair_heartbeat_reading_and_pose_by_time_boot_ms():
    p = Pair()
    p.now_ms = 1200
    events = p.vehicle_tick(SNAP, READ)
    hb = [e for e in events if isinstance(e, VehicleHeartbeat)]
    rd = [e for e in events if isinstance(e, DistanceReading)]
    assert hb and hb[0].mode_name == "HOLD" and not hb[0].armed
    assert len(rd) == 1 and rd[0].time_boot_ms == 1200 and rd[0].side == -1 and rd[0].valid
    assert rd[0].d == pytest.approx(1.37)
    assert p.companion.pose_complete(1200)
    pose = p.companion.pose_at(1200)
    assert pose.t == pytest.approx(1.2)
    assert (pose.x, pose.y) == pytest.approx((2.0, 5.0), abs=1e-5)  # through protocols.frames, both ways
    assert pose.theta == pytest.approx(0.3, abs=1e-6)
    assert pose.v == pytest.approx(0.5, abs=1e-5)


def test_pair_setpoint_carries_the_reading_stamp_and_ned_yaw_rate():
    p = Pair()
    p.vehicle_tick(SNAP, READ)
    p.to_vehicle(p.companion.set_mode(15))
    p.to_vehicle(p.companion.arm(True))
    acks = [e for e in p.deliver_to_companion() if isinstance(e, CommandAck)]
    assert [a.accepted for a in acks] == [True, True]
    assert p.vehicle.engaged
    p.now_ms = 100
    p.vehicle_tick(SNAP, READ)
    ev = p.to_vehicle(p.companion.setpoint(100, 0.42, 0.25))  # map yaw rate: CCW
    sp = [e for e in ev if isinstance(e, SetpointAccepted)]
    assert len(sp) == 1 and sp[0].time_boot_ms == 100
    assert sp[0].v == pytest.approx(0.42) and sp[0].yaw_rate == pytest.approx(0.25)
    # and on the wire it is the NED sign, body frame, the contract's mask
    msg = m2.MAVLink(None).parse_buffer(p.companion.setpoint(7, 0.1, 0.25))[0]
    assert msg.coordinate_frame == m2.MAV_FRAME_BODY_NED and msg.type_mask == 0x05C7
    assert msg.yaw_rate == pytest.approx(frames.yaw_rate_map_to_ned(0.25)) and msg.vy == 0 and msg.vz == 0


def test_pose_pairing_uses_latest_not_newer():
    p = Pair()
    for t in (0, 100, 200):
        p.now_ms = t
        p.vehicle_tick(VehicleSnapshot(x=t / 100.0, y=0, theta=0, v=0.2, yaw_rate=0), None)
    assert p.companion.pose_at(150).x == pytest.approx(1.0)
    assert p.companion.pose_at(200).x == pytest.approx(2.0)
    assert p.companion.pose_at(-5) is None
    assert not p.companion.pose_complete(250)


def test_backward_speed_is_reported_negative():
    """A vehicle backing up (a car-like rover, planner.reverse_moves) reports a negative speed
    along its heading; the unicycle's planner clips it to 0 itself."""
    p = Pair()
    mav = m2.MAVLink(None, srcSystem=1, srcComponent=1)
    link = p.companion
    link.receive_datagram(mav.local_position_ned_encode(10, 0, 0, 0, -0.5, 0, 0).pack(mav), 0)  # north at -0.5
    link.receive_datagram(mav.attitude_encode(10, 0, 0, 0.0, 0, 0, 0).pack(mav), 0)  # facing north
    assert link.pose_at(10).v == -0.5


def _ds(mav, t, cm, orient=2, quality=0):
    return mav.distance_sensor_encode(t, 5, 2000, cm, 0, 0, orient, 255, signal_quality=quality).pack(mav)


def test_readings_from_sensor_component_dedup_old_and_invalid():
    link = CompanionLink(LinkConfig())
    ap = m2.MAVLink(None, srcSystem=1, srcComponent=1)
    rf = m2.MAVLink(None, srcSystem=1, srcComponent=158)
    other = m2.MAVLink(None, srcSystem=1, srcComponent=99)

    def got(data):
        return [e for e in link.receive_datagram(data, 0.0) if isinstance(e, DistanceReading)]

    assert len(got(_ds(rf, 100, 140))) == 1  # the sensor component itself
    assert got(_ds(ap, 100, 140)) == []  # the same reading re-streamed by the autopilot
    assert link.counters.duplicate_readings == 1
    assert got(_ds(ap, 50, 150)) == []  # older than the last one used
    assert link.counters.old_readings == 1
    assert got(_ds(other, 200, 150)) == []  # a component we do not read rangefinders from
    assert link.counters.other_component == 1
    assert got(_ds(ap, 300, 150, orient=0)) == []  # forward-facing: not a side reading
    r = got(_ds(ap, 400, 3000))  # beyond max_distance
    assert len(r) == 1 and not r[0].valid
    r = got(_ds(ap, 500, 150, quality=1))
    assert len(r) == 1 and not r[0].valid
    r = got(_ds(ap, 600, 150, orient=6))
    assert r[0].valid and r[0].side == -1


def test_foreign_systems_components_and_targets_are_ignored():
    link = CompanionLink(LinkConfig())
    for sysid, compid in ((2, 1), (1, 250)):
        m = m2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        link.receive_datagram(
            m.heartbeat_encode(m2.MAV_TYPE_GROUND_ROVER, m2.MAV_AUTOPILOT_ARDUPILOTMEGA, 129, 15, 4, 3).pack(m), 0
        )
    assert link.heartbeat is None
    assert link.counters.other_system == 1 and link.counters.other_component == 1
    ap = m2.MAVLink(None, srcSystem=1, srcComponent=1)
    link.receive_datagram(ap.command_ack_encode(400, 0, 0, 0, 255, 190).pack(ap), 0)  # an ack for a GCS
    assert link.last_ack is None and link.counters.other_target == 1
    me = m2.MAVLink(None, srcSystem=1, srcComponent=191)
    link.receive_datagram(me.heartbeat_encode(m2.MAV_TYPE_ONBOARD_CONTROLLER, 8, 0, 0, 4, 3).pack(me), 0)
    assert link.counters.own_frames == 1 and link.heartbeat is None


def test_garbage_bad_crc_and_truncation_are_counted_not_raised():
    link = CompanionLink(LinkConfig())
    ap = m2.MAVLink(None, srcSystem=1, srcComponent=1)
    good = bytes(ap.heartbeat_encode(m2.MAV_TYPE_GROUND_ROVER, m2.MAV_AUTOPILOT_ARDUPILOTMEGA, 1, 4, 3, 3).pack(ap))
    bad = bytearray(good)
    bad[-1] ^= 0xFF
    link.receive_datagram(b"\x00garbage\xfd\x01", 0)
    link.receive_datagram(bytes(bad), 0)
    link.receive_datagram(good[:-3], 0)
    assert link.heartbeat is None
    assert link.counters.bad_frames + link.counters.truncated >= 2
    link.receive_datagram(good, 0)  # the parser recovered
    assert link.heartbeat is not None and link.heartbeat.mode_name == "HOLD"


def test_stream_input_reassembles_split_frames():
    link = CompanionLink(LinkConfig())
    ap = m2.MAVLink(None, srcSystem=1, srcComponent=1)
    data = bytes(ap.heartbeat_encode(m2.MAV_TYPE_GROUND_ROVER, m2.MAV_AUTOPILOT_ARDUPILOTMEGA, 129, 15, 4, 3).pack(ap))
    data += _ds(ap, 100, 140)
    events = []
    for i in range(0, len(data), 5):
        events += link.receive_stream(data[i : i + 5], 0)
    assert any(isinstance(e, VehicleHeartbeat) and e.armed and e.guided for e in events)
    assert any(isinstance(e, DistanceReading) for e in events)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.binary(max_size=300), max_size=8))
def test_random_bytes_never_raise(chunks):
    link = CompanionLink(LinkConfig())
    for c in chunks:
        link.receive_datagram(c, 0.0)
        link.receive_stream(c, 0.0)
    assert link.counters.bytes_in == 2 * sum(len(c) for c in chunks)


def test_reboot_clears_the_pose_history():
    p = Pair()
    p.now_ms = 60_000
    p.vehicle_tick(SNAP, READ)
    p.now_ms = 100
    p.vehicle.__init__(VehicleLinkConfig(route=False), VehicleParams())  # the vehicle reboots
    p.vehicle_tick(SNAP, READ)
    assert p.companion.counters.reboots == 1
    assert p.companion.pose_at(100) is not None and p.companion.pose_at(60_000).t == pytest.approx(0.1)


# --- engagement ------------------------------------------------------------------------------


def run(machine: Engagement, *events: Event) -> list[State]:
    out = []
    for e in events:
        machine.handle(e)
        out.append(machine.state)
    return out


def test_engage_flag_chooses_engaging_or_waiting_for_pilot():
    assert run(Engagement(engage=True), Event.VEHICLE_NOT_READY) == [State.ENGAGING]
    assert run(Engagement(engage=False), Event.VEHICLE_NOT_READY) == [State.WAITING_FOR_PILOT]
    m = Engagement(engage=False)
    assert run(m, Event.VEHICLE_NOT_READY, Event.VEHICLE_READY) == [State.WAITING_FOR_PILOT, State.COMMANDING]


def test_sensor_stale_and_fresh():
    m = Engagement(engage=True)
    run(m, Event.VEHICLE_NOT_READY, Event.VEHICLE_READY)
    assert run(m, Event.SENSOR_STALE, Event.SENSOR_STALE, Event.SENSOR_FRESH) == [
        State.SENSOR_STALE,
        State.SENSOR_STALE,
        State.COMMANDING,
    ]
    assert m.failsafe == "none"
    m.handle(Event.SENSOR_STALE)
    assert m.holding and not m.commanding and m.failsafe == "sensor_stale"


def test_override_waits_for_the_pilot_and_resets_on_return():
    m = Engagement(engage=True)
    run(m, Event.VEHICLE_NOT_READY, Event.VEHICLE_READY)
    tr = m.handle(Event.VEHICLE_NOT_READY)
    assert tr.new is State.OVERRIDE and m.failsafe == "override"
    assert m.handle(Event.VEHICLE_NOT_READY) is None  # --engage does not take it back
    assert not m.requesting
    tr = m.handle(Event.VEHICLE_READY)
    assert tr.new is State.COMMANDING and tr.reset


def test_link_loss_resumes_with_reset_or_counts_as_override():
    m = Engagement(engage=True)
    run(m, Event.VEHICLE_NOT_READY, Event.VEHICLE_READY)
    assert m.handle(Event.LINK_TIMEOUT).new is State.LINK_LOST
    tr = m.handle(Event.VEHICLE_READY)
    assert tr.new is State.COMMANDING and tr.reset
    m.handle(Event.LINK_TIMEOUT)
    assert m.handle(Event.VEHICLE_NOT_READY).new is State.OVERRIDE  # mode changed while we were away
    m = Engagement(engage=True)
    run(m, Event.VEHICLE_NOT_READY, Event.LINK_TIMEOUT)
    assert run(m, Event.VEHICLE_NOT_READY) == [State.ENGAGING]  # lost while engaging: go on engaging


def test_waiting_for_vehicle_ignores_timeouts_and_every_state_shuts_down():
    m = Engagement()
    assert m.handle(Event.LINK_TIMEOUT) is None and m.state is State.WAITING_FOR_VEHICLE
    for s in State:
        if s is not State.STOPPED:
            assert TABLE[(s, Event.SHUTDOWN)][0] is State.STOPPED


@settings(max_examples=300, deadline=None)
@given(st.lists(st.sampled_from(list(Event)), max_size=40), st.booleans())
def test_commanding_only_after_a_ready_vehicle(events, engage):
    m = Engagement(engage)
    ready = False
    for e in events:
        m.handle(e)
        if e is Event.VEHICLE_READY:
            ready = True
        elif e in (Event.VEHICLE_NOT_READY, Event.LINK_TIMEOUT):
            ready = False
        if m.commanding or m.holding:
            assert ready
        if m.state is State.STOPPED:
            assert m.handle(Event.VEHICLE_READY) is None
