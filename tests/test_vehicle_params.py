"""The service learns the vehicle from the autopilot's parameters (companion.mavlink.params): what it
reads for each autopilot, how it turns them into limits, what it assumes, what it warns about;
against the built-in SITL's ArduPilot Rover, ArduCopter and PX4 over UDP."""

from __future__ import annotations

import math
import struct

import pytest
from mission_support import MissionRig
from pymavlink.dialects.v20 import common as mavlink2

from companion.core.config import VehicleParams
from companion.mavlink.params import ParamRead, decode_value, derive, mismatches

C = mavlink2


def test_an_ackermann_rover_s_parameters_become_si_limits():
    p = {
        "CRUISE_SPEED": 2.0,
        "WP_SPEED": 0.0,  # 0: CRUISE_SPEED, as ArduRover reads it
        "TURN_RADIUS": 0.9,
        "ATC_TURN_MAX_G": 0.6,
        "ATC_ACCEL_MAX": 1.0,
        "ATC_DECEL_MAX": 0.0,  # 0: ATC_ACCEL_MAX
        "ATC_STR_RAT_MAX": 120.0,
        "ATC_STR_ACC_MAX": 0.0,  # 0: no limit
        "SERVO1_FUNCTION": 26.0,
        "SERVO3_FUNCTION": 70.0,
    }
    f = derive("ardupilot", False, p)
    v = f.values
    assert v["speed_max_mps"] == 2.0 and f.source["speed_max_mps"] == "autopilot CRUISE_SPEED"
    assert v["turn_radius_m"] == 0.9 and math.isclose(v["lat_accel_max_mps2"], 0.6 * 9.80665)
    assert v["decel_max_mps2"] == 1.0 and f.source["decel_max_mps2"] == "autopilot ATC_ACCEL_MAX"
    assert math.isclose(v["yaw_rate_max_rps"], math.radians(120.0))
    assert "yaw_accel_max_rps2" not in v
    assert v["skid_steer"] is False


def test_throttle_left_and_right_make_a_skid_rover_that_turns_on_the_spot():
    f = derive("ardupilot", False, {"SERVO1_FUNCTION": 73.0, "SERVO3_FUNCTION": 74.0, "TURN_RADIUS": 0.9})
    assert f.values["skid_steer"] is True and "turn_radius_m" not in f.values


def test_copter_units_px4_ackermann_radius_and_config_wins_over_the_autopilot():
    f = derive("ardupilot", True, {"WPNAV_SPEED": 500.0, "WPNAV_ACCEL": 250.0, "ATC_ACCEL_Y_MAX": 27000.0})
    assert f.values["speed_max_mps"] == 5.0 and f.values["accel_max_mps2"] == 2.5
    assert f.values["decel_max_mps2"] == 2.5 and math.isclose(f.values["yaw_accel_max_rps2"], math.radians(270.0))
    g = derive("px4", False, {"RA_WHEEL_BASE": 0.5, "RA_MAX_STR_ANG": math.radians(30.0), "RO_SPEED_LIM": 1.5})
    assert math.isclose(g.values["turn_radius_m"], 0.5 / math.tan(math.radians(30.0)))
    h = derive(
        "ardupilot",
        False,
        {"CRUISE_SPEED": 2.0},
        config={"speed_max_mps": 0.5},
        assumed={"speed_max_mps": 0.8, "yaw_rate_max_rps": 0.8},
    )
    assert h.values["speed_max_mps"] == 0.5 and h.source["speed_max_mps"] == "config"
    assert h.source["yaw_rate_max_rps"] == "assumed"
    assert "assumed yaw_rate_max_rps" in h.describe() and "(config)" in h.describe()


def test_px4_integers_come_byte_wise_and_ardupilot_s_cast_to_float():
    as_float = struct.unpack("<f", struct.pack("<i", 73))[0]
    assert decode_value(as_float, C.MAV_PARAM_TYPE_INT32, bytewise=True) == 73.0
    assert decode_value(73.0, C.MAV_PARAM_TYPE_INT16, bytewise=False) == 73.0
    assert decode_value(1.5, C.MAV_PARAM_TYPE_REAL32, bytewise=True) == 1.5


class _Packer:
    def __init__(self) -> None:
        self.asked: list[str] = []

    def param_request_read(self, name: str) -> bytes:
        self.asked.append(name)
        return name.encode()


def _value(name: str, value: float):
    return C.MAVLink_param_value_message(name.encode(), value, C.MAV_PARAM_TYPE_REAL32, 10, 0)


def test_an_unanswered_name_is_asked_again_then_given_up_and_named():
    pk = _Packer()
    r = ParamRead(pk, ["A", "B"], timeout_s=1.0, retries=3)
    assert r.start(0.0) == b"AB"
    r.on_message(_value("A", 1.0), 0.1)
    r.on_message(_value("ZZ", 9.0), 0.1)  # not asked for: ignored
    assert r.tick(0.5) == b""  # not yet due
    assert r.tick(1.0) == b"B" and r.tick(2.0) == b"B"
    assert not r.done and r.tick(3.0) == b"" and r.done
    assert r.values == {"A": 1.0} and r.absent == ["B"] and pk.asked == ["A", "B", "B", "B"]


def test_the_planner_asking_more_than_the_autopilot_allows_is_named():
    f = derive("ardupilot", False, {"TURN_RADIUS": 1.2, "ATC_TURN_MAX_G": 0.05, "ATC_DECEL_MAX": 0.2})
    out = mismatches(f, VehicleParams(), accel=0.4)
    assert len(out) == 3
    long = out[0][1]
    assert "no tighter than 1.2 m, the planner's model on the spot (its 0.8 rad/s is tighter than 1.2 m" in long
    assert all(len(f"Companion: {short}") <= 50 for short, _ in out)  # one STATUSTEXT each
    ok = derive("ardupilot", False, {"TURN_RADIUS": 0.0, "ATC_TURN_MAX_G": 0.6, "ATC_DECEL_MAX": 1.0})
    assert mismatches(ok, VehicleParams(), accel=0.4) == []
    # a planner whose model turns no tighter than the autopilot's radius is not warned
    car = derive("ardupilot", False, {"TURN_RADIUS": 0.9})
    assert mismatches(car, VehicleParams(turn_radius_min=0.9), accel=0.4) == []
    assert len(mismatches(car, VehicleParams(turn_radius_min=0.5), accel=0.4)) == 1


@pytest.mark.parametrize(
    ("autopilot", "vehicle_type", "expect"),
    [
        ("ardupilot", "rover", {"speed_max_mps": 0.8, "accel_max_mps2": 0.4, "skid_steer": False}),
        ("ardupilot", "copter", {"speed_max_mps": 0.8, "accel_max_mps2": 0.4, "decel_max_mps2": 0.4}),
        ("px4", "rover", {"speed_max_mps": 0.8, "decel_max_mps2": 0.4}),
    ],
)
def test_the_service_reads_the_built_in_sitl_s_parameters(autopilot, vehicle_type, expect):
    with MissionRig(autopilot=autopilot, vehicle_type=vehicle_type) as rig:
        rig.wait(lambda: any("] vehicle parameters:" in ln for ln in rig.lines), 30, "the parameter read")
        lines = [ln.split("] ", 1)[-1] for ln in rig.lines]
        sitl_params = dict(rig.sitl.link.params)
    facts = rig.service.summary()["vehicle_params"]
    for k, v in expect.items():
        assert facts["values"][k] == pytest.approx(v), (k, facts)
        assert facts["source"][k].startswith("autopilot"), (k, facts)
    assert facts["values"]["yaw_rate_max_rps"] == pytest.approx(0.8, rel=1e-6)  # a float32 on the wire
    asked = set(facts["params"]) | set(facts["absent"])
    assert set(facts["absent"]) == {n for n in asked if n not in sitl_params}  # every one it has was read
    assert all(facts["params"][n] == pytest.approx(sitl_params[n], rel=1e-6) for n in facts["params"])
    assert any(ln.startswith("vehicle parameters: found ") for ln in lines), lines


def test_a_turn_radius_wider_than_the_planner_s_turns_is_told_to_the_ground_station():
    with MissionRig(sitl_params={"TURN_RADIUS": 1.5}) as rig:
        rig.wait(lambda: rig.companion_said("turn radius 1.5 m: plans turn tighter"), 30, "the warning")
        heard = rig.companion_said("turn radius 1.5 m: plans turn tighter")
        assert any("no tighter than 1.5 m" in ln for ln in rig.lines)
    assert heard[0].severity == C.MAV_SEVERITY_WARNING
    assert rig.service.summary()["vehicle_params"]["values"]["turn_radius_m"] == 1.5


def test_reading_can_be_turned_off_and_a_limit_given_in_the_config():
    with MissionRig(read_params=False) as rig:
        rig.wait(lambda: rig.service.link.vehicle_seen, 10, "the vehicle")
        rig.gs.pump(0.5)  # type: ignore[union-attr]
    assert rig.service.summary()["vehicle_params"] is None
    with MissionRig(vehicle_limits={"turn_radius_m": 0.2}) as rig:
        rig.wait(lambda: rig.service.vehicle_params.done, 30, "the parameter read")
    facts = rig.service.summary()["vehicle_params"]
    assert facts["values"]["turn_radius_m"] == 0.2 and facts["source"]["turn_radius_m"] == "config"
