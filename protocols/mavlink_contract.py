"""MAVLink conventions between the companion, the SITL vehicle and the virtual rangefinder.

Everything here is data: numbers fixed by the MAVLink common dialect, ArduPilot Rover, or by this
project's contract (companion/DESIGN.md §6). No I/O.
"""

from __future__ import annotations

from pymavlink.dialects.v20 import common as mavlink2

# --- identities ----------------------------------------------------------------------------
COMPANION_COMPONENT_ID = mavlink2.MAV_COMP_ID_ONBOARD_COMPUTER  # 191
AUTOPILOT_COMPONENT_ID = mavlink2.MAV_COMP_ID_AUTOPILOT1  # 1
VIRTUAL_RANGEFINDER_COMPONENT_ID = (
    mavlink2.MAV_COMP_ID_PERIPHERAL
)  # 158: the virtual rangefinder of `companion sim --attach`
DEFAULT_SYSTEM_ID = 1

# --- ArduPilot Rover custom modes (HEARTBEAT.custom_mode) ----------------------------------
ROVER_MODES = {
    "MANUAL": 0,
    "ACRO": 1,
    "STEERING": 3,
    "HOLD": 4,
    "LOITER": 5,
    "AUTO": 10,
    "RTL": 11,
    "SMART_RTL": 12,
    "GUIDED": 15,
    "INITIALISING": 16,
}
ROVER_MODE_NAMES = {v: k for k, v in ROVER_MODES.items()}
MODE_MANUAL = ROVER_MODES["MANUAL"]
MODE_HOLD = ROVER_MODES["HOLD"]
MODE_GUIDED = ROVER_MODES["GUIDED"]
MODE_AUTO = ROVER_MODES["AUTO"]
MODE_RTL = ROVER_MODES["RTL"]

# --- ArduPilot Copter custom modes (companion/DESIGN.md §6; 15 is AUTOTUNE, not GUIDED) -----------
COPTER_MODES = {
    "STABILIZE": 0,
    "ACRO": 1,
    "ALT_HOLD": 2,
    "AUTO": 3,
    "GUIDED": 4,
    "LOITER": 5,
    "RTL": 6,
    "CIRCLE": 7,
    "LAND": 9,
    "AUTOTUNE": 15,
    "BRAKE": 17,
}
COPTER_MODE_NAMES = {v: k for k, v in COPTER_MODES.items()}
COPTER_MODE_GUIDED = COPTER_MODES["GUIDED"]
COPTER_MODE_LAND = COPTER_MODES["LAND"]
COPTER_MODE_BRAKE = COPTER_MODES["BRAKE"]
COPTER_MODE_AUTO = COPTER_MODES["AUTO"]
COPTER_MODE_RTL = COPTER_MODES["RTL"]
COPTER_MODE_LOITER = COPTER_MODES["LOITER"]

# --- PX4 custom modes: custom_mode = (main_mode << 16) | (sub_mode << 24) (px4_custom_mode.h) ---
PX4_MAIN_MODES = {"MANUAL": 1, "ALTCTL": 2, "POSCTL": 3, "AUTO": 4, "ACRO": 5, "OFFBOARD": 6, "STABILIZED": 7}
PX4_AUTO_SUB_MODES = {"READY": 1, "TAKEOFF": 2, "LOITER": 3, "MISSION": 4, "RTL": 5, "LAND": 6}
PX4_MAIN_MODE_NAMES = {v: k for k, v in PX4_MAIN_MODES.items()}
PX4_AUTO_SUB_MODE_NAMES = {v: k for k, v in PX4_AUTO_SUB_MODES.items()}


def px4_custom_mode(main_mode: int, sub_mode: int = 0) -> int:
    """HEARTBEAT.custom_mode of a PX4 (main, sub) mode."""
    return ((int(main_mode) & 0xFF) << 16) | ((int(sub_mode) & 0xFF) << 24)


def px4_mode_parts(custom_mode: int) -> tuple[int, int]:
    """(main_mode, sub_mode) of a PX4 HEARTBEAT.custom_mode."""
    return (int(custom_mode) >> 16) & 0xFF, (int(custom_mode) >> 24) & 0xFF


def px4_mode_name(custom_mode: int) -> str:
    """``OFFBOARD``, ``POSCTL``, ``AUTO.LOITER`` ... (QGroundControl's names); the number otherwise."""
    main, sub = px4_mode_parts(custom_mode)
    name = PX4_MAIN_MODE_NAMES.get(main)
    if name is None:
        return str(custom_mode)
    if main == PX4_MAIN_MODES["AUTO"]:
        return f"AUTO.{PX4_AUTO_SUB_MODE_NAMES.get(sub, sub)}"
    return name


PX4_MODE_OFFBOARD = px4_custom_mode(PX4_MAIN_MODES["OFFBOARD"])
PX4_MODE_POSCTL = px4_custom_mode(PX4_MAIN_MODES["POSCTL"])
PX4_MODE_LOITER = px4_custom_mode(PX4_MAIN_MODES["AUTO"], PX4_AUTO_SUB_MODES["LOITER"])
PX4_MODE_TAKEOFF = px4_custom_mode(PX4_MAIN_MODES["AUTO"], PX4_AUTO_SUB_MODES["TAKEOFF"])
PX4_MODE_LAND = px4_custom_mode(PX4_MAIN_MODES["AUTO"], PX4_AUTO_SUB_MODES["LAND"])
PX4_MODE_MISSION = px4_custom_mode(PX4_MAIN_MODES["AUTO"], PX4_AUTO_SUB_MODES["MISSION"])
PX4_MODE_RTL = px4_custom_mode(PX4_MAIN_MODES["AUTO"], PX4_AUTO_SUB_MODES["RTL"])
PX4_OFFBOARD_PROOF_S = 1.0  # setpoints must stream for more than this before OFFBOARD (PX4 v1.16 docs)
PX4_OFFBOARD_MIN_RATE_HZ = 2.0  # ... above this rate
PX4_COM_OF_LOSS_T_S = 1.0  # COM_OF_LOSS_T default: offboard signal lost after this long

# vehicle types (HEARTBEAT.type) that fly as multicopters (ArduCopter's frames, PX4's multirotors)
MULTICOPTER_TYPES = frozenset(
    {
        mavlink2.MAV_TYPE_QUADROTOR,
        mavlink2.MAV_TYPE_HEXAROTOR,
        mavlink2.MAV_TYPE_OCTOROTOR,
        mavlink2.MAV_TYPE_TRICOPTER,
        mavlink2.MAV_TYPE_COAXIAL,
        mavlink2.MAV_TYPE_HELICOPTER,
        mavlink2.MAV_TYPE_DODECAROTOR,
        mavlink2.MAV_TYPE_DECAROTOR,
    }
)
GROUND_TYPES = frozenset({mavlink2.MAV_TYPE_GROUND_ROVER, mavlink2.MAV_TYPE_SURFACE_BOAT})
DISARM_DELAY_S = 10.0  # ArduCopter DISARM_DELAY / PX4 COM_DISARM_PRFLT default: armed on the ground -> disarm

# --- setpoints -----------------------------------------------------------------------------
# use vx, vy, vz and yaw_rate; ignore position, acceleration and yaw (companion/DESIGN.md §6)
TYPE_MASK_VELOCITY_YAW_RATE = 0x05C7  # 1479
# the form ArduPilot Rover documents (also ignores vz)
TYPE_MASK_VELOCITY_YAW_RATE_ROVER = 0x05E7  # 1511
ACCEPTED_TYPE_MASKS = (TYPE_MASK_VELOCITY_YAW_RATE, TYPE_MASK_VELOCITY_YAW_RATE_ROVER)
SETPOINT_FRAME = mavlink2.MAV_FRAME_BODY_NED  # 8
ACCEPTED_SETPOINT_FRAMES = (mavlink2.MAV_FRAME_BODY_NED, mavlink2.MAV_FRAME_BODY_OFFSET_NED)

# Contract: the SET_POSITION_TARGET_LOCAL_NED answering a DISTANCE_SENSOR carries that reading's
# time_boot_ms, so a lockstep SITL knows which reading a setpoint answers and a log pairs them.
# Contract: vx is the forward speed to reach by the end of the control period; the vehicle
# accelerates toward it at clip((vx - v) / control_period, -accel_max, accel_max).

# --- rangefinder ---------------------------------------------------------------------------
ORIENTATION_RIGHT = mavlink2.MAV_SENSOR_ROTATION_YAW_90  # 2: nearest point on the right
ORIENTATION_LEFT = mavlink2.MAV_SENSOR_ROTATION_YAW_270  # 6: nearest point on the left
SIDE_RIGHT = +1  # paper's Gamma_meas
SIDE_LEFT = -1
PROXIMITY_SECTOR_IDS = range(10, 18)  # ArduPilot streams proximity sectors with ids 10..17


def side_to_orientation(side: int) -> int:
    return ORIENTATION_RIGHT if side > 0 else ORIENTATION_LEFT


def orientation_to_side(orientation: int) -> int | None:
    """+1 right, -1 left, None for an orientation that is not a side reading."""
    if orientation == ORIENTATION_RIGHT:
        return SIDE_RIGHT
    if orientation == ORIENTATION_LEFT:
        return SIDE_LEFT
    return None


def distance_reading_valid(current_cm: int, min_cm: int, max_cm: int, signal_quality: int) -> bool:
    """companion/DESIGN.md §6: invalid outside [min, max] or with signal_quality 1."""
    return min_cm <= current_cm <= max_cm and signal_quality != 1
