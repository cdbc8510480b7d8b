"""Part of a real flight, against the built-in SITL over UDP with a scripted ground station: the
mission hands control to the service (ArduPilot's NAV_GUIDED_ENABLE inside AUTO; PX4's OFFBOARD at
a loiter item), the service follows the boundary for one lap and hands back, the mission goes on
to the next waypoint and ends with RTL; every outcome judged from the SITL's truth."""

from __future__ import annotations

import math

import pytest
from mission_support import D0, WP1, MissionRig, mission_items

from protocols import mavlink_contract as mc
from protocols import mission as pm


def _lap_flow(rig: MissionRig, *, copter: bool = False, altitude: float = 3.0) -> None:
    gs = rig.gs
    assert gs is not None
    origin = gs.request_origin()
    gs.upload(pm.MISSION_TYPE_MISSION, mission_items(origin, altitude if copter else 0.0, takeoff=copter))
    prof = rig.sitl.link.profile
    if copter:
        assert gs.set_mode(mc.COPTER_MODE_GUIDED) == 0 and gs.arm() == 0 and gs.takeoff(altitude) == 0
        rig.wait(lambda: rig.sitl.altitude_m > altitude - 0.1, 60, "take-off")
    assert gs.set_mode(prof.mission_mode) == 0, "AUTO with a mission"
    if not copter:
        assert gs.arm() == 0
    seq_guided = 3 if copter else 2
    rig.wait(lambda: rig.state == "commanding", 120, "the hand-over at NAV_GUIDED_ENABLE")
    assert rig.sitl.link.runner.current == seq_guided and rig.sitl.mode == "AUTO"
    at = rig.sitl.truth()
    assert math.dist((at.x, at.y), WP1) < 0.6  # handed over where the mission put it
    rig.wait(lambda: rig.state == "completed", 300, "the lap and the hand-back")
    rig.wait(  # MISSION_STATE_COMPLETE, and the vehicle's word for it
        lambda: rig.sitl.link.runner.state == 5 and gs.said("Mission Complete", compid=1),
        300,
        "the rest of the mission (WP3, RTL)",
    )
    truth = rig.sitl.truth()
    s = rig.service.summary()
    print("summary:", {k: s[k] for k in ("laps_done", "handbacks", "statustexts", "mission", "fence")})
    print("truth:", truth)
    assert s["mission"]["handover_seq"] == seq_guided and s["mission"]["complete"] == "1 lap"
    assert s["laps_done"] == 1 and s["handbacks"] == 1
    # the lap itself, from the truth: the service commanded from the hand-over to the hand-back
    following = [p for p in rig.track if p[4] == "commanding"]
    assert following and min(p[3] for p in following) >= D0
    assert truth.laps >= 1.0  # the world counts the arc around the obstacle (and the legs after)
    assert truth.collisions == 0 and truth.min_clearance >= D0
    # ended with RTL at home
    assert math.hypot(truth.x, truth.y) < 0.6
    if copter:
        assert not rig.sitl.armed and truth.altitude < 0.06  # landed there and disarmed
    said = [h.text for h in gs.statustexts if h.compid == 191]
    for fragment in ("following the boundary (mission #", "lap 1 of 1 done", "follow complete", "handing back"):
        assert any(fragment in t for t in said), said
    assert gs.said("Reached waypoint #", compid=1) and gs.said("Mission Complete", compid=1)
    sev = {h.text: h.severity for h in gs.statustexts if h.compid == 191}
    assert sev[f"Companion: following the boundary (mission #{seq_guided})"] == 5  # NOTICE
    assert sev["Companion: lap 1 of 1 done"] == 6  # INFO


def test_rover_mission_hands_over_for_one_lap_then_goes_on_to_rtl():
    with MissionRig(laps=1.0, on_complete="continue") as rig:
        _lap_flow(rig)


def test_copter_mission_hands_over_in_the_air_then_rtl_lands():
    # taken off in GUIDED by the ground station: --handover-only keeps the service out until the mission
    with MissionRig(vehicle_type="copter", laps=1.0, on_complete="continue", handover_only=True) as rig:
        _lap_flow(rig, copter=True)
        # the follow held the mission's altitude (3 m), not a take-off of its own
        alts = [p[5] for p in rig.track if p[4] == "commanding"]
        assert alts and max(abs(a - 3.0) for a in alts) < 0.15


def test_px4_takes_offboard_at_the_loiter_item_and_hands_back_to_the_mission():
    from mission_support import loiter_mission_items

    with MissionRig(
        autopilot="px4",
        vehicle_type="copter",
        laps=1.0,
        on_complete="continue",
        handover_at_loiter=True,
        handover_only=True,
    ) as rig:
        gs = rig.gs
        assert gs is not None
        origin = gs.request_origin()
        gs.upload(pm.MISSION_TYPE_MISSION, loiter_mission_items(origin, 3.0))
        assert gs.arm() == 0
        assert gs.set_mode(mc.PX4_MODE_MISSION, px4=True) == 0
        rig.wait(lambda: rig.state == "commanding", 180, "OFFBOARD at the loiter item")
        assert rig.sitl.mode == "OFFBOARD" and rig.sitl.link.runner.current == 2
        rig.wait(lambda: rig.state == "completed", 300, "the lap and the hand-back")
        assert rig.sitl.mode == "AUTO.MISSION"
        rig.wait(lambda: rig.sitl.link.runner.state == 5, 300, "WP3 and RTL")
        truth = rig.sitl.truth()
        assert truth.collisions == 0 and truth.min_clearance >= D0
        assert rig.companion_said("taking control at mission #2")
        assert rig.service.summary()["laps_done"] == 1


@pytest.mark.parametrize("on_complete,mode", [("rtl", "RTL"), ("hold", "AUTO")])
def test_on_complete_rtl_or_hold(on_complete, mode):
    with MissionRig(follow_duration_s=8.0, on_complete=on_complete) as rig:
        gs = rig.gs
        assert gs is not None
        gs.upload(pm.MISSION_TYPE_MISSION, mission_items(gs.request_origin()))
        assert gs.set_mode(mc.MODE_AUTO) == 0 and gs.arm() == 0
        rig.wait(lambda: rig.state == "commanding", 120, "hand-over")
        want = "completed" if on_complete == "rtl" else "holding"
        rig.wait(lambda: rig.state == want, 120, want)
        assert rig.service.summary()["mission"]["complete"] == "8 s"
        rig.wait(lambda: rig.sitl.mode == mode, 30, mode)
        if on_complete == "hold":
            t0 = rig.sitl.time_s
            rig.wait(lambda: rig.sitl.time_s > t0 + 4.0, 60, "4 s of holding")
            assert rig.sitl.truth().v < 0.02 and rig.sitl.link.runner.current == 2  # held at the hand-over item
            assert rig.companion_said("done: holding in place")
        else:
            rig.wait(lambda: math.hypot(rig.sitl.truth().x, rig.sitl.truth().y) < 0.6, 120, "home")
