"""What the SITL vehicle streams and how each message is filled in: the stream schedule (which
message is due at a simulated time, at the intervals SET_MESSAGE_INTERVAL sets) and one encoder
per message (HEARTBEAT, SYS_STATUS, ATTITUDE, LOCAL_POSITION_NED, GLOBAL_POSITION_INT,
EXTENDED_SYS_STATE, DISTANCE_SENSOR and its sector forms, HOME_POSITION, AUTOPILOT_VERSION) from a
:class:`VehicleSnapshot` and a :class:`RangeReading`. Map frame and SI units in, MAVLink's NED
frame and units out (through ``protocols.frames``). Times: ``now_ms`` is the simulated time in ms,
which is also every message's time_boot_ms.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

from protocols import frames
from protocols import mavlink_contract as mc
from sim.autopilot import HOME_ALT_M, HOME_LAT_DEG, HOME_LON_DEG, Personality

MSG_HEARTBEAT = mavlink2.MAVLINK_MSG_ID_HEARTBEAT
MSG_SYS_STATUS = mavlink2.MAVLINK_MSG_ID_SYS_STATUS
MSG_ATTITUDE = mavlink2.MAVLINK_MSG_ID_ATTITUDE
MSG_LOCAL_POSITION_NED = mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED
MSG_GLOBAL_POSITION_INT = mavlink2.MAVLINK_MSG_ID_GLOBAL_POSITION_INT
MSG_DISTANCE_SENSOR = mavlink2.MAVLINK_MSG_ID_DISTANCE_SENSOR
MSG_AUTOPILOT_VERSION = mavlink2.MAVLINK_MSG_ID_AUTOPILOT_VERSION
MSG_HOME_POSITION = mavlink2.MAVLINK_MSG_ID_HOME_POSITION
MSG_EXTENDED_SYS_STATE = mavlink2.MAVLINK_MSG_ID_EXTENDED_SYS_STATE
MSG_OBSTACLE_DISTANCE = mavlink2.MAVLINK_MSG_ID_OBSTACLE_DISTANCE
MSG_MISSION_CURRENT = mavlink2.MAVLINK_MSG_ID_MISSION_CURRENT
MSG_GPS_GLOBAL_ORIGIN = mavlink2.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN
PROXIMITY_SENSOR_ID = 10  # ArduPilot streams proximity sector k as DISTANCE_SENSOR id 10 + k
OBSTACLE_DISTANCE_OFFSET_DEG = 2.5  # angle_offset of the SITL's OBSTACLE_DISTANCE (sim.sensor.SECTOR_LAYOUTS)

# Default stream intervals in ms of simulated time. HEARTBEAT and SYS_STATUS at 1 Hz; the pose and
# the rangefinder at the 10 Hz sensor rate (one per simulation period, companion/DESIGN.md §6);
# GLOBAL_POSITION_INT at 4 Hz like ArduPilot SITL after MAVProxy's default stream request.
# MISSION_CURRENT streams once asked for (SET_MESSAGE_INTERVAL), and goes out whenever the current
# item changes (sim.vehicle_mission).
DEFAULT_INTERVALS_MS: dict[int, int] = {
    MSG_HEARTBEAT: 1000,
    MSG_SYS_STATUS: 1000,
    MSG_ATTITUDE: 100,
    MSG_LOCAL_POSITION_NED: 100,
    MSG_DISTANCE_SENSOR: 100,
    MSG_GLOBAL_POSITION_INT: 250,
    MSG_MISSION_CURRENT: -1,
}
# the order in which the messages due at one time go out
STREAM_ORDER = (
    MSG_HEARTBEAT,
    MSG_SYS_STATUS,
    MSG_DISTANCE_SENSOR,
    MSG_LOCAL_POSITION_NED,
    MSG_ATTITUDE,
    MSG_GLOBAL_POSITION_INT,
    MSG_EXTENDED_SYS_STATE,
    MSG_MISSION_CURRENT,
)


@dataclass(frozen=True)
class VehicleSnapshot:
    """What the link needs of the vehicle to fill in telemetry; map frame, SI units."""

    x: float  # m east
    y: float  # m north
    theta: float  # rad, counter-clockwise from east
    v: float  # m/s forward
    yaw_rate: float  # rad/s, counter-clockwise positive
    altitude: float = 0.0  # m above home (copters)
    climb: float = 0.0  # m/s, up positive (copters)
    # m/s, map frame: the velocity when it is not v along the heading (a copter slipping in a
    # turn, the wind's push, the odometry's reading at rest); None: v along the heading
    velocity: tuple[float, float] | None = None


@dataclass(frozen=True)
class RangeReading:
    d: float  # m, d_meas (may be NaN when there is no return)
    side: int  # +1 right, -1 left
    valid: bool
    sectors_m: tuple | None = None  # sector forms: (n,) m per sector, inf = nothing within range


class StreamSchedule:
    """Which streamed message is due when. ``intervals_ms``: (msgid, ms) of the streams at boot
    (<= 0: off); copters also stream EXTENDED_SYS_STATE at 1 Hz. A stream that fell behind takes
    its next slot one interval after now (no burst)."""

    def __init__(self, intervals_ms: tuple[tuple[int, int], ...], copter: bool) -> None:
        self.defaults = dict(intervals_ms)
        self.intervals = dict(self.defaults)  # msgid -> ms (<= 0 disabled)
        self.next_due: dict[int, int] = {m: 0 for m in self.intervals}
        if copter and MSG_EXTENDED_SYS_STATE not in self.defaults:
            self.defaults[MSG_EXTENDED_SYS_STATE] = 1000
            self.intervals[MSG_EXTENDED_SYS_STATE] = 1000
            self.next_due[MSG_EXTENDED_SYS_STATE] = 0

    def interval_ms(self, msgid: int) -> int:
        return self.intervals.get(msgid, -1)

    def due(self, now_ms: int, have_reading: bool) -> list[int]:
        """The messages due at ``now_ms``, in :data:`STREAM_ORDER`, each moved to its next slot.
        DISTANCE_SENSOR waits (keeps its slot) while there is no reading."""
        out = []
        for mid in STREAM_ORDER:
            iv = self.intervals.get(mid, -1)
            if iv <= 0 or now_ms < self.next_due.get(mid, 0):
                continue
            if mid == MSG_DISTANCE_SENSOR and not have_reading:
                continue
            nxt = self.next_due.get(mid, 0) + iv
            self.next_due[mid] = nxt if nxt > now_ms else now_ms + iv  # no burst after falling behind
            out.append(mid)
        return out

    def set_interval(self, param1: float, param2: float, now_ms: int, sensor_form: str) -> int:
        """MAV_CMD_SET_MESSAGE_INTERVAL: param1 the message id, param2 the interval in us (-1 stops,
        0 restores the default). The sector forms go out in DISTANCE_SENSOR's slot, so with
        ``obstacle-distance`` OBSTACLE_DISTANCE's id sets that slot. Returns the MAV_RESULT."""
        if not (math.isfinite(param1) and math.isfinite(param2)):
            return mavlink2.MAV_RESULT_FAILED
        if int(param1) == MSG_OBSTACLE_DISTANCE and sensor_form == "obstacle-distance":
            param1 = float(MSG_DISTANCE_SENSOR)  # the rangefinder stream's slot
        mid = int(param1)
        if mid not in self.defaults:
            return mavlink2.MAV_RESULT_FAILED
        if param2 < 0:
            self.intervals[mid] = -1
        elif param2 == 0:
            self.intervals[mid] = self.defaults[mid]
        else:
            self.intervals[mid] = max(1, int(round(param2 / 1000.0)))
        self.next_due[mid] = now_ms
        return mavlink2.MAV_RESULT_ACCEPTED

    def requestable(self) -> set[int]:
        """What MAV_CMD_REQUEST_MESSAGE may ask for: every stream, HOME_POSITION, AUTOPILOT_VERSION,
        GPS_GLOBAL_ORIGIN."""
        return {MSG_AUTOPILOT_VERSION, MSG_HOME_POSITION, MSG_GPS_GLOBAL_ORIGIN, *self.defaults}


# --- encoders -----------------------------------------------------------------------------------


def heartbeat(mav: Any, personality: Personality, armed: bool, mode: int) -> Any:
    C = mavlink2
    base = C.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (C.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
    status = C.MAV_STATE_ACTIVE if armed else C.MAV_STATE_STANDBY
    return mav.heartbeat_encode(personality.mav_type, personality.mav_autopilot, base, mode, status, 3)


def extended_sys_state(mav: Any, landed_state: int) -> Any:
    return mav.extended_sys_state_encode(mavlink2.MAV_VTOL_STATE_UNDEFINED, landed_state)


def sys_status(mav: Any, has_reading: bool) -> Any:
    """The gyro, the motors and the rangefinder (LASER_POSITION), healthy once it has a reading."""
    C = mavlink2
    bits = (
        C.MAV_SYS_STATUS_SENSOR_3D_GYRO | C.MAV_SYS_STATUS_SENSOR_LASER_POSITION | C.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    )
    healthy = bits if has_reading else bits & ~C.MAV_SYS_STATUS_SENSOR_LASER_POSITION
    return mav.sys_status_encode(bits, bits, healthy, 0, 12600, -1, -1, 0, 0, 0, 0, 0, 0)


def attitude(mav: Any, t: int, s: VehicleSnapshot) -> Any:
    return mav.attitude_encode(
        t, 0.0, 0.0, frames.heading_to_yaw_ned(s.theta), 0.0, 0.0, frames.yaw_rate_map_to_ned(s.yaw_rate)
    )


def _ned_position_velocity(s: VehicleSnapshot) -> tuple[float, float, float, float]:
    if s.velocity is not None:
        vx_map, vy_map = s.velocity
    else:
        vx_map, vy_map = s.v * math.cos(s.theta), s.v * math.sin(s.theta)
    vn, ve = frames.map_to_ned_xy(vx_map, vy_map)
    n, e = frames.map_to_ned_xy(s.x, s.y)
    return n, e, vn, ve


def local_position_ned(mav: Any, t: int, s: VehicleSnapshot) -> Any:
    n, e, vn, ve = _ned_position_velocity(s)
    # (0.0, not -0.0, on the ground: a rover's frames stay byte-identical)
    z = -float(s.altitude) if s.altitude else 0.0
    vz = -float(s.climb) if s.climb else 0.0
    return mav.local_position_ned_encode(t, n, e, z, vn, ve, vz)


def global_position_int(mav: Any, t: int, s: VehicleSnapshot) -> Any:
    """The map position as latitude and longitude around ArduPilot SITL's home (the local origin),
    converted as ``protocols.frames`` converts the fence's and the mission's items."""
    n, e, vn, ve = _ned_position_velocity(s)
    lat_e7, lon_e7 = frames.map_to_latlon(s.x, s.y, HOME_LAT_DEG * 1e7, HOME_LON_DEG * 1e7)
    hdg = int(round(frames.heading_to_compass_deg(s.theta) * 100)) % 36000
    alt_mm = int(round(float(s.altitude) * 1000))
    return mav.global_position_int_encode(
        t,
        lat_e7,
        lon_e7,
        int(HOME_ALT_M * 1000) + alt_mm,
        alt_mm,
        int(round(vn * 100)),
        int(round(ve * 100)),
        int(round(-float(s.climb) * 100)),
        hdg,
    )


def home_position(mav: Any, t: int) -> Any:
    return mav.home_position_encode(
        int(HOME_LAT_DEG * 1e7),
        int(HOME_LON_DEG * 1e7),
        int(HOME_ALT_M * 1000),
        0.0,
        0.0,
        0.0,
        [1.0, 0.0, 0.0, 0.0],
        0.0,
        0.0,
        0.0,
        t * 1000,
    )


def gps_global_origin(mav: Any, t: int) -> Any:
    """The local NED origin: home (ArduPilot's EKF origin is where it got its first fix)."""
    return mav.gps_global_origin_encode(
        int(round(HOME_LAT_DEG * 1e7)), int(round(HOME_LON_DEG * 1e7)), int(HOME_ALT_M * 1000), t * 1000
    )


def mission_current(mav: Any, seq: int, total: int, state: int, in_mission_mode: bool) -> Any:
    return mav.mission_current_encode(int(seq), int(total), int(state), 1 if in_mission_mode else 0)


def autopilot_version(mav: Any, personality: Personality, sysid: int) -> Any:
    C = mavlink2
    caps = (
        C.MAV_PROTOCOL_CAPABILITY_MAVLINK2
        | C.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
        | C.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
        | C.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    )
    return mav.autopilot_version_encode(
        caps, personality.firmware_version, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, sysid
    )


def encode_distance_sensor(
    mav: Any, r: RangeReading, time_boot_ms: int, min_cm: int, max_cm: int, sensor_id: int = 0
) -> Any:
    """DISTANCE_SENSOR for one reading: cm, side as orientation YAW_90 (right) / YAW_270 (left),
    signal_quality 0 (unknown) when valid and 1 when invalid (companion/DESIGN.md §6)."""
    if r.valid and math.isfinite(r.d):
        cm = int(round(r.d * 100.0))
    elif math.isfinite(r.d):
        cm = int(round(r.d * 100.0))
    else:
        cm = max_cm + 1  # no return: out of range, as ArduPilot reports it
    cm = min(max(cm, 0), 65535)
    return mav.distance_sensor_encode(
        int(time_boot_ms) & 0xFFFFFFFF,
        min_cm,
        max_cm,
        cm,
        mavlink2.MAV_DISTANCE_SENSOR_LASER,
        sensor_id,
        mc.side_to_orientation(r.side),
        255,
        0.0,
        0.0,
        [0.0, 0.0, 0.0, 0.0],
        0 if r.valid else 1,
    )


def encode_sectors(mav: Any, r: RangeReading, now_ms: int, sensor_form: str, min_cm: int, max_cm: int) -> list[Any]:
    """The sector form of one reading: 8 DISTANCE_SENSOR (``proximity``) or one OBSTACLE_DISTANCE."""
    C = mavlink2
    t = int(now_ms) & 0xFFFFFFFF
    sec = r.sectors_m if r.sectors_m is not None else ()
    cms = [max_cm + 1 if not math.isfinite(d) else min(max(int(round(d * 100.0)), 0), 65534) for d in sec]
    if sensor_form == "proximity":
        return [
            mav.distance_sensor_encode(
                t,
                min_cm,
                max_cm,
                cm,
                C.MAV_DISTANCE_SENSOR_LASER,
                PROXIMITY_SENSOR_ID + k,
                k,
                255,
                0.0,
                0.0,
                [0.0] * 4,
                0,
            )
            for k, cm in enumerate(cms)
        ]
    # element i centred at 2.5 + 5 i deg: no element straddles the heading or the tail, so the
    # side of the nearest element is always known (companion.mavlink.sectors)
    dist = (cms + [65535] * 72)[:72]
    return [
        mav.obstacle_distance_encode(
            t * 1000,
            C.MAV_DISTANCE_SENSOR_LASER,
            dist,
            5,
            min_cm,
            max_cm,
            5.0,
            OBSTACLE_DISTANCE_OFFSET_DEG,
            C.MAV_FRAME_BODY_FRD,
        )
    ]
