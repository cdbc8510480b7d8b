"""End-to-end failsafes over UDP: the service against the built-in SITL, faults injected at the
SITL's socket, each outcome asserted from the SITL's own truth and counters."""

from __future__ import annotations

import time

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as m2
from test_service_support import Rig, command, gcs

DS, HB = 132, 0


def test_sensor_stops_vehicle_stops_then_resumes():
    with Rig() as rig:
        rig.engaged_and_moving()
        rig.tap.drop_out.add(DS)  # the rangefinder goes silent
        rig.wait(lambda: rig.state == "sensor_stale", 30, "sensor_stale")
        zeros = rig.service.stats.zero_setpoints
        t_stale = rig.sitl.time_s
        rig.wait_sim(t_stale + 3.0)
        truth = rig.sitl.truth()
        assert truth.v < 0.02, truth  # the vehicle came to a stop
        assert rig.service.stats.zero_setpoints > zeros  # by zero setpoints, not by the GUIDED timeout
        assert rig.sitl.counters["setpoint_timeouts"] == 0
        progress = truth.progress_m
        rig.tap.drop_out.discard(DS)
        rig.wait(lambda: rig.state == "commanding", 30, "commanding again")
        rig.wait(lambda: rig.sitl.truth().progress_m > progress + 0.3, 60, "progress after resume")
        truth = rig.sitl.truth()
        assert truth.collisions == 0 and truth.min_clearance >= 0.3
        assert rig.service.stats.controller_resets == 0, rig.lines  # same estimator across a sensor gap


def test_heartbeats_stop_service_stops_commanding_then_recovers():
    with Rig() as rig:
        rig.engaged_and_moving()
        rig.tap.drop_out.add(HB)
        t0 = rig.sitl.time_s
        rig.wait(lambda: rig.state == "link_lost", 30, "link_lost")
        assert rig.sitl.time_s <= t0 + 3.0 + 1.0 + 0.3  # 3 s after the last heartbeat (1 Hz) at the latest
        rig.wait_sim(rig.sitl.time_s + 0.5)
        accepted = rig.sitl.counters["setpoints_accepted"]
        rig.wait_sim(rig.sitl.time_s + 2.0)
        assert rig.sitl.counters["setpoints_accepted"] == accepted  # nothing commanded while lost
        assert rig.sitl.truth().v < 0.05  # stopped (the zero setpoint on loss, then the GUIDED timeout)
        progress = rig.sitl.truth().progress_m
        rig.tap.drop_out.discard(HB)
        rig.wait(lambda: rig.state == "commanding", 30, "commanding after the link returns")
        rig.wait(lambda: rig.service.stats.controller_resets == 1, 5, "a fresh estimator")
        rig.wait(lambda: rig.sitl.truth().progress_m > progress + 0.3, 60, "progress after recovery")
        assert rig.sitl.counters["setpoints_accepted"] > accepted
        truth = rig.sitl.truth()
        assert truth.collisions == 0 and truth.min_clearance >= 0.3


def test_mode_switched_to_hold_by_another_client_is_an_override():
    with Rig() as rig:
        rig.engaged_and_moving()
        c = gcs(rig.sitl.port)
        try:
            assert command(c, rig.sitl.sysid, m2.MAV_CMD_DO_SET_MODE, 1, 4) == m2.MAV_RESULT_ACCEPTED  # HOLD
            rig.wait(lambda: rig.state == "override", 10, "override")
            assert any("override" in line for line in rig.lines)
            sent = rig.service.stats.setpoints
            t = rig.sitl.time_s
            time.sleep(1.5)  # wall: --engage must not take GUIDED back by itself
            rig.wait_sim(t + 2.0)
            assert rig.sitl.mode == "HOLD"
            assert rig.service.stats.setpoints == sent  # stopped commanding
            assert rig.sitl.truth().v < 0.02  # HOLD brought it to rest
            # the pilot hands back: GUIDED again -> commanding with a fresh estimator
            assert command(c, rig.sitl.sysid, m2.MAV_CMD_DO_SET_MODE, 1, 15) == m2.MAV_RESULT_ACCEPTED
            rig.wait(lambda: rig.state == "commanding", 10, "commanding after GUIDED")
            rig.wait(lambda: rig.sitl.truth().v > 0.1, 60, "moving again")
            rig.wait(lambda: rig.service.stats.controller_resets == 1, 5, "a fresh estimator")
        finally:
            c.close()


def test_inconsistent_reading_forces_depletion_vehicle_stays_safe():
    mav = m2.MAVLink(None, srcSystem=1, srcComponent=1)
    parser = m2.MAVLink(None)
    budget = {"n": 0}

    def lie(frame: bytes) -> bytes:
        if budget["n"] <= 0:
            return frame
        msgs = parser.parse_buffer(frame) or []
        if not msgs or msgs[0].get_type() != "DISTANCE_SENSOR":
            return frame
        m = msgs[0]
        budget["n"] -= 1
        m.current_distance = min(m.current_distance + 400, m.max_distance)  # 4 m farther: no particle fits
        mav.seq = m.get_seq()
        return bytes(m.pack(mav))

    with Rig() as rig:
        rig.engaged_and_moving()
        rig.tap.mutate_out = lie
        before = rig.controller.depletions
        budget["n"] = 2
        rig.wait(lambda: rig.controller.depletions > before, 30, "a depletion")
        t = rig.sitl.time_s
        rig.wait_sim(t + 8.0)
        truth = rig.sitl.truth()
        assert truth.collisions == 0
        assert truth.min_clearance >= 0.3
        assert rig.state == "commanding"


def test_other_systems_on_the_link_do_not_change_what_the_service_does():
    with Rig() as rig:
        rig.engaged_and_moving()
        spoof = gcs(rig.sitl.port, sysid=42, compid=1)
        same_sys = gcs(rig.sitl.port, sysid=rig.sitl.sysid, compid=77)
        try:
            before = rig.service.link.counters.as_dict()
            transitions = len(rig.service.engagement.history)
            for _ in range(20):
                # a rover-looking heartbeat claiming HOLD and disarmed, from system 42 and from component 77
                for c in (spoof, same_sys):
                    c.mav.heartbeat_send(
                        m2.MAV_TYPE_GROUND_ROVER,
                        m2.MAV_AUTOPILOT_ARDUPILOTMEGA,
                        m2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                        4,
                        m2.MAV_STATE_STANDBY,
                    )
                    c.mav.distance_sensor_send(int(rig.sitl.t_ms) + 50, 5, 2000, 10, 0, 0, 2, 255)
                # a setpoint for system 42's vehicle (the SITL routes it on to the service)
                spoof.mav.set_position_target_local_ned_send(
                    0, 42, 1, m2.MAV_FRAME_BODY_NED, 0x05C7, 0, 0, 0, 0.8, 0, 0, 0, 0, 0, 0, 0.8
                )
                time.sleep(0.05)
            rig.wait_sim(rig.sitl.time_s + 1.0)
            after = rig.service.link.counters.as_dict()
            assert after["other_system"] > before["other_system"]
            assert after["other_component"] > before["other_component"]
            assert len(rig.service.engagement.history) == transitions  # no override, no stale
            assert rig.state == "commanding" and rig.sitl.mode == "GUIDED"
            truth = rig.sitl.truth()
            assert truth.v > 0.1 and truth.min_clearance >= 0.3
        finally:
            spoof.close()
            same_sys.close()


class _Push:
    """A disturbance (sim.world.Disturbance) that moves the vehicle east at ``speed`` m/s whatever it
    is commanded: a stand-in for a vehicle that does not follow (motor outputs mapped wrong)."""

    def __init__(self, speed: float):
        self.speed = speed

    def velocities(self, n: int, dt: float) -> np.ndarray:
        return np.tile([self.speed, 0.0], (n, 1))


def _pushed_rig(model: str, vehicle_type: str, speed: float) -> Rig:
    from sim.scenarios import get_scenario
    from sim.sensor import SensorParams
    from sim.vehicle_models import get_model
    from sim.world import World

    vehicle = get_model(model)
    # "simple": the wall is west of the start, the push east takes the vehicle away from it
    world = World(get_scenario("simple"), vehicle, SensorParams(noise_bound=0.1), 1, disturbance=_Push(speed))
    return Rig(scenario="simple", sitl_kw=dict(world=world, vehicle=vehicle, vehicle_type=vehicle_type))


@pytest.mark.parametrize(
    ("model", "vehicle_type", "hold"), [("rover-skid", "rover", "HOLD"), ("quad", "copter", "LOITER")]
)
def test_a_vehicle_pushed_faster_than_commanded_is_reported_not_following_and_handed_back(model, vehicle_type, hold):
    """vehicle_not_following: reported (console, STATUSTEXT, status failsafe), handed back to the
    hold mode; a rover still moving 3 s later is disarmed, a copter never."""
    with _pushed_rig(model, vehicle_type, 1.2) as rig:
        rig.wait(lambda: rig.service.stats.not_following == 1, 90, "vehicle_not_following")
        assert rig.service._state()["failsafe"] == "vehicle_not_following"
        rig.wait(lambda: rig.sitl.mode == hold, 30, f"the hand-back to {hold}")
        if vehicle_type == "rover":
            rig.wait(lambda: not rig.sitl.armed, 60, "the disarm of a rover still moving")
        else:
            rig.wait_sim(rig.sitl.time_s + 6.0)
        lines = list(rig.lines)
        truth = rig.sitl.truth()
        armed = rig.sitl.armed
    assert any("vehicle not following: moving at" in ln for ln in lines), lines[-10:]
    if vehicle_type == "rover":
        assert any("still moving" in ln and "disarming" in ln for ln in lines), lines[-10:]
    else:
        assert armed and not any("disarming" in ln for ln in lines)
    assert truth.collisions == 0 and truth.min_clearance >= 0.3


def test_a_vehicle_that_follows_is_never_flagged():
    with Rig(scenario="simple") as rig:
        rig.engaged_and_moving()
        rig.wait_sim(40.0, timeout=120.0)
    assert rig.service.stats.not_following == 0 and rig.sitl.armed
