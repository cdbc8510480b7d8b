"""Vehicle profiles: what "companion control" means on each autopilot and vehicle type.

In MAVSDK's manner, the autopilot is detected once from the vehicle's HEARTBEAT
(``autopilot``, ``type``), and one small profile per autopilot and vehicle type owns its mode table,
its engagement sequence and what "stop" means; the service above asks the profile and never
compares custom-mode numbers itself. Pure data and pure functions: no I/O, no clock.

Profiles (companion/DESIGN.md §6; the numbers live in ``protocols.mavlink_contract``):

==================  ==================  =====================================================
profile             control mode        engagement (``--engage``)
==================  ==================  =====================================================
ardupilot-rover     GUIDED (15)         GUIDED, arm
ardupilot-copter    GUIDED (4)          GUIDED, arm, MAV_CMD_NAV_TAKEOFF (param7 = altitude m),
                                        wait until the altitude is reached and the climb has
                                        stopped; then velocity + yaw-rate setpoints
px4-rover           OFFBOARD (main 6)   arm; stream hold setpoints for more than
                                        ``PX4_OFFBOARD_PROOF_S`` (1 s) at the control rate;
                                        then DO_SET_MODE OFFBOARD (param2 = main mode 6)
px4-copter          OFFBOARD (main 6)   arm; PARAM_SET MIS_TAKEOFF_ALT = altitude and
                                        MAV_CMD_NAV_TAKEOFF (param7 NaN: PX4 then climbs to
                                        MIS_TAKEOFF_ALT, what MAVSDK's ``action.takeoff`` does);
                                        wait for AUTO.LOITER in the air; stream hold setpoints
                                        > 1 s; then OFFBOARD
==================  ==================  =====================================================

"Stop" (sensor_stale, shutdown): zero forward speed and zero yaw rate; a copter keeps its
altitude (``vz`` from :func:`altitude_hold_vz`), i.e. hovers. Leaving the control mode (a pilot,
a failsafe such as PX4's COM_OF_LOSS_T) is an override for every profile.

Selection (:func:`select_profile`): ``autopilot`` MAV_AUTOPILOT_PX4 -> px4, anything else ->
ardupilot; ``type`` in ``MULTICOPTER_TYPES`` -> copter, anything else -> rover (today's
behaviour). ``--autopilot`` / ``--vehicle`` override either half.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink2

from protocols import mavlink_contract as mc

AUTOPILOTS = ("ardupilot", "px4")
VEHICLES = ("rover", "copter")

# altitude reached: within this of the target with the climb (|vz|) below TAKEOFF_SETTLED_MPS
TAKEOFF_TOLERANCE_M = 0.1
TAKEOFF_SETTLED_MPS = 0.1
# altitude hold of the copter setpoints: vz (NED, down positive) = gain * (altitude - target), clipped
ALTITUDE_HOLD_GAIN = 1.0  # 1/s
ALTITUDE_HOLD_MAX_MPS = 0.5


@dataclass(frozen=True)
class VehicleProfile:
    autopilot: str  # "ardupilot" | "px4"
    vehicle: str  # "rover" | "copter"

    @property
    def key(self) -> str:
        return f"{self.autopilot}-{self.vehicle}"

    @property
    def px4(self) -> bool:
        return self.autopilot == "px4"

    @property
    def multicopter(self) -> bool:
        return self.vehicle == "copter"

    @property
    def control_mode(self) -> int:
        """HEARTBEAT.custom_mode in which the companion commands."""
        if self.px4:
            return mc.PX4_MODE_OFFBOARD
        return mc.COPTER_MODE_GUIDED if self.multicopter else mc.MODE_GUIDED

    @property
    def control_mode_name(self) -> str:
        return self.mode_name(self.control_mode)

    @property
    def mission_mode(self) -> int:
        """The mode that flies the mission: AUTO (Rover 10, Copter 3), PX4 AUTO.MISSION."""
        if self.px4:
            return mc.PX4_MODE_MISSION
        return mc.COPTER_MODE_AUTO if self.multicopter else mc.MODE_AUTO

    @property
    def rtl_mode(self) -> int:
        """Return to launch: RTL (Rover 11, Copter 6), PX4 AUTO.RTL."""
        if self.px4:
            return mc.PX4_MODE_RTL
        return mc.COPTER_MODE_RTL if self.multicopter else mc.MODE_RTL

    @property
    def hold_mode(self) -> int:
        """Stop and hold where it is: Rover HOLD 4, Copter LOITER 5, PX4 AUTO.LOITER."""
        if self.px4:
            return mc.PX4_MODE_LOITER
        return mc.COPTER_MODE_LOITER if self.multicopter else mc.MODE_HOLD

    def in_mission_mode(self, custom_mode: int) -> bool:
        return int(custom_mode) == self.mission_mode

    @property
    def needs_proof_of_life(self) -> bool:
        """PX4: setpoints must already stream before the switch to OFFBOARD."""
        return self.px4

    def mode_name(self, custom_mode: int) -> str:
        if self.px4:
            return mc.px4_mode_name(custom_mode)
        names = mc.COPTER_MODE_NAMES if self.multicopter else mc.ROVER_MODE_NAMES
        return names.get(int(custom_mode), str(custom_mode))

    def in_control_mode(self, custom_mode: int) -> bool:
        if self.px4:  # OFFBOARD has no sub mode; compare the main mode only
            return mc.px4_mode_parts(custom_mode)[0] == mc.PX4_MAIN_MODES["OFFBOARD"]
        return int(custom_mode) == self.control_mode

    def set_mode_params(self, custom_mode: int | None = None) -> tuple[float, ...]:
        """MAV_CMD_DO_SET_MODE params for ``custom_mode`` (default: the control mode): ArduPilot
        takes the mode number in param2; PX4 the main mode in param2 and the sub mode in param3."""
        m = self.control_mode if custom_mode is None else int(custom_mode)
        base = float(mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)
        if self.px4:
            main, sub = mc.px4_mode_parts(m)
            return base, float(main), float(sub)
        return base, float(m)

    def takeoff_done(
        self, custom_mode: int, altitude_m: float | None, climb_mps: float | None, target_m: float
    ) -> bool:
        """Airborne and settled at the take-off altitude (copters; rovers: always True).

        ArduPilot: within ``TAKEOFF_TOLERANCE_M`` of ``target_m`` and no longer climbing. PX4: its
        take-off ends in AUTO.LOITER (at MIS_TAKEOFF_ALT); any other mode in the air (OFFBOARD
        after a hand-back, POSCTL) counts as airborne when above half the target altitude."""
        if not self.multicopter:
            return True
        if altitude_m is None or not math.isfinite(altitude_m):
            return False
        settled = climb_mps is not None and abs(climb_mps) <= TAKEOFF_SETTLED_MPS
        if self.px4:
            if int(custom_mode) == mc.PX4_MODE_TAKEOFF:
                return False
            if int(custom_mode) == mc.PX4_MODE_LOITER:
                return settled and altitude_m >= 0.5 * target_m
            return altitude_m >= 0.5 * target_m
        return settled and altitude_m >= target_m - TAKEOFF_TOLERANCE_M


def select_profile(
    autopilot: int | None,
    vehicle_type: int | None,
    *,
    autopilot_override: str | None = None,
    vehicle_override: str | None = None,
) -> VehicleProfile:
    """The profile for a vehicle's HEARTBEAT (``autopilot``, ``type``), with CLI overrides."""
    if autopilot_override is not None and autopilot_override not in AUTOPILOTS:
        raise ValueError(f"autopilot must be one of {AUTOPILOTS}, got {autopilot_override!r}")
    if vehicle_override is not None and vehicle_override not in VEHICLES:
        raise ValueError(f"vehicle must be one of {VEHICLES}, got {vehicle_override!r}")
    ap = autopilot_override or ("px4" if autopilot == mavlink2.MAV_AUTOPILOT_PX4 else "ardupilot")
    veh = vehicle_override or ("copter" if vehicle_type in mc.MULTICOPTER_TYPES else "rover")
    return VehicleProfile(ap, veh)


def altitude_hold_vz(
    altitude_m: float | None, target_m: float, gain: float = ALTITUDE_HOLD_GAIN, limit: float = ALTITUDE_HOLD_MAX_MPS
) -> float:
    """vz (m/s, NED: down positive) of a copter setpoint that holds ``target_m`` above home:
    ``gain * (altitude - target)`` clipped to ``+-limit``; 0 when the altitude is unknown (vz 0 is
    what ArduCopter holds its altitude with: companion/DESIGN.md §6)."""
    if altitude_m is None or not math.isfinite(altitude_m) or gain <= 0:
        return 0.0
    return min(max(gain * (altitude_m - target_m), -limit), limit)


ROVER = VehicleProfile("ardupilot", "rover")
