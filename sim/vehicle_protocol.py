"""Sans-IO MAVLink handling of the SITL vehicle side (an ArduPilot Rover look-alike).

No sockets, no clocks (the sans-IO shape of h11): the caller feeds bytes and the simulated time
in, and takes events and bytes out::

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
  (SMART_RTL, INITIALISING or an unknown number), or AUTO without a mission ("No Mission. Can't set
  AUTO.") -> FAILED; otherwise ACCEPTED.
  MAV_CMD_SET_MESSAGE_INTERVAL (511): param2 interval in us, -1 stops, 0 restores the default ->
  ACCEPTED for a message this SITL streams, FAILED otherwise. MAV_CMD_GET_MESSAGE_INTERVAL (510) ->
  MESSAGE_INTERVAL. MAV_CMD_REQUEST_MESSAGE (512) and MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES (520)
  -> ACCEPTED and the message once (AUTOPILOT_VERSION, HOME_POSITION, GPS_GLOBAL_ORIGIN and every
  streamed message), FAILED for others. MAV_CMD_DO_SET_MISSION_CURRENT (224) and
  MAV_CMD_DO_PAUSE_CONTINUE (193): ``sim.vehicle_mission``. Any other command -> UNSUPPORTED.
- The mission protocol (missions, fences, rally points; MISSION_SET_CURRENT; MISSION_CURRENT when
  the item changes and at its stream interval once asked for; MISSION_ITEM_REACHED), AUTO and RTL:
  ``sim.vehicle_mission``.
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

This module decodes the frames and answers them; the rest lives beside it: the identities in
``sim.autopilot``, the arming and mode machine in ``sim.vehicle_state`` (:class:`VehicleLink` is
one), the stream schedule and the telemetry encoders in ``sim.vehicle_telemetry``.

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
  in param3. OFFBOARD is refused (MAV_RESULT_TEMPORARILY_REJECTED and a STATUSTEXT) unless a
  setpoint came within COM_OF_LOSS_T (1 s), as PX4's commander checks (OffboardChecks); in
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
from protocols import mavlink_contract as mc
from protocols.mavlink_frames import discard_partial_frame, read_header
from sim import vehicle_telemetry as tm
from sim.autopilot import Personality
from sim.vehicle_mission import MISSION_PROTOCOL_MESSAGES, MissionItemReached, MissionServer, PlanChanged
from sim.vehicle_state import VehicleState
from sim.vehicle_telemetry import (
    DEFAULT_INTERVALS_MS,
    MSG_ATTITUDE,
    MSG_AUTOPILOT_VERSION,
    MSG_DISTANCE_SENSOR,
    MSG_EXTENDED_SYS_STATE,
    MSG_GLOBAL_POSITION_INT,
    MSG_GPS_GLOBAL_ORIGIN,
    MSG_HEARTBEAT,
    MSG_HOME_POSITION,
    MSG_LOCAL_POSITION_NED,
    MSG_MISSION_CURRENT,
    MSG_SYS_STATUS,
    RangeReading,
    StreamSchedule,
    VehicleSnapshot,
)

Peer = Hashable  # transport address of a peer, e.g. ("127.0.0.1", 14551); None = every peer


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


# --- events (bytes in -> events out; the state changes are sim.vehicle_state's) ----------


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


class VehicleLink(VehicleState):
    """The vehicle's MAVLink endpoint: frames in, answers and telemetry out, with the arming and
    mode machine it is (:class:`sim.vehicle_state.VehicleState`). Not thread-safe: one owner
    drives it."""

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
        self.signing = signing
        if self.signing is None and config.signing_key is not None:
            from companion.mavlink.signing import LinkSigning

            self.signing = LinkSigning(config.signing_key, link_id=config.signing_link_id, now_unix=now_unix)
        personality = Personality(VehicleProfile(config.autopilot, config.vehicle_type))
        self._mav = mavlink2.MAVLink(None, srcSystem=config.sysid, srcComponent=config.compid)
        super().__init__(
            personality,
            vehicle,
            personality.parameters(config.sysid, vehicle, config.setpoint_timeout_s),
            LinkCounters(),
            setpoint_timeout_s=config.setpoint_timeout_s,
            climb_max=config.climb_max,
            land_speed=config.land_speed,
            missions=MissionServer(self._mav),
        )
        self._param_names = list(self.params)
        if self.signing is not None:
            self.signing.setup_sender(self._mav)
        self._parsers: dict[Any, mavlink2.MAVLink] = {}
        self._out: list[tuple[Any, bytes]] = []  # (peer or None for all, packet)
        self.streams = StreamSchedule(config.intervals_ms, self.profile.multicopter)
        self._pending_requests: list[tuple[Any, int]] = []  # REQUEST_MESSAGE answers owed

    def interval_ms(self, msgid: int) -> int:
        return self.streams.interval_ms(msgid)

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
            result = self.request_mode(msg.base_mode, msg.custom_mode, events)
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
        elif mtype in MISSION_PROTOCOL_MESSAGES:
            if self._targets_me(msg):
                answers, evs = self.missions.handle(msg, peer, now_ms)
                for dest, m in answers:
                    self._queue(dest, m)
                for ev in evs:
                    if isinstance(ev, PlanChanged) and ev.mission_type == 0:
                        self.runner.plan_changed()
                        if self.in_auto:  # a new mission under way: it starts over
                            self.runner.enter(self._pos)
                    events.append(ev)
        elif mtype == "MISSION_SET_CURRENT":
            if self._targets_me(msg) and self.set_mission_current(msg.seq) == mavlink2.MAV_RESULT_ACCEPTED:
                self._queue(None, self.encode(MSG_MISSION_CURRENT, None, None, now_ms))  # type: ignore[arg-type]
                self.mission_current_sent()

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
        self.accept_setpoint(msg.time_boot_ms, msg.vx, msg.vz, msg.yaw_rate, peer, now_ms, events)

    def _handle_command(self, msg: Any, peer: Any, events: list[Any]) -> None:
        self.counters.commands += 1
        cmd = msg.command
        p1, p2 = msg.param1, msg.param2
        C = mavlink2
        if cmd == C.MAV_CMD_COMPONENT_ARM_DISARM:
            result = self.arm_disarm(p1, events)
        elif cmd == C.MAV_CMD_DO_SET_MODE:
            base = int(p1) if math.isfinite(p1) else 0
            custom = int(p2) if math.isfinite(p2) and 0 <= p2 < 2**32 else 2**32 - 1
            if self.profile.px4:  # PX4: param2 main mode, param3 sub mode
                p3 = msg.param3
                sub = int(p3) if math.isfinite(p3) and 0 <= p3 < 256 else 0
                custom = mc.px4_custom_mode(custom, sub) if 0 <= custom < 256 else 2**32 - 1
            result = self.request_mode(base, custom, events)
        elif cmd == C.MAV_CMD_NAV_TAKEOFF:
            result = self.takeoff(msg.param7, events)
        elif cmd == C.MAV_CMD_NAV_LAND and self.profile.multicopter:
            result = self.land(events)
        elif cmd == C.MAV_CMD_DO_SET_MISSION_CURRENT:
            result = self.set_mission_current(p1)
        elif cmd == C.MAV_CMD_DO_PAUSE_CONTINUE:
            result = self.pause_continue(p1)
        elif cmd == C.MAV_CMD_SET_MESSAGE_INTERVAL:
            result = self.streams.set_interval(p1, p2, self._now_ms, self.config.sensor_form)
        elif cmd == C.MAV_CMD_GET_MESSAGE_INTERVAL:
            mid = int(p1) if math.isfinite(p1) else -1
            if mid in self.streams.intervals:
                ms = self.streams.intervals[mid]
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
            result = C.MAV_RESULT_ACCEPTED if mid in self.streams.requestable() else C.MAV_RESULT_FAILED
            if result == C.MAV_RESULT_ACCEPTED:
                self._pending_requests.append((peer, mid))
        else:
            self.counters.commands_unsupported += 1
            result = C.MAV_RESULT_UNSUPPORTED
        self._ack(peer, msg, cmd, result, events)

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
        for mid in self.streams.due(now_ms, reading is not None):
            if mid == MSG_DISTANCE_SENSOR and reading is not None and self.config.sensor_form != "distance":
                for m in self.encode_sectors(reading, now_ms):
                    self._queue(None, m)
                sent_range = True
                continue
            self._queue(None, self.encode(mid, snap, reading, now_ms))
            sent_range |= mid == MSG_DISTANCE_SENSOR
        self.flush_requests(snap, reading, now_ms)
        for dest, m in self.missions.tick(now_ms):
            self._queue(dest, m)
        if self.mission_current_due():
            # the current item changed: every listener hears it at once (as ArduPilot volunteers
            # MSG_CURRENT_WAYPOINT), whatever the stream interval
            self._queue(None, self.encode(MSG_MISSION_CURRENT, snap, reading, now_ms))
            self.mission_current_sent()
        return sent_range

    def navigate(self, x: float, y: float, theta: float, v: float, now_ms: int) -> list[Any]:
        """The vehicle state's navigator (AUTO, RTL), and MISSION_ITEM_REACHED for every item reached."""
        events = super().navigate(x, y, theta, v, now_ms)
        for ev in events:
            if isinstance(ev, MissionItemReached):
                self._queue(None, self._mav.mission_item_reached_encode(ev.seq))
        return events

    def flush_requests(self, snap: VehicleSnapshot, reading: RangeReading | None, now_ms: int) -> None:
        """Answer REQUEST_MESSAGE right away (between periods) with the current state."""
        pending, self._pending_requests = self._pending_requests, []
        for peer, mid in pending:
            if mid == MSG_DISTANCE_SENSOR and reading is None:
                continue
            self._queue(peer, self.encode(mid, snap, reading, now_ms))

    def encode_sectors(self, r: RangeReading, now_ms: int) -> list[Any]:
        """The sector form of one reading: 8 DISTANCE_SENSOR (proximity) or one OBSTACLE_DISTANCE."""
        cfg = self.config
        return tm.encode_sectors(self._mav, r, now_ms, cfg.sensor_form, cfg.min_distance_cm, cfg.max_distance_cm)

    def encode(self, mid: int, s: VehicleSnapshot, r: RangeReading | None, now_ms: int) -> Any:
        """One message describing the vehicle at ``now_ms``."""
        mav, cfg = self._mav, self.config
        t = int(now_ms) & 0xFFFFFFFF
        if mid == MSG_HEARTBEAT:
            return tm.heartbeat(mav, self.personality, self.armed, self.mode)
        if mid == MSG_EXTENDED_SYS_STATE:
            return tm.extended_sys_state(mav, self.landed_state)
        if mid == MSG_SYS_STATUS:
            return tm.sys_status(mav, self.has_reading)
        if mid == MSG_ATTITUDE:
            return tm.attitude(mav, t, s)
        if mid == MSG_LOCAL_POSITION_NED:
            return tm.local_position_ned(mav, t, s)
        if mid == MSG_GLOBAL_POSITION_INT:
            return tm.global_position_int(mav, t, s)
        if mid == MSG_DISTANCE_SENSOR:
            assert r is not None
            return tm.encode_distance_sensor(mav, r, t, cfg.min_distance_cm, cfg.max_distance_cm)
        if mid == MSG_HOME_POSITION:
            return tm.home_position(mav, t)
        if mid == MSG_AUTOPILOT_VERSION:
            return tm.autopilot_version(mav, self.personality, cfg.sysid)
        if mid == MSG_MISSION_CURRENT:
            run = self.runner
            return tm.mission_current(mav, run.current, run.total, run.state if run.present else 0, self.in_auto)
        if mid == MSG_GPS_GLOBAL_ORIGIN:
            return tm.gps_global_origin(mav, t)
        raise ValueError(f"cannot encode message id {mid}")


def peer_targets(dest: Any, peers: Iterable[Any]) -> list[Any]:
    """Resolve a packet destination from ``packets_to_send`` against the known peers."""
    peers = list(peers)
    if dest is None:
        return peers
    if isinstance(dest, tuple) and len(dest) == 2 and dest[0] == "except":
        return [p for p in peers if p != dest[1]]
    return [dest]
