"""Sans-IO MAVLink handling of the SITL vehicle side (an ArduPilot Rover look-alike).

No sockets, no clocks: the caller feeds bytes and the simulated time in, and takes events and
bytes out (h11's shape, STYLE.md)::

    link = VehicleLink(VehicleLinkConfig(sysid=1), VehicleParams())
    events = link.receive_datagram(data, peer, now_ms)      # bytes in -> events, state changes
    link.queue_periodic(snapshot, reading, now_ms)           # telemetry due at this sim time
    for peer, packet in link.packets_to_send(): ...          # bytes out
    v_cmd, yaw_rate_cmd = link.command(now_ms)               # what the vehicle should do now

Built on pymavlink's generated ``pymavlink.dialects.v20.common.MAVLink`` class (``parse_buffer``,
``pack``) with ``robust_parsing`` on, one parser per peer so interleaved senders cannot corrupt
each other. A UDP datagram is a whole number of frames: bytes left over at the end of a datagram
are a truncated frame, counted and dropped (so they cannot swallow the next datagram).

Behaviour, as ArduPilot Rover answers (GCS_Common.cpp, Rover mode numbers):

- HEARTBEAT: MAV_TYPE_GROUND_ROVER, MAV_AUTOPILOT_ARDUPILOTMEGA, base_mode
  MAV_MODE_FLAG_CUSTOM_MODE_ENABLED (+ MAV_MODE_FLAG_SAFETY_ARMED when armed), custom_mode the
  Rover mode number (MANUAL 0, HOLD 4, GUIDED 15), system_status STANDBY / ACTIVE when armed.
- COMMAND_LONG / COMMAND_INT, each answered with COMMAND_ACK addressed to the sender:
  MAV_CMD_COMPONENT_ARM_DISARM (400): param1 1 arms, 0 disarms -> ACCEPTED; arming is refused with
  MAV_RESULT_FAILED (what ArduPilot returns for a failed pre-arm check, with a "PreArm:" STATUSTEXT)
  until the vehicle has produced a rangefinder reading; any other param1 -> UNSUPPORTED. Arming is
  allowed in every supported mode (ArduPilot Rover allows arming in MANUAL, HOLD and GUIDED).
  MAV_CMD_DO_SET_MODE (176) and the SET_MODE message (acked with command = 11, as ArduPilot does):
  base_mode without MAV_MODE_FLAG_CUSTOM_MODE_ENABLED -> UNSUPPORTED; a mode this SITL cannot fly
  (AUTO, RTL, SMART_RTL, INITIALISING or an unknown number) -> FAILED; otherwise ACCEPTED.
  MAV_CMD_SET_MESSAGE_INTERVAL (511): param2 interval in us, -1 stops, 0 restores the default ->
  ACCEPTED for a message this SITL streams, FAILED otherwise. MAV_CMD_GET_MESSAGE_INTERVAL (510) ->
  MESSAGE_INTERVAL. MAV_CMD_REQUEST_MESSAGE (512) and MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES (520)
  -> ACCEPTED and the message once (AUTOPILOT_VERSION, HOME_POSITION and every streamed message),
  FAILED for others. Any other command -> UNSUPPORTED.
- PARAM_REQUEST_LIST / PARAM_REQUEST_READ / PARAM_SET over a short parameter set (so MAVProxy and
  MAVSDK do not wait for parameters forever); unknown names get no reply, like ArduPilot.
- TIMESYNC requests are answered with the simulated time in ns.
- REQUEST_DATA_STREAM (ArduPilot's legacy stream groups) is accepted and ignored: the streams run at
  the defaults below from boot; change them with SET_MESSAGE_INTERVAL.
- SET_POSITION_TARGET_LOCAL_NED: accepted only with target_system equal to this sysid, frame
  MAV_FRAME_BODY_NED or MAV_FRAME_BODY_OFFSET_NED, type_mask 0x05C7 or 0x05E7 and finite vx and
  yaw_rate; vx becomes the forward speed command clipped to [0, v_max], yaw_rate (NED, clockwise)
  becomes the map-frame turn rate through ``protocols.frames``, clipped to +-yaw_rate_max. It is
  acted on only while armed and in GUIDED. Anything else is ignored and counted in ``counters``.
  No accepted setpoint for ``setpoint_timeout_s`` of simulated time -> the command is zero (ArduPilot
  GUIDED stops on its 3 s timeout). Disarmed or not in GUIDED -> the command is zero (brake to stop).

Signing (``VehicleLinkConfig.signing_key``, ``companion.mavlink.signing``): every frame out is signed;
unsigned, wrongly signed and replayed frames in are refused before any handling and counted
(``signature_refused``; setpoints and commands among them separately), so an unsigned client can
neither arm, switch modes nor steer. Refused frames are not routed.

Messages addressed to another system (target_system neither 0 nor this sysid) are ignored and
counted. With ``route`` on, every frame a peer sends that is not addressed to this vehicle alone is
forwarded verbatim to the other peers, as ArduPilot and MAVProxy route between links; that is how a
virtual rangefinder's DISTANCE_SENSOR reaches the service.

Identities (``VehicleLinkConfig.autopilot`` / ``vehicle_type``, ``companion sim --autopilot
--vehicle``; the mode tables are ``companion.mavlink.profiles``' and ``protocols.mavlink_contract``'):

- ardupilot rover (default): all of the above.
- ardupilot copter: HEARTBEAT type MAV_TYPE_QUADROTOR, ArduCopter's modes (boots in STABILIZE 0;
  flies STABILIZE, ALT_HOLD, GUIDED 4, LOITER, LAND 9, BRAKE; every mode but GUIDED and LAND
  hovers, there being no RC). MAV_CMD_NAV_TAKEOFF (param7 = altitude above home, m) is accepted
  when armed in GUIDED on the ground and climbs to it (``climb_max``); a setpoint during the climb
  ends it, as in ArduCopter. LAND (mode, or MAV_CMD_NAV_LAND) descends at ``land_speed`` and
  disarms at touchdown. Armed on the ground without a take-off for DISARM_DELAY (10 s) -> disarmed.
  Setpoints' vz (NED, down positive) is the climb command, clipped to +-``climb_max``.
- px4 (rover or copter): HEARTBEAT autopilot MAV_AUTOPILOT_PX4, custom_mode = (main << 16) |
  (sub << 24); boots in AUTO.LOITER; DO_SET_MODE takes the main mode in param2 and the sub mode
  in param3. OFFBOARD is refused (MAV_RESULT_TEMPORARILY_REJECTED and a STATUSTEXT) unless
  setpoints have been streaming at more than 2 Hz for more than 1 s (PX4's "proof of life"); in
  OFFBOARD, no setpoint for COM_OF_LOSS_T (1 s) -> failsafe to AUTO.LOITER (hold). Copters:
  MAV_CMD_NAV_TAKEOFF when armed on the ground -> AUTO.TAKEOFF to param7 - home altitude (AMSL) or,
  with param7 NaN, MIS_TAKEOFF_ALT; at the altitude AUTO.LOITER. MAV_CMD_NAV_LAND -> AUTO.LAND.
- copters of either autopilot stream EXTENDED_SYS_STATE (landed state: ON_GROUND, TAKEOFF, IN_AIR,
  LANDING) at 1 Hz and report the altitude in LOCAL_POSITION_NED (z = -altitude, vz) and
  GLOBAL_POSITION_INT (relative_alt, alt = home + altitude). Horizontal motion (the unicycle) only
  in the air.

Times: ``now_ms`` is the simulated time in ms, which is also every message's time_boot_ms.
"""

from __future__ import annotations

import math
from collections.abc import Hashable, Iterable
from dataclasses import dataclass, field, fields
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

from companion.core.config import VehicleParams
from companion.mavlink.profiles import VehicleProfile
from protocols import frames
from protocols import mavlink_contract as mc
from protocols.mavlink_frames import discard_partial_frame, read_header

Peer = Hashable  # transport address of a peer, e.g. ("127.0.0.1", 14551); None = every peer

# ArduPilot SITL's default location (CMAC, Canberra), used for GLOBAL_POSITION_INT and HOME_POSITION.
HOME_LAT_DEG = -35.363261
HOME_LON_DEG = 149.165230
HOME_ALT_M = 584.0
_EARTH_RADIUS_M = 6378137.0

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
PROXIMITY_SENSOR_ID = 10  # ArduPilot streams proximity sector k as DISTANCE_SENSOR id 10 + k
OBSTACLE_DISTANCE_OFFSET_DEG = 2.5  # angle_offset of the SITL's OBSTACLE_DISTANCE (sim.sensor.SECTOR_LAYOUTS)

# Default stream intervals in ms of simulated time. HEARTBEAT and SYS_STATUS at 1 Hz; the pose and
# the rangefinder at the 10 Hz sensor rate (one per simulation period, DESIGN section 3);
# GLOBAL_POSITION_INT at 4 Hz like ArduPilot SITL after MAVProxy's default stream request.
DEFAULT_INTERVALS_MS: dict[int, int] = {
    MSG_HEARTBEAT: 1000,
    MSG_SYS_STATUS: 1000,
    MSG_ATTITUDE: 100,
    MSG_LOCAL_POSITION_NED: 100,
    MSG_DISTANCE_SENSOR: 100,
    MSG_GLOBAL_POSITION_INT: 250,
}

# Modes this SITL flies: GUIDED follows setpoints, every other one brakes to a stop (no RC input).
FLYABLE_MODES = frozenset(mc.ROVER_MODES[n] for n in ("MANUAL", "ACRO", "STEERING", "HOLD", "LOITER", "GUIDED"))
COPTER_FLYABLE_MODES = frozenset(
    mc.COPTER_MODES[n] for n in ("STABILIZE", "ALT_HOLD", "GUIDED", "LOITER", "LAND", "BRAKE")
)
PX4_FLYABLE_MODES = frozenset(
    [mc.px4_custom_mode(mc.PX4_MAIN_MODES[n]) for n in ("MANUAL", "ALTCTL", "POSCTL", "STABILIZED", "OFFBOARD")]
    + [mc.PX4_MODE_LOITER]
)
PX4_COPTER_ONLY_MODES = frozenset({mc.PX4_MODE_TAKEOFF, mc.PX4_MODE_LAND})
PX4_VERSION = (1 << 24) | (16 << 16) | (0 << 8) | 255  # 1.16.0 release, as a PX4 v1.16 build reports

# copters' vertical flight phases -> EXTENDED_SYS_STATE.landed_state
LANDED, TAKING_OFF, FLYING, LANDING = "landed", "taking_off", "flying", "landing"
LANDED_STATE = {
    LANDED: mavlink2.MAV_LANDED_STATE_ON_GROUND,
    TAKING_OFF: mavlink2.MAV_LANDED_STATE_TAKEOFF,
    FLYING: mavlink2.MAV_LANDED_STATE_IN_AIR,
    LANDING: mavlink2.MAV_LANDED_STATE_LANDING,
}
GROUND_M = 0.05  # below this altitude a copter is on the ground


# A short parameter set, named like ArduPilot Rover's, so parameter-hungry clients finish loading.
def default_params(sysid: int, vehicle: VehicleParams, timeout_s: float) -> dict[str, float]:
    return {
        "SYSID_THISMAV": float(sysid),
        "FRAME_CLASS": 1.0,  # rover
        "CRUISE_SPEED": float(vehicle.v_max),
        "ATC_ACCEL_MAX": float(vehicle.accel_max),
        "ATC_STR_RAT_MAX": math.degrees(vehicle.yaw_rate_max),
        "GUID_TIMEOUT": float(timeout_s),
        "AVOID_ENABLE": 0.0,
        "FENCE_ENABLE": 0.0,
        "RNGFND1_TYPE": 10.0,  # MAVLink rangefinder
    }


def copter_params(sysid: int, vehicle: VehicleParams, timeout_s: float) -> dict[str, float]:
    """ArduCopter's names for the same set, plus the take-off and disarm ones."""
    return {
        "SYSID_THISMAV": float(sysid),
        "FRAME_CLASS": 1.0,  # quad
        "WPNAV_SPEED": float(vehicle.v_max) * 100.0,  # cm/s
        "PILOT_SPEED_UP": 100.0,  # cm/s: climb_max
        "LAND_SPEED": 50.0,  # cm/s
        "DISARM_DELAY": float(mc.DISARM_DELAY_S),
        "GUID_TIMEOUT": float(timeout_s),
        "AVOID_ENABLE": 0.0,
        "FENCE_ENABLE": 0.0,
        "RNGFND1_TYPE": 10.0,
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
    }


@dataclass(frozen=True)
class VehicleLinkConfig:
    """Identity and behaviour of the vehicle endpoint."""

    sysid: int = mc.DEFAULT_SYSTEM_ID
    compid: int = mc.AUTOPILOT_COMPONENT_ID
    setpoint_timeout_s: float = 3.0  # s of simulated time; ArduPilot's GUIDED timeout default
    min_distance_cm: int = 5  # DISTANCE_SENSOR.min_distance (SensorParams.min_distance)
    max_distance_cm: int = 2000  # DISTANCE_SENSOR.max_distance (SensorParams.max_distance)
    route: bool = True  # forward frames between peers like a MAVLink router
    intervals_ms: tuple[tuple[int, int], ...] = tuple(DEFAULT_INTERVALS_MS.items())
    # MAVLink 2 signing (companion.mavlink.signing): 32-byte secret or None; never printed
    signing_key: bytes | None = field(default=None, repr=False, compare=False)
    signing_link_id: int = 0
    autopilot: str = "ardupilot"  # "ardupilot" | "px4" (identity, module docstring)
    vehicle_type: str = "rover"  # "rover" | "copter"
    climb_max: float = 1.0  # m/s, copters' largest climb / descent rate
    land_speed: float = 0.5  # m/s, copters' descent in LAND
    # rangefinder stream (``--sensor``): "distance" (one DISTANCE_SENSOR), "proximity" (8
    # DISTANCE_SENSOR sectors, orientation = sector, ids 10..17, ArduPilot's form) or
    # "obstacle-distance" (one OBSTACLE_DISTANCE, 72 x 5 deg, MAV_FRAME_BODY_FRD); the sector forms
    # go out in the DISTANCE_SENSOR stream's slot (SET_MESSAGE_INTERVAL of 330 sets that slot)
    sensor_form: str = "distance"


@dataclass
class LinkCounters:
    """What came in, and what was ignored and why. Plain ints; read them any time."""

    bytes_in: int = 0
    frames_in: int = 0  # well-formed frames decoded
    bad_frames: int = 0  # bad CRC, bad prefix, unknown message id, garbage
    truncated: int = 0  # datagrams ending in an incomplete frame
    other_target: int = 0  # addressed to another system or component
    setpoints_accepted: int = 0
    setpoints_not_engaged: int = 0  # valid but the vehicle was not armed in GUIDED
    setpoints_bad_frame: int = 0
    setpoints_bad_mask: int = 0
    setpoints_nonfinite: int = 0
    setpoints_clipped: int = 0  # accepted, but vx or yaw_rate clipped to the limits
    setpoint_timeouts: int = 0
    commands: int = 0
    commands_unsupported: int = 0
    routed: int = 0  # frames forwarded to other peers
    packets_out: int = 0
    signature_refused: int = 0  # unsigned / wrongly signed / replayed frames (with a signing key)
    setpoints_refused_signature: int = 0  # of which SET_POSITION_TARGET_LOCAL_NED
    commands_refused_signature: int = 0  # of which COMMAND_LONG / COMMAND_INT / SET_MODE
    offboard_refused: int = 0  # PX4: OFFBOARD requested without a setpoint stream
    offboard_lost: int = 0  # PX4: OFFBOARD left after COM_OF_LOSS_T without setpoints
    takeoffs: int = 0  # copters: take-offs accepted
    auto_disarms: int = 0  # copters: disarmed on the ground (DISARM_DELAY, touchdown in LAND)

    def as_dict(self) -> dict[str, int]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


# --- events (bytes in -> events out) --------------------------------------------------------


@dataclass(frozen=True)
class SetpointAccepted:
    time_boot_ms: int  # the setpoint's own stamp: the DISTANCE_SENSOR it answers (contract)
    v: float  # m/s forward speed command after clipping
    yaw_rate: float  # rad/s, map frame (counter-clockwise positive), after clipping
    peer: Any = None


@dataclass(frozen=True)
class ModeChanged:
    mode: int
    name: str


@dataclass(frozen=True)
class ArmedChanged:
    armed: bool


@dataclass(frozen=True)
class CommandAnswered:
    command: int
    result: int  # MAV_RESULT


@dataclass(frozen=True)
class PeerMessage:
    """A well-formed message from a peer (for transports that track link health)."""

    peer: Any
    msg_type: str
    src_system: int
    src_component: int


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


@dataclass(frozen=True)
class RangeReading:
    d: float  # m, d_meas (may be NaN when there is no return)
    side: int  # +1 right, -1 left
    valid: bool
    sectors_m: tuple | None = None  # sector forms: (n,) m per sector, inf = nothing within range


class VehicleLink:
    """State machine of the vehicle's MAVLink endpoint. Not thread-safe: one owner drives it."""

    def __init__(
        self,
        config: VehicleLinkConfig = VehicleLinkConfig(),
        vehicle: VehicleParams = VehicleParams(),
        *,
        now_unix: float | None = None,
        signing: Any = None,
    ):
        """now_unix: wall clock for the initial signing timestamp (with a key; default now).
        signing: an existing ``companion.mavlink.signing.LinkSigning`` to keep (a rebooted vehicle keeps
        its key and the streams it has seen, as ArduPilot keeps them in storage)."""
        self.config = config
        self.vehicle = vehicle
        self.counters = LinkCounters()
        self.signing = signing
        if self.signing is None and config.signing_key is not None:
            from companion.mavlink.signing import LinkSigning

            self.signing = LinkSigning(config.signing_key, link_id=config.signing_link_id, now_unix=now_unix)
        self.profile = VehicleProfile(config.autopilot, config.vehicle_type)
        if self.profile.px4:
            self.mode = mc.PX4_MODE_LOITER  # "Hold"
        elif self.profile.multicopter:
            self.mode = mc.COPTER_MODES["STABILIZE"]  # ArduCopter's boot mode
        else:
            self.mode = mc.MODE_HOLD  # ArduPilot Rover boots in its INITIAL_MODE (MANUAL); HOLD is safer here
        self.armed = False
        self.has_reading = False  # arming needs one rangefinder reading (pre-arm check)
        if self.profile.px4:
            self.params = px4_params(config.sysid, vehicle)
        elif self.profile.multicopter:
            self.params = copter_params(config.sysid, vehicle, config.setpoint_timeout_s)
        else:
            self.params = default_params(config.sysid, vehicle, config.setpoint_timeout_s)
        self._param_names = list(self.params)
        self._mav = mavlink2.MAVLink(None, srcSystem=config.sysid, srcComponent=config.compid)
        if self.signing is not None:
            self.signing.setup_sender(self._mav)
        self._parsers: dict[Any, mavlink2.MAVLink] = {}
        self._out: list[tuple[Any, bytes]] = []  # (peer or None for all, packet)
        self._defaults = dict(config.intervals_ms)
        self._intervals = dict(self._defaults)  # msgid -> ms (<= 0 disabled)
        self._next_due: dict[int, int] = {m: 0 for m in self._intervals}
        self._v_cmd = 0.0
        self._w_cmd = 0.0
        self._last_setpoint_ms: int | None = None
        self._timed_out = False
        self._now_ms = 0
        self._pending_requests: list[tuple[Any, int]] = []  # REQUEST_MESSAGE answers owed
        # copters: vertical flight phase, take-off target, climb command (m/s up), the altitude
        # last reported by the world (update())
        self.phase = LANDED
        self.takeoff_target_m: float | None = None
        self._climb_cmd = 0.0
        self.altitude = 0.0
        self._ground_since_ms: int | None = None  # armed on the ground since (DISARM_DELAY)
        # PX4 proof of life: the current unbroken (> 2 Hz) setpoint stream, in sim ms
        self._stream_start_ms: int | None = None
        self._stream_last_ms: int | None = None
        if self.profile.multicopter and MSG_EXTENDED_SYS_STATE not in self._defaults:
            self._defaults[MSG_EXTENDED_SYS_STATE] = 1000
            self._intervals[MSG_EXTENDED_SYS_STATE] = 1000
            self._next_due[MSG_EXTENDED_SYS_STATE] = 0

    # --- state ----------------------------------------------------------------------------

    @property
    def engaged(self) -> bool:
        """Armed and in the identity's control mode (GUIDED, OFFBOARD): setpoints are acted on."""
        return self.armed and self.profile.in_control_mode(self.mode)

    @property
    def expects_setpoints(self) -> bool:
        """Engaged and not in a take-off or landing (lockstep waits for setpoints only then)."""
        return self.engaged and (not self.profile.multicopter or self.phase == FLYING)

    @property
    def mode_name(self) -> str:
        return self.profile.mode_name(self.mode)

    @property
    def landed_state(self) -> int:
        return LANDED_STATE[self.phase] if self.profile.multicopter else mavlink2.MAV_LANDED_STATE_UNDEFINED

    def proof_of_life(self, now_ms: int) -> bool:
        """PX4: setpoints have been streaming above 2 Hz for more than 1 s up to ``now_ms``."""
        if self._stream_start_ms is None or self._stream_last_ms is None:
            return False
        gap_ms = 1000.0 / mc.PX4_OFFBOARD_MIN_RATE_HZ
        return (
            now_ms - self._stream_last_ms <= gap_ms
            and self._stream_last_ms - self._stream_start_ms > mc.PX4_OFFBOARD_PROOF_S * 1000.0
        )

    def update(self, now_ms: int, altitude: float, climb: float) -> list[Any]:
        """Once per simulation period, before :meth:`command`: the world's altitude (m, up) and
        climb (m/s) drive the copters' flight phase (take-off done, touchdown, DISARM_DELAY) and
        PX4's offboard-loss failsafe. Returns the events it caused (mode / arming changes)."""
        events: list[Any] = []
        self._now_ms = now_ms
        prof = self.profile
        if prof.px4 and self.engaged and prof.in_control_mode(self.mode):
            loss_ms = self.params.get("COM_OF_LOSS_T", mc.PX4_COM_OF_LOSS_T_S) * 1000.0
            last = self._stream_last_ms
            if last is None or now_ms - last > loss_ms:
                self.counters.offboard_lost += 1
                self._set_mode_internal(mc.PX4_MODE_LOITER, events)
                self._statustext(mavlink2.MAV_SEVERITY_WARNING, "Failsafe: no offboard, activating Hold")
        if not prof.multicopter:
            return events
        self.altitude = float(altitude)
        on_ground = altitude <= GROUND_M
        if self.phase == TAKING_OFF:
            if self.takeoff_target_m is not None and altitude >= self.takeoff_target_m - 1e-6:
                self.phase = FLYING
                self.takeoff_target_m = None
                if prof.px4 and self.mode == mc.PX4_MODE_TAKEOFF:
                    self._set_mode_internal(mc.PX4_MODE_LOITER, events)
        elif self.phase in (FLYING, LANDING) and on_ground and climb <= 0.0:
            self.phase = LANDED
            if self.armed and self._landing_mode():
                self.armed = False
                self.counters.auto_disarms += 1
                self._clear_setpoint()
                events.append(ArmedChanged(False))
                self._statustext(mavlink2.MAV_SEVERITY_INFO, "Landed: disarmed")
        elif self.phase == FLYING and self._landing_mode():
            self.phase = LANDING
        if self.phase == LANDED and self.armed:
            if self._ground_since_ms is None:
                self._ground_since_ms = now_ms
            delay = self.params.get("DISARM_DELAY", self.params.get("COM_DISARM_PRFLT", mc.DISARM_DELAY_S))
            if delay > 0 and now_ms - self._ground_since_ms >= delay * 1000.0:
                self.armed = False
                self.counters.auto_disarms += 1
                self._clear_setpoint()
                events.append(ArmedChanged(False))
                self._statustext(mavlink2.MAV_SEVERITY_INFO, "Disarming: on the ground (DISARM_DELAY)")
        else:
            self._ground_since_ms = None
        return events

    def _landing_mode(self) -> bool:
        return self.mode == (mc.PX4_MODE_LAND if self.profile.px4 else mc.COPTER_MODE_LAND)

    def climb_command(self, now_ms: int, dt_s: float) -> float:
        """Copters: climb rate (m/s, up positive) to hold over the next ``dt_s``; 0 for rovers.
        A take-off climbs at ``climb_max`` and stops exactly at its target altitude."""
        if not self.profile.multicopter or not self.armed:
            return 0.0
        cmax = self.config.climb_max
        if self.phase == TAKING_OFF and self.takeoff_target_m is not None:
            return min(cmax, max(0.0, (self.takeoff_target_m - self.altitude) / dt_s))
        if self._landing_mode():
            return -self.config.land_speed
        if self.phase != FLYING:
            return 0.0
        v, _ = self.command(now_ms)  # applies the setpoint timeout and the engagement
        if not self.engaged or self._last_setpoint_ms is None or self._timed_out:
            return 0.0
        return min(max(self._climb_cmd, -cmax), cmax)

    def interval_ms(self, msgid: int) -> int:
        return self._intervals.get(msgid, -1)

    def command(self, now_ms: int) -> tuple[float, float]:
        """(forward speed m/s, map yaw rate rad/s) to hold over the next period."""
        if not self.engaged or self._last_setpoint_ms is None:
            return 0.0, 0.0
        if self.profile.multicopter and self.phase != FLYING:
            return 0.0, 0.0  # on the ground, climbing out or landing: no horizontal motion
        if now_ms - self._last_setpoint_ms > self.config.setpoint_timeout_s * 1000.0:
            if not self._timed_out:
                self._timed_out = True
                self.counters.setpoint_timeouts += 1
            return 0.0, 0.0
        return self._v_cmd, self._w_cmd

    def flyable(self, mode: int) -> bool:
        prof = self.profile
        if prof.px4:
            return mode in PX4_FLYABLE_MODES or (prof.multicopter and mode in PX4_COPTER_ONLY_MODES)
        return mode in (COPTER_FLYABLE_MODES if prof.multicopter else FLYABLE_MODES)

    def set_mode(self, mode: int) -> bool:
        if not self.flyable(mode):
            return False
        if mode != self.mode:
            self.mode = mode
            self._clear_setpoint()
            if (
                self.profile.multicopter
                and self.phase == TAKING_OFF
                and not (mode == mc.COPTER_MODE_GUIDED or mode == mc.PX4_MODE_TAKEOFF)
            ):
                self.phase = FLYING if self.altitude > GROUND_M else LANDED  # take-off abandoned
                self.takeoff_target_m = None
        return True

    def _set_mode_internal(self, mode: int, events: list[Any]) -> None:
        if mode != self.mode and self.set_mode(mode):
            events.append(ModeChanged(self.mode, self.mode_name))

    @property
    def hold_mode(self) -> int:
        """The mode another client (or a failsafe) takes over in: HOLD, LOITER, AUTO.LOITER."""
        if self.profile.px4:
            return mc.PX4_MODE_LOITER
        return mc.COPTER_MODES["LOITER"] if self.profile.multicopter else mc.MODE_HOLD

    def set_armed(self, armed: bool) -> bool:
        if armed and not self.has_reading:
            return False
        if armed != self.armed:
            self.armed = armed
            self._clear_setpoint()
        return True

    def _clear_setpoint(self) -> None:
        self._v_cmd = self._w_cmd = 0.0
        self._climb_cmd = 0.0
        self._last_setpoint_ms = None
        self._timed_out = False

    # --- bytes in ---------------------------------------------------------------------------

    def receive_datagram(self, data: bytes, peer: Any, now_ms: int) -> list[Any]:
        """Feed one datagram (a whole number of frames). Returns the events it caused."""
        events = self.receive_stream(data, peer, now_ms)
        parser = self._parsers.get(peer)
        if parser is not None and parser.buf_len() > 0:
            self.counters.truncated += 1
            discard_partial_frame(parser)
        return events

    def receive_stream(self, data: bytes, peer: Any, now_ms: int) -> list[Any]:
        """Feed bytes of a stream (TCP, serial): incomplete frames wait for more bytes."""
        self._now_ms = now_ms
        self.counters.bytes_in += len(data)
        parser = self._parsers.get(peer)
        if parser is None:
            parser = mavlink2.MAVLink(None, srcSystem=self.config.sysid, srcComponent=self.config.compid)
            parser.robust_parsing = True
            if self.signing is not None:
                self.signing.setup_parser(parser)
            self._parsers[peer] = parser
        try:
            msgs = parser.parse_buffer(data) or []
        except Exception:  # pymavlink raises on some malformed input even when robust
            self.counters.bad_frames += 1
            discard_partial_frame(parser)
            return []
        events: list[Any] = []
        for msg in msgs:
            if (
                self.signing is not None
                and msg.get_type() == "BAD_DATA"
                and "signature" in str(getattr(msg, "reason", ""))
            ):
                self._count_refused(msg)
                continue
            if msg.get_type() in ("BAD_DATA", "UNKNOWN") or msg.get_msgId() < 0:
                self.counters.bad_frames += 1
                continue
            self.counters.frames_in += 1
            try:
                self._handle(msg, peer, now_ms, events)
            except Exception:  # a field a handler did not expect must never stop the vehicle
                self.counters.bad_frames += 1
        return events

    def _count_refused(self, msg: Any) -> None:
        c = self.counters
        c.signature_refused += 1
        h = read_header(bytes(getattr(msg, "data", b"") or b""))  # the refused frame's bytes
        msgid = -1 if h is None else h.msgid
        if msgid == mavlink2.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED:
            c.setpoints_refused_signature += 1
        elif msgid in (
            mavlink2.MAVLINK_MSG_ID_COMMAND_LONG,
            mavlink2.MAVLINK_MSG_ID_COMMAND_INT,
            mavlink2.MAVLINK_MSG_ID_SET_MODE,
        ):
            c.commands_refused_signature += 1

    def _targets_me(self, msg: Any, *, strict: bool = False) -> bool:
        ts = getattr(msg, "target_system", 0)
        tc = getattr(msg, "target_component", 0)
        sys_ok = ts == self.config.sysid or (ts == 0 and not strict)
        comp_ok = tc in (0, self.config.compid)
        if not (sys_ok and comp_ok):
            self.counters.other_target += 1
            return False
        return True

    def _handle(self, msg: Any, peer: Any, now_ms: int, events: list[Any]) -> None:
        mtype = msg.get_type()
        events.append(PeerMessage(peer, mtype, msg.get_srcSystem(), msg.get_srcComponent()))
        if self.config.route:
            self._route(msg, peer)
        if msg.get_srcSystem() == self.config.sysid and msg.get_srcComponent() == self.config.compid:
            return  # our own frame looped back
        if mtype == "SET_POSITION_TARGET_LOCAL_NED":
            self._handle_setpoint(msg, peer, now_ms, events)
        elif mtype in ("COMMAND_LONG", "COMMAND_INT"):
            if self._targets_me(msg):
                self._handle_command(msg, peer, events)
        elif mtype == "SET_MODE":
            if msg.target_system != self.config.sysid:
                self.counters.other_target += 1
                return
            result = self._set_mode_common(msg.base_mode, msg.custom_mode, events)
            self._ack(peer, msg, mavlink2.MAVLINK_MSG_ID_SET_MODE, result, events)
        elif mtype == "PARAM_REQUEST_LIST":
            if self._targets_me(msg):
                for i, name in enumerate(self._param_names):
                    self._send_param(peer, name, i)
        elif mtype == "PARAM_REQUEST_READ":
            if self._targets_me(msg):
                wanted: str | None = (
                    msg.param_id
                    if msg.param_index < 0
                    else (self._param_names[msg.param_index] if msg.param_index < len(self._param_names) else None)
                )
                if wanted is not None and wanted in self.params:
                    self._send_param(peer, wanted, self._param_names.index(wanted))
        elif mtype == "PARAM_SET":
            if self._targets_me(msg) and msg.param_id in self.params and math.isfinite(msg.param_value):
                self.params[msg.param_id] = float(msg.param_value)
                self._send_param(None, msg.param_id, self._param_names.index(msg.param_id))
        elif mtype == "TIMESYNC":
            if msg.tc1 == 0:
                self._queue(peer, self._mav.timesync_encode(now_ms * 1_000_000, msg.ts1))

    def _route(self, msg: Any, peer: Any) -> None:
        ts = getattr(msg, "target_system", 0)
        if ts == self.config.sysid and getattr(msg, "target_component", 0) == self.config.compid:
            return
        self._out.append((("except", peer), bytes(msg.get_msgbuf())))
        self.counters.routed += 1

    def _handle_setpoint(self, msg: Any, peer: Any, now_ms: int, events: list[Any]) -> None:
        c = self.counters
        if not self._targets_me(msg, strict=True):
            return
        if msg.coordinate_frame not in mc.ACCEPTED_SETPOINT_FRAMES:
            c.setpoints_bad_frame += 1
            return
        if msg.type_mask not in mc.ACCEPTED_TYPE_MASKS:
            c.setpoints_bad_mask += 1
            return
        if not (math.isfinite(msg.vx) and math.isfinite(msg.yaw_rate)):
            c.setpoints_nonfinite += 1
            return
        if self.profile.px4:  # PX4's proof of life: an unbroken stream, engaged or not
            gap_ms = 1000.0 / mc.PX4_OFFBOARD_MIN_RATE_HZ
            if self._stream_last_ms is None or now_ms - self._stream_last_ms > gap_ms:
                self._stream_start_ms = now_ms
            self._stream_last_ms = now_ms
        if not self.engaged:
            c.setpoints_not_engaged += 1
            return
        if self.profile.multicopter:
            self._climb_cmd = -float(msg.vz) if math.isfinite(msg.vz) else 0.0  # NED down -> up
            if self.phase == TAKING_OFF and not self.profile.px4:
                # ArduCopter: a velocity target during the take-off ends it (velocity control)
                self.phase = FLYING
                self.takeoff_target_m = None
        v = min(max(float(msg.vx), 0.0), self.vehicle.v_max)
        w_max = self.vehicle.yaw_rate_max
        w = min(max(frames.yawspeed_ned_to_map(float(msg.yaw_rate)), -w_max), w_max)
        if v != msg.vx or w != frames.yawspeed_ned_to_map(msg.yaw_rate):
            c.setpoints_clipped += 1
        c.setpoints_accepted += 1
        self._v_cmd, self._w_cmd = v, w
        self._last_setpoint_ms = now_ms
        self._timed_out = False
        events.append(SetpointAccepted(int(msg.time_boot_ms), v, w, peer))

    def _handle_command(self, msg: Any, peer: Any, events: list[Any]) -> None:
        self.counters.commands += 1
        cmd = msg.command
        p1, p2 = msg.param1, msg.param2
        C = mavlink2
        if cmd == C.MAV_CMD_COMPONENT_ARM_DISARM:
            if p1 == 1.0:
                was = self.armed
                if self.set_armed(True):
                    result = C.MAV_RESULT_ACCEPTED
                    if not was:
                        events.append(ArmedChanged(True))
                else:
                    result = C.MAV_RESULT_FAILED
                    self._statustext(C.MAV_SEVERITY_CRITICAL, "PreArm: Rangefinder: no reading yet")
            elif p1 == 0.0:
                was = self.armed
                self.set_armed(False)
                result = C.MAV_RESULT_ACCEPTED
                if was:
                    events.append(ArmedChanged(False))
            else:
                result = C.MAV_RESULT_UNSUPPORTED
        elif cmd == C.MAV_CMD_DO_SET_MODE:
            base = int(p1) if math.isfinite(p1) else 0
            custom = int(p2) if math.isfinite(p2) and 0 <= p2 < 2**32 else 2**32 - 1
            if self.profile.px4:  # PX4: param2 main mode, param3 sub mode
                p3 = msg.param3
                sub = int(p3) if math.isfinite(p3) and 0 <= p3 < 256 else 0
                custom = mc.px4_custom_mode(custom, sub) if 0 <= custom < 256 else 2**32 - 1
            result = self._set_mode_common(base, custom, events)
        elif cmd == C.MAV_CMD_NAV_TAKEOFF:
            result = self._takeoff(msg.param7, events)
        elif cmd == C.MAV_CMD_NAV_LAND and self.profile.multicopter:
            old = self.mode
            ok = self.set_mode(mc.PX4_MODE_LAND if self.profile.px4 else mc.COPTER_MODE_LAND)
            if ok and self.mode != old:
                events.append(ModeChanged(self.mode, self.mode_name))
            result = C.MAV_RESULT_ACCEPTED if ok else C.MAV_RESULT_FAILED
        elif cmd == C.MAV_CMD_SET_MESSAGE_INTERVAL:
            result = self._set_interval(p1, p2)
        elif cmd == C.MAV_CMD_GET_MESSAGE_INTERVAL:
            mid = int(p1) if math.isfinite(p1) else -1
            if mid in self._intervals:
                ms = self._intervals[mid]
                self._queue(peer, self._mav.message_interval_encode(mid, ms * 1000 if ms > 0 else -1))
                result = C.MAV_RESULT_ACCEPTED
            else:
                result = C.MAV_RESULT_FAILED
        elif cmd in (C.MAV_CMD_REQUEST_MESSAGE, C.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES):
            mid = (
                MSG_AUTOPILOT_VERSION
                if cmd == C.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES
                else (int(p1) if math.isfinite(p1) else -1)
            )
            result = C.MAV_RESULT_ACCEPTED if mid in self._requestable() else C.MAV_RESULT_FAILED
            if result == C.MAV_RESULT_ACCEPTED:
                self._pending_requests.append((peer, mid))
        else:
            self.counters.commands_unsupported += 1
            result = C.MAV_RESULT_UNSUPPORTED
        self._ack(peer, msg, cmd, result, events)

    def _takeoff(self, param7: float, events: list[Any]) -> int:
        """MAV_CMD_NAV_TAKEOFF (module docstring): ArduCopter param7 = altitude above home; PX4
        param7 = AMSL altitude, NaN = MIS_TAKEOFF_ALT."""
        C, prof = mavlink2, self.profile
        if not prof.multicopter:
            self.counters.commands_unsupported += 1
            return C.MAV_RESULT_UNSUPPORTED
        if not self.armed:
            self._statustext(C.MAV_SEVERITY_WARNING, "Takeoff: not armed")
            return C.MAV_RESULT_DENIED if prof.px4 else C.MAV_RESULT_FAILED
        if self.phase != LANDED:
            return C.MAV_RESULT_FAILED  # already flying
        if prof.px4:
            target = (float(param7) - HOME_ALT_M) if math.isfinite(param7) else self.params["MIS_TAKEOFF_ALT"]
        else:
            if self.mode != mc.COPTER_MODE_GUIDED:
                return C.MAV_RESULT_FAILED
            target = float(param7)
        if not (math.isfinite(target) and 0.5 <= target <= 100.0):
            return C.MAV_RESULT_FAILED
        self.phase = TAKING_OFF
        self.takeoff_target_m = target
        self.counters.takeoffs += 1
        if prof.px4:
            old = self.mode
            self.mode = mc.PX4_MODE_TAKEOFF
            self._clear_setpoint()
            if old != self.mode:
                events.append(ModeChanged(self.mode, self.mode_name))
        return C.MAV_RESULT_ACCEPTED

    def _requestable(self) -> set[int]:
        return {MSG_AUTOPILOT_VERSION, MSG_HOME_POSITION, *self._defaults}

    def _set_mode_common(self, base_mode: int, custom_mode: int, events: list[Any]) -> int:
        C = mavlink2
        if not base_mode & C.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return C.MAV_RESULT_UNSUPPORTED
        old = self.mode
        if (
            self.profile.px4
            and self.profile.in_control_mode(custom_mode)
            and not self.profile.in_control_mode(old)
            and not self.proof_of_life(self._now_ms)
        ):
            self.counters.offboard_refused += 1
            self._statustext(C.MAV_SEVERITY_CRITICAL, "Switching to Offboard is currently not available")
            return C.MAV_RESULT_TEMPORARILY_REJECTED
        if not self.set_mode(custom_mode):
            return C.MAV_RESULT_FAILED
        if self.mode != old:
            events.append(ModeChanged(self.mode, self.mode_name))
        return C.MAV_RESULT_ACCEPTED

    def encode_sectors(self, r: RangeReading, now_ms: int) -> list[Any]:
        """The sector form of one reading: 8 DISTANCE_SENSOR (proximity) or one OBSTACLE_DISTANCE."""
        mav, C, cfg = self._mav, mavlink2, self.config
        t = int(now_ms) & 0xFFFFFFFF
        sec = r.sectors_m if r.sectors_m is not None else ()
        cms = [
            cfg.max_distance_cm + 1 if not math.isfinite(d) else min(max(int(round(d * 100.0)), 0), 65534) for d in sec
        ]
        if cfg.sensor_form == "proximity":
            return [
                mav.distance_sensor_encode(
                    t,
                    cfg.min_distance_cm,
                    cfg.max_distance_cm,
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
                cfg.min_distance_cm,
                cfg.max_distance_cm,
                5.0,
                OBSTACLE_DISTANCE_OFFSET_DEG,
                C.MAV_FRAME_BODY_FRD,
            )
        ]

    def _set_interval(self, p1: float, p2: float) -> int:
        if not (math.isfinite(p1) and math.isfinite(p2)):
            return mavlink2.MAV_RESULT_FAILED
        if int(p1) == MSG_OBSTACLE_DISTANCE and self.config.sensor_form == "obstacle-distance":
            p1 = float(MSG_DISTANCE_SENSOR)  # the rangefinder stream's slot
        mid = int(p1)
        if mid not in self._defaults:
            return mavlink2.MAV_RESULT_FAILED
        if p2 < 0:
            self._intervals[mid] = -1
        elif p2 == 0:
            self._intervals[mid] = self._defaults[mid]
        else:
            self._intervals[mid] = max(1, int(round(p2 / 1000.0)))
        self._next_due[mid] = self._now_ms
        return mavlink2.MAV_RESULT_ACCEPTED

    def _ack(self, peer: Any, msg: Any, command: int, result: int, events: list[Any]) -> None:
        self._queue(
            peer, self._mav.command_ack_encode(command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent())
        )
        events.append(CommandAnswered(command, result))

    # --- bytes out --------------------------------------------------------------------------

    def _queue(self, peer: Any, msg: Any) -> None:
        self._out.append((peer, bytes(msg.pack(self._mav))))
        self._mav.seq = (self._mav.seq + 1) % 256
        self.counters.packets_out += 1

    def _statustext(self, severity: int, text: str) -> None:
        self._queue(None, self._mav.statustext_encode(severity, text.encode()[:50]))

    def _send_param(self, peer: Any, name: str, index: int) -> None:
        self._queue(
            peer,
            self._mav.param_value_encode(
                name.encode(), self.params[name], mavlink2.MAV_PARAM_TYPE_REAL32, len(self._param_names), index
            ),
        )

    def packets_to_send(self) -> list[tuple[Any, bytes]]:
        """Drain the outgoing packets: (peer, bytes); peer None = every peer,
        ("except", p) = every peer but p (routed frames)."""
        out, self._out = self._out, []
        return out

    def queue_periodic(self, snap: VehicleSnapshot, reading: RangeReading | None, now_ms: int) -> bool:
        """Queue the telemetry due at ``now_ms``. Returns True if a DISTANCE_SENSOR went out."""
        self._now_ms = now_ms
        if reading is not None:
            self.has_reading = True
        sent_range = False
        for mid in (
            MSG_HEARTBEAT,
            MSG_SYS_STATUS,
            MSG_DISTANCE_SENSOR,
            MSG_LOCAL_POSITION_NED,
            MSG_ATTITUDE,
            MSG_GLOBAL_POSITION_INT,
            MSG_EXTENDED_SYS_STATE,
        ):
            iv = self._intervals.get(mid, -1)
            if iv <= 0 or now_ms < self._next_due.get(mid, 0):
                continue
            if mid == MSG_DISTANCE_SENSOR and reading is None:
                continue
            nxt = self._next_due.get(mid, 0) + iv
            self._next_due[mid] = nxt if nxt > now_ms else now_ms + iv  # no burst after falling behind
            if mid == MSG_DISTANCE_SENSOR and reading is not None and self.config.sensor_form != "distance":
                for m in self.encode_sectors(reading, now_ms):
                    self._queue(None, m)
                sent_range = True
                continue
            self._queue(None, self.encode(mid, snap, reading, now_ms))
            sent_range |= mid == MSG_DISTANCE_SENSOR
        self.flush_requests(snap, reading, now_ms)
        return sent_range

    def flush_requests(self, snap: VehicleSnapshot, reading: RangeReading | None, now_ms: int) -> None:
        """Answer REQUEST_MESSAGE right away (between periods) with the current state."""
        pending, self._pending_requests = self._pending_requests, []
        for peer, mid in pending:
            if mid == MSG_DISTANCE_SENSOR and reading is None:
                continue
            self._queue(peer, self.encode(mid, snap, reading, now_ms))

    def encode(self, mid: int, s: VehicleSnapshot, r: RangeReading | None, now_ms: int) -> Any:
        """One message describing the vehicle at ``now_ms``."""
        mav, C = self._mav, mavlink2
        t = int(now_ms) & 0xFFFFFFFF
        if mid == MSG_HEARTBEAT:
            base = C.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (C.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0)
            status = C.MAV_STATE_ACTIVE if self.armed else C.MAV_STATE_STANDBY
            vtype = C.MAV_TYPE_QUADROTOR if self.profile.multicopter else C.MAV_TYPE_GROUND_ROVER
            ap = C.MAV_AUTOPILOT_PX4 if self.profile.px4 else C.MAV_AUTOPILOT_ARDUPILOTMEGA
            return mav.heartbeat_encode(vtype, ap, base, self.mode, status, 3)
        if mid == MSG_EXTENDED_SYS_STATE:
            return mav.extended_sys_state_encode(C.MAV_VTOL_STATE_UNDEFINED, self.landed_state)
        if mid == MSG_SYS_STATUS:
            bits = (
                C.MAV_SYS_STATUS_SENSOR_3D_GYRO
                | C.MAV_SYS_STATUS_SENSOR_LASER_POSITION
                | C.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
            )
            healthy = bits if self.has_reading else bits & ~C.MAV_SYS_STATUS_SENSOR_LASER_POSITION
            return mav.sys_status_encode(bits, bits, healthy, 0, 12600, -1, -1, 0, 0, 0, 0, 0, 0)
        if mid == MSG_ATTITUDE:
            return mav.attitude_encode(
                t, 0.0, 0.0, frames.heading_to_yaw_ned(s.theta), 0.0, 0.0, frames.yaw_rate_map_to_ned(s.yaw_rate)
            )
        vx_map, vy_map = s.v * math.cos(s.theta), s.v * math.sin(s.theta)
        vn, ve = frames.map_to_ned_xy(vx_map, vy_map)
        n, e = frames.map_to_ned_xy(s.x, s.y)
        if mid == MSG_LOCAL_POSITION_NED:
            # (0.0, not -0.0, on the ground: a rover's frames stay byte-identical)
            z = -float(s.altitude) if s.altitude else 0.0
            vz = -float(s.climb) if s.climb else 0.0
            return mav.local_position_ned_encode(t, n, e, z, vn, ve, vz)
        if mid == MSG_GLOBAL_POSITION_INT:
            lat = HOME_LAT_DEG + math.degrees(n / _EARTH_RADIUS_M)
            lon = HOME_LON_DEG + math.degrees(e / (_EARTH_RADIUS_M * math.cos(math.radians(HOME_LAT_DEG))))
            hdg = int(round(frames.heading_to_compass_deg(s.theta) * 100)) % 36000
            alt_mm = int(round(float(s.altitude) * 1000))
            return mav.global_position_int_encode(
                t,
                int(round(lat * 1e7)),
                int(round(lon * 1e7)),
                int(HOME_ALT_M * 1000) + alt_mm,
                alt_mm,
                int(round(vn * 100)),
                int(round(ve * 100)),
                int(round(-float(s.climb) * 100)),
                hdg,
            )
        if mid == MSG_DISTANCE_SENSOR:
            assert r is not None
            return encode_distance_sensor(mav, r, t, self.config.min_distance_cm, self.config.max_distance_cm)
        if mid == MSG_HOME_POSITION:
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
        if mid == MSG_AUTOPILOT_VERSION:
            caps = (
                C.MAV_PROTOCOL_CAPABILITY_MAVLINK2
                | C.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                | C.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | C.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
            )
            version = (4 << 24) | (5 << 16) | (0 << 8) | 255  # 4.5.0 official, like a Rover-4.5 build
            if self.profile.px4:
                version = PX4_VERSION
            return mav.autopilot_version_encode(
                caps, version, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, self.config.sysid
            )
        raise ValueError(f"cannot encode message id {mid}")


def encode_distance_sensor(
    mav: Any, r: RangeReading, time_boot_ms: int, min_cm: int, max_cm: int, sensor_id: int = 0
) -> Any:
    """DISTANCE_SENSOR for one reading: cm, side as orientation YAW_90 (right) / YAW_270 (left),
    signal_quality 0 (unknown) when valid and 1 when invalid (DESIGN section 3)."""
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


def peer_targets(dest: Any, peers: Iterable[Any]) -> list[Any]:
    """Resolve a packet destination from ``packets_to_send`` against the known peers."""
    peers = list(peers)
    if dest is None:
        return peers
    if isinstance(dest, tuple) and len(dest) == 2 and dest[0] == "except":
        return [p for p in peers if p != dest[1]]
    return [dest]
