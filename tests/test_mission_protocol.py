"""The mission protocol as a connected pair in memory (the companion's transfers against the
built-in SITL's vehicle side), the plan files, the fence items, the positions' conversion, and the
SITL's AUTO, NAV_GUIDED_ENABLE and DO_PAUSE_CONTINUE as ArduPilot answers them."""

from __future__ import annotations

import math
import struct

import pytest
from pymavlink.dialects.v20 import common as m2
from pymavlink.generator.mavcrc import x25crc

from companion.core.config import VehicleParams
from companion.mavlink.link import LinkCounters
from companion.mavlink.mission import (
    Download,
    FenceChanged,
    MissionCurrent,
    MissionWatch,
    TransferDone,
    TransferFailed,
    Upload,
)
from companion.mavlink.outgoing import OutgoingFrames
from protocols import frames
from protocols import mission as pm
from sim.vehicle_mission import HOME_LAT_E7, HOME_LON_E7, UPLOAD_TIMEOUT_MS
from sim.vehicle_protocol import CommandAnswered, VehicleLink, VehicleLinkConfig
from sim.vehicle_telemetry import RangeReading, VehicleSnapshot

ORIGIN = (HOME_LAT_E7, HOME_LON_E7)
SQUARE = [(-10.0, -10.0), (10.0, -10.0), (10.0, 10.0), (-10.0, 10.0)]


def ll(x, y):
    return frames.map_to_latlon(x, y, *ORIGIN)


class Pair:
    """The companion's (or a ground station's) packer and the SITL's vehicle link, in memory."""

    def __init__(self, **cfg):
        self.link = VehicleLink(VehicleLinkConfig(**cfg), VehicleParams())
        self.out = OutgoingFrames(255, 190, 1, 1, None, LinkCounters())
        self.rx = m2.MAVLink(None)
        self.rx.robust_parsing = True
        self.now_ms = 0
        self.drop = lambda m: False  # a message from the vehicle to lose

    def to_vehicle(self, data: bytes):
        return self.link.receive_datagram(data, "gcs", self.now_ms) if data else []

    def from_vehicle(self):
        out = []
        for _, pkt in self.link.packets_to_send():
            out.extend(m for m in self.rx.parse_buffer(pkt) or [] if m.get_type() != "BAD_DATA")
        return out

    def run(self, tr, t_s: float = 0.0, max_steps: int = 500):
        """Drive transfer ``tr`` to its end; the wall clock ``t_s`` steps 0.1 s per round."""
        self.to_vehicle(tr.start(t_s))
        for _ in range(max_steps):
            if tr.done:
                break
            for m in self.from_vehicle():
                if not self.drop(m):
                    self.to_vehicle(tr.on_message(m, t_s))
            t_s += 0.1
            self.to_vehicle(tr.tick(t_s))
        return tr.result


def _mission():
    return [
        pm.waypoint(0, *ll(0, 0)),
        pm.waypoint(0, *ll(5.0, 0.0)),
        pm.guided_enable(0),
        pm.waypoint(0, *ll(10.0, 3.0)),
        pm.return_to_launch(0),
    ]


def test_upload_then_download_a_mission_and_a_fence_round_trip():
    p = Pair()
    up = p.run(Upload(p.out, pm.MISSION_TYPE_MISSION, _mission()))
    assert isinstance(up, TransferDone)
    got = p.run(Download(p.out, pm.MISSION_TYPE_MISSION))
    assert isinstance(got, TransferDone)
    assert [it.command for it in got.items] == [16, 16, 92, 16, 20] and [it.seq for it in got.items] == [0, 1, 2, 3, 4]
    assert (got.items[0].x, got.items[0].y) == ORIGIN  # item 0 is home, whatever was uploaded there
    assert got.items[2].hands_over and got.items[1].x == ll(5.0, 0.0)[0]
    zones = pm.zones_from_map([(True, SQUARE), (False, [(1, 1), (3, 1), (2, 3)])], [(False, -4.0, 4.0, 1.5)], *ORIGIN)
    assert isinstance(p.run(Upload(p.out, pm.MISSION_TYPE_FENCE, pm.fence_items(zones))), TransferDone)
    fence = p.run(Download(p.out, pm.MISSION_TYPE_FENCE))
    assert pm.fence_zones(fence.items) == zones and fence.crc == pm.items_crc(pm.fence_items(zones))
    polys, circs = pm.fence_zones(fence.items).to_map(*ORIGIN)
    np_square = polys[0][1]
    assert max(abs(a - b) for p_, q in zip(np_square, SQUARE) for a, b in zip(p_, q)) < 0.01  # 1e-7 deg
    assert circs[0][0] is False and abs(circs[0][3] - 1.5) < 1e-12
    # an empty upload clears the plan
    assert isinstance(p.run(Upload(p.out, pm.MISSION_TYPE_FENCE, [])), TransferDone)
    assert p.run(Download(p.out, pm.MISSION_TYPE_FENCE)).items == ()


def test_a_fence_that_is_not_a_fence_is_refused_and_not_stored():
    p = Pair()
    bad = [
        pm.MissionItem(i, pm.FENCE_POLYGON_INCLUSION, m2.MAV_FRAME_GLOBAL, param1=4.0, x=x, y=y, mission_type=1)
        for i, (x, y) in enumerate([ll(0, 0), ll(1, 0), ll(1, 1)])  # 3 items of a polygon of 4
    ]
    res = p.run(Upload(p.out, pm.MISSION_TYPE_FENCE, bad))
    assert isinstance(res, TransferFailed) and "INVALID" in res.reason
    assert p.link.missions.plans[pm.MISSION_TYPE_FENCE] == [] and p.link.missions.refused == 1


def test_lost_items_are_asked_for_again_and_a_silent_vehicle_fails_the_download():
    p = Pair()
    p.run(Upload(p.out, pm.MISSION_TYPE_MISSION, _mission()))
    lost = {"n": 0}

    def drop(m):  # lose the first copy of item 2
        if m.get_type() == "MISSION_ITEM_INT" and m.seq == 2 and lost["n"] == 0:
            lost["n"] = 1
            return True
        return False

    p.drop = drop
    got = p.run(Download(p.out, pm.MISSION_TYPE_MISSION))
    assert isinstance(got, TransferDone) and len(got.items) == 5 and lost["n"] == 1
    p.drop = lambda m: True  # the vehicle's answers never arrive
    res = p.run(Download(p.out, pm.MISSION_TYPE_MISSION, timeout_s=0.5, retries=3))
    assert isinstance(res, TransferFailed) and "after 3 requests" in res.reason


def test_the_vehicle_asks_again_for_an_item_and_cancels_a_stalled_upload():
    p = Pair()
    p.to_vehicle(p.out.mission_count(3, pm.MISSION_TYPE_MISSION))
    first = [m for m in p.from_vehicle() if m.get_type() == "MISSION_REQUEST_INT"]
    assert [m.seq for m in first] == [0]
    p.now_ms = 1100
    p.link.queue_periodic(VehicleSnapshot(0, 0, 0, 0, 0), RangeReading(2.0, 1, True), p.now_ms)
    again = [m for m in p.from_vehicle() if m.get_type() == "MISSION_REQUEST_INT"]
    assert [m.seq for m in again] == [0]  # asked again after 1 s
    p.now_ms = UPLOAD_TIMEOUT_MS + 200
    p.link.queue_periodic(VehicleSnapshot(0, 0, 0, 0, 0), RangeReading(2.0, 1, True), p.now_ms)
    acks = [m for m in p.from_vehicle() if m.get_type() == "MISSION_ACK"]
    assert [a.type for a in acks] == [m2.MAV_MISSION_OPERATION_CANCELLED]


def _mission_current_frame(seq, total, state, mode, mission_id, fence_id) -> bytes:
    """MISSION_CURRENT with the MAVLink 2 extensions pymavlink's dialect does not know yet."""
    payload = struct.pack("<HHBBIII", seq, total, state, mode, mission_id, fence_id, 0)
    hdr = bytes([0xFD, len(payload), 0, 0, 0, 1, 1]) + (42).to_bytes(3, "little")
    crc = x25crc(hdr[1:] + payload)
    crc.accumulate_str(bytes([m2.MAVLink_mission_current_message.crc_extra]))
    return hdr + payload + struct.pack("<H", crc.crc)


def test_mission_current_extensions_and_the_watch_reads_the_fence_again_only_when_it_changed():
    parser = m2.MAVLink(None)
    parser.robust_parsing = True
    (msg,) = parser.parse_buffer(_mission_current_frame(3, 5, 3, 1, 77, 1234))
    assert MissionCurrent.from_message(msg) == MissionCurrent(3, 5, 3, 1, 77, 1234)
    (short,) = parser.parse_buffer(bytes(m2.MAVLink(None).mission_current_encode(2).pack(m2.MAVLink(None))))
    assert MissionCurrent.from_message(short) == MissionCurrent(2, 0, 0, 0, 0, 0)
    # the watch against the SITL: the fence read at start, then only a changed one is a change
    p = Pair()
    zones = pm.zones_from_map([(True, SQUARE)], [], *ORIGIN)
    p.link.missions.set_plan(pm.MISSION_TYPE_FENCE, pm.fence_items(zones))
    w = MissionWatch(p.out, fence_check_s=1.0)
    t = 0.0

    def pump(until_s):
        nonlocal t
        notes = []
        while t < until_s:
            p.now_ms = int(round(t * 1000))
            p.link.queue_periodic(VehicleSnapshot(0, 0, 0, 0, 0), RangeReading(2.0, 1, True), p.now_ms)
            for m in p.from_vehicle():
                p.to_vehicle(w.on_message(m, t))
            p.to_vehicle(w.tick(t))
            notes += w.take_notes()
            t += 0.05
        return notes

    p.to_vehicle(w.start(t))
    notes = pump(1.5)
    assert [type(n).__name__ for n in notes] == ["MissionLoaded", "FenceChanged"]
    assert notes[1].zones == zones and w.origin == ORIGIN  # GPS_GLOBAL_ORIGIN answered
    assert not [n for n in pump(4.5) if isinstance(n, FenceChanged)] and w.fence_downloads >= 4  # same fence
    moved = pm.zones_from_map([(True, [(x + 5, y) for x, y in SQUARE])], [], *ORIGIN)
    p.link.missions.set_plan(pm.MISSION_TYPE_FENCE, pm.fence_items(moved))
    changed = [n for n in pump(7.0) if isinstance(n, FenceChanged)]
    assert len(changed) == 1 and changed[0].zones == moved


def test_plan_files_round_trip_and_bad_ones_name_the_line():
    items = [it.with_seq(i) for i, it in enumerate(_mission())]
    text = pm.write_plan(items)
    assert text.startswith("QGC WPL 110\n")
    back = pm.read_plan(text)
    assert [(b.seq, b.command, b.x, b.y, b.param1) for b in back] == [
        (i.seq, i.command, i.x, i.y, i.param1) for i in items
    ]
    with pytest.raises(pm.PlanFileError, match="line 1"):
        pm.read_plan("nope\n")
    with pytest.raises(pm.PlanFileError, match="line 3: expected 12 fields"):
        pm.read_plan(text.splitlines()[0] + "\n" + text.splitlines()[1] + "\n1 2 3\n")
    with pytest.raises(ValueError, match="cut short"):
        pm.fence_zones([pm.MissionItem(0, pm.FENCE_POLYGON_INCLUSION, param1=3.0)])
    with pytest.raises(ValueError, match="radius"):
        pm.fence_zones([pm.MissionItem(0, pm.FENCE_CIRCLE_EXCLUSION, param1=0.0)])
    with pytest.raises(ValueError, match="not a fence item"):
        pm.fence_zones([pm.MissionItem(0, pm.NAV_WAYPOINT)])


def test_positions_convert_as_ardupilot_converts_them():
    # 1e-7 degree of latitude is ArduPilot's LATLON_TO_M metres
    x, y = frames.latlon_to_map(ORIGIN[0] + 1, ORIGIN[1], *ORIGIN)
    assert x == 0.0 and y == pytest.approx(frames.LATLON_TO_M, rel=1e-12)
    for px, py in [(0.0, 0.0), (123.4, -56.7), (-480.0, 499.0)]:
        back = frames.latlon_to_map(*frames.map_to_latlon(px, py, *ORIGIN), *ORIGIN)
        assert math.hypot(back[0] - px, back[1] - py) < 0.01  # the items' 1e-7 degree resolution


class Vehicle:
    """The SITL's link and state driven by hand: commands in, answers and STATUSTEXT out."""

    def __init__(self, vehicle_type="rover", autopilot="ardupilot"):
        self.p = Pair(vehicle_type=vehicle_type, autopilot=autopilot)
        self.link = self.p.link
        self.t = 0
        self.period()

    def period(self):
        self.link.queue_periodic(VehicleSnapshot(0, 0, 0, 0, 0), RangeReading(2.0, 1, True), self.t)
        self.link.navigate(0.0, 0.0, 0.0, 0.0, self.t)
        self.t += 100
        return self.p.from_vehicle()

    def cmd(self, command, *params):
        return [
            e for e in self.p.to_vehicle(self.p.out.command_long(command, *params)) if isinstance(e, CommandAnswered)
        ]

    def texts(self):
        return [m.text for m in self.p.from_vehicle() if m.get_type() == "STATUSTEXT"]


def test_auto_needs_a_mission_and_hands_over_at_nav_guided_enable():
    v = Vehicle()
    assert v.cmd(m2.MAV_CMD_DO_SET_MODE, 1, 10)[0].result == m2.MAV_RESULT_FAILED
    assert "No Mission. Can't set AUTO." in v.texts()
    items = [it.with_seq(i) for i, it in enumerate(_mission())]
    items[1] = pm.waypoint(1, *ORIGIN)  # reached at once (the vehicle is at home)
    v.link.missions.set_plan(pm.MISSION_TYPE_MISSION, items)
    v.cmd(m2.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    assert v.cmd(m2.MAV_CMD_DO_SET_MODE, 1, 10)[0].result == m2.MAV_RESULT_ACCEPTED
    msgs = v.period() + v.period()
    reached = [m.seq for m in msgs if m.get_type() == "MISSION_ITEM_REACHED"]
    current = [m.seq for m in msgs if m.get_type() == "MISSION_CURRENT"]
    assert reached == [1] and current[-1] == 2 and v.link.runner.guided and v.link.engaged
    ok = v.p.to_vehicle(
        v.p.out.setpoint(v.t, 0.5, 0.1)  # the companion's setpoint, acted on inside AUTO
    )
    assert any(type(e).__name__ == "SetpointAccepted" for e in ok)
    assert v.link.command(v.t) == pytest.approx((0.5, 0.1))
    assert v.cmd(m2.MAV_CMD_DO_SET_MISSION_CURRENT, 3)[0].result == m2.MAV_RESULT_ACCEPTED
    v.period()
    assert not v.link.engaged and v.link.runner.current == 3 and v.link.command(v.t)[0] > 0  # driving to WP3
    assert v.cmd(m2.MAV_CMD_DO_SET_MISSION_CURRENT, 9)[0].result == m2.MAV_RESULT_FAILED


def test_pause_continue_as_ardupilot_answers_it():
    rover = Vehicle()
    assert rover.cmd(m2.MAV_CMD_DO_PAUSE_CONTINUE, 0)[0].result == m2.MAV_RESULT_UNSUPPORTED  # Rover: no handler
    c = Vehicle("copter")
    assert c.cmd(m2.MAV_CMD_DO_PAUSE_CONTINUE, 0)[0].result == m2.MAV_RESULT_FAILED  # STABILIZE
    assert "Failed to pause" in c.texts()
    assert c.cmd(m2.MAV_CMD_DO_PAUSE_CONTINUE, 1)[0].result == m2.MAV_RESULT_FAILED
    assert "Failed to resume" in c.texts()
    assert c.cmd(m2.MAV_CMD_DO_PAUSE_CONTINUE, 2)[0].result == m2.MAV_RESULT_DENIED
    # GUIDED: paused, setpoints then do nothing until continue
    c.cmd(m2.MAV_CMD_DO_SET_MODE, 1, 4)
    c.cmd(m2.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    c.link.phase = "flying"
    c.p.to_vehicle(c.p.out.setpoint(c.t, 0.5, 0.0))
    assert c.link.command(c.t) == (0.5, 0.0)
    assert c.cmd(m2.MAV_CMD_DO_PAUSE_CONTINUE, 0)[0].result == m2.MAV_RESULT_ACCEPTED
    c.p.to_vehicle(c.p.out.setpoint(c.t, 0.5, 0.0))
    assert c.link.command(c.t) == (0.0, 0.0)
    assert c.cmd(m2.MAV_CMD_DO_PAUSE_CONTINUE, 1)[0].result == m2.MAV_RESULT_ACCEPTED
    c.p.to_vehicle(c.p.out.setpoint(c.t, 0.5, 0.0))
    assert c.link.command(c.t) == (0.5, 0.0)
    # AUTO on its way to a waypoint: paused; at NAV_GUIDED_ENABLE: "Failed to pause"
    items = [pm.waypoint(0, *ORIGIN), pm.waypoint(0, *ll(20.0, 0.0), alt_m=3.0), pm.guided_enable(0)]
    c.link.missions.set_plan(pm.MISSION_TYPE_MISSION, items)
    assert c.cmd(m2.MAV_CMD_DO_SET_MODE, 1, 3)[0].result == m2.MAV_RESULT_ACCEPTED
    c.period()
    assert c.link.command(c.t)[0] > 0
    assert c.cmd(m2.MAV_CMD_DO_PAUSE_CONTINUE, 0)[0].result == m2.MAV_RESULT_ACCEPTED
    c.period()
    assert c.link.command(c.t) == (0.0, 0.0)
    assert c.cmd(m2.MAV_CMD_DO_PAUSE_CONTINUE, 1)[0].result == m2.MAV_RESULT_ACCEPTED
    c.period()
    assert c.link.command(c.t)[0] > 0
    c.cmd(m2.MAV_CMD_DO_SET_MISSION_CURRENT, 2)
    assert c.link.runner.guided
    assert c.cmd(m2.MAV_CMD_DO_PAUSE_CONTINUE, 0)[0].result == m2.MAV_RESULT_FAILED
    # a copter armed on the ground needs its mission to start with a take-off
    g = Vehicle("copter")
    g.link.missions.set_plan(pm.MISSION_TYPE_MISSION, items)
    g.cmd(m2.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    assert g.cmd(m2.MAV_CMD_DO_SET_MODE, 1, 3)[0].result == m2.MAV_RESULT_FAILED
    assert "Auto: Missing Takeoff Cmd" in g.texts()


def test_sim_loads_plan_files_and_refuses_a_bad_one(tmp_path, capsys):
    from companion import cli

    bad = tmp_path / "fence.txt"
    bad.write_text("QGC WPL 110\n0\t0\t0\t5001\t4\t0\t0\t0\t-35.36\t149.16\t0\t1\n")  # 1 vertex of 4
    assert cli.main(["sim", "--fence", str(bad), "--duration", "0.1"]) == 2
    assert "cut short" in capsys.readouterr().err
    good = tmp_path / "mission.txt"
    good.write_text(pm.write_plan([it.with_seq(i) for i, it in enumerate(_mission())]))
    fence = tmp_path / "ok.txt"
    fence.write_text(pm.write_plan(pm.fence_items(pm.zones_from_map([(True, SQUARE)], [], *ORIGIN))))
    import argparse

    from companion.commands.sim import _plans

    plans = _plans(argparse.Namespace(mission=str(good), fence=str(fence)))
    assert [k for k, _ in plans] == [pm.MISSION_TYPE_MISSION, pm.MISSION_TYPE_FENCE]
    assert [it.command for it in plans[0][1]] == [16, 16, 92, 16, 20]
    assert pm.fence_zones(plans[1][1]).polygons[0][1] == pm.zones_from_map([(True, SQUARE)], [], *ORIGIN).polygons[0][1]
