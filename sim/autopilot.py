"""The autopilots the SITL vehicle impersonates: ArduPilot Rover, ArduPilot Copter and PX4 (rover
or copter). What differs between them and stays fixed for a run: the HEARTBEAT identity, the mode
it boots in and the one it holds in, the modes this SITL can fly, the firmware version it reports,
where it is (ArduPilot SITL's home) and its short parameter set, named as each autopilot names it.
The mode tables themselves are ``companion.mavlink.profiles``' and ``protocols.mavlink_contract``'.
Pure data: no I/O, no state.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink2

from companion.core.config import VehicleParams
from companion.mavlink.profiles import VehicleProfile
from protocols import mavlink_contract as mc

# ArduPilot SITL's default location (CMAC, Canberra), used for GLOBAL_POSITION_INT and HOME_POSITION.
HOME_LAT_DEG = -35.363261
HOME_LON_DEG = 149.165230
HOME_ALT_M = 584.0

# Modes this SITL flies: GUIDED follows setpoints, every other one brakes to a stop (no RC input).
# AUTO flies the uploaded mission and RTL drives home (sim.vehicle_mission).
FLYABLE_MODES = frozenset(
    mc.ROVER_MODES[n] for n in ("MANUAL", "ACRO", "STEERING", "HOLD", "LOITER", "GUIDED", "AUTO", "RTL")
)
COPTER_FLYABLE_MODES = frozenset(
    mc.COPTER_MODES[n] for n in ("STABILIZE", "ALT_HOLD", "GUIDED", "LOITER", "LAND", "BRAKE", "AUTO", "RTL")
)
PX4_FLYABLE_MODES = frozenset(
    [mc.px4_custom_mode(mc.PX4_MAIN_MODES[n]) for n in ("MANUAL", "ALTCTL", "POSCTL", "STABILIZED", "OFFBOARD")]
    + [mc.PX4_MODE_LOITER, mc.PX4_MODE_MISSION, mc.PX4_MODE_RTL]
)
PX4_COPTER_ONLY_MODES = frozenset({mc.PX4_MODE_TAKEOFF, mc.PX4_MODE_LAND})
ARDUPILOT_VERSION = (4 << 24) | (5 << 16) | (0 << 8) | 255  # 4.5.0 official, like a Rover-4.5 build
PX4_VERSION = (1 << 24) | (16 << 16) | (0 << 8) | 255  # 1.16.0 release, as a PX4 v1.16 build reports


# A short parameter set, named like ArduPilot Rover's, so parameter-hungry clients finish loading.
def default_params(sysid: int, vehicle: VehicleParams, timeout_s: float) -> dict[str, float]:
    return {
        "SYSID_THISMAV": float(sysid),
        "FRAME_CLASS": 1.0,  # rover
        "CRUISE_SPEED": float(vehicle.v_max),
        "ATC_ACCEL_MAX": float(vehicle.accel_max),
        "ATC_STR_RAT_MAX": math.degrees(vehicle.yaw_rate_max),
        "ATC_DECEL_MAX": float(vehicle.decel_max or vehicle.accel_max),
        "TURN_RADIUS": float(vehicle.turn_radius_min),  # m: its model's (0: the unicycle turns on the spot)
        "ATC_TURN_MAX_G": float(vehicle.lateral_accel_max) / 9.80665,  # g (0: unlimited)
        "SERVO1_FUNCTION": 26.0,  # GroundSteering
        "SERVO3_FUNCTION": 70.0,  # Throttle
        "GUID_TIMEOUT": float(timeout_s),
        "AVOID_ENABLE": 0.0,
        "FENCE_ENABLE": 0.0,
        "RNGFND1_TYPE": 10.0,  # MAVLink rangefinder
        "WP_SPEED": float(vehicle.v_max),  # m/s, AUTO's speed (sim.vehicle_mission)
        "WP_RADIUS": 2.0,  # m, a waypoint is reached within this (ArduPilot's default)
    }


def copter_params(sysid: int, vehicle: VehicleParams, timeout_s: float) -> dict[str, float]:
    """ArduCopter's names for the same set, plus the take-off and disarm ones."""
    return {
        "SYSID_THISMAV": float(sysid),
        "FRAME_CLASS": 1.0,  # quad
        "WPNAV_SPEED": float(vehicle.v_max) * 100.0,  # cm/s
        "WPNAV_ACCEL": float(vehicle.accel_max) * 100.0,  # cm/s/s
        "ATC_RATE_Y_MAX": math.degrees(vehicle.yaw_rate_max),  # deg/s
        "PILOT_SPEED_UP": 100.0,  # cm/s: climb_max
        "LAND_SPEED": 50.0,  # cm/s
        "DISARM_DELAY": float(mc.DISARM_DELAY_S),
        "GUID_TIMEOUT": float(timeout_s),
        "AVOID_ENABLE": 0.0,
        "FENCE_ENABLE": 0.0,
        "RNGFND1_TYPE": 10.0,
        "WPNAV_RADIUS": 200.0,  # cm (ArduCopter's default)
    }


def px4_motion_params(vehicle: VehicleParams, multicopter: bool) -> dict[str, float]:
    """PX4's names for the motion limits: the multicopter's MPC_* or the rover's RO_* (v1.17+)."""
    if multicopter:
        return {"MPC_ACC_HOR": float(vehicle.accel_max), "MPC_YAWRAUTO_MAX": math.degrees(vehicle.yaw_rate_max)}
    return {
        "RO_SPEED_LIM": float(vehicle.v_max),
        "RO_YAW_RATE_LIM": math.degrees(vehicle.yaw_rate_max),
        "RO_ACCEL_LIM": float(vehicle.accel_max),
        "RO_DECEL_LIM": float(vehicle.accel_max),
    }


def px4_params(sysid: int, vehicle: VehicleParams) -> dict[str, float]:
    """PX4's names (a few): MAV_SYS_ID, MIS_TAKEOFF_ALT, COM_OF_LOSS_T, COM_OBL_RC_ACT, ..."""
    return {
        "MAV_SYS_ID": float(sysid),
        "MIS_TAKEOFF_ALT": 2.5,  # m, PX4's default
        "COM_OF_LOSS_T": float(mc.PX4_COM_OF_LOSS_T_S),
        "COM_OBL_RC_ACT": 0.0,
        "COM_DISARM_PRFLT": float(mc.DISARM_DELAY_S),
        "MPC_XY_VEL_MAX": float(vehicle.v_max),
        "MPC_TKO_SPEED": 1.0,
        "MPC_LAND_SPEED": 0.7,
        "NAV_ACC_RAD": 2.0,  # m, a waypoint is reached within this
    }


@dataclass(frozen=True)
class Personality:
    """One autopilot and vehicle type, as the SITL plays it (from its :class:`VehicleProfile`)."""

    profile: VehicleProfile

    @property
    def mav_type(self) -> int:
        """HEARTBEAT.type."""
        return mavlink2.MAV_TYPE_QUADROTOR if self.profile.multicopter else mavlink2.MAV_TYPE_GROUND_ROVER

    @property
    def mav_autopilot(self) -> int:
        """HEARTBEAT.autopilot."""
        return mavlink2.MAV_AUTOPILOT_PX4 if self.profile.px4 else mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA

    @property
    def firmware_version(self) -> int:
        """AUTOPILOT_VERSION.flight_sw_version."""
        return PX4_VERSION if self.profile.px4 else ARDUPILOT_VERSION

    @property
    def boot_mode(self) -> int:
        if self.profile.px4:
            return mc.PX4_MODE_LOITER  # "Hold"
        if self.profile.multicopter:
            return mc.COPTER_MODES["STABILIZE"]  # ArduCopter's boot mode
        return mc.MODE_HOLD  # ArduPilot Rover boots in its INITIAL_MODE (MANUAL); HOLD is safer here

    @property
    def hold_mode(self) -> int:
        """The mode another client (or a failsafe) takes over in: HOLD, LOITER, AUTO.LOITER."""
        if self.profile.px4:
            return mc.PX4_MODE_LOITER
        return mc.COPTER_MODES["LOITER"] if self.profile.multicopter else mc.MODE_HOLD

    @property
    def auto_mode(self) -> int:
        """The mode that flies the mission (AUTO, AUTO.MISSION)."""
        return self.profile.mission_mode

    @property
    def rtl_mode(self) -> int:
        return self.profile.rtl_mode

    @property
    def land_mode(self) -> int:
        """The mode a copter lands in: ArduCopter LAND, PX4 AUTO.LAND."""
        return mc.PX4_MODE_LAND if self.profile.px4 else mc.COPTER_MODE_LAND

    def flyable(self, mode: int) -> bool:
        """Whether this SITL flies ``mode`` (a mode it cannot fly is refused with MAV_RESULT_FAILED)."""
        prof = self.profile
        if prof.px4:
            return mode in PX4_FLYABLE_MODES or (prof.multicopter and mode in PX4_COPTER_ONLY_MODES)
        return mode in (COPTER_FLYABLE_MODES if prof.multicopter else FLYABLE_MODES)

    def parameters(self, sysid: int, vehicle: VehicleParams, timeout_s: float) -> dict[str, float]:
        """The parameter set it boots with (PARAM_SET changes it at run time)."""
        if self.profile.px4:
            return {**px4_params(sysid, vehicle), **px4_motion_params(vehicle, self.profile.multicopter)}
        if self.profile.multicopter:
            return copter_params(sysid, vehicle, timeout_s)
        return default_params(sysid, vehicle, timeout_s)
