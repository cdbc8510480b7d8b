"""The companion's side of one MAVLink link, sans-IO: the vehicle's frames in, events and state out.

No sockets and no clock inside :class:`CompanionLink` (the sans-IO shape of h11): the caller feeds
bytes with the time it read them and takes events out, and asks for outgoing frames as bytes::

    link = CompanionLink(LinkConfig(sysid=1, compid=191, target_system=1, target_component=1))
    for event in link.receive_datagram(data, now_s):     # bytes in -> events (and state)
        ...                                               # VehicleHeartbeat, DistanceReading, ...
    pose = link.pose_at(reading.time_boot_ms)             # map-frame Pose paired by time_boot_ms
    transport.write(link.setpoint(reading.time_boot_ms, v, yaw_rate_map))   # frames -> bytes

Decoding is pymavlink's generated ``pymavlink.dialects.v20.common.MAVLink`` codec (``parse_buffer``
with ``robust_parsing``). The frames out are packed by :mod:`companion.mavlink.outgoing`, the poses
kept by :mod:`companion.mavlink.pose_history`, and the bytes carried by
:class:`companion.mavlink.transport.Transport` (``pymavlink.mavutil`` as a byte transport only,
never for its parser or its state).

What is accepted (companion/DESIGN.md §6; everything else is ignored and counted in ``counters``):

- COMMAND_LONG / COMMAND_INT addressed to this companion (our system id, our component id or 0)
  from any system (a ground station): :class:`CommandRequest` events, which the service answers.
- from the configured ``target_system`` only; from its ``target_component`` (the autopilot) for
  HEARTBEAT, LOCAL_POSITION_NED, ATTITUDE, ODOMETRY, COMMAND_ACK, STATUSTEXT and the mission
  protocol (:class:`MissionMessage`: MISSION_*, GPS_GLOBAL_ORIGIN); DISTANCE_SENSOR also
  from ``sensor_components`` (e.g. 158, a rangefinder component of its own). Frames addressed to
  another system or component (``target_system``/``target_component`` set and not ours) are
  ignored. Our own frames routed back to us are ignored.
- DISTANCE_SENSOR: orientation MAV_SENSOR_ROTATION_YAW_90 (2) is a nearest point on the right
  (side +1), YAW_270 (6) on the left (side -1); other orientations are not side readings and are
  skipped, and so are ArduPilot's proximity sectors (sensor ids 10..17; ``sensor_form``
  "proximity" reads those, "obstacle-distance" reads OBSTACLE_DISTANCE: companion.mavlink.sectors).
  Invalid outside [min_distance, max_distance] or with signal_quality 1. A reading is
  *fresh* when its time_boot_ms is newer than the last one used; the same reading arriving twice
  by two routes (same time_boot_ms, distance and orientation) is used once.
- Pose: LOCAL_POSITION_NED (position, velocity) with ATTITUDE (yaw), or ODOMETRY, kept in a short
  history by time_boot_ms; :meth:`CompanionLink.pose_at` pairs a reading with the pose of the same
  time_boot_ms, or else the latest not newer. Converted to the map frame through
  ``protocols.frames`` only. Speed is the horizontal velocity projected on the heading, >= 0.
- Signing (``LinkConfig.signing_key``, ``companion.mavlink.signing``): every frame out is signed; unsigned,
  wrongly signed and replayed frames in are refused before any handling (``signature_refused``).
- Garbage bytes, bad CRCs and truncated frames are counted (``bad_frames``, ``truncated``),
  messages of other dialects (e.g. ArduPilot's own) as ``unknown``; none of them raises.

Times: ``now`` arguments are seconds on the caller's (injected) clock; ``time_boot_ms`` is the
vehicle's clock, and ``vehicle_time_ms`` is the newest time_boot_ms seen from the vehicle.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from companion.core.types import Pose
from companion.mavlink.outgoing import OutgoingFrames
from companion.mavlink.pose_history import PoseHistory
from companion.mavlink.profiles import VehicleProfile, select_profile
from protocols import frames
from protocols import mavlink_contract as mc

C = mavlink2
MSG_HEARTBEAT = C.MAVLINK_MSG_ID_HEARTBEAT  # 0
MSG_ATTITUDE = C.MAVLINK_MSG_ID_ATTITUDE  # 30
MSG_LOCAL_POSITION_NED = C.MAVLINK_MSG_ID_LOCAL_POSITION_NED  # 32
MSG_DISTANCE_SENSOR = C.MAVLINK_MSG_ID_DISTANCE_SENSOR  # 132
MSG_ODOMETRY = C.MAVLINK_MSG_ID_ODOMETRY  # 331
MSG_GLOBAL_POSITION_INT = C.MAVLINK_MSG_ID_GLOBAL_POSITION_INT  # 33
MSG_EXTENDED_SYS_STATE = C.MAVLINK_MSG_ID_EXTENDED_SYS_STATE  # 245

REBOOT_JUMP_MS = 5000  # time_boot_ms going back by more than this: the vehicle rebooted


@dataclass(frozen=True)
class LinkConfig:
    """Identity of the companion and of the vehicle it talks to."""

    sysid: int = mc.DEFAULT_SYSTEM_ID  # our system id: the vehicle's (companion/DESIGN.md §6)
    compid: int = mc.COMPANION_COMPONENT_ID  # 191, MAV_COMP_ID_ONBOARD_COMPUTER
    target_system: int = mc.DEFAULT_SYSTEM_ID
    target_component: int = mc.AUTOPILOT_COMPONENT_ID  # 1
    sensor_components: tuple[int, ...] = (mc.VIRTUAL_RANGEFINDER_COMPONENT_ID,)  # besides the autopilot
    # MAVLink 2 signing (companion.mavlink.signing): 32-byte secret, or None for an unsigned link. Never
    # printed (repr=False); with a key every frame out is signed and unsigned input is refused.
    signing_key: bytes | None = field(default=None, repr=False, compare=False)
    signing_link_id: int = 0
    # vehicle profile overrides (``--autopilot ardupilot|px4``, ``--vehicle rover|copter``); None:
    # chosen from the vehicle's first HEARTBEAT (companion.mavlink.profiles.select_profile)
    autopilot: str | None = None
    vehicle_type: str | None = None
    # sensor form (``--sensor``): "distance" (one DISTANCE_SENSOR, side in its orientation),
    # "proximity" (8 DISTANCE_SENSOR sectors, orientation = sector), "obstacle-distance"
    # (OBSTACLE_DISTANCE); the sector forms go through companion.mavlink.sectors
    sensor_form: str = "distance"
    # sector forms: side hysteresis margin in m (companion.mavlink.sectors.derive_minimum); 0 = off
    sector_side_margin_m: float = 0.0


SENSOR_FORMS = ("distance", "proximity", "obstacle-distance")


# --- events -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class VehicleHeartbeat:
    mode: int  # HEARTBEAT.custom_mode (ArduPilot Rover mode number)
    mode_name: str
    armed: bool
    system_status: int
    vehicle_type: int
    autopilot: int
    in_control: bool | None = None  # in the profile's companion-control mode (GUIDED / OFFBOARD)

    @property
    def guided(self) -> bool:
        """In the mode the companion commands in (the profile's; Rover GUIDED without one)."""
        return self.mode == mc.MODE_GUIDED if self.in_control is None else self.in_control


@dataclass(frozen=True)
class DistanceReading:
    """One fresh rangefinder reading (side readings only)."""

    time_boot_ms: int
    d: float  # m, current_distance / 100
    side: int  # +1 right, -1 left
    valid: bool
    orientation: int
    component: int  # source component id
    received_s: float  # caller's clock when it arrived
    side_known: bool = True  # sector forms: False when the nearest sector straddles the heading/tail
    bearing_error: float = 0.0  # rad: the nearest point is within this of the sector's centre


@dataclass(frozen=True)
class CommandAck:
    command: int
    result: int  # MAV_RESULT

    @property
    def accepted(self) -> bool:
        return self.result == C.MAV_RESULT_ACCEPTED


@dataclass(frozen=True)
class StatusText:
    severity: int
    text: str


@dataclass(frozen=True)
class MissionMessage:
    """A mission-protocol frame for us (MISSION_COUNT, MISSION_ITEM_INT, MISSION_REQUEST_INT,
    MISSION_ACK ...), MISSION_CURRENT, MISSION_ITEM_REACHED or GPS_GLOBAL_ORIGIN from the vehicle:
    the decoded pymavlink message, for :class:`companion.mavlink.mission.MissionWatch`."""

    msg: Any


@dataclass(frozen=True)
class CommandRequest:
    """COMMAND_LONG / COMMAND_INT addressed to this companion (our system and component, or our
    system and component 0), from any system (a ground station is usually 255/190)."""

    command: int
    params: tuple[float, ...]  # param1..param7 (COMMAND_INT: param1..4, x, y, z)
    src_system: int
    src_component: int
    confirmation: int
    broadcast: bool  # target_component was 0 (every component of our system)


MISSION_FRAMES = frozenset(
    {
        "MISSION_COUNT",
        "MISSION_ITEM_INT",
        "MISSION_ITEM",
        "MISSION_REQUEST_INT",
        "MISSION_REQUEST",
        "MISSION_ACK",
        "MISSION_CURRENT",
        "MISSION_ITEM_REACHED",
        "GPS_GLOBAL_ORIGIN",
    }
)


@dataclass(frozen=True)
class VehicleRebooted:
    """time_boot_ms went back: the pose history was cleared."""

    time_boot_ms: int


@dataclass
class LinkCounters:
    bytes_in: int = 0
    frames_in: int = 0  # well-formed frames of the common dialect
    bad_frames: int = 0  # bad CRC, garbage, undecodable
    truncated: int = 0  # datagrams that ended inside a frame
    unknown: int = 0  # well-formed frames of messages this dialect does not know
    other_system: int = 0  # from a system other than target_system
    other_component: int = 0  # from target_system but a component we do not read that message from
    other_target: int = 0  # addressed to someone else
    own_frames: int = 0  # our own frames routed back
    readings: int = 0  # fresh side readings
    invalid_readings: int = 0
    duplicate_readings: int = 0
    old_readings: int = 0  # not newer than the last one used
    not_side_readings: int = 0  # orientation other than YAW_90 / YAW_270
    sector_sets: int = 0  # sector forms: complete sector sets turned into readings
    incomplete_sector_sets: int = 0  # proximity sets that ended with sectors missing (invalid readings)
    side_guessed: int = 0  # sector readings whose nearest sector had no side (neighbour rule)
    heartbeats: int = 0
    reboots: int = 0
    commands_for_us: int = 0  # COMMAND_LONG / COMMAND_INT addressed to this companion
    signature_refused: int = 0  # unsigned, wrongly signed or replayed frames (with a signing key)
    frames_out: int = 0
    bytes_out: int = 0

    def as_dict(self) -> dict[str, int]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


class CompanionLink(OutgoingFrames):
    """Protocol state of the companion side of one MAVLink link: the vehicle's frames in, events
    and state out (and, from :class:`~companion.mavlink.outgoing.OutgoingFrames`, the frames to send).
    Not thread-safe: one owner."""

    def __init__(self, config: LinkConfig = LinkConfig(), *, now_unix: float | None = None):
        """now_unix: wall clock for the initial signing timestamp (only with a signing key;
        default ``time.time()`` at construction)."""
        self.config = config
        self.counters = LinkCounters()
        self.signing = None
        if config.signing_key is not None:
            from companion.mavlink.signing import LinkSigning

            self.signing = LinkSigning(config.signing_key, link_id=config.signing_link_id, now_unix=now_unix)
        super().__init__(
            config.sysid, config.compid, config.target_system, config.target_component, self.signing, self.counters
        )
        self._parser = self._new_parser()
        self._history = PoseHistory()
        self._recent_keys: deque = deque(maxlen=32)
        # vehicle state (None until known)
        self.heartbeat: VehicleHeartbeat | None = None
        self.last_heartbeat_s: float | None = None  # caller's clock
        self.last_heartbeat_vehicle_ms: int | None = None  # vehicle clock at the last heartbeat
        self.vehicle_time_ms: int | None = None
        self.last_reading: DistanceReading | None = None
        self.last_valid_reading: DistanceReading | None = None
        self.last_ack: CommandAck | None = None
        # vehicle profile: fixed by the overrides when both are given, else from the first HEARTBEAT
        self.profile: VehicleProfile | None = None
        if config.autopilot is not None and config.vehicle_type is not None:
            self.profile = select_profile(
                None, None, autopilot_override=config.autopilot, vehicle_override=config.vehicle_type
            )
        # altitude above home (m, up) and climb rate (m/s, up): LOCAL_POSITION_NED -z / -vz, or
        # GLOBAL_POSITION_INT relative_alt when no LOCAL_POSITION_NED has come; None until known
        self.altitude_m: float | None = None
        self.climb_mps: float | None = None
        self._altitude_from_lpn = False
        self.landed_state: int | None = None  # EXTENDED_SYS_STATE.landed_state (MAV_LANDED_STATE)
        if config.sensor_form not in SENSOR_FORMS:
            raise ValueError(f"sensor_form must be one of {SENSOR_FORMS}, got {config.sensor_form!r}")
        self._sectors: dict[int, tuple[int, int, int, int, int]] = {}  # orientation -> (tbm, cm, min, max, quality)
        self._last_known_side: int | None = None  # sector forms: side of the last reading that had one

    # --- state ----------------------------------------------------------------------------------

    @property
    def vehicle_seen(self) -> bool:
        return self.heartbeat is not None

    @property
    def armed(self) -> bool | None:
        return None if self.heartbeat is None else self.heartbeat.armed

    @property
    def mode_name(self) -> str:
        return "unknown" if self.heartbeat is None else self.heartbeat.mode_name

    def heartbeat_age(self, now: float) -> tuple[float, float]:
        """(caller-clock s, vehicle-clock s) since the last vehicle heartbeat; inf if none."""
        if self.last_heartbeat_s is None:
            return math.inf, math.inf
        wall = now - self.last_heartbeat_s
        veh = 0.0
        if self.vehicle_time_ms is not None and self.last_heartbeat_vehicle_ms is not None:
            veh = max(0.0, (self.vehicle_time_ms - self.last_heartbeat_vehicle_ms) / 1000.0)
        return wall, veh

    # --- bytes in -------------------------------------------------------------------------------

    def _new_parser(self) -> mavlink2.MAVLink:
        p = mavlink2.MAVLink(None, srcSystem=self.config.sysid, srcComponent=self.config.compid)
        p.robust_parsing = True
        if self.signing is not None:
            self.signing.setup_parser(p)
        return p

    def receive_datagram(self, data: bytes, now: float) -> list[Any]:
        """One UDP datagram (a whole number of frames): a partial frame at its end is dropped."""
        events = self.receive_stream(data, now)
        if self._parser.buf_len() > 0:
            self.counters.truncated += 1
            self._parser = self._new_parser()
        return events

    def receive_stream(self, data: bytes, now: float) -> list[Any]:
        """Bytes of a stream (TCP, serial): a partial frame waits for the next bytes."""
        self.counters.bytes_in += len(data)
        try:
            msgs = self._parser.parse_buffer(bytes(data)) or []
        except Exception:  # pymavlink raises on some malformed input even when robust
            self.counters.bad_frames += 1
            self._parser = self._new_parser()
            return []
        events: list[Any] = []
        for msg in msgs:
            mtype = msg.get_type()
            if mtype == "BAD_DATA":
                if self.signing is not None and "signature" in str(getattr(msg, "reason", "")):
                    self.counters.signature_refused += 1
                else:
                    self.counters.bad_frames += 1
                continue
            if mtype == "UNKNOWN" or msg.get_msgId() < 0:
                self.counters.unknown += 1
                continue
            self.counters.frames_in += 1
            try:
                self._handle(msg, now, events)
            except Exception:  # a field we did not expect must never stop the service
                self.counters.bad_frames += 1
        return events

    def _handle(self, msg: Any, now: float, events: list[Any]) -> None:
        cfg, c = self.config, self.counters
        src_sys, src_comp = msg.get_srcSystem(), msg.get_srcComponent()
        if src_sys == cfg.sysid and src_comp == cfg.compid:
            c.own_frames += 1
            return
        mtype = msg.get_type()
        if mtype in ("COMMAND_LONG", "COMMAND_INT") and msg.target_system == cfg.sysid:
            if msg.target_component in (cfg.compid, 0):
                # a command for this companion, from whoever sends it (a ground station)
                c.commands_for_us += 1
                if mtype == "COMMAND_LONG":
                    params = tuple(float(getattr(msg, f"param{i}")) for i in range(1, 8))
                    conf = int(msg.confirmation)
                else:
                    params = (*(float(getattr(msg, f"param{i}")) for i in range(1, 5)), msg.x, msg.y, float(msg.z))
                    conf = 0
                events.append(
                    CommandRequest(int(msg.command), params, src_sys, src_comp, conf, msg.target_component == 0)
                )
                return
        if src_sys != cfg.target_system:
            c.other_system += 1
            return
        ts = getattr(msg, "target_system", 0)
        tc = getattr(msg, "target_component", 0)
        if ts not in (0, cfg.sysid) or tc not in (0, cfg.compid):
            c.other_target += 1
            return
        if mtype in ("DISTANCE_SENSOR", "OBSTACLE_DISTANCE"):
            if src_comp != cfg.target_component and src_comp not in cfg.sensor_components:
                c.other_component += 1
                return
            if mtype == "OBSTACLE_DISTANCE":
                if cfg.sensor_form == "obstacle-distance":
                    self._on_obstacle_distance(msg, src_comp, now, events)
                return
            if cfg.sensor_form == "proximity":
                self._on_proximity_sector(msg, src_comp, now, events)
            elif cfg.sensor_form == "distance":
                self._on_distance(msg, src_comp, now, events)
            return
        if src_comp != cfg.target_component:
            c.other_component += 1
            return
        if mtype == "HEARTBEAT":
            if msg.type in (C.MAV_TYPE_GCS, C.MAV_TYPE_ONBOARD_CONTROLLER) or msg.autopilot == C.MAV_AUTOPILOT_INVALID:
                c.other_component += 1  # not an autopilot's heartbeat
                return
            c.heartbeats += 1
            armed = bool(msg.base_mode & C.MAV_MODE_FLAG_SAFETY_ARMED)
            if self.profile is None:
                self.profile = select_profile(
                    int(msg.autopilot),
                    int(msg.type),
                    autopilot_override=cfg.autopilot,
                    vehicle_override=cfg.vehicle_type,
                )
            prof = self.profile
            hb = VehicleHeartbeat(
                int(msg.custom_mode),
                prof.mode_name(int(msg.custom_mode)),
                armed,
                int(msg.system_status),
                int(msg.type),
                int(msg.autopilot),
                prof.in_control_mode(int(msg.custom_mode)),
            )
            self.heartbeat = hb
            self.last_heartbeat_s = now
            self.last_heartbeat_vehicle_ms = self.vehicle_time_ms
            events.append(hb)
        elif mtype == "LOCAL_POSITION_NED":
            tbm = int(msg.time_boot_ms)
            if self._clock(tbm, events):
                x, y = frames.ned_to_map_xy(float(msg.x), float(msg.y))
                vx, vy = frames.ned_to_map_xy(float(msg.vx), float(msg.vy))
                self._history.add_position(tbm, x, y, vx, vy)
                if math.isfinite(msg.z) and math.isfinite(msg.vz):
                    self.altitude_m, self.climb_mps = -float(msg.z), -float(msg.vz)
                    self._altitude_from_lpn = True
        elif mtype == "GLOBAL_POSITION_INT":
            if not self._altitude_from_lpn:
                self.altitude_m, self.climb_mps = msg.relative_alt / 1000.0, -msg.vz / 100.0
        elif mtype == "EXTENDED_SYS_STATE":
            self.landed_state = int(msg.landed_state)
        elif mtype == "ATTITUDE":
            tbm = int(msg.time_boot_ms)
            if self._clock(tbm, events):
                self._history.add_heading(tbm, frames.yaw_ned_to_heading(float(msg.yaw)))
        elif mtype == "ODOMETRY":
            self._on_odometry(msg, events)
        elif mtype == "COMMAND_ACK":
            ack = CommandAck(int(msg.command), int(msg.result))
            self.last_ack = ack
            events.append(ack)
        elif mtype in MISSION_FRAMES:
            events.append(MissionMessage(msg))
        elif mtype == "STATUSTEXT":
            text = msg.text if isinstance(msg.text, str) else bytes(msg.text).decode("utf-8", "replace")
            events.append(StatusText(int(msg.severity), text.rstrip("\x00")))

    def _clock(self, tbm: int, events: list[Any]) -> bool:
        """Advance the vehicle clock; detect reboots. False for a sample to drop."""
        if not math.isfinite(tbm):
            return False
        if self.vehicle_time_ms is not None and tbm < self.vehicle_time_ms - REBOOT_JUMP_MS:
            self.counters.reboots += 1
            self._history.clear()
            self._recent_keys.clear()
            self.last_reading = self.last_valid_reading = None
            self._last_known_side = None
            self.vehicle_time_ms = tbm
            self.last_heartbeat_vehicle_ms = tbm
            events.append(VehicleRebooted(tbm))
            return True
        if self.vehicle_time_ms is None or tbm > self.vehicle_time_ms:
            self.vehicle_time_ms = tbm
        return True

    def _on_distance(self, msg: Any, src_comp: int, now: float, events: list[Any]) -> None:
        c = self.counters
        side = mc.orientation_to_side(int(msg.orientation))
        if side is None or int(msg.id) in mc.PROXIMITY_SECTOR_IDS:  # a proximity sector: --sensor proximity
            c.not_side_readings += 1
            return
        tbm = int(msg.time_boot_ms)
        key = (tbm, int(msg.current_distance), int(msg.orientation))
        if key in self._recent_keys:
            c.duplicate_readings += 1
            return
        self._clock(tbm, events)
        if self.last_reading is not None and tbm <= self.last_reading.time_boot_ms:
            c.old_readings += 1
            return
        self._recent_keys.append(key)
        valid = mc.distance_reading_valid(
            int(msg.current_distance), int(msg.min_distance), int(msg.max_distance), int(msg.signal_quality)
        )
        r = DistanceReading(tbm, msg.current_distance / 100.0, side, valid, int(msg.orientation), src_comp, now)
        c.readings += 1
        if not valid:
            c.invalid_readings += 1
        self.last_reading = r
        if valid:
            self.last_valid_reading = r
        events.append(r)

    # --- sector forms (companion.mavlink.sectors) --------------------------------------------------------

    def _emit_sector_reading(
        self, tbm: int, m: Any, src_comp: int, now: float, events: list[Any], orientation: int
    ) -> None:
        c = self.counters
        if self.last_reading is not None and tbm <= self.last_reading.time_boot_ms:
            c.old_readings += 1
            return
        c.sector_sets += 1
        side = m.side
        if m.valid and not m.side_known:
            c.side_guessed += 1
            if self._last_known_side is not None:
                # the nearest sector straddles the heading or the tail: keep the last side that was
                # known (the neighbours' order is at the mercy of their noise; a boundary being
                # followed does not change sides between two readings)
                side = self._last_known_side
        elif m.valid:
            self._last_known_side = m.side
        r = DistanceReading(
            tbm,
            m.d if math.isfinite(m.d) else math.nan,
            side,
            m.valid,
            orientation,
            src_comp,
            now,
            m.side_known,
            m.bearing_error,
        )
        c.readings += 1
        if not m.valid:
            c.invalid_readings += 1
        self.last_reading = r
        if m.valid:
            self.last_valid_reading = r
        events.append(r)

    def _on_proximity_sector(self, msg: Any, src_comp: int, now: float, events: list[Any]) -> None:
        """ArduPilot's proximity sectors: orientation 0..7 = sector. A set is complete when all 8
        have come; a sector arriving twice before that starts a new set and the old one, missing
        sectors, becomes an invalid reading (a missing sector could hold the nearest point)."""
        from companion.mavlink import sectors as S

        c = self.counters
        o = int(msg.orientation)
        if not 0 <= o < S.PROXIMITY_SECTORS:
            c.not_side_readings += 1
            return
        tbm = int(msg.time_boot_ms)
        entry = (tbm, int(msg.current_distance), int(msg.min_distance), int(msg.max_distance), int(msg.signal_quality))
        old = self._sectors.get(o)
        if old is not None and old[:2] == entry[:2]:
            c.duplicate_readings += 1  # the same sector by a second route
            return
        self._clock(tbm, events)
        if old is not None:  # a new set began before the last one completed
            c.incomplete_sector_sets += 1
            t_old = max(v[0] for v in self._sectors.values())
            self._sectors.clear()
            m = S.SectorMinimum(math.nan, +1, False, 0.0, S.PROXIMITY_WIDTH / 2, -1, False)
            self._emit_sector_reading(t_old, m, src_comp, now, events, -1)
        self._sectors[o] = entry
        if len(self._sectors) < S.PROXIMITY_SECTORS:
            return
        sec = [self._sectors[k] for k in range(S.PROXIMITY_SECTORS)]
        self._sectors.clear()
        lo, hi = max(v[2] for v in sec) / 100.0, min(v[3] for v in sec) / 100.0
        d = np.array([v[1] / 100.0 if v[1] <= v[3] else math.inf for v in sec])
        known = np.array([v[4] != 1 for v in sec])
        m = S.derive_minimum(
            d,
            S.proximity_bearings(),
            S.PROXIMITY_WIDTH,
            min_distance=lo,
            max_distance=hi,
            known=known,
            prefer_side=self._last_known_side,
            side_margin=self.config.sector_side_margin_m,
        )
        self._emit_sector_reading(max(v[0] for v in sec), m, src_comp, now, events, m.sector)

    def _on_obstacle_distance(self, msg: Any, src_comp: int, now: float, events: list[Any]) -> None:
        """OBSTACLE_DISTANCE: one message is one sector set (companion.mavlink.sectors)."""
        from companion.mavlink import sectors as S

        tbm = int(msg.time_usec // 1000)
        self._clock(tbm, events)
        d, known, inc, n = S.obstacle_distance_elements(
            msg.distances, int(msg.max_distance), int(msg.increment), float(msg.increment_f)
        )
        bearings, width = S.obstacle_distance_geometry(n, inc, float(msg.angle_offset))
        frame = int(msg.frame)
        if frame in (C.MAV_FRAME_GLOBAL, C.MAV_FRAME_LOCAL_NED, C.MAV_FRAME_GLOBAL_RELATIVE_ALT):
            # earth-fixed (0 = north): to the body frame with the vehicle's yaw at that time
            pose = self.pose_at(tbm)
            if pose is None:
                known = np.zeros_like(known)
            else:
                bearings = bearings - frames.heading_to_yaw_ned(pose.theta)
        elif frame not in (C.MAV_FRAME_BODY_FRD, C.MAV_FRAME_BODY_NED):
            known = np.zeros_like(known)  # a frame we cannot place: nothing certified
        m = S.derive_minimum(
            d,
            bearings,
            width,
            min_distance=msg.min_distance / 100.0,
            max_distance=msg.max_distance / 100.0,
            known=known,
            prefer_side=self._last_known_side,
            side_margin=self.config.sector_side_margin_m,
        )
        self._emit_sector_reading(tbm, m, src_comp, now, events, m.sector)

    def _on_odometry(self, msg: Any, events: list[Any]) -> None:
        if msg.frame_id not in (C.MAV_FRAME_LOCAL_NED, C.MAV_FRAME_LOCAL_FRD):
            return
        tbm = int(msg.time_usec // 1000)
        if not self._clock(tbm, events):
            return
        w, qx, qy, qz = (float(v) for v in msg.q)
        yaw_ned = math.atan2(2.0 * (w * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
        theta = frames.yaw_ned_to_heading(yaw_ned)
        if msg.child_frame_id in (C.MAV_FRAME_BODY_FRD, C.MAV_FRAME_BODY_NED):
            # body-frame velocity: forward along the heading, right to the side
            fwd, right = float(msg.vx), float(msg.vy)
            vx = fwd * math.cos(theta) + right * math.sin(theta)
            vy = fwd * math.sin(theta) - right * math.cos(theta)
        else:
            vx, vy = frames.ned_to_map_xy(float(msg.vx), float(msg.vy))
        x, y = frames.ned_to_map_xy(float(msg.x), float(msg.y))
        self._history.add_position(tbm, x, y, vx, vy)
        self._history.add_heading(tbm, theta)

    # --- pairing --------------------------------------------------------------------------------

    def pose_complete(self, time_boot_ms: int) -> bool:
        """Both pose streams have reached ``time_boot_ms`` (nothing closer can still come)."""
        return self._history.complete(time_boot_ms)

    def pose_at(self, time_boot_ms: int) -> Pose | None:
        """Map-frame pose of the same time_boot_ms, or the latest not newer; None if none yet."""
        return self._history.pose_at(time_boot_ms)
